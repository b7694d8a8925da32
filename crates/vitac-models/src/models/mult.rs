//! MulT, the Multimodal Transformer ("Multimodal Transformer for Unaligned
//! Multimodal Language Sequences", Tsai et al., ACL 2019), which GVT extends:
//! here with two modalities (camera frames, and taxels or tactile images) for
//! slip now, on the same windows as GVT, as the GVT paper's baseline.
//!
//! As MulT builds it:
//! - per-step features (the per-frame CNN of `nn::sequence` for images,
//!   taxel vectors as they come), projected to one width `dim` by a kernel-1
//!   Conv1D without bias (a linear map per step), scaled by sqrt(dim), plus
//!   sinusoidal positions;
//! - cross-modal transformers CM_{T->V} and CM_{V->T}: in every layer the
//!   query is the running target sequence and keys and values come from the
//!   same source sequence, both through a pre-LayerNorm;
//! - then a self-attention "memory" transformer per target;
//! - the last real step of each memory sequence, concatenated, through a
//!   residual two-layer projection -> 2 logits.
//!
//! MulT's attention mask (`attention_mask`, on by default): query i sees
//! keys j <= i + |Lk - Lq|, MulT's triu(-inf, 1 + |Lk - Lq|); padded keys are
//! masked as well. GVT differs in taking keys and values from different
//! projections (X_TV and X_TT) and keeping a modal-specific branch.

use crate::nn::linear::linear;
use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::task::TaskSpec;

use crate::io::{AttentionMap, InputError, Inputs, Outputs, TokenPlace};
use crate::models::gvt::{GvtConfig, TactileFormat};
use crate::nn::attention::MultiHeadAttention;
use crate::nn::layer_norm::layer_norm;
use crate::nn::sequence::{last_step, positions, FrameCnn};
use crate::zoo::{DataFacts, ModelSpec, Network, TrainDefaults};

/// MulT configuration. Inputs, windows and the training recipe are GVT's
/// (`inputs`), so the two compare on the same samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultConfig {
    /// The task side: tactile format, window, steps, sizes, CNN width, slip
    /// weight, lr and batch (GVT's fields; its network fields are unused).
    pub inputs: GvtConfig,
    /// The common width (MulT: 30 per modality).
    pub dim: usize,
    pub heads: usize,
    pub cross_layers: usize,
    pub memory_layers: usize,
    /// MulT's causal-style mask on cross-modal attention.
    pub attention_mask: bool,
    pub dropout: f64,
}

impl MultConfig {
    /// GVT's D1 windows (5 frames, 11 taxel samples) with MulT's sizes:
    /// width 30 per modality, 5 heads, 5 cross-modal layers, 3 memory layers.
    pub fn d1() -> Self {
        MultConfig {
            inputs: GvtConfig::d1(),
            dim: 30,
            heads: 5,
            cross_layers: 5,
            memory_layers: 3,
            attention_mask: true,
            dropout: 0.1,
        }
    }

    /// GVT's D0 windows (8 aligned camera and GelSight frames).
    pub fn d0() -> Self {
        MultConfig {
            inputs: GvtConfig::d0(),
            ..Self::d1()
        }
    }

    /// Test size.
    pub fn small() -> Self {
        MultConfig {
            inputs: GvtConfig::small(),
            dim: 16,
            heads: 2,
            cross_layers: 1,
            memory_layers: 1,
            ..Self::d1()
        }
    }

    /// Features per step out of a modality's extractor (GVT's, without
    /// its optional taxel MLP: MulT's projection is the only map).
    fn features(&self, vision: bool) -> usize {
        self.inputs.extracted(vision)
    }
}

impl ModelSpec for MultConfig {
    type Network = Mult;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("d1", Self::d1()),
            ("d0", Self::d0()),
            ("small", Self::small()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        if self.heads == 0 || !self.dim.is_multiple_of(self.heads) {
            return Err(format!(
                "dim {} does not split into {} heads",
                self.dim, self.heads
            ));
        }
        if self.inputs.modality != crate::models::str_cmfnet::Modality::Both {
            return Err("MulT fuses two modalities: inputs.modality must be both".into());
        }
        if self.cross_layers == 0 {
            return Err("MulT needs at least one cross-modal layer".into());
        }
        if self.inputs.taxel_hidden > 0 {
            return Err(
                "MulT maps taxels with its own projection: inputs.taxel_hidden must be 0".into(),
            );
        }
        ModelSpec::validate(&self.inputs)
    }

    fn task(&self) -> TaskSpec {
        self.inputs.task()
    }

    fn init(&self, device: &Device) -> Mult {
        Mult::new(self, device)
    }

    fn flops(&self) -> f64 {
        let g = &self.inputs;
        let d = self.dim as f64;
        let (lv, lt) = (g.vision_frames as f64, g.tactile_steps as f64);
        let layer = |l: f64, m: f64| 2.0 * (4.0 * l * d * d + 2.0 * l * m * d + 8.0 * l * d * d);
        let cnn_share = ModelSpec::flops(&GvtConfig {
            specific_layers: 0,
            cross_layers: 0,
            fusion_layers: 0,
            ..g.clone()
        });
        cnn_share
            + self.cross_layers as f64 * (layer(lv, lt) + layer(lt, lv))
            + self.memory_layers as f64 * (layer(lv, lv) + layer(lt, lt))
            + 2.0 * 3.0 * (2.0 * d) * (2.0 * d)
    }

    fn fit_to_data(&mut self, facts: &DataFacts) {
        self.inputs.fit_to_data(facts);
    }

    fn train_defaults(&self) -> TrainDefaults {
        self.inputs.train_defaults()
    }
}

/// A pre-LN transformer layer whose keys and values come from `kv` (itself
/// for self-attention), with MulT's feed-forward of 4x width and ReLU.
#[derive(Module, Debug)]
pub struct MultLayer {
    pub norm: LayerNorm,
    pub attention: MultiHeadAttention,
    pub norm_ff: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub dropout: Dropout,
}

impl MultLayer {
    fn new(d: usize, heads: usize, dropout: f64, device: &Device) -> Self {
        MultLayer {
            norm: LayerNormConfig::new(d).init(device),
            attention: MultiHeadAttention::new(d, heads, device),
            norm_ff: LayerNormConfig::new(d).init(device),
            fc1: LinearConfig::new(d, 4 * d).init(device),
            fc2: LinearConfig::new(4 * d, d).init(device),
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    /// x `[B, Lq, d]`, kv `[B, Lk, d]` (None: x), key mask `[B, Lk]`, lag of
    /// the band mask -> (`[B, Lq, d]`, weights `[B, h, Lq, Lk]`).
    fn forward(
        &self,
        x: Tensor<3>,
        kv: Option<Tensor<3>>,
        key_mask: Option<Tensor<2>>,
        lag: Option<&[i64]>,
    ) -> (Tensor<3>, Tensor<4>) {
        let q = layer_norm(&self.norm, x.clone());
        let kv = kv.map_or_else(|| q.clone(), |kv| layer_norm(&self.norm, kv));
        let a = self.attention.forward_banded(q, kv, key_mask, lag);
        let x = x + self.dropout.forward(a.context);
        let h = self
            .fc2
            .forward(relu(self.fc1.forward(layer_norm(&self.norm_ff, x.clone()))));
        (x + self.dropout.forward(h), a.weights)
    }
}

/// One target modality: its embedding, the cross-modal transformer from the
/// other modality, and its memory transformer.
#[derive(Module, Debug)]
pub struct MultBranch {
    pub cnn: Option<FrameCnn>,
    /// The kernel-1 Conv1D without bias to the common width.
    pub project: Linear,
    pub cross: Vec<MultLayer>,
    pub memory: Vec<MultLayer>,
}

#[derive(Module, Debug)]
pub struct Mult {
    pub vision: MultBranch,
    pub tactile: MultBranch,
    pub proj1: Linear,
    pub proj2: Linear,
    pub out: Linear,
    pub dropout: Dropout,
    #[module(skip)]
    pub config: MultConfig,
}

impl Mult {
    fn new(c: &MultConfig, device: &Device) -> Self {
        let d = c.dim;
        let branch = |vision: bool| {
            let images = vision || c.inputs.tactile_format == TactileFormat::Images;
            let layers = |n: usize| {
                (0..n)
                    .map(|_| MultLayer::new(d, c.heads, c.dropout, device))
                    .collect()
            };
            MultBranch {
                cnn: images.then(|| FrameCnn::new(c.inputs.cnn_channels, device)),
                project: LinearConfig::new(c.features(vision), d)
                    .with_bias(false)
                    .init(device),
                cross: layers(c.cross_layers),
                memory: layers(c.memory_layers),
            }
        };
        Mult {
            vision: branch(true),
            tactile: branch(false),
            proj1: LinearConfig::new(2 * d, 2 * d).init(device),
            proj2: LinearConfig::new(2 * d, 2 * d).init(device),
            out: LinearConfig::new(2 * d, 2).init(device),
            dropout: DropoutConfig::new(c.dropout).init(),
            config: c.clone(),
        }
    }

    /// A modality's embedded steps `[B, L, d]`, or None where its input is absent.
    fn embed(&self, branch: &MultBranch, x: &Inputs, name: &str) -> Option<Tensor<3>> {
        let features = match &branch.cnn {
            Some(cnn) => cnn.forward(x.clip(name).ok()?),
            None => x.series(name).ok()?,
        };
        let h = linear(&branch.project, features);
        let [_, l, d] = h.dims();
        let device = h.device();
        Some(h.mul_scalar((d as f32).sqrt()) + positions(l, d, &device))
    }
}

impl Network for Mult {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    fn check(&self, x: &Inputs) -> Result<(), InputError> {
        let g = &self.config.inputs;
        if g.tactile_format != TactileFormat::Taxels {
            return Ok(());
        }
        match x.get("tactile").map(|i| i.values.dims()) {
            Some(dims) if dims.last() != Some(&g.tactile_width) => Err(InputError::Shape {
                input: "tactile".into(),
                expected: format!("{} channels a step, as in training", g.tactile_width),
                found: format!("{dims:?}"),
            }),
            _ => Ok(()),
        }
    }

    /// vision `[B, Lv, 3, H, W]`, tactile `[B, Lt, C]` or `[B, Lt, 3, H, W]`
    /// with `[B, L]` masks -> slip logits `[B, 2]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        let c = &self.config;
        let (Some(v), Some(t)) = (
            self.embed(&self.vision, x, "vision"),
            self.embed(&self.tactile, x, "tactile"),
        ) else {
            let b = x.batch();
            let device = self.out.weight.device();
            return Outputs::logits(vec![Tensor::zeros([b, 2], &device)]);
        };
        let (v, t) = (self.dropout.forward(v), self.dropout.forward(t));
        let (mv, mt) = (x.mask("vision"), x.mask("tactile"));
        // MulT's band from each sample's real lengths, so padding to a
        // batch's longest sample does not move it.
        let lengths = |m: &Option<Tensor<2>>, full: usize, b: usize| -> Vec<i64> {
            match m {
                Some(m) => m
                    .clone()
                    .sum_dim(1)
                    .into_data()
                    .iter::<f32>()
                    .map(|n| n.round() as i64)
                    .collect(),
                None => vec![full as i64; b],
            }
        };
        let b = v.dims()[0];
        let lags: Vec<i64> = lengths(&mv, v.dims()[1], b)
            .iter()
            .zip(lengths(&mt, t.dims()[1], b))
            .map(|(a, b)| (a - b).abs())
            .collect();
        let lag = c.attention_mask.then_some(lags.as_slice());
        let mut attention = Vec::new();
        let mut last = Vec::new();
        // (target, source, target mask, source mask, branch, map name)
        for (target, source, m_target, m_source, branch, name) in [
            (&v, &t, &mv, &mt, &self.vision, "cross.tactile_to_vision"),
            (&t, &v, &mt, &mv, &self.tactile, "cross.vision_to_tactile"),
        ] {
            let mut h = target.clone();
            let mut weights = None;
            for layer in &branch.cross {
                let (y, w) = layer.forward(h, Some(source.clone()), m_source.clone(), lag);
                h = y;
                weights = Some(w);
            }
            if let Some(w) = weights {
                // Kernel-1 projections: token s is step s of its input.
                let steps = |input: &str| TokenPlace::Steps {
                    input: input.into(),
                    span: 1,
                };
                let (to, from) = match name {
                    "cross.tactile_to_vision" => ("vision", "tactile"),
                    _ => ("tactile", "vision"),
                };
                attention.push(AttentionMap::new(name, w).placed(steps(to), steps(from)));
            }
            // MulT's memory transformers take the same mask: causal (lag 0) here.
            let causal = vec![0i64; lags.len()];
            let memory_lag = c.attention_mask.then_some(causal.as_slice());
            for layer in &branch.memory {
                h = layer.forward(h, None, m_target.clone(), memory_lag).0;
            }
            last.push(last_step(h, m_target.clone()));
        }
        let joint = Tensor::cat(last, 1);
        let hidden = self.proj2.forward(
            self.dropout
                .forward(relu(self.proj1.forward(joint.clone()))),
        );
        Outputs {
            logits: vec![self.out.forward(hidden + joint)],
            aux_losses: vec![],
            attention,
            attention_complete: false,
            readouts: vec![],
            cam: vec![],
            features: vec![],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Values;
    use burn::tensor::{Distribution, TensorData};

    fn fitted(mut c: MultConfig, width: usize) -> MultConfig {
        c.fit_to_data(&DataFacts {
            shapes: [("tactile".to_string(), vec![c.inputs.tactile_steps, width])].into(),
            head_classes: vec![2],
        });
        c
    }

    fn logits(m: &Mult, x: &Inputs) -> Vec<f32> {
        m.forward(x).logits[0]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    }

    #[test]
    fn presets_give_two_logits_and_padding_changes_nothing() {
        let device = Device::flex();
        for c in [fitted(MultConfig::d1(), 96), MultConfig::d0()] {
            c.validate().unwrap();
            let g = &c.inputs;
            let tactile = match g.tactile_format {
                TactileFormat::Taxels => Values::R3(Tensor::random(
                    [1, g.tactile_steps, 96],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                )),
                TactileFormat::Images => {
                    let (w, h) = g.tactile_size;
                    Values::R5(Tensor::random(
                        [1, g.tactile_steps, 3, h, w],
                        Distribution::Uniform(0.0, 1.0),
                        &device,
                    ))
                }
            };
            let (w, h) = g.vision_size;
            let x = Inputs::new()
                .with(
                    "vision",
                    Values::R5(Tensor::random(
                        [1, g.vision_frames, 3, h, w],
                        Distribution::Uniform(0.0, 1.0),
                        &device,
                    )),
                    None,
                )
                .with("tactile", tactile, None);
            let out = c.init(&device).forward(&x);
            assert_eq!(out.logits[0].dims(), [1, 2]);
            assert_eq!(out.attention.len(), 2);
        }
        // 3 real of 5 frames, 7 real of 11 taxel steps.
        let c = fitted(MultConfig::small(), 12);
        let m = c.init(&device);
        let real_v =
            Tensor::<5>::random([1, 3, 3, 24, 32], Distribution::Uniform(0.0, 1.0), &device);
        let real_t = Tensor::<3>::random([1, 7, 12], Distribution::Normal(0.0, 1.0), &device);
        let mask = |real: usize, all: usize| {
            let v: Vec<f32> = (0..all).map(|i| (i < real) as u8 as f32).collect();
            Tensor::<2>::from_data(TensorData::new(v, [1, all]), &device)
        };
        let short = Inputs::new()
            .with("vision", Values::R5(real_v.clone()), None)
            .with("tactile", Values::R3(real_t.clone()), None);
        let padded = Inputs::new()
            .with(
                "vision",
                Values::R5(Tensor::cat(
                    vec![
                        real_v,
                        Tensor::random([1, 2, 3, 24, 32], Distribution::Uniform(0.0, 1.0), &device),
                    ],
                    1,
                )),
                Some(mask(3, 5)),
            )
            .with(
                "tactile",
                Values::R3(Tensor::cat(
                    vec![
                        real_t,
                        Tensor::random([1, 4, 12], Distribution::Uniform(20.0, 40.0), &device),
                    ],
                    1,
                )),
                Some(mask(7, 11)),
            );
        // With and without MulT's band mask (taken from the real lengths).
        for banded in [true, false] {
            let m = Mult {
                config: MultConfig {
                    attention_mask: banded,
                    ..c.clone()
                },
                ..m.clone()
            };
            let (a, b) = (logits(&m, &short), logits(&m, &padded));
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() < 1e-4, "banded {banded}: {a:?} vs {b:?}");
            }
        }
    }

    /// MulT's mask: with Lq = 3 queries and Lk = 5 keys, query i sees keys
    /// j <= i + 2 (triu(-inf, 1 + |Lk - Lq|)).
    #[test]
    fn the_band_mask_is_mults() {
        let device = Device::flex();
        let layer = MultLayer::new(4, 1, 0.0, &device);
        let q = Tensor::<3>::random([1, 3, 4], Distribution::Normal(0.0, 1.0), &device);
        let kv = Tensor::<3>::random([1, 5, 4], Distribution::Normal(0.0, 1.0), &device);
        let (_, w) = layer.forward(q, Some(kv), None, Some(&[2]));
        let w: Vec<f32> = w.into_data().try_to_vec().unwrap();
        for (i, row) in w.chunks(5).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                assert_eq!(v > 0.0, j <= i + 2, "query {i}, key {j}: {v}");
            }
        }
    }
}
