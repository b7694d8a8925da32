//! 2-D max pooling as one op with its own backward pass on the CPU backend.
//!
//! Why: Burn's CPU backend pools through its general 3-D routine, keeping
//! the argmax of every output for the backward pass, and in VTN's training
//! profile that routine was the largest item beside the GEMM (README's
//! performance section). Here one task pools one `[H, W]` plane, each
//! window's taps inside the input computed once per output row and column,
//! and keeps the argmax's position in the plane; the backward pass adds
//! each output's gradient at that position, one plane a task.
//! Padding counts as minus infinity, as in Burn and PyTorch. `Same` padding
//! and `ceil_mode` run Burn's layer.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::pool::MaxPool2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::{dense, record};

/// `pool.forward(x)` for `x` `[B, C, H, W]` -> `[B, C, Ho, Wo]`.
pub fn max_pool2d(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    let Some(window) = Window::of(pool, x.dims()) else {
        return pool.forward(x);
    };
    if x.dtype() != DType::F32 {
        return pool.forward(x);
    }
    if let Ok(plain) = x.clone().try_into_primitive::<Flex>() {
        let (y, _) = forward(&dense(&plain), window);
        return Tensor::from_primitive::<Flex>(y);
    }
    if let Ok(tracked) = x.clone().try_into_primitive::<Autodiff<Flex>>() {
        let xd = dense(tracked.primitive());
        let (y, argmax) = forward(&xd, window);
        let state = State { window, argmax };
        let y = record(MaxPoolBackward, [tracked.node()], state, y);
        return Tensor::from_primitive::<Autodiff<Flex>>(y);
    }
    pool.forward(x)
}

/// The pooling's geometry on one input size.
#[derive(Debug, Clone, Copy)]
struct Window {
    /// `B C`, `[H, W]`, `[Ho, Wo]`.
    planes: usize,
    input: [usize; 2],
    output: [usize; 2],
    kernel: [usize; 2],
    stride: [usize; 2],
    dilation: [usize; 2],
    /// Top and left padding.
    before: [usize; 2],
}

impl Window {
    /// `None` where this op does not apply (`Same` padding, `ceil_mode`,
    /// or a window larger than the padded input).
    fn of(pool: &MaxPool2d, [b, c, h, w]: [usize; 4]) -> Option<Self> {
        let (before, after) = match pool.padding {
            PaddingConfig2d::Valid => ([0, 0], [0, 0]),
            PaddingConfig2d::Explicit(top, left, bottom, right) => ([top, left], [bottom, right]),
            _ => return None,
        };
        if pool.ceil_mode {
            return None;
        }
        let input = [h, w];
        let mut output = [0; 2];
        for i in 0..2 {
            let reach = pool.dilation[i] * (pool.kernel_size[i].max(1) - 1) + 1;
            let padded = input[i] + before[i] + after[i];
            if padded < reach || pool.stride[i] == 0 {
                return None;
            }
            output[i] = (padded - reach) / pool.stride[i] + 1;
        }
        Some(Window {
            planes: b * c,
            input,
            output,
            kernel: pool.kernel_size,
            stride: pool.stride,
            dilation: pool.dilation,
            before,
        })
    }

    /// The output columns whose tap `k` (kernel column) lies inside the
    /// input, and the input column the first of them reads: `o sw + k dw
    /// - left` in `[0, W)`.
    fn outputs_inside(&self, k: usize) -> (std::ops::Range<usize>, usize) {
        let (sw, reach, left) = (self.stride[1], k * self.dilation[1], self.before[1]);
        let limit = |column: usize| {
            column
                .saturating_sub(reach)
                .div_ceil(sw)
                .min(self.output[1])
        };
        let (start, end) = (limit(left), limit(left + self.input[1]));
        let end = end.max(start);
        (start..end, (start * sw + reach).saturating_sub(left))
    }

    /// The taps of output `o`'s window inside the input along `axis` (0
    /// rows, 1 columns): the first input index and how many, `dilation`
    /// apart (the padding's taps are dropped, so they count as minus
    /// infinity).
    fn taps(&self, axis: usize, o: usize) -> (usize, usize) {
        let (d, before, len) = (self.dilation[axis], self.before[axis], self.input[axis]);
        let start = o * self.stride[axis];
        let inside = |k: &usize| start + k * d >= before && start + k * d - before < len;
        let mut valid = (0..self.kernel[axis]).filter(inside);
        match valid.next() {
            Some(first) => (start + first * d - before, 1 + valid.count()),
            None => (0, 0),
        }
    }
}

/// The pooled maps and each output's argmax, its position in its plane.
fn forward(x: &FlexTensor, window: Window) -> (FlexTensor, Vec<u32>) {
    let xs = x.storage::<f32>();
    let [h, w] = window.input;
    let [ho, wo] = window.output;
    assert!(
        h * w <= u32::MAX as usize,
        "a plane of more than 2^32 values"
    );
    let rows: Vec<(usize, usize)> = (0..ho).map(|o| window.taps(0, o)).collect();
    // Per kernel column: the output columns whose tap lies inside the input,
    // and the input column the first of them reads.
    let columns: Vec<(std::ops::Range<usize>, usize)> = (0..window.kernel[1])
        .map(|k| window.outputs_inside(k))
        .filter(|(inside, _)| !inside.is_empty())
        .collect();
    let mut y = vec![0.0f32; window.planes * ho * wo];
    let mut argmax = vec![0u32; y.len()];
    y.par_chunks_mut((ho * wo).max(1))
        .zip(argmax.par_chunks_mut((ho * wo).max(1)))
        .enumerate()
        .for_each(|(p, (out, at))| {
            let taps = Taps {
                rows: &rows,
                columns: &columns,
                window: &window,
            };
            pool_plane(&xs[p * h * w..][..h * w], out, at, taps)
        });
    let [b, c, ..] = x.layout().shape().to_vec()[..] else {
        unreachable!("a 4-D input")
    };
    let y = FlexTensor::from_data(TensorData::new(y, [b, c, ho, wo]));
    (y, argmax)
}

/// Where a plane's windows read: per output row its input rows, per kernel
/// column the outputs it reaches and the first input column.
#[derive(Clone, Copy)]
struct Taps<'a> {
    rows: &'a [(usize, usize)],
    columns: &'a [(std::ops::Range<usize>, usize)],
    window: &'a Window,
}

/// One plane's maxima `out` `[Ho, Wo]` and their positions `at`, with the
/// widest vector instructions this CPU has (the build targets baseline
/// x86-64, whose selects are scalar stores).
fn pool_plane(plane: &[f32], out: &mut [f32], at: &mut [u32], taps: Taps) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has just been checked to support AVX-512F.
            return unsafe { pool_plane_avx512(plane, out, at, taps) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has just been checked to support AVX2.
            return unsafe { pool_plane_avx2(plane, out, at, taps) };
        }
    }
    pool_plane_portable(plane, out, at, taps)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pool_plane_avx512(plane: &[f32], out: &mut [f32], at: &mut [u32], taps: Taps) {
    pool_plane_portable(plane, out, at, taps)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pool_plane_avx2(plane: &[f32], out: &mut [f32], at: &mut [u32], taps: Taps) {
    pool_plane_portable(plane, out, at, taps)
}

#[inline(always)]
fn pool_plane_portable(plane: &[f32], out: &mut [f32], at: &mut [u32], taps: Taps) {
    let [_, w] = taps.window.input;
    let wo = taps.window.output[1];
    let lines = out.chunks_exact_mut(wo).zip(at.chunks_exact_mut(wo));
    for ((best, pos), &(y0, ny)) in lines.zip(taps.rows) {
        best.fill(f32::NEG_INFINITY);
        pos.fill(0);
        // Taps in the window's row-major order, as Burn visits them, so
        // ties go to the same (first) tap; a whole output row a tap, which
        // vectorises.
        for iy in (0..ny).map(|t| y0 + t * taps.window.dilation[0]) {
            let row = &plane[iy * w..][..w];
            for (inside, first) in taps.columns {
                update(
                    &mut best[inside.clone()],
                    &mut pos[inside.clone()],
                    &row[*first..],
                    (iy * w + first) as u32,
                    taps.window.stride[1],
                );
            }
        }
    }
}

/// One tap of consecutive outputs: output `o` reads `src[o stride]`, at
/// plane position `first + o stride`, and takes it where it is larger (or
/// NaN, which propagates, as in Burn's pooling). The stride is a constant
/// for the common ones, so the reads compile to shuffles.
#[inline(always)]
fn update(best: &mut [f32], pos: &mut [u32], src: &[f32], first: u32, stride: usize) {
    match stride {
        1 => update_every::<1>(best, pos, src, first),
        2 => update_every::<2>(best, pos, src, first),
        3 => update_every::<3>(best, pos, src, first),
        _ => {
            for (o, (b, q)) in best.iter_mut().zip(pos.iter_mut()).enumerate() {
                let at = o * stride;
                take_larger(b, q, src[at], first.wrapping_add(at as u32));
            }
        }
    }
}

#[inline(always)]
fn update_every<const S: usize>(best: &mut [f32], pos: &mut [u32], src: &[f32], first: u32) {
    let (steps, _) = src.as_chunks::<S>();
    let whole = steps.len().min(best.len());
    // Equal lengths and wrapping index arithmetic: no bounds or overflow
    // check in the loop, which then vectorises.
    let (b, q, steps) = (&mut best[..whole], &mut pos[..whole], &steps[..whole]);
    for o in 0..whole {
        let at = first.wrapping_add((o as u32).wrapping_mul(S as u32));
        take_larger(&mut b[o], &mut q[o], steps[o][0], at);
    }
    // The last output may read the last value, past the last whole step.
    if whole < best.len() {
        let at = whole * S;
        take_larger(
            &mut best[whole],
            &mut pos[whole],
            src[at],
            first + at as u32,
        );
    }
}

/// Selects, not a branch: on noisy maps which tap wins is a coin toss that
/// a branch predictor loses.
#[inline(always)]
fn take_larger(best: &mut f32, pos: &mut u32, v: f32, at: u32) {
    let larger = (v > *best) | v.is_nan();
    *best = if larger { v } else { *best };
    *pos = if larger { at } else { *pos };
}

#[derive(Debug, Clone)]
struct State {
    window: Window,
    argmax: Vec<u32>,
}

#[derive(Debug)]
struct MaxPoolBackward;

impl Backward<Flex, 1> for MaxPoolBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let State { window, argmax } = ops.state;
        unary::<Flex, _>(ops.parents, ops.node, grads, |grad| {
            let grad = dense(&grad);
            let dy = grad.storage::<f32>();
            let [h, w] = window.input;
            let per_plane = (window.output[0] * window.output[1]).max(1);
            let mut dx = vec![0.0f32; window.planes * h * w];
            dx.par_chunks_mut((h * w).max(1))
                .enumerate()
                .for_each(|(p, plane)| {
                    let span = p * per_plane..(p + 1) * per_plane;
                    for (&at, &g) in argmax[span.clone()].iter().zip(&dy[span]) {
                        plane[at as usize] += g;
                    }
                });
            let dims = grad.layout().shape().to_vec();
            FlexTensor::from_data(TensorData::new(dx, [dims[0], dims[1], h, w]))
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::nn::pool::MaxPool2dConfig;
    use burn::tensor::{Device, Distribution};

    /// Equal to Burn's pooling in value and in the input gradient, with and
    /// without autodiff: the ResNet stem's 3 x 3 / 2 with padding 1, VTN's
    /// 2 x 2 / 2 on an odd size (the last row and column dropped), an
    /// asymmetric padding, a dilated window, a column stride of 4, and a
    /// strided input view.
    #[test]
    fn equals_burns_pooling_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(3);
        let pools = [
            MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)),
            MaxPool2dConfig::new([2, 2]).with_strides([2, 2]),
            MaxPool2dConfig::new([3, 2])
                .with_strides([1, 2])
                .with_padding(PaddingConfig2d::Explicit(2, 0, 1, 1)),
            MaxPool2dConfig::new([2, 2]).with_dilation([2, 1]),
            // A column stride past the constant ones (the general update).
            MaxPool2dConfig::new([2, 3]).with_strides([1, 4]),
        ];
        for (i, config) in pools.iter().enumerate() {
            let pool = config.init();
            let x = Tensor::<4>::random([2, 3, 11, 9], Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let input = || x.clone().swap_dims(2, 3); // [2, 3, 9, 11], strided
            let (ours, burns) = (max_pool2d(&pool, input()), pool.forward(input()));
            assert_eq!(ours.dims(), burns.dims(), "pool {i}: shape");
            assert_eq!(
                values(ours.clone()),
                values(burns.clone()),
                "pool {i}: value"
            );
            let probe = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (burns * probe).sum().backward();
            let (da, db) = (
                values(x.grad(&ga).expect("dx")),
                values(x.grad(&gb).expect("dx")),
            );
            for (p, q) in da.iter().zip(&db) {
                assert!((p - q).abs() < 1e-6, "pool {i}: gradient {p} vs {q}");
            }
            // Without autodiff, the same values.
            let plain = Tensor::<4>::from_data(input().into_data(), &Device::flex());
            assert_eq!(
                values(max_pool2d(&pool, plain.clone())),
                values(pool.forward(plain)),
                "pool {i}: plain"
            );
        }
    }
}
