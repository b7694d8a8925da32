//! Preprocessing a model asks for: stream alignment onto one time grid,
//! resizing, normalisation into channel-first float clips, and the training
//! augmentations. Everything here works on host memory; no deep-learning
//! dependency.

pub mod align;
pub mod augment;
pub mod entropy;
pub mod resize;

pub use align::{clip_indices, nearest_indices, phase_window, reachable_range, window_of, Window};
pub use augment::{Augment, ClipAugment, SeriesAugment};
pub use entropy::{AdaptiveMedian, EntropyGrade, SampleEntropy};
pub use resize::resize_rgb;

/// Converts `[H, W, 3]` u8 frames to a `[3, H, W]` float plane in [0, 1],
/// appended to `out`.
pub fn to_chw(rgb: &[u8], w: usize, h: usize, out: &mut Vec<f32>) {
    let start = out.len();
    out.resize(start + 3 * w * h, 0.0);
    let plane = w * h;
    for (k, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[start + c * plane + k] = px[c] as f32 / 255.0;
        }
    }
}
