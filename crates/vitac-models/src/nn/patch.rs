//! Patch embedding and patch merging of clip features.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::{Device, Tensor};

/// Non-overlapping patches of each frame, linearly embedded, plus learned
/// spatial and temporal position embeddings.
#[derive(Module, Debug)]
pub struct PatchEmbed {
    pub proj: Conv2d,
    /// `[1, 1, C, Gh, Gw]`.
    pub pos_space: Param<Tensor<5>>,
    /// `[1, T, C, 1, 1]`.
    pub pos_time: Param<Tensor<5>>,
}

impl PatchEmbed {
    /// Frames of `(w, h)` pixels cut into `(pw, ph)` patches -> a `(w/pw, h/ph)` grid of `dim` channels.
    pub fn new(
        frames: usize,
        size: (usize, usize),
        patch: (usize, usize),
        dim: usize,
        device: &Device,
    ) -> Self {
        let grid = (size.0 / patch.0, size.1 / patch.1);
        let init = |shape: [usize; 5]| {
            Param::from_tensor(Tensor::random(
                shape,
                burn::tensor::Distribution::Normal(0.0, 0.02),
                device,
            ))
        };
        PatchEmbed {
            proj: Conv2dConfig::new([3, dim], [patch.1, patch.0])
                .with_stride([patch.1, patch.0])
                .init(device),
            pos_space: init([1, 1, dim, grid.1, grid.0]),
            pos_time: init([1, frames, dim, 1, 1]),
        }
    }

    /// x: `[B, T, 3, H, W]` in [0, 1] -> `[B, T, C, Gh, Gw]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = x.dims();
        // Centre and scale pixels to about unit variance (sensor frames sit near
        // mid-grey with small contrasts; unscaled, the embedding learns slowly).
        let x = (x - 0.5).mul_scalar(4.0);
        let y = self.proj.forward(x.reshape([b * t, c, h, w]));
        let [_, d, gh, gw] = y.dims();
        y.reshape([b, t, d, gh, gw]) + self.pos_space.val() + self.pos_time.val()
    }
}

/// Halves the grid (rounding up) and maps channels: a 2x2, stride-2 convolution
/// padded at the bottom / right for odd sizes (10 -> 5 -> 3 -> 2).
#[derive(Module, Debug)]
pub struct PatchMerge {
    pub conv: Conv2d,
}

impl PatchMerge {
    /// `grid`: (w, h) of the input grid.
    pub fn new(in_dim: usize, out_dim: usize, grid: (usize, usize), device: &Device) -> Self {
        let conv = Conv2dConfig::new([in_dim, out_dim], [2, 2])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(0, 0, grid.1 % 2, grid.0 % 2))
            .init(device);
        PatchMerge { conv }
    }

    /// x: `[B, T, C, H, W]` -> `[B, T, C', ceil(H/2), ceil(W/2)]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = x.dims();
        let y = self.conv.forward(x.reshape([b * t, c, h, w]));
        let [_, d, nh, nw] = y.dims();
        y.reshape([b, t, d, nh, nw])
    }
}

/// Grid size after merging: ceil(n / 2).
pub fn merged(n: usize) -> usize {
    n.div_ceil(2)
}
