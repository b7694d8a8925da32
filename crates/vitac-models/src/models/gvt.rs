//! GVT-Transformer ("Generalized Visual-Tactile Transformer Network for Slip
//! Detection", Cui et al., IFAC 2020): slip now (at the window's end, binary,
//! 1 = slip everywhere in vitac) from the most recent camera frames and the
//! most recent tactile samples, which arrive at their own rates and in any
//! format.
//!
//! The network, as the paper's figure reads (widths for `d1`):
//! 1. a feature extractor per modality, chosen by the tactile input's
//!    format: a small trainable CNN per frame for camera frames and tactile
//!    images (the paper uses an ImageNet Inception-v3; no pretrained weights
//!    can be fetched here), no operation or a small MLP for taxel / force
//!    vectors, whose width comes from the data;
//! 2. temporal Conv1D (eq. 3): X_VV, X_VT from the visual features, X_TT,
//!    X_TV from the tactile ones; X_VT and X_TV land in the other modality's
//!    width;
//! 3. modal-specific transformers: sinusoidal positions, then self-attention
//!    layers per modality;
//! 4. cross-modal transformers (eq. 5-8): CMA_{T->V} takes its query from the
//!    visual running input (X_VV first, then its own previous output), keys
//!    from X_TV and values from X_TT, so its output has the tactile width;
//!    CMA_{V->T} mirrors it;
//! 5. fusion transformers per modality over [specific || cross-modal]; the
//!    last real time step of each, concatenated, -> FC -> FC -> 2 logits
//!    (eq. 9): (64 + 32) * 2 = 192 for `d1`, (64 + 64) * 2 = 256 for `d0`,
//!    as the paper's FC(192, 64) and FC(256, 64).
//!
//! Choices the paper leaves open:
//! - Widths differ between modalities in a cross-modal layer: queries and
//!   keys are projected to the value width, split over the heads; the
//!   paper's d_K = 8 is the head size at a tactile width of 32 and 4 heads,
//!   and 8 heads over 32 channels give 4 (d_K is not a free parameter here,
//!   since the head size must divide the width). The first layer's residual
//!   is a learned projection of its query into the value width (identity in
//!   later layers, where the widths agree).
//! - Blocks are pre-LayerNorm (LayerNorm on queries, keys and values
//!   separately in cross-modal layers, as MulT does), each followed by a
//!   feed-forward block of twice its width.
//! - Frames are standardised per frame and channel before the CNN, so no
//!   background colour, light gain or resolution of a particular sensor is
//!   assumed (real GelSight recordings differ in all three).
//! - Padding: inputs are padded at the end with a mask; padded steps are
//!   zeroed before the Conv1D, masked as keys everywhere, and the "last" step
//!   is each sample's last real one, so padding does not change the logits.

use crate::nn::linear::linear as fold_linear;
use crate::nn::softmax::softmax;
use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{
    Dropout, DropoutConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig,
    PaddingConfig1d,
};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::prep::Window;
use vitac_data::task::{
    HeadSpec, InputKind, InputSpec, LabelSource, Length, Sampling, StreamSel, TaskSpec,
};
use vitac_data::StreamKind;

use crate::io::{AttentionMap, InputError, Inputs, Outputs, TokenPlace};
use crate::models::str_cmfnet::Modality;
use crate::nn::attention::MultiHeadAttention;
use crate::nn::layer_norm::layer_norm;
use crate::nn::mlp::Mlp;
use crate::nn::sequence::{last_step, positions, FrameCache, FrameCnn};
use crate::zoo::{frozen_if, DataFacts, ModelSpec, Network, TrainDefaults};

/// What the tactile input is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TactileFormat {
    /// Every taxel stream's samples side by side, `[L, C]` (C from the data).
    Taxels,
    /// GelSight / DIGIT images, one CNN per frame.
    Images,
}

/// GVT-Transformer configuration; the ablations of Table 4 are fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GvtConfig {
    pub tactile_format: TactileFormat,
    /// The most recent camera frames up to t (fewer at the start: masked).
    pub vision_frames: usize,
    /// The most recent tactile samples up to t.
    pub tactile_steps: usize,
    /// Camera frames resized to (width, height).
    pub vision_size: (usize, usize),
    /// Tactile images resized to (width, height) (`Images` only).
    pub tactile_size: (usize, usize),
    /// Windows of `window_s` seconds ending every `stride_s` through lift and
    /// hold; long enough to hold `vision_frames` at the camera's rate.
    pub window_s: f64,
    pub stride_s: f64,
    /// Windows end at every stride of lift and hold, the first reading the
    /// grasp before the lift (`Sampling::Windows`'s `reach_back`): most
    /// slip comes as the lift starts. Off in runs saved before it existed.
    #[serde(default)]
    pub reach_back: bool,
    /// Channels of the per-frame CNN's three stride-2 convolutions: c, 2c, 4c.
    pub cnn_channels: usize,
    /// Hidden width of an MLP on taxel vectors (0: no operation, as the paper).
    pub taxel_hidden: usize,
    /// Taxel vectors with each channel's change since the previous sample
    /// beside them (`InputKind::Series`'s `change`; early fusion's stacked
    /// samples too): slip shows in how fast shear changes. Not in the
    /// paper; on in `small` (the README gives what it did there).
    #[serde(default)]
    pub taxel_change: bool,
    /// Conv1D output channels (visual, tactile): the widths of the two
    /// modalities' transformers.
    pub conv_channels: (usize, usize),
    pub conv_kernel: usize,
    pub conv_padding: usize,
    pub specific_layers: usize,
    pub cross_layers: usize,
    pub fusion_layers: usize,
    /// Heads of the modal-specific and cross-modal transformers.
    pub heads: usize,
    pub fusion_heads: usize,
    /// Width of the hidden FC layer (64 in both of the paper's tables).
    pub fc_hidden: usize,
    pub dropout: f64,
    pub modality: Modality,
    /// Table 4's ablations: without modal-specific or cross-modal transformers.
    pub modal_specific: bool,
    pub cross_modal: bool,
    /// Cross-entropy weight of the slip class (slip steps are rare).
    pub slip_weight: f32,
    /// Training recipe of the preset (the paper's: Adam, lr and batch per dataset).
    pub lr: f64,
    pub batch_size: usize,
    /// Channels per tactile step, set from the data (`Taxels` only).
    #[serde(default)]
    pub tactile_width: usize,
    /// While the `extractors` part is frozen, compute each frame's CNN
    /// features once and reuse them in every window and epoch that reads
    /// the frame (needs `--no-augment`: augmented frames have no identity).
    #[serde(default = "yes")]
    pub cache_frozen_features: bool,
}

fn yes() -> bool {
    true
}

/// The parts a training stage can freeze: `extractors` (the per-frame CNNs
/// and the taxel MLP: a backbone loaded with `--init-weights vision.cnn=...`)
/// and `sequence` (Conv1D, transformers and head).
pub const GVT_PARTS: &[&str] = &["extractors", "sequence"];

impl GvtConfig {
    /// Table 3 (D1): 5 camera frames against 11 taxel samples, 5 layers and 8
    /// heads everywhere, Conv1D to 64 (visual) and 32 (tactile) channels so the
    /// fused width is (64 + 32) * 2 = 192 as FC(192, 64) says; lr 1e-6 at
    /// batch 512 as the paper trains D1.
    pub fn d1() -> Self {
        GvtConfig {
            tactile_format: TactileFormat::Taxels,
            vision_frames: 5,
            tactile_steps: 11,
            vision_size: (64, 48),
            tactile_size: (64, 48),
            window_s: 0.4,
            stride_s: 0.05,
            reach_back: true,
            cnn_channels: 16,
            taxel_hidden: 0,
            taxel_change: false,
            conv_channels: (64, 32),
            conv_kernel: 1,
            conv_padding: 0,
            specific_layers: 5,
            cross_layers: 5,
            fusion_layers: 5,
            heads: 8,
            fusion_heads: 8,
            fc_hidden: 64,
            dropout: 0.1,
            modality: Modality::Both,
            modal_specific: true,
            cross_modal: true,
            slip_weight: 10.0,
            lr: 1e-6,
            batch_size: 512,
            tactile_width: 0,
            cache_frozen_features: true,
        }
    }

    /// Table 1 (D0): 8 aligned camera and GelSight frames, Conv1D to 64
    /// channels with kernel 2 and no padding, specific and cross-modal
    /// transformers of 3 layers and 4 heads, fusion of 5 layers and 4 heads,
    /// FC(256, 64), FC(64, 2); lr 5e-5 at batch 64.
    pub fn d0() -> Self {
        GvtConfig {
            tactile_format: TactileFormat::Images,
            vision_frames: 8,
            tactile_steps: 8,
            vision_size: (80, 60),
            tactile_size: (80, 60),
            window_s: 0.8,
            stride_s: 0.1,
            conv_channels: (64, 64),
            conv_kernel: 2,
            specific_layers: 3,
            cross_layers: 3,
            fusion_layers: 5,
            heads: 4,
            fusion_heads: 4,
            lr: 5e-5,
            batch_size: 64,
            slip_weight: 3.0,
            ..Self::d1()
        }
    }

    /// Test and quick-start size on taxels: one layer each, narrow widths,
    /// a learning rate that trains in a few epochs, and each taxel sample's
    /// change beside it (`taxel_change`, not the paper's).
    pub fn small() -> Self {
        GvtConfig {
            vision_size: (32, 24),
            cnn_channels: 8,
            conv_channels: (32, 16),
            specific_layers: 1,
            cross_layers: 1,
            fusion_layers: 1,
            heads: 2,
            fusion_heads: 2,
            fc_hidden: 32,
            lr: 1e-3,
            batch_size: 32,
            taxel_change: true,
            ..Self::d1()
        }
    }

    /// The fused width: each modality's [specific || cross-modal] at its last step.
    fn fused_width(&self) -> usize {
        self.modality.vision() as usize * self.fused(true)
            + self.modality.tactile() as usize * self.fused(false)
    }

    /// Width of a modality's fusion transformer: [specific || cross-modal].
    fn fused(&self, vision: bool) -> usize {
        let (dv, dt) = self.conv_channels;
        let (own, other) = if vision { (dv, dt) } else { (dt, dv) };
        if self.modality == Modality::Both && self.cross_modal {
            self.modal_specific as usize * own + other
        } else {
            own
        }
    }

    /// Steps out of the Conv1D for `n` steps in.
    fn conv_len(&self, n: usize) -> usize {
        (n + 2 * self.conv_padding + 1).saturating_sub(self.conv_kernel)
    }

    /// Features per step out of a modality's extractor.
    pub(crate) fn extracted(&self, vision: bool) -> usize {
        match (vision, self.tactile_format) {
            (true, _) | (false, TactileFormat::Images) => 4 * self.cnn_channels,
            (false, TactileFormat::Taxels) if self.taxel_hidden > 0 => self.taxel_hidden,
            (false, TactileFormat::Taxels) => self.tactile_width.max(1),
        }
    }
}

impl ModelSpec for GvtConfig {
    type Network = Gvt;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("d1", Self::d1()),
            ("d0", Self::d0()),
            ("small", Self::small()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        let (dv, dt) = self.conv_channels;
        let mut widths = Vec::new();
        for (vision, name, own) in [(true, "visual", dv), (false, "tactile", dt)] {
            if (vision && self.modality.vision()) || (!vision && self.modality.tactile()) {
                widths.push((name, own, self.heads, "heads"));
                widths.push((name, self.fused(vision), self.fusion_heads, "fusion_heads"));
            }
        }
        for (what, width, heads, field) in widths {
            if heads == 0 || !width.is_multiple_of(heads) {
                return Err(format!(
                    "the {what} width {width} does not split into {field} = {heads}"
                ));
            }
        }
        for (what, n) in [
            ("vision_frames", self.vision_frames),
            ("tactile_steps", self.tactile_steps),
        ] {
            if self.conv_len(n) == 0 {
                return Err(format!(
                    "{what} = {n} is shorter than the Conv1D kernel {} (padding {})",
                    self.conv_kernel, self.conv_padding
                ));
            }
        }
        if !self.modal_specific && !self.cross_modal {
            return Err("modal_specific and cross_modal cannot both be off".into());
        }
        let both = self.modality.vision() && self.modality.tactile();
        if !self.modal_specific && !both {
            // One modality has no cross-modal transformer: the specific
            // layers are all there is, and would be kept silently.
            return Err(
                "modal_specific = false needs both modalities (one has no cross-modal transformer)"
                    .into(),
            );
        }
        if self.conv_kernel == 0 || self.cnn_channels == 0 || self.fc_hidden == 0 {
            return Err("conv_kernel, cnn_channels and fc_hidden must be positive".into());
        }
        if !(self.slip_weight.is_finite() && self.slip_weight > 0.0) {
            return Err(format!("slip_weight {} must be positive", self.slip_weight));
        }
        Ok(())
    }

    fn task(&self) -> TaskSpec {
        let mut inputs = Vec::new();
        if self.modality.vision() {
            inputs.push(InputSpec::new(
                "vision",
                InputKind::Clip {
                    streams: StreamSel::kind(StreamKind::Rgb),
                    length: Length::UpTo(self.vision_frames),
                    size: self.vision_size,
                    clock: Default::default(),
                },
            ));
        }
        if self.modality.tactile() {
            inputs.push(InputSpec::new(
                "tactile",
                match self.tactile_format {
                    TactileFormat::Taxels => InputKind::Series {
                        streams: StreamSel::all_of(StreamKind::Taxel),
                        length: Length::UpTo(self.tactile_steps),
                        normalise: true,
                        until: None,
                        change: self.taxel_change,
                    },
                    TactileFormat::Images => InputKind::Clip {
                        streams: StreamSel::kind(StreamKind::TactileImage),
                        length: Length::UpTo(self.tactile_steps),
                        size: self.tactile_size,
                        clock: Default::default(),
                    },
                },
            ));
        }
        TaskSpec {
            sampling: Sampling::Windows {
                within: Window::Lift,
                length_s: self.window_s,
                stride_s: self.stride_s,
                reach_back: self.reach_back,
            },
            inputs,
            heads: vec![HeadSpec {
                class_weights: Some(vec![1.0, self.slip_weight]),
                ..HeadSpec::new("slip", LabelSource::SlipAtEnd)
            }],
        }
    }

    fn init(&self, device: &Device) -> Gvt {
        Gvt::new(self, device)
    }

    fn flops(&self) -> f64 {
        let (dv, dt) = (self.conv_channels.0 as f64, self.conv_channels.1 as f64);
        let c = self.cnn_channels as f64;
        // Three stride-2 3x3 convolutions: pixels / 4, / 16, / 64 outputs.
        let cnn = |(w, h): (usize, usize)| {
            let px = (w * h) as f64;
            2.0 * 9.0
                * (px / 4.0 * 3.0 * c + px / 16.0 * c * 2.0 * c + px / 64.0 * 2.0 * c * 4.0 * c)
        };
        let lv = self.conv_len(self.vision_frames) as f64;
        let lt = self.conv_len(self.tactile_steps) as f64;
        // A transformer layer of width d over l queries and m keys: projections, scores, MLP (x2).
        let layer =
            |d: f64, l: f64, m: f64| 2.0 * (4.0 * l * d * d + 2.0 * l * m * d + 4.0 * l * d * d);
        let mut f = 0.0;
        if self.modality.vision() {
            f += self.vision_frames as f64 * cnn(self.vision_size);
        }
        if self.modality.tactile() && self.tactile_format == TactileFormat::Images {
            f += self.tactile_steps as f64 * cnn(self.tactile_size);
        }
        let (sl, cl, fl) = (
            self.specific_layers as f64,
            self.cross_layers as f64,
            self.fusion_layers as f64,
        );
        if self.modal_specific {
            f += sl * (layer(dv, lv, lv) + layer(dt, lt, lt));
        }
        if self.cross_modal && self.modality == Modality::Both {
            f += cl * (layer(dt, lv, lt) + layer(dv, lt, lv));
        }
        f + fl * (layer(dv + dt, lv, lv) + layer(dv + dt, lt, lt))
            + 2.0 * self.fused_width() as f64 * self.fc_hidden as f64
    }

    fn fit_to_data(&mut self, facts: &DataFacts) {
        if self.tactile_format == TactileFormat::Taxels {
            if let Some(&c) = facts.shapes.get("tactile").and_then(|s| s.last()) {
                self.tactile_width = c;
            }
        }
    }

    /// The paper trains with Adam: the engine's AdamW without weight decay.
    fn parts() -> &'static [&'static str] {
        GVT_PARTS
    }

    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults {
            weight_decay: Some(0.0),
            select_macro_f1: true,
            ..TrainDefaults::recipe(self.lr, self.batch_size)
        }
    }
}

/// A Xavier-initialised linear layer (the paper initialises with Xavier;
/// convolutions keep Burn's default, which Burn's Xavier cannot size for them).
fn linear(i: usize, o: usize, device: &Device) -> Linear {
    LinearConfig::new(i, o)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device)
}

/// A masked temporal Conv1D over `[B, L, C]`.
#[derive(Module, Debug)]
pub struct TemporalConv {
    pub conv: Conv1d,
    pub kernel: usize,
    pub padding: usize,
}

impl TemporalConv {
    fn new(i: usize, o: usize, kernel: usize, padding: usize, device: &Device) -> Self {
        TemporalConv {
            conv: Conv1dConfig::new(i, o, kernel)
                .with_padding(PaddingConfig1d::Explicit(padding, padding))
                .init(device),
            kernel,
            padding,
        }
    }

    /// x `[B, L, C]`, mask `[B, L]` -> `[B, L', C']` and its mask, with
    /// L' = L + 2 padding - kernel + 1. Padded steps are zeroed first, so a
    /// real output step equals the unpadded sequence's.
    fn forward(&self, x: Tensor<3>, mask: Option<Tensor<2>>) -> (Tensor<3>, Option<Tensor<2>>) {
        let [b, l, _] = x.dims();
        let x = match &mask {
            Some(m) => x * m.clone().reshape([b, l, 1]),
            None => x,
        };
        let y = self.conv.forward(x.swap_dims(1, 2)).swap_dims(1, 2);
        let out = y.dims()[1];
        // Output i is real iff its last input, i + kernel - 1 - padding, is
        // before the sequence's end plus the right padding.
        let mask = mask.map(|m| {
            let ones = Tensor::<2>::ones([b, 2 * self.padding], &m.device());
            let ext = if self.padding > 0 {
                Tensor::cat(vec![ones, m], 1)
            } else {
                m
            };
            ext.narrow(1, self.kernel - 1, out)
        });
        (y, mask)
    }
}

/// Pre-LN self-attention block (attention, then a feed-forward of 2x width).
#[derive(Module, Debug)]
pub struct SelfBlock {
    pub norm1: LayerNorm,
    pub attention: MultiHeadAttention,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub dropout: Dropout,
}

impl SelfBlock {
    pub(crate) fn new(d: usize, heads: usize, dropout: f64, device: &Device) -> Self {
        SelfBlock {
            norm1: LayerNormConfig::new(d).init(device),
            attention: MultiHeadAttention::new(d, heads, device),
            norm2: LayerNormConfig::new(d).init(device),
            mlp: Mlp::new(d, 2, device),
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    /// x `[B, L, d]`, mask `[B, L]` -> `[B, L, d]`.
    pub(crate) fn forward(&self, x: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<3> {
        let h = layer_norm(&self.norm1, x.clone());
        let a = self.attention.forward_context_masked(h.clone(), h, mask);
        let x = x + self.dropout.forward(a);
        let m = self.mlp.forward(layer_norm(&self.norm2, x.clone()));
        x + self.dropout.forward(m)
    }
}

/// One cross-modal attention layer (eq. 5-8) whose query, key and value
/// inputs may have three widths; the output has the value width.
#[derive(Module, Debug)]
pub struct CrossLayer {
    pub norm_q: LayerNorm,
    pub norm_k: LayerNorm,
    pub norm_v: LayerNorm,
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub output: Linear,
    /// Query -> value width for the residual where the widths differ.
    pub residual: Option<Linear>,
    pub norm_mlp: LayerNorm,
    pub mlp: Mlp,
    pub dropout: Dropout,
    pub heads: usize,
}

impl CrossLayer {
    fn new(
        (dq, dk, dv): (usize, usize, usize),
        heads: usize,
        dropout: f64,
        device: &Device,
    ) -> Self {
        CrossLayer {
            norm_q: LayerNormConfig::new(dq).init(device),
            norm_k: LayerNormConfig::new(dk).init(device),
            norm_v: LayerNormConfig::new(dv).init(device),
            query: linear(dq, dv, device),
            key: linear(dk, dv, device),
            value: linear(dv, dv, device),
            output: linear(dv, dv, device),
            residual: (dq != dv).then(|| linear(dq, dv, device)),
            norm_mlp: LayerNormConfig::new(dv).init(device),
            mlp: Mlp::new(dv, 2, device),
            dropout: DropoutConfig::new(dropout).init(),
            heads,
        }
    }

    /// The attention alone: q `[B, Lq, dq]`, k `[B, Lk, dk]`, v `[B, Lk, dv]`,
    /// key mask `[B, Lk]` -> (output projection of the context `[B, Lq, dv]`,
    /// weights `[B, heads, Lq, Lk]`).
    fn attend(
        &self,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        key_mask: Option<Tensor<2>>,
    ) -> (Tensor<3>, Tensor<4>) {
        let [b, lq, _] = q.dims();
        let lk = k.dims()[1];
        let d = self.value.weight.dims()[1];
        let (h, hd) = (self.heads, d / self.heads);
        let split = |x: Tensor<3>, l: usize| x.reshape([b, l, h, hd]).swap_dims(1, 2);
        let qh = split(fold_linear(&self.query, layer_norm(&self.norm_q, q)), lq);
        let kh = split(fold_linear(&self.key, layer_norm(&self.norm_k, k)), lk);
        let vh = split(fold_linear(&self.value, layer_norm(&self.norm_v, v)), lk);
        let mut scores = qh.matmul(kh.swap_dims(2, 3)).div_scalar((hd as f32).sqrt());
        if let Some(m) = key_mask {
            scores = scores + m.sub_scalar(1.0).mul_scalar(1e9).reshape([b, 1, 1, lk]);
        }
        let weights = softmax(scores, 3);
        let context = weights
            .clone()
            .matmul(vh)
            .swap_dims(1, 2)
            .reshape([b, lq, d]);
        (fold_linear(&self.output, context), weights)
    }

    /// The layer: residual + attention, then residual + feed-forward; shapes
    /// as [`attend`](Self::attend).
    fn forward(
        &self,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        key_mask: Option<Tensor<2>>,
    ) -> (Tensor<3>, Tensor<4>) {
        let (attended, weights) = self.attend(q.clone(), k, v, key_mask);
        let base = match &self.residual {
            Some(r) => r.forward(q),
            None => q,
        };
        let x = base + self.dropout.forward(attended);
        let m = self.mlp.forward(layer_norm(&self.norm_mlp, x.clone()));
        (x + self.dropout.forward(m), weights)
    }
}

/// A stack of cross-modal layers: CMA_{src -> dst}.
#[derive(Module, Debug)]
pub struct CrossTransformer {
    pub layers: Vec<CrossLayer>,
}

impl CrossTransformer {
    /// `dq`: the destination's own width (its first query), `dk`: the keys'
    /// (the source mapped into the destination's width), `dv`: the source's.
    fn new(
        (dq, dk, dv): (usize, usize, usize),
        n: usize,
        heads: usize,
        dropout: f64,
        device: &Device,
    ) -> Self {
        CrossTransformer {
            layers: (0..n)
                .map(|i| {
                    let q = if i == 0 { dq } else { dv };
                    CrossLayer::new((q, dk, dv), heads, dropout, device)
                })
                .collect(),
        }
    }

    /// Later layers replace only the query with the previous output.
    fn forward(
        &self,
        query: Tensor<3>,
        keys: Tensor<3>,
        values: Tensor<3>,
        key_mask: Option<Tensor<2>>,
    ) -> (Tensor<3>, Option<Tensor<4>>) {
        let mut x = query;
        let mut last = None;
        for layer in &self.layers {
            let (y, w) = layer.forward(x, keys.clone(), values.clone(), key_mask.clone());
            x = y;
            last = Some(w);
        }
        (x, last)
    }
}

/// One modality's path before fusion.
#[derive(Module, Debug)]
pub struct Branch {
    pub cnn: Option<FrameCnn>,
    pub taxel_mlp: Option<Linear>,
    /// To this modality's own width (X_VV or X_TT).
    pub own: TemporalConv,
    /// To the other modality's width (X_VT or X_TV).
    pub to_other: Option<TemporalConv>,
    pub specific: Vec<SelfBlock>,
    /// Whether the specific sequence (X_VV or X_TT through `specific`) is
    /// fused: off only in the no-modal-specific ablation.
    #[module(skip)]
    pub fuse_specific: bool,
    /// CMA_{other -> this}.
    pub cross: Option<CrossTransformer>,
    pub fusion: Vec<SelfBlock>,
    /// The CNN's features by frame, while the CNN is frozen.
    #[module(skip)]
    pub cache: Option<FrameCache>,
}

/// A branch's sequences after the Conv1D.
struct Projected {
    own: Tensor<3>,
    to_other: Option<Tensor<3>>,
    mask: Option<Tensor<2>>,
}

impl Branch {
    /// Features `[B, L, F]` -> Conv1D outputs with positions.
    fn project(&self, features: Tensor<3>, mask: Option<Tensor<2>>) -> Projected {
        let features = match &self.taxel_mlp {
            Some(mlp) => relu(mlp.forward(features)),
            None => features,
        };
        let (own, out_mask) = self.own.forward(features.clone(), mask.clone());
        let [_, l, d] = own.dims();
        let device = own.device();
        let to_other = self.to_other.as_ref().map(|c| {
            let y = c.forward(features, mask).0;
            let dd = y.dims()[2];
            y + positions(l, dd, &device)
        });
        Projected {
            own: own + positions(l, d, &device),
            to_other,
            mask: out_mask,
        }
    }
}

#[derive(Module, Debug)]
pub struct Gvt {
    pub vision: Option<Branch>,
    pub tactile: Option<Branch>,
    pub fc1: Linear,
    pub fc2: Linear,
    pub dropout: Dropout,
    #[module(skip)]
    pub config: GvtConfig,
}

impl Gvt {
    fn new(c: &GvtConfig, device: &Device) -> Self {
        let (dv, dt) = c.conv_channels;
        let two = c.modality == Modality::Both;
        let cross = two && c.cross_modal;
        let branch = |vision: bool| {
            let (own, other) = if vision { (dv, dt) } else { (dt, dv) };
            let input = c.extracted(vision);
            let images = vision || c.tactile_format == TactileFormat::Images;
            let conv =
                |o: usize| TemporalConv::new(input, o, c.conv_kernel, c.conv_padding, device);
            let fused = c.fused(vision);
            Branch {
                cnn: images.then(|| FrameCnn::new(c.cnn_channels, device)),
                taxel_mlp: (!images && c.taxel_hidden > 0)
                    .then(|| linear(c.tactile_width.max(1), c.taxel_hidden, device)),
                own: conv(own),
                // X_VT feeds CMA_{V->T}'s keys; X_TV feeds CMA_{T->V}'s.
                to_other: cross.then(|| conv(other)),
                specific: if c.modal_specific || !cross {
                    (0..c.specific_layers)
                        .map(|_| SelfBlock::new(own, c.heads, c.dropout, device))
                        .collect()
                } else {
                    vec![]
                },
                fuse_specific: c.modal_specific || !cross,
                // CMA_{other -> this}: query width own, keys X_{other->this} (own), values other's.
                cross: cross.then(|| {
                    CrossTransformer::new(
                        (own, own, other),
                        c.cross_layers,
                        c.heads,
                        c.dropout,
                        device,
                    )
                }),
                fusion: (0..c.fusion_layers)
                    .map(|_| SelfBlock::new(fused, c.fusion_heads, c.dropout, device))
                    .collect(),
                cache: None,
            }
        };
        Gvt {
            vision: c.modality.vision().then(|| branch(true)),
            tactile: c.modality.tactile().then(|| branch(false)),
            fc1: linear(c.fused_width(), c.fc_hidden, device),
            fc2: linear(c.fc_hidden, 2, device),
            dropout: DropoutConfig::new(c.dropout).init(),
            config: c.clone(),
        }
    }

    /// A modality's features `[B, L, F]` and mask.
    fn features(branch: &Branch, x: &Inputs, name: &str) -> Option<(Tensor<3>, Option<Tensor<2>>)> {
        let mask = x.mask(name);
        match &branch.cnn {
            Some(cnn) => x.clip(name).ok().map(|clip| {
                let features = match (&branch.cache, x.keys(name)) {
                    (Some(cache), Some(keys)) => cache.forward(cnn, clip, keys),
                    _ => cnn.forward(clip),
                };
                (features, mask)
            }),
            None => x.series(name).ok().map(|s| (s, mask)),
        }
    }

    /// Frames the frozen CNNs have computed through their caches (vision,
    /// tactile; 0 without a cache).
    pub fn frames_computed(&self) -> (usize, usize) {
        let of = |b: &Option<Branch>| {
            b.as_ref()
                .and_then(|b| b.cache.as_ref())
                .map_or(0, FrameCache::frames_computed)
        };
        (of(&self.vision), of(&self.tactile))
    }
}

impl Branch {
    /// The branch with its extractor and / or its sequence part frozen; a
    /// frozen CNN keeps its feature cache while its weights stay those the
    /// cache was filled with (the engine re-freezes every epoch), and gets
    /// a fresh one otherwise, when `cache` is set.
    fn with_frozen(self, extractors: bool, sequence: bool, cache: bool) -> Self {
        let cache = match (extractors && cache, self.cache, &self.cnn) {
            (true, Some(c), Some(cnn)) if c.fits(cnn) => Some(c),
            (true, _, Some(cnn)) => Some(FrameCache::for_weights(cnn)),
            _ => None,
        };
        Branch {
            cache,
            cnn: self.cnn.map(|m| frozen_if(m, extractors)),
            taxel_mlp: self.taxel_mlp.map(|m| frozen_if(m, extractors)),
            own: frozen_if(self.own, sequence),
            to_other: self.to_other.map(|m| frozen_if(m, sequence)),
            specific: self
                .specific
                .into_iter()
                .map(|m| frozen_if(m, sequence))
                .collect(),
            fuse_specific: self.fuse_specific,
            cross: self.cross.map(|m| frozen_if(m, sequence)),
            fusion: self
                .fusion
                .into_iter()
                .map(|m| frozen_if(m, sequence))
                .collect(),
        }
    }
}

impl Network for Gvt {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    fn with_frozen(self, frozen: &[&str]) -> Self {
        let (extractors, sequence) = (frozen.contains(&"extractors"), frozen.contains(&"sequence"));
        let cache = self.config.cache_frozen_features;
        Gvt {
            vision: self
                .vision
                .map(|b| b.with_frozen(extractors, sequence, cache)),
            tactile: self
                .tactile
                .map(|b| b.with_frozen(extractors, sequence, cache)),
            fc1: frozen_if(self.fc1, sequence),
            fc2: frozen_if(self.fc2, sequence),
            dropout: self.dropout,
            config: self.config,
        }
    }

    /// Every sample must have at least one Conv1D output step (a sample
    /// shorter than the kernel would attend only padding), and taxel widths
    /// must be the data's the model was fitted to.
    fn check(&self, x: &Inputs) -> Result<(), InputError> {
        let c = &self.config;
        for name in ["vision", "tactile"] {
            let Some(input) = x.get(name) else { continue };
            let full = input.values.dims().get(1).copied().unwrap_or(0);
            let shortest = match &input.mask {
                Some(m) => m
                    .clone()
                    .sum_dim(1)
                    .into_data()
                    .iter::<f32>()
                    .fold(f32::MAX, f32::min)
                    .round() as usize,
                None => full,
            };
            if c.conv_len(shortest) == 0 {
                return Err(InputError::Shape {
                    input: name.into(),
                    expected: format!(
                        "at least {} steps a sample (the Conv1D kernel {} with padding {})",
                        c.conv_kernel.saturating_sub(2 * c.conv_padding),
                        c.conv_kernel,
                        c.conv_padding
                    ),
                    found: format!("a sample of {shortest}"),
                });
            }
        }
        if c.tactile_format != TactileFormat::Taxels || !c.modality.tactile() {
            return Ok(());
        }
        match x.get("tactile").map(|i| i.values.dims()) {
            Some(dims) if dims.last() != Some(&c.tactile_width) => Err(InputError::Shape {
                input: "tactile".into(),
                expected: format!("{} channels a step, as in training", c.tactile_width),
                found: format!("{:?}", dims),
            }),
            _ => Ok(()),
        }
    }

    /// vision `[B, Lv, 3, H, W]`, tactile `[B, Lt, C]` or `[B, Lt, 3, H, W]`,
    /// each with a `[B, L]` mask -> slip logits `[B, 2]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        let paths = [
            self.vision.as_ref().zip(Some("vision")),
            self.tactile.as_ref().zip(Some("tactile")),
        ];
        // Extract and project each modality (eq. 3).
        let projected: Vec<Option<Projected>> = paths
            .iter()
            .map(|p| {
                p.and_then(|(branch, name)| {
                    let (f, m) = Self::features(branch, x, name)?;
                    Some(branch.project(f, m))
                })
            })
            .collect();
        let mut fused = Vec::new();
        let mut attention = Vec::new();
        for (i, (path, mine)) in paths.iter().zip(&projected).enumerate() {
            let (Some((branch, name)), Some(mine)) = (path, mine) else {
                continue;
            };
            // Modal-specific transformer over X_VV (or X_TT).
            let mut specific = mine.own.clone();
            for block in &branch.specific {
                specific = block.forward(specific, mine.mask.clone());
            }
            let mut parts = Vec::new();
            if branch.fuse_specific {
                parts.push(specific);
            }
            // CMA_{other -> this}: Q this modality, K X_{other->this}, V X_{other,other}.
            if let (Some(cross), Some(Some(other))) = (&branch.cross, projected.get(1 - i)) {
                if let Some(keys) = &other.to_other {
                    let (y, w) = cross.forward(
                        mine.own.clone(),
                        keys.clone(),
                        other.own.clone(),
                        other.mask.clone(),
                    );
                    parts.push(y);
                    if let Some(w) = w {
                        let from = if i == 0 { "tactile" } else { "vision" };
                        let map = AttentionMap::new(format!("cross.{from}_to_{name}"), w);
                        // Steps map to inputs only where the Conv1D adds no padding.
                        let steps = |input: &str| TokenPlace::Steps {
                            input: input.into(),
                            span: self.config.conv_kernel,
                        };
                        attention.push(match self.config.conv_padding {
                            0 => map.placed(steps(name), steps(from)),
                            _ => map,
                        });
                    }
                }
            }
            let mut h = Tensor::cat(parts, 2);
            for block in &branch.fusion {
                h = block.forward(h, mine.mask.clone());
            }
            fused.push(last_step(h, mine.mask.clone()));
        }
        let joint = Tensor::cat(fused, 1);
        let hidden = self.dropout.forward(relu(self.fc1.forward(joint)));
        Outputs {
            logits: vec![self.fc2.forward(hidden)],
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

    fn fitted(mut c: GvtConfig, width: usize) -> GvtConfig {
        c.fit_to_data(&DataFacts {
            shapes: [("tactile".to_string(), vec![c.tactile_steps, width])].into(),
            head_classes: vec![2],
        });
        c
    }

    fn inputs(c: &GvtConfig, b: usize, device: &Device) -> Inputs {
        let clip = |l: usize, (w, h): (usize, usize)| {
            Values::R5(Tensor::random(
                [b, l, 3, h, w],
                Distribution::Uniform(0.0, 1.0),
                device,
            ))
        };
        let tactile = match c.tactile_format {
            TactileFormat::Taxels => Values::R3(Tensor::random(
                [b, c.tactile_steps, c.tactile_width],
                Distribution::Normal(0.0, 1.0),
                device,
            )),
            TactileFormat::Images => clip(c.tactile_steps, c.tactile_size),
        };
        let mut x = Inputs::new();
        if c.modality.vision() {
            x.insert("vision", clip(c.vision_frames, c.vision_size), None);
        }
        if c.modality.tactile() {
            x.insert("tactile", tactile, None);
        }
        x
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn presets_and_every_ablation_give_two_logits() {
        let device = Device::flex();
        // The paper's fused widths: FC(192, 64) for D1, FC(256, 64) for D0.
        assert_eq!(fitted(GvtConfig::d1(), 96).fused_width(), 192);
        assert_eq!(GvtConfig::d0().fused_width(), 256);
        let small = fitted(GvtConfig::small(), 96);
        for modality in [Modality::Both, Modality::Vision, Modality::Tactile] {
            for (specific, cross) in [(true, true), (false, true), (true, false)] {
                if !specific && modality != Modality::Both {
                    continue; // refused: see an_ablation_without_its_part_is_refused
                }
                let c = GvtConfig {
                    modality,
                    modal_specific: specific,
                    cross_modal: cross,
                    ..small.clone()
                };
                c.validate().unwrap();
                let out = c.init(&device).forward(&inputs(&c, 2, &device));
                assert_eq!(
                    out.logits[0].dims(),
                    [2, 2],
                    "{modality:?} {specific} {cross}"
                );
                let maps = if modality == Modality::Both && cross {
                    2
                } else {
                    0
                };
                assert_eq!(out.attention.len(), maps);
            }
        }
        // Heads are checked against the widths built: vision-only fuses 32 channels.
        let odd = GvtConfig {
            modality: Modality::Vision,
            fusion_heads: 3,
            ..small.clone()
        };
        assert!(odd.validate().unwrap_err().contains("fusion_heads = 3"));
        // No specific layers: X_VV and X_TT (with positions) go to fusion as they are.
        let bare = GvtConfig {
            specific_layers: 0,
            ..small.clone()
        };
        let out = bare.init(&device).forward(&inputs(&bare, 2, &device));
        assert_eq!(out.logits[0].dims(), [2, 2]);
        for c in [fitted(GvtConfig::d1(), 96), GvtConfig::d0()] {
            let out = c.init(&device).forward(&inputs(&c, 1, &device));
            assert_eq!(out.logits[0].dims(), [1, 2]);
        }
    }

    /// With one key, softmax weights are 1: the attention returns that key's
    /// value projection (through the output projection) to every query,
    /// whatever the queries are.
    #[test]
    fn cross_attention_with_one_key_returns_its_value() {
        let device = Device::flex();
        let layer = CrossLayer::new((6, 4, 8), 2, 0.0, &device);
        let q = Tensor::<3>::random([1, 3, 6], Distribution::Normal(0.0, 1.0), &device);
        let k = Tensor::<3>::random([1, 1, 4], Distribution::Normal(0.0, 1.0), &device);
        let v = Tensor::<3>::random([1, 1, 8], Distribution::Normal(0.0, 1.0), &device);
        let (attended, w) = layer.attend(q, k, v.clone(), None);
        let w: Vec<f32> = w.into_data().try_to_vec().unwrap();
        assert!(w.iter().all(|&x| (x - 1.0).abs() < 1e-6));
        let expected: Vec<f32> = layer
            .output
            .forward(layer.value.forward(layer.norm_v.forward(v)))
            .into_data()
            .try_to_vec()
            .unwrap();
        let got: Vec<f32> = attended.into_data().try_to_vec().unwrap();
        for (i, g) in got.iter().enumerate() {
            assert!(
                (g - expected[i % 8]).abs() < 1e-5,
                "{i}: {g} vs {}",
                expected[i % 8]
            );
        }
    }

    #[test]
    fn frozen_cnn_features_are_computed_once_and_change_nothing() {
        let device = Device::flex();
        let c = GvtConfig {
            tactile_format: TactileFormat::Images,
            ..GvtConfig::small()
        };
        let model = c.init(&device);
        // Two overlapping windows over one frame pool per modality: sample b
        // reads frames b .. b + L, so they share all but one frame, as
        // windows a stride apart do; keys are the frames' indices.
        let mut x = Inputs::new();
        for (name, l, (w, h), offset) in [
            ("vision", c.vision_frames, c.vision_size, 0u64),
            ("tactile", c.tactile_steps, c.tactile_size, 1000),
        ] {
            let pool =
                Tensor::<4>::random([l + 1, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
            let window = |b: usize| pool.clone().narrow(0, b, l).unsqueeze_dim::<5>(0);
            x.insert(
                name,
                Values::R5(Tensor::cat(vec![window(0), window(1)], 0)),
                None,
            );
            let keys = (0..2u64)
                .flat_map(|b| (0..l as u64).map(move |k| Some(offset + b + k)))
                .collect();
            x.set_keys(name, keys);
        }
        let plain = values(model.forward(&x).logits[0].clone());
        let frozen = model.with_frozen(&["extractors"]);
        let cached = values(frozen.forward(&x).logits[0].clone());
        for (p, q) in plain.iter().zip(&cached) {
            assert!((p - q).abs() < 1e-5, "{plain:?} vs {cached:?}");
        }
        let distinct = (c.vision_frames + 1, c.tactile_steps + 1);
        assert_eq!(frozen.frames_computed(), distinct, "each frame once");
        let again = values(frozen.forward(&x).logits[0].clone());
        assert_eq!(again, cached);
        assert_eq!(frozen.frames_computed(), distinct, "nothing recomputed");
        // Frozen again (the engine does so every epoch), the cache is kept...
        let refrozen = frozen.with_frozen(&["extractors"]);
        assert_eq!(values(refrozen.forward(&x).logits[0].clone()), cached);
        assert_eq!(refrozen.frames_computed(), distinct, "kept across epochs");
        // ... unfrozen it is gone, and new weights (a stage's copy) start a new one.
        let unfrozen = refrozen.with_frozen(&[]);
        assert_eq!(unfrozen.frames_computed(), (0, 0));
        let mut changed = unfrozen.with_frozen(&["extractors"]);
        changed.vision = changed.vision.map(|mut b| {
            b.cnn = Some(FrameCnn::new(c.cnn_channels, &device));
            b.with_frozen(true, false, true)
        });
        changed.forward(&x);
        assert_eq!(
            changed.frames_computed().0,
            distinct.0,
            "recomputed for new weights"
        );
    }

    /// `modal_specific = false` with one modality would change nothing (there
    /// is no cross-modal transformer to keep): refused, not ignored.
    #[test]
    fn an_ablation_without_its_part_is_refused() {
        let tactile_only = GvtConfig {
            modality: Modality::Tactile,
            ..GvtConfig::small()
        };
        assert!(tactile_only.validate().is_ok());
        let err = GvtConfig {
            modal_specific: false,
            ..tactile_only
        }
        .validate()
        .unwrap_err();
        assert!(err.contains("both modalities"), "{err}");
        assert!(GvtConfig {
            modal_specific: false,
            ..GvtConfig::small()
        }
        .validate()
        .is_ok());
    }

    /// Unequal lengths (5 frames against 11 taxel steps), padded in a batch:
    /// the padded sample's logits equal its unpadded ones, and gradients flow.
    #[test]
    fn padding_does_not_change_the_logits() {
        let device = Device::flex();
        device.seed(0);
        for base in [
            GvtConfig::small(),
            GvtConfig {
                conv_kernel: 2,
                conv_padding: 1,
                ..GvtConfig::small()
            },
        ] {
            let c = fitted(base, 12);
            let m = c.init(&device);
            let real_v =
                Tensor::<5>::random([1, 3, 3, 24, 32], Distribution::Uniform(0.0, 1.0), &device);
            let real_t = Tensor::<3>::random([1, 7, 12], Distribution::Normal(0.0, 1.0), &device);
            let short = Inputs::new()
                .with("vision", Values::R5(real_v.clone()), None)
                .with("tactile", Values::R3(real_t.clone()), None);
            let pad_v =
                Tensor::<5>::random([1, 2, 3, 24, 32], Distribution::Uniform(0.0, 1.0), &device);
            let pad_t = Tensor::<3>::random([1, 4, 12], Distribution::Uniform(20.0, 40.0), &device);
            let mask = |real: usize, all: usize| {
                let v: Vec<f32> = (0..all).map(|i| (i < real) as u8 as f32).collect();
                Tensor::<2>::from_data(TensorData::new(v, [1, all]), &device)
            };
            let padded = Inputs::new()
                .with(
                    "vision",
                    Values::R5(Tensor::cat(vec![real_v, pad_v], 1)),
                    Some(mask(3, 5)),
                )
                .with(
                    "tactile",
                    Values::R3(Tensor::cat(vec![real_t, pad_t], 1)),
                    Some(mask(7, 11)),
                );
            let a = values(m.forward(&short).logits[0].clone());
            let b = values(m.forward(&padded).logits[0].clone());
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() < 1e-4, "{a:?} vs {b:?}");
            }
            // Without its masks the padding would change them.
            let mut unmasked = Inputs::new();
            for name in ["vision", "tactile"] {
                unmasked.insert(name, padded.get(name).unwrap().values.clone(), None);
            }
            let u = values(m.forward(&unmasked).logits[0].clone());
            assert!(a.iter().zip(&u).any(|(p, q)| (p - q).abs() > 1e-3));
        }
    }

    /// A sample shorter than the Conv1D kernel would attend only padding:
    /// refused with the reason, where a full-length batch passes.
    #[test]
    fn samples_shorter_than_the_kernel_are_refused() {
        let device = Device::flex();
        let c = GvtConfig {
            conv_kernel: 2,
            ..fitted(GvtConfig::small(), 12)
        };
        let m = c.init(&device);
        let mut x = inputs(&c, 2, &device);
        m.check(&x).unwrap();
        let one_frame = Tensor::<2>::from_data(
            TensorData::new(
                vec![1.0f32, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                [2, 5],
            ),
            &device,
        );
        let vision = x.get("vision").unwrap().values.clone();
        x.insert("vision", vision, Some(one_frame));
        let e = m.check(&x).unwrap_err().to_string();
        assert!(e.contains("a sample of 1"), "{e}");
    }

    /// Forward and backward on unequal, padded lengths reach every branch.
    #[test]
    fn gradients_flow_through_both_branches() {
        use burn::optim::GradientsParams;
        let device = Device::flex().autodiff();
        let c = fitted(GvtConfig::small(), 12);
        let m = c.init(&device);
        let mask = |real: usize, all: usize| {
            let v: Vec<f32> = (0..2 * all)
                .map(|i| (i % all < real) as u8 as f32)
                .collect();
            Tensor::<2>::from_data(TensorData::new(v, [2, all]), &device)
        };
        let x = Inputs::new()
            .with(
                "vision",
                Values::R5(Tensor::random(
                    [2, 5, 3, 24, 32],
                    Distribution::Uniform(0.0, 1.0),
                    &device,
                )),
                Some(mask(4, 5)),
            )
            .with(
                "tactile",
                Values::R3(Tensor::random(
                    [2, 11, 12],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                )),
                Some(mask(9, 11)),
            );
        let loss = m.forward(&x).logits[0].clone().powi_scalar(2).sum();
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        let norm3 = |id| {
            grads
                .get::<3>(id)
                .map(|g| g.abs().sum().into_scalar::<f32>())
        };
        let norm4 = |id| {
            grads
                .get::<4>(id)
                .map(|g| g.abs().sum().into_scalar::<f32>())
        };
        let (v, t) = (m.vision.as_ref().unwrap(), m.tactile.as_ref().unwrap());
        for (name, norm) in [
            ("vision conv1d", norm3(v.own.conv.weight.id)),
            ("tactile conv1d", norm3(t.own.conv.weight.id)),
            (
                "tactile to vision conv1d",
                norm3(t.to_other.as_ref().unwrap().conv.weight.id),
            ),
            (
                "vision cnn",
                norm4(v.cnn.as_ref().unwrap().convs[0].weight.id),
            ),
        ] {
            assert!(norm.unwrap_or(0.0) > 0.0, "{name}: no gradient");
        }
    }

    /// Real gradient flow end to end: the small model fits 32 windows with
    /// arbitrary labels (lengths 3-5 frames and 7-11 taxel steps, masked).
    #[test]
    fn small_model_overfits_32_windows() {
        use burn::nn::loss::CrossEntropyLossConfig;
        use burn::optim::{AdamConfig, GradientsParams};
        use burn::tensor::Int;
        let device = Device::flex().autodiff();
        device.seed(0);
        let c = GvtConfig {
            dropout: 0.0,
            ..fitted(GvtConfig::small(), 12)
        };
        let mut m = c.init(&device);
        let n = 32;
        let mask = |all: usize, short: usize| {
            let v: Vec<f32> = (0..n * all)
                .map(|k| (k % all < all - (k / all) % (short + 1)) as u8 as f32)
                .collect();
            Tensor::<2>::from_data(TensorData::new(v, [n, all]), &device)
        };
        let x = Inputs::new()
            .with(
                "vision",
                Values::R5(Tensor::random(
                    [n, 5, 3, 24, 32],
                    Distribution::Uniform(0.0, 1.0),
                    &device,
                )),
                Some(mask(5, 2)),
            )
            .with(
                "tactile",
                Values::R3(Tensor::random(
                    [n, 11, 12],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                )),
                Some(mask(11, 4)),
            );
        let labels: Vec<i64> = (0..n as i64).map(|i| (i * 7 / 3) % 2).collect();
        let y = Tensor::<1, Int>::from_data(TensorData::new(labels.clone(), [n]), &device);
        let ce = CrossEntropyLossConfig::new().init(&device);
        let mut optim = AdamConfig::new().init();
        let mut last = f32::MAX;
        for _ in 0..200 {
            let loss = ce.forward(m.forward(&x).logits[0].clone(), y.clone());
            last = loss.clone().into_scalar::<f32>();
            let grads = GradientsParams::from_grads(loss.backward(), &m);
            m = optim.step(3e-3, m, grads);
        }
        let logits: Vec<f32> = m.forward(&x).logits[0]
            .clone()
            .into_data()
            .try_to_vec()
            .unwrap();
        let correct = logits
            .chunks(2)
            .zip(&labels)
            .filter(|(l, &y)| ((l[1] > l[0]) as i64) == y)
            .count();
        assert_eq!(correct, n, "fits {correct} of {n} (loss {last})");
    }
}
