//! Helpers of the CPU backend's own kernels (`nn::gelu`, `nn::softmax`,
//! `nn::fused_attention`, `optim`), which read and write Burn's CPU tensors
//! directly.

use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::ops::{Backward, NodeGuard, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use rayon::prelude::*;

/// `x` laid out densely in logical order from offset 0 (a copy only where
/// it is a strided, broadcast or offset view), so its f32 storage is the
/// tensor's elements in row-major order.
pub(crate) fn dense(x: &FlexTensor) -> FlexTensor {
    let n = x.layout().num_elements();
    if x.is_contiguous() && x.layout().start_offset() == 0 && x.storage::<f32>().len() == n {
        x.clone()
    } else {
        x.to_contiguous()
    }
}

/// `out`, computed by `op` from the tensors of `nodes`, recorded on the
/// autodiff graph: with `state` kept for its backward pass where a parent
/// needs a gradient, as a constant otherwise.
pub(crate) fn record<O: Backward<Flex, N>, const N: usize>(
    op: O,
    nodes: [NodeGuard; N],
    state: O::State,
    out: FlexTensor,
) -> FloatTensor<Autodiff<Flex>> {
    match op
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(state, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

/// `x` itself where its strides are all non-negative (what [`Mat::of`]
/// reads in place), else a dense copy.
pub(crate) fn non_negative(x: &FlexTensor) -> FlexTensor {
    if x.layout().strides().iter().all(|&s| s >= 0) {
        x.clone()
    } else {
        x.to_contiguous()
    }
}

/// `exp(u)` for `u <= 0`, relative error about 1e-7 down to u = -87
/// (below, it returns exp(-87), about 1.6e-38: every use here is then
/// a product that is zero to f32's precision).
#[inline(always)]
pub(crate) fn exp_nonpositive(u: f32) -> f32 {
    exp_nonpositive_by::<false>(u)
}

/// `a b + c`, one rounding where `FUSED` (a kernel compiled for FMA: an
/// unfused polynomial costs twice the instructions), two otherwise (without
/// FMA hardware `mul_add` is a library call).
#[inline(always)]
pub(crate) fn mul_add_by<const FUSED: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// [`exp_nonpositive`] with its polynomial's steps fused where `FUSED`.
#[inline(always)]
pub(crate) fn exp_nonpositive_by<const FUSED: bool>(u: f32) -> f32 {
    let fma = mul_add_by::<FUSED>;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    // ln 2 split so that k * LN2_HI is exact for |k| < 2^11.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let u = u.max(-87.0);
    let shifted = fma(u, std::f32::consts::LOG2_E, ROUND);
    let k = shifted - ROUND;
    let r = fma(-k, LN2_LO, fma(-k, LN2_HI, u));
    // e^r for |r| <= ln 2 / 2, Taylor to r^7 (remainder below 6e-9).
    let mut p = 1.0 / 5040.0;
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = fma(p, r, c);
    }
    // 2^k from k's integer bits, which the rounding left in the low
    // mantissa of `shifted`; wrapping integer ops (no float-to-int cast,
    // no overflow check) keep the loop vectorisable.
    let k_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    f32::from_bits(k_bits.wrapping_add(127) << 23) * p
}

/// Whether this CPU runs AVX2 and FMA, the instruction sets the kernels
/// compiled for them need (the build targets baseline x86-64).
pub(crate) fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A strided f32 matrix: element `(r, c)` at `offset + r rs + c cs` of
/// `data`, every element inside `data` (checked on construction). The
/// attention's heads and the linear layers' operands, read where they lie.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) offset: usize,
    pub(crate) dims: [usize; 2],
    /// `[rs, cs]`.
    pub(crate) strides: [usize; 2],
}

impl<'a> Mat<'a> {
    pub(crate) fn new(
        data: &'a [f32],
        offset: usize,
        dims: [usize; 2],
        strides: [usize; 2],
    ) -> Self {
        assert!(
            offset + span(dims, strides) <= data.len(),
            "a matrix outside its storage"
        );
        Mat {
            data,
            offset,
            dims,
            strides,
        }
    }

    /// Row-major and dense.
    pub(crate) fn dense(data: &'a [f32], dims: [usize; 2]) -> Self {
        Self::new(data, 0, dims, [dims[1], 1])
    }

    /// A 2-D tensor as it lies; its strides non-negative ([`non_negative`]).
    pub(crate) fn of(x: &'a FlexTensor) -> Self {
        let layout = x.layout();
        let (shape, strides) = (layout.shape(), layout.strides());
        assert!(shape.num_dims() == 2 && strides.iter().all(|&s| s >= 0));
        let strides = [strides[0] as usize, strides[1] as usize];
        Self::new(
            x.storage::<f32>(),
            layout.start_offset(),
            [shape[0], shape[1]],
            strides,
        )
    }

    pub(crate) fn t(self) -> Self {
        Mat {
            dims: [self.dims[1], self.dims[0]],
            strides: [self.strides[1], self.strides[0]],
            ..self
        }
    }

    /// Row `r` where its values are adjacent.
    pub(crate) fn row(&self, r: usize) -> &'a [f32] {
        debug_assert_eq!(self.strides[1], 1);
        &self.data[self.offset + r * self.strides[0]..][..self.dims[1]]
    }

    /// Columns `c0..c0 + cols`.
    pub(crate) fn cols(self, c0: usize, cols: usize) -> Self {
        Self::new(
            self.data,
            self.offset + c0 * self.strides[1],
            [self.dims[0], cols],
            self.strides,
        )
    }

    /// Rows `r0..r0 + rows`.
    pub(crate) fn rows(self, r0: usize, rows: usize) -> Self {
        Self::new(
            self.data,
            self.offset + r0 * self.strides[0],
            [rows, self.dims[1]],
            self.strides,
        )
    }
}

/// Elements from a matrix's first to past its last.
pub(crate) fn span(dims: [usize; 2], strides: [usize; 2]) -> usize {
    if dims[0] == 0 || dims[1] == 0 {
        0
    } else {
        (dims[0] - 1) * strides[0] + (dims[1] - 1) * strides[1] + 1
    }
}

/// `c = a b + beta c` for row-major dense `c` `[m, n]`, by [`gemm_block`],
/// a block of rows a thread (for products large enough to share).
pub(crate) fn gemm(c: &mut [f32], a: Mat, b: Mat, beta: f32) {
    let ([m, k], n) = (a.dims, b.dims[1]);
    assert!(
        b.dims[0] == k && c.len() == m * n,
        "matmul of mismatched shapes"
    );
    if m * n == 0 {
        return;
    }
    // Blocks of whole 8-row kernel tiles, one a thread.
    let threads = rayon::current_num_threads().max(1);
    let rows = m.div_ceil(threads).next_multiple_of(8).min(m);
    c.par_chunks_mut(rows * n).enumerate().for_each(|(i, c)| {
        gemm_block(c, a.rows(i * rows, c.len() / n), b, beta);
    });
}

/// [`gemm`] on one thread, by the kernel [`gemm_kernel`] picks.
pub(crate) fn gemm_block(c: &mut [f32], a: Mat, b: Mat, beta: f32) {
    gemm_block_by(gemm_kernel(), c, a, b, beta)
}

/// [`gemm_block`] by `kernel`.
fn gemm_block_by(kernel: GemmKernel, c: &mut [f32], a: Mat, b: Mat, beta: f32) {
    let ([m, k], n) = (a.dims, b.dims[1]);
    debug_assert!(c.len() == m * n);
    if m * n == 0 {
        return;
    }
    if k == 0 {
        let scale = |x: &mut f32| *x = if beta == 0.0 { 0.0 } else { beta * *x };
        return c.iter_mut().for_each(scale);
    }
    let (pa, pb) = (a.data[a.offset..].as_ptr(), b.data[b.offset..].as_ptr());
    // SAFETY: every element of `a` and `b` lies in its storage (checked by
    // `Mat`'s constructors), `c` is `m x n` dense and borrowed mutably, so
    // no operand aliases it.
    unsafe {
        match kernel {
            GemmKernel::Matrixmultiply => matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                pa,
                a.strides[0] as isize,
                a.strides[1] as isize,
                pb,
                b.strides[0] as isize,
                b.strides[1] as isize,
                beta,
                c.as_mut_ptr(),
                n as isize,
                1,
            ),
            // The gemm crate's `alpha` scales the destination, its `beta`
            // the product.
            GemmKernel::Gemm => gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                beta != 0.0,
                pa,
                a.strides[1] as isize,
                a.strides[0] as isize,
                pb,
                b.strides[1] as isize,
                b.strides[0] as isize,
                beta,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            ),
        }
    }
}

/// The single-threaded f32 GEMM kernels [`gemm_block`] can call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum GemmKernel {
    /// `matrixmultiply`'s (AVX2 + FMA at best).
    Matrixmultiply,
    /// The `gemm` crate's, which Burn's backend uses (AVX-512 kernels).
    Gemm,
}

/// The environment variable that overrides [`gemm_kernel`]'s choice
/// (`matrixmultiply` or `gemm`), for side-by-side timings in one build.
pub(crate) const GEMM_KERNEL_VAR: &str = "VITAC_GEMM";

/// The kernel for this process: `gemm`'s where the CPU has AVX-512, whose
/// kernels are twice matrixmultiply's width, else matrixmultiply's, which
/// was the faster of the two on the layers' products on an AVX2 machine
/// (figures of both machines in the README's performance section). Chosen
/// by the CPU, not by timing, so a run's results do not depend on the
/// machine's load.
pub(crate) fn gemm_kernel() -> GemmKernel {
    static KERNEL: std::sync::OnceLock<GemmKernel> = std::sync::OnceLock::new();
    *KERNEL.get_or_init(|| match std::env::var(GEMM_KERNEL_VAR).as_deref() {
        Ok("matrixmultiply") => GemmKernel::Matrixmultiply,
        Ok("gemm") => GemmKernel::Gemm,
        _ if avx512f() => GemmKernel::Gemm,
        _ => GemmKernel::Matrixmultiply,
    })
}

fn avx512f() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `c = a b + beta c` with the inner dimension split among the threads,
/// each part's product summed into `c` in part order: for long reductions
/// (weight gradients), where splitting the rows instead would have every
/// thread pack all of `b`. On weight-gradient shapes (k = 6400-12800, m
/// and n 64-1024, 2 threads) 3-38 % faster than [`gemm`] (README).
pub(crate) fn gemm_split_k(c: &mut [f32], a: Mat, b: Mat, beta: f32) {
    let ([m, k], n) = (a.dims, b.dims[1]);
    assert!(
        b.dims[0] == k && c.len() == m * n,
        "matmul of mismatched shapes"
    );
    let threads = rayon::current_num_threads().max(1);
    let step = k.div_ceil(threads).max(1);
    if threads == 1 || k <= step {
        return gemm_block(c, a, b, beta);
    }
    let part = |t: usize| {
        let (k0, len) = (t * step, step.min(k - t * step));
        (a.cols(k0, len), b.rows(k0, len))
    };
    let (_, rest) = rayon::join(
        || {
            let (a0, b0) = part(0);
            gemm_block(c, a0, b0, beta)
        },
        || {
            (1..k.div_ceil(step))
                .into_par_iter()
                .map(|t| {
                    let (at, bt) = part(t);
                    let mut p = vec![0.0f32; m * n];
                    gemm_block(&mut p, at, bt, 0.0);
                    p
                })
                .collect::<Vec<_>>()
        },
    );
    for p in rest {
        c.iter_mut().zip(&p).for_each(|(c, p)| *c += p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `a b + beta c` by the definition, in f64.
    fn reference(c: &[f32], a: Mat, b: Mat, beta: f32) -> Vec<f32> {
        let ([m, k], n) = (a.dims, b.dims[1]);
        let at =
            |x: &Mat, r: usize, j: usize| x.data[x.offset + r * x.strides[0] + j * x.strides[1]];
        (0..m * n)
            .map(|i| {
                let (r, j) = (i / n, i % n);
                let dot: f64 = (0..k)
                    .map(|l| at(&a, r, l) as f64 * at(&b, l, j) as f64)
                    .sum();
                (dot + beta as f64 * c[i] as f64) as f32
            })
            .collect()
    }

    /// Both kernels, on operands as the layers pass them (dense, a
    /// transposed view, an offset view), with and without accumulating,
    /// and with an empty inner dimension.
    #[test]
    fn both_kernels_equal_the_definition_on_strided_operands() {
        let values = |len: usize, seed: usize| -> Vec<f32> {
            (0..len)
                .map(|i| (((i * 7919 + seed * 104729) % 211) as f32 - 105.0) / 50.0)
                .collect()
        };
        let (m, k, n) = (37, 29, 45);
        let dense_a = values(m * k, 1);
        let a_t = values(k * m, 2); // a stored [k, m]
        let padded_b = values(3 + (k - 1) * (n + 5) + n, 3); // rows of n + 5, from 3
        let b_t = values(n * k, 5); // b stored [n, k]
        for kernel in [GemmKernel::Matrixmultiply, GemmKernel::Gemm] {
            for beta in [0.0, 1.0, 0.5] {
                let cases = [
                    (
                        Mat::dense(&dense_a, [m, k]),
                        Mat::new(&padded_b, 3, [k, n], [n + 5, 1]),
                    ),
                    (Mat::dense(&a_t, [k, m]).t(), Mat::dense(&b_t, [n, k]).t()),
                    (
                        Mat::dense(&dense_a, [m, k]).cols(0, 0),
                        Mat::new(&padded_b, 3, [0, n], [n + 5, 1]),
                    ),
                ];
                for (case, (a, b)) in cases.into_iter().enumerate() {
                    let mut c = values(m * n, 4);
                    let expected = reference(&c, a, b, beta);
                    gemm_block_by(kernel, &mut c, a, b, beta);
                    let worst = c
                        .iter()
                        .zip(&expected)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f32::max);
                    assert!(
                        worst < 1e-4,
                        "{kernel:?}, beta {beta}, case {case}: off by {worst}"
                    );
                }
            }
        }
    }
}
