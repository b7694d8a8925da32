//! Patch embedding and patch merging of clip features.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::{Device, Tensor};

/// How a clip's change since its first frame is embedded beside each frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChangeEmbedding {
    /// Also embed `|x_t - x_0|`.
    pub magnitude: bool,
    /// Scale of the change before embedding (frames enter at 4 (x - 0.5),
    /// about unit spread; changes are a few grey levels, so a larger gain
    /// lets them start at a comparable size).
    pub gain: f32,
    /// Hidden channels of a per-pixel MLP (two 1x1 convolutions with GELU)
    /// on the change before the patch embedding (0: none). A patch embedding
    /// is linear, so it can sum a patch's change but not count its changed
    /// pixels; after a per-pixel nonlinearity it can (how much of the pad
    /// touches, how many pixels the texture moved through).
    pub stem: usize,
}

/// The per-pixel MLP of [`ChangeEmbedding::stem`] and its patch embedding.
#[derive(Module, Debug)]
pub struct ChangeStem {
    pub hidden: Conv2d,
    pub out: Conv2d,
    /// Patch embedding of the stem's channels.
    pub proj: Conv2d,
}

/// Non-overlapping patches of each frame, linearly embedded, plus learned
/// spatial and temporal position embeddings; optionally also the frame's
/// change since the clip's first frame (`delta_proj`).
#[derive(Module, Debug)]
pub struct PatchEmbed {
    pub proj: Conv2d,
    /// Embeds `x_t - x_0`, added to `proj`'s output (a 6-channel patch
    /// embedding of frame and change, written as two convolutions).
    pub delta_proj: Option<Conv2d>,
    /// Embeds `|x_t - x_0|`: a dent brightens one flank and darkens the
    /// other, and a marker moving inside a patch keeps its sum, so the signed
    /// change cancels within a patch where its magnitude does not.
    pub delta_magnitude_proj: Option<Conv2d>,
    /// Per-pixel MLP on the change (and its magnitude), then embedded.
    pub change_stem: Option<ChangeStem>,
    /// `[1, 1, C, Gh, Gw]`.
    pub pos_space: Param<Tensor<5>>,
    /// `[1, T, C, 1, 1]`.
    pub pos_time: Param<Tensor<5>>,
    #[module(skip)]
    pub change_gain: f32,
}

impl PatchEmbed {
    /// Frames of `(w, h)` pixels cut into `(pw, ph)` patches -> a `(w/pw, h/ph)` grid of `dim` channels.
    /// `change`: also embed each frame's change since the clip's first frame.
    pub fn new(
        frames: usize,
        size: (usize, usize),
        patch: (usize, usize),
        dim: usize,
        change: Option<ChangeEmbedding>,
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
        let conv = || {
            Conv2dConfig::new([3, dim], [patch.1, patch.0])
                .with_stride([patch.1, patch.0])
                .init(device)
        };
        let pixelwise = |i: usize, o: usize| Conv2dConfig::new([i, o], [1, 1]).init(device);
        let change_stem = change.filter(|c| c.stem > 0).map(|c| ChangeStem {
            hidden: pixelwise(if c.magnitude { 6 } else { 3 }, c.stem),
            out: pixelwise(c.stem, c.stem),
            proj: Conv2dConfig::new([c.stem, dim], [patch.1, patch.0])
                .with_stride([patch.1, patch.0])
                .init(device),
        });
        PatchEmbed {
            proj: conv(),
            delta_proj: change.map(|_| conv()),
            delta_magnitude_proj: change.filter(|c| c.magnitude).map(|_| conv()),
            change_stem,
            pos_space: init([1, 1, dim, grid.1, grid.0]),
            pos_time: init([1, frames, dim, 1, 1]),
            change_gain: change.map_or(4.0, |c| c.gain),
        }
    }

    /// x: `[B, T, 3, H, W]` in [0, 1] -> `[B, T, C, Gh, Gw]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = x.dims();
        // Centre and scale pixels to about unit variance (sensor frames sit near
        // mid-grey with small contrasts; unscaled, the embedding learns slowly).
        let scaled = (x.clone() - 0.5).mul_scalar(4.0);
        let mut y = self.proj.forward(scaled.reshape([b * t, c, h, w]));
        if let Some(delta_proj) = &self.delta_proj {
            // The change since the first frame, at the same scale as the frame:
            // what GelSight processing gets by subtracting a reference frame.
            // It isolates the contact (growth in the pinch, shear and texture
            // travel in the slide) from the static gel pattern, which the
            // network would otherwise have to learn to cancel from few clips.
            let first = x.clone().narrow(1, 0, 1);
            let delta = (x - first)
                .mul_scalar(self.change_gain)
                .reshape([b * t, c, h, w]);
            if let Some(stem) = &self.change_stem {
                use burn::tensor::activation::gelu;
                let input = match &self.delta_magnitude_proj {
                    Some(_) => Tensor::cat(vec![delta.clone(), delta.clone().abs()], 1),
                    None => delta.clone(),
                };
                let pixels = gelu(stem.out.forward(gelu(stem.hidden.forward(input))));
                y = y + stem.proj.forward(pixels);
            }
            if let Some(magnitude_proj) = &self.delta_magnitude_proj {
                y = y + magnitude_proj.forward(delta.clone().abs());
            }
            y = y + delta_proj.forward(delta);
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn values(x: Tensor<5>) -> Vec<f32> {
        x.into_data().try_to_vec::<f32>().unwrap()
    }

    /// The change embedding sees only what moved: on a still clip it adds its
    /// bias alone; where a frame changed, more than its bias.
    #[test]
    fn frame_delta_adds_only_the_change() {
        let device = Device::flex();
        let change = ChangeEmbedding {
            magnitude: false,
            gain: 4.0,
            stem: 0,
        };
        let with = PatchEmbed::new(3, (8, 6), (4, 3), 5, Some(change), &device);
        let bias = values(
            with.delta_proj
                .as_ref()
                .and_then(|c| c.bias.as_ref())
                .map(|b| b.val().reshape([1, 1, 5, 1, 1]))
                .unwrap(),
        );
        let without = PatchEmbed {
            proj: with.proj.clone(),
            delta_proj: None,
            delta_magnitude_proj: None,
            change_stem: None,
            pos_space: with.pos_space.clone(),
            pos_time: with.pos_time.clone(),
            change_gain: 4.0,
        };
        let frame = Tensor::<5>::random([2, 1, 3, 6, 8], Distribution::Uniform(0.0, 1.0), &device);
        let still = frame.clone().repeat_dim(1, 3);
        let diff = values(with.forward(still.clone()) - without.forward(still.clone()));
        // [2, 3, 5, 2, 2]: channel index is (i / 4) % 5.
        for (i, d) in diff.iter().enumerate() {
            assert!((d - bias[(i / 4) % 5]).abs() < 1e-5, "{i}: {d}");
        }
        // Brighten the last frame: its tokens change beyond the bias, the first two do not.
        let moved = Tensor::cat(
            vec![still.clone().narrow(1, 0, 2), frame.add_scalar(0.2)],
            1,
        );
        let diff = values(with.forward(moved.clone()) - without.forward(moved));
        let per_frame = 5 * 4;
        for (i, d) in diff.iter().enumerate() {
            let t = (i / per_frame) % 3;
            let off = (d - bias[(i / 4) % 5]).abs();
            if t < 2 {
                assert!(off < 1e-5, "frame {t} changed by {off}");
            }
        }
        let last_off: f32 = diff
            .iter()
            .enumerate()
            .filter(|(i, _)| (i / per_frame) % 3 == 2)
            .map(|(i, d)| (d - bias[(i / 4) % 5]).abs())
            .sum();
        assert!(
            last_off > 1e-2,
            "the changed frame left no trace: {last_off}"
        );
    }
}

#[cfg(test)]
mod stem_tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The change stem sees only change: on a still clip it adds the same
    /// vector to every token of every frame; where one pixel changes, only
    /// that pixel's patch and frame move.
    #[test]
    fn change_stem_responds_only_where_pixels_changed() {
        let device = Device::flex();
        let change = ChangeEmbedding {
            magnitude: true,
            gain: 4.0,
            stem: 4,
        };
        let with = PatchEmbed::new(3, (8, 6), (4, 3), 5, Some(change), &device);
        let without = PatchEmbed {
            change_stem: None,
            ..with.clone()
        };
        let frame = Tensor::<5>::random([1, 1, 3, 6, 8], Distribution::Uniform(0.0, 1.0), &device);
        let still = frame.clone().repeat_dim(1, 3);
        let d: Vec<f32> = (with.forward(still.clone()) - without.forward(still.clone()))
            .into_data()
            .try_to_vec()
            .unwrap();
        // [1, 3, 5, 2, 2]: every token of a channel gets the same offset.
        for (i, v) in d.iter().enumerate() {
            let c = (i / 4) % 5;
            assert!(
                (v - d[c * 4]).abs() < 1e-5,
                "token {i}: {v} vs {}",
                d[c * 4]
            );
        }
        // Change one pixel of the last frame (row 0, column 0: patch (0, 0)).
        let mut values: Vec<f32> = still.clone().into_data().try_to_vec().unwrap();
        let last = 2 * 3 * 6 * 8;
        values[last] = 1.0 - values[last];
        let moved = Tensor::<5>::from_data(
            burn::tensor::TensorData::new(values, [1, 3, 3, 6, 8]),
            &device,
        );
        let e: Vec<f32> = (with.forward(moved.clone()) - without.forward(moved))
            .into_data()
            .try_to_vec()
            .unwrap();
        for (i, (a, b)) in d.iter().zip(&e).enumerate() {
            let (frame, token) = (i / 20, i % 4);
            if frame < 2 || token != 0 {
                assert!((a - b).abs() < 1e-5, "value {i} moved");
            }
        }
        let patch0: f32 = (0..5).map(|c| (d[40 + c * 4] - e[40 + c * 4]).abs()).sum();
        assert!(patch0 > 1e-4, "the changed pixel left no trace");
    }
}
