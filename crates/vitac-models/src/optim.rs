//! AdamW (Loshchilov & Hutter, ICLR 2019) as one pass over each parameter on
//! the CPU backend, computing exactly what Burn's `AdamW` computes. It lives
//! beside the models' CPU kernels (built optimised in every profile); the
//! training engine builds it.
//!
//! Why: Burn's AdamW updates a parameter in about a dozen tensor ops (two
//! moment updates, two bias corrections, a square root, a division, the
//! decay and the step), each a single-threaded pass over the parameter; over
//! the paper-size STR-CMFNet's 27 M parameters that was 4 % of a training
//! step. Here the same arithmetic, in the same order, runs once per element,
//! in parallel chunks. The state is Burn's own `AdamWState`, so checkpoints
//! written with either optimizer resume with the other; other backends and
//! dtypes, and AMSGrad, use Burn's AdamW.

use rayon::prelude::*;

use crate::cpu::dense;
use burn::backend::flex::FlexTensor;
use burn::backend::Flex;
use burn::optim::{AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, Optimizer};
use burn::tensor::{DType, Device, Tensor, TensorData};

/// Burn's AdamW defaults but for the weight decay (beta 0.9 / 0.999,
/// epsilon 1e-5, as `AdamWConfig::new()`).
#[derive(Clone)]
pub struct FusedAdamW {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
    /// Where the fused pass does not apply.
    fallback: AdamW,
}

impl FusedAdamW {
    pub fn new(weight_decay: f32) -> Self {
        let config = AdamWConfig::new().with_weight_decay(weight_decay);
        FusedAdamW {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-5,
            weight_decay,
            fallback: config.build(),
        }
    }
}

/// Elements a task.
const CHUNK: usize = 1 << 15;

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let moments = state
            .as_ref()
            .map(|s| (s.momentum.moment_1.clone(), s.momentum.moment_2.clone()));
        let amsgrad = state
            .as_ref()
            .is_some_and(|s| s.momentum.max_moment_2.is_some());
        let flex = |t: &Tensor<D>| {
            (t.dtype() == DType::F32)
                .then(|| t.clone().try_into_primitive::<Flex>().ok())
                .flatten()
        };
        let inputs = (
            flex(&tensor),
            flex(&grad),
            moments.as_ref().map(|(m, v)| (flex(m), flex(v))),
        );
        let (param, g, moments) = match inputs {
            (Some(p), Some(g), None) if !amsgrad => (p, g, None),
            (Some(p), Some(g), Some((Some(m), Some(v)))) if !amsgrad => (p, g, Some((m, v))),
            _ => return self.fallback.step(lr, tensor, grad, state),
        };
        let time = state.as_ref().map_or(1, |s| s.momentum.time + 1);
        let shape = param.layout().shape().clone();
        let (param, g) = (dense(&param), dense(&g));
        let moments = moments.map(|(m, v)| (dense(&m), dense(&v)));
        let n = param.storage::<f32>().len();
        let (mut p_out, mut m_out, mut v_out) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
        let step = Step {
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            epsilon: self.epsilon,
            // As Burn: corrections in f32, the decay rate in f64, scalars
            // rounded to f32 where they meet the tensors.
            correction_1: 1f32 - self.beta_1.powi(time as i32),
            correction_2: 1f32 - self.beta_2.powi(time as i32),
            keep: (1.0 - lr * self.weight_decay as f64) as f32,
            lr: lr as f32,
        };
        let (p, gs) = (param.storage::<f32>(), g.storage::<f32>());
        let mv = moments
            .as_ref()
            .map(|(m, v)| (m.storage::<f32>(), v.storage::<f32>()));
        p_out
            .par_chunks_mut(CHUNK)
            .zip(m_out.par_chunks_mut(CHUNK))
            .zip(v_out.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(i, ((po, mo), vo))| {
                let span = i * CHUNK..i * CHUNK + po.len();
                let previous = mv.map(|(m, v)| (&m[span.clone()], &v[span.clone()]));
                step.run((&p[span.clone()], &gs[span], previous), (po, mo, vo));
            });
        let to_tensor = |values: Vec<f32>| -> Tensor<D> {
            Tensor::from_primitive::<Flex>(FlexTensor::from_data(TensorData::new(
                values,
                shape.clone(),
            )))
        };
        let state = AdamWState::new(AdaptiveMomentumState::new(
            time,
            to_tensor(m_out),
            to_tensor(v_out),
        ));
        (to_tensor(p_out), Some(state))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <AdamW as Optimizer>::to_device(state, device)
    }
}

/// One AdamW update's scalars.
#[derive(Clone, Copy)]
struct Step {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    correction_1: f32,
    correction_2: f32,
    keep: f32,
    lr: f32,
}

impl Step {
    /// Burn's order of operations, element by element: moments, bias
    /// corrections, `m / (sqrt(v) + eps)`, decay, step.
    #[allow(clippy::type_complexity)]
    fn run(
        &self,
        (p, g, previous): (&[f32], &[f32], Option<(&[f32], &[f32])>),
        (p_out, m_out, v_out): (&mut [f32], &mut [f32], &mut [f32]),
    ) {
        let (f1, f2) = (1.0 - self.beta_1, 1.0 - self.beta_2);
        let outputs = p_out.iter_mut().zip(m_out.iter_mut()).zip(v_out.iter_mut());
        let inputs = p.iter().zip(g);
        // Iterators, not indices: no bounds checks, so the loop vectorises.
        let write = |((po, mo), vo): ((&mut f32, &mut f32), &mut f32), p: f32, m: f32, v: f32| {
            let delta = (m / self.correction_1) / ((v / self.correction_2).sqrt() + self.epsilon);
            *po = p * self.keep - delta * self.lr;
            *mo = m;
            *vo = v;
        };
        match previous {
            Some((m, v)) => {
                for ((out, (&p, &g)), (&m, &v)) in outputs.zip(inputs).zip(m.iter().zip(v)) {
                    write(
                        out,
                        p,
                        m * self.beta_1 + g * f1,
                        v * self.beta_2 + g * g * f2,
                    );
                }
            }
            None => {
                for (out, (&p, &g)) in outputs.zip(inputs) {
                    write(out, p, g * f1, g * g * f2);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::{GradientsParams, ModuleOptimizer};
    use burn::tensor::Distribution;

    /// Five steps of a layer big enough to run in parallel chunks, under
    /// Burn's AdamW and the fused one from the same start: the same
    /// parameters and moments (to float rounding), and the first step's
    /// update is the hand value -lr * sign(g) (plus the decay) that Adam's
    /// bias correction gives.
    #[test]
    fn fused_adamw_follows_burns_adamw() {
        let device = Device::flex().autodiff();
        device.seed(4);
        let layer: Linear = LinearConfig::new(300, 200).init(&device);
        let mut ours: ModuleOptimizer = FusedAdamW::new(0.01).into();
        let mut burns = AdamWConfig::new().with_weight_decay(0.01).init();
        let (mut a, mut b) = (layer.clone(), layer.clone());
        let before = values(layer.weight.val());
        for step in 0..5 {
            let x = Tensor::<2>::random([16, 300], Distribution::Normal(0.0, 1.0), &device);
            let loss = |m: &Linear| m.forward(x.clone()).powi_scalar(2).mean();
            let ga = GradientsParams::from_grads(loss(&a).backward(), &a);
            let gb = GradientsParams::from_grads(loss(&b).backward(), &b);
            if step == 0 {
                let g = values(ga.get::<2>(a.weight.id).unwrap());
                let lr = 1e-2;
                a = ours.step(lr, a, ga);
                let after = values(a.weight.val());
                for ((w0, w1), g) in before.iter().zip(&after).zip(&g) {
                    // m / sqrt(v) = g / |g| after one step (epsilon aside).
                    let expected = w0 * (1.0 - 1e-4) - 1e-2 * g / (g.abs() + 1e-5);
                    assert!((w1 - expected).abs() < 1e-6, "{w1} vs {expected}");
                }
            } else {
                a = ours.step(1e-2, a, ga);
            }
            b = burns.step(1e-2, b, gb);
        }
        let diff = values(a.weight.val())
            .iter()
            .zip(values(b.weight.val()))
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-6, "weights differ by {diff} after five steps");
        let bias_diff = (a.bias.unwrap().val() - b.bias.unwrap().val())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(bias_diff < 1e-6);
    }

    /// A micro STR-CMFNet trained three steps from the same weights on the
    /// same batch under both optimizers gives the same logits, to float
    /// rounding: the fused pass changes how the update is computed, not
    /// what a training run learns.
    #[test]
    fn a_model_trains_the_same_under_both() {
        use crate::models::fit_test::{autodiff_exclusive, grasp_state_inputs};
        use crate::models::str_cmfnet::StrCmfNetConfig;
        use crate::zoo::Network;
        use burn::nn::loss::CrossEntropyLossConfig;
        use burn::tensor::Int;
        autodiff_exclusive(|| {
            let device = Device::flex().autodiff();
            device.seed(5);
            let config = StrCmfNetConfig {
                dropout: 0.0,
                ..StrCmfNetConfig::micro()
            };
            let model = config.init(&device);
            let x = grasp_state_inputs(&config, 6, &device);
            let y = Tensor::<1, Int>::from_data(
                TensorData::new(vec![0i64, 1, 2, 0, 1, 2], [6]),
                &device,
            );
            let ce = CrossEntropyLossConfig::new().init(&device);
            let train = |mut optim: ModuleOptimizer| {
                let mut m = model.clone();
                for _ in 0..3 {
                    let loss = ce.forward(m.forward(&x).logits[0].clone(), y.clone());
                    let grads = GradientsParams::from_grads(loss.backward(), &m);
                    m = optim.step(1e-3, m, grads);
                }
                values(m.forward(&x).logits[0].clone())
            };
            let ours = train(FusedAdamW::new(0.01).into());
            let burns = train(AdamWConfig::new().with_weight_decay(0.01).init());
            let start = values(model.forward(&x).logits[0].clone());
            let moved = start
                .iter()
                .zip(&ours)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(moved > 1e-3, "training did not move the logits ({moved})");
            for (a, b) in ours.iter().zip(&burns) {
                assert!((a - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
            }
        });
    }
}
