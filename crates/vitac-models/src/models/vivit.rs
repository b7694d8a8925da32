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
//!   the frames.
//!
//! Runs on STR-CMFNet's samples (`inputs`), so the comparison is on the same
//! clips; `paper` is Han et al.'s size: 12 x 16 patches on 120 x 160 frames
//! (100 tokens a frame), D = 256, depth 8, 16 heads.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::task::TaskSpec;

use crate::io::{InputError, Inputs, Outputs};
use crate::models::gvt::SelfBlock;
use crate::models::str_cmfnet::{
    clip_shapes, clip_streams, summaries_and_force, ClipShape, StrCmfNetConfig,
};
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
    /// modality, force parameters, window); its network fields are unused.
    pub inputs: StrCmfNetConfig,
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
            inputs,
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
            inputs: StrCmfNetConfig::small(),
            dim: 96,
            depth: 4,
            heads: 4,
            mlp_ratio: 2,
            ..Self::paper()
        }
    }

    /// Test size on STR-CMFNet's micro clips.
    pub fn micro() -> Self {
        VivitConfig {
            inputs: StrCmfNetConfig::micro(),
            dim: 16,
            depth: 1,
            heads: 2,
            ..Self::small()
        }
    }

    /// (input name, frame size, patch size) of each present stream.
    fn streams(&self) -> Vec<ClipShape> {
        clip_shapes(&self.inputs)
    }
}

impl ModelSpec for VivitConfig {
    type Network = Vivit;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![
            ("small", Self::small()),
            ("paper", Self::paper()),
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
        self.inputs.task()
    }

    fn init(&self, device: &Device) -> Vivit {
        Vivit::new(self, device)
    }

    fn flops(&self) -> f64 {
        let d = self.dim as f64;
        let t = self.inputs.frames as f64;
        let mut f = 0.0;
        for (_, (w, h), (pw, ph)) in self.streams() {
            let n = ((w / pw) * (h / ph)) as f64;
            f += 2.0 * t * n * (3 * pw * ph) as f64 * d;
            let mlp = 2.0 * 2.0 * d * d * self.mlp_ratio as f64;
            f += self.depth as f64
                * match self.factorisation {
                    // Q, K, V and output projections; half the heads score n keys, half t.
                    Factorisation::Heads => t * n * (2.0 * 4.0 * d * d + 2.0 * d * (n + t) + mlp),
                    Factorisation::Encoder => {
                        t * n * (2.0 * 4.0 * d * d + 4.0 * n * d + mlp)
                            + t * (2.0 * 4.0 * d * d + 4.0 * t * d + mlp)
                    }
                };
        }
        f
    }

    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults::recipe(self.lr, self.batch_size)
    }
}

/// Scaled dot-product attention of `[G, h, L, dh]` queries, keys and values.
fn attend(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    let dh = q.dims()[3];
    let scores = q.matmul(k.swap_dims(2, 3)) / (dh as f64).sqrt();
    softmax(scores, 3).matmul(v)
}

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

    /// x `[B, T, N, d]` -> `[B, T, N, d]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, t, n, d] = x.dims();
        let (h, dh) = (self.heads, d / self.heads);
        let half = h / 2;
        // [B, T, N, h, dh], then one head group as [groups, heads, length, dh].
        let split = |y: Tensor<4>| y.reshape([b, t, n, h, dh]);
        let (q, k, v) = (
            split(self.q.forward(x.clone())),
            split(self.k.forward(x.clone())),
            split(self.v.forward(x)),
        );
        let space = |y: &Tensor<5>| {
            y.clone()
                .narrow(3, 0, half)
                .reshape([b * t, n, half, dh])
                .swap_dims(1, 2) // [BT, h/2, N, dh]
        };
        let time = |y: &Tensor<5>| {
            y.clone()
                .narrow(3, half, h - half)
                .swap_dims(1, 2) // [B, N, T, h/2, dh]
                .reshape([b * n, t, h - half, dh])
                .swap_dims(1, 2) // [BN, h/2, T, dh]
        };
        let s = attend(space(&q), space(&k), space(&v))
            .swap_dims(1, 2)
            .reshape([b, t, n, half * dh]);
        let tm = attend(time(&q), time(&k), time(&v))
            .swap_dims(1, 2) // [BN, T, h/2, dh]
            .reshape([b, n, t, (h - half) * dh])
            .swap_dims(1, 2); // [B, T, N, h/2 dh]
        self.out.forward(Tensor::cat(vec![s, tm], 3))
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

    /// x `[B, T, N, d]` -> `[B, T, N, d]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = x.clone() + self.attention.forward(self.norm1.forward(x));
        x.clone() + self.mlp.forward(self.norm2.forward(x))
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
    fn new(
        c: &VivitConfig,
        (w, h): (usize, usize),
        (pw, ph): (usize, usize),
        device: &Device,
    ) -> Self {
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
            pos_time: init.init([1, c.inputs.frames, 1, d], device),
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

    /// clip `[B, T, 3, H, W]` -> summary `[B, dim]`.
    fn forward(&self, clip: Tensor<5>) -> Tensor<2> {
        let [b, t, ch, h, w] = clip.dims();
        let patches = patch_linear(vec![clip.reshape([b * t, ch, h, w])], &[&self.embed]); // [BT, d, gh, gw]
        let [_, d, gh, gw] = patches.dims();
        let n = gh * gw;
        let tokens = patches.reshape([b, t, d, n]).swap_dims(2, 3); // [B, T, N, d]
        let mut x = tokens + self.pos_space.val() + self.pos_time.val();
        for block in &self.blocks {
            x = block.forward(x);
        }
        let summary = if self.spatial.is_empty() {
            x.reshape([b, t * n, d]).mean_dim(1).reshape([b, d])
        } else {
            let mut s = x.reshape([b * t, n, d]);
            for block in &self.spatial {
                s = block.forward(s, None);
            }
            let mut f = s.mean_dim(1).reshape([b, t, d]); // a frame's mean token
            for block in &self.temporal {
                f = block.forward(f, None);
            }
            f.mean_dim(1).reshape([b, d])
        };
        self.norm.forward(summary)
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
        let (vision, tactile) =
            clip_streams(&c.inputs, |size, patch| Stream::new(c, size, patch, device));
        let width = c.streams().len() * c.dim + c.inputs.force_params;
        Vivit {
            vision,
            tactile,
            head: LinearConfig::new(width, 3).init(device),
            config: c.clone(),
        }
    }

    fn summaries(&self, x: &Inputs) -> Result<Tensor<2>, InputError> {
        summaries_and_force(
            x,
            (self.vision.as_ref(), self.tactile.as_ref()),
            Stream::forward,
        )
    }
}

impl Network for Vivit {
    fn task(&self) -> TaskSpec {
        self.config.task()
    }

    /// vision, tactile `[B, T, 3, H, W]`, force `[B, P]` -> grasp-state logits `[B, 3]`.
    fn forward(&self, x: &Inputs) -> Outputs {
        let z = self
            .summaries(x)
            .expect("inputs are checked against the task before the forward");
        Outputs::logits(vec![self.head.forward(z)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::{fit_first_head, grasp_state_inputs};
    use burn::tensor::Distribution;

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
                .forward(&grasp_state_inputs(&c.inputs, 2, &device));
            assert_eq!(out.logits[0].dims(), [2, 3]);
        }
        for (name, c) in VivitConfig::presets() {
            assert!(c.validate().is_ok(), "{name}");
        }
        // Han et al.'s size: 100 tokens a frame.
        let p = VivitConfig::paper();
        let ((w, h), (pw, ph)) = (p.inputs.vision_size, p.inputs.vision_patch);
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
        let mut a = FactorisedAttention::new(8, 2, &device);
        let x = Tensor::<4>::random([1, 2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
        let y = x.clone().slice_assign(
            [0..1, 1..2, 0..3, 0..8],
            Tensor::random([1, 1, 3, 8], Distribution::Normal(0.0, 1.0), &device),
        );
        let frame0 = |a: &FactorisedAttention, x: Tensor<4>| {
            a.forward(x)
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

    #[test]
    fn micro_model_overfits_32_clips() {
        let device = Device::flex().autodiff();
        let c = VivitConfig::micro();
        let n = 32;
        let labels: Vec<i64> = (0..n as i64).map(|i| (i * 7 / 3) % 3).collect();
        let x = grasp_state_inputs(&c.inputs, n, &device);
        let correct = fit_first_head(c.init(&device), &x, &labels, (400, 1e-3), &device);
        // Chance is about 11 of 32.
        assert!(correct >= n - 2, "fits {correct} of {n}");
    }
}
