//! CNN+LSTM, the recurrent baseline of STR-CMFNet's Table 1 (Si et al.; Li
//! et al., "Slip Detection with Combined Tactile and Visual Information",
//! ICRA 2018, and Han et al. build on the same idea): a CNN per frame of each
//! modality, the features of one time step concatenated, an LSTM over the
//! steps, and a fully connected head on its last real step.
//!
//! It runs on another model's task, so it compares on the same samples:
//! STR-CMFNet's grasp-state clips (camera on the GelSight clock, plus the
//! force parameters, which the label depends on, concatenated before the
//! head), or GVT's D0 slip windows (camera and GelSight frames; the GelSight
//! frame nearest each camera frame, so the steps pair up). Taxel series have
//! no frames to pair: `early-fusion` is their baseline.
//!
//! Choices: the per-frame CNN is `nn::sequence::FrameCnn` (three stride-2
//! 3x3 convolutions and a global average, frames standardised first),
//! shared between the modalities or one each (`shared_cnn`); `lstm_layers`
//! stacked LSTMs of `hidden` units.

use burn::module::Module;
use burn::nn::lstm::{Lstm, LstmConfig};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::task::{Clock, InputKind, LabelSource, TaskSpec};

use crate::io::{InputError, Inputs, Outputs, PlacedMaps, TokenPlace};
use crate::models::gvt::{GvtConfig, TactileFormat};
use crate::models::str_cmfnet::{Modality, StrCmfNetConfig};
use crate::nn::sequence::{last_step, FrameCnn};
use crate::nn::streams::per_stream;
use crate::zoo::{ModelSpec, Network, TrainDefaults};

/// Whose samples the baseline reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "task")]
pub enum SamplesOf {
    /// STR-CMFNet's grasp-state clips and force parameters.
    GraspState(StrCmfNetConfig),
    /// GVT's slip windows of camera and GelSight frames.
    Slip(GvtConfig),
}

impl SamplesOf {
    pub fn modality(&self) -> Modality {
        match self {
            SamplesOf::GraspState(c) => c.modality,
            SamplesOf::Slip(c) => c.modality,
        }
    }

    /// Force parameters beside the features (grasp state only).
    pub fn force_params(&self) -> usize {
        match self {
            SamplesOf::GraspState(c) => c.force_params,
            SamplesOf::Slip(_) => 0,
        }
    }

    /// Classes of the head: slip / safe / over-force, or no slip / slip.
    pub fn classes(&self) -> usize {
        match self {
            SamplesOf::GraspState(_) => 3,
            SamplesOf::Slip(_) => 2,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CnnLstmConfig {
    pub samples: SamplesOf,
    /// Channels of the per-frame CNN (c, 2c, 4c).
    pub cnn_channels: usize,
    /// One CNN for both modalities (true) or one each.
    pub shared_cnn: bool,
    pub lstm_layers: usize,
    pub hidden: usize,
    /// Width of the head's hidden layer.
    pub fc_hidden: usize,
    pub lr: f64,
    pub batch_size: usize,
}

impl CnnLstmConfig {
    /// On STR-CMFNet's small clips (8 frames, fruit-grasp): CNN 16-32-64,
    /// one LSTM of 128 units, separate CNNs.
    pub fn grasp_state() -> Self {
        CnnLstmConfig {
            samples: SamplesOf::GraspState(StrCmfNetConfig::small()),
            cnn_channels: 16,
            shared_cnn: false,
            lstm_layers: 1,
            hidden: 128,
            fc_hidden: 64,
            lr: 1e-3,
            batch_size: 8,
        }
    }

    /// On GVT's D0 windows (slip-gelsight).
    pub fn slip() -> Self {
        CnnLstmConfig {
            samples: SamplesOf::Slip(GvtConfig::d0()),
            ..Self::grasp_state()
        }
    }

    /// Test size on STR-CMFNet's micro clips.
    pub fn micro() -> Self {
        CnnLstmConfig {
            samples: SamplesOf::GraspState(StrCmfNetConfig::micro()),
            cnn_channels: 4,
            hidden: 16,
            fc_hidden: 8,
            ..Self::grasp_state()
        }
    }

    fn modality(&self) -> Modality {
        self.samples.modality()
    }

    fn streams(&self) -> usize {
        self.modality().vision() as usize + self.modality().tactile() as usize
    }
}

impl ModelSpec for CnnLstmConfig {
    type Network = CnnLstm;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("grasp-state", Self::grasp_state()),
            ("slip", Self::slip()),
            ("micro", Self::micro()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        if let SamplesOf::Slip(g) = &self.samples {
            if g.tactile_format == TactileFormat::Taxels && g.modality.tactile() {
                return Err(
                    "CNN+LSTM pairs frames; taxel series have none (use early-fusion)".into(),
                );
            }
        }
        if self.cnn_channels == 0
            || self.hidden == 0
            || self.lstm_layers == 0
            || self.fc_hidden == 0
        {
            return Err("cnn_channels, hidden, lstm_layers and fc_hidden must be positive".into());
        }
        Ok(())
    }

    /// The other model's task; on slip windows the GelSight clip follows the camera's clock.
    fn task(&self) -> TaskSpec {
        let mut task = match &self.samples {
            SamplesOf::GraspState(c) => c.task(),
            SamplesOf::Slip(c) => c.task(),
        };
        if let SamplesOf::Slip(_) = &self.samples {
            let vision = task.inputs.iter().any(|i| i.name == "vision");
            for input in task.inputs.iter_mut().filter(|i| i.name == "tactile") {
                if let InputKind::Clip { clock, .. } = &mut input.kind {
                    if vision {
                        *clock = Clock::Follow("vision".into());
                    }
                }
            }
        }
        debug_assert!(task
            .heads
            .iter()
            .all(|h| matches!(h.label, LabelSource::GraspState | LabelSource::SlipAtEnd)));
        task
    }

    fn init(&self, device: &Device) -> CnnLstm {
        CnnLstm::new(self, device)
    }

    fn flops(&self) -> f64 {
        let (vision, tactile, frames) = match &self.samples {
            SamplesOf::GraspState(c) => (c.vision_size, c.tactile_size, c.frames),
            SamplesOf::Slip(c) => (c.vision_size, c.tactile_size, c.vision_frames),
        };
        let c = self.cnn_channels as f64;
        // Each stream's CNN at its own frame size (GelSight frames are larger).
        let cnn = |(w, h): (usize, usize)| {
            let px = (w * h) as f64;
            2.0 * 9.0 * (px / 4.0 * 3.0 * c + px / 16.0 * 2.0 * c * c + px / 64.0 * 8.0 * c * c)
        };
        let m = self.modality();
        let cnns = m.vision() as u8 as f64 * cnn(vision) + m.tactile() as u8 as f64 * cnn(tactile);
        let (hid, f) = (
            self.hidden as f64,
            (self.streams() * 4 * self.cnn_channels) as f64,
        );
        let lstm = 2.0 * 4.0 * hid * (f + hid)
            + (self.lstm_layers as f64 - 1.0) * 2.0 * 4.0 * hid * 2.0 * hid;
        frames as f64 * (cnns + lstm)
    }

    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults::recipe(self.lr, self.batch_size)
    }
}

#[derive(Module, Debug)]
pub struct CnnLstm {
    pub vision_cnn: Option<FrameCnn>,
    /// None with `shared_cnn` (the vision CNN serves both) or without touch.
    pub tactile_cnn: Option<FrameCnn>,
    pub lstms: Vec<Lstm>,
    pub fc1: Linear,
    pub fc2: Linear,
    #[module(skip)]
    pub config: CnnLstmConfig,
}

impl CnnLstm {
    fn new(c: &CnnLstmConfig, device: &Device) -> Self {
        let m = c.modality();
        let cnn = || FrameCnn::new(c.cnn_channels, device);
        let vision_cnn = (m.vision() || (m.tactile() && c.shared_cnn)).then(cnn);
        let tactile_cnn = (m.tactile() && !c.shared_cnn).then(cnn);
        let features = c.streams() * 4 * c.cnn_channels;
        let lstms = (0..c.lstm_layers)
            .map(|k| {
                let input = if k == 0 { features } else { c.hidden };
                LstmConfig::new(input, c.hidden, true).init(device)
            })
            .collect();
        CnnLstm {
            vision_cnn,
            tactile_cnn,
            lstms,
            fc1: LinearConfig::new(c.hidden + c.samples.force_params(), c.fc_hidden).init(device),
            fc2: LinearConfig::new(c.fc_hidden, c.samples.classes()).init(device),
            config: c.clone(),
        }
    }

    /// Per-step features `[B, L, F]` of the present modalities, and the mask;
    /// with `cam`, each CNN's last maps recorded as Grad-CAM leaves.
    fn steps(
        &self,
        x: &Inputs,
        mut cam: Option<&mut Vec<PlacedMaps>>,
    ) -> Result<(Tensor<3>, Option<Tensor<2>>), InputError> {
        let m = self.config.modality();
        let mut streams = Vec::new();
        for (name, present) in [("vision", m.vision()), ("tactile", m.tactile())] {
            if !present {
                continue;
            }
            let cnn = match (name, &self.tactile_cnn) {
                ("tactile", Some(own)) => own,
                _ => self
                    .vision_cnn
                    .as_ref()
                    .ok_or_else(|| InputError::Missing(name.into()))?,
            };
            streams.push((name, cnn, x.clip(name)?));
        }
        // The streams' CNNs side by side at inference (nothing recorded).
        let untracked = streams.iter().all(|(_, _, clip)| !clip.is_autodiff());
        let maps = per_stream(streams.clone(), untracked, |(_, cnn, clip)| {
            cnn.maps(clip) // [B*L, 4c, h, w]
        });
        let mut parts = Vec::new();
        let mut mask = None;
        for ((name, _, clip), maps) in streams.into_iter().zip(maps) {
            let [b, l, ..] = clip.dims();
            let maps = match cam.as_deref_mut() {
                Some(cams) => {
                    let maps = maps.require_grad();
                    let [_, _, rows, cols] = maps.dims();
                    cams.push(PlacedMaps {
                        name: format!("{name}_cnn"),
                        maps: maps.clone(),
                        place: TokenPlace::PerFrame {
                            input: name.into(),
                            frames: l,
                            rows,
                            cols,
                            lead: 0,
                        },
                    });
                    maps
                }
                None => maps,
            };
            parts.push(FrameCnn::pool(maps, b, l)); // [B, L, 4c]
            mask = mask.or_else(|| x.mask(name));
        }
        Ok((Tensor::cat(parts, 2), mask))
    }
}

impl Network for CnnLstm {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// clips `[B, L, 3, H, W]` (and force `[B, P]`) -> logits `[B, classes]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, false)
    }

    /// The per-frame CNNs' last maps, per modality.
    fn forward_cam(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, true)
    }
}

impl CnnLstm {
    fn forward_inner(&self, x: &Inputs, cam: bool) -> Outputs {
        let mut cams = Vec::new();
        let (mut h, mask) = self
            .steps(x, cam.then_some(&mut cams))
            .expect("inputs are checked against the task before the forward");
        for lstm in &self.lstms {
            h = lstm.forward(h, None).0; // [B, L, hidden]
        }
        let mut last = last_step(h, mask); // [B, hidden]
        if self.config.samples.force_params() > 0 {
            if let Ok(force) = x.scalars("force") {
                last = Tensor::cat(vec![last, force], 1);
            }
        }
        let hidden = relu(self.fc1.forward(last));
        Outputs {
            cam: cams,
            ..Outputs::logits(vec![self.fc2.forward(hidden)])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::{fit_first_head, grasp_state_inputs};

    fn inputs(c: &CnnLstmConfig, n: usize, device: &Device) -> Inputs {
        let SamplesOf::GraspState(s) = &c.samples else {
            unreachable!("grasp-state samples")
        };
        grasp_state_inputs(s, n, device)
    }

    /// Each stream's CNN is counted at its own frame size: the GelSight
    /// frames (100 x 75) cost more than the camera's (80 x 60), by the pixel
    /// ratio 7500 / 4800, the LSTM the same for either stream alone.
    #[test]
    fn flops_count_each_stream_at_its_frame_size() {
        let with = |modality: Modality| {
            let mut c = CnnLstmConfig::grasp_state();
            if let SamplesOf::GraspState(g) = &mut c.samples {
                g.modality = modality;
            }
            c.flops()
        };
        let (vision, tactile, both) = (
            with(Modality::Vision),
            with(Modality::Tactile),
            with(Modality::Both),
        );
        // both = the two CNNs + an LSTM over twice the features; each alone
        // = its CNN + the same one-stream LSTM, so the CNNs' difference is
        // tactile - vision, and their ratio the pixel ratio.
        let cnn_ratio = |lstm: f64| (tactile - lstm) / (vision - lstm);
        assert!(tactile > vision, "{tactile} vs {vision}");
        let c = CnnLstmConfig::grasp_state();
        let (hid, f) = (c.hidden as f64, (4 * c.cnn_channels) as f64);
        let SamplesOf::GraspState(g) = &c.samples else {
            unreachable!("grasp-state samples")
        };
        let frames = g.frames as f64;
        let lstm = frames
            * (2.0 * 4.0 * hid * (f + hid)
                + (c.lstm_layers as f64 - 1.0) * 2.0 * 4.0 * hid * 2.0 * hid);
        assert!((cnn_ratio(lstm) - 7500.0 / 4800.0).abs() < 1e-9);
        assert!(both > tactile);
    }

    #[test]
    fn every_variant_gives_its_classes() {
        let device = Device::flex();
        for shared in [false, true] {
            for layers in [1, 2] {
                let c = CnnLstmConfig {
                    shared_cnn: shared,
                    lstm_layers: layers,
                    ..CnnLstmConfig::micro()
                };
                c.validate().unwrap();
                let m = c.init(&device);
                assert_eq!(m.tactile_cnn.is_some(), !shared);
                assert_eq!(m.forward(&inputs(&c, 2, &device)).logits[0].dims(), [2, 3]);
            }
        }
        let slip = CnnLstmConfig::slip();
        slip.validate().unwrap();
        let task = slip.task();
        let tactile = task.inputs.iter().find(|i| i.name == "tactile").unwrap();
        assert!(
            matches!(&tactile.kind, InputKind::Clip { clock: Clock::Follow(v), .. } if v == "vision")
        );
        let taxels = CnnLstmConfig {
            samples: SamplesOf::Slip(GvtConfig::d1()),
            ..CnnLstmConfig::slip()
        };
        assert!(taxels.validate().is_err());
    }

    #[test]
    fn micro_model_overfits_32_clips() {
        let device = Device::flex().autodiff();
        device.seed(0);
        let c = CnnLstmConfig::micro();
        let n = 32;
        let labels: Vec<i64> = (0..n as i64).map(|i| (i * 7 / 3) % 3).collect();
        let x = inputs(&c, n, &device);
        let correct = fit_first_head(c.init(&device), &x, &labels, (300, 3e-3), &device);
        assert_eq!(correct, n, "fits {correct} of {n}");
    }
}
