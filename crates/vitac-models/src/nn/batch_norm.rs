//! Batch normalisation in training as one op with its own backward pass on
//! the CPU backend.
//!
//! Why: Burn's backend composes `batch_norm_train` and its backward pass
//! from tensor ops: channel-first copies (`swap_dims`) for the statistics,
//! and centring, scaling and the gradient's corrections as broadcast ops,
//! which the CPU backend runs one `[H W]` run of a channel at a time, a
//! short run on the ResNet encoders' small maps (7 x 7 to 56 x 56). Here each
//! channel's statistics are one task over its `B` runs, the output one pass,
//! and the backward pass
//! `dx = gamma rstd (dy - mean(dy) - x^ mean(dy x^))`,
//! `dgamma = sum dy x^`, `dbeta = sum dy` (`x^` the normalised input, sums
//! over the batch and the positions) two more. The running statistics are
//! updated as Burn's layer updates them (biased variance, `momentum`).
//! Inference, a frozen layer and other backends run Burn's layer.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::BatchNorm;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::{dense, record};

/// `bn.forward(x)` for `x` `[B, C, ...]`: the op where Burn's layer would
/// take its training path on `Autodiff<Flex>` in f32, else Burn's layer.
pub fn batch_norm<const D: usize>(bn: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    if training && D >= 2 && x.dtype() == DType::F32 && bn.gamma.val().dtype() == DType::F32 {
        if let Some(y) = tracked(bn, &x) {
            return y;
        }
    }
    bn.forward(x)
}

fn tracked<const D: usize>(bn: &BatchNorm, x: &Tensor<D>) -> Option<Tensor<D>> {
    let xp = x.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let gp = bn.gamma.val().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let bp = bn.beta.val().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let xd = dense(xp.primitive());
    let (gd, bd) = (dense(gp.primitive()), dense(bp.primitive()));
    let shape = Runs::of(&xd);
    let stats = statistics(xd.storage::<f32>(), shape, bn.epsilon);
    let y = normalise(
        &xd,
        shape,
        &stats,
        (gd.storage::<f32>(), bd.storage::<f32>()),
    );
    update_running(bn, &stats, shape, &x.device());
    let state = State {
        x: xd,
        gamma: gd,
        stats,
    };
    let y = record(
        BatchNormBackward,
        [xp.node(), gp.node(), bp.node()],
        state,
        y,
    );
    Some(Tensor::from_primitive::<Autodiff<Flex>>(y))
}

/// `[B, C, S]`: the input as `B C` runs of `S` positions, channel `c`'s
/// values in runs `b C + c`.
#[derive(Debug, Clone, Copy)]
struct Runs {
    batch: usize,
    channels: usize,
    positions: usize,
}

impl Runs {
    fn of(x: &FlexTensor) -> Self {
        let dims = x.layout().shape().to_vec();
        Runs {
            batch: dims[0],
            channels: dims[1],
            positions: dims[2..].iter().product(),
        }
    }

    /// Values a channel's statistics average.
    fn per_channel(&self) -> usize {
        self.batch * self.positions
    }

    /// Channel `c`'s runs in `values`.
    fn channel<'a>(&self, values: &'a [f32], c: usize) -> impl Iterator<Item = &'a [f32]> + 'a {
        let (s, channels) = (self.positions, self.channels);
        (0..self.batch).map(move |b| &values[(b * channels + c) * s..][..s])
    }
}

/// A channel's batch mean, biased variance and `1 / sqrt(var + eps)`.
#[derive(Debug, Clone, Copy)]
struct Moments {
    mean: f32,
    var: f32,
    rstd: f32,
}

/// Each channel's moments, two passes over its runs (the mean, then the
/// centred squares, as Burn's composition computes them), summed in f64.
fn statistics(x: &[f32], shape: Runs, epsilon: f64) -> Vec<Moments> {
    let n = shape.per_channel().max(1) as f64;
    (0..shape.channels)
        .into_par_iter()
        .map(|c| {
            let sum: f64 = shape.channel(x, c).map(lane_sum).sum();
            let mean = (sum / n) as f32;
            let squares: f64 = shape
                .channel(x, c)
                .map(|run| lane_sum_map(run, |v| (v - mean) * (v - mean)))
                .sum();
            let var = squares / n;
            Moments {
                mean,
                var: var as f32,
                rstd: (1.0 / (var + epsilon).sqrt()) as f32,
            }
        })
        .collect()
}

/// Sum of a run in eight lane-wise partial sums (so the loop vectorises),
/// in f64.
fn lane_sum(run: &[f32]) -> f64 {
    lane_sum_map(run, |v| v)
}

fn lane_sum_map(run: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let (chunks, rest) = run.as_chunks::<8>();
    let mut lanes = [0.0f64; 8];
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f(v) as f64;
        }
    }
    lanes.iter().sum::<f64>() + rest.iter().map(|&v| f(v) as f64).sum::<f64>()
}

/// `y = (x - mean) rstd gamma + beta`, one task a run.
fn normalise(
    x: &FlexTensor,
    shape: Runs,
    stats: &[Moments],
    (g, b): (&[f32], &[f32]),
) -> FlexTensor {
    let xs = x.storage::<f32>();
    let s = shape.positions.max(1);
    let mut y = vec![0.0f32; xs.len()];
    y.par_chunks_mut(s).enumerate().for_each(|(run, out)| {
        let c = run % shape.channels;
        let scale = stats[c].rstd * g[c];
        let shift = b[c] - stats[c].mean * scale;
        let len = out.len();
        for (o, &v) in out.iter_mut().zip(&xs[run * s..][..len]) {
            *o = v * scale + shift;
        }
    });
    FlexTensor::from_data(TensorData::new(y, x.layout().shape().clone()))
}

/// `running = (1 - momentum) running + momentum batch`, the mean and the
/// biased variance, as Burn's layer does in training.
fn update_running(bn: &BatchNorm, stats: &[Moments], shape: Runs, device: &burn::tensor::Device) {
    let c = shape.channels;
    let column = |f: fn(&Moments) -> f32| {
        Tensor::<1>::from_data(
            TensorData::new(stats.iter().map(f).collect::<Vec<_>>(), [c]),
            device,
        )
    };
    let m = bn.momentum;
    let mean = bn.running_mean.value_sync().to_device(device) * (1.0 - m) + column(|s| s.mean) * m;
    let var = bn.running_var.value_sync().to_device(device) * (1.0 - m) + column(|s| s.var) * m;
    bn.running_mean.update(mean.detach());
    bn.running_var.update(var.detach());
}

/// What the backward pass reads: the dense input, gamma and each
/// channel's moments.
#[derive(Debug, Clone)]
struct State {
    x: FlexTensor,
    gamma: FlexTensor,
    stats: Vec<Moments>,
}

/// Parents: the input, gamma and beta.
#[derive(Debug)]
struct BatchNormBackward;

impl Backward<Flex, 3> for BatchNormBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = dense(&grads.consume::<Flex>(&ops.node));
        let State { x, gamma, stats } = &ops.state;
        let shape = Runs::of(x);
        let (xs, dy) = (x.storage::<f32>(), grad.storage::<f32>());
        // Per channel: sum dy and sum dy x^.
        let sums: Vec<(f64, f64)> = (0..shape.channels)
            .into_par_iter()
            .map(|c| {
                let Moments { mean, rstd, .. } = stats[c];
                shape
                    .channel(xs, c)
                    .zip(shape.channel(dy, c))
                    .map(|(xr, gr)| {
                        let dot: f32 = xr
                            .iter()
                            .zip(gr)
                            .map(|(&v, &g)| g * (v - mean) * rstd)
                            .sum();
                        (lane_sum(gr), dot as f64)
                    })
                    .fold((0.0, 0.0), |(a, b), (p, q)| (a + p, b + q))
            })
            .collect();
        let [node_x, node_gamma, node_beta] = ops.parents;
        let c = shape.channels;
        if let Some(node) = node_x {
            let g = gamma.storage::<f32>();
            let n = shape.per_channel().max(1) as f64;
            let s = shape.positions.max(1);
            let mut dx = vec![0.0f32; xs.len()];
            dx.par_chunks_mut(s).enumerate().for_each(|(run, out)| {
                let ch = run % c;
                let Moments { mean, rstd, .. } = stats[ch];
                let (mean_dy, mean_dy_xhat) = ((sums[ch].0 / n) as f32, (sums[ch].1 / n) as f32);
                let scale = g[ch] * rstd;
                let len = out.len();
                let (xr, gr) = (&xs[run * s..][..len], &dy[run * s..][..len]);
                for ((o, &v), &d) in out.iter_mut().zip(xr).zip(gr) {
                    let xhat = (v - mean) * rstd;
                    *o = scale * (d - mean_dy - xhat * mean_dy_xhat);
                }
            });
            let t = FlexTensor::from_data(TensorData::new(dx, x.layout().shape().clone()));
            grads.register::<Flex>(node.id, t);
        }
        let column = |f: fn(&(f64, f64)) -> f64| {
            let v: Vec<f32> = sums.iter().map(|s| f(s) as f32).collect();
            FlexTensor::from_data(TensorData::new(v, [c]))
        };
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, column(|s| s.1));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, column(|s| s.0));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::module::Param;
    use burn::nn::BatchNormConfig;
    use burn::tensor::{Device, Distribution};

    fn close(a: Vec<f32>, b: Vec<f32>, what: &str) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-4, "{what}: {p} vs {q}");
        }
    }

    /// Equal to Burn's layer in output, in the gradients of the input,
    /// gamma and beta, and in the running statistics after two steps: on
    /// maps given as a strided view and on `[B, C]` features, with a
    /// trained-looking gamma and beta and a loss weighting each value
    /// differently (so every term of the input gradient counts).
    #[test]
    fn equals_burns_layer_in_value_gradient_and_running_statistics() {
        let device = Device::flex().autodiff();
        device.seed(7);
        for dims in [vec![3, 5, 4, 6], vec![6, 7]] {
            let c = dims[1];
            let random = |d: Distribution| Param::from_tensor(Tensor::<1>::random([c], d, &device));
            let (gamma, beta) = (
                random(Distribution::Normal(1.0, 0.5)),
                random(Distribution::Normal(0.0, 0.5)),
            );
            let layer = || BatchNorm {
                gamma: gamma.clone(),
                beta: beta.clone(),
                ..BatchNormConfig::new(c).with_momentum(0.3).init(&device)
            };
            let (ours, burns) = (layer(), layer());
            for step in 0..2 {
                let n: usize = dims.iter().product();
                let flat = Tensor::<1>::random([n], Distribution::Normal(0.5, 2.0), &device)
                    .require_grad();
                let probe = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), &device);
                let forward = |bn: &BatchNorm, fused: bool| -> Tensor<1> {
                    if dims.len() == 4 {
                        // [B, C, W, H] read as a view of [B, C, H, W].
                        let x = flat
                            .clone()
                            .reshape([dims[0], dims[1], dims[3], dims[2]])
                            .swap_dims(2, 3);
                        let y = if fused {
                            batch_norm(bn, x)
                        } else {
                            bn.forward(x)
                        };
                        y.reshape([n])
                    } else {
                        let x = flat.clone().reshape([dims[0], dims[1]]);
                        let y = if fused {
                            batch_norm(bn, x)
                        } else {
                            bn.forward(x)
                        };
                        y.reshape([n])
                    }
                };
                let (y, y0) = (forward(&ours, true), forward(&burns, false));
                let what = |w: &str| format!("{dims:?}, step {step}: {w}");
                close(values(y.clone()), values(y0.clone()), &what("value"));
                let ga = (y * probe.clone()).sum().backward();
                let gb = (y0 * probe).sum().backward();
                close(
                    values(flat.grad(&ga).expect("dx")),
                    values(flat.grad(&gb).expect("dx")),
                    &what("dx"),
                );
                let g = |gr| values(gamma.val().grad(gr).expect("dgamma"));
                close(g(&ga), g(&gb), &what("dgamma"));
                let b = |gr| values(beta.val().grad(gr).expect("dbeta"));
                close(b(&ga), b(&gb), &what("dbeta"));
            }
            let running = |bn: &BatchNorm| {
                let (m, v) = (bn.running_mean.value_sync(), bn.running_var.value_sync());
                [values(m), values(v)].concat()
            };
            close(
                running(&ours),
                running(&burns),
                &format!("{dims:?}: running statistics"),
            );
        }
    }
}
