//! A linear layer on a batch of sequences as one matmul of all its rows,
//! and on the CPU backend as one op with its own backward pass.
//!
//! Why the fold: Burn folds the leading dimensions of a linear layer's
//! input into the rows only where that brings the product closer to square
//! and the rows are not already a multiple of its 32-row tile; otherwise it
//! runs a batched matmul, one GEMM call per sequence. Time attention's
//! sequences are a clip's 8 frames, so each projection of a TimeSformer or
//! STR-CMFNet block ran as hundreds of 8 x 96 x 96 products (and their
//! backward passes as many more), where one 1280 x 96 x 96 product does the
//! same arithmetic at the kernel's speed. The fold is a view where the
//! input's rows are contiguous and one copy where they are not.
//!
//! Why the op: on the CPU backend, `Y = X W + b` is one GEMM call onto rows
//! prefilled with the bias (no separate pass adding it), and the backward
//! pass `dX = dY W^T`, `dW = X^T dY`, `db = sum_rows dY` reads its operands
//! where they lie, by strides. Its GEMM is `cpu::gemm`, its rows split
//! among the pool's threads (the weight gradient's long reduction split
//! instead, `cpu::gemm_split_k`), each part by the kernel `cpu::gemm_kernel`
//! picks for the CPU: `matrixmultiply`'s on AVX2, the `gemm` crate's (Burn's
//! own) on AVX-512 (README's performance section).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::Linear;
use burn::tensor::{DType, Tensor, TensorData};

use crate::cpu::{dense, gemm, gemm_split_k, non_negative, record, Mat};

/// `layer.forward(x)` with `x` `[..., d_in]` folded to `[rows, d_in]` first:
/// `[..., d_in] -> [..., d_out]`.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    if D <= 1 {
        return layer.forward(x);
    }
    let dims = x.dims();
    let d_in = dims[D - 1];
    let rows = dims[..D - 1].iter().product::<usize>();
    let y = linear_rows(layer, x.reshape([rows, d_in])); // [rows, d_out]
    let mut out = dims;
    out[D - 1] = y.dims()[1];
    y.reshape(out)
}

/// `[rows, d_in] -> [rows, d_out]`: this module's op on the CPU backend in
/// f32 (with or without autodiff), else Burn's layer.
fn linear_rows(layer: &Linear, x: Tensor<2>) -> Tensor<2> {
    let w = layer.weight.val();
    let b = layer.bias.as_ref().map(|b| b.val());
    let f32s = x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && b.as_ref().is_none_or(|b| b.dtype() == DType::F32);
    if f32s {
        if let Some(y) = tracked(&x, &w, b.as_ref()) {
            return y;
        }
        if let (Ok(xp), Ok(wp)) = (
            x.clone().try_into_primitive::<Flex>(),
            w.clone().try_into_primitive::<Flex>(),
        ) {
            let bp = b.clone().map(|b| b.try_into_primitive::<Flex>());
            let (xp, wp) = (non_negative(&xp), non_negative(&wp));
            match bp {
                None => return Tensor::from_primitive::<Flex>(forward(&xp, &wp, None)),
                Some(Ok(bp)) => {
                    return Tensor::from_primitive::<Flex>(forward(&xp, &wp, Some(&bp)))
                }
                Some(Err(_)) => {}
            }
        }
    }
    layer.forward(x)
}

/// The op under `Autodiff<Flex>`; `None` on other backends.
fn tracked(x: &Tensor<2>, w: &Tensor<2>, b: Option<&Tensor<1>>) -> Option<Tensor<2>> {
    let xp = x.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let wp = w.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let bp = match b {
        Some(b) => Some(b.clone().try_into_primitive::<Autodiff<Flex>>().ok()?),
        None => None,
    };
    let state = (non_negative(xp.primitive()), non_negative(wp.primitive()));
    let y = forward(&state.0, &state.1, bp.as_ref().map(|b| b.primitive()));
    let y = match bp {
        Some(bp) => record(LinearBackward, [xp.node(), wp.node(), bp.node()], state, y),
        None => record(LinearBackward, [xp.node(), wp.node()], state, y),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex>>(y))
}

/// Parents: the input, the weight and (N = 3) the bias.
#[derive(Debug)]
struct LinearBackward;

impl<const N: usize> Backward<Flex, N> for LinearBackward {
    /// The input `[rows, d_in]` and the weight `[d_in, d_out]`, as they lie
    /// ([`non_negative`]).
    type State = (FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = dense(&grads.consume::<Flex>(&ops.node)); // dY [rows, d_out]
        let (x, w) = &ops.state;
        let (xv, wv, dy) = (Mat::of(x), Mat::of(w), Mat::of(&grad));
        let [rows, d_in] = xv.dims;
        let d_out = wv.dims[1];
        let mut parents = ops.parents.into_iter();
        if let Some(Some(node)) = parents.next() {
            let mut dx = vec![0.0f32; rows * d_in];
            gemm(&mut dx, dy, wv.t(), 0.0); // dY W^T
            grads.register::<Flex>(node.id, tensor(dx, [rows, d_in]));
        }
        if let Some(Some(node)) = parents.next() {
            let mut dw = vec![0.0f32; d_in * d_out];
            if rows >= 2 * d_in.max(d_out) {
                gemm_split_k(&mut dw, xv.t(), dy, 0.0); // X^T dY
            } else {
                gemm(&mut dw, xv.t(), dy, 0.0);
            }
            grads.register::<Flex>(node.id, tensor(dw, [d_in, d_out]));
        }
        if let Some(Some(node)) = parents.next() {
            let mut db = vec![0.0f32; d_out];
            for row in grad.storage::<f32>().chunks_exact(d_out.max(1)).take(rows) {
                for (s, &g) in db.iter_mut().zip(row) {
                    *s += g;
                }
            }
            grads.register::<Flex>(node.id, tensor(db, [d_out]));
        }
    }
}

fn tensor<const D: usize>(values: Vec<f32>, dims: [usize; D]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, dims))
}

/// `X W + b` `[rows, d_out]`: the bias prefilled, then one GEMM call.
fn forward(x: &FlexTensor, w: &FlexTensor, b: Option<&FlexTensor>) -> FlexTensor {
    let (xv, wv) = (Mat::of(x), Mat::of(w));
    let (rows, d_out) = (xv.dims[0], wv.dims[1]);
    let (mut y, beta) = match b {
        Some(b) => {
            let b = dense(b);
            let bias = &b.storage::<f32>()[..d_out];
            let mut y = Vec::with_capacity(rows * d_out);
            for _ in 0..rows {
                y.extend_from_slice(bias);
            }
            (y, 1.0)
        }
        None => (vec![0.0f32; rows * d_out], 0.0),
    };
    gemm(&mut y, xv, wv, beta);
    tensor(y, [rows, d_out])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    /// The op gives Burn's linear layer, on a contiguous input and on a
    /// strided view, with and without a bias, in value and in its input,
    /// weight and bias gradients, and without autodiff.
    #[test]
    fn equals_burns_linear_layer() {
        let flex = Device::flex();
        let device = flex.clone().autodiff();
        let x = Tensor::<4>::random([3, 8, 2, 6], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let close = |a: Vec<f32>, b: Vec<f32>| {
            assert_eq!(a.len(), b.len());
            for (p, q) in a.iter().zip(&b) {
                // Relative: sums of 48 products reach 40 here.
                assert!((p - q).abs() < 1e-5 * q.abs().max(1.0), "{p} vs {q}");
            }
        };
        for bias in [true, false] {
            let layer = LinearConfig::new(6, 21).with_bias(bias).init(&device);
            for view in [false, true] {
                let input = || {
                    if view {
                        x.clone().swap_dims(1, 2)
                    } else {
                        x.clone()
                    }
                };
                let (ours, burns) = (linear(&layer, input()), layer.forward(input()));
                assert_eq!(ours.dims(), burns.dims());
                close(values(ours.clone()), values(burns.clone()));
                let plain_layer = LinearConfig::new(6, 21).with_bias(bias).init(&flex);
                let plain = input().inner();
                close(
                    values(linear(&plain_layer, plain.clone())),
                    values(plain_layer.forward(plain)),
                );
                let (ga, gb) = (
                    ours.powi_scalar(2).sum().backward(),
                    burns.powi_scalar(2).sum().backward(),
                );
                let grad = |t: &Tensor<4>, g| values(t.grad(g).expect("a gradient"));
                close(grad(&x, &ga), grad(&x, &gb));
                let w = |g| values(layer.weight.val().grad(g).expect("a weight gradient"));
                close(w(&ga), w(&gb));
                if let Some(b) = &layer.bias {
                    let b = |g| values(b.val().grad(g).expect("a bias gradient"));
                    close(b(&ga), b(&gb));
                }
            }
        }
    }
}
