//! Patch embedding and patch merging of clip features.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor};

/// How a clip's change since its first frame is embedded beside each frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChangeEmbedding {
    /// Also embed `|x_t - x_0|`.
    pub magnitude: bool,
    /// With `magnitude`, embed it saturated, `tanh(|g (x_t - x_0)|)`: each
    /// pixel then counts about 1 once it has changed by more than `1/g`, so
    /// a patch's embedding weighs how many of its pixels changed (the
    /// contact area GelSight processing gets by thresholding the difference
    /// image) rather than by how much.
    pub saturate: bool,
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
    /// [`ChangeEmbedding::saturate`].
    #[module(skip)]
    pub saturate_magnitude: bool,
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
            saturate_magnitude: change.is_some_and(|c| c.saturate),
        }
    }

    /// The embedded magnitude of a change already scaled by the gain:
    /// `|delta|`, or `tanh |delta|` when saturated.
    fn magnitude<const D: usize>(&self, delta: Tensor<D>) -> Tensor<D> {
        match self.saturate_magnitude {
            true => delta.abs().tanh(),
            false => delta.abs(),
        }
    }

    /// x: `[B, T, 3, H, W]` in [0, 1] -> `[B, T, C, Gh, Gw]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let y = match &self.change_stem {
            Some(_) => self.embed_pixels(x),
            None => self.embed_rows(x),
        };
        y + self.pos_space.val() + self.pos_time.val()
    }

    /// The embeddings as written, before positions: each input prepared in
    /// pixels (the frame scaled, its change, the magnitude), cut into patch
    /// rows and embedded in one matmul. `[B, T, 3, H, W]` -> `[B, T, C, Gh, Gw]`.
    fn embed_pixels(&self, x: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = x.dims();
        // Centre and scale pixels to about unit variance (sensor frames sit near
        // mid-grey with small contrasts; unscaled, the embedding learns slowly).
        let scaled = (x.clone() - 0.5).mul_scalar(FRAME_SCALE);
        let mut inputs = vec![scaled.reshape([b * t, c, h, w])];
        let mut convs = vec![&self.proj];
        let mut stem_out = None;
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
                let input = match &self.delta_magnitude_proj {
                    Some(_) => Tensor::cat(vec![delta.clone(), self.magnitude(delta.clone())], 1),
                    None => delta.clone(),
                };
                use super::conv::conv2d_gelu;
                let pixels = conv2d_gelu(&stem.out, conv2d_gelu(&stem.hidden, input));
                stem_out = Some(patch_linear(vec![pixels], &[&stem.proj]));
            }
            if let Some(magnitude_proj) = &self.delta_magnitude_proj {
                inputs.push(self.magnitude(delta.clone()));
                convs.push(magnitude_proj);
            }
            inputs.push(delta);
            convs.push(delta_proj);
        }
        // One matmul for frame, change and magnitude: the three patch
        // embeddings are one linear map of the stacked channels.
        let mut y = patch_linear(inputs, &convs);
        if let Some(s) = stem_out {
            y = y + s;
        }
        let [_, d, gh, gw] = y.dims();
        y.reshape([b, t, d, gh, gw])
    }

    /// The same function as [`embed_pixels`](Self::embed_pixels) without a
    /// stem, with the per-pixel preparation folded into the weights: the
    /// clip is cut into patch rows `R` once, and since cutting commutes with
    /// per-pixel affine maps,
    /// `W_f rows(s (x - 1/2)) + W_d rows(g (x - x_0)) = (s W_f + g W_d) R - g W_d R_0 - (s/2) W_f 1`,
    /// where `R_0` (the first frame's rows) is embedded once per clip, not
    /// once per frame; the magnitude `|g (R - R_0)| = |g| |R - R_0|` is the
    /// only per-pixel pass left. Two matmuls of the frame's width (and one of
    /// the first frames') instead of one of three times it, one patch cut
    /// instead of three, no stacking. The frame and its first frame are
    /// embedded apart and subtracted, so the change's rounding error scales
    /// with the frames' size rather than the change's (about 1e-6 relative,
    /// the order of the matmuls' own rounding).
    fn embed_rows(&self, x: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = x.dims();
        let [out, _, kh, kw] = self.proj.weight.dims();
        let (rows, [gh, gw]) = patch_rows(x.reshape([b * t, c, h, w]), kh, kw); // [B*T*G, K]
        let (g, k) = (gh * gw, rows.dims()[1]);
        let flat = |conv: &Conv2d| conv.weight.val().reshape([out, k]);
        let frame = flat(&self.proj);
        // s W_f x - (s/2) W_f 1 + the biases: a shift per output channel.
        let mut shift = frame
            .clone()
            .sum_dim(1)
            .reshape([out])
            .mul_scalar(-0.5 * FRAME_SCALE);
        let weight = frame.mul_scalar(FRAME_SCALE);
        for conv in [
            Some(&self.proj),
            self.delta_proj.as_ref(),
            self.delta_magnitude_proj.as_ref(),
        ]
        .into_iter()
        .flatten()
        {
            if let Some(bias) = &conv.bias {
                shift = shift + bias.val();
            }
        }
        let Some(delta_proj) = &self.delta_proj else {
            let y = rows.matmul(weight.transpose()) + shift.reshape([1, out]); // [B*T*G, C]
            return y
                .reshape([b * t, g, out])
                .swap_dims(1, 2)
                .reshape([b, t, out, gh, gw]);
        };
        let change = flat(delta_proj).mul_scalar(self.change_gain);
        let per_clip = rows.clone().reshape([b, t, g, k]);
        let first = per_clip.clone().narrow(1, 0, 1); // [B, 1, G, K]
        let mut y = rows
            .matmul((weight + change.clone()).transpose())
            .reshape([b, t, g, out])
            - first
                .clone()
                .reshape([b * g, k])
                .matmul(change.transpose())
                .reshape([b, 1, g, out]);
        if let Some(magnitude_proj) = &self.delta_magnitude_proj {
            let moved = (per_clip - first).abs().reshape([b * t * g, k]);
            let embedded = if self.saturate_magnitude {
                let saturated = moved.mul_scalar(self.change_gain.abs()).tanh();
                saturated.matmul(flat(magnitude_proj).transpose())
            } else {
                let magnitude = flat(magnitude_proj).mul_scalar(self.change_gain.abs());
                moved.matmul(magnitude.transpose())
            };
            y = y + embedded.reshape([b, t, g, out]);
        }
        (y + shift.reshape([1, 1, 1, out]))
            .swap_dims(2, 3)
            .reshape([b, t, out, gh, gw])
    }
}

/// Frames enter the patch embedding as `FRAME_SCALE * (x - 1/2)`: about unit
/// spread for pixels in [0, 1] near mid-grey.
const FRAME_SCALE: f32 = 4.0;

/// `x` `[N, C, H, W]` cut into non-overlapping `(kh, kw)` patches, one row
/// each: `[N * Gh * Gw, C * kh * kw]`, rows in grid order (row-major), each
/// row ordered (channel, patch row, patch column) as a Conv2d weight
/// `[O, C, kh, kw]` is. Pixels beyond the last whole patch are dropped, as a
/// convolution with stride = kernel drops them.
pub fn patch_rows(x: Tensor<4>, kh: usize, kw: usize) -> (Tensor<2>, [usize; 2]) {
    let [_, _, h, w] = x.dims();
    match super::patchify::patch_rows_op(&x, kh, kw) {
        Some(rows) => (rows, [h / kh, w / kw]),
        None => patch_rows_by_reshape(x, kh, kw),
    }
}

/// [`patch_rows`] as tensor ops (any backend).
pub(crate) fn patch_rows_by_reshape(x: Tensor<4>, kh: usize, kw: usize) -> (Tensor<2>, [usize; 2]) {
    let [n, c, h, w] = x.dims();
    let (gh, gw) = (h / kh, w / kw);
    let x = if (gh * kh, gw * kw) == (h, w) {
        x
    } else {
        x.narrow(2, 0, gh * kh).narrow(3, 0, gw * kw)
    };
    let rows = x
        .reshape([n, c, gh, kh, gw, kw])
        .permute([0, 2, 4, 1, 3, 5])
        .reshape([n * gh * gw, c * kh * kw]);
    (rows, [gh, gw])
}

/// `sum_i convs[i](inputs[i])` for unpadded convolutions whose stride equals
/// their kernel (patch embeddings), as one matmul of patch rows: the same
/// numbers as the convolutions, without their im2col and without a
/// convolution's weight-gradient pass, which on the CPU backend costs a
/// direct convolution with a kernel the size of the output. Inputs `[N, C_i,
/// H, W]`, all convs of one kernel and output width -> `[N, O, Gh, Gw]`.
pub fn patch_linear(inputs: Vec<Tensor<4>>, convs: &[&Conv2d]) -> Tensor<4> {
    let n = inputs[0].dims()[0];
    let [out, _, kh, kw] = convs[0].weight.val().dims();
    let mut rows = Vec::with_capacity(inputs.len());
    let mut grid = [0, 0];
    for x in inputs {
        let (r, g) = patch_rows(x, kh, kw);
        rows.push(r);
        grid = g;
    }
    let rows = if rows.len() == 1 {
        rows.remove(0)
    } else {
        Tensor::cat(rows, 1)
    };
    let weights: Vec<Tensor<2>> = convs
        .iter()
        .map(|conv| {
            let [o, c, a, b] = conv.weight.val().dims();
            conv.weight.val().reshape([o, c * a * b])
        })
        .collect();
    // [N*G, K] x [K, O] -> [N*G, O].
    let mut y = rows.matmul(Tensor::cat(weights, 1).transpose());
    // The biases summed first: one pass over the output, not one per conv.
    let bias = convs
        .iter()
        .filter_map(|conv| conv.bias.as_ref().map(|b| b.val()))
        .reduce(|a, b| a + b);
    if let Some(bias) = bias {
        y = y + bias.reshape([1, out]);
    }
    let [gh, gw] = grid;
    // [N, G, O] -> [N, O, Gh, Gw].
    y.reshape([n, gh * gw, out])
        .swap_dims(1, 2)
        .reshape([n, out, gh, gw])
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
        // Zero padding at the bottom / right, then 2x2 patches as one matmul.
        let x = x
            .reshape([b * t, c, h, w])
            .pad((0, w % 2, 0, h % 2), PadMode::Constant(0.0));
        let y = patch_linear(vec![x], &[&self.conv]);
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
            saturate: false,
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
            saturate_magnitude: false,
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
mod fold_tests {
    use super::*;
    use burn::tensor::Distribution;

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    /// The folded embedding computes the pixel path's function, with and
    /// without the change and its magnitude, for a negative gain and for
    /// frames whose size leaves pixels beyond the last patch; under autodiff
    /// every weight's and bias's gradient is the pixel path's.
    #[test]
    fn folded_embedding_equals_the_pixel_path_in_value_and_gradient() {
        let device = Device::flex();
        device.seed(3);
        let cases = [
            None,
            Some((false, false, 4.0)),
            Some((true, false, 16.0)),
            Some((true, false, -2.5)),
            Some((true, true, 16.0)),
            Some((true, true, -2.5)),
        ];
        for case in cases {
            let change = case.map(|(magnitude, saturate, gain)| ChangeEmbedding {
                magnitude,
                saturate,
                gain,
                stem: 0,
            });
            let embed = PatchEmbed::new(3, (11, 7), (4, 3), 6, change, &device);
            let x = Tensor::<5>::random([2, 3, 3, 7, 11], Distribution::Uniform(0.0, 1.0), &device);
            let diff = max_diff(embed.embed_rows(x.clone()), embed.embed_pixels(x));
            assert!(diff < 1e-5, "{case:?}: {diff}");
        }
        let ad = device.autodiff();
        for saturate in [false, true] {
            folded_gradients_equal_the_pixel_paths(saturate, &ad);
        }
    }

    fn folded_gradients_equal_the_pixel_paths(saturate: bool, ad: &Device) {
        let change = ChangeEmbedding {
            magnitude: true,
            saturate,
            gain: 16.0,
            stem: 0,
        };
        let embed = PatchEmbed::new(3, (8, 6), (4, 3), 5, Some(change), ad);
        let x = Tensor::<5>::random([2, 3, 3, 6, 8], Distribution::Uniform(0.0, 1.0), ad);
        // A loss that weighs every output differently.
        let probe = Tensor::<5>::random([2, 3, 5, 2, 2], Distribution::Normal(0.0, 1.0), ad);
        let grads = |y: Tensor<5>| (y * probe.clone()).sum().backward();
        let (folded, pixels) = (
            grads(embed.embed_rows(x.clone())),
            grads(embed.embed_pixels(x)),
        );
        let convs = [
            &embed.proj,
            embed.delta_proj.as_ref().unwrap(),
            embed.delta_magnitude_proj.as_ref().unwrap(),
        ];
        for conv in convs {
            let w = &conv.weight;
            let (a, b) = (w.grad(&folded).unwrap(), w.grad(&pixels).unwrap());
            let scale = b.clone().abs().max().into_scalar::<f32>();
            assert!(scale > 0.0);
            assert!(
                max_diff(a, b) < 1e-4 * scale.max(1.0),
                "weight gradient ({saturate})"
            );
            let bias = conv.bias.as_ref().unwrap();
            let (a, b) = (bias.grad(&folded).unwrap(), bias.grad(&pixels).unwrap());
            assert!(max_diff(a, b) < 1e-4, "bias gradient ({saturate})");
        }
    }

    /// With only the magnitude's weights (all ones), a patch's output is
    /// the sum over its pixels of `|g delta|`, or of `tanh |g delta|` when
    /// saturated: 4 pixels changed by 0.25 and 2 by 0.5 give the same
    /// linear sum (16 at g = 16), but the saturated one counts pixels:
    /// 4 tanh 4 against 2 tanh 8.
    #[test]
    fn a_saturated_magnitude_counts_changed_pixels() {
        let device = Device::flex();
        let patch_output = |saturate: bool, pixels: usize, by: f32| {
            let change = ChangeEmbedding {
                magnitude: true,
                saturate,
                gain: 16.0,
                stem: 0,
            };
            let mut embed = PatchEmbed::new(2, (4, 3), (4, 3), 1, Some(change), &device);
            let zero = |c: &Conv2d| {
                let mut c = c.clone();
                c.weight = Param::from_tensor(c.weight.val().zeros_like());
                c.bias = c.bias.map(|b| Param::from_tensor(b.val().zeros_like()));
                c
            };
            embed.proj = zero(&embed.proj);
            embed.delta_proj = embed.delta_proj.as_ref().map(zero);
            let magnitude = zero(embed.delta_magnitude_proj.as_ref().unwrap());
            embed.delta_magnitude_proj = Some(Conv2d {
                weight: Param::from_tensor(magnitude.weight.val().ones_like()),
                ..magnitude
            });
            // Two frames of 4 x 3 pixels (one patch), the second with
            // `pixels` of its first channel raised by `by`.
            let mut values = vec![0.5f32; 2 * 3 * 12];
            for v in &mut values[36..36 + pixels] {
                *v += by;
            }
            let x = Tensor::<5>::from_data(
                burn::tensor::TensorData::new(values, [1, 2, 3, 3, 4]),
                &device,
            );
            let y = crate::models::fit_test::values(embed.embed_rows(x.clone()));
            let reference = crate::models::fit_test::values(embed.embed_pixels(x));
            assert!((y[1] - reference[1]).abs() < 1e-5);
            (y[0], y[1])
        };
        for saturate in [false, true] {
            let (still, moved) = patch_output(saturate, 0, 0.0);
            assert!(still.abs() < 1e-6 && moved.abs() < 1e-6);
        }
        let linear = (
            patch_output(false, 4, 0.25).1,
            patch_output(false, 2, 0.5).1,
        );
        assert!(
            (linear.0 - 16.0).abs() < 1e-4 && (linear.1 - 16.0).abs() < 1e-4,
            "{linear:?}"
        );
        let counted = (patch_output(true, 4, 0.25).1, patch_output(true, 2, 0.5).1);
        let expected = (4.0 * 4f32.tanh(), 2.0 * 8f32.tanh());
        assert!((counted.0 - expected.0).abs() < 1e-4, "{counted:?}");
        assert!((counted.1 - expected.1).abs() < 1e-4, "{counted:?}");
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
        // Seeded: the trace of one pixel depends on the stem's random weights,
        // which must not be whatever state the other tests leave.
        device.seed(0);
        let change = ChangeEmbedding {
            magnitude: true,
            saturate: false,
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

#[cfg(test)]
mod matmul_tests {
    use super::*;
    use burn::optim::GradientsParams;
    use burn::tensor::Distribution;

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    /// The patch embedding as one matmul gives the convolutions' values and
    /// the same gradients for input and every weight, on a frame whose size
    /// is not a whole number of patches.
    #[test]
    fn patch_embedding_matmul_equals_its_convolutions() {
        let device = Device::flex().autodiff();
        let change = ChangeEmbedding {
            magnitude: true,
            saturate: false,
            gain: 4.0,
            stem: 0,
        };
        let m = PatchEmbed::new(3, (10, 7), (4, 3), 5, Some(change), &device);
        let x = Tensor::<5>::random([2, 3, 3, 7, 10], Distribution::Uniform(0.0, 1.0), &device)
            .require_grad();
        let fused = m.forward(x.clone());
        // The convolution path, written out.
        let [b, t, c, h, w] = x.dims();
        let scaled = (x.clone() - 0.5).mul_scalar(4.0).reshape([b * t, c, h, w]);
        let delta = (x.clone() - x.clone().narrow(1, 0, 1))
            .mul_scalar(4.0)
            .reshape([b * t, c, h, w]);
        let dm = m.delta_magnitude_proj.as_ref().unwrap();
        let dp = m.delta_proj.as_ref().unwrap();
        let conv = m.proj.forward(scaled) + dm.forward(delta.clone().abs()) + dp.forward(delta);
        let conv = conv.reshape([b, t, 5, 2, 2]) + m.pos_space.val() + m.pos_time.val();
        assert_eq!(fused.dims(), [2, 3, 5, 2, 2]);
        assert!(max_diff(fused.clone(), conv.clone()) < 1e-4);
        let weights = Tensor::<5>::random(fused.dims(), Distribution::Normal(0.0, 1.0), &device);
        let gf = (fused * weights.clone()).sum().backward();
        let gc = (conv * weights).sum().backward();
        let (pf, pc) = (
            GradientsParams::from_grads(gf, &m),
            GradientsParams::from_grads(gc, &m),
        );
        for conv in [&m.proj, dm, dp] {
            let (a, b) = (
                pf.get::<4>(conv.weight.id).unwrap(),
                pc.get::<4>(conv.weight.id).unwrap(),
            );
            let scale = b.clone().abs().max().into_scalar::<f32>();
            assert!(scale > 0.0);
            assert!(max_diff(a, b) < 1e-4 * scale.max(1.0));
            let id = conv.bias.as_ref().unwrap().id;
            assert!(max_diff(pf.get::<1>(id).unwrap(), pc.get::<1>(id).unwrap()) < 1e-3);
        }
    }

    /// Merging an odd grid pads at the bottom / right exactly as the padded
    /// 2x2 convolution does, in value and in the input's gradient.
    #[test]
    fn patch_merge_matmul_equals_the_padded_convolution() {
        let device = Device::flex().autodiff();
        let merge = PatchMerge::new(4, 6, (5, 3), &device);
        let x = Tensor::<5>::random([2, 2, 4, 3, 5], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let fused = merge.forward(x.clone());
        assert_eq!(fused.dims(), [2, 2, 6, 2, 3]);
        let conv = merge
            .conv
            .forward(x.clone().reshape([4, 4, 3, 5]))
            .reshape([2, 2, 6, 2, 3]);
        assert!(max_diff(fused.clone(), conv.clone()) < 1e-5);
        let gf = fused.sum().backward();
        let gc = conv.sum().backward();
        let (a, b) = (x.grad(&gf).unwrap(), x.grad(&gc).unwrap());
        assert!(max_diff(a, b) < 1e-5);
    }
}
