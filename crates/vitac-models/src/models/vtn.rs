//! VTN ("Adaptive visual-tactile fusion recognition for robotic operation of
//! multi-material system", Ding et al., Front. Neurorobot. 2023): the
//! object and its hardness (soft / medium / hard) from a camera image and a
//! three-finger hand's force sensors, staying accurate when the camera is
//! occluded or the tactile data is noisy.
//!
//! The network, as the paper's section 3 reads:
//! 1. the tactile image: the last 50 samples of the 10 force sensors as a
//!    50 x 10 image (time down, sensors across), each sensor column median
//!    filtered with a window set by its sample entropy (`vitac_data::prep::entropy`);
//! 2. a visual branch of 3 convolutions and 3 poolings, a tactile branch of
//!    2 and 2; each branch's output L2-normalised, then concatenated (eq. 15);
//! 3. three fully connected layers, then two heads: object class and hardness;
//! 4. quality judgers, one per modality: a CNN of its branch's shape and a
//!    classifier of good / medium / poor; lambda in [0, 1] is the expected
//!    score (good 1, medium 0.5, poor 0), detached from the gradient;
//! 5. adaptive dropout on the fusion layer's inputs (eq. 16-17), each
//!    modality's features by its own lambda.
//!
//! Choices the paper leaves open or states inconsistently, and why:
//! - Dropout probability of feature i of modality m: p_i = (1 - lambda_m)
//!   exp(-Z_i), Z_i = s_i / max_j s_j with s_i = sum_k |W_ki| the feature's
//!   outgoing connection strength in the fusion layer (so 0 < Z_i <= 1: the
//!   strongest feature of a modality is dropped least). As printed, Z sums to
//!   1 (so p is about 1 - lambda in training) while Algorithm 1 sets Z_i = 1
//!   at test; one definition for both keeps training and test consistent.
//! - No 1 / (1 - p) rescaling: it would restore each feature's expectation
//!   and undo the point, that low-quality input contributes less. Training
//!   draws Bernoulli keep masks; inference multiplies by the keep
//!   probability 1 - p (the expectation).
//! - Judgers and recognition branches are separate networks of one shape.
//!   The paper trains the judgers first and initialises the recognition
//!   branches from their CNN weights: here a training stage freezes a part
//!   (`judgers`, `recognition`) and can copy one part's weights into
//!   another when it starts (`vitac train --stage ...,copy=...`), so the
//!   weights are copied, not shared, and the frozen judgers keep scoring
//!   quality while the copies learn to recognise.
//! - Quality labels: for vision the dataset's (`quality` of each episode:
//!   the camera's occlusion level); for touch, as the paper, read from the
//!   data: the mean sample entropy of the raw tactile image's columns,
//!   graded good / medium / poor (`vitac_data::prep::EntropyGrade`), so a
//!   real recording needs no noise annotation. `tactile_quality = "dataset"`
//!   uses the dataset's label instead (the simulator's injected noise
//!   level; the GelSight preset, whose images have no entropy grade). The
//!   tactile judger reads the same (filtered, when `filter` is on) image as
//!   the recognition branch, as the paper's pipeline filters before both.
//! - Both heads' cross-entropies and both judgers' are summed in one loss;
//!   the stages decide which parts they move.

use crate::nn::conv::conv2d;
use crate::nn::max_pool::max_pool2d;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::lstm::{Lstm, LstmConfig};
use burn::nn::pool::{AdaptiveAvgPool2d, AdaptiveAvgPool2dConfig, MaxPool2d, MaxPool2dConfig};
use burn::nn::{Initializer, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Distribution, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::episode::Phase;
use vitac_data::prep::{AdaptiveMedian, EntropyGrade, Window};
use vitac_data::task::{
    HeadSpec, InputKind, InputSpec, LabelSource, Moment, Sampling, StreamSel, TaskSpec,
};
use vitac_data::StreamKind;

use crate::io::{InputError, Inputs, Outputs, PlacedMaps, TokenPlace};
use crate::models::str_cmfnet::Modality;
use crate::zoo::{frozen_if, DataFacts, ModelSpec, Network, TrainDefaults};

/// VTN configuration; Table 4's ablations and the single-modality rows are fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VtnConfig {
    /// Camera images resized to (width, height).
    pub vision_size: (usize, usize),
    #[serde(default)]
    pub tactile_source: TactileSource,
    /// When the camera (and GelSight) image is taken: the start of the hold
    /// (`material`), or the end of the lift where the hold may be a shake (`bottle`).
    #[serde(default = "hold_start")]
    pub image_moment: Moment,
    /// Samples per tactile image (the paper: 50, one per 20 ms).
    pub tactile_rows: usize,
    /// Entropy-driven median filtering of the tactile image (Table 4).
    pub filter: bool,
    /// Quality-driven adaptive dropout on the fusion layer (Table 4).
    pub adaptive_dropout: bool,
    /// Where the tactile judger's good / medium / poor labels come from.
    #[serde(default)]
    pub tactile_quality: TactileQuality,
    /// How the entropy grade reads the raw tactile image: its tolerance (in
    /// the sensors' units) and bounds. A real sensor's differ from the
    /// simulator's: set `tactile_grade.entropy.r_absolute` near the noise a
    /// clean recording shows, and the bounds from the distribution.
    #[serde(default)]
    pub tactile_grade: EntropyGrade,
    pub modality: Modality,
    /// Channels of the visual branch's three convolutions.
    pub vision_channels: Vec<usize>,
    /// Channels of the tactile branch's two convolutions.
    pub tactile_channels: Vec<usize>,
    /// Widths of the three fully connected layers (the first is the fusion layer).
    pub fc: Vec<usize>,
    /// 0: the tactile CNN; otherwise an LSTM of this width over the tactile
    /// rows instead (the paper's Fig. 8-10 baseline, `lstm` preset: tactile
    /// only, on the unfiltered series), its last state the tactile feature.
    #[serde(default)]
    pub lstm_hidden: usize,
    /// Object classes, set from the data.
    #[serde(default)]
    pub object_classes: usize,
    /// Force sensors (tactile image columns), set from the data.
    #[serde(default)]
    pub sensors: usize,
    pub lr: f64,
    pub batch_size: usize,
}

/// Where the tactile branch reads from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TactileSource {
    /// The force sensors' series as a tactile image (the paper's, `material`).
    #[default]
    ForceArray,
    /// The GelSight image at the hold, resized to `vision_size` (`bottle`,
    /// whose gripper carries a GelSight); filtering does not apply.
    Gelsight,
}

/// The tactile judger's labels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TactileQuality {
    /// Read from the force sensors' series, as the paper: the mean sample
    /// entropy of the raw (unfiltered) tactile image's columns, graded.
    #[default]
    Entropy,
    /// The dataset's `tactile` quality label (the simulator's injected noise level).
    Dataset,
}

fn hold_start() -> Moment {
    Moment {
        phase: Phase::Hold,
        end: false,
    }
}

/// Each branch's map is averaged to this grid (rows, columns) before flattening.
const VISION_GRID: [usize; 2] = [3, 4];
const TACTILE_GRID: [usize; 2] = [4, 2];

impl VtnConfig {
    /// The paper's network at sizes for this machine: 64 x 48 camera images,
    /// the 50 x 10 tactile image, convolutions of 16-32-64 and 16-32
    /// channels, FC 256-128-64; the paper's recipe: SGD at lr 0.01, momentum
    /// 0.9, batch 8.
    pub fn paper() -> Self {
        VtnConfig {
            vision_size: (64, 48),
            tactile_source: TactileSource::ForceArray,
            image_moment: hold_start(),
            tactile_rows: 50,
            filter: true,
            adaptive_dropout: true,
            tactile_quality: TactileQuality::Entropy,
            tactile_grade: EntropyGrade::default(),
            modality: Modality::Both,
            vision_channels: vec![16, 32, 64],
            tactile_channels: vec![16, 32],
            fc: vec![256, 128, 64],
            lstm_hidden: 0,
            object_classes: 0,
            sensors: 10,
            lr: 1e-2,
            batch_size: 8,
        }
    }

    /// The paper's network on a GelSight gripper (the `bottle` set): the
    /// GelSight image at the hold in place of the force sensors.
    pub fn gelsight() -> Self {
        VtnConfig {
            tactile_source: TactileSource::Gelsight,
            image_moment: Moment {
                phase: Phase::Lift,
                end: true,
            },
            filter: false,
            tactile_quality: TactileQuality::Dataset,
            ..Self::paper()
        }
    }

    /// The LSTM-on-raw-series tactile baseline (the paper's Fig. 8-10): the
    /// unfiltered 50 x 10 series through an LSTM of 64 units, no camera.
    pub fn lstm() -> Self {
        VtnConfig {
            modality: Modality::Tactile,
            filter: false,
            adaptive_dropout: false,
            lstm_hidden: 64,
            ..Self::paper()
        }
    }

    /// For tests: 32 x 24 images, narrow layers.
    pub fn micro() -> Self {
        VtnConfig {
            vision_size: (32, 24),
            tactile_rows: 20,
            vision_channels: vec![4, 4, 8],
            tactile_channels: vec![4, 8],
            fc: vec![16, 16, 8],
            ..Self::paper()
        }
    }

    fn vision_features(&self) -> usize {
        self.vision_channels.last().copied().unwrap_or(0) * VISION_GRID[0] * VISION_GRID[1]
    }

    fn tactile_features(&self) -> usize {
        match self.lstm_hidden {
            0 => self.tactile_cnn_features(),
            h => h,
        }
    }

    fn tactile_cnn_features(&self) -> usize {
        self.tactile_channels.last().copied().unwrap_or(0) * TACTILE_GRID[0] * TACTILE_GRID[1]
    }
}

impl ModelSpec for VtnConfig {
    type Network = Vtn;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("paper", Self::paper()),
            ("gelsight", Self::gelsight()),
            ("lstm", Self::lstm()),
            ("micro", Self::micro()),
        ]
    }

    fn validate(&self) -> Result<(), String> {
        if self.vision_channels.len() != 3 || self.tactile_channels.len() != 2 {
            return Err(format!(
                "the visual branch has 3 convolutions and the tactile one 2 (section 3), found {} and {}",
                self.vision_channels.len(),
                self.tactile_channels.len()
            ));
        }
        if self.fc.len() != 3 {
            return Err(format!(
                "VTN has 3 fully connected layers, found {}",
                self.fc.len()
            ));
        }
        let widths = self
            .vision_channels
            .iter()
            .chain(&self.tactile_channels)
            .chain(&self.fc);
        if widths.clone().any(|&w| w == 0) {
            return Err("every width must be positive".into());
        }
        if self.tactile_source == TactileSource::Gelsight && self.lstm_hidden > 0 {
            return Err(
                "the LSTM baseline reads the force sensors' series, not GelSight images".into(),
            );
        }
        // Two 2 x 2 poolings need at least 4 rows and columns of tactile
        // image; sample entropy needs m + 3 = 5 samples a column.
        if self.tactile_source == TactileSource::ForceArray
            && (self.tactile_rows < 5 || self.sensors < 4)
        {
            return Err(format!(
                "the tactile image needs at least 5 rows and 4 sensors, found {} x {}",
                self.tactile_rows, self.sensors
            ));
        }
        self.tactile_grade.validate()?;
        if self.vision_size.0 < 8 || self.vision_size.1 < 8 {
            return Err(format!(
                "vision_size {:?} must be at least 8 x 8",
                self.vision_size
            ));
        }
        Ok(())
    }

    fn task(&self) -> TaskSpec {
        let mut inputs = Vec::new();
        let at_hold = |kind| InputKind::Moments {
            streams: StreamSel::kind(kind),
            moments: vec![self.image_moment],
            size: self.vision_size,
        };
        if self.modality.vision() {
            inputs.push(InputSpec::new("vision", at_hold(StreamKind::Rgb)));
        }
        if self.modality.tactile() {
            inputs.push(InputSpec::new(
                "tactile",
                match self.tactile_source {
                    TactileSource::ForceArray => InputKind::SeriesImage {
                        streams: StreamSel::kind(StreamKind::ForceArray),
                        rows: self.tactile_rows,
                        normalise: true,
                        filter: self.filter.then(AdaptiveMedian::default),
                    },
                    TactileSource::Gelsight => at_hold(StreamKind::TactileImage),
                },
            ));
        }
        let mut heads = vec![
            HeadSpec::new("object", LabelSource::ObjectClass),
            HeadSpec::new("hardness", LabelSource::Hardness),
        ];
        if self.adaptive_dropout && self.modality == Modality::Both {
            heads.push(HeadSpec::new(
                "vision_quality",
                LabelSource::Quality("vision".into()),
            ));
            let from_entropy = self.tactile_quality == TactileQuality::Entropy
                && self.tactile_source == TactileSource::ForceArray;
            let tactile = match from_entropy {
                true => LabelSource::EntropyQuality {
                    streams: StreamSel::kind(StreamKind::ForceArray),
                    rows: self.tactile_rows,
                    grade: self.tactile_grade,
                },
                false => LabelSource::Quality("tactile".into()),
            };
            heads.push(HeadSpec::new("tactile_quality", tactile));
        }
        TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::All,
            },
            inputs,
            heads,
        }
    }

    fn init(&self, device: &Device) -> Vtn {
        Vtn::new(self, device)
    }

    fn flops(&self) -> f64 {
        let conv = |cin: usize, cout: usize, px: usize| 2.0 * 9.0 * (cin * cout * px) as f64;
        let (w, h) = self.vision_size;
        let mut f = 0.0;
        let mut branch = |channels: &[usize], mut px: usize, mut cin: usize| {
            for &c in channels {
                f += conv(cin, c, px);
                px /= 4;
                cin = c;
            }
        };
        let judged = self.adaptive_dropout && self.modality == Modality::Both;
        let copies = if judged { 2 } else { 1 };
        let sensors = self.sensors.max(1);
        for k in 0..copies {
            if self.modality.vision() {
                branch(&self.vision_channels, w * h, 3);
            }
            // The recognition branch may be an LSTM; a judger is always a CNN.
            if self.modality.tactile() && (self.lstm_hidden == 0 || k == 1) {
                match self.tactile_source {
                    TactileSource::ForceArray => {
                        branch(&self.tactile_channels, self.tactile_rows * sensors, 1)
                    }
                    TactileSource::Gelsight => branch(&self.tactile_channels, w * h, 3),
                }
            }
        }
        let (hid, rows) = (self.lstm_hidden as f64, self.tactile_rows as f64);
        if self.modality.tactile() && self.lstm_hidden > 0 {
            f += 2.0 * 4.0 * hid * (sensors as f64 + hid) * rows;
        }
        let mut cin = self.vision_features() + self.tactile_features();
        for &c in &self.fc {
            f += 2.0 * (cin * c) as f64;
            cin = c;
        }
        f
    }

    fn fit_to_data(&mut self, facts: &DataFacts) {
        if let Some(&n) = facts.head_classes.first() {
            self.object_classes = n;
        }
        if let Some(&c) = facts.shapes.get("tactile").and_then(|s| s.last()) {
            self.sensors = c;
        }
    }

    /// The paper's: SGD with momentum 0.9, no weight decay.
    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults {
            weight_decay: Some(0.0),
            sgd_momentum: Some(0.9),
            ..TrainDefaults::recipe(self.lr, self.batch_size)
        }
    }

    fn parts() -> &'static [&'static str] {
        &["judgers", "recognition"]
    }
}

/// Xavier initialisation (the paper's) for a linear layer.
fn linear(i: usize, o: usize, device: &Device) -> Linear {
    LinearConfig::new(i, o)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device)
}

/// Convolutions (3 x 3, ReLU, 2 x 2 max pool each), then an average to a
/// fixed grid, flattened: `[B, C, H, W]` -> `[B, c_last * grid]`.
#[derive(Module, Debug)]
pub struct ConvBranch {
    pub convs: Vec<Conv2d>,
    pub pool: MaxPool2d,
    pub grid: AdaptiveAvgPool2d,
}

impl ConvBranch {
    fn new(cin: usize, channels: &[usize], grid: [usize; 2], device: &Device) -> Self {
        let mut convs = Vec::new();
        let mut i = cin;
        for &c in channels {
            convs.push(
                Conv2dConfig::new([i, c], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_initializer(Initializer::XavierUniform { gain: 1.0 })
                    .init(device),
            );
            i = c;
        }
        ConvBranch {
            convs,
            pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(),
            grid: AdaptiveAvgPool2dConfig::new(grid).init(),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        self.pooled(self.maps(x))
    }

    /// The last convolution's maps (after its pool), `[B, c, H', W']`.
    fn maps(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for conv in &self.convs {
            x = max_pool2d(&self.pool, relu(conv2d(conv, x))); // [B, c, H / 2, W / 2]
        }
        x
    }

    /// [`maps`](Self::maps) -> the grid average, flattened `[B, c g0 g1]`.
    fn pooled(&self, maps: Tensor<4>) -> Tensor<2> {
        let x = self.grid.forward(maps); // [B, c, g0, g1]
        let [b, c, g0, g1] = x.dims();
        x.reshape([b, c * g0 * g1])
    }

    /// The branch on `x`; with `cam`, its last maps recorded as a Grad-CAM
    /// leaf placed on frame 0 of `input`.
    fn forward_recording(
        &self,
        x: Tensor<4>,
        input: &str,
        cam: Option<&mut Vec<PlacedMaps>>,
    ) -> Tensor<2> {
        let maps = self.maps(x);
        let Some(cams) = cam else {
            return self.pooled(maps);
        };
        let maps = maps.require_grad();
        let [_, _, rows, cols] = maps.dims();
        cams.push(PlacedMaps {
            name: format!("{input}_branch"),
            maps: maps.clone(),
            place: TokenPlace::Frame {
                input: input.into(),
                frame: 0,
                rows,
                cols,
            },
        });
        self.pooled(maps)
    }
}

/// A quality judger: a branch-shaped CNN and a good / medium / poor classifier.
#[derive(Module, Debug)]
pub struct Judger {
    pub cnn: ConvBranch,
    pub classifier: Linear,
}

impl Judger {
    /// Quality logits `[B, 3]` and lambda `[B]` = P(good) + 0.5 P(medium), detached.
    fn forward(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<1>) {
        let logits = self.classifier.forward(self.cnn.forward(x));
        let [b, _] = logits.dims();
        let p = softmax(logits.clone().detach(), 1);
        let scores = Tensor::<1>::from_floats([1.0, 0.5, 0.0], &logits.device()).reshape([1, 3]);
        let lambda = (p * scores).sum_dim(1).reshape([b]);
        (logits, lambda)
    }
}

/// `x` `[B, F]` scaled to unit L2 norm per row (eq. 15).
fn l2_normalise(x: Tensor<2>) -> Tensor<2> {
    let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().add_scalar(1e-8);
    x / norm
}

/// Keep probabilities 1 - p of adaptive dropout (eq. 16-17 as chosen in the
/// module doc): lambda `[B]` of a modality and the fusion-layer weights of
/// its features `[F, out]` -> `[B, F]`.
pub fn keep_probability(lambda: Tensor<1>, weights: Tensor<2>) -> Tensor<2> {
    let [f, _] = weights.dims();
    let [b] = lambda.dims();
    let strength = weights.detach().abs().sum_dim(1).reshape([1, f]); // s_i
    let max = strength.clone().max_dim(1).add_scalar(1e-12); // [1, 1]
    let z = strength / max; // 0 < Z_i <= 1
    let p = lambda.detach().neg().add_scalar(1.0).reshape([b, 1]) * z.neg().exp(); // [B, F]
    p.neg().add_scalar(1.0)
}

#[derive(Module, Debug)]
pub struct Vtn {
    pub vision_branch: Option<ConvBranch>,
    pub tactile_branch: Option<ConvBranch>,
    /// The LSTM baseline's tactile encoder (`lstm_hidden` > 0).
    pub tactile_lstm: Option<Lstm>,
    pub vision_judger: Option<Judger>,
    pub tactile_judger: Option<Judger>,
    /// The fusion layer and the two after it.
    pub fc: Vec<Linear>,
    pub object_head: Linear,
    pub hardness_head: Linear,
    #[module(skip)]
    pub config: VtnConfig,
}

impl Vtn {
    fn new(c: &VtnConfig, device: &Device) -> Self {
        let judged = c.adaptive_dropout && c.modality == Modality::Both;
        let vision = |grid| ConvBranch::new(3, &c.vision_channels, grid, device);
        let tactile_channels = match c.tactile_source {
            TactileSource::ForceArray => 1,
            TactileSource::Gelsight => 3,
        };
        let tactile = |grid| ConvBranch::new(tactile_channels, &c.tactile_channels, grid, device);
        let judger = |cnn: ConvBranch, features: usize| Judger {
            cnn,
            classifier: linear(features, 3, device),
        };
        let mut cin = 0;
        if c.modality.vision() {
            cin += c.vision_features();
        }
        if c.modality.tactile() {
            cin += c.tactile_features();
        }
        let mut fc = Vec::new();
        for &w in &c.fc {
            fc.push(linear(cin, w, device));
            cin = w;
        }
        Vtn {
            vision_branch: c.modality.vision().then(|| vision(VISION_GRID)),
            tactile_branch: (c.modality.tactile() && c.lstm_hidden == 0)
                .then(|| tactile(TACTILE_GRID)),
            tactile_lstm: (c.modality.tactile() && c.lstm_hidden > 0)
                .then(|| LstmConfig::new(c.sensors.max(1), c.lstm_hidden, true).init(device)),
            vision_judger: judged.then(|| judger(vision(VISION_GRID), c.vision_features())),
            tactile_judger: judged.then(|| judger(tactile(TACTILE_GRID), c.tactile_cnn_features())),
            fc,
            object_head: linear(cin, c.object_classes.max(1), device),
            hardness_head: linear(cin, 3, device),
            config: c.clone(),
        }
    }

    /// Each present modality's normalised features `[B, F_m]`, and each
    /// judger's (logits, lambda).
    fn features(
        &self,
        x: &Inputs,
        mut cam: Option<&mut Vec<PlacedMaps>>,
    ) -> Result<Features, InputError> {
        let mut f = Features::default();
        if let Some(branch) = &self.vision_branch {
            let img = x.clip("vision")?;
            let [b, _, ch, h, w] = img.dims();
            let img = img.reshape([b, ch, h, w]);
            let features = branch.forward_recording(img.clone(), "vision", cam.as_deref_mut());
            f.vision = Some(l2_normalise(features));
            f.vision_judged = self.vision_judger.as_ref().map(|j| j.forward(img));
        }
        if self.config.modality.tactile() {
            let img = match self.config.tactile_source {
                TactileSource::ForceArray => x.image("tactile")?, // [B, 1, rows, sensors]
                TactileSource::Gelsight => {
                    let clip = x.clip("tactile")?; // [B, 1, 3, H, W]
                    let [b, _, ch, h, w] = clip.dims();
                    clip.reshape([b, ch, h, w])
                }
            };
            let features = match (&self.tactile_branch, &self.tactile_lstm) {
                (Some(branch), _) => branch.forward_recording(img.clone(), "tactile", cam),
                (None, Some(lstm)) => {
                    let [b, _, rows, sensors] = img.dims();
                    let (_, state) = lstm.forward(img.clone().reshape([b, rows, sensors]), None);
                    state.hidden // [B, hidden]
                }
                (None, None) => return Err(InputError::Missing("tactile".into())),
            };
            f.tactile = Some(l2_normalise(features));
            f.tactile_judged = self.tactile_judger.as_ref().map(|j| j.forward(img));
        }
        Ok(f)
    }

    /// The fusion layer's input with adaptive dropout: `[B, F_v + F_t]`.
    /// `lambdas` override the judgers' (for tests and what-if analyses).
    pub fn fusion_input(
        &self,
        vision: Option<(Tensor<2>, Option<Tensor<1>>)>,
        tactile: Option<(Tensor<2>, Option<Tensor<1>>)>,
    ) -> Tensor<2> {
        let training = vision
            .as_ref()
            .or(tactile.as_ref())
            .is_some_and(|(f, _)| f.device().is_autodiff());
        self.fusion_input_sampled(vision, tactile, training)
    }

    /// [`fusion_input`](Self::fusion_input), drawing the keep mask only when
    /// `sampled` (training); otherwise features are scaled by their keep
    /// probabilities, as at inference.
    fn fusion_input_sampled(
        &self,
        vision: Option<(Tensor<2>, Option<Tensor<1>>)>,
        tactile: Option<(Tensor<2>, Option<Tensor<1>>)>,
        sampled: bool,
    ) -> Tensor<2> {
        let w = self.fc[0].weight.val(); // [F_v + F_t, out]
        let mut parts = Vec::new();
        let mut offset = 0;
        for (feat, lambda) in [vision, tactile].into_iter().flatten() {
            let [b, n] = feat.dims();
            let dropped = match lambda {
                Some(lambda) if self.config.adaptive_dropout => {
                    let keep = keep_probability(lambda, w.clone().narrow(0, offset, n));
                    if sampled {
                        // Training: a Bernoulli keep mask, no rescaling.
                        let u = Tensor::<2>::random(
                            [b, n],
                            Distribution::Uniform(0.0, 1.0),
                            &feat.device(),
                        );
                        feat * u.lower(keep).float()
                    } else {
                        feat * keep
                    }
                }
                _ => feat,
            };
            parts.push(dropped);
            offset += n;
        }
        Tensor::cat(parts, 1)
    }
}

#[derive(Default)]
struct Features {
    vision: Option<Tensor<2>>,
    tactile: Option<Tensor<2>>,
    vision_judged: Option<(Tensor<2>, Tensor<1>)>,
    tactile_judged: Option<(Tensor<2>, Tensor<1>)>,
}

impl Network for Vtn {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// The force-sensor image has the rows and sensors the model was built
    /// for (its LSTM or flattened branch is sized by them).
    fn check(&self, x: &Inputs) -> Result<(), InputError> {
        let c = &self.config;
        if !c.modality.tactile() || c.tactile_source != TactileSource::ForceArray {
            return Ok(());
        }
        let dims = x.image("tactile")?.dims();
        if dims[2] != c.tactile_rows || dims[3] != c.sensors {
            return Err(InputError::Shape {
                input: "tactile".into(),
                expected: format!(
                    "{} samples of {} sensors (as the model was built for)",
                    c.tactile_rows, c.sensors
                ),
                found: format!("{dims:?}"),
            });
        }
        Ok(())
    }

    fn with_frozen(self, frozen: &[&str]) -> Self {
        let judgers = frozen.contains(&"judgers");
        let recognition = frozen.contains(&"recognition");
        Vtn {
            vision_branch: self.vision_branch.map(|m| frozen_if(m, recognition)),
            tactile_branch: self.tactile_branch.map(|m| frozen_if(m, recognition)),
            tactile_lstm: self.tactile_lstm.map(|m| frozen_if(m, recognition)),
            vision_judger: self.vision_judger.map(|m| frozen_if(m, judgers)),
            tactile_judger: self.tactile_judger.map(|m| frozen_if(m, judgers)),
            fc: self
                .fc
                .into_iter()
                .map(|m| frozen_if(m, recognition))
                .collect(),
            object_head: frozen_if(self.object_head, recognition),
            hardness_head: frozen_if(self.hardness_head, recognition),
            config: self.config,
        }
    }

    /// vision `[B, 1, 3, H, W]`, tactile `[B, 1, rows, sensors]` -> logits
    /// of object `[B, classes]`, hardness `[B, 3]`, and with the judgers
    /// vision and tactile quality `[B, 3]` each.
    fn forward(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, false)
    }

    /// Each convolutional branch's last maps (camera key frame, tactile
    /// image); adaptive dropout as at inference (the model is frozen).
    fn forward_cam(&self, x: &Inputs) -> Outputs {
        self.forward_inner(x, true)
    }
}

impl Vtn {
    fn forward_inner(&self, x: &Inputs, cam: bool) -> Outputs {
        let mut cams = Vec::new();
        let f = self
            .features(x, cam.then_some(&mut cams))
            .expect("inputs are checked against the task before the forward");
        let lambda = |j: &Option<(Tensor<2>, Tensor<1>)>| j.as_ref().map(|(_, l)| l.clone());
        let vision = f.vision.map(|v| (v, lambda(&f.vision_judged)));
        let tactile = f.tactile.map(|t| (t, lambda(&f.tactile_judged)));
        let mut h = if cam {
            self.fusion_input_sampled(vision, tactile, false)
        } else {
            self.fusion_input(vision, tactile)
        };
        for layer in &self.fc {
            h = relu(layer.forward(h));
        }
        let mut logits = vec![
            self.object_head.forward(h.clone()),
            self.hardness_head.forward(h),
        ];
        for (judged, _) in [f.vision_judged, f.tactile_judged].into_iter().flatten() {
            logits.push(judged);
        }
        Outputs {
            cam: cams,
            ..Outputs::logits(logits)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Values;

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec().unwrap()
    }

    fn fitted(c: VtnConfig) -> VtnConfig {
        let mut c = c;
        c.fit_to_data(&DataFacts {
            shapes: Default::default(),
            head_classes: vec![5, 3, 3, 3],
        });
        c
    }

    fn inputs(c: &VtnConfig, b: usize, device: &Device) -> Inputs {
        let (w, h) = c.vision_size;
        Inputs::new()
            .with(
                "vision",
                Values::R5(Tensor::random(
                    [b, 1, 3, h, w],
                    Distribution::Uniform(0.0, 1.0),
                    device,
                )),
                None,
            )
            .with(
                "tactile",
                Values::R4(Tensor::random(
                    [b, 1, c.tactile_rows, 10],
                    Distribution::Normal(0.0, 1.0),
                    device,
                )),
                None,
            )
    }

    #[test]
    fn keep_probabilities_follow_lambda_and_connection_strength() {
        let device = Device::flex();
        // Feature 0 connects with |w| sum 2, feature 1 with 1: Z = 1, 0.5.
        let w = Tensor::<1>::from_floats([1.0, -1.0, 0.5, 0.5], &device).reshape([2, 2]);
        let lambda = Tensor::<1>::from_floats([1.0, 0.0, 0.5], &device);
        let keep = values(keep_probability(lambda, w));
        let e = |z: f32| (-z).exp();
        let expected = [
            1.0,
            1.0, // good quality: nothing dropped
            1.0 - e(1.0),
            1.0 - e(0.5), // poor: p = exp(-Z)
            1.0 - 0.5 * e(1.0),
            1.0 - 0.5 * e(0.5),
        ];
        for (k, x) in keep.iter().zip(expected) {
            assert!((k - x).abs() < 1e-6, "{keep:?}");
        }
    }

    /// The property the mechanism exists for: with the tactile lambda at 0
    /// (poor) rather than 1, the fusion layer's input depends measurably less
    /// on the tactile features, at inference and (on average) in training.
    #[test]
    fn a_low_quality_modality_contributes_less_in_training_and_at_test() {
        for autodiff in [false, true] {
            let device = if autodiff {
                Device::flex().autodiff()
            } else {
                Device::flex()
            };
            let m = fitted(VtnConfig::micro()).init(&device);
            let c = &m.config;
            let b = 256;
            let vis = Tensor::<2>::ones([b, c.vision_features()], &device);
            let tac = Tensor::<2>::ones([b, c.tactile_features()], &device);
            let lam = |v: f32| Tensor::<1>::full([b], v, &device);
            // Mean magnitude of the tactile part of the fusion input.
            let tactile_share = |lt: f32| {
                let x = m.fusion_input(
                    Some((vis.clone(), Some(lam(1.0)))),
                    Some((tac.clone(), Some(lam(lt)))),
                );
                let t = x.narrow(1, c.vision_features(), c.tactile_features());
                values(t.abs().mean()).first().copied().unwrap_or(0.0)
            };
            let good = tactile_share(1.0);
            let poor = tactile_share(0.0);
            assert!(
                (good - 1.0).abs() < 1e-6,
                "lambda 1 keeps everything ({good})"
            );
            // Keep 1 - exp(-Z) with Z in (0, 1]: at most 0.63 of the features on average.
            assert!(poor < 0.64 && poor > 0.0, "autodiff {autodiff}: {poor}");
            // The visual part is untouched by the tactile lambda.
            let x = m.fusion_input(
                Some((vis.clone(), Some(lam(1.0)))),
                Some((tac.clone(), Some(lam(0.0)))),
            );
            let v = values(x.narrow(1, 0, c.vision_features()).mean());
            assert!((v[0] - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn every_variant_gives_its_heads() {
        let device = Device::flex();
        for (modality, dropout, heads) in [
            (Modality::Both, true, 4),
            (Modality::Both, false, 2),
            (Modality::Vision, true, 2),
            (Modality::Tactile, true, 2),
            (Modality::Tactile, false, 2),
        ] {
            let c = fitted(VtnConfig {
                modality,
                adaptive_dropout: dropout,
                // The last row: the LSTM baseline.
                lstm_hidden: if dropout { 0 } else { 6 },
                ..VtnConfig::micro()
            });
            c.validate().unwrap();
            assert_eq!(c.task().heads.len(), heads);
            let out = c.init(&device).forward(&inputs(&c, 2, &device));
            assert_eq!(out.logits.len(), heads);
            assert_eq!(out.logits[0].dims(), [2, 5]);
            assert_eq!(out.logits[1].dims(), [2, 3]);
        }
    }

    /// A force-sensor image of another width than the fitted one is refused
    /// with the shapes named, for the CNN branch and the LSTM baseline alike
    /// (it used to panic inside the LSTM's first matmul).
    #[test]
    fn a_tactile_image_of_another_width_is_refused() {
        let device = Device::flex();
        for lstm_hidden in [0, 6] {
            let c = fitted(VtnConfig {
                lstm_hidden,
                adaptive_dropout: lstm_hidden == 0,
                ..VtnConfig::micro()
            });
            let model = c.init(&device);
            assert!(model.check(&inputs(&c, 2, &device)).is_ok());
            let narrow = inputs(&c, 2, &device).with(
                "tactile",
                Values::R4(Tensor::zeros([2, 1, c.tactile_rows, 8], &device)),
                None,
            );
            let err = model.check(&narrow).unwrap_err().to_string();
            assert!(err.contains("10 sensors") && err.contains(", 8]"), "{err}");
        }
    }

    #[test]
    fn the_gelsight_variant_reads_an_image_at_the_hold() {
        let device = Device::flex();
        let c = fitted(VtnConfig {
            tactile_source: TactileSource::Gelsight,
            ..VtnConfig::micro()
        });
        c.validate().unwrap();
        let task = c.task();
        let tactile = task.inputs.iter().find(|i| i.name == "tactile").unwrap();
        assert!(
            matches!(&tactile.kind, InputKind::Moments { streams, .. } if streams.kind == StreamKind::TactileImage)
        );
        let (w, h) = c.vision_size;
        let image =
            |d: &Device| Tensor::<5>::random([2, 1, 3, h, w], Distribution::Uniform(0.0, 1.0), d);
        let x = Inputs::new()
            .with("vision", Values::R5(image(&device)), None)
            .with("tactile", Values::R5(image(&device)), None);
        let out = c.init(&device).forward(&x);
        assert_eq!(out.logits.len(), 4);
        assert_eq!(out.logits[3].dims(), [2, 3]);
        assert!(VtnConfig {
            lstm_hidden: 8,
            ..c
        }
        .validate()
        .is_err());
    }

    /// Real gradient flow: the micro model fits 32 samples' objects and hardness.
    #[test]
    fn micro_model_overfits_32_samples() {
        use burn::nn::loss::CrossEntropyLossConfig;
        use burn::optim::{AdamConfig, GradientsParams};
        use burn::tensor::{Int, TensorData};
        let device = Device::flex().autodiff();
        device.seed(0);
        // Wider layers than `micro`: 32 arbitrary labels from random inputs
        // under any initialisation the shared generator gives.
        let c = fitted(VtnConfig {
            adaptive_dropout: false,
            fc: vec![64, 64, 32],
            ..VtnConfig::micro()
        });
        let mut m = c.init(&device);
        let n = 32;
        let x = inputs(&c, n, &device);
        let objects: Vec<i64> = (0..n as i64).map(|i| (i * 7) % 5).collect();
        let hardness: Vec<i64> = (0..n as i64).map(|i| (i * 5 / 3) % 3).collect();
        let y = |v: &[i64]| Tensor::<1, Int>::from_data(TensorData::new(v.to_vec(), [n]), &device);
        let ce = CrossEntropyLossConfig::new().init(&device);
        let mut optim = AdamConfig::new().init();
        for _ in 0..400 {
            let out = m.forward(&x);
            let loss = ce.forward(out.logits[0].clone(), y(&objects))
                + ce.forward(out.logits[1].clone(), y(&hardness));
            let grads = GradientsParams::from_grads(loss.backward(), &m);
            m = optim.step(3e-3, m, grads);
        }
        let out = m.valid().forward(
            &Inputs::new()
                .with(
                    "vision",
                    Values::R5(x.clip("vision").unwrap().inner()),
                    None,
                )
                .with(
                    "tactile",
                    Values::R4(x.image("tactile").unwrap().inner()),
                    None,
                ),
        );
        let hits = |logits: Tensor<2>, y: &[i64]| {
            let k = logits.dims()[1];
            values(logits)
                .chunks(k)
                .zip(y)
                .filter(|(l, &t)| {
                    let best = l
                        .iter()
                        .enumerate()
                        .fold(0, |b, (i, v)| if *v > l[b] { i } else { b });
                    best as i64 == t
                })
                .count()
        };
        assert_eq!(hits(out.logits[0].clone(), &objects), n);
        assert_eq!(hits(out.logits[1].clone(), &hardness), n);
    }
}
