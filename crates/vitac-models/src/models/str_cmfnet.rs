//! STR-CMFNet ("STR-CMFNet: A Visual-Tactile Spatio-Temporal Rectification
//! and Cross-Modal Fusion Network for Slip Detection"): grasp state (slip /
//! safe / over-force) for a candidate force threshold, from camera and
//! GelSight / DIGIT clips of the exploration and the force parameters,
//! eq. (1): argmax FC(X_final || P_force).
//!
//! Design decisions (the paper leaves them open; they change the cost about
//! tenfold, so `vitac bench` reports GFLOPs):
//! - Four hierarchical stages, dims 64-128-256-512 (paper), in the manner of
//!   the CMX / SegFormer backbones the FRM comes from: per-frame patch
//!   embedding to a 10 x 10 grid for both streams (camera 160x120 / 16x12
//!   patches, tactile 200x150 / 20x15), so the streams line up for
//!   rectification; 2x2 patch merging between stages (10 -> 5 -> 3 -> 2).
//! - Inside a stage, pre-norm divided space-time blocks (attention over a
//!   frame's tokens, then over time at each position, then the MLP). "The
//!   number of layers is set to 8": two blocks per stage.
//! - Heads: the paper's 16 heads give a head size of 4 at dim 64, too small
//!   to attend with; we keep a head size of 32 (2-4-8-16 heads), so the last
//!   stage has the paper's 16.
//! - Fusion layers (FRM before a block, cross-attention after it): 4 by
//!   default, one per stage (the first block of each); the 2- and 6-layer
//!   variants of Table 2 spread them evenly over the 8 blocks. A preset with
//!   fewer blocks than fusion layers (`small` has 4) refuses the request
//!   rather than clamping it; add blocks for the 6-layer variant.
//! - Cross-attention is per frame (a frame's visual tokens attend the same
//!   frame's tactile tokens), since the time grid is shared.
//! - The head (eq. 1) reads X_final, the last stage's tokens of both
//!   streams, layer-normalised (as the CMX / SegFormer stages end) and
//!   averaged over space and time, beside the force parameters
//!   (standardised by the engine with training-set statistics stored in the
//!   run) -> FC; that is the `paper` preset. The project's recipe
//!   (`recipe`, used by `small`) reads every stage (`head_stages`) frame by
//!   frame; `pool_norm` moves the norm after pooling or drops it.
//!   Normalising tokens before pooling, rather than the pooled vector, keeps
//!   how many tokens changed (contact area, texture travel) in the pooled
//!   features, where a norm over the pooled vector would divide a clip's
//!   overall change out; it also keeps their scale, which grows with depth,
//!   from swamping the force parameters.
//! - The recipe embeds each frame's change since the clip's first frame
//!   beside the frame (`frame_delta`), as GelSight processing subtracts a
//!   reference frame: the contact's growth in the pinch and the texture's
//!   travel in the slide stand out from the static gel pattern; and its
//!   magnitude (`delta_magnitude`), since a signed change cancels within a
//!   patch. `change_stem` adds a per-pixel MLP before the change's patch
//!   embedding, `delta_gain` scales the change.
//! - The recipe's head keeps each frame's pooled features in order
//!   (`TimePooling::PerFrame`) rather than averaging over time: the cues sit
//!   in particular phases (stiffness in how fast the pinch contact grows,
//!   friction in when the slide slips). Measured on 1500 simulated fruit
//!   grasps with hand-made tactile statistics (mean change, changed area and
//!   frame-to-frame change) beside force and object id in a logistic
//!   regression: 82 % with them per frame, 76 % averaged per phase, 67 %
//!   averaged over the clip, 64 % without them.
//! - `small-online`, the quick start's, is `small` for training on fresh
//!   episodes every epoch, where the network underfits rather than
//!   memorises: a stronger change, tokens pooled without a norm (their
//!   change magnitude kept) and the force amplified where the head reads it
//!   (`force_gain`), all three for faster learning (`small_online`).
//! - Single-modality variants (`modality = vision | tactile`) build only that
//!   stream; FRM and cross-attention, which need two streams, are off, and
//!   the head reads that stream's pooled features.
//! - T fixes parameter shapes (the temporal MLP maps 4T to 2T): the task
//!   declares fixed-length clips, and clips of another length are rejected.
//! - Task: one sample per episode, T frames of the exploration window on the
//!   tactile clock (the slower stream, the one rectification pairs with),
//!   the camera frame nearest each; one head, grasp state.

use burn::module::Module;
use burn::nn::{
    BatchNorm, BatchNormConfig, Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear,
    LinearConfig,
};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::prep::Window;
use vitac_data::task::{
    Clock, HeadSpec, InputKind, InputSpec, LabelSource, Length, Sampling, Scalar, StreamSel,
    TaskSpec,
};
use vitac_data::StreamKind;

use crate::io::{AttentionMap, InputError, Inputs, Outputs, Readout, TokenPlace};
use crate::nn::batch_norm::batch_norm;
use crate::nn::cross_modal::{CrossModalFusion, FusionWeights};
use crate::nn::frm::FeatureRectification;
use crate::nn::layer_norm::layer_norm;
use crate::nn::patch::{merged, ChangeEmbedding, PatchEmbed, PatchMerge};
use crate::nn::space_time::SpaceTimeBlock;
use crate::nn::streams::side_by_side;
use crate::zoo::{ModelSpec, Network};

/// The FRM ablation of the paper's Table 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrmMode {
    /// L_T = L_S = `lambda` (0.5).
    Full,
    /// L_T = 1, L_S = 0.
    TimeOnly,
    /// L_T = 0, L_S = 1.
    SpaceOnly,
    Off,
}

/// Which streams the network reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Modality {
    Both,
    Vision,
    Tactile,
}

impl Modality {
    pub fn vision(self) -> bool {
        self != Modality::Tactile
    }
    pub fn tactile(self) -> bool {
        self != Modality::Vision
    }
}

/// How the head sees time in each stage's pooled features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TimePooling {
    /// Average over the T frames: `[B, C]` per stage and stream.
    #[default]
    Mean,
    /// Keep each frame's spatial average in order: `[B, T * C]`, so the head
    /// can weigh the phases of the exploration (pinch: stiffness; slide:
    /// friction) and contrast frames linearly.
    PerFrame,
}

/// How each stage's tokens are normalised on their way to the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PoolNorm {
    /// LayerNorm on every token, then pooling (as CMX / SegFormer stages
    /// end): each token's channel vector is rescaled to unit spread, so how
    /// strongly a patch changed reaches the head only as a direction.
    #[default]
    Token,
    /// Pool first, then standardise each pooled feature across clips
    /// (BatchNorm with running statistics at inference): a clip's change
    /// magnitude survives, and every feature reaches the head on one scale.
    Batch,
    /// Pool the raw tokens.
    None,
}

/// STR-CMFNet configuration; every ablation is a field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrCmfNetConfig {
    /// Frames per clip, T.
    pub frames: usize,
    /// Camera frame (width, height) and patch (width, height).
    pub vision_size: (usize, usize),
    pub vision_patch: (usize, usize),
    pub tactile_size: (usize, usize),
    pub tactile_patch: (usize, usize),
    pub dims: [usize; 4],
    pub heads: [usize; 4],
    pub blocks: [usize; 4],
    pub mlp_ratio: usize,
    pub frm: FrmMode,
    /// L_T = L_S for `FrmMode::Full` (eq. 7), 0.5 in the paper.
    pub lambda: f32,
    pub cross_attention: bool,
    /// One W_q, W_k, W_v for both directions (eq. 9) or one set per direction.
    pub shared_qkv: bool,
    /// FRM + cross-attention layers, spread evenly over the blocks (2, 4 or 6 in Table 2).
    pub fusion_layers: usize,
    pub modality: Modality,
    /// Force parameters: 1 (threshold) or 2 (threshold, gripper width).
    pub force_params: usize,
    /// Scale of the standardised force parameters where the head reads them
    /// (1: as eq. 1 writes it). Every label is a side of a threshold on the
    /// force, so the head needs a large weight on it; Adam moves a weight by
    /// about `lr` a step whatever its gradient, and at 1 the force term
    /// takes epochs to grow (training accuracy near chance after the first).
    /// A gain `g` makes it `g` times faster without changing what the head
    /// can express.
    #[serde(default = "unit_gain")]
    pub force_gain: f32,
    /// The phase window clips are read from: the exploration before the
    /// grasp (the paper), or through lift and hold (shows the outcome; for contrast only).
    #[serde(default = "exploration")]
    pub window: Window,
    pub classes: usize,
    pub dropout: f64,
    /// Hidden width of the classifier after `X_final || P_force` (0: one linear FC
    /// as eq. 1 writes it; > 0: FC -> GELU -> FC, which lets the threshold the
    /// force parameters are compared with depend on what the sensors saw).
    #[serde(default)]
    pub head_hidden: usize,
    /// Also embed each frame's change since the clip's first frame (both
    /// streams), as GelSight processing subtracts a reference frame.
    #[serde(default)]
    pub frame_delta: bool,
    /// With `frame_delta`, also embed the change's magnitude `|x_t - x_0|`
    /// (a signed change cancels within a patch; its magnitude does not).
    #[serde(default)]
    pub delta_magnitude: bool,
    /// With `delta_magnitude`, embed it saturated (`tanh`): a patch then
    /// weighs how many of its pixels changed (see `ChangeEmbedding::saturate`).
    #[serde(default)]
    pub delta_saturate: bool,
    /// With `frame_delta`, the change's scale before embedding (4: the
    /// frames' own scale).
    #[serde(default = "frame_scale")]
    pub delta_gain: f32,
    /// With `frame_delta`, hidden channels of a per-pixel MLP on the change
    /// before its patch embedding (0: none; see `ChangeEmbedding::stem`).
    #[serde(default)]
    pub change_stem: usize,
    /// Initial bias of the FRM's gate outputs (None: default initialisation;
    /// about -4 starts the rectification near the identity).
    #[serde(default)]
    pub frm_gate_bias: Option<f32>,
    #[serde(default)]
    pub time_pooling: TimePooling,
    #[serde(default)]
    pub pool_norm: PoolNorm,
    /// How many of the last stages the head reads: 1 is the paper's
    /// X_final (the last stage's fused features), 4 every stage's.
    #[serde(default = "all_stages")]
    pub head_stages: usize,
}

fn all_stages() -> usize {
    4
}

fn frame_scale() -> f32 {
    4.0
}

fn unit_gain() -> f32 {
    1.0
}

/// An input's name, its frames' (width, height) and its patches'.
pub(crate) type ClipShape = (&'static str, (usize, usize), (usize, usize));

/// (input name, frame size, patch size) of each clip stream `c` reads.
pub(crate) fn clip_shapes(c: &StrCmfNetConfig) -> Vec<ClipShape> {
    let mut s = Vec::new();
    if c.modality.vision() {
        s.push(("vision", c.vision_size, c.vision_patch));
    }
    if c.modality.tactile() {
        s.push(("tactile", c.tactile_size, c.tactile_patch));
    }
    s
}

/// The present clip streams of a baseline on STR-CMFNet's samples, built by
/// `make(frame size, patch size)`: (vision, tactile).
pub(crate) fn clip_streams<S>(
    c: &StrCmfNetConfig,
    mut make: impl FnMut((usize, usize), (usize, usize)) -> S,
) -> (Option<S>, Option<S>) {
    (
        c.modality
            .vision()
            .then(|| make(c.vision_size, c.vision_patch)),
        c.modality
            .tactile()
            .then(|| make(c.tactile_size, c.tactile_patch)),
    )
}

/// Each present stream's summary of its clip, then the force parameters:
/// `[B, streams x d + P]`, what the baselines' heads read.
pub(crate) fn summaries_and_force<S>(
    x: &Inputs,
    (vision, tactile): (Option<&S>, Option<&S>),
    summary: impl Fn(&S, Tensor<5>) -> Tensor<2>,
) -> Result<Tensor<2>, InputError> {
    let mut parts = Vec::new();
    for (name, stream) in [("vision", vision), ("tactile", tactile)] {
        if let Some(s) = stream {
            parts.push(summary(s, x.clip(name)?));
        }
    }
    parts.push(x.scalars("force")?);
    Ok(Tensor::cat(parts, 1))
}

impl StrCmfNetConfig {
    /// The paper as written (see the module doc for the choices it leaves
    /// open): frames embedded as they are, and the head reading X_final, the
    /// last stage's fused tokens averaged over space and time, beside the
    /// force threshold (eq. 1). On a 2-core CPU this is a benchmark, not
    /// something to train in CI.
    pub fn paper() -> Self {
        StrCmfNetConfig {
            frames: 8,
            vision_size: (160, 120),
            vision_patch: (16, 12),
            tactile_size: (200, 150),
            tactile_patch: (20, 15),
            dims: [64, 128, 256, 512],
            heads: [2, 4, 8, 16],
            blocks: [2, 2, 2, 2],
            mlp_ratio: 4,
            frm: FrmMode::Full,
            lambda: 0.5,
            cross_attention: true,
            shared_qkv: true,
            fusion_layers: 4,
            modality: Modality::Both,
            force_params: 1,
            force_gain: unit_gain(),
            window: Window::Exploration,
            classes: 3,
            dropout: 0.1,
            head_hidden: 0,
            frame_delta: false,
            delta_magnitude: false,
            delta_saturate: false,
            delta_gain: frame_scale(),
            change_stem: 0,
            frm_gate_bias: None,
            time_pooling: TimePooling::Mean,
            pool_norm: PoolNorm::Token,
            head_stages: 1,
        }
    }

    /// Quick-start size: dims 32-48-64-96, one block per stage, camera 80x60 and
    /// tactile 100x75 cut into the paper's patch sizes (a 5 x 5 grid, half the paper's).
    pub fn small() -> Self {
        StrCmfNetConfig {
            vision_size: (80, 60),
            tactile_size: (100, 75),
            dims: [32, 48, 64, 96],
            heads: [2, 2, 4, 4],
            blocks: [1, 1, 1, 1],
            mlp_ratio: 2,
            ..Self::recipe(Self::paper())
        }
    }

    /// `small` for training on fresh episodes every epoch (`--online`; the
    /// quick start), where nothing can be memorised and what limits the
    /// network is how fast it learns (README, issue 8's tables):
    /// - the change enters 4x stronger (`delta_gain = 16`): it starts on the
    ///   frames' scale instead of a few grey levels;
    /// - tokens are pooled as they are (`PoolNorm::None`), so how strongly a
    ///   patch changed reaches the head as a magnitude, not only a direction;
    /// - the head reads the force 8x amplified (`force_gain = 8`), so its
    ///   weight on the force grows within the first epochs rather than over six.
    ///
    /// On a fixed set the first two memorise it (README), so `small` keeps
    /// neither.
    pub fn small_online() -> Self {
        StrCmfNetConfig {
            delta_gain: 16.0,
            pool_norm: PoolNorm::None,
            force_gain: 8.0,
            ..Self::small()
        }
    }

    /// The project's recipe on top of an architecture, where it differs from
    /// the paper (measured on simulated fruit grasps; figures in the README):
    /// - each frame's change since the clip's first frame is embedded beside
    ///   the frame (`frame_delta`), and its magnitude (`delta_magnitude`);
    /// - the head reads every stage (`head_stages = 4`) frame by frame
    ///   (`TimePooling::PerFrame`), so it sees when in the exploration
    ///   something changed, not only the last stage's average.
    pub fn recipe(base: Self) -> Self {
        StrCmfNetConfig {
            frame_delta: true,
            delta_magnitude: true,
            time_pooling: TimePooling::PerFrame,
            head_stages: 4,
            ..base
        }
    }

    /// Test size: a few seconds per training test.
    pub fn micro() -> Self {
        StrCmfNetConfig {
            frames: 4,
            vision_size: (40, 30),
            vision_patch: (8, 6),
            tactile_size: (40, 30),
            tactile_patch: (8, 6),
            dims: [16, 16, 24, 24],
            heads: [2, 2, 2, 2],
            blocks: [1, 1, 1, 1],
            mlp_ratio: 2,
            dropout: 0.0,
            ..Self::recipe(Self::paper())
        }
    }

    /// How patch embeddings see the change since the first frame.
    pub fn change_embedding(&self) -> Option<ChangeEmbedding> {
        self.frame_delta.then_some(ChangeEmbedding {
            magnitude: self.delta_magnitude,
            saturate: self.delta_saturate,
            gain: self.delta_gain,
            stem: self.change_stem,
        })
    }

    /// (L_T, L_S) of eq. 7 for the FRM mode.
    pub fn lambdas(&self) -> (f32, f32) {
        match self.frm {
            FrmMode::Full => (self.lambda, self.lambda),
            FrmMode::TimeOnly => (1.0, 0.0),
            FrmMode::SpaceOnly => (0.0, 1.0),
            FrmMode::Off => (0.0, 0.0),
        }
    }

    /// Token grid (w, h) of the first stage; both streams must agree when both are used.
    pub fn grid(&self) -> (usize, usize) {
        if self.modality.vision() {
            (
                self.vision_size.0 / self.vision_patch.0,
                self.vision_size.1 / self.vision_patch.1,
            )
        } else {
            (
                self.tactile_size.0 / self.tactile_patch.0,
                self.tactile_size.1 / self.tactile_patch.1,
            )
        }
    }

    /// Block indices (0-based, over all stages) preceded by a fusion layer.
    pub fn fusion_blocks(&self) -> Vec<usize> {
        let total: usize = self.blocks.iter().sum();
        // `validate` refuses more fusion layers than blocks.
        let n = self.fusion_layers.min(total);
        let mut v: Vec<usize> = (0..n)
            .map(|i| ((i * total) as f64 / n as f64).round() as usize)
            .collect();
        v.dedup();
        v
    }

    /// Checks the configuration; the message says what to change.
    pub fn validate(&self) -> Result<(), String> {
        if self.frames == 0 {
            return Err("frames must be at least 1".into());
        }
        for (name, size, patch) in [
            ("vision", self.vision_size, self.vision_patch),
            ("tactile", self.tactile_size, self.tactile_patch),
        ] {
            if patch.0 == 0 || patch.1 == 0 || size.0 % patch.0 != 0 || size.1 % patch.1 != 0 {
                return Err(format!(
                    "{name} frames of {}x{} do not split into {}x{} patches",
                    size.0, size.1, patch.0, patch.1
                ));
            }
        }
        if self.delta_saturate && !(self.frame_delta && self.delta_magnitude) {
            return Err("delta_saturate needs frame_delta and delta_magnitude (it saturates the change's magnitude)".into());
        }
        if self.modality == Modality::Both {
            let gv = (
                self.vision_size.0 / self.vision_patch.0,
                self.vision_size.1 / self.vision_patch.1,
            );
            let gt = (
                self.tactile_size.0 / self.tactile_patch.0,
                self.tactile_size.1 / self.tactile_patch.1,
            );
            if gv != gt {
                return Err(format!("vision grid {gv:?} and tactile grid {gt:?} differ; rectification needs one grid"));
            }
        }
        for s in 0..4 {
            if self.heads[s] == 0 || !self.dims[s].is_multiple_of(self.heads[s]) {
                return Err(format!(
                    "stage {}: dim {} is not divisible by {} heads",
                    s + 1,
                    self.dims[s],
                    self.heads[s]
                ));
            }
            if self.blocks[s] == 0 {
                return Err(format!("stage {} has no blocks", s + 1));
            }
        }
        let total: usize = self.blocks.iter().sum();
        if self.fusion_layers > total {
            return Err(format!(
                "fusion_layers = {} needs at least that many blocks, and blocks {:?} has {total}; \
                 add blocks (e.g. --set blocks=[2,2,2,2]) or use fewer fusion layers",
                self.fusion_layers, self.blocks
            ));
        }
        if !(1..=4).contains(&self.head_stages) {
            return Err(format!(
                "head_stages must be 1 (the last stage, X_final) to 4 (every stage), found {}",
                self.head_stages
            ));
        }
        if !(1..=2).contains(&self.force_params) {
            return Err(format!(
                "force_params must be 1 (threshold) or 2 (threshold, gripper width), found {}",
                self.force_params
            ));
        }
        if !(self.force_gain.is_finite() && self.force_gain > 0.0) {
            return Err(format!(
                "force_gain must be a positive number, found {}",
                self.force_gain
            ));
        }
        if self.classes != 3 {
            return Err(format!(
                "classes must be 3 (slip / safe / over-force), found {}",
                self.classes
            ));
        }
        Ok(())
    }
}

fn exploration() -> Window {
    Window::Exploration
}

impl ModelSpec for StrCmfNetConfig {
    type Network = StrCmfNet;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("small", Self::small()),
            ("small-online", Self::small_online()),
            ("paper", Self::paper()),
            ("micro", Self::micro()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        StrCmfNetConfig::validate(self)
    }

    fn task(&self) -> TaskSpec {
        let clip = |kind, size, clock| InputKind::Clip {
            streams: StreamSel::kind(kind),
            length: Length::Fixed(self.frames),
            size,
            clock,
        };
        let mut inputs = Vec::new();
        if self.modality.tactile() {
            inputs.push(InputSpec::new(
                "tactile",
                clip(StreamKind::TactileImage, self.tactile_size, Clock::Own),
            ));
        }
        if self.modality.vision() {
            let clock = if self.modality.tactile() {
                Clock::Follow("tactile".into())
            } else {
                Clock::Own
            };
            inputs.push(InputSpec::new(
                "vision",
                clip(StreamKind::Rgb, self.vision_size, clock),
            ));
        }
        let mut fields = vec![Scalar::ForceThreshold];
        if self.force_params > 1 {
            fields.push(Scalar::GripperWidth);
        }
        inputs.push(InputSpec::new(
            "force",
            InputKind::Scalars {
                fields,
                normalise: true,
            },
        ));
        TaskSpec {
            sampling: Sampling::PerEpisode {
                window: self.window,
            },
            inputs,
            heads: vec![HeadSpec::new("grasp_state", LabelSource::GraspState)],
        }
    }

    fn init(&self, device: &Device) -> StrCmfNet {
        StrCmfNetConfig::init(self, device)
    }

    fn flops(&self) -> f64 {
        StrCmfNetConfig::flops(self)
    }
}

impl StrCmfNetConfig {
    pub fn init(&self, device: &Device) -> StrCmfNet {
        let grid = self.grid();
        let mut grids = vec![grid];
        for _ in 1..4 {
            let g = *grids.last().unwrap_or(&grid);
            grids.push((merged(g.0), merged(g.1)));
        }
        let two = self.modality == Modality::Both;
        let (lt, ls) = self.lambdas();
        let fusion = self.fusion_blocks();
        let mut blocks_v = Vec::new();
        let mut blocks_t = Vec::new();
        let mut frms = Vec::new();
        let mut cross = Vec::new();
        let mut block = 0;
        for s in 0..4 {
            for _ in 0..self.blocks[s] {
                let (d, h) = (self.dims[s], self.heads[s]);
                if self.modality.vision() {
                    blocks_v.push(SpaceTimeBlock::new(d, h, self.mlp_ratio, device));
                }
                if self.modality.tactile() {
                    blocks_t.push(SpaceTimeBlock::new(d, h, self.mlp_ratio, device));
                }
                let here = two && fusion.contains(&block);
                frms.push((here && self.frm != FrmMode::Off).then(|| {
                    FeatureRectification::new(self.frames, d, lt, ls, self.frm_gate_bias, device)
                }));
                cross.push(
                    (here && self.cross_attention)
                        .then(|| CrossModalFusion::new(d, h, self.shared_qkv, device)),
                );
                block += 1;
            }
        }
        let merges = |on: bool| -> Vec<PatchMerge> {
            if on {
                (0..3)
                    .map(|s| PatchMerge::new(self.dims[s], self.dims[s + 1], grids[s], device))
                    .collect()
            } else {
                vec![]
            }
        };
        let streams = self.modality.vision() as usize + self.modality.tactile() as usize;
        let per_stage_time = match self.time_pooling {
            TimePooling::Mean => 1,
            TimePooling::PerFrame => self.frames,
        };
        let read = &self.dims[4 - self.head_stages.clamp(1, 4)..];
        let pooled: usize = read.iter().sum::<usize>() * streams * per_stage_time;
        let stage_norms = match self.pool_norm {
            PoolNorm::Token => read
                .iter()
                .flat_map(|&d| (0..streams).map(move |_| d))
                .map(|d| LayerNormConfig::new(d).init(device))
                .collect(),
            PoolNorm::Batch | PoolNorm::None => vec![],
        };
        StrCmfNet {
            vision_embed: self.modality.vision().then(|| {
                PatchEmbed::new(
                    self.frames,
                    self.vision_size,
                    self.vision_patch,
                    self.dims[0],
                    self.change_embedding(),
                    device,
                )
            }),
            tactile_embed: self.modality.tactile().then(|| {
                PatchEmbed::new(
                    self.frames,
                    self.tactile_size,
                    self.tactile_patch,
                    self.dims[0],
                    self.change_embedding(),
                    device,
                )
            }),
            vision_blocks: blocks_v,
            tactile_blocks: blocks_t,
            vision_merges: merges(self.modality.vision()),
            tactile_merges: merges(self.modality.tactile()),
            frms,
            cross,
            stage_norms,
            pooled_norm: (self.pool_norm == PoolNorm::Batch)
                .then(|| BatchNormConfig::new(pooled).init(device)),
            head_hidden: (self.head_hidden > 0).then(|| {
                LinearConfig::new(pooled + self.force_params, self.head_hidden).init(device)
            }),
            head: LinearConfig::new(
                if self.head_hidden > 0 {
                    self.head_hidden
                } else {
                    pooled + self.force_params
                },
                self.classes,
            )
            .init(device),
            dropout: DropoutConfig::new(self.dropout).init(),
            config: self.clone(),
        }
    }

    /// Multiply-accumulate count of one forward pass at batch 1, x2 = FLOPs.
    pub fn flops(&self) -> f64 {
        let t = self.frames as f64;
        let mut flops = 0.0;
        let streams = (self.modality.vision() as usize + self.modality.tactile() as usize) as f64;
        let (gw, gh) = self.grid();
        // Patch embedding: every pixel times 3 -> dims[0].
        let px = (self.vision_size.0 * self.vision_size.1) as f64
            * self.modality.vision() as u8 as f64
            + (self.tactile_size.0 * self.tactile_size.1) as f64
                * self.modality.tactile() as u8 as f64;
        let embeds = match (self.frame_delta, self.delta_magnitude) {
            (false, _) => 1.0,
            (true, false) => 2.0,
            (true, true) => 3.0,
        };
        flops += embeds * 2.0 * t * px * 3.0 * self.dims[0] as f64;
        if self.frame_delta && self.change_stem > 0 {
            let k = self.change_stem as f64;
            let input = if self.delta_magnitude { 6.0 } else { 3.0 };
            flops += 2.0 * t * px * (input * k + k * k + k * self.dims[0] as f64);
        }
        let mut grid = (gw, gh);
        let fusion = self.fusion_blocks();
        let mut block = 0;
        for s in 0..4 {
            let d = self.dims[s] as f64;
            let n = (grid.0 * grid.1) as f64;
            // Attention projections (4 d^2 per token) and scores (2 n d per token), space and time; MLP 2 r d^2.
            let attn = |tokens: f64, len: f64| tokens * (4.0 * d * d + 2.0 * len * d);
            let per_block = 2.0
                * (attn(t * n, n) + attn(t * n, t) + t * n * 2.0 * self.mlp_ratio as f64 * d * d);
            for _ in 0..self.blocks[s] {
                flops += streams * per_block;
                if self.modality == Modality::Both && fusion.contains(&block) {
                    if self.cross_attention {
                        flops += 2.0 * 2.0 * attn(t * n, n) + 2.0 * 2.0 * t * n * 2.0 * d * d;
                    }
                    if self.frm != FrmMode::Off {
                        flops += 2.0 * t * n * 2.0 * d * (d / 4.0).max(4.0);
                    }
                }
                block += 1;
            }
            if s < 3 {
                let next = (merged(grid.0), merged(grid.1));
                flops += streams
                    * 2.0
                    * t
                    * (next.0 * next.1) as f64
                    * 4.0
                    * d
                    * self.dims[s + 1] as f64;
                grid = next;
            }
        }
        flops
    }
}

#[derive(Module, Debug)]
pub struct StrCmfNet {
    pub vision_embed: Option<PatchEmbed>,
    pub tactile_embed: Option<PatchEmbed>,
    pub vision_blocks: Vec<SpaceTimeBlock>,
    pub tactile_blocks: Vec<SpaceTimeBlock>,
    pub vision_merges: Vec<PatchMerge>,
    pub tactile_merges: Vec<PatchMerge>,
    /// One entry per block: the FRM before it, if that block is a fusion layer.
    pub frms: Vec<Option<FeatureRectification>>,
    /// One entry per block: the cross-attention after it.
    pub cross: Vec<Option<CrossModalFusion>>,
    /// Token norms before pooling, per stage read by the head and stream
    /// (vision first), for `PoolNorm::Token`.
    pub stage_norms: Vec<LayerNorm>,
    /// Standardises the pooled features across clips, for `PoolNorm::Batch`.
    pub pooled_norm: Option<BatchNorm>,
    /// Optional hidden layer of the classifier.
    pub head_hidden: Option<Linear>,
    pub head: Linear,
    pub dropout: Dropout,
    #[module(skip)]
    pub config: StrCmfNetConfig,
}

impl Network for StrCmfNet {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// vision, tactile: `[B, T, 3, H, W]`; force: `[B, P]` standardised -> logits `[B, 3]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, false)
    }

    /// Also every space and time map of the space-time blocks, each placed on
    /// its stream's grid and flowing into it, so the rollout covers every
    /// token mixing but the FRM's (a gated sum at the same grid position,
    /// with no weights to read: the rollout takes it as the identity).
    fn forward_explained(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, true)
    }
}

impl StrCmfNet {
    /// One space-time block on `stream`; with `explain`, its two maps in `attention`.
    fn block_forward(
        block: &SpaceTimeBlock,
        stream: (&str, Tensor<5>),
        (name, step): (&str, usize),
        explain: Option<&mut Vec<AttentionMap>>,
    ) -> Tensor<5> {
        let (input, x) = stream;
        let Some(attention) = explain else {
            return block.forward(x);
        };
        let [_, frames, _, rows, cols] = x.dims();
        let (y, space, time) = block.forward_with_weights(x);
        let per_frame = TokenPlace::PerFrame {
            input: input.into(),
            frames,
            rows,
            cols,
            lead: 0,
        };
        let per_cell = TokenPlace::PerCell {
            input: input.into(),
            frames,
            rows,
            cols,
            lead: 0,
        };
        attention.push(
            AttentionMap::new(format!("{name}.{input}.space"), space)
                .placed(per_frame.clone(), per_frame)
                .flowing(step, &[input]),
        );
        attention.push(
            AttentionMap::new(format!("{name}.{input}.time"), time)
                .placed(per_cell.clone(), per_cell)
                .flowing(step + 1, &[input]),
        );
        y
    }

    /// The FRM as two maps of one rollout step: each stream's token takes
    /// the other stream's token at the same grid position with the share
    /// g / (1 + g) of its gate g (eq. 7 adds g times the other stream's
    /// feature to the stream's own), the rest staying on its own token.
    fn frm_maps(
        frm: &FeatureRectification,
        (v, t): (&Tensor<5>, &Tensor<5>),
        name: &str,
        step: usize,
    ) -> Vec<AttentionMap> {
        let [b, frames, _, rows, cols] = v.dims();
        let n = rows * cols;
        let (into_v, into_t) = frm.gates(v, t);
        let eye = Tensor::<2>::eye(n, &v.device()).reshape([1, 1, n, n]);
        // Row i of the same-place map: share g_i / (1 + g_i) on key i.
        let same_place = |g: Tensor<4>| {
            let share = g.clone() / (g + 1.0);
            eye.clone() * share.reshape([b * frames, 1, n, 1])
        };
        let grid = |input: &str| TokenPlace::PerFrame {
            input: input.into(),
            frames,
            rows,
            cols,
            lead: 0,
        };
        vec![
            AttentionMap::new(format!("{name}.tactile_into_vision"), same_place(into_v))
                .placed(grid("vision"), grid("tactile"))
                .mixing_exactly(step, &["vision"]),
            AttentionMap::new(format!("{name}.vision_into_tactile"), same_place(into_t))
                .placed(grid("tactile"), grid("vision"))
                .mixing_exactly(step, &["tactile"]),
        ]
    }

    /// The cross-modal fusion's two maps, one rollout step into both streams
    /// (both directions' contexts are concatenated into each stream), on
    /// streams of `dims` `[B, T, C, H, W]`.
    fn fusion_maps(
        name: &str,
        maps: &FusionWeights,
        dims: [usize; 5],
        step: usize,
    ) -> Vec<AttentionMap> {
        let [_, _, lq, _] = maps.vision_to_tactile.dims();
        let [_, frames, _, rows, cols] = dims;
        debug_assert_eq!(lq, rows * cols);
        let grid = |input: &str| TokenPlace::PerFrame {
            input: input.into(),
            frames,
            rows,
            cols,
            lead: 0,
        };
        let both = ["vision", "tactile"];
        [
            (
                "vision_to_tactile",
                &maps.vision_to_tactile,
                "vision",
                "tactile",
            ),
            (
                "tactile_to_vision",
                &maps.tactile_to_vision,
                "tactile",
                "vision",
            ),
        ]
        .into_iter()
        .map(|(what, weights, queries, keys)| {
            AttentionMap::new(format!("{name}.{what}"), weights.clone())
                .placed(grid(queries), grid(keys))
                .flowing(step, &both)
        })
        .collect()
    }

    fn forward_inner(&self, x: &Inputs, explain: bool) -> Outputs {
        let c = &self.config;
        let (vis, tac) = (x.clip("vision"), x.clip("tactile"));
        // The streams' own layers side by side at inference (nothing
        // recorded, no maps kept); the rectification and the fusion join them.
        let untracked = !explain && [&vis, &tac].into_iter().flatten().all(|c| !c.is_autodiff());
        let (mut v, mut t) = side_by_side(
            untracked,
            || match (&self.vision_embed, vis) {
                (Some(e), Ok(img)) => Some(e.forward(img)),
                _ => None,
            },
            || match (&self.tactile_embed, tac) {
                (Some(e), Ok(img)) => Some(e.forward(img)),
                _ => None,
            },
        );
        let mut pooled: Vec<Tensor<2>> = Vec::new();
        let mut attention = Vec::new();
        let mut readouts = Vec::new();
        let mut block = 0;
        // Rollout steps: a block's space maps, then its time maps, then the fusion.
        let mut step = 0;
        for s in 0..4 {
            for _ in 0..c.blocks[s] {
                if let (Some(frm), Some(vv), Some(tt)) = (&self.frms[block], v.clone(), t.clone()) {
                    if explain {
                        let name = format!("stage{}.block{block}.frm", s + 1);
                        attention.extend(Self::frm_maps(frm, (&vv, &tt), &name, step));
                        step += 1;
                    }
                    let (a, b) = frm.forward(vv, tt);
                    v = Some(a);
                    t = Some(b);
                }
                let name = format!("stage{}.block{block}", s + 1);
                let at = (name.as_str(), step);
                if explain {
                    v = v.map(|vv| {
                        let maps = Some(&mut attention);
                        Self::block_forward(&self.vision_blocks[block], ("vision", vv), at, maps)
                    });
                    t = t.map(|tt| {
                        let maps = Some(&mut attention);
                        Self::block_forward(&self.tactile_blocks[block], ("tactile", tt), at, maps)
                    });
                } else {
                    (v, t) = side_by_side(
                        untracked,
                        || {
                            let blocks = &self.vision_blocks;
                            v.map(|vv| {
                                Self::block_forward(&blocks[block], ("vision", vv), at, None)
                            })
                        },
                        || {
                            let blocks = &self.tactile_blocks;
                            t.map(|tt| {
                                Self::block_forward(&blocks[block], ("tactile", tt), at, None)
                            })
                        },
                    );
                }
                step += 2;
                if let (Some(ca), Some(vv), Some(tt)) = (&self.cross[block], v.clone(), t.clone()) {
                    let fused = ca.forward(vv, tt, explain);
                    if let Some(maps) = &fused.weights {
                        let name = format!("stage{}.block{block}", s + 1);
                        let dims = fused.vision.dims();
                        attention.extend(Self::fusion_maps(&name, maps, dims, step));
                    }
                    step += 1;
                    v = Some(fused.vision);
                    t = Some(fused.tactile);
                }
                block += 1;
            }
            let read = s >= 4 - c.head_stages.clamp(1, 4);
            if read && explain {
                for (input, stream) in [("vision", &v), ("tactile", &t)] {
                    if let Some(x) = stream {
                        let [_, frames, _, rows, cols] = x.dims();
                        readouts.push(Readout {
                            after_step: step.saturating_sub(1),
                            tokens: TokenPlace::PerFrame {
                                input: input.into(),
                                frames,
                                rows,
                                cols,
                                lead: 0,
                            },
                        });
                    }
                }
            }
            for stream in [&v, &t].into_iter().flatten().filter(|_| read) {
                let [b, frames, d, h, w] = stream.dims();
                // [B, T, C, H, W] -> [B, T, HW, C] -> norm over C -> mean over HW, T -> [B, C].
                let tokens = stream
                    .clone()
                    .reshape([b, frames, d, h * w])
                    .swap_dims(2, 3);
                let tokens = match self.stage_norms.get(pooled.len()) {
                    Some(norm) => layer_norm(norm, tokens),
                    None => tokens,
                };
                let per_frame = tokens.mean_dim(2);
                pooled.push(match c.time_pooling {
                    TimePooling::Mean => per_frame.mean_dim(1).reshape([b, d]),
                    TimePooling::PerFrame => per_frame.reshape([b, frames * d]),
                });
            }
            if s < 3 {
                (v, t) = side_by_side(
                    untracked,
                    || v.map(|vv| self.vision_merges[s].forward(vv)),
                    || t.map(|tt| self.tactile_merges[s].forward(tt)),
                );
            }
        }
        let force = x.scalars("force").unwrap_or_else(|_| {
            Tensor::zeros([pooled[0].dims()[0], c.force_params], &pooled[0].device())
        });
        // Dropout on the sensor features only: dropping the force threshold
        // would erase the one input every label is relative to.
        let pooled = Tensor::cat(pooled, 1);
        let pooled = match &self.pooled_norm {
            Some(norm) => batch_norm(norm, pooled),
            None => pooled,
        };
        let visual = self.dropout.forward(pooled);
        let force = force.mul_scalar(c.force_gain);
        let features = Tensor::cat(vec![visual, force], 1);
        Outputs {
            logits: vec![self.head.forward(match &self.head_hidden {
                Some(h) => crate::nn::gelu::gelu(h.forward(features)),
                None => features,
            })],
            aux_losses: vec![],
            attention,
            attention_complete: explain,
            readouts,
            cam: vec![],
            features: vec![],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Values;
    use crate::zoo::{Model, ModelConfig};
    use burn::tensor::Distribution;

    fn inputs(c: &StrCmfNetConfig, b: usize, device: &Device) -> Inputs {
        let clip = |size: (usize, usize)| {
            Values::R5(Tensor::<5>::random(
                [b, c.frames, 3, size.1, size.0],
                Distribution::Uniform(0.0, 1.0),
                device,
            ))
        };
        Inputs::new()
            .with("vision", clip(c.vision_size), None)
            .with("tactile", clip(c.tactile_size), None)
            .with(
                "force",
                Values::R2(Tensor::random(
                    [b, c.force_params],
                    Distribution::Normal(0.0, 1.0),
                    device,
                )),
                None,
            )
    }

    #[test]
    fn every_ablation_gives_logits_of_the_right_shape() {
        let device = Device::flex();
        for frm in [
            FrmMode::Full,
            FrmMode::TimeOnly,
            FrmMode::SpaceOnly,
            FrmMode::Off,
        ] {
            for cross_attention in [true, false] {
                for fusion_layers in [2, 4, 6] {
                    for modality in [Modality::Both, Modality::Vision, Modality::Tactile] {
                        let c = StrCmfNetConfig {
                            frm,
                            cross_attention,
                            fusion_layers,
                            modality,
                            blocks: [2, 2, 2, 2],
                            ..StrCmfNetConfig::micro()
                        };
                        let m = c.init(&device);
                        let x = inputs(&c, 2, &device);
                        crate::io::check_against(&ModelSpec::task(&c), &x).unwrap();
                        let out = m.forward(&x);
                        assert_eq!(
                            out.logits[0].dims(),
                            [2, 3],
                            "{frm:?} {cross_attention} {fusion_layers} {modality:?}"
                        );
                        let fusions = if modality == Modality::Both && cross_attention {
                            c.fusion_blocks().len()
                        } else {
                            0
                        };
                        assert_eq!(m.cross.iter().filter(|f| f.is_some()).count(), fusions);
                        // The plain pass computes no weights (the fused attention).
                        assert!(out.attention.is_empty());
                        let frms = m.frms.iter().filter(|f| f.is_some()).count();
                        assert_eq!(
                            frms,
                            if modality == Modality::Both && frm != FrmMode::Off {
                                fusion_layers
                            } else {
                                0
                            }
                        );
                    }
                }
            }
        }
    }

    /// `force_gain` is the force input scaled: a model with gain 3 gives,
    /// weight for weight, the logits of the same model at gain 1 fed three
    /// times the force, and not those of the unscaled force.
    #[test]
    fn the_force_gain_scales_the_force_the_head_reads() {
        let device = Device::flex();
        device.seed(0);
        let c = StrCmfNetConfig {
            force_gain: 3.0,
            ..StrCmfNetConfig::micro()
        };
        let gained = c.init(&device);
        let mut plain = gained.clone();
        plain.config.force_gain = 1.0;
        let x = inputs(&c, 2, &device);
        let Some(Values::R2(force)) = x.get("force").map(|i| i.values.clone()) else {
            panic!("the test inputs hold a force matrix")
        };
        let tripled = x
            .clone()
            .with("force", Values::R2(force.mul_scalar(3.0)), None);
        let gap = |a: &Outputs, b: &Outputs| {
            (a.logits[0].clone() - b.logits[0].clone())
                .abs()
                .max()
                .into_scalar::<f32>()
        };
        let with_gain = gained.forward(&x);
        assert!(gap(&with_gain, &plain.forward(&tripled)) < 1e-5);
        assert!(gap(&with_gain, &plain.forward(&x)) > 1e-4);
        let bad = StrCmfNetConfig {
            force_gain: 0.0,
            ..StrCmfNetConfig::micro()
        };
        assert!(bad.validate().unwrap_err().contains("force_gain"));
    }

    /// The explained pass computes the same logits (explicit attention in
    /// place of the fused kernel) and returns every block's space and time
    /// maps and the fusion maps, each placed on its stream's grid of its
    /// stage, with the steps in the order the network applies them.
    #[test]
    fn the_explained_forward_gives_the_same_logits_and_every_map_placed() {
        let device = Device::flex();
        for modality in [Modality::Both, Modality::Tactile] {
            let c = StrCmfNetConfig {
                modality,
                ..StrCmfNetConfig::micro()
            };
            let m = c.init(&device);
            let x = inputs(&c, 1, &device);
            let plain = m.forward(&x);
            let explained = m.forward_explained(&x);
            let diff = (plain.logits[0].clone() - explained.logits[0].clone())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(diff < 1e-4, "{modality:?}: {diff}");
            assert!(explained.attention_complete && !plain.attention_complete);
            let streams = if modality == Modality::Both { 2 } else { 1 };
            let blocks: usize = c.blocks.iter().sum();
            // The fusion's two maps, and the FRM's two, at each fusion block.
            let fusion = if modality == Modality::Both {
                4 * c.fusion_blocks().len()
            } else {
                0
            };
            assert_eq!(explained.attention.len(), 2 * streams * blocks + fusion);
            // A readout per stream and read stage, in step order.
            assert_eq!(
                explained.readouts.len(),
                streams * c.head_stages.clamp(1, 4)
            );
            let steps: Vec<usize> = explained.readouts.iter().map(|r| r.after_step).collect();
            assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{steps:?}");
            let last = explained
                .attention
                .iter()
                .filter_map(|m| m.flow.as_ref())
                .map(|f| f.step)
                .max();
            assert_eq!(steps.last().copied(), last);
            // Steps grow along each stream (the streams' blocks run side by side).
            let mut last_step = std::collections::BTreeMap::new();
            let (mut rows, mut cols) = (c.grid().1, c.grid().0);
            for map in &explained.attention {
                let flow = map.flow.as_ref().expect("every map flows");
                for into in &flow.into {
                    let last = last_step.entry(into.clone()).or_insert(0);
                    assert!(flow.step >= *last, "{}", map.name);
                    *last = flow.step;
                }
                let (r, k) = (map.queries.as_ref().unwrap(), map.keys.as_ref().unwrap());
                let (gr, gc) = r.grid().unwrap();
                assert_eq!(k.grid(), Some((gr, gc)));
                // Grids only shrink, by patch merging.
                assert!(
                    gr == rows || gr == rows.div_ceil(2),
                    "{}: {gr} after {rows}",
                    map.name
                );
                (rows, cols) = (gr, if gr == rows { cols } else { cols.div_ceil(2) });
                assert_eq!(gc, cols, "{}", map.name);
                let [n, _, lq, lk] = map.weights.dims();
                match r {
                    TokenPlace::PerFrame { frames, .. } => {
                        assert_eq!((n, lq, lk), (*frames, gr * gc, gr * gc))
                    }
                    TokenPlace::PerCell { frames, .. } => {
                        assert_eq!((n, lq, lk), (gr * gc, *frames, *frames))
                    }
                    other => panic!("{other:?}"),
                }
            }
        }
    }

    #[test]
    fn fusion_layers_spread_evenly_and_presets_are_valid() {
        let c = StrCmfNetConfig::paper();
        assert_eq!(c.fusion_blocks(), vec![0, 2, 4, 6], "one per stage");
        assert_eq!(
            StrCmfNetConfig {
                fusion_layers: 2,
                ..c.clone()
            }
            .fusion_blocks(),
            vec![0, 4]
        );
        assert_eq!(
            StrCmfNetConfig {
                fusion_layers: 6,
                ..c.clone()
            }
            .fusion_blocks(),
            vec![0, 1, 3, 4, 5, 7]
        );
        for p in [
            StrCmfNetConfig::paper(),
            StrCmfNetConfig::small(),
            StrCmfNetConfig::micro(),
        ] {
            p.validate().unwrap();
        }
        assert_eq!(c.grid(), (10, 10));
        assert_eq!(StrCmfNetConfig::small().grid(), (5, 5));
        // The paper preset costs several times the small one.
        assert!(c.flops() > 5.0 * StrCmfNetConfig::small().flops());
    }

    /// Table 2's 6-layer variant is real where there are 6 blocks and refused
    /// where there are not (never silently clamped).
    #[test]
    fn more_fusion_layers_than_blocks_are_refused() {
        let small = StrCmfNetConfig {
            fusion_layers: 6,
            ..StrCmfNetConfig::small()
        };
        let e = small.validate().unwrap_err();
        assert!(
            e.contains("fusion_layers = 6") && e.contains("has 4"),
            "{e}"
        );
        let deeper = StrCmfNetConfig {
            blocks: [2, 2, 1, 1],
            ..small
        };
        deeper.validate().unwrap();
        assert_eq!(deeper.fusion_blocks().len(), 6);
        let m = deeper.init(&Device::flex());
        assert_eq!(m.frms.iter().filter(|f| f.is_some()).count(), 6);
        assert_eq!(m.cross.iter().filter(|c| c.is_some()).count(), 6);
    }

    /// The paper's head reads X_final (the last stage of both streams,
    /// averaged) beside the threshold; the recipe's reads every stage per frame.
    #[test]
    fn head_width_follows_the_stages_it_reads() {
        let device = Device::flex();
        let paper = StrCmfNetConfig::micro();
        let as_written = StrCmfNetConfig {
            frame_delta: false,
            delta_magnitude: false,
            time_pooling: TimePooling::Mean,
            head_stages: 1,
            ..paper.clone()
        };
        let [width, _] = as_written.init(&device).head.weight.dims();
        assert_eq!(width, 2 * 24 + 1);
        let [width, _] = paper.init(&device).head.weight.dims();
        assert_eq!(width, 2 * (16 + 16 + 24 + 24) * 4 + 1);
        assert!(!StrCmfNetConfig::paper().frame_delta);
        assert_eq!(StrCmfNetConfig::paper().head_stages, 1);
        for pool_norm in [PoolNorm::Token, PoolNorm::Batch, PoolNorm::None] {
            let c = StrCmfNetConfig {
                pool_norm,
                ..as_written.clone()
            };
            let out = c.init(&device).forward(&inputs(&c, 3, &device));
            assert_eq!(out.logits[0].dims(), [3, 3], "{pool_norm:?}");
        }
    }

    #[test]
    fn clips_of_another_length_are_rejected() {
        let device = Device::flex();
        let c = StrCmfNetConfig::micro();
        let m = ModelConfig::StrCmfnet(c.clone()).init(&device).unwrap();
        assert!(matches!(m, Model::StrCmfnet(_)));
        let other = StrCmfNetConfig {
            frames: c.frames + 2,
            ..c.clone()
        };
        let e = m
            .check_inputs(&inputs(&other, 1, &device))
            .unwrap_err()
            .to_string();
        assert!(e.contains("input: expected [B, 4, 3, 30, 40]"), "{e}");
    }
}
