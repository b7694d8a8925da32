//! A linear layer on a batch of sequences as one matmul of all its rows.
//!
//! Why: Burn folds the leading dimensions of a linear layer's input into
//! the rows only where that brings the product closer to square and the
//! rows are not already a multiple of its 32-row tile; otherwise it runs a
//! batched matmul, one GEMM call per sequence. Time attention's sequences
//! are a clip's 8 frames, so each projection of a TimeSformer or
//! STR-CMFNet block ran as hundreds of 8 x 96 x 96 products (and their
//! backward passes as many more), where one 1280 x 96 x 96 product does the
//! same arithmetic at the kernel's speed. The fold is a view where the
//! input's rows are contiguous and one copy where they are not.

use burn::nn::Linear;
use burn::tensor::Tensor;

/// `layer.forward(x)` with `x` `[..., d_in]` folded to `[rows, d_in]` first:
/// `[..., d_in] -> [..., d_out]`.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    if D <= 2 {
        return layer.forward(x);
    }
    let dims = x.dims();
    let d_in = dims[D - 1];
    let rows = dims[..D - 1].iter().product::<usize>();
    let y = layer.forward(x.reshape([rows, d_in])); // [rows, d_out]
    let mut out = dims;
    out[D - 1] = y.dims()[1];
    y.reshape(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    /// The fold gives Burn's linear layer, on a contiguous input and on a
    /// strided view, with its gradients.
    #[test]
    fn equals_burns_linear_layer() {
        let device = Device::flex().autodiff();
        let layer = LinearConfig::new(6, 5).init(&device);
        let x = Tensor::<4>::random([3, 8, 2, 6], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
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
            for (p, q) in values(ours.clone()).iter().zip(&values(burns.clone())) {
                assert!((p - q).abs() < 1e-5, "{p} vs {q}");
            }
            let (ga, gb) = (
                ours.powi_scalar(2).sum().backward(),
                burns.powi_scalar(2).sum().backward(),
            );
            let diff = (x.grad(&ga).unwrap() - x.grad(&gb).unwrap())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(diff < 1e-4, "input gradient: {diff}");
            let w = |g| layer.weight.val().grad(g).unwrap();
            let diff = (w(&ga) - w(&gb)).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-4, "weight gradient: {diff}");
        }
    }
}
