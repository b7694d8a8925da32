//! A pre-norm transformer block on clip features with divided space-time
//! attention: attention over the tokens of each frame, then over time at each
//! token position, then the MLP — each with a residual.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::tensor::{Device, Tensor};

use super::attention::MultiHeadAttention;
use super::layer_norm::layer_norm;
use super::mlp::Mlp;

#[derive(Module, Debug)]
pub struct SpaceTimeBlock {
    pub norm_space: LayerNorm,
    pub space: MultiHeadAttention,
    pub norm_time: LayerNorm,
    pub time: MultiHeadAttention,
    pub norm_mlp: LayerNorm,
    pub mlp: Mlp,
}

impl SpaceTimeBlock {
    pub fn new(dim: usize, heads: usize, mlp_ratio: usize, device: &Device) -> Self {
        SpaceTimeBlock {
            norm_space: LayerNormConfig::new(dim).init(device),
            space: MultiHeadAttention::new(dim, heads, device),
            norm_time: LayerNormConfig::new(dim).init(device),
            time: MultiHeadAttention::new(dim, heads, device),
            norm_mlp: LayerNormConfig::new(dim).init(device),
            mlp: Mlp::new(dim, mlp_ratio, device),
        }
    }

    /// x: `[B, T, C, H, W]` -> `[B, T, C, H, W]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        self.forward_inner(x, false).0
    }

    /// [`forward`](Self::forward) and its attention weights: space
    /// `[B*T, heads, HW, HW]` (map `n`: frame `n % T` of sample `n / T`) and
    /// time `[B*HW, heads, T, T]` (map `n`: cell `n % HW`, row-major). The
    /// explicit attention path, slower than the fused one.
    pub fn forward_with_weights(&self, x: Tensor<5>) -> (Tensor<5>, Tensor<4>, Tensor<4>) {
        let (y, maps) = self.forward_inner(x, true);
        let (space, time) = maps.expect("weights were asked for");
        (y, space, time)
    }

    #[allow(clippy::type_complexity)]
    fn forward_inner(
        &self,
        x: Tensor<5>,
        weights: bool,
    ) -> (Tensor<5>, Option<(Tensor<4>, Tensor<4>)>) {
        let [b, t, c, h, w] = x.dims();
        let attend = |a: &MultiHeadAttention, n: Tensor<3>| {
            if weights {
                let out = a.forward(n.clone(), n);
                (out.context, Some(out.weights))
            } else {
                (a.forward_context(n.clone(), n), None)
            }
        };
        // Tokens per frame: [B*T, H*W, C].
        let tokens = x.reshape([b * t, c, h * w]).swap_dims(1, 2);
        let (context, space) = attend(&self.space, layer_norm(&self.norm_space, tokens.clone()));
        let tokens = tokens + context;
        // Tokens per position over time: [B*H*W, T, C].
        let per_time = tokens
            .reshape([b, t, h * w, c])
            .swap_dims(1, 2)
            .reshape([b * h * w, t, c]);
        let (context, time) = attend(&self.time, layer_norm(&self.norm_time, per_time.clone()));
        let per_time = per_time + context;
        let per_time = per_time.clone() + self.mlp.forward(layer_norm(&self.norm_mlp, per_time));
        // Back to [B, T, C, H, W].
        let y = per_time
            .reshape([b, h * w, t, c])
            .permute([0, 2, 3, 1])
            .reshape([b, t, c, h, w]);
        (y, space.zip(time))
    }
}

/// Clip features as per-frame token sequences: `[B, T, C, H, W]` -> `[B*T, H*W, C]`.
pub fn frame_tokens(x: Tensor<5>) -> Tensor<3> {
    let [b, t, c, h, w] = x.dims();
    x.reshape([b * t, c, h * w]).swap_dims(1, 2)
}

/// Inverse of [`frame_tokens`].
pub fn from_frame_tokens(x: Tensor<3>, b: usize, t: usize, h: usize, w: usize) -> Tensor<5> {
    let c = x.dims()[2];
    x.swap_dims(1, 2).reshape([b, t, c, h, w])
}
