//! Probe: the smallest model that reads any task spec. Its config carries the
//! whole task (inputs, heads, sampling), so one probe can be pointed at any
//! dataset and label with `--set`; it is the floor a fusion model must clear
//! on the same split, and the engine's test bench (masks, several heads,
//! windows) without a paper model's cost.
//!
//! Choices:
//! - each input is encoded to `dim` features on its own: a series or clip per
//!   step (a clip frame average-pooled to 4 x 4 per channel first), an
//!   optional masked self-attention layer over the steps, then a masked mean
//!   over time; a series image or scalars through one linear layer;
//! - the encodings are concatenated and each head is one linear layer, so
//!   head accuracy rises only as far as the inputs allow linearly after
//!   pooling;
//! - input widths (series channels) and head classes (object classes) come
//!   from the data through [`ModelSpec::fit_to_data`].

use crate::nn::linear::linear;
use std::collections::BTreeMap;

use crate::nn::gelu::gelu;
use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::prep::Window;
use vitac_data::task::{
    HeadSpec, InputKind, InputSpec, LabelSource, Length, Sampling, Scalar, StreamSel, TaskSpec,
};
use vitac_data::StreamKind;

use crate::io::{InputError, Inputs, Outputs, Values};
use crate::nn::attention::MultiHeadAttention;
use crate::zoo::{DataFacts, ModelSpec, Network};

/// Side of the pooled grid a clip frame is reduced to before its projection.
const FRAME_POOL: usize = 4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeConfig {
    pub task: TaskSpec,
    /// Width of each input's encoding.
    pub dim: usize,
    /// A masked self-attention layer over the steps of each sequence input.
    pub attention: bool,
    pub attention_heads: usize,
    /// Features per step (sequences) or per sample (images, scalars) of each
    /// input, set from the data.
    #[serde(default)]
    pub in_features: BTreeMap<String, usize>,
    /// Classes of each head, set from the data.
    #[serde(default)]
    pub classes: Vec<usize>,
}

impl ProbeConfig {
    fn around(task: TaskSpec) -> Self {
        ProbeConfig {
            task,
            dim: 32,
            attention: true,
            attention_heads: 2,
            in_features: BTreeMap::new(),
            classes: vec![],
        }
    }

    /// Grasp state from the exploration on `fruit-grasp` (STR-CMFNet's task,
    /// at a tenth of its small preset's input size).
    pub fn grasp_state() -> Self {
        let clip = |kind, size| InputKind::Clip {
            streams: StreamSel::kind(kind),
            length: Length::Fixed(8),
            size,
            clock: Default::default(),
        };
        Self::around(TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::Exploration,
            },
            inputs: vec![
                InputSpec::new("tactile", clip(StreamKind::TactileImage, (40, 30))),
                InputSpec::new("vision", clip(StreamKind::Rgb, (32, 24))),
                InputSpec::new(
                    "force",
                    InputKind::Scalars {
                        fields: vec![Scalar::ForceThreshold],
                        normalise: true,
                    },
                ),
            ],
            heads: vec![HeadSpec::new("grasp_state", LabelSource::GraspState)],
        })
    }

    /// Slip now, from the last 0.3 s of both taxel arrays (GVT-Transformer's
    /// task on `slip-taxel`), windows every 0.1 s through lift and hold.
    pub fn slip_window() -> Self {
        Self::around(TaskSpec {
            sampling: Sampling::Windows {
                within: Window::Lift,
                length_s: 0.3,
                stride_s: 0.1,
                reach_back: true,
            },
            inputs: vec![InputSpec::new(
                "taxel",
                InputKind::Series {
                    streams: StreamSel::all_of(StreamKind::Taxel),
                    length: Length::UpTo(32),
                    normalise: true,
                    until: None,
                    change: false,
                },
            )],
            heads: vec![HeadSpec::new("slip", LabelSource::SlipAtEnd)],
        })
    }

    /// Object and hardness from the force array as a 50 x 10 tactile image
    /// (VTN's input on `material`), two heads.
    pub fn recognition() -> Self {
        Self::around(TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::All,
            },
            inputs: vec![InputSpec::new(
                "tactile_image",
                InputKind::SeriesImage {
                    streams: StreamSel::kind(StreamKind::ForceArray),
                    rows: 50,
                    normalise: true,
                    filter: None,
                },
            )],
            heads: vec![
                HeadSpec::new("object", LabelSource::ObjectClass),
                HeadSpec::new("hardness", LabelSource::Hardness),
            ],
        })
    }

    /// Features per step (or per sample) of `input`, from the spec where it fixes them.
    fn features_of(&self, input: &InputSpec) -> usize {
        match &input.kind {
            InputKind::Clip { .. } | InputKind::Moments { .. } => 3 * FRAME_POOL * FRAME_POOL,
            InputKind::Scalars { fields, .. } => fields.len(),
            _ => self.in_features.get(&input.name).copied().unwrap_or(0),
        }
    }

    fn sequence(input: &InputSpec) -> bool {
        !matches!(
            input.kind,
            InputKind::Scalars { .. } | InputKind::SeriesImage { .. }
        )
    }
}

impl ModelSpec for ProbeConfig {
    type Network = Probe;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("grasp-state", Self::grasp_state()),
            ("slip-window", Self::slip_window()),
            ("recognition", Self::recognition()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        if self.dim == 0
            || self.attention_heads == 0
            || !self.dim.is_multiple_of(self.attention_heads)
        {
            return Err(format!(
                "dim {} must be a positive multiple of attention_heads {}",
                self.dim, self.attention_heads
            ));
        }
        if self.task.inputs.is_empty() {
            return Err("the task names no inputs".into());
        }
        Ok(())
    }

    fn task(&self) -> TaskSpec {
        self.task.clone()
    }

    fn init(&self, device: &Device) -> Probe {
        let encoders = self
            .task
            .inputs
            .iter()
            .map(|input| {
                let seq = Self::sequence(input);
                InputEncoder {
                    project: LinearConfig::new(self.features_of(input).max(1), self.dim)
                        .init(device),
                    norm: seq
                        .then(|| LayerNormConfig::new(self.dim).init(device))
                        .filter(|_| self.attention),
                    attention: (seq && self.attention)
                        .then(|| MultiHeadAttention::new(self.dim, self.attention_heads, device)),
                }
            })
            .collect();
        let width = self.dim * self.task.inputs.len();
        let heads = (0..self.task.heads.len())
            .map(|h| {
                LinearConfig::new(width, self.classes.get(h).copied().unwrap_or(2).max(1))
                    .init(device)
            })
            .collect();
        Probe {
            encoders,
            heads,
            config: self.clone(),
        }
    }

    fn flops(&self) -> f64 {
        let mut f = 0.0;
        for input in &self.task.inputs {
            let steps = match &input.kind {
                InputKind::Clip { length, .. } | InputKind::Series { length, .. } => length.max(),
                InputKind::Moments { moments, .. } => moments.len(),
                _ => 1,
            } as f64;
            let d = self.dim as f64;
            f += 2.0 * steps * self.features_of(input) as f64 * d;
            if self.attention && Self::sequence(input) {
                f += 2.0 * steps * (4.0 * d * d + 2.0 * steps * d);
            }
        }
        f + 2.0
            * (self.dim * self.task.inputs.len()) as f64
            * self.classes.iter().sum::<usize>() as f64
    }

    fn fit_to_data(&mut self, facts: &DataFacts) {
        for input in &self.task.inputs {
            if let Some(shape) = facts.shapes.get(&input.name) {
                let n = match &input.kind {
                    InputKind::Series { .. } => shape.last().copied(),
                    InputKind::SeriesImage { .. } => Some(shape.iter().product()),
                    _ => None,
                };
                if let Some(n) = n {
                    self.in_features.insert(input.name.clone(), n);
                }
            }
        }
        self.classes = facts.head_classes.clone();
    }
}

/// One input's encoder: projection, optional attention over steps.
#[derive(Module, Debug)]
pub struct InputEncoder {
    pub project: Linear,
    pub norm: Option<LayerNorm>,
    pub attention: Option<MultiHeadAttention>,
}

impl InputEncoder {
    /// steps: `[B, L, F]`, mask `[B, L]` -> `[B, dim]` (masked mean over L).
    fn sequence(&self, steps: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<2> {
        let [b, l, _] = steps.dims();
        let mut h = linear(&self.project, steps); // [B, L, dim]
        if let (Some(norm), Some(attn)) = (&self.norm, &self.attention) {
            let a = attn.forward_masked(
                norm.forward(h.clone()),
                norm.forward(h.clone()),
                mask.clone(),
                false,
            );
            h = h + a.context;
        }
        let h = gelu(h);
        let d = h.dims()[2];
        match mask {
            Some(m) => {
                let m3 = m.clone().reshape([b, l, 1]);
                let sum = (h * m3).sum_dim(1).reshape([b, d]); // [B, dim]
                let count = m.sum_dim(1).clamp_min(1.0); // [B, 1]
                sum / count
            }
            None => h.mean_dim(1).reshape([b, d]),
        }
    }
}

#[derive(Module, Debug)]
pub struct Probe {
    pub encoders: Vec<InputEncoder>,
    pub heads: Vec<Linear>,
    #[module(skip)]
    pub config: ProbeConfig,
}

impl Network for Probe {
    fn task(&self) -> TaskSpec {
        self.config.task.clone()
    }

    /// Series widths must be those the probe was fitted to.
    fn check(&self, x: &Inputs) -> Result<(), InputError> {
        for spec in &self.config.task.inputs {
            let (Some(&want), Some(input)) =
                (self.config.in_features.get(&spec.name), x.get(&spec.name))
            else {
                continue;
            };
            let dims = input.values.dims();
            let found = match spec.kind {
                InputKind::Series { .. } => dims.last().copied().unwrap_or(0),
                InputKind::SeriesImage { .. } => dims[1..].iter().product(),
                _ => continue,
            };
            if found != want {
                return Err(InputError::Shape {
                    input: spec.name.clone(),
                    expected: format!("{want} features a step, as in training"),
                    found: found.to_string(),
                });
            }
        }
        Ok(())
    }

    /// Every input of the task -> logits `[B, classes_h]` per head.
    fn forward(&self, x: &Inputs) -> Outputs {
        let mut features = Vec::new();
        for (spec, enc) in self.config.task.inputs.iter().zip(&self.encoders) {
            let Some(input) = x.get(&spec.name) else {
                continue;
            };
            let mask = input.mask.clone();
            features.push(match &input.values {
                Values::R5(clip) => {
                    // [B, L, 3, H, W] -> pooled [B * L, 3, 4, 4] -> steps [B, L, 48].
                    let [b, l, c, h, w] = clip.dims();
                    let pooled = adaptive_avg_pool2d(
                        clip.clone().reshape([b * l, c, h, w]),
                        [FRAME_POOL, FRAME_POOL],
                    );
                    enc.sequence(pooled.reshape([b, l, c * FRAME_POOL * FRAME_POOL]), mask)
                }
                Values::R3(series) => enc.sequence(series.clone(), mask),
                Values::R4(image) => {
                    let [b, c, h, w] = image.dims();
                    gelu(enc.project.forward(image.clone().reshape([b, c * h * w])))
                }
                Values::R2(scalars) => gelu(enc.project.forward(scalars.clone())),
            });
        }
        let joint = Tensor::cat(features, 1);
        Outputs::logits(
            self.heads
                .iter()
                .map(|h| h.forward(joint.clone()))
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    #[test]
    fn a_padded_series_gives_the_logits_of_the_unpadded_one() {
        let device = Device::flex();
        device.seed(0);
        let mut cfg = ProbeConfig::slip_window();
        cfg.fit_to_data(&DataFacts {
            shapes: [("taxel".to_string(), vec![32, 6])].into(),
            head_classes: vec![2],
        });
        let m = cfg.init(&device);
        let real = Tensor::<3>::random([1, 7, 6], Distribution::Normal(0.0, 1.0), &device);
        let pad = Tensor::<3>::random([1, 5, 6], Distribution::Uniform(20.0, 40.0), &device);
        let mut mask = vec![1.0f32; 7];
        mask.extend([0.0; 5]);
        let x_real = Inputs::new().with("taxel", Values::R3(real.clone()), None);
        let x_pad = Inputs::new().with(
            "taxel",
            Values::R3(Tensor::cat(vec![real, pad], 1)),
            Some(Tensor::from_data(TensorData::new(mask, [1, 12]), &device)),
        );
        let a: Vec<f32> = m.forward(&x_real).logits[0]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let b: Vec<f32> = m.forward(&x_pad).logits[0]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(a.len(), 2);
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-5, "{a:?} vs {b:?}");
        }
        // Without the mask the padding would change them.
        let x_unmasked =
            Inputs::new().with("taxel", Values::R3(x_pad.series("taxel").unwrap()), None);
        let c: Vec<f32> = m.forward(&x_unmasked).logits[0]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(a.iter().zip(&c).any(|(p, q)| (p - q).abs() > 1e-3));
    }
}
