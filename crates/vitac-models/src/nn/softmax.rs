//! Softmax over the last dimension as one autodiff op on the CPU backend.
//!
//! Why: at inference Burn's CPU backend already runs softmax as one fused,
//! vectorised, multi-threaded pass, but under autodiff Burn composes it from
//! its parts (the row maximum, a subtraction, `exp`, a row sum, a division),
//! each recorded and each differentiated on its own, on every attention map
//! of a training step. Here the forward pass is the backend's fused kernel
//! and the backward pass one sweep per row,
//! `dx_i = y_i (g_i - sum_j g_j y_j)` (the Jacobian of softmax applied to
//! the incoming gradient `g`), keeping only the output `y`.
//!
//! Other backends, other dtypes and other dimensions get Burn's softmax.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::ActivationOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::dense;

/// Softmax of `x` along `dim` (rows sum to 1).
pub fn softmax<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    if dim + 1 == D && x.dtype() == DType::F32 {
        if let Ok(tracked) = x.clone().try_into_primitive::<Autodiff<Flex>>() {
            return Tensor::from_primitive::<Autodiff<Flex>>(softmax_tracked(tracked));
        }
    }
    burn::tensor::activation::softmax(x, dim)
}

fn softmax_tracked(x: FloatTensor<Autodiff<Flex>>) -> FloatTensor<Autodiff<Flex>> {
    #[derive(Debug)]
    struct SoftmaxBackward;

    impl Backward<Flex, 1> for SoftmaxBackward {
        /// The output.
        type State = FlexTensor;

        fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
            let output = ops.state;
            unary::<Flex, _>(ops.parents, ops.node, grads, |grad| {
                softmax_grad(&output, &grad)
            });
        }
    }

    let rank = x.primitive().layout().shape().len();
    let y = <Flex as ActivationOps<Flex>>::softmax(x.primitive().clone(), rank - 1);
    match SoftmaxBackward
        .prepare::<NoCheckpointing>([x.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(y.clone(), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

/// Rows a task: enough work that a thread's start-up is paid for.
const ROWS_PER_TASK: usize = 64;

/// `y * (g - rowsum(g * y))` over the last dimension.
fn softmax_grad(output: &FlexTensor, grad: &FlexTensor) -> FlexTensor {
    let (y, g) = (dense(output), dense(grad));
    let shape = y.layout().shape().clone();
    let row = shape.last().copied().unwrap_or(1).max(1);
    let (ys, gs) = (y.storage::<f32>(), g.storage::<f32>());
    let mut out = vec![0.0f32; ys.len()];
    let chunk = ROWS_PER_TASK * row;
    out.par_chunks_mut(chunk)
        .zip(ys.par_chunks(chunk).zip(gs.par_chunks(chunk)))
        .for_each(|(o, (y, g))| {
            for ((o, y), g) in o.chunks_mut(row).zip(y.chunks(row)).zip(g.chunks(row)) {
                let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
                for ((o, &y), &g) in o.iter_mut().zip(y).zip(g) {
                    *o = y * (g - dot);
                }
            }
        });
    FlexTensor::from_data(TensorData::new(out, shape))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::tensor::{Device, Distribution};

    /// Under autodiff the op gives Burn's softmax and Burn's gradient, for
    /// rows long and short, on a transposed view, with padding-sized (-1e9)
    /// scores as attention masks write them; dims other than the last fall
    /// back to Burn.
    #[test]
    fn equals_burns_softmax_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(2);
        for (shape, masked) in [([3, 2, 7, 100], false), ([5, 4, 9, 3], true)] {
            let mut x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 4.0), &device);
            if masked {
                let keep = Tensor::<4>::random(shape, Distribution::Uniform(0.0, 1.0), &device)
                    .lower_elem(0.7)
                    .float();
                // Key 0 always kept, the rest masked at random.
                let first = Tensor::<4>::ones([shape[0], shape[1], shape[2], 1], &device);
                let rest = keep.narrow(3, 1, shape[3] - 1);
                let keep = Tensor::cat(vec![first, rest], 3);
                x = x + (keep - 1.0).mul_scalar(1e9);
            }
            let x = x.require_grad();
            let probe = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
            for view in [false, true] {
                // Each pass its own graph: a backward pass consumes the nodes it ran.
                let input = || {
                    if view {
                        x.clone().swap_dims(1, 2)
                    } else {
                        x.clone()
                    }
                };
                let probe = if view {
                    probe.clone().swap_dims(1, 2)
                } else {
                    probe.clone()
                };
                let ours = softmax(input(), 3);
                let burns = burn::tensor::activation::softmax(input(), 3);
                let (a, b) = (values(ours.clone()), values(burns.clone()));
                for (p, q) in a.iter().zip(&b) {
                    assert!((p - q).abs() < 1e-6, "value {p} vs {q}");
                }
                let ga = x.grad(&(ours * probe.clone()).sum().backward()).unwrap();
                let gb = x.grad(&(burns * probe).sum().backward()).unwrap();
                let diff = (ga.clone() - gb).abs().max().into_scalar::<f32>();
                let scale = ga.abs().max().into_scalar::<f32>();
                assert!(
                    scale > 1e-3 && diff < 1e-5 * scale.max(1.0),
                    "{shape:?}: {diff}"
                );
            }
        }
        let x = Tensor::<3>::random([2, 5, 3], Distribution::Normal(0.0, 1.0), &device);
        let sums = softmax(x, 1).sum_dim(1);
        for s in values(sums) {
            assert!((s - 1.0).abs() < 1e-6);
        }
    }
}
