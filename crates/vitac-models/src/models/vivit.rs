//! ViViT ("ViViT: A Video Vision Transformer", Arnab et al., ICCV 2021) as
//! Han et al. use it for visual-tactile grasping, a baseline of
//! STR-CMFNet's Table 1: each stream's frames cut into patches, linearly
//! embedded with learned space and time positions, then one of ViViT's
//! factorisations (`factorisation`), the mean token through a LayerNorm as
//! the stream's summary, the summaries concatenated with the force
//! parameters through a linear head.
//!
//! - `heads` (factorised dot-product attention, ViViT's model 4, as Han et
//!   al. describe it): in every layer half of the heads attend over space
//!   (the tokens of one frame) and half over time (one token position
//!   across frames); their outputs are concatenated and projected, so each
//!   layer costs no more than one of its halves' full attention.
//! - `encoder` (factorised encoder, model 2): a spatial transformer over each
//!   frame's tokens, the frame's mean token, then a temporal transformer over
//!   the frames (GVT's pre-LN blocks, whose MLP is twice the width whatever
//!   `mlp_ratio` says).
//!
//! Runs on another model's samples (`samples`), so a comparison is on the
//! same inputs: STR-CMFNet's grasp-state clips (with its force parameters
//! beside the summaries, 3 classes) or GVT's slip windows of camera and
//! GelSight frames (2 classes; a window holds fewer frames at the start of
//! its span, so padded frames are masked out of the time heads and the
//! pooling). `paper` is Han et al.'s size: 12 x 16 patches on 120 x 160
//! frames (100 tokens a frame), D = 256, depth 8, 16 heads; `slip` the
//! `small` width on GVT's D0 windows, cut into `slip_grid` patches.

use crate::nn::fused_attention::attention_masked;
use crate::nn::linear::linear;
use crate::nn::softmax::softmax;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::task::TaskSpec;

use std::cell::RefCell;

use crate::io::{AttentionMap, InputError, Inputs, Outputs, TokenPlace};
use crate::models::cnn_lstm::SamplesOf;
use crate::models::gvt::{GvtConfig, SelfBlock, TactileFormat};
use crate::models::str_cmfnet::{clip_shapes, summaries_and_force, ClipShape, StrCmfNetConfig};
use crate::nn::layer_norm::layer_norm;
use crate::nn::mlp::Mlp;
use crate::nn::patch::patch_linear;
use crate::zoo::{ModelSpec, Network, TrainDefaults};

/// Which of ViViT's factorisations each stream uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Factorisation {
    /// Half of each layer's heads over space, half over time.
    Heads,
    /// A spatial transformer per frame, then a temporal one over frames.
    Encoder,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VivitConfig {
    /// The task side: STR-CMFNet's clips (frames, sizes, patch sizes,
    /// modality, force parameters) or GVT's slip windows (frames, sizes,
    /// modality, slip weight); the other model's network fields are unused.
    pub samples: SamplesOf,
    /// Patches (across, down) of a slip window's frames.
    pub slip_grid: (usize, usize),
    pub factorisation: Factorisation,
    pub dim: usize,
    /// Layers (`heads`), or layers of each of the two transformers (`encoder`).
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    pub lr: f64,
    pub batch_size: usize,
}

impl VivitConfig {
    /// Han et al.'s ViViT: 12 x 16 patches on 120 x 160 frames, D = 256,
    /// depth 8, 16 heads (8 over space, 8 over time), on STR-CMFNet's paper
    /// clips resized to 160 x 120 for both streams.
    pub fn paper() -> Self {
        let mut inputs = StrCmfNetConfig::paper();
        inputs.vision_size = (160, 120);
        inputs.vision_patch = (16, 12);
        inputs.tactile_size = (160, 120);
        inputs.tactile_patch = (16, 12);
        VivitConfig {
            samples: SamplesOf::GraspState(inputs),
            slip_grid: (10, 10),
            factorisation: Factorisation::Heads,
            dim: 256,
            depth: 8,
            heads: 16,
            mlp_ratio: 4,
            lr: 5e-4,
            batch_size: 8,
        }
    }

    /// On STR-CMFNet's small clips, as the TimeSformer baseline's size:
    /// width 96, 4 layers, 4 heads.
    pub fn small() -> Self {
        VivitConfig {
            samples: SamplesOf::GraspState(StrCmfNetConfig::small()),
            dim: 96,
            depth: 4,
            heads: 4,
            mlp_ratio: 2,
            ..Self::paper()
        }
    }

    /// The small width on GVT's D0 windows (8 camera and 8 GelSight frames
    /// of 80 x 60, 10 x 10 patches of 8 x 6).
    pub fn slip() -> Self {
        VivitConfig {
            samples: SamplesOf::Slip(GvtConfig::d0()),
            lr: 5e-4,
            batch_size: 32,
            ..Self::small()
        }
    }

    /// Test size on STR-CMFNet's micro clips.
    pub fn micro() -> Self {
        VivitConfig {
            samples: SamplesOf::GraspState(StrCmfNetConfig::micro()),
            dim: 16,
            depth: 1,
            heads: 2,
            ..Self::small()
        }
    }

    /// (input name, frame size, patch size) of each present stream.
    fn streams(&self) -> Vec<ClipShape> {
        match &self.samples {
            SamplesOf::GraspState(c) => clip_shapes(c),
            SamplesOf::Slip(g) => {
                let (gx, gy) = self.slip_grid;
                let patch = |(w, h): (usize, usize)| (w / gx.max(1), h / gy.max(1));
                let mut s = Vec::new();
                if g.modality.vision() {
                    s.push(("vision", g.vision_size, patch(g.vision_size)));
                }
                if g.modality.tactile() {
                    s.push(("tactile", g.tactile_size, patch(g.tactile_size)));
                }
                s
            }
        }
    }

    /// Frames a stream's clips hold at most.
    fn frames(&self, name: &str) -> usize {
        match &self.samples {
            SamplesOf::GraspState(c) => c.frames,
            SamplesOf::Slip(g) if name == "vision" => g.vision_frames,
            SamplesOf::Slip(g) => g.tactile_steps,
        }
    }
}

impl ModelSpec for VivitConfig {
    type Network = Vivit;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("small", Self::small()),
            ("paper", Self::paper()),
            ("slip", Self::slip()),
            ("micro", Self::micro()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        let split = match self.factorisation {
            Factorisation::Heads => 2,
            Factorisation::Encoder => 1,
        };
        if self.heads == 0
            || !self.heads.is_multiple_of(split)
            || !self.dim.is_multiple_of(self.heads)
        {
            return Err(format!(
                "dim {} does not split into {} heads{}",
                self.dim,
                self.heads,
                if split == 2 {
                    " (an even number: half over space, half over time)"
                } else {
                    ""
                }
            ));
        }
        if self.depth == 0 || self.mlp_ratio == 0 {
            return Err("depth and mlp_ratio must be positive".into());
        }
        if let SamplesOf::Slip(g) = &self.samples {
            if g.tactile_format == TactileFormat::Taxels && g.modality.tactile() {
                return Err("ViViT cuts frames into patches; taxel series have none (set samples.tactile_format=images, or use early-fusion)".into());
            }
        }
        for (name, (w, h), (pw, ph)) in self.streams() {
            if pw == 0 || ph == 0 || w < pw || h < ph {
                return Err(format!(
                    "{name}: patches {pw}x{ph} do not fit frames {w}x{h}"
                ));
            }
        }
        Ok(())
    }

    fn task(&self) -> TaskSpec {
        match &self.samples {
            SamplesOf::GraspState(c) => c.task(),
            SamplesOf::Slip(g) => g.task(),
        }
    }

    fn init(&self, device: &Device) -> Vivit {
        Vivit::new(self, device)
    }

    fn flops(&self) -> f64 {
        let d = self.dim as f64;
        let mut f = 0.0;
        for (name, (w, h), (pw, ph)) in self.streams() {
            let t = self.frames(name) as f64;
            let n = ((w / pw) * (h / ph)) as f64;
            f += 2.0 * t * n * (3 * pw * ph) as f64 * d;
            let mlp = 2.0 * 2.0 * d * d * self.mlp_ratio as f64;
            f += self.depth as f64
                * match self.factorisation {
                    // Q, K, V and output projections; half the heads score n keys, half t.
                    Factorisation::Heads => t * n * (2.0 * 4.0 * d * d + 2.0 * d * (n + t) + mlp),
                    // GVT's pre-LN blocks: an MLP of twice the width.
                    Factorisation::Encoder => {
                        let mlp = 2.0 * 2.0 * d * d * 2.0;
                        t * n * (2.0 * 4.0 * d * d + 4.0 * n * d + mlp)
                            + t * (2.0 * 4.0 * d * d + 4.0 * t * d + mlp)
                    }
                };
        }
        f
    }

    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults {
            // Slip windows are rare: pick the checkpoint on macro F1, as GVT does.
            select_macro_f1: matches!(self.samples, SamplesOf::Slip(_)),
            ..TrainDefaults::recipe(self.lr, self.batch_size)
        }
    }
}

/// Scaled dot-product attention of `[G, h, L, dh]` queries, keys and
/// values; `keys` `[G, L]` (1 real, 0 padding) masks padded keys out. With
/// `maps`, the explicit path and its weights `[G, h, L, L]`; without, the
/// fused op (`nn::fused_attention`, the same function).
fn attend(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    keys: Option<Tensor<2>>,
    maps: bool,
) -> (Tensor<4>, Option<Tensor<4>>) {
    if !maps {
        return (attention_masked(q, k, v, keys), None);
    }
    let [g, _, l, dh] = q.dims();
    let mut scores = q.matmul(k.swap_dims(2, 3)) / (dh as f64).sqrt();
    if let Some(m) = keys {
        scores = scores + (m.reshape([g, 1, 1, l]) - 1.0) * 1e9;
    }
    let weights = softmax(scores, 3);
    (weights.clone().matmul(v), Some(weights))
}

/// A layer's space maps `[B*T, h/2, N, N]` and time maps `[B*N, h/2, T, T]`,
/// where they were asked for.
type FactorisedMaps = Option<(Tensor<4>, Tensor<4>)>;

/// Factorised dot-product attention: heads `0 .. h/2` over each frame's
/// tokens, `h/2 .. h` over each token position's frames.
#[derive(Module, Debug)]
pub struct FactorisedAttention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub out: Linear,
    #[module(skip)]
    pub heads: usize,
}

impl FactorisedAttention {
    fn new(d: usize, heads: usize, device: &Device) -> Self {
        let lin = || LinearConfig::new(d, d).init(device);
        FactorisedAttention {
            q: lin(),
            k: lin(),
            v: lin(),
            out: lin(),
            heads,
        }
    }

    /// x `[B, T, N, d]`, frames `[B, T]` (1 real, 0 padding) -> `[B, T, N, d]`,
    /// and with `maps` the space and time heads' maps.
    fn forward(
        &self,
        x: Tensor<4>,
        frames: Option<Tensor<2>>,
        maps: bool,
    ) -> (Tensor<4>, FactorisedMaps) {
        let [b, t, n, d] = x.dims();
        let (h, dh) = (self.heads, d / self.heads);
        let half = h / 2;
        // [B, T, N, h, dh], then one head group as [groups, heads, length, dh].
        let split = |y: Tensor<4>| y.reshape([b, t, n, h, dh]);
        let (q, k, v) = (
            split(linear(&self.q, x.clone())),
            split(linear(&self.k, x.clone())),
            split(linear(&self.v, x)),
        );
        // Reshaped before the narrowing, so that the heads stay a view.
        let space = |y: &Tensor<5>| {
            y.clone()
                .reshape([b * t, n, h, dh])
                .narrow(2, 0, half)
                .swap_dims(1, 2) // [BT, h/2, N, dh]
        };
        let time = |y: &Tensor<5>| {
            y.clone()
                .narrow(3, half, h - half)
                .swap_dims(1, 2) // [B, N, T, h/2, dh]
                .reshape([b * n, t, h - half, dh])
                .swap_dims(1, 2) // [BN, h/2, T, dh]
        };
        let (s, space_maps) = attend(space(&q), space(&k), space(&v), None, maps);
        let s = s.swap_dims(1, 2).reshape([b, t, n, half * dh]);
        // Each token position's time heads see its sample's real frames.
        let keys = frames.map(|m| m.reshape([b, 1, t]).expand([b, n, t]).reshape([b * n, t]));
        let (tm, time_maps) = attend(time(&q), time(&k), time(&v), keys, maps);
        let tm = tm
            .swap_dims(1, 2) // [BN, T, h/2, dh]
            .reshape([b, n, t, (h - half) * dh])
            .swap_dims(1, 2); // [B, T, N, h/2 dh]
        let y = linear(&self.out, Tensor::cat(vec![s, tm], 3));
        (y, space_maps.zip(time_maps))
    }
}

/// Pre-LN block of factorised attention and an MLP.
#[derive(Module, Debug)]
pub struct FactorisedBlock {
    pub norm1: LayerNorm,
    pub attention: FactorisedAttention,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
}

impl FactorisedBlock {
    fn new(d: usize, heads: usize, mlp_ratio: usize, device: &Device) -> Self {
        FactorisedBlock {
            norm1: LayerNormConfig::new(d).init(device),
            attention: FactorisedAttention::new(d, heads, device),
            norm2: LayerNormConfig::new(d).init(device),
            mlp: Mlp::new(d, mlp_ratio, device),
        }
    }

    /// x `[B, T, N, d]`, frames `[B, T]` -> `[B, T, N, d]`, and with `maps`
    /// the layer's maps.
    fn forward(
        &self,
        x: Tensor<4>,
        frames: Option<Tensor<2>>,
        maps: bool,
    ) -> (Tensor<4>, FactorisedMaps) {
        let (context, maps) =
            self.attention
                .forward(layer_norm(&self.norm1, x.clone()), frames, maps);
        let x = x + context;
        (
            x.clone() + self.mlp.forward(layer_norm(&self.norm2, x)),
            maps,
        )
    }
}

/// One stream: patch embedding, positions, the factorised layers, final norm.
#[derive(Module, Debug)]
pub struct Stream {
    pub embed: Conv2d,
    /// `[1, 1, N, dim]` and `[1, T, 1, dim]`.
    pub pos_space: Param<Tensor<4>>,
    pub pos_time: Param<Tensor<4>>,
    /// `heads`: the factorised layers.
    pub blocks: Vec<FactorisedBlock>,
    /// `encoder`: the spatial, then the temporal transformer.
    pub spatial: Vec<SelfBlock>,
    pub temporal: Vec<SelfBlock>,
    pub norm: LayerNorm,
}

impl Stream {
    fn new(c: &VivitConfig, (name, (w, h), (pw, ph)): ClipShape, device: &Device) -> Self {
        let d = c.dim;
        let init = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        let heads = c.factorisation == Factorisation::Heads;
        let layers = |on: bool| if on { c.depth } else { 0 };
        Stream {
            embed: Conv2dConfig::new([3, d], [ph, pw])
                .with_stride([ph, pw])
                .init(device),
            pos_space: init.init([1, 1, (w / pw) * (h / ph), d], device),
            pos_time: init.init([1, c.frames(name), 1, d], device),
            blocks: (0..layers(heads))
                .map(|_| FactorisedBlock::new(d, c.heads, c.mlp_ratio, device))
                .collect(),
            spatial: (0..layers(!heads))
                .map(|_| SelfBlock::new(d, c.heads, 0.0, device))
                .collect(),
            temporal: (0..layers(!heads))
                .map(|_| SelfBlock::new(d, c.heads, 0.0, device))
                .collect(),
            norm: LayerNormConfig::new(d).init(device),
        }
    }

    /// clip `[B, T, 3, H, W]`, frames `[B, T]` (1 real, 0 padding) -> summary
    /// `[B, dim]`; with `record` (the input's name and a list), each
    /// factorised layer's space and time maps as placed attention maps, the
    /// two of a layer one rollout step into the stream (its context
    /// concatenates both head groups before one projection).
    fn forward(
        &self,
        clip: Tensor<5>,
        frames: Option<Tensor<2>>,
        record: Option<(&str, &RefCell<Vec<AttentionMap>>)>,
    ) -> Tensor<2> {
        let [b, t, ch, h, w] = clip.dims();
        let patches = patch_linear(vec![clip.reshape([b * t, ch, h, w])], &[&self.embed]); // [BT, d, gh, gw]
        let [_, d, gh, gw] = patches.dims();
        let n = gh * gw;
        let tokens = patches.reshape([b, t, d, n]).swap_dims(2, 3); // [B, T, N, d]
        let pos_time = self.pos_time.val().narrow(1, 0, t);
        let mut x = tokens + self.pos_space.val() + pos_time;
        for (layer, block) in self.blocks.iter().enumerate() {
            let (y, layer_maps) = block.forward(x, frames.clone(), record.is_some());
            x = y;
            if let (Some((input, maps)), Some((space, time))) = (record, layer_maps) {
                let (rows, cols) = (gh, gw);
                let frame_grid = TokenPlace::PerFrame {
                    input: input.into(),
                    frames: t,
                    rows,
                    cols,
                    lead: 0,
                };
                let cell_time = TokenPlace::PerCell {
                    input: input.into(),
                    frames: t,
                    rows,
                    cols,
                    lead: 0,
                };
                let mut maps = maps.borrow_mut();
                maps.push(
                    AttentionMap::new(format!("layer{layer}.{input}.space"), space)
                        .placed(frame_grid.clone(), frame_grid)
                        .flowing(layer, &[input]),
                );
                maps.push(
                    AttentionMap::new(format!("layer{layer}.{input}.time"), time)
                        .placed(cell_time.clone(), cell_time)
                        .flowing(layer, &[input]),
                );
            }
        }
        // Mean over real frames (all frames without a mask). A window without
        // one real frame sums to 0 over 0 frames: a zero summary, not 0 / 0.
        let weights = frames.unwrap_or_else(|| Tensor::ones([b, t], &x.device())); // [B, T]
        let real = weights.clone().sum_dim(1).reshape([b, 1]).clamp_min(1.0); // [B, 1]
        let summary = if self.spatial.is_empty() {
            let per_frame = x.mean_dim(2).reshape([b, t, d]); // [B, T, d]
            (per_frame * weights.reshape([b, t, 1]))
                .sum_dim(1)
                .reshape([b, d])
                / real
        } else {
            let mut s = x.reshape([b * t, n, d]);
            for block in &self.spatial {
                s = block.forward(s, None);
            }
            let mut f = s.mean_dim(1).reshape([b, t, d]); // a frame's mean token
            for block in &self.temporal {
                f = block.forward(f, Some(weights.clone()));
            }
            (f * weights.reshape([b, t, 1])).sum_dim(1).reshape([b, d]) / real
        };
        layer_norm(&self.norm, summary)
    }
}

#[derive(Module, Debug)]
pub struct Vivit {
    pub vision: Option<Stream>,
    pub tactile: Option<Stream>,
    pub head: Linear,
    #[module(skip)]
    pub config: VivitConfig,
}

impl Vivit {
    fn new(c: &VivitConfig, device: &Device) -> Self {
        let mut vision = None;
        let mut tactile = None;
        for shape in c.streams() {
            let s = Some(Stream::new(c, shape, device));
            match shape.0 {
                "vision" => vision = s,
                _ => tactile = s,
            }
        }
        let width = c.streams().len() * c.dim + c.samples.force_params();
        Vivit {
            vision,
            tactile,
            head: LinearConfig::new(width, c.samples.classes()).init(device),
            config: c.clone(),
        }
    }

    /// The streams' summaries (and the force parameters on grasp states);
    /// with `record`, every factorised layer's maps.
    fn summaries(
        &self,
        x: &Inputs,
        record: Option<&RefCell<Vec<AttentionMap>>>,
    ) -> Result<Tensor<2>, InputError> {
        let streams = (self.vision.as_ref(), self.tactile.as_ref());
        let name_of = |s: &Stream| match self.vision.as_ref() {
            Some(v) if std::ptr::eq(v, s) => "vision",
            _ => "tactile",
        };
        match self.config.samples {
            SamplesOf::GraspState(_) => summaries_and_force(x, streams, |s: &Stream, clip| {
                s.forward(clip, None, record.map(|r| (name_of(s), r)))
            }),
            SamplesOf::Slip(_) => {
                let mut parts = Vec::new();
                for (name, stream) in [("vision", streams.0), ("tactile", streams.1)] {
                    if let Some(s) = stream {
                        let rec = record.map(|r| (name, r));
                        parts.push(s.forward(x.clip(name)?, x.mask(name), rec));
                    }
                }
                Ok(Tensor::cat(parts, 1))
            }
        }
    }
}

impl Network for Vivit {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// vision, tactile `[B, T, 3, H, W]` (with `[B, T]` masks on slip
    /// windows), force `[B, P]` on grasp states -> logits `[B, 3]` (grasp
    /// state) or `[B, 2]` (slip).
    fn forward(&self, x: &Inputs) -> Outputs {
        let z = self
            .summaries(x, None)
            .expect("inputs are checked against the task before the forward");
        Outputs::logits(vec![self.head.forward(z)])
    }

    /// Every factorised layer's space and time maps; with the factorised
    /// heads they are all of the stream's token mixing (the summary is a
    /// mean), so the rollout covers the model. The factorised encoder's
    /// layers are not returned.
    fn forward_explained(&self, x: &Inputs) -> Outputs {
        let maps = RefCell::new(Vec::new());
        let z = self
            .summaries(x, Some(&maps))
            .expect("inputs are checked against the task before the forward");
        let attention = maps.into_inner();
        Outputs {
            attention_complete: self.config.factorisation == Factorisation::Heads
                && !attention.is_empty(),
            attention,
            ..Outputs::logits(vec![self.head.forward(z)])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Values;
    use crate::models::fit_test::{fit_first_head, grasp_state_inputs};
    use burn::tensor::{Distribution, TensorData};

    fn grasp(c: &VivitConfig) -> &StrCmfNetConfig {
        match &c.samples {
            SamplesOf::GraspState(g) => g,
            SamplesOf::Slip(_) => panic!("grasp-state samples expected"),
        }
    }

    /// Micro ViViT on GVT's D0 slip windows of 16 x 12 frames, `steps`
    /// camera frames and GelSight steps a window.
    fn slip_vivit(factorisation: Factorisation, steps: usize) -> VivitConfig {
        let mut g = GvtConfig::d0();
        g.vision_size = (16, 12);
        g.tactile_size = (16, 12);
        g.vision_frames = steps;
        g.tactile_steps = steps;
        VivitConfig {
            samples: SamplesOf::Slip(g),
            slip_grid: (4, 3),
            factorisation,
            ..VivitConfig::micro()
        }
    }

    /// A slip window whose last two camera frames are padding gives the
    /// logits of the same window without them, in both factorisations.
    #[test]
    fn slip_windows_give_two_logits_and_padding_changes_nothing() {
        let device = Device::flex();
        for factorisation in [Factorisation::Heads, Factorisation::Encoder] {
            let c = slip_vivit(factorisation, 5);
            c.validate().unwrap();
            let m = c.init(&device);
            let clip = |l: usize| {
                Tensor::<5>::random([1, l, 3, 12, 16], Distribution::Uniform(0.0, 1.0), &device)
            };
            let (v, t) = (clip(3), clip(5));
            let short = Inputs::new()
                .with("vision", Values::R5(v.clone()), None)
                .with("tactile", Values::R5(t.clone()), None);
            let mask = Tensor::<2>::from_data(
                TensorData::new(vec![1.0f32, 1.0, 1.0, 0.0, 0.0], [1, 5]),
                &device,
            );
            let padded = Inputs::new()
                .with(
                    "vision",
                    Values::R5(Tensor::cat(vec![v, clip(2)], 1)),
                    Some(mask),
                )
                .with("tactile", Values::R5(t), None);
            let a = m.forward(&short).logits[0].clone();
            assert_eq!(a.dims(), [1, 2]);
            let (a, b) = (
                a.into_data().try_to_vec::<f32>().unwrap(),
                m.forward(&padded).logits[0]
                    .clone()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap(),
            );
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() < 1e-4, "{factorisation:?}: {a:?} vs {b:?}");
            }
        }
        let taxels = VivitConfig {
            samples: SamplesOf::Slip(GvtConfig::d1()),
            ..VivitConfig::micro()
        };
        assert!(taxels.validate().unwrap_err().contains("taxel"));
    }

    /// A slip window whose camera has no real frame (all masked) gives
    /// finite logits that do not depend on what the masked frames hold.
    #[test]
    fn a_window_without_real_frames_gives_finite_logits() {
        let device = Device::flex();
        for factorisation in [Factorisation::Heads, Factorisation::Encoder] {
            let m = slip_vivit(factorisation, 4).init(&device);
            let clip =
                || Tensor::<5>::random([1, 4, 3, 12, 16], Distribution::Uniform(0.0, 1.0), &device);
            let tactile = clip();
            let logits = |vision: Tensor<5>| {
                let none = Tensor::<2>::zeros([1, 4], &device);
                let x = Inputs::new()
                    .with("vision", Values::R5(vision), Some(none))
                    .with("tactile", Values::R5(tactile.clone()), None);
                m.forward(&x).logits[0]
                    .clone()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap()
            };
            let (a, b) = (logits(clip()), logits(clip()));
            assert!(a.iter().all(|v| v.is_finite()), "{factorisation:?}: {a:?}");
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() < 1e-5, "{factorisation:?}: {a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn both_factorisations_and_every_preset_give_three_logits() {
        let device = Device::flex();
        for factorisation in [Factorisation::Heads, Factorisation::Encoder] {
            let c = VivitConfig {
                factorisation,
                ..VivitConfig::micro()
            };
            c.validate().unwrap();
            let out = c
                .init(&device)
                .forward(&grasp_state_inputs(grasp(&c), 2, &device));
            assert_eq!(out.logits[0].dims(), [2, 3]);
        }
        for (name, c) in VivitConfig::presets() {
            assert!(c.validate().is_ok(), "{name}");
        }
        // Han et al.'s size: 100 tokens a frame.
        let p = VivitConfig::paper();
        let ((w, h), (pw, ph)) = (grasp(&p).vision_size, grasp(&p).vision_patch);
        assert_eq!((w / pw) * (h / ph), 100);
        let odd = VivitConfig {
            heads: 3,
            dim: 12,
            ..VivitConfig::micro()
        };
        assert!(odd.validate().unwrap_err().contains("half over space"));
    }

    /// The space heads see only their frame and the time heads only their
    /// token position: with the time heads' values zeroed, changing frame 1
    /// leaves frame 0's output as it was; with them, it does not.
    #[test]
    fn space_heads_stay_in_their_frame_and_time_heads_cross_frames() {
        let device = Device::flex();
        device.seed(0);
        let mut a = FactorisedAttention::new(8, 2, &device);
        let x = Tensor::<4>::random([1, 2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
        let y = x.clone().slice_assign(
            [0..1, 1..2, 0..3, 0..8],
            Tensor::random([1, 1, 3, 8], Distribution::Normal(0.0, 1.0), &device),
        );
        let frame0 = |a: &FactorisedAttention, x: Tensor<4>| {
            a.forward(x, None, false)
                .0
                .narrow(1, 0, 1)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        let changed = |a: &FactorisedAttention| {
            frame0(a, x.clone())
                .iter()
                .zip(frame0(a, y.clone()))
                .map(|(p, q)| (p - q).abs())
                .fold(0.0f32, f32::max)
        };
        assert!(changed(&a) > 1e-4, "time heads carry frame 1 into frame 0");
        // Zero the value columns of the time heads (the second half of dh-wide blocks).
        let w = a.v.weight.val();
        let keep = Tensor::<2>::cat(
            vec![
                Tensor::ones([8, 4], &device),
                Tensor::zeros([8, 4], &device),
            ],
            1,
        );
        a.v.weight = Param::from_tensor(w * keep);
        if let Some(bias) = &a.v.bias {
            let keep = Tensor::<1>::cat(
                vec![Tensor::ones([4], &device), Tensor::zeros([4], &device)],
                0,
            );
            a.v.bias = Some(Param::from_tensor(bias.val() * keep));
        }
        assert!(changed(&a) < 1e-6, "space heads see frame 0 alone");
    }

    /// The explained pass gives the same logits and, with factorised heads,
    /// a space and a time map per layer and stream, placed on the patch grid
    /// (map counts: [frames] and [cells] a sample), the pair of a layer one step.
    #[test]
    fn the_explained_forward_returns_each_layers_space_and_time_maps() {
        let device = Device::flex();
        let c = VivitConfig::micro();
        let m = c.init(&device);
        let x = grasp_state_inputs(grasp(&c), 1, &device);
        let (plain, explained) = (m.forward(&x), m.forward_explained(&x));
        let diff = (plain.logits[0].clone() - explained.logits[0].clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "{diff}");
        assert!(explained.attention_complete);
        assert_eq!(explained.attention.len(), 2 * 2 * c.depth);
        for pair in explained.attention.chunks(2) {
            assert_eq!(pair[0].flow, pair[1].flow, "{}", pair[0].name);
            let Some(TokenPlace::PerFrame {
                frames, rows, cols, ..
            }) = pair[0].queries.clone()
            else {
                panic!("{} not per frame", pair[0].name);
            };
            assert_eq!(pair[0].weights.dims()[0], frames);
            assert_eq!(pair[1].weights.dims()[0], rows * cols);
            assert_eq!(pair[1].weights.dims()[2], frames);
        }
        let encoder = VivitConfig {
            factorisation: Factorisation::Encoder,
            ..VivitConfig::micro()
        };
        let out = encoder.init(&device).forward_explained(&x);
        assert!(!out.attention_complete && out.attention.is_empty());
    }

    #[test]
    fn micro_model_overfits_32_clips() {
        let device = Device::flex().autodiff();
        // Width 32, not micro's 16: at 16 two inits of seeds 0-23 stalled at
        // 16 and 22 of 32 (800 steps still left one at 21, and 2e-3 diverged
        // on half), while at 32 all 24 fit every clip (and seeds 0-19 again
        // on this build). The seed pins the init only where no other test
        // draws from Burn's generator meanwhile: under nextest (CI), one
        // process per test; under `cargo test`, with one test thread.
        let c = VivitConfig {
            dim: 32,
            ..VivitConfig::micro()
        };
        let n = 32;
        let labels: Vec<i64> = (0..n as i64).map(|i| (i * 7 / 3) % 3).collect();
        device.seed(0);
        let x = grasp_state_inputs(grasp(&c), n, &device);
        let correct = fit_first_head(c.init(&device), &x, &labels, (400, 1e-3), &device);
        // Chance is about 11 of 32.
        assert!(correct >= n - 2, "fits {correct} of {n}");
    }
}
