//! Layer normalisation over the last dimension as one op with its own
//! backward pass on the CPU backend.
//!
//! Why: under autodiff the backend composes a layer norm from about ten
//! recorded ops (mean, centring, variance, square root, division, the
//! affine map), each a pass over the tokens with its own backward pass; a
//! pre-norm transformer block normalises its tokens three times. Here the
//! forward pass is one sweep a row, keeping each row's mean and inverse
//! deviation, and the backward pass one more:
//! `dx = rstd (g - mean(g) - x^ mean(g x^))` with `g = dy gamma`,
//! `dgamma = sum dy x^`, `dbeta = sum dy` (`x^` the normalised row). At
//! inference the backend's fused kernel runs, as before.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::LayerNorm;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::{dense, record};

/// Rows a task normalises (a fixed size, so the parameter gradients' sums
/// do not depend on the thread count).
const ROWS_PER_TASK: usize = 64;

/// `norm.forward(x)` for `x` `[..., d]`: the op under `Autodiff<Flex>` in
/// f32, else Burn's layer.
pub fn layer_norm<const D: usize>(norm: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let gamma = norm.gamma.val();
    let beta = norm.beta.as_ref().map(|b| b.val());
    let f32s = x.dtype() == DType::F32
        && gamma.dtype() == DType::F32
        && beta.as_ref().is_none_or(|b| b.dtype() == DType::F32);
    if f32s {
        if let Some(y) = tracked(&x, (&gamma, beta.as_ref()), norm) {
            return y;
        }
    }
    norm.forward(x)
}

/// The layer's epsilon, which Burn keeps private but shows in the module's
/// display (`LayerNorm {d_model: 6, epsilon: 0.00001, ...}`); `None` if
/// that ever changes, and the layer then runs Burn's path.
fn epsilon(norm: &LayerNorm) -> Option<f64> {
    let shown = norm.to_string();
    let after = shown.split("epsilon: ").nth(1)?;
    after.split([',', '}']).next()?.trim().parse().ok()
}

/// The op under `Autodiff<Flex>` where the layer's epsilon can be read;
/// `None` otherwise.
fn tracked<const D: usize>(
    x: &Tensor<D>,
    (gamma, beta): (&Tensor<1>, Option<&Tensor<1>>),
    norm: &LayerNorm,
) -> Option<Tensor<D>> {
    let xp = x.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let epsilon = epsilon(norm)? as f32;
    let gp = gamma.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let bp = match beta {
        Some(b) => Some(b.clone().try_into_primitive::<Autodiff<Flex>>().ok()?),
        None => None,
    };
    let xd = dense(xp.primitive());
    let gd = dense(gp.primitive());
    let bd = bp.as_ref().map(|b| dense(b.primitive()));
    let (y, stats) = forward(&xd, &gd, bd.as_ref(), epsilon);
    let state = State {
        x: xd,
        gamma: gd,
        stats,
    };
    let y = match bp {
        Some(bp) => record(
            LayerNormBackward,
            [xp.node(), gp.node(), bp.node()],
            state,
            y,
        ),
        None => record(LayerNormBackward, [xp.node(), gp.node()], state, y),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex>>(y))
}

/// What the backward pass reads: the dense input, gamma, and each row's
/// `(mean, 1 / sqrt(var + eps))`.
#[derive(Debug, Clone)]
struct State {
    x: FlexTensor,
    gamma: FlexTensor,
    stats: Vec<(f32, f32)>,
}

/// Parents: the input, gamma and (N = 3) beta.
#[derive(Debug)]
struct LayerNormBackward;

impl<const N: usize> Backward<Flex, N> for LayerNormBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = dense(&grads.consume::<Flex>(&ops.node));
        let State { x, gamma, stats } = &ops.state;
        let shape = x.layout().shape().clone();
        let (dx, dgamma, dbeta) = backward(x, gamma, stats, &grad);
        let mut parents = ops.parents.into_iter();
        let d = dgamma.len();
        if let Some(Some(node)) = parents.next() {
            let t = FlexTensor::from_data(TensorData::new(dx, shape.clone()));
            grads.register::<Flex>(node.id, t);
        }
        if let Some(Some(node)) = parents.next() {
            grads.register::<Flex>(node.id, FlexTensor::from_data(TensorData::new(dgamma, [d])));
        }
        if let Some(Some(node)) = parents.next() {
            grads.register::<Flex>(node.id, FlexTensor::from_data(TensorData::new(dbeta, [d])));
        }
    }
}

/// `y` (the shape of `x`) and each row's `(mean, rstd)`.
fn forward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: Option<&FlexTensor>,
    epsilon: f32,
) -> (FlexTensor, Vec<(f32, f32)>) {
    let shape = x.layout().shape().clone();
    let xs = x.storage::<f32>();
    let g = gamma.storage::<f32>();
    let d = g.len().max(1);
    let b = beta.map(|b| b.storage::<f32>());
    let rows = xs.len() / d;
    let mut y = vec![0.0f32; rows * d];
    let mut stats = vec![(0.0f32, 0.0f32); rows];
    y.par_chunks_mut(ROWS_PER_TASK * d)
        .zip(stats.par_chunks_mut(ROWS_PER_TASK))
        .enumerate()
        .for_each(|(task, (y, stats))| {
            let x = &xs[task * ROWS_PER_TASK * d..];
            for ((yr, xr), st) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(stats) {
                let mean = lane_sum(xr, xr, |v, _| v) / d as f32;
                let var = lane_sum(xr, xr, |v, _| (v - mean) * (v - mean)) / d as f32;
                let rstd = 1.0 / (var + epsilon).sqrt();
                *st = (mean, rstd);
                let normed = yr.iter_mut().zip(xr).zip(g);
                match b {
                    Some(b) => normed
                        .zip(b)
                        .for_each(|(((o, &v), &gi), &bi)| *o = (v - mean) * rstd * gi + bi),
                    None => normed.for_each(|((o, &v), &gi)| *o = (v - mean) * rstd * gi),
                }
            }
        });
    (FlexTensor::from_data(TensorData::new(y, shape)), stats)
}

/// `(dx, dgamma, dbeta)` from the output gradient `grad`.
fn backward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    stats: &[(f32, f32)],
    grad: &FlexTensor,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let xs = x.storage::<f32>();
    let dy = grad.storage::<f32>();
    let g = gamma.storage::<f32>();
    let d = g.len().max(1);
    let mut dx = vec![0.0f32; xs.len()];
    // Each task's partial parameter gradients, summed in task order.
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
        .par_chunks_mut(ROWS_PER_TASK * d)
        .zip(stats.par_chunks(ROWS_PER_TASK))
        .enumerate()
        .map(|(task, (dx, stats))| {
            let at = task * ROWS_PER_TASK * d;
            let (x, dy) = (&xs[at..], &dy[at..]);
            let (mut dgamma, mut dbeta) = (vec![0.0f32; d], vec![0.0f32; d]);
            let mut gs_row = vec![0.0f32; d];
            let rows = dx
                .chunks_exact_mut(d)
                .zip(x.chunks_exact(d))
                .zip(dy.chunks_exact(d));
            for (((dxr, xr), dyr), &(mean, rstd)) in rows.zip(stats) {
                // g = dy gamma; x^ = (x - mean) rstd.
                for (((dg, db), &dy), &x) in dgamma.iter_mut().zip(&mut dbeta).zip(dyr).zip(xr) {
                    *dg += dy * (x - mean) * rstd;
                    *db += dy;
                }
                let gs = dyr.iter().zip(g).map(|(dy, g)| dy * g);
                gs_row.iter_mut().zip(gs).for_each(|(o, v)| *o = v);
                let mean_g = lane_sum(&gs_row, &gs_row, |gi, _| gi) / d as f32;
                let mean_gx = lane_sum(&gs_row, xr, |gi, x| gi * (x - mean) * rstd) / d as f32;
                for ((o, &gi), &x) in dxr.iter_mut().zip(&gs_row).zip(xr) {
                    *o = rstd * (gi - mean_g - (x - mean) * rstd * mean_gx);
                }
            }
            (dgamma, dbeta)
        })
        .collect();
    let (mut dgamma, mut dbeta) = (vec![0.0f32; d], vec![0.0f32; d]);
    for (pg, pb) in partials {
        for i in 0..d {
            dgamma[i] += pg[i];
            dbeta[i] += pb[i];
        }
    }
    (dx, dgamma, dbeta)
}

/// The sum of `f(a_i, b_i)` in eight interleaved partial sums, one a vector
/// lane (a single running sum is one dependent add a value, and the
/// compiler may not reorder float sums itself).
#[inline(always)]
fn lane_sum(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    const LANES: usize = 8;
    let mut acc = [0.0f32; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(&x, &y)| f(x, y))
        .sum();
    for (ca, cb) in ac.zip(bc) {
        for j in 0..LANES {
            acc[j] += f(ca[j], cb[j]);
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::module::Param;
    use burn::nn::LayerNormConfig;
    use burn::tensor::{Device, Distribution};

    /// The op gives Burn's layer norm in value and in the input, gamma and
    /// beta gradients: rows of a width off the vector lanes, a strided
    /// input, more rows than one task takes, a trained-looking gamma and
    /// beta, a norm without beta, and the layer's own epsilon.
    #[test]
    fn equals_burns_layer_norm_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(5);
        for (dims, bias) in [([3, 50, 13], true), ([2, 7, 24], false)] {
            let epsilon = if bias { 1e-5 } else { 0.5 };
            let mut norm = LayerNormConfig::new(dims[2])
                .with_epsilon(epsilon)
                .init(&device);
            assert_eq!(super::epsilon(&norm), Some(epsilon));
            if !bias {
                norm.beta = None;
            }
            let gamma = Tensor::<1>::random([dims[2]], Distribution::Normal(1.0, 0.5), &device);
            norm.gamma = Param::from_tensor(gamma);
            let x = Tensor::<3>::random(
                [dims[1], dims[0], dims[2]],
                Distribution::Normal(1.0, 2.0),
                &device,
            )
            .require_grad();
            let input = || x.clone().swap_dims(0, 1); // [d0, d1, d2], strided
            let (ours, burns) = (layer_norm(&norm, input()), norm.forward(input()));
            let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
                assert_eq!(a.len(), b.len());
                for (p, q) in a.iter().zip(&b) {
                    assert!((p - q).abs() < 1e-4, "{what}: {p} vs {q}");
                }
            };
            close(values(ours.clone()), values(burns.clone()), "value");
            let probe = Tensor::<3>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (burns * probe).sum().backward();
            close(
                values(x.grad(&ga).expect("dx")),
                values(x.grad(&gb).expect("dx")),
                "dx",
            );
            let g = |gr| values(norm.gamma.val().grad(gr).expect("dgamma"));
            close(g(&ga), g(&gb), "dgamma");
            if let Some(beta) = &norm.beta {
                let b = |gr| values(beta.val().grad(gr).expect("dbeta"));
                close(b(&ga), b(&gb), "dbeta");
            }
        }
    }
}
