//! VTFSA ("Self-Attention Based Visual-Tactile Fusion Learning for
//! Predicting Grasp Outcomes", Cui et al., RA-L 2020): before the lift,
//! success or failure of a grasp from a camera image and GelSight images
//! taken before and during the grasp.
//!
//! The network, as the paper's Fig. 3 reads:
//! 1. inputs (section V.B): the "during" images, or their difference from
//!    the "before" images; I1 subtracts both, I2 only the camera's, I3 only
//!    the tactile one's (the paper's best, the default);
//! 2. a ResNet encoder per modality to maps M_V `[C_V, H_V, W_V]` and M_T
//!    `[C_T, H_T, W_T]` (ResNet-18 at 224 x 224: 512 x 7 x 7);
//! 3. slice concatenation (eq. 4-5): every visual cell with every tactile
//!    cell, M_E `[C_V + C_T, H_V H_T, W_V W_T]`;
//! 4. self-attention over the N = H_V H_T W_V W_T positions of M_E (eq.
//!    6-9, SAGAN's form): 1x1 projections to queries and keys of `C~`
//!    channels and values of C_F = C_V + C_T, softmax over all positions
//!    without 1/sqrt(d) scaling, output gamma * attended + M_E with gamma a
//!    learned scalar starting at 0;
//! 5. average pooling, FC(C_F, C_F / 4), FC(., 2).
//!
//! Choices the paper leaves open, and why:
//! - Cell order of M_E: row i, column j holds visual cell (i div H_T, j div
//!   W_T) and tactile cell (i mod H_T, j mod W_T), so each (p, q) pair
//!   appears once. Several tactile streams (two fingers) come stacked along
//!   the height, the first on top, as one spliced image. The module is
//!   permutation-invariant; the order matters to explanations and imports.
//! - eq. 8's M_{V_i} is read as M_{V_j} (the value of the attended position).
//! - Difference images are signed by default (a GelSight dent brightens one
//!   flank and darkens the other); `difference: clipped` drops negative
//!   changes as the public code's PIL-style subtraction does.
//! - Queries and keys have `key_channels` channels: sqrt(C_F) = 32 in the
//!   paper's text, C_F / 8 in its public code; a field.
//! - The attention's scores are computed in query chunks within
//!   `attention_budget_mib` (at 7 x 7 maps N = 2401, and a batch of 64's
//!   full score matrix is 1.5 GB): at inference one chunk's scores are
//!   alive at a time; in training autodiff keeps every chunk's softmax for
//!   the backward pass, so the budget bounds each product, not the step's
//!   memory. On the CPU backend two matrix products per chunk beat its fused
//!   online-softmax kernel at these sizes (`vitac bench attention`).
//! - Where no maps are asked for, the pooled output is computed without
//!   forming the N tokens: a token's projections are sums of a visual and a
//!   tactile part, and pooling needs only the mean weight each token
//!   receives ([`SelfAttention2d::pooled_over_slice_pairs`]; equal to the
//!   explicit path in value and gradient, tested). The scores and their
//!   softmax remain; the weighted sum and the value projection, most of the
//!   paper preset's cost, are gone. [`VtfsaConfig::flops`] still counts the
//!   network as the paper defines it.
//! - The head's hidden layer has a ReLU by default; the public code has
//!   none (FC(1024, 64) then FC(64, 2)): `head_activation`.
//! - Encoders start from random weights (nothing can be downloaded here);
//!   frozen parts for the paper's staged schedule are named by [`VtfsaPart`].
//!
//! Table III's ablations are [`Fusion`] variants. Two identities hold and
//! are tested: average pooling over all (p, q) pairs of [v_p; t_q] is
//! [mean v; mean t], so `no-sa` computes exactly `direct`; and with gamma =
//! 0, VTFSA equals `direct` at initialisation.

use crate::nn::linear::linear;
use crate::nn::softmax::softmax;
use crate::nn::streams::side_by_side;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig1d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::prep::Window;
use vitac_data::task::{
    HeadSpec, InputKind, InputSpec, LabelSource, Length, Moment, Sampling, StreamSel, TaskSpec,
};
use vitac_data::StreamKind;

use crate::io::{AttentionMap, InputError, Inputs, Outputs, PlacedMaps, TokenPlace};
use crate::nn::resnet::{ResNet, ResNetConfig};
use crate::nn::sequence::last_step;
use crate::zoo::{frozen_if, DataFacts, ModelSpec, Network, TrainDefaults};

/// Which images enter the encoders (section V.B).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum InputVariant {
    /// Both "during" images minus their "before" images.
    I1,
    /// The camera's difference image, the tactile "during" image as it is.
    I2,
    /// The camera's "during" image as it is, the tactile difference image.
    I3,
}

impl InputVariant {
    /// Whether (vision, tactile) are difference images.
    fn subtracts(self) -> (bool, bool) {
        match self {
            InputVariant::I1 => (true, true),
            InputVariant::I2 => (true, false),
            InputVariant::I3 => (false, true),
        }
    }
}

/// How a difference image treats darkening.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Difference {
    /// during - before, in [-1, 1].
    Signed,
    /// max(during - before, 0), as the public code's image subtraction.
    Clipped,
}

/// What the tactile branch reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TactileInput {
    /// GelSight images before and during the grasp, through a ResNet.
    Images,
    /// The paper's D1: the last `taxel_readings` readings of the taxel
    /// arrays before the "during" image, through a causal 1-D convolution
    /// encoder; its last step's feature is a 1 x 1 tactile map, so slice
    /// concatenation tiles it over every visual cell.
    Taxels,
}

/// How the two maps are fused (Table III).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fusion {
    /// Slice concatenation, then self-attention (VTFSA).
    SliceAttention,
    /// Each map pooled, the two concatenated (DF).
    Direct,
    /// Self-attention on each modality's own map, then as DF (VTFSA_noec).
    SeparateAttention,
    /// Slice concatenation without self-attention (VTFSA_nosa).
    SliceOnly,
}

/// A part of the model a training stage can freeze (see the engine's stages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VtfsaPart {
    /// Both encoders.
    Encoders,
    /// Self-attention and head.
    Fusion,
}

impl VtfsaPart {
    pub const ALL: [(&'static str, VtfsaPart); 2] = [
        ("encoders", VtfsaPart::Encoders),
        ("fusion", VtfsaPart::Fusion),
    ];
    pub const NAMES: &'static [&'static str] = &["encoders", "fusion"];
}

/// VTFSA configuration; Table I's inputs and Table III's ablations are fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VtfsaConfig {
    pub inputs: InputVariant,
    pub difference: Difference,
    /// Camera images resized to (width, height).
    pub vision_size: (usize, usize),
    /// Each tactile stream's images resized to (width, height).
    pub tactile_size: (usize, usize),
    pub vision_encoder: ResNetConfig,
    pub tactile_encoder: ResNetConfig,
    #[serde(default = "images")]
    pub tactile: TactileInput,
    /// Taxel readings per sample (`taxels`: the paper's 50).
    #[serde(default = "fifty")]
    pub taxel_readings: usize,
    /// Width of the causal taxel encoder (`taxels`).
    #[serde(default = "taxel_channels")]
    pub taxel_channels: usize,
    /// Channels of one taxel reading, set from the data (`taxels`).
    #[serde(default)]
    pub taxel_width: usize,
    pub fusion: Fusion,
    /// Channels of queries and keys (`C~`).
    pub key_channels: usize,
    /// Memory for one chunk of attention scores, MiB.
    pub attention_budget_mib: usize,
    /// Width of the head's hidden layer (the paper: C_F / 4).
    pub head_hidden: usize,
    /// ReLU between the head's two layers (the public code has none).
    pub head_activation: bool,
    /// Return the fusion attention `[B, 1, N, N]` (forces the explicit path).
    #[serde(default)]
    pub attention_maps: bool,
    /// Training recipe of the preset.
    pub lr: f64,
    pub batch_size: usize,
}

fn images() -> TactileInput {
    TactileInput::Images
}
fn fifty() -> usize {
    50
}
fn taxel_channels() -> usize {
    128
}

impl VtfsaConfig {
    /// The paper as written: 224 x 224 inputs, ResNet-18 encoders to 7 x 7
    /// maps, C_F = 1024, keys of sqrt(C_F) = 32 channels, FC(1024, 256),
    /// input I3; lr 1e-3 and batch 32 (the first stage of its schedule).
    pub fn paper() -> Self {
        VtfsaConfig {
            inputs: InputVariant::I3,
            difference: Difference::Signed,
            vision_size: (224, 224),
            tactile_size: (224, 224),
            vision_encoder: ResNetConfig::resnet18(),
            tactile_encoder: ResNetConfig::resnet18(),
            tactile: TactileInput::Images,
            taxel_readings: 50,
            taxel_channels: 512,
            taxel_width: 0,
            fusion: Fusion::SliceAttention,
            key_channels: 32,
            attention_budget_mib: 256,
            head_hidden: 256,
            head_activation: true,
            attention_maps: false,
            lr: 1e-3,
            batch_size: 32,
        }
    }

    /// For tables on a 2-core CPU: 128 x 96 inputs (the simulator's 4:3
    /// frames), ResNet-18's depth at a quarter of its width (16 to 128
    /// channels), so 4 x 3 maps, N = 144 and C_F = 256, keys of sqrt(256) = 16.
    pub fn small() -> Self {
        let encoder = ResNetConfig {
            width: 16,
            blocks: vec![2, 2, 2, 2],
        };
        VtfsaConfig {
            vision_size: (128, 96),
            tactile_size: (128, 96),
            vision_encoder: encoder.clone(),
            tactile_encoder: encoder,
            taxel_channels: 128,
            key_channels: 16,
            head_hidden: 64,
            batch_size: 16,
            ..Self::paper()
        }
    }

    /// The direct-fusion baseline (DF) at the small sizes.
    pub fn direct() -> Self {
        VtfsaConfig {
            fusion: Fusion::Direct,
            ..Self::small()
        }
    }

    /// The direct-fusion baseline at the paper's sizes.
    pub fn paper_direct() -> Self {
        VtfsaConfig {
            fusion: Fusion::Direct,
            ..Self::paper()
        }
    }

    /// For tests: 32 x 24 inputs, one-block stages of 4 to 16 channels.
    pub fn micro() -> Self {
        let encoder = ResNetConfig {
            width: 4,
            blocks: vec![1, 1, 1],
        };
        VtfsaConfig {
            vision_size: (32, 24),
            tactile_size: (32, 24),
            vision_encoder: encoder.clone(),
            tactile_encoder: encoder,
            taxel_channels: 16,
            key_channels: 4,
            head_hidden: 8,
            batch_size: 8,
            ..Self::paper()
        }
    }

    /// This configuration with another fusion (Table III's rows).
    pub fn with_fusion(self, fusion: Fusion) -> Self {
        VtfsaConfig { fusion, ..self }
    }

    /// The paper's D1 at the small sizes: taxel series instead of tactile images.
    pub fn taxels() -> Self {
        VtfsaConfig {
            tactile: TactileInput::Taxels,
            ..Self::small()
        }
    }

    /// Channels C_T of the tactile map.
    pub fn tactile_channels(&self) -> usize {
        match self.tactile {
            TactileInput::Images => self.tactile_encoder.out_channels(),
            TactileInput::Taxels => self.taxel_channels,
        }
    }

    /// Fused width C_F.
    pub fn fused_channels(&self) -> usize {
        self.vision_encoder.out_channels() + self.tactile_channels()
    }

    /// Map grids (height, width) of one camera image and one tactile stream
    /// (1 x 1 for taxels).
    pub fn grids(&self) -> ((usize, usize), (usize, usize)) {
        let hw = |(w, h): (usize, usize)| (h, w);
        let tactile = match self.tactile {
            TactileInput::Images => self.tactile_encoder.out_grid(hw(self.tactile_size)),
            TactileInput::Taxels => (1, 1),
        };
        (self.vision_encoder.out_grid(hw(self.vision_size)), tactile)
    }

    /// Positions N of the slice-concatenated map (one tactile stream).
    pub fn positions(&self) -> usize {
        let ((hv, wv), (ht, wt)) = self.grids();
        hv * wv * ht * wt
    }
}

impl ModelSpec for VtfsaConfig {
    type Network = Vtfsa;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("small", Self::small()),
            ("paper", Self::paper()),
            ("df", Self::direct()),
            ("paper-df", Self::paper_direct()),
            ("taxels", Self::taxels()),
            ("micro", Self::micro()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        self.vision_encoder.validate()?;
        self.tactile_encoder.validate()?;
        if self.key_channels == 0 || self.head_hidden == 0 {
            return Err("key_channels and head_hidden must be positive".into());
        }
        if self.tactile == TactileInput::Taxels
            && (self.taxel_readings == 0 || self.taxel_channels == 0)
        {
            return Err("taxel_readings and taxel_channels must be positive".into());
        }
        if self.attention_budget_mib == 0 {
            return Err("attention_budget_mib must be positive".into());
        }
        for (what, (w, h)) in [
            ("vision_size", self.vision_size),
            ("tactile_size", self.tactile_size),
        ] {
            if w == 0 || h == 0 {
                return Err(format!("{what} ({w}, {h}) must be positive"));
            }
        }
        Ok(())
    }

    fn task(&self) -> TaskSpec {
        let moments = vec![Moment::BEFORE, Moment::DURING];
        TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::All,
            },
            inputs: vec![
                InputSpec::new(
                    "vision",
                    InputKind::Moments {
                        streams: StreamSel::kind(StreamKind::Rgb),
                        moments: moments.clone(),
                        size: self.vision_size,
                    },
                ),
                InputSpec::new(
                    "tactile",
                    match self.tactile {
                        TactileInput::Images => InputKind::Moments {
                            streams: StreamSel::all_of(StreamKind::TactileImage),
                            moments,
                            size: self.tactile_size,
                        },
                        TactileInput::Taxels => InputKind::Series {
                            streams: StreamSel::all_of(StreamKind::Taxel),
                            length: Length::UpTo(self.taxel_readings),
                            normalise: true,
                            until: Some(Moment::DURING),
                            change: false,
                        },
                    },
                ),
            ],
            heads: vec![HeadSpec::new("outcome", LabelSource::Outcome)],
        }
    }

    fn init(&self, device: &Device) -> Vtfsa {
        Vtfsa::new(self, device)
    }

    /// At one tactile stream; attention as 2 N^2 (C~ + C_F) plus projections.
    fn flops(&self) -> f64 {
        let hw = |(w, h): (usize, usize)| (h, w);
        let tactile = match self.tactile {
            TactileInput::Images => self.tactile_encoder.flops(hw(self.tactile_size)),
            TactileInput::Taxels => TaxelEncoder::flops(self),
        };
        let encoders = self.vision_encoder.flops(hw(self.vision_size)) + tactile;
        let ((hv, wv), (ht, wt)) = self.grids();
        let (cv, ct) = (
            self.vision_encoder.out_channels() as f64,
            self.tactile_channels() as f64,
        );
        let k = self.key_channels as f64;
        let attention = |n: f64, c: f64| 2.0 * n * c * (2.0 * k + c) + 2.0 * n * n * (k + c);
        let (nv, nt) = ((hv * wv) as f64, (ht * wt) as f64);
        let cf = cv + ct;
        let fusion = match self.fusion {
            Fusion::SliceAttention => attention(nv * nt, cf),
            Fusion::SeparateAttention => attention(nv, cv) + attention(nt, ct),
            Fusion::Direct | Fusion::SliceOnly => 0.0,
        };
        let head = 2.0 * (cf * self.head_hidden as f64 + self.head_hidden as f64 * 2.0);
        encoders + fusion + head
    }

    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults::recipe(self.lr, self.batch_size)
    }

    fn parts() -> &'static [&'static str] {
        VtfsaPart::NAMES
    }

    fn fit_to_data(&mut self, facts: &DataFacts) {
        if self.tactile == TactileInput::Taxels {
            if let Some(&c) = facts.shapes.get("tactile").and_then(|s| s.last()) {
                self.taxel_width = c;
            }
        }
    }
}

/// Causal 1-D convolutions over taxel readings (kernel 3, dilations 1, 2,
/// 4, 8, 16: each output sees the 63 readings up to it, more than the
/// paper's 50), ReLU between; the last real reading's feature is the
/// tactile feature.
#[derive(Module, Debug)]
pub struct TaxelEncoder {
    pub convs: Vec<Conv1d>,
}

const TAXEL_DILATIONS: [usize; 5] = [1, 2, 4, 8, 16];

impl TaxelEncoder {
    fn new(c: &VtfsaConfig, device: &Device) -> Self {
        let width = c.taxel_channels;
        let convs = TAXEL_DILATIONS
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                let cin = if i == 0 { c.taxel_width.max(1) } else { width };
                Conv1dConfig::new(cin, width, 3)
                    .with_dilation(d)
                    .with_padding(PaddingConfig1d::Valid)
                    .init(device)
            })
            .collect();
        TaxelEncoder { convs }
    }

    fn flops(c: &VtfsaConfig) -> f64 {
        let (l, w) = (c.taxel_readings as f64, c.taxel_channels as f64);
        let first = c.taxel_width.max(1) as f64;
        2.0 * 3.0 * l * w * (first + w * (TAXEL_DILATIONS.len() - 1) as f64)
    }

    /// readings `[B, L, C]` with mask `[B, L]` -> a 1 x 1 map `[B, width, 1, 1]`.
    fn forward(&self, readings: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<4> {
        let mut x = readings.swap_dims(1, 2); // [B, C, L]
        for (i, (conv, &d)) in self.convs.iter().zip(&TAXEL_DILATIONS).enumerate() {
            let [b, c, l] = x.dims();
            // Left padding of 2 d zeros: step t sees only steps <= t.
            let pad = Tensor::zeros([b, c, 2 * d], &x.device());
            x = conv.forward(Tensor::cat(vec![pad, x], 2)); // [B, width, L]
            if i + 1 < self.convs.len() {
                x = relu(x);
            }
            debug_assert_eq!(x.dims()[2], l);
        }
        let [b, w, _] = x.dims();
        last_step(x.swap_dims(1, 2), mask).reshape([b, w, 1, 1])
    }
}

/// SAGAN-style self-attention over a token set (eq. 6-9):
/// y = gamma * softmax(Q K^T) V + x, gamma starting at 0.
#[derive(Module, Debug)]
pub struct SelfAttention2d {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub gamma: Param<Tensor<1>>,
    /// Bytes of scores one query chunk may hold.
    pub budget_bytes: usize,
}

impl SelfAttention2d {
    pub fn new(channels: usize, key_channels: usize, budget_mib: usize, device: &Device) -> Self {
        SelfAttention2d {
            query: LinearConfig::new(channels, key_channels).init(device),
            key: LinearConfig::new(channels, key_channels).init(device),
            value: LinearConfig::new(channels, channels).init(device),
            gamma: Param::from_tensor(Tensor::zeros([1], device)),
            budget_bytes: budget_mib << 20,
        }
    }

    /// Queries per chunk for a batch of `b` over `n` keys (at least 1).
    pub fn chunk_rows(&self, b: usize, n: usize) -> usize {
        (self.budget_bytes / (b * n * 4).max(1)).clamp(1, n.max(1))
    }

    /// x `[B, N, C]` -> (y `[B, N, C]`, the weights `[B, 1, N, N]` if asked for).
    pub fn forward(&self, x: Tensor<3>, keep_weights: bool) -> (Tensor<3>, Option<Tensor<4>>) {
        let q = linear(&self.query, x.clone()); // [B, N, C~]
        let k = linear(&self.key, x.clone()); // [B, N, C~]
        let v = linear(&self.value, x.clone()); // [B, N, C]
        let (attended, weights) = self.attend_chunked(q, k, v, keep_weights);
        let gamma = self.gamma.val().reshape([1, 1, 1]);
        (attended * gamma + x, weights)
    }

    /// softmax(Q K^T) V in chunks of queries: q, k `[B, N, C~]`, v `[B, N, C]`.
    pub fn attend_chunked(
        &self,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        keep_weights: bool,
    ) -> (Tensor<3>, Option<Tensor<4>>) {
        let [b, n, _] = q.dims();
        let rows = self.chunk_rows(b, n);
        let keys = k.swap_dims(1, 2); // [B, C~, N]
        let mut outs = Vec::new();
        let mut maps = Vec::new();
        for start in (0..n).step_by(rows) {
            let len = rows.min(n - start);
            let scores = q.clone().narrow(1, start, len).matmul(keys.clone()); // [B, len, N]
            let w = softmax(scores, 2);
            outs.push(w.clone().matmul(v.clone())); // [B, len, C]
            if keep_weights {
                maps.push(w);
            }
        }
        let weights = keep_weights.then(|| Tensor::cat(maps, 1).reshape([b, 1, n, n]));
        (Tensor::cat(outs, 1), weights)
    }

    /// The pooled output of [`forward`](Self::forward) over the slice
    /// concatenation of visual tokens `[B, N_V, C_V]` and tactile tokens
    /// `[B, N_T, C_T]`, without forming its N = N_V N_T tokens: `[B, C_F]`.
    ///
    /// Token (p, q) is [v_p; t_q], so each projection of it is the sum of a
    /// visual and a tactile part, W [v_p; t_q] = W_V v_p + W_T t_q. Average
    /// pooling after the attention needs, of the N x N weights, only the
    /// mean weight m_(p,q) each token receives, and the pooled attended
    /// value is sum_p m_p W_V v_p + sum_q m_q W_T t_q + bias with m_p, m_q
    /// the marginal sums of m (eq. 8 summed over queries). What is left is
    /// the scores and their softmax, N^2 C~; the N^2 C_F weighted sum and
    /// the N C_F^2 value projection (at 7 x 7 maps 8.5 of the 8.8 GMAC the
    /// explicit path spends) are gone. Token order does not matter to a
    /// pooled result, so the pairs stay in (p, q) order here.
    pub fn pooled_over_slice_pairs(&self, vis: Tensor<3>, tac: Tensor<3>) -> Tensor<2> {
        let [b, nv, cv] = vis.dims();
        let [_, nt, ct] = tac.dims();
        let n = nv * nt;
        let parts = |layer: &Linear| {
            let w = layer.weight.val(); // [C_V + C_T, out]
            let bias = layer.bias.as_ref().map(|bias| bias.val()); // [out]
            (w.clone().narrow(0, 0, cv), w.narrow(0, cv, ct), bias)
        };
        let rows = |x: &Tensor<3>| {
            let [b, n, c] = x.dims();
            x.clone().reshape([b * n, c])
        };
        let pair_projection = |layer: &Linear| {
            let (w_vis, w_tac, bias) = parts(layer);
            let out = w_vis.dims()[1];
            let vis_part = rows(&vis).matmul(w_vis); // [B N_V, out]
            let vis_part = match bias {
                Some(bias) => vis_part + bias.unsqueeze(),
                None => vis_part,
            };
            let tac_part = rows(&tac).matmul(w_tac).reshape([b, 1, nt, out]);
            (vis_part.reshape([b, nv, 1, out]) + tac_part).reshape([b, n, out]) // [B, N, out]
        };
        let q = pair_projection(&self.query); // [B, N, C~]
        let keys = pair_projection(&self.key).swap_dims(1, 2); // [B, C~, N]
        let chunk = self.chunk_rows(b, n);
        let mut received: Option<Tensor<3>> = None; // [B, 1, N]
        for start in (0..n).step_by(chunk) {
            let len = chunk.min(n - start);
            let scores = q.clone().narrow(1, start, len).matmul(keys.clone()); // [B, len, N]
            let part = softmax(scores, 2).sum_dim(1); // [B, 1, N]
            received = Some(match received {
                Some(sum) => sum + part,
                None => part,
            });
        }
        let received = received
            .expect("a slice concatenation has at least one token")
            .div_scalar(n as f32)
            .reshape([b, nv, nt]); // mean weight each pair receives
        let to_vis = received.clone().sum_dim(2).reshape([b, 1, nv]); // [B, 1, N_V]
        let to_tac = received.sum_dim(1); // [B, 1, N_T]
        let (w_vis, w_tac, bias) = parts(&self.value);
        let attended = to_vis.matmul(vis.clone()).reshape([b, cv]).matmul(w_vis)
            + to_tac.matmul(tac.clone()).reshape([b, ct]).matmul(w_tac); // [B, C_F]
        let attended = match bias {
            Some(bias) => attended + bias.unsqueeze(),
            None => attended,
        };
        let pooled = Tensor::cat(
            vec![
                vis.mean_dim(1).reshape([b, cv]),
                tac.mean_dim(1).reshape([b, ct]),
            ],
            1,
        ); // [B, C_F]: the mean of the tokens [v_p; t_q]
        attended * self.gamma.val().unsqueeze() + pooled
    }
}

/// Slice concatenation (eq. 4-5): visual map `[B, C_V, H_V, W_V]` and
/// tactile map `[B, C_T, H_T, W_T]` -> `[B, C_V + C_T, H_V H_T, W_V W_T]`,
/// row i, column j holding visual cell (i / H_T, j / W_T) and tactile cell
/// (i % H_T, j % W_T).
pub fn slice_concat(vis: Tensor<4>, tac: Tensor<4>) -> Tensor<4> {
    let [b, cv, hv, wv] = vis.dims();
    let [_, ct, ht, wt] = tac.dims();
    let full = |c: usize| [b, c, hv, ht, wv, wt];
    let vis = vis
        .reshape([b, cv, hv, 1, wv, 1])
        .expand(full(cv))
        .reshape([b, cv, hv * ht, wv * wt]);
    let tac = tac
        .reshape([b, ct, 1, ht, 1, wt])
        .expand(full(ct))
        .reshape([b, ct, hv * ht, wv * wt]);
    Tensor::cat(vec![vis, tac], 1)
}

/// `[B, C, H, W]` -> tokens `[B, H W, C]` in row-major cell order.
fn tokens(map: Tensor<4>) -> Tensor<3> {
    let [b, c, h, w] = map.dims();
    map.reshape([b, c, h * w]).swap_dims(1, 2)
}

/// Inverse of [`tokens`]: `[B, H W, C]` -> `[B, C, H, W]`.
fn untokens(t: Tensor<3>, h: usize, w: usize) -> Tensor<4> {
    let [b, _, c] = t.dims();
    t.swap_dims(1, 2).reshape([b, c, h, w])
}

/// VTFSA's Fig. 8 split of the slice attention's output `[B, L, C_V + C_T]`
/// (tokens in [`slice_concat`]'s order): the visual channels averaged over
/// the tactile cells `[B, C_V, h_v, w_v]`, and the tactile channels over
/// the visual cells `[B, C_T, h_t, w_t]`.
pub fn split_slices(
    y: Tensor<3>,
    cv: usize,
    (hv, wv): (usize, usize),
    (ht, wt): (usize, usize),
) -> (Tensor<4>, Tensor<4>) {
    let [b, _, c] = y.dims();
    // Token (i, j) with i = iv ht + it, j = jv wt + jt: [B, hv, ht, wv, wt, C].
    let grid = |x: Tensor<3>, ch: usize| x.reshape([b, hv, ht, wv, wt, ch]);
    let vision = grid(y.clone().narrow(2, 0, cv), cv)
        .mean_dim(2)
        .mean_dim(4) // [B, hv, 1, wv, 1, C_V]
        .reshape([b, hv, wv, cv])
        .permute([0, 3, 1, 2]);
    let ct = c - cv;
    let tactile = grid(y.narrow(2, cv, ct), ct)
        .mean_dim(1)
        .mean_dim(3) // [B, 1, ht, 1, wt, C_T]
        .reshape([b, ht, wt, ct])
        .permute([0, 3, 1, 2]);
    (vision, tactile)
}

/// [`Vtfsa::fuse_keeping`]'s results.
struct FusedOut {
    pooled: Tensor<2>,
    maps: Vec<AttentionMap>,
    features: Vec<PlacedMaps>,
}

#[derive(Module, Debug)]
pub struct Vtfsa {
    pub vision_encoder: ResNet,
    /// GelSight images (`images`).
    pub tactile_encoder: Option<ResNet>,
    /// Taxel readings (`taxels`).
    pub taxel_encoder: Option<TaxelEncoder>,
    /// Over M_E (`slice-attention`), or over M_V and M_T (`separate-attention`).
    pub attention: Vec<SelfAttention2d>,
    pub fc1: Linear,
    pub fc2: Linear,
    #[module(skip)]
    pub config: VtfsaConfig,
}

impl Vtfsa {
    fn new(c: &VtfsaConfig, device: &Device) -> Self {
        let cv = c.vision_encoder.out_channels();
        let ct = c.tactile_channels();
        let cf = cv + ct;
        let attn =
            |ch: usize| SelfAttention2d::new(ch, c.key_channels, c.attention_budget_mib, device);
        let attention = match c.fusion {
            Fusion::SliceAttention => vec![attn(cf)],
            Fusion::SeparateAttention => vec![attn(cv), attn(ct)],
            Fusion::Direct | Fusion::SliceOnly => vec![],
        };
        Vtfsa {
            vision_encoder: c.vision_encoder.init(device),
            tactile_encoder: (c.tactile == TactileInput::Images)
                .then(|| c.tactile_encoder.init(device)),
            taxel_encoder: (c.tactile == TactileInput::Taxels)
                .then(|| TaxelEncoder::new(c, device)),
            attention,
            fc1: LinearConfig::new(cf, c.head_hidden).init(device),
            fc2: LinearConfig::new(c.head_hidden, 2).init(device),
            config: c.clone(),
        }
    }

    /// Moments `[B, 2, 3, H, W]` (before, during) -> the encoder's image
    /// `[B, 3, H, W]`: "during", or its difference from "before".
    fn image(&self, moments: Tensor<5>, subtract: bool) -> Tensor<4> {
        let [b, _, ch, h, w] = moments.dims();
        let at = |k: usize| moments.clone().narrow(1, k, 1).reshape([b, ch, h, w]);
        let during = at(1);
        if !subtract {
            return during;
        }
        let diff = during - at(0);
        if self.config.difference == Difference::Clipped {
            diff.clamp_min(0.0)
        } else {
            diff
        }
    }

    /// The two feature maps: M_V `[B, C_V, H_V, W_V]`, M_T `[B, C_T, H_T, W_T]`.
    pub fn maps(&self, x: &Inputs) -> Result<(Tensor<4>, Tensor<4>), InputError> {
        let (subtract_vision, subtract_tactile) = self.config.inputs.subtracts();
        let vis = self.image(x.clip("vision")?, subtract_vision);
        // The two encoders side by side at inference (nothing recorded).
        let untracked = !vis.is_autodiff();
        let (vis, tac) = match (&self.tactile_encoder, &self.taxel_encoder) {
            (Some(cnn), _) => {
                let tac = self.image(x.clip("tactile")?, subtract_tactile);
                side_by_side(
                    untracked,
                    || self.vision_encoder.forward(vis),
                    || cnn.forward(tac),
                )
            }
            (None, Some(taxels)) => {
                let (series, mask) = (x.series("tactile")?, x.mask("tactile"));
                side_by_side(
                    untracked,
                    || self.vision_encoder.forward(vis),
                    || taxels.forward(series, mask),
                )
            }
            (None, None) => return Err(InputError::Missing("tactile".into())),
        };
        Ok((vis, tac))
    }

    /// Feature maps -> pooled fused features `[B, C_F]` and attention maps.
    pub fn fuse(&self, vis: Tensor<4>, tac: Tensor<4>) -> (Tensor<2>, Vec<AttentionMap>) {
        let fused = self.fuse_keeping(vis, tac, self.config.attention_maps);
        (fused.pooled, fused.maps)
    }

    /// [`fuse`](Self::fuse), keeping the maps when `keep`. Maps are placed
    /// on the "during" moment (index 1), the image the encoders read; the
    /// tactile side only where it is an image.
    fn fuse_keeping(&self, vis: Tensor<4>, tac: Tensor<4>, keep: bool) -> FusedOut {
        let pool = |t: Tensor<3>| {
            let [b, _, c] = t.dims();
            t.mean_dim(1).reshape([b, c])
        };
        let [_, _, vr, vc] = vis.dims();
        let [_, _, tr, tc] = tac.dims();
        let images = self.config.tactile == TactileInput::Images;
        let grid = |input: &str, rows: usize, cols: usize| TokenPlace::Frame {
            input: input.into(),
            frame: 1,
            rows,
            cols,
        };
        let mut maps = Vec::new();
        let mut name_map = |name: &str, w: Option<Tensor<4>>, place: Option<TokenPlace>| {
            if let Some(weights) = w {
                let map = AttentionMap::new(name, weights);
                maps.push(match place {
                    Some(p) => map.placed(p.clone(), p),
                    None => map,
                });
            }
        };
        let cv = vis.dims()[1];
        // Fig. 8's features: the attention output's channels of each modality as maps.
        let mut features = Vec::new();
        let mut feature = |name: &str, maps: Tensor<4>, place: TokenPlace| {
            if keep {
                features.push(PlacedMaps {
                    name: name.into(),
                    maps,
                    place,
                });
            }
        };
        let fused = match self.config.fusion {
            Fusion::Direct => Tensor::cat(vec![pool(tokens(vis)), pool(tokens(tac))], 1),
            Fusion::SliceOnly => pool(tokens(slice_concat(vis, tac))),
            Fusion::SliceAttention if !keep => {
                self.attention[0].pooled_over_slice_pairs(tokens(vis), tokens(tac))
            }
            Fusion::SliceAttention => {
                let (y, w) = self.attention[0].forward(tokens(slice_concat(vis, tac)), keep);
                let pairs = TokenPlace::SlicePairs {
                    frame: 1,
                    vision: (vr, vc),
                    tactile: (tr, tc),
                };
                name_map("fusion.slice_attention", w, images.then_some(pairs));
                if keep {
                    let (vision, tactile) = split_slices(y.clone(), cv, (vr, vc), (tr, tc));
                    feature("fusion.vision_channels", vision, grid("vision", vr, vc));
                    if images {
                        feature("fusion.tactile_channels", tactile, grid("tactile", tr, tc));
                    }
                }
                pool(y)
            }
            Fusion::SeparateAttention => {
                let (yv, wv) = self.attention[0].forward(tokens(vis), keep);
                let (yt, wt) = self.attention[1].forward(tokens(tac), keep);
                name_map("fusion.vision_attention", wv, Some(grid("vision", vr, vc)));
                let tactile = images.then(|| grid("tactile", tr, tc));
                name_map("fusion.tactile_attention", wt, tactile.clone());
                if keep {
                    let vision = untokens(yv.clone(), vr, vc);
                    feature("fusion.vision_channels", vision, grid("vision", vr, vc));
                    if let Some(place) = tactile {
                        feature(
                            "fusion.tactile_channels",
                            untokens(yt.clone(), tr, tc),
                            place,
                        );
                    }
                }
                Tensor::cat(vec![pool(yv), pool(yt)], 1)
            }
        };
        FusedOut {
            pooled: fused,
            maps,
            features,
        }
    }

    /// The parts of [`VtfsaPart`] as the module's submodules are grouped.
    pub fn with_frozen_parts(self, frozen: &[VtfsaPart]) -> Self {
        let encoders = frozen.contains(&VtfsaPart::Encoders);
        let fusion = frozen.contains(&VtfsaPart::Fusion);
        Vtfsa {
            vision_encoder: frozen_if(self.vision_encoder, encoders),
            tactile_encoder: self.tactile_encoder.map(|m| frozen_if(m, encoders)),
            taxel_encoder: self.taxel_encoder.map(|m| frozen_if(m, encoders)),
            attention: self
                .attention
                .into_iter()
                .map(|a| frozen_if(a, fusion))
                .collect(),
            fc1: frozen_if(self.fc1, fusion),
            fc2: frozen_if(self.fc2, fusion),
            config: self.config,
        }
    }
}

impl Network for Vtfsa {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// Tactile streams come stacked along the height: a whole number of them.
    fn check(&self, x: &Inputs) -> Result<(), InputError> {
        if self.config.tactile == TactileInput::Taxels {
            let dims = x.series("tactile")?.dims();
            if dims[2] != self.config.taxel_width {
                return Err(InputError::Shape {
                    input: "tactile".into(),
                    expected: format!(
                        "{} channels a reading (as in training)",
                        self.config.taxel_width
                    ),
                    found: format!("{dims:?}"),
                });
            }
            return Ok(());
        }
        let dims = x.clip("tactile")?.dims();
        let h = self.config.tactile_size.1;
        if dims[3] % h != 0 {
            return Err(InputError::Shape {
                input: "tactile".into(),
                expected: format!("a height of whole {h}-row streams"),
                found: format!("{dims:?}"),
            });
        }
        Ok(())
    }

    fn with_frozen(self, frozen: &[&str]) -> Self {
        let parts: Vec<VtfsaPart> = VtfsaPart::ALL
            .iter()
            .filter(|(n, _)| frozen.contains(n))
            .map(|&(_, p)| p)
            .collect();
        self.with_frozen_parts(&parts)
    }

    /// vision `[B, 2, 3, H_v, W_v]`, tactile `[B, 2, 3, n H_t, W_t]` (before,
    /// during) -> outcome logits `[B, 2]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, self.config.attention_maps, false)
    }

    fn forward_explained(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, true, false)
    }

    /// The encoders' maps M_V and M_T (the tactile one where it is an image),
    /// on the "during" moment the encoders read.
    fn forward_cam(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, false, true)
    }
}

impl Vtfsa {
    fn forward_inner(&self, x: &Inputs, keep: bool, cam: bool) -> Outputs {
        let (vis, tac) = self
            .maps(x)
            .expect("inputs are checked against the task before the forward");
        let mut cams = Vec::new();
        let (vis, tac) = if cam {
            let (vis, tac) = (vis.require_grad(), tac.require_grad());
            let mut record = |name: &str, input: &str, maps: &Tensor<4>| {
                let [_, _, rows, cols] = maps.dims();
                cams.push(PlacedMaps {
                    name: name.into(),
                    maps: maps.clone(),
                    place: TokenPlace::Frame {
                        input: input.into(),
                        frame: 1,
                        rows,
                        cols,
                    },
                });
            };
            record("vision_encoder", "vision", &vis);
            if self.config.tactile == TactileInput::Images {
                record("tactile_encoder", "tactile", &tac);
            }
            (vis, tac)
        } else {
            (vis, tac)
        };
        let FusedOut {
            pooled: fused,
            maps: attention,
            features,
        } = self.fuse_keeping(vis, tac, keep); // [B, C_F]
        let hidden = self.fc1.forward(fused); // [B, hidden]
        let hidden = if self.config.head_activation {
            relu(hidden)
        } else {
            hidden
        };
        Outputs {
            logits: vec![self.fc2.forward(hidden)], // [B, 2]
            aux_losses: vec![],
            attention,
            attention_complete: false,
            readouts: vec![],
            cam: cams,
            features,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Values;
    use burn::module::ModuleVisitor;
    use burn::tensor::{Distribution, TensorData};

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec().unwrap()
    }

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        values(a)
            .iter()
            .zip(values(b))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    fn inputs(c: &VtfsaConfig, b: usize, device: &Device) -> Inputs {
        let (vw, vh) = c.vision_size;
        let (tw, th) = c.tactile_size;
        let u = Distribution::Uniform(0.0, 1.0);
        Inputs::new()
            .with(
                "vision",
                Values::R5(Tensor::random([b, 2, 3, vh, vw], u, device)),
                None,
            )
            .with(
                "tactile",
                Values::R5(Tensor::random([b, 2, 3, th, tw], u, device)),
                None,
            )
    }

    /// Direct fusion with a linear head: logit_c = (W2 W1)[c, :] . [mean(M_V);
    /// mean(M_T)] + b, so the gradient the Grad-CAM leaves receive is
    /// (W2 W1)[c, k] / (h w) at every cell of channel k. The frozen model on
    /// the autodiff device gives exactly that, and the same logits as the
    /// plain forward.
    #[test]
    fn grad_cam_leaves_receive_the_gradient_of_a_linear_head() {
        crate::models::fit_test::autodiff_exclusive(grad_cam_leaves_check);
    }

    fn grad_cam_leaves_check() {
        let device = Device::flex().autodiff();
        let c = VtfsaConfig {
            fusion: Fusion::Direct,
            head_activation: false,
            ..VtfsaConfig::micro()
        };
        let m = c.init(&device).freeze();
        let x = inputs(&c, 1, &device);
        let out = m.forward_cam(&x);
        assert_eq!(out.cam.len(), 2);
        let plain = m.forward(&x);
        assert!(max_diff(out.logits[0].clone(), plain.logits[0].clone()) < 1e-6);
        let class = 1;
        let grads = out.logits[0].clone().narrow(1, class, 1).sum().backward();
        // W2 W1 as [in, out] matrices: Burn's Linear holds weights as [in, out].
        let w = m.fc1.weight.val().matmul(m.fc2.weight.val()); // [C_V + C_T, 2]
        let row: Vec<f32> = values(w.narrow(1, class, 1));
        let mut offset = 0;
        for cam in &out.cam {
            let [_, ch, h, wd] = cam.maps.dims();
            let g = values(cam.maps.grad(&grads).expect("a gradient reaches the maps"));
            for k in 0..ch {
                let want = row[offset + k] / (h * wd) as f32;
                for v in &g[k * h * wd..(k + 1) * h * wd] {
                    assert!((v - want).abs() < 1e-6, "{}: {v} vs {want}", cam.name);
                }
            }
            offset += ch;
        }
        assert_eq!(offset, row.len());
    }

    /// Fig. 8's split on the hand-built pairs of the slice-concatenation test:
    /// visual cells 1 and 2 each paired with 4 tactile cells come back as
    /// themselves; tactile cell (r, c) = 10 r + c + 10 likewise.
    ///
    /// And on grids whose four sizes all differ (2 x 3 visual, 4 x 5 tactile
    /// cells, 2 and 3 channels), where any mix-up of the axes would show.
    #[test]
    fn fig8_split_undoes_the_slice_concatenation() {
        let device = Device::flex();
        let vis = Tensor::<1>::from_floats([1.0, 2.0], &device).reshape([1, 1, 2, 1]);
        let tac = Tensor::<1>::from_floats([10.0, 11.0, 20.0, 21.0], &device).reshape([1, 1, 2, 2]);
        let y = tokens(slice_concat(vis.clone(), tac.clone()));
        let (v, t) = split_slices(y, 1, (2, 1), (2, 2));
        assert_eq!(values(v), values(vis));
        assert_eq!(values(t), values(tac));
        let vis = Tensor::<4>::random([2, 2, 2, 3], Distribution::Normal(0.0, 1.0), &device);
        let tac = Tensor::<4>::random([2, 3, 4, 5], Distribution::Normal(0.0, 1.0), &device);
        let y = tokens(slice_concat(vis.clone(), tac.clone()));
        let (v, t) = split_slices(y, 2, (2, 3), (4, 5));
        assert!(max_diff(v, vis) < 1e-6);
        assert!(max_diff(t, tac) < 1e-6);
    }

    /// Eq. 4-5 on maps of 2 x 1 visual cells (channel 1) and 2 x 2 tactile
    /// cells (channel 1): the expected 4 x 2 grid written out by hand.
    #[test]
    fn slice_concatenation_pairs_every_visual_cell_with_every_tactile_cell_in_the_pinned_order() {
        let device = Device::flex();
        // Visual cells v(0,0) = 1, v(1,0) = 2; tactile t(r,c) = 10 r + c + 10.
        let vis = Tensor::<1>::from_floats([1.0, 2.0], &device).reshape([1, 1, 2, 1]);
        let tac = Tensor::<1>::from_floats([10.0, 11.0, 20.0, 21.0], &device).reshape([1, 1, 2, 2]);
        let m = slice_concat(vis, tac);
        assert_eq!(m.dims(), [1, 2, 4, 2]);
        let v = values(m);
        // Row i, column j: visual (i / 2, j / 2), tactile (i % 2, j % 2).
        #[rustfmt::skip]
        let expected = [
            1.0, 1.0,   1.0, 1.0,   2.0, 2.0,   2.0, 2.0,
            10.0, 11.0, 20.0, 21.0, 10.0, 11.0, 20.0, 21.0,
        ];
        assert_eq!(v, expected);
    }

    #[test]
    fn with_gamma_zero_the_attention_block_is_the_identity() {
        let device = Device::flex();
        let a = SelfAttention2d::new(6, 2, 1, &device);
        let x = Tensor::<3>::random([2, 9, 6], Distribution::Normal(0.0, 1.0), &device);
        let (y, _) = a.forward(x.clone(), false);
        assert_eq!(max_diff(y, x.clone()), 0.0);
        // ... and not with gamma = 1, so the test can fail.
        let a = SelfAttention2d {
            gamma: Param::from_tensor(Tensor::ones([1], &device)),
            ..a
        };
        let (y, _) = a.forward(x.clone(), false);
        assert!(max_diff(y, x) > 1e-3);
    }

    #[test]
    fn query_chunks_and_one_chunk_agree() {
        let device = Device::flex();
        let one = SelfAttention2d {
            gamma: Param::from_tensor(Tensor::ones([1], &device)),
            ..SelfAttention2d::new(8, 3, 64, &device)
        };
        // A budget of 0 rounds up to one query per chunk; 200 bytes to 2 rows of 25 keys.
        let (b, n) = (2, 25);
        let x = Tensor::<3>::random([b, n, 8], Distribution::Normal(0.0, 2.0), &device);
        let (whole, w) = one.forward(x.clone(), true);
        assert_eq!(one.chunk_rows(b, n), n);
        let rows: Vec<f32> = values(w.unwrap().sum_dim(3));
        assert!(rows.iter().all(|s| (s - 1.0).abs() < 1e-5), "rows sum to 1");
        for budget in [0, 200, 4 * b * n * 7] {
            let chunked = SelfAttention2d {
                budget_bytes: budget,
                ..one.clone()
            };
            assert!(chunked.chunk_rows(b, n) < n);
            let (y, none) = chunked.forward(x.clone(), false);
            assert!(none.is_none());
            assert!(max_diff(y, whole.clone()) < 1e-5, "budget {budget}");
        }
    }

    /// The factorised pooled slice attention equals pooling the explicit
    /// one, in value and in the gradients of the maps and of every weight,
    /// with gamma away from 0, biases on, and in one chunk or several.
    #[test]
    fn pooled_slice_pairs_equal_the_explicit_attention_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        let (cv, ct) = (6, 5);
        let normal = Distribution::Normal(0.0, 1.0);
        for budget_bytes in [1 << 20, 200] {
            let mut attention = SelfAttention2d::new(cv + ct, 4, 1, &device);
            attention.budget_bytes = budget_bytes;
            attention.gamma = Param::from_tensor(Tensor::from_floats([0.7], &device));
            let vis = Tensor::<4>::random([2, cv, 3, 2], normal, &device).require_grad();
            let tac = Tensor::<4>::random([2, ct, 2, 3], normal, &device).require_grad();
            let probe = Tensor::<2>::random([2, cv + ct], normal, &device);
            let (y, _) = attention.forward(tokens(slice_concat(vis.clone(), tac.clone())), false);
            let explicit = y.mean_dim(1).reshape([2, cv + ct]);
            let factorised =
                attention.pooled_over_slice_pairs(tokens(vis.clone()), tokens(tac.clone()));
            assert!(max_diff(explicit.clone(), factorised.clone()) < 1e-5);
            let grads_of = |out: Tensor<2>| (out * probe.clone()).sum().backward();
            let (ge, gf) = (grads_of(explicit), grads_of(factorised));
            let close = |name: &str, a: Option<Tensor<4>>, b: Option<Tensor<4>>| {
                let (a, b) = (a.expect(name), b.expect(name));
                let scale = values(a.clone()).iter().fold(0f32, |m, v| m.max(v.abs()));
                assert!(max_diff(a, b) <= 1e-5 * scale.max(1.0), "{name}");
            };
            close("vision", vis.grad(&ge), vis.grad(&gf));
            close("tactile", tac.grad(&ge), tac.grad(&gf));
            let lift = |t: Option<Tensor<2>>| t.map(|t| t.unsqueeze::<4>());
            let lift1 = |t: Option<Tensor<1>>| t.map(|t| t.unsqueeze::<4>());
            for (name, layer) in [
                ("query", &attention.query),
                ("key", &attention.key),
                ("value", &attention.value),
            ] {
                let w = layer.weight.val();
                close(name, lift(w.grad(&ge)), lift(w.grad(&gf)));
                let bias = layer.bias.as_ref().expect("biased projections").val();
                close(name, lift1(bias.grad(&ge)), lift1(bias.grad(&gf)));
            }
            let gamma = attention.gamma.val();
            close("gamma", lift1(gamma.grad(&ge)), lift1(gamma.grad(&gf)));
        }
    }

    /// Mean over all (p, q) of [v_p; t_q] = [mean v; mean t]: `slice-only`
    /// and `direct` give equal logits with shared weights, and so does VTFSA
    /// at initialisation (gamma = 0).
    #[test]
    fn slice_only_and_vtfsa_at_gamma_zero_equal_direct_fusion() {
        let device = Device::flex();
        device.seed(0);
        let direct_cfg = VtfsaConfig::micro().with_fusion(Fusion::Direct);
        let vtfsa = VtfsaConfig::micro().init(&device);
        let share = |fusion: Fusion, attention: Vec<SelfAttention2d>| Vtfsa {
            vision_encoder: vtfsa.vision_encoder.clone(),
            tactile_encoder: vtfsa.tactile_encoder.clone(),
            taxel_encoder: None,
            attention,
            fc1: vtfsa.fc1.clone(),
            fc2: vtfsa.fc2.clone(),
            config: VtfsaConfig::micro().with_fusion(fusion),
        };
        let direct = share(Fusion::Direct, vec![]);
        let slice_only = share(Fusion::SliceOnly, vec![]);
        assert_eq!(direct.config, direct_cfg);
        let x = inputs(&VtfsaConfig::micro(), 3, &device);
        let logits = |m: &Vtfsa| m.forward(&x).logits[0].clone();
        let reference = logits(&direct);
        assert!(max_diff(logits(&slice_only), reference.clone()) < 1e-5);
        assert!(max_diff(logits(&vtfsa), reference.clone()) < 1e-5);
        // With gamma moved off zero, VTFSA differs.
        let mut moved = share(Fusion::SliceAttention, vtfsa.attention.clone());
        moved.attention[0].gamma = Param::from_tensor(Tensor::ones([1], &device));
        assert!(max_diff(logits(&moved), reference) > 1e-6);
    }

    /// Every float tensor of a module, by parameter path; running
    /// statistics as synchronised by `valid`.
    fn tensors(m: &Vtfsa) -> Vec<(String, Vec<f32>)> {
        let m = &m.valid();
        struct Collect(Vec<(String, Vec<f32>)>, Vec<String>);
        impl ModuleVisitor for Collect {
            fn enter_module(&mut self, name: &str, _kind: &str) {
                self.1.push(name.to_string());
            }
            fn exit_module(&mut self, _name: &str, _kind: &str) {
                self.1.pop();
            }
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.push((self.1.join("."), values(p.val())));
            }
        }
        let mut c = Collect(vec![], vec![]);
        m.visit(&mut c);
        c.0
    }

    #[test]
    fn frozen_parts_and_their_batchnorm_statistics_do_not_change_in_a_step() {
        use burn::nn::loss::CrossEntropyLossConfig;
        use burn::optim::{AdamWConfig, GradientsParams};
        use burn::tensor::Int;
        let device = Device::flex().autodiff();
        let c = VtfsaConfig::micro();
        // Move gamma off zero so the attention's projections get gradients.
        let mut m = c.init(&device);
        m.attention[0].gamma = Param::from_tensor(Tensor::full([1], 0.5, &device));
        let m = m.with_frozen(&["encoders"]);
        let before = tensors(&m);
        let x = inputs(&c, 4, &device);
        let y = Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 1, 1, 0], [4]), &device);
        let loss = CrossEntropyLossConfig::new()
            .init(&device)
            .forward(m.forward(&x).logits[0].clone(), y);
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        let mut optim = AdamWConfig::new().with_weight_decay(0.1).init();
        let m = optim.step(1e-2, m, grads);
        let after = tensors(&m);
        assert_eq!(before.len(), after.len());
        let (mut frozen, mut trained) = (0, 0);
        for ((name, a), (_, b)) in before.iter().zip(&after) {
            if name.contains("encoder") {
                // Weights, BatchNorm gammas and betas, running means and variances.
                assert_eq!(a, b, "{name} changed while frozen");
                frozen += 1;
            } else if a != b {
                trained += 1;
            }
        }
        assert!(
            frozen > 20 && trained >= 5,
            "{frozen} frozen, {trained} trained"
        );
        // Unfrozen again, a step changes the encoders' running statistics.
        let m = m.with_frozen(&[]);
        let _ = m.forward(&x);
        let moved = tensors(&m)
            .iter()
            .zip(&after)
            .filter(|((n, a), (_, b))| n.contains("encoder") && a != b)
            .count();
        assert!(moved > 0, "unfreezing restores training-mode BatchNorm");
    }

    /// The micro model fits 32 episodes with arbitrary labels.
    #[test]
    fn micro_model_overfits_32_episodes() {
        use burn::nn::loss::CrossEntropyLossConfig;
        use burn::optim::{AdamConfig, GradientsParams};
        use burn::tensor::Int;
        let device = Device::flex().autodiff();
        device.seed(0);
        let c = VtfsaConfig::micro();
        let mut m = c.init(&device);
        let n = 32;
        let x = inputs(&c, n, &device);
        let labels: Vec<i64> = (0..n as i64).map(|i| (i * 7 / 3) % 2).collect();
        let y = Tensor::<1, Int>::from_data(TensorData::new(labels.clone(), [n]), &device);
        let ce = CrossEntropyLossConfig::new().init(&device);
        let mut optim = AdamConfig::new().init();
        for _ in 0..60 {
            let loss = ce.forward(m.forward(&x).logits[0].clone(), y.clone());
            let grads = GradientsParams::from_grads(loss.backward(), &m);
            m = optim.step(3e-3, m, grads);
        }
        // Judged at inference: BatchNorm on its running statistics.
        let m = m.valid();
        let x = Inputs::new()
            .with(
                "vision",
                Values::R5(x.clip("vision").unwrap().inner()),
                None,
            )
            .with(
                "tactile",
                Values::R5(x.clip("tactile").unwrap().inner()),
                None,
            );
        let logits = values(m.forward(&x).logits[0].clone());
        let correct = logits
            .chunks(2)
            .zip(&labels)
            .filter(|(l, &y)| ((l[1] > l[0]) as i64) == y)
            .count();
        assert_eq!(correct, n, "fits {correct} of {n}");
    }

    /// D1: padding after a sample's last reading leaves its logits alone,
    /// and the first of 50 readings still reaches them (causal receptive
    /// field of 63 readings).
    #[test]
    fn taxel_variant_sees_all_50_readings_and_ignores_padding() {
        let device = Device::flex();
        // Pinned: about one initialisation in 750 has a ReLU cut every path
        // from the first reading (seeds 0-39 all pass by 8e-5 or more).
        device.seed(0);
        let mut c = VtfsaConfig {
            tactile: TactileInput::Taxels,
            ..VtfsaConfig::micro()
        };
        c.fit_to_data(&DataFacts {
            shapes: [("tactile".to_string(), vec![50, 6])].into(),
            head_classes: vec![2],
        });
        assert_eq!(c.taxel_width, 6);
        assert_eq!(c.grids().1, (1, 1));
        let m = c.init(&device);
        let vision = inputs(&c, 1, &device).clip("vision").unwrap();
        let readings = Tensor::<3>::random([1, 50, 6], Distribution::Normal(0.0, 1.0), &device);
        let logits = |r: Tensor<3>, mask: Option<Tensor<2>>| {
            let x = Inputs::new()
                .with("vision", Values::R5(vision.clone()), None)
                .with("tactile", Values::R3(r), mask);
            m.check(&x).unwrap();
            m.forward(&x).logits[0].clone()
        };
        let reference = logits(readings.clone(), None);
        // 10 padded steps of garbage after the 50 real ones.
        let padded = Tensor::cat(
            vec![readings.clone(), Tensor::full([1, 10, 6], 7.0, &device)],
            1,
        );
        let mask = Tensor::<2>::from_data(
            TensorData::new(
                (0..60).map(|i| (i < 50) as u8 as f32).collect::<Vec<_>>(),
                [1, 60],
            ),
            &device,
        );
        assert!(max_diff(logits(padded, Some(mask)), reference.clone()) < 1e-5);
        let first_changed = readings
            .clone()
            .slice_assign([0..1, 0..1, 0..6], Tensor::full([1, 1, 6], 5.0, &device));
        assert!(max_diff(logits(first_changed, None), reference) > 1e-6);
    }

    #[test]
    fn flops_and_positions_follow_the_paper_at_7x7() {
        let p = VtfsaConfig::paper();
        assert_eq!(p.grids(), ((7, 7), (7, 7)));
        assert_eq!(p.positions(), 2401);
        assert_eq!(p.fused_channels(), 1024);
        // Scores and weighted sum N^2 (C~ + C_F) = 2401^2 x 1056 = 6.09 GMAC,
        // projections N C_F (2 C~ + C_F) = 2401 x 1024 x 1088 = 2.67 GMAC: the
        // attention costs more than both encoders (2 x 1.8 GMAC).
        let attention = p.flops() - VtfsaConfig::paper_direct().flops();
        let expected = 2.0 * (2401f64.powi(2) * 1056.0 + 2401.0 * 1024.0 * 1088.0);
        assert_eq!(attention, expected);
        assert!(attention > p.flops() - attention);
        assert_eq!(VtfsaConfig::small().grids(), ((3, 4), (3, 4)));
    }
}
