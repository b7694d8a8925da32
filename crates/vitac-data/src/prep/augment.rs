//! Training augmentations of STR-CMFNet's list (random horizontal flip,
//! colour jitter, Gaussian blur), with physics in mind:
//! - never a vertical flip: gravity has a direction, and slip is downward;
//! - one draw per clip, applied to every frame;
//! - the flip mirrors the camera only: a GelSight / DIGIT's lights are fixed
//!   (red from one side, green and blue from above and below on a GelSight),
//!   so a mirrored tactile frame shades every dent from a side no light
//!   shines from, an image no sensor makes, and no channel swap can mend it;
//!   `flip_tactile` flips both for comparison;
//! - on GelSight / DIGIT images only brightness, contrast and noise: hue or
//!   saturation changes would scramble the colour-coded surface normals.

use crate::rng::Rng;

/// Augmentation strengths.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    pub flip_prob: f64,
    /// Max relative brightness / contrast / saturation change of camera frames.
    pub camera_jitter: f32,
    /// Max hue rotation of camera frames, radians.
    pub camera_hue: f32,
    pub blur_prob: f64,
    /// Max Gaussian blur sigma, pixels.
    pub blur_sigma: f32,
    /// Max relative brightness / contrast change of tactile frames.
    pub tactile_jitter: f32,
    /// Max std dev of added tactile noise, in [0, 1] units.
    pub tactile_noise: f32,
    /// Series (taxels, force arrays, tactile images built from them): max
    /// relative gain change of a sample, applied to every channel alike.
    #[serde(default = "default_series_gain")]
    pub series_gain: f32,
    /// Max offset added to every channel, in units of the channel's
    /// training-set standard deviation (series are augmented after standardising).
    #[serde(default = "default_series_offset")]
    pub series_offset: f32,
    /// Std dev of added noise, in the same units.
    #[serde(default = "default_series_noise")]
    pub series_noise: f32,
    /// Max time shift of a series window, in samples, always earlier: a
    /// window labelled at its end must not see past it.
    #[serde(default = "default_series_shift")]
    pub series_shift: usize,
    /// Flip tactile frames with the camera. A GelSight's lights are fixed,
    /// so a flipped frame shows its shading from the wrong side (false, the
    /// default: flip the camera only, keeping tactile frames physical).
    /// Runs saved before the field existed flipped both, and load so.
    #[serde(default = "default_true")]
    pub flip_tactile: bool,
}

fn default_true() -> bool {
    true
}

fn default_series_gain() -> f32 {
    0.05
}
fn default_series_offset() -> f32 {
    0.05
}
fn default_series_noise() -> f32 {
    0.02
}
fn default_series_shift() -> usize {
    2
}

impl Default for Augment {
    fn default() -> Self {
        Augment {
            flip_prob: 0.5,
            camera_jitter: 0.2,
            camera_hue: 0.05,
            blur_prob: 0.3,
            blur_sigma: 1.0,
            tactile_jitter: 0.1,
            tactile_noise: 0.01,
            series_gain: default_series_gain(),
            series_offset: default_series_offset(),
            series_noise: default_series_noise(),
            series_shift: default_series_shift(),
            flip_tactile: false,
        }
    }
}

/// The augmentation drawn for one sample's series inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeriesAugment {
    pub gain: f32,
    pub offset: f32,
    pub noise: f32,
    /// Samples to move the window by (0 or negative: earlier samples).
    pub shift: i64,
    noise_seed: u64,
}

impl SeriesAugment {
    pub fn identity() -> Self {
        SeriesAugment {
            gain: 1.0,
            offset: 0.0,
            noise: 0.0,
            shift: 0,
            noise_seed: 0,
        }
    }

    /// Draws one sample's series augmentation (derive `rng` from (seed, epoch, index)).
    pub fn draw(a: &Augment, rng: &mut Rng) -> Self {
        let sym = |rng: &mut Rng| 2.0 * rng.uniform() as f32 - 1.0;
        SeriesAugment {
            gain: 1.0 + a.series_gain * sym(rng),
            offset: a.series_offset * sym(rng),
            noise: a.series_noise,
            shift: rng.int(-(a.series_shift as i64), 0),
            noise_seed: rng.next_u64(),
        }
    }

    /// Applies gain, offset and noise in place to standardised values.
    pub fn apply(&self, values: &mut [f32]) {
        if *self == Self::identity() {
            return;
        }
        let mut rng = Rng::stream(self.noise_seed, &[]);
        for v in values {
            *v = *v * self.gain + self.offset + self.noise * rng.normal() as f32;
        }
    }
}

/// The augmentation drawn for one clip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClipAugment {
    pub flip: bool,
    /// Whether the flip applies to tactile frames too.
    pub flip_tactile: bool,
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
    pub blur: f32,
    pub tactile_brightness: f32,
    pub tactile_contrast: f32,
    pub tactile_noise: f32,
    noise_seed: u64,
}

impl ClipAugment {
    /// No change.
    pub fn identity() -> Self {
        ClipAugment {
            flip: false,
            flip_tactile: true,
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
            blur: 0.0,
            tactile_brightness: 1.0,
            tactile_contrast: 1.0,
            tactile_noise: 0.0,
            noise_seed: 0,
        }
    }

    /// Draws one clip's augmentation from `rng` (derive it from (seed, epoch, index)).
    pub fn draw(a: &Augment, rng: &mut Rng) -> Self {
        let j = |rng: &mut Rng, s: f32| 1.0 + s * (2.0 * rng.uniform() as f32 - 1.0);
        ClipAugment {
            flip: rng.chance(a.flip_prob),
            flip_tactile: a.flip_tactile,
            brightness: j(rng, a.camera_jitter),
            contrast: j(rng, a.camera_jitter),
            saturation: j(rng, a.camera_jitter),
            hue: a.camera_hue * (2.0 * rng.uniform() as f32 - 1.0),
            blur: if rng.chance(a.blur_prob) {
                a.blur_sigma * rng.uniform() as f32
            } else {
                0.0
            },
            tactile_brightness: j(rng, a.tactile_jitter),
            tactile_contrast: j(rng, a.tactile_jitter),
            tactile_noise: a.tactile_noise * rng.uniform() as f32,
            noise_seed: rng.next_u64(),
        }
    }

    /// Augments camera frames in place: `frames` is `[T, 3, H, W]` in [0, 1].
    pub fn camera(&self, frames: &mut [f32], w: usize, h: usize) {
        let plane = w * h;
        for f in frames.chunks_exact_mut(3 * plane) {
            if self.flip {
                flip_planes(f, w, h);
            }
            if self.blur > 0.05 {
                for c in 0..3 {
                    blur_plane(&mut f[c * plane..(c + 1) * plane], w, h, self.blur);
                }
            }
            let mean: f32 = f.iter().sum::<f32>() / f.len() as f32;
            // Hue: rotate chroma about the grey axis (YIQ-style, small angles).
            let (s, c) = self.hue.sin_cos();
            for k in 0..plane {
                let (r, g, b) = (f[k], f[plane + k], f[2 * plane + k]);
                let (i, q) = (
                    0.596 * r - 0.274 * g - 0.322 * b,
                    0.211 * r - 0.523 * g + 0.312 * b,
                );
                let (i2, q2) = (
                    (i * c - q * s) * self.saturation,
                    (i * s + q * c) * self.saturation,
                );
                // Add only the change of chroma, so no change is exactly no change.
                let (di, dq) = (i2 - i, q2 - q);
                let rgb = [
                    r + 0.956 * di + 0.621 * dq,
                    g - 0.272 * di - 0.647 * dq,
                    b - 1.106 * di + 1.703 * dq,
                ];
                for ch in 0..3 {
                    let v = (rgb[ch] - mean) * self.contrast + mean;
                    f[ch * plane + k] = (v * self.brightness).clamp(0.0, 1.0);
                }
            }
        }
    }

    /// Augments tactile frames in place (`[T, 3, H, W]`): flip, brightness, contrast, noise.
    pub fn tactile(&self, frames: &mut [f32], w: usize, h: usize) {
        let plane = w * h;
        let mut rng = Rng::stream(self.noise_seed, &[]);
        for f in frames.chunks_exact_mut(3 * plane) {
            if self.flip && self.flip_tactile {
                flip_planes(f, w, h);
            }
            let mean: f32 = f.iter().sum::<f32>() / f.len() as f32;
            for v in f.iter_mut() {
                let n = if self.tactile_noise > 0.0 {
                    self.tactile_noise * rng.normal() as f32
                } else {
                    0.0
                };
                *v = (((*v - mean) * self.tactile_contrast + mean) * self.tactile_brightness + n)
                    .clamp(0.0, 1.0);
            }
        }
    }
}

/// Mirrors each of the 3 planes left-right.
fn flip_planes(f: &mut [f32], w: usize, h: usize) {
    for row in f.chunks_exact_mut(w).take(3 * h) {
        row.reverse();
    }
}

/// Separable Gaussian blur of one plane, edges clamped.
fn blur_plane(p: &mut [f32], w: usize, h: usize, sigma: f32) {
    let r = (2.5 * sigma).ceil() as i64;
    let k: Vec<f32> = (-r..=r)
        .map(|x| (-(x * x) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f32 = k.iter().sum();
    let mut tmp = vec![0f32; p.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let xx = (x as i64 + i as i64 - r).clamp(0, w as i64 - 1) as usize;
                acc += kv * p[y * w + xx];
            }
            tmp[y * w + x] = acc / norm;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let yy = (y as i64 + i as i64 - r).clamp(0, h as i64 - 1) as usize;
                acc += kv * tmp[yy * w + x];
            }
            p[y * w + x] = acc / norm;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(t: usize, w: usize, h: usize) -> Vec<f32> {
        (0..t * 3 * w * h)
            .map(|k| ((k * 13) % 97) as f32 / 97.0)
            .collect()
    }

    #[test]
    fn identity_changes_nothing_and_flip_is_horizontal_only() {
        let (w, h) = (5, 4);
        let orig = frames(2, w, h);
        let mut f = orig.clone();
        ClipAugment::identity().camera(&mut f, w, h);
        for (a, b) in f.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-5);
        }
        let mut g = orig.clone();
        ClipAugment {
            flip: true,
            ..ClipAugment::identity()
        }
        .tactile(&mut g, w, h);
        // Rows keep their order (no vertical flip), columns mirror, every frame alike.
        for fr in 0..2 {
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        let o = fr * 3 * w * h + c * w * h + y * w;
                        assert!((g[o + x] - orig[o + w - 1 - x]).abs() < 1e-6);
                    }
                }
            }
        }
    }

    #[test]
    fn with_tactile_flip_off_only_the_camera_mirrors() {
        let (w, h) = (5, 4);
        let orig = frames(2, w, h);
        let aug = ClipAugment {
            flip: true,
            flip_tactile: false,
            ..ClipAugment::identity()
        };
        let mut t = orig.clone();
        aug.tactile(&mut t, w, h);
        assert!(t.iter().zip(&orig).all(|(a, b)| (a - b).abs() < 1e-6));
        let mut c = orig.clone();
        aug.camera(&mut c, w, h);
        // Column 0 of the camera frame now holds what column w - 1 held.
        assert!((c[0] - orig[w - 1]).abs() < 1e-6 && (c[0] - orig[0]).abs() > 1e-6);
        // Drawn from the config: the flip itself is still drawn as before.
        let a = Augment {
            flip_tactile: true,
            ..Augment::default()
        };
        let drawn = ClipAugment::draw(&Augment::default(), &mut Rng::stream(1, &[2, 3]));
        let with = ClipAugment::draw(&a, &mut Rng::stream(1, &[2, 3]));
        assert!(
            !drawn.flip_tactile && with.flip_tactile,
            "the default keeps tactile frames"
        );
        assert_eq!(drawn.flip, with.flip);
    }

    #[test]
    fn tactile_augmentation_keeps_colour_ratios_camera_hue_does_not() {
        // A grey-free pixel: tactile brightness scales all channels alike (normals' code kept).
        let (w, h) = (1, 1);
        let mut t = vec![0.6, 0.3, 0.2];
        ClipAugment {
            tactile_brightness: 1.2,
            ..ClipAugment::identity()
        }
        .tactile(&mut t, w, h);
        assert!((t[0] / t[1] - 2.0).abs() < 1e-4 && (t[1] / t[2] - 1.5).abs() < 1e-4);
        let mut c = vec![0.6, 0.3, 0.2];
        ClipAugment {
            hue: 0.5,
            ..ClipAugment::identity()
        }
        .camera(&mut c, w, h);
        assert!(
            (c[0] / c[1] - 2.0).abs() > 0.05,
            "hue rotation changes channel ratios"
        );
    }

    #[test]
    fn draws_are_reproducible() {
        let a = Augment::default();
        assert_eq!(
            ClipAugment::draw(&a, &mut Rng::stream(1, &[2, 3])),
            ClipAugment::draw(&a, &mut Rng::stream(1, &[2, 3]))
        );
        assert_ne!(
            ClipAugment::draw(&a, &mut Rng::stream(1, &[2, 3])),
            ClipAugment::draw(&a, &mut Rng::stream(1, &[2, 4]))
        );
    }
}
