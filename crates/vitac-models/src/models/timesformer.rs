//! TimeSformer ("Is Space-Time Attention All You Need for Video
//! Understanding?", Bertasius et al., ICML 2021) as a two-stream
//! visual-tactile baseline of STR-CMFNet's Table 1: each stream's frames cut
//! into patches, linearly embedded, with learned space and time position
//! embeddings, then blocks of divided space-time attention (attention over
//! each frame's tokens, then over time at each token position, then the
//! MLP: `nn::space_time::SpaceTimeBlock`); each stream's summary,
//! concatenated (with the force parameters on the grasp-state task), through
//! a linear head.
//!
//! The summary (`summary`): TimeSformer's single CLS token, replicated into
//! every frame's space attention, averaged back over the frames, kept out of
//! the time attention and through the MLP with the patches (its blocks run
//! time attention first, as the paper's divided attention does, so every
//! block's time attention reaches the CLS); a CLS token per
//! frame, which takes part in its frame's space attention and, as one more
//! token position, in the time attention, averaged over frames; or the mean
//! of all tokens. Runs on STR-CMFNet's samples (`inputs`) so the comparison
//! is on the same clips.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vitac_data::task::TaskSpec;

use std::cell::RefCell;

use crate::io::{AttentionMap, InputError, Inputs, Outputs, TokenPlace};
use crate::models::str_cmfnet::{
    clip_shapes, clip_streams, summaries_and_force, ClipShape, StrCmfNetConfig,
};
use crate::nn::layer_norm::layer_norm;
use crate::nn::patch::patch_linear;
use crate::nn::space_time::SpaceTimeBlock;
use crate::zoo::{ModelSpec, Network, TrainDefaults};

/// How a stream's tokens are summarised for the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Summary {
    /// One learned CLS token for the clip (TimeSformer's).
    SingleCls,
    /// A learned CLS token per frame, averaged over frames.
    FrameCls,
    /// The mean of every token.
    Mean,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimesformerConfig {
    /// The task side: STR-CMFNet's clips (frames, sizes, patch sizes,
    /// modality, force parameters, window); its network fields are unused.
    pub inputs: StrCmfNetConfig,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    pub summary: Summary,
    pub lr: f64,
    pub batch_size: usize,
}

impl TimesformerConfig {
    /// On STR-CMFNet's small clips: width 96, 4 blocks, 4 heads, lr 5e-4
    /// (the micro model stays at chance at 3e-3 and fits at 1e-3).
    pub fn small() -> Self {
        TimesformerConfig {
            inputs: StrCmfNetConfig::small(),
            dim: 96,
            depth: 4,
            heads: 4,
            mlp_ratio: 2,
            summary: Summary::FrameCls,
            lr: 5e-4,
            batch_size: 8,
        }
    }

    /// Test size on STR-CMFNet's micro clips.
    pub fn micro() -> Self {
        TimesformerConfig {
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

impl ModelSpec for TimesformerConfig {
    type Network = Timesformer;

    fn presets() -> Vec<(&'static str, Self)> {
        vec![("small", Self::small()), ("micro", Self::micro())]
    }

    fn validate(&self) -> Result<(), String> {
        if self.heads == 0 || !self.dim.is_multiple_of(self.heads) {
            return Err(format!(
                "dim {} does not split into {} heads",
                self.dim, self.heads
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

    fn init(&self, device: &Device) -> Timesformer {
        Timesformer::new(self, device)
    }

    fn flops(&self) -> f64 {
        let d = self.dim as f64;
        let t = self.inputs.frames as f64;
        let mut f = 0.0;
        for (_, (w, h), (pw, ph)) in self.streams() {
            let n = ((w / pw) * (h / ph)) as f64 + (self.summary != Summary::Mean) as usize as f64;
            f += 2.0 * t * n * (3 * pw * ph) as f64 * d;
            // Per block: space and time attention (projections and scores), MLP.
            let attn = |tokens: f64, len: f64| 2.0 * tokens * (4.0 * d * d + 2.0 * len * d);
            f += self.depth as f64
                * (attn(t * n, n)
                    + attn(t * n, t)
                    + 2.0 * t * n * 2.0 * d * d * self.mlp_ratio as f64);
        }
        f
    }

    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults::recipe(self.lr, self.batch_size)
    }
}

/// One stream: patch embedding, positions, CLS, blocks, final norm.
#[derive(Module, Debug)]
pub struct Stream {
    pub embed: Conv2d,
    /// `[1, 1, dim, 1, tokens]` and `[1, T, dim, 1, 1]`.
    pub pos_space: Param<Tensor<5>>,
    pub pos_time: Param<Tensor<5>>,
    /// `[1, 1, dim, 1, 1]` (`frame-cls`, `single-cls`).
    pub cls: Option<Param<Tensor<5>>>,
    #[module(skip)]
    pub summary: Summary,
    pub blocks: Vec<SpaceTimeBlock>,
    pub norm: LayerNorm,
}

impl Stream {
    fn new(
        c: &TimesformerConfig,
        (w, h): (usize, usize),
        (pw, ph): (usize, usize),
        device: &Device,
    ) -> Self {
        let d = c.dim;
        let cls = c.summary != Summary::Mean;
        let tokens = (w / pw) * (h / ph) + cls as usize;
        let init = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        Stream {
            embed: Conv2dConfig::new([3, d], [ph, pw])
                .with_stride([ph, pw])
                .init(device),
            pos_space: init.init([1, 1, d, 1, tokens], device),
            pos_time: init.init([1, c.inputs.frames, d, 1, 1], device),
            cls: cls.then(|| init.init([1, 1, d, 1, 1], device)),
            blocks: (0..c.depth)
                .map(|_| SpaceTimeBlock::new(d, c.heads, c.mlp_ratio, device))
                .collect(),
            norm: LayerNormConfig::new(d).init(device),
            summary: c.summary,
        }
    }

    /// clip `[B, T, 3, H, W]` -> summary `[B, dim]`.
    fn forward(&self, clip: Tensor<5>) -> Tensor<2> {
        self.forward_recording(clip, None)
    }

    /// [`forward`](Self::forward); with `record` (the input's name and a
    /// list), every block's space and time maps placed on the patch grid, a
    /// frame's CLS token as its lead token, each map its own rollout step
    /// into the stream. The single-CLS summary records nothing (its CLS is
    /// shared by the frames' space attention: no place on one frame).
    fn forward_recording(
        &self,
        clip: Tensor<5>,
        record: Option<(&str, &RefCell<Vec<AttentionMap>>)>,
    ) -> Tensor<2> {
        let [b, t, ch, h, w] = clip.dims();
        let patches = patch_linear(vec![clip.reshape([b * t, ch, h, w])], &[&self.embed]); // [BT, d, gh, gw]
        let [_, d, gh, gw] = patches.dims();
        if let (Summary::SingleCls, Some(cls)) = (self.summary, &self.cls) {
            let n = gh * gw;
            let pos = self.pos_space.val();
            let cls = (cls.val() + pos.clone().narrow(4, 0, 1))
                .reshape([1, d])
                .expand([b, d]);
            let mut x =
                patches.reshape([b, t, d, 1, n]) + pos.narrow(4, 1, n) + self.pos_time.val();
            let mut cls = cls;
            for block in &self.blocks {
                (cls, x) = single_cls_block(block, cls, x);
            }
            return layer_norm(&self.norm, cls);
        }
        // Tokens as a 1 x n grid: the blocks only flatten space, so a CLS
        // token is one more spatial position.
        let mut x = patches.reshape([b, t, d, 1, gh * gw]);
        if let Some(cls) = &self.cls {
            x = Tensor::cat(vec![cls.val().expand([b, t, d, 1, 1]), x], 4);
        }
        let mut x = x + self.pos_space.val() + self.pos_time.val();
        for (k, block) in self.blocks.iter().enumerate() {
            let Some((input, maps)) = record else {
                x = block.forward(x); // [B, T, d, 1, n]
                continue;
            };
            let (y, space, time) = block.forward_with_weights(x);
            x = y;
            let lead = self.cls.is_some() as usize;
            let place = |per_frame: bool| {
                let (input, frames, rows, cols) = (input.to_string(), t, gh, gw);
                match per_frame {
                    true => TokenPlace::PerFrame {
                        input,
                        frames,
                        rows,
                        cols,
                        lead,
                    },
                    false => TokenPlace::PerCell {
                        input,
                        frames,
                        rows,
                        cols,
                        lead,
                    },
                }
            };
            let mut maps = maps.borrow_mut();
            maps.push(
                AttentionMap::new(format!("block{k}.{input}.space"), space)
                    .placed(place(true), place(true))
                    .flowing(2 * k, &[input]),
            );
            maps.push(
                AttentionMap::new(format!("block{k}.{input}.time"), time)
                    .placed(place(false), place(false))
                    .flowing(2 * k + 1, &[input]),
            );
        }
        let n = x.dims()[4];
        let tokens = x.reshape([b, t, d, n]).swap_dims(2, 3); // [B, T, n, d]
        let summary = match &self.cls {
            Some(_) => tokens.narrow(2, 0, 1).reshape([b, t, d]).mean_dim(1), // [B, 1, d]
            None => tokens.reshape([b, t * n, d]).mean_dim(1),
        };
        layer_norm(&self.norm, summary.reshape([b, d]))
    }
}

/// One divided space-time block with TimeSformer's single CLS token: cls
/// `[B, d]`, patches `[B, T, d, 1, n]` -> the same. As Bertasius et al.'s
/// divided attention orders it: time attention over the patches alone
/// first, then every frame's space attention with the CLS joined (its T
/// outputs averaged), then the MLP on both. Time first is what lets the
/// last block's time attention reach the CLS; after the space attention it
/// would only move patches the CLS no longer reads.
fn single_cls_block(
    block: &SpaceTimeBlock,
    cls: Tensor<2>,
    x: Tensor<5>,
) -> (Tensor<2>, Tensor<5>) {
    let [b, t, d, _, n] = x.dims();
    let per_time = x.permute([0, 4, 1, 2, 3]).reshape([b * n, t, d]); // [Bn, T, d]
    let normed = layer_norm(&block.norm_time, per_time.clone());
    let per_time = per_time + block.time.forward_context(normed.clone(), normed);
    let frames = per_time
        .reshape([b, n, t, d])
        .swap_dims(1, 2)
        .reshape([b * t, n, d]); // [BT, n, d]
    let replicated = cls
        .reshape([b, 1, 1, d])
        .expand([b, t, 1, d])
        .reshape([b * t, 1, d]);
    let tokens = Tensor::cat(vec![replicated, frames], 1); // [BT, 1 + n, d]
    let normed = layer_norm(&block.norm_space, tokens.clone());
    let tokens = tokens + block.space.forward_context(normed.clone(), normed);
    let cls = tokens
        .clone()
        .narrow(1, 0, 1)
        .reshape([b, t, d])
        .mean_dim(1)
        .reshape([b, d]);
    let patches = tokens.narrow(1, 1, n); // [BT, n, d]
    let patches = patches.clone() + block.mlp.forward(layer_norm(&block.norm_mlp, patches));
    let cls = cls.clone() + block.mlp.forward(layer_norm(&block.norm_mlp, cls));
    let x = patches
        .reshape([b, t, n, d])
        .swap_dims(2, 3)
        .reshape([b, t, d, 1, n]);
    (cls, x)
}

#[derive(Module, Debug)]
pub struct Timesformer {
    pub vision: Option<Stream>,
    pub tactile: Option<Stream>,
    pub head: Linear,
    #[module(skip)]
    pub config: TimesformerConfig,
}

impl Timesformer {
    fn new(c: &TimesformerConfig, device: &Device) -> Self {
        let (vision, tactile) =
            clip_streams(&c.inputs, |size, patch| Stream::new(c, size, patch, device));
        let width = c.streams().len() * c.dim + c.inputs.force_params;
        Timesformer {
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

impl Network for Timesformer {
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

    /// Every block's space and time maps per stream (frame-CLS and mean
    /// summaries): all of the streams' token mixing, so the rollout covers
    /// the model, starting from the frames' CLS tokens or every token.
    fn forward_explained(&self, x: &Inputs) -> Outputs {
        let maps = RefCell::new(Vec::new());
        let z = summaries_and_force(
            x,
            (self.vision.as_ref(), self.tactile.as_ref()),
            |s: &Stream, clip| {
                let input = match self.vision.as_ref() {
                    Some(v) if std::ptr::eq(v, s) => "vision",
                    _ => "tactile",
                };
                s.forward_recording(clip, Some((input, &maps)))
            },
        )
        .expect("inputs are checked against the task before the forward");
        let attention = maps.into_inner();
        Outputs {
            attention_complete: !attention.is_empty(),
            attention,
            ..Outputs::logits(vec![self.head.forward(z)])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::{fit_first_head, grasp_state_inputs};

    fn inputs(c: &TimesformerConfig, n: usize, device: &Device) -> Inputs {
        let s = &c.inputs;
        grasp_state_inputs(s, n, device)
    }

    #[test]
    fn every_summary_gives_three_logits() {
        let device = Device::flex();
        for summary in [Summary::SingleCls, Summary::FrameCls, Summary::Mean] {
            let c = TimesformerConfig {
                summary,
                ..TimesformerConfig::micro()
            };
            c.validate().unwrap();
            let out = c.init(&device).forward(&inputs(&c, 2, &device));
            assert_eq!(out.logits[0].dims(), [2, 3]);
        }
        assert!(TimesformerConfig::small().validate().is_ok());
    }

    /// The explained pass gives the same logits and, for frame-CLS and mean
    /// summaries, a space and a time map a block and stream, the space maps
    /// over the frame's CLS and patches; the single CLS records none.
    #[test]
    fn the_explained_forward_returns_each_blocks_maps_with_the_cls_as_lead() {
        let device = Device::flex();
        for summary in [Summary::FrameCls, Summary::Mean, Summary::SingleCls] {
            let c = TimesformerConfig {
                summary,
                ..TimesformerConfig::micro()
            };
            let m = c.init(&device);
            let x = inputs(&c, 1, &device);
            let (plain, explained) = (m.forward(&x), m.forward_explained(&x));
            let diff = (plain.logits[0].clone() - explained.logits[0].clone())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(diff < 1e-4, "{summary:?}: {diff}");
            if summary == Summary::SingleCls {
                assert!(explained.attention.is_empty() && !explained.attention_complete);
                continue;
            }
            assert_eq!(explained.attention.len(), 2 * c.depth * c.streams().len());
            let Some(TokenPlace::PerFrame {
                rows, cols, lead, ..
            }) = explained.attention[0].queries.clone()
            else {
                panic!("space maps are per frame");
            };
            assert_eq!(lead, (summary == Summary::FrameCls) as usize);
            assert_eq!(explained.attention[0].weights.dims()[2], lead + rows * cols);
        }
    }

    /// With a single CLS the last block's time attention reaches the
    /// logits: its blocks run time attention before the space attention
    /// the CLS reads (Bertasius et al.'s order); the other way round, the
    /// last time attention moved only patches no one read again.
    #[test]
    fn every_blocks_time_attention_reaches_the_single_cls() {
        crate::models::fit_test::autodiff_exclusive(|| {
            let device = Device::flex().autodiff();
            device.seed(0);
            let c = TimesformerConfig {
                summary: Summary::SingleCls,
                depth: 2,
                ..TimesformerConfig::micro()
            };
            let m = c.init(&device);
            let loss = m.forward(&inputs(&c, 2, &device)).logits[0].clone().sum();
            let grads = loss.backward();
            for stream in [&m.vision, &m.tactile].into_iter().flatten() {
                for block in &stream.blocks {
                    let g = block.norm_time.gamma.grad(&grads).expect("a gradient");
                    assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
                    let g = block.time.query.weight.grad(&grads).expect("a gradient");
                    assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
                }
            }
        });
    }

    /// With no time positions, the single CLS token's summary ignores the
    /// frames' order (it is averaged over frames, and time attention over
    /// the patches is order-equivariant), and it does read the frames.
    #[test]
    fn the_single_cls_summary_reads_every_frame_in_no_order() {
        let device = Device::flex();
        let c = TimesformerConfig {
            summary: Summary::SingleCls,
            ..TimesformerConfig::micro()
        };
        let mut m = c.init(&device);
        let stream = m.vision.take().unwrap();
        let stream = Stream {
            pos_time: Param::from_tensor(stream.pos_time.val().zeros_like()),
            ..stream
        };
        let (w, h) = c.inputs.vision_size;
        let clip = Tensor::<5>::random(
            [1, 4, 3, h, w],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let flipped = clip.clone().flip([1]);
        let a = stream
            .forward(clip.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let b = stream
            .forward(flipped)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-4, "{a:?} vs {b:?}");
        }
        let other = clip.slice_assign(
            [0..1, 3..4, 0..3, 0..h, 0..w],
            Tensor::zeros([1, 1, 3, h, w], &device),
        );
        let o = stream
            .forward(other)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(
            a.iter().zip(&o).any(|(p, q)| (p - q).abs() > 1e-4),
            "the last frame counts"
        );
    }

    /// Real gradient flow through patches, blocks and CLS tokens: the micro
    /// model fits 32 clips with arbitrary labels (at least 30 of them).
    #[test]
    fn micro_model_overfits_32_clips() {
        let device = Device::flex().autodiff();
        device.seed(0);
        let c = TimesformerConfig::micro();
        let n = 32;
        let labels: Vec<i64> = (0..n as i64).map(|i| (i * 7 / 3) % 3).collect();
        let x = inputs(&c, n, &device);
        // 3e-3 leaves it at chance: attention blocks want a gentler rate.
        let correct = fit_first_head(c.init(&device), &x, &labels, (400, 1e-3), &device);
        // Chance is about 11 of 32; two left over tolerate an unlucky start
        // from the generator the parallel tests share.
        assert!(correct >= n - 2, "fits {correct} of {n}");
    }
}
