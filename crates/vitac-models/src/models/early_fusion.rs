//! Early fusion for slip now, the GVT paper's adapted baseline (Cui et al.,
//! IFAC 2020): the tactile data of each visual frame interval stacked onto
//! that frame's features, then one sequence model. On the same windows,
//! frames, sizes, CNN and training recipe as GVT (`inputs`), so the two
//! compare on the same samples.
//!
//! - Taxels: at each camera frame, the `taxels_per_frame` most recent
//!   samples of every taxel array at or before it (the task layer's
//!   stacked series), concatenated with the frame's CNN features. The paper
//!   concatenates rather than resamples so a high-rate slip transient
//!   survives: at 100 Hz taxels and 30 Hz frames a frame interval holds 3.3
//!   samples, so the default 4 covers it.
//! - Tactile images (aligned GelSight): the GelSight frame nearest each
//!   camera frame, through its own CNN, concatenated per step.
//! - Then a linear map to `dim`, sinusoidal positions, `layers` pre-LN
//!   self-attention blocks over the frames (padding masked), the last real
//!   step, FC -> ReLU -> FC -> 2 logits, as GVT's head.

use crate::nn::linear::linear;
use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::task::{Clock, InputKind, InputSpec, Length, StreamSel, TaskSpec};
use vitac_data::StreamKind;

use crate::io::{InputError, Inputs, Outputs};
use crate::models::gvt::{GvtConfig, SelfBlock, TactileFormat};
use crate::models::str_cmfnet::Modality;
use crate::nn::sequence::{last_step, positions, FrameCnn};
use crate::zoo::{DataFacts, ModelSpec, Network, TrainDefaults};

/// Early-fusion configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EarlyFusionConfig {
    /// The task side (GVT's fields: tactile format, window, frames, sizes,
    /// CNN width, slip weight, lr and batch; its network fields are unused).
    pub inputs: GvtConfig,
    /// Taxel samples stacked onto each frame (`taxels`).
    pub taxels_per_frame: usize,
    pub dim: usize,
    pub heads: usize,
    pub layers: usize,
    pub dropout: f64,
}

impl EarlyFusionConfig {
    /// On GVT's D1 windows (5 frames, taxels): width 64, 4 heads, 3 layers.
    pub fn d1() -> Self {
        EarlyFusionConfig {
            inputs: GvtConfig::d1(),
            taxels_per_frame: 4,
            dim: 64,
            heads: 4,
            layers: 3,
            dropout: 0.1,
        }
    }

    /// On GVT's D0 windows (8 aligned camera and GelSight frames).
    pub fn d0() -> Self {
        EarlyFusionConfig {
            inputs: GvtConfig::d0(),
            ..Self::d1()
        }
    }

    /// Test size.
    pub fn small() -> Self {
        EarlyFusionConfig {
            inputs: GvtConfig::small(),
            dim: 16,
            heads: 2,
            layers: 1,
            ..Self::d1()
        }
    }

    /// Features per step: the frame's CNN and the stacked tactile data.
    fn step_features(&self) -> usize {
        let g = &self.inputs;
        let tactile = match g.tactile_format {
            TactileFormat::Taxels => self.taxels_per_frame * g.tactile_width.max(1),
            TactileFormat::Images => 4 * g.cnn_channels,
        };
        4 * g.cnn_channels + tactile
    }
}

impl ModelSpec for EarlyFusionConfig {
    type Network = EarlyFusion;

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
        if self.inputs.modality != Modality::Both {
            return Err("early fusion fuses two modalities: inputs.modality must be both".into());
        }
        if self.taxels_per_frame == 0 || self.layers == 0 {
            return Err("taxels_per_frame and layers must be positive".into());
        }
        ModelSpec::validate(&self.inputs)
    }

    /// GVT's windows; the tactile input on the camera's clock.
    fn task(&self) -> TaskSpec {
        let mut task = self.inputs.task();
        let g = &self.inputs;
        let length = Length::UpTo(g.vision_frames);
        if let Some(t) = task.inputs.iter_mut().find(|i| i.name == "tactile") {
            *t = InputSpec::new(
                "tactile",
                match g.tactile_format {
                    TactileFormat::Taxels => InputKind::Stacked {
                        streams: StreamSel::all_of(StreamKind::Taxel),
                        follow: "vision".into(),
                        per_step: self.taxels_per_frame,
                        length,
                        normalise: true,
                        change: g.taxel_change,
                    },
                    TactileFormat::Images => InputKind::Clip {
                        streams: StreamSel::kind(StreamKind::TactileImage),
                        length,
                        size: g.tactile_size,
                        clock: Clock::Follow("vision".into()),
                    },
                },
            );
        }
        task
    }

    fn init(&self, device: &Device) -> EarlyFusion {
        EarlyFusion::new(self, device)
    }

    fn flops(&self) -> f64 {
        let g = &self.inputs;
        let cnn = ModelSpec::flops(&GvtConfig {
            specific_layers: 0,
            cross_layers: 0,
            fusion_layers: 0,
            ..g.clone()
        });
        let (d, l) = (self.dim as f64, g.vision_frames as f64);
        let layer = 2.0 * (4.0 * l * d * d + 2.0 * l * l * d + 4.0 * l * d * d);
        cnn + 2.0 * l * self.step_features() as f64 * d
            + self.layers as f64 * layer
            + 2.0 * d * g.fc_hidden as f64
    }

    fn fit_to_data(&mut self, facts: &DataFacts) {
        if self.inputs.tactile_format == TactileFormat::Taxels {
            if let Some(&c) = facts.shapes.get("tactile").and_then(|s| s.last()) {
                // The stacked width is per_step x the taxel channels.
                self.inputs.tactile_width = c / self.taxels_per_frame.max(1);
            }
        }
    }

    fn train_defaults(&self) -> TrainDefaults {
        self.inputs.train_defaults()
    }
}

#[derive(Module, Debug)]
pub struct EarlyFusion {
    pub vision_cnn: FrameCnn,
    /// For tactile images.
    pub tactile_cnn: Option<FrameCnn>,
    pub embed: Linear,
    pub blocks: Vec<SelfBlock>,
    pub fc1: Linear,
    pub fc2: Linear,
    pub dropout: Dropout,
    #[module(skip)]
    pub config: EarlyFusionConfig,
}

impl EarlyFusion {
    fn new(c: &EarlyFusionConfig, device: &Device) -> Self {
        let g = &c.inputs;
        EarlyFusion {
            vision_cnn: FrameCnn::new(g.cnn_channels, device),
            tactile_cnn: (g.tactile_format == TactileFormat::Images)
                .then(|| FrameCnn::new(g.cnn_channels, device)),
            embed: LinearConfig::new(c.step_features(), c.dim).init(device),
            blocks: (0..c.layers)
                .map(|_| SelfBlock::new(c.dim, c.heads, c.dropout, device))
                .collect(),
            fc1: LinearConfig::new(c.dim, g.fc_hidden).init(device),
            fc2: LinearConfig::new(g.fc_hidden, 2).init(device),
            dropout: DropoutConfig::new(c.dropout).init(),
            config: c.clone(),
        }
    }

    /// Per-step fused features `[B, L, F]` and the camera's mask.
    fn steps(&self, x: &Inputs) -> Result<(Tensor<3>, Option<Tensor<2>>), InputError> {
        let vision = self.vision_cnn.forward(x.clip("vision")?); // [B, L, 4c]
        let tactile = match &self.tactile_cnn {
            Some(cnn) => cnn.forward(x.clip("tactile")?), // [B, L, 4c]
            None => x.series("tactile")?,                 // [B, L, k C]
        };
        Ok((Tensor::cat(vec![vision, tactile], 2), x.mask("vision")))
    }
}

impl Network for EarlyFusion {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// The stacked taxel width must be the one the model was fitted to.
    fn check(&self, x: &Inputs) -> Result<(), InputError> {
        let c = &self.config;
        if c.inputs.tactile_format == TactileFormat::Taxels {
            let dims = x.series("tactile")?.dims();
            let want = c.taxels_per_frame * c.inputs.tactile_width;
            if dims[2] != want {
                return Err(InputError::Shape {
                    input: "tactile".into(),
                    expected: format!("{want} channels a step (as in training)"),
                    found: format!("{dims:?}"),
                });
            }
        }
        Ok(())
    }

    /// vision `[B, L, 3, H, W]`, tactile `[B, L, k C]` or `[B, L, 3, H, W]`
    /// on the camera's steps, with the camera's `[B, L]` mask -> slip logits `[B, 2]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        let (steps, mask) = self
            .steps(x)
            .expect("inputs are checked against the task before the forward");
        let [_, l, _] = steps.dims();
        let mut h =
            linear(&self.embed, steps) + positions(l, self.config.dim, &steps_device(&self.fc2));
        for block in &self.blocks {
            h = block.forward(h, mask.clone()); // [B, L, dim]
        }
        let last = last_step(h, mask); // [B, dim]
        let hidden = self.dropout.forward(relu(self.fc1.forward(last)));
        Outputs::logits(vec![self.fc2.forward(hidden)])
    }
}

fn steps_device(l: &Linear) -> Device {
    l.weight.val().device()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Values;
    use burn::tensor::{Distribution, TensorData};

    fn fitted(c: EarlyFusionConfig, taxels: usize) -> EarlyFusionConfig {
        let mut c = c;
        let k = c.taxels_per_frame;
        c.fit_to_data(&DataFacts {
            shapes: [("tactile".to_string(), vec![5, k * taxels])].into(),
            head_classes: vec![2],
        });
        c
    }

    /// Padding after a window's last frame does not change its logits, and
    /// the stacked taxels reach them.
    #[test]
    fn padding_is_ignored_and_taxels_count() {
        let device = Device::flex();
        let c = EarlyFusionConfig {
            dropout: 0.0,
            ..fitted(EarlyFusionConfig::small(), 6)
        };
        assert_eq!(c.inputs.tactile_width, 6);
        c.validate().unwrap();
        let m = c.init(&device);
        let (w, h) = c.inputs.vision_size;
        let vision = Tensor::<5>::random([1, 3, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let taxels = Tensor::<3>::random([1, 3, 24], Distribution::Normal(0.0, 1.0), &device);
        let run = |v: Tensor<5>, t: Tensor<3>, mask: Option<Tensor<2>>| {
            let x = Inputs::new()
                .with("vision", Values::R5(v), mask.clone())
                .with("tactile", Values::R3(t), mask);
            m.check(&x).unwrap();
            m.forward(&x).logits[0]
                .clone()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        let reference = run(vision.clone(), taxels.clone(), None);
        let mask = Tensor::<2>::from_data(
            TensorData::new(vec![1f32, 1.0, 1.0, 0.0, 0.0], [1, 5]),
            &device,
        );
        let padded = run(
            Tensor::cat(
                vec![vision.clone(), Tensor::ones([1, 2, 3, h, w], &device)],
                1,
            ),
            Tensor::cat(
                vec![taxels.clone(), Tensor::full([1, 2, 24], 9.0, &device)],
                1,
            ),
            Some(mask),
        );
        for (a, b) in reference.iter().zip(&padded) {
            assert!((a - b).abs() < 1e-5, "{reference:?} vs {padded:?}");
        }
        let moved = run(vision, taxels.add_scalar(1.0), None);
        assert!(reference
            .iter()
            .zip(&moved)
            .any(|(a, b)| (a - b).abs() > 1e-6));
    }

    #[test]
    fn the_tactile_input_follows_the_camera_clock() {
        let c = fitted(EarlyFusionConfig::small(), 96);
        c.task().validate().unwrap();
        let t = c.task();
        let tactile = t.inputs.iter().find(|i| i.name == "tactile").unwrap();
        assert!(
            matches!(&tactile.kind, InputKind::Stacked { follow, per_step: 4, .. } if follow == "vision")
        );
        let images = EarlyFusionConfig::d0();
        let t = images.task();
        let tactile = t.inputs.iter().find(|i| i.name == "tactile").unwrap();
        assert!(
            matches!(&tactile.kind, InputKind::Clip { clock: Clock::Follow(v), .. } if v == "vision")
        );
        images.validate().unwrap();
    }
}
