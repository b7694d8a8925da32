//! Blocks of sequence models over per-step features: a per-frame CNN for
//! image streams and the cache of its features while it is frozen,
//! sinusoidal positions, and each sample's last real step of an end-padded
//! batch.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use burn::backend::flex::FlexTensor;
use burn::backend::Flex;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::{DType, Device, Int, Tensor, TensorData};

use crate::cpu::dense;

/// Per-frame CNN: three 3x3 stride-2 convolutions (c, 2c, 4c) with GELU,
/// then a global average: `[N, 3, H, W]` -> `[N, 4c]`.
#[derive(Module, Debug)]
pub struct FrameCnn {
    pub convs: Vec<Conv2d>,
}

impl FrameCnn {
    pub fn new(c: usize, device: &Device) -> Self {
        let conv = |i: usize, o: usize| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        FrameCnn {
            convs: vec![conv(3, c), conv(c, 2 * c), conv(2 * c, 4 * c)],
        }
    }

    /// clip `[B, L, 3, H, W]` in [0, 1] -> `[B, L, 4c]`.
    pub fn forward(&self, clip: Tensor<5>) -> Tensor<3> {
        let [b, l, ..] = clip.dims();
        Self::pool(self.maps(clip), b, l)
    }

    /// The last convolution's maps `[B*L, 4c, h, w]` (frame-major), before the global average.
    pub fn maps(&self, clip: Tensor<5>) -> Tensor<4> {
        let [b, l, ch, h, w] = clip.dims();
        let frames = clip.reshape([b * l, ch, h * w]);
        let x = standardise(frames).reshape([b * l, ch, h, w]);
        super::conv::conv2d_gelu_chain(&self.convs, x)
    }

    /// [`maps`](Self::maps) of `b` clips of `l` frames -> `[B, L, 4c]`.
    pub fn pool(maps: Tensor<4>, b: usize, l: usize) -> Tensor<3> {
        let [_, d, gh, gw] = maps.dims();
        maps.reshape([b * l, d, gh * gw])
            .mean_dim(2)
            .reshape([b, l, d])
    }
}

/// Each frame's channels standardised, `(x - mean) / (std + 1e-3)` over
/// the pixels of `planes` `[N, C, P]`: no sensor's background or gain
/// assumed. At inference one pass a plane for each moment and one for the
/// values (Burn's ops made seven passes over the clip); in training the ops
/// themselves, whose gradients Burn has.
pub fn standardise(planes: Tensor<3>) -> Tensor<3> {
    if planes.dtype() == DType::F32 {
        if let Ok(plain) = planes.clone().try_into_primitive::<Flex>() {
            return Tensor::from_primitive::<Flex>(standardise_flex(&plain));
        }
    }
    let mean = planes.clone().mean_dim(2); // [N, C, 1]
    let centred = planes - mean;
    let std = centred
        .clone()
        .powi_scalar(2)
        .mean_dim(2)
        .sqrt()
        .add_scalar(STD_FLOOR);
    centred / std
}

/// Added to each plane's standard deviation: a flat plane stays finite.
const STD_FLOOR: f32 = 1e-3;

fn standardise_flex(planes: &FlexTensor) -> FlexTensor {
    let planes = dense(planes);
    let shape = planes.layout().shape().clone();
    let pixels = shape[2];
    let values = planes.storage::<f32>();
    let mut out = Vec::with_capacity(values.len());
    if pixels > 0 {
        for plane in values.chunks_exact(pixels) {
            let mean = lane_sum(plane, |v| v) / pixels as f32;
            let var = lane_sum(plane, |v| (v - mean) * (v - mean)) / pixels as f32;
            let scale = 1.0 / (var.sqrt() + STD_FLOOR);
            out.extend(plane.iter().map(|v| (v - mean) * scale));
        }
    }
    FlexTensor::from_data(TensorData::new(out, shape))
}

/// `sum f(v)` over `values` in 16 running sums (a strict left-to-right f32
/// sum does not vectorise: one add's latency a value).
fn lane_sum(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let (chunks, rest) = values.as_chunks::<16>();
    let mut lanes = [0.0f32; 16];
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f(v);
        }
    }
    lanes.iter().sum::<f32>() + rest.iter().map(|&v| f(v)).sum::<f32>()
}

/// The features of a frozen [`FrameCnn`] by sample key (`Inputs::keys`):
/// each frame goes through the CNN once while the CNN keeps its weights,
/// however many overlapping windows and epochs read it. Clones share the
/// cache (the engine's validation copy reads what training computed); a
/// model holds one only while its CNN is frozen, and a cache is only kept
/// for the weights it was filled with (`fits`: a stage that copies or loads
/// weights into the CNN starts a new one).
#[derive(Debug, Clone, Default)]
pub struct FrameCache {
    features: Arc<Mutex<HashMap<u64, Vec<f32>>>>,
    computed: Arc<AtomicUsize>,
    /// Bits of the weights' sums and sums of squares when the cache began.
    weights: Vec<u64>,
}

/// Sums and sums of squares of every parameter of `cnn`, as bits: equal for
/// equal weights, and changed by any realistic change of them.
fn signature(cnn: &FrameCnn) -> Vec<u64> {
    let mut sig = Vec::new();
    for conv in &cnn.convs {
        let mut tensors = vec![conv.weight.val().reshape([-1])];
        if let Some(b) = &conv.bias {
            tensors.push(b.val());
        }
        for t in tensors {
            let sum = t.clone().sum().into_scalar::<f32>() as f64;
            let squares = t.powi_scalar(2).sum().into_scalar::<f32>() as f64;
            sig.extend([sum.to_bits(), squares.to_bits()]);
        }
    }
    sig
}

impl FrameCache {
    /// An empty cache for `cnn`'s current weights.
    pub fn for_weights(cnn: &FrameCnn) -> Self {
        FrameCache {
            weights: signature(cnn),
            ..Default::default()
        }
    }

    /// Whether the cache was filled with `cnn`'s current weights.
    pub fn fits(&self, cnn: &FrameCnn) -> bool {
        self.weights == signature(cnn)
    }

    /// clip `[B, L, 3, H, W]` with keys `[B * L]` -> `[B, L, F]`: cached rows,
    /// the CNN on the frames not seen yet, zeros at padding (keys `None`).
    pub fn forward(&self, cnn: &FrameCnn, clip: Tensor<5>, keys: &[Option<u64>]) -> Tensor<3> {
        let [b, l, ch, h, w] = clip.dims();
        let device = clip.device();
        // A poisoned lock only means another thread panicked mid-insert;
        // every entry it holds is complete.
        let mut cache = self.features.lock().unwrap_or_else(|e| e.into_inner());
        let mut missing: Vec<usize> = Vec::new();
        for (i, key) in keys.iter().enumerate() {
            if let Some(k) = key {
                if !cache.contains_key(k) && !missing.iter().any(|&j| keys[j] == Some(*k)) {
                    missing.push(i);
                }
            }
        }
        if !missing.is_empty() {
            let m = missing.len();
            let index: Vec<i64> = missing.iter().map(|&i| i as i64).collect();
            let index = Tensor::<1, Int>::from_data(TensorData::new(index, [m]), &device);
            let frames = clip.reshape([b * l, ch, h, w]).select(0, index);
            let rows = cnn
                .forward(frames.reshape([1, m, ch, h, w]))
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default();
            let f = rows.len() / m;
            for (j, &i) in missing.iter().enumerate() {
                if let Some(k) = keys[i] {
                    cache.insert(k, rows[j * f..(j + 1) * f].to_vec());
                }
            }
            self.computed.fetch_add(m, Ordering::Relaxed);
        }
        let f = keys
            .iter()
            .flatten()
            .find_map(|k| cache.get(k).map(|v| v.len()))
            .unwrap_or(0);
        let mut out = Vec::with_capacity(b * l * f);
        for key in keys {
            match key.and_then(|k| cache.get(&k)) {
                Some(row) => out.extend_from_slice(row),
                None => out.extend(std::iter::repeat_n(0.0, f)),
            }
        }
        Tensor::from_data(TensorData::new(out, [b, l, f]), &device)
    }

    /// Frames the CNN has computed through this cache.
    pub fn frames_computed(&self) -> usize {
        self.computed.load(Ordering::Relaxed)
    }
}

/// `[1, L, d]` sinusoidal positions (Vaswani et al. 2017).
pub fn positions(l: usize, d: usize, device: &Device) -> Tensor<3> {
    let mut v = vec![0f32; l * d];
    for p in 0..l {
        for i in 0..d {
            let rate = 1.0 / 10000f32.powf((2 * (i / 2)) as f32 / d as f32);
            let a = p as f32 * rate;
            v[p * d + i] = if i % 2 == 0 { a.sin() } else { a.cos() };
        }
    }
    Tensor::<1>::from_floats(v.as_slice(), device).reshape([1, l, d])
}

/// Each sample's last real step: x `[B, L, d]`, mask `[B, L]` -> `[B, d]`.
pub fn last_step(x: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<2> {
    let [b, l, d] = x.dims();
    match mask {
        // One step, or no mask: the last position.
        _ if l == 1 => x.reshape([b, d]),
        None => x.narrow(1, l - 1, 1).reshape([b, d]),
        Some(m) => {
            // 1 where the mask steps down from 1 to 0 (or ends): the last real step.
            let next = Tensor::cat(
                vec![
                    m.clone().narrow(1, 1, l - 1),
                    Tensor::zeros([b, 1], &m.device()),
                ],
                1,
            );
            let pick = (m * (next.neg().add_scalar(1.0))).reshape([b, l, 1]);
            (x * pick).sum_dim(1).reshape([b, d])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::tensor::Distribution;

    /// The inference pass equals the ops of the training path: planes of
    /// another scale and offset each, one constant (std 0: the floor).
    #[test]
    fn standardise_equals_the_ops() {
        let device = Device::flex();
        device.seed(3);
        let x = Tensor::<3>::random([4, 3, 1000], Distribution::Normal(0.0, 1.0), &device);
        let scale = Tensor::<3>::from_floats([[[0.5], [3.0], [0.0]]], &device);
        let x = x * scale + 2.0;
        let ours = values(standardise(x.clone()));
        let ad = device.autodiff();
        let tracked = Tensor::<3>::from_data(x.into_data(), &ad);
        assert!(tracked.clone().try_into_primitive::<Flex>().is_err());
        let ops = values(standardise(tracked));
        for (i, (p, q)) in ours.iter().zip(&ops).enumerate() {
            assert!((p - q).abs() < 1e-4, "at {i}: {p} vs {q}");
        }
        // A standardised plane has mean 0 and std 1 (1 / (1 + 1e-3 / std) with the floor).
        let plane = &ours[..1000];
        let mean = plane.iter().sum::<f32>() / 1000.0;
        let var = plane.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 1000.0;
        assert!(
            mean.abs() < 1e-5 && (var.sqrt() - 1.0).abs() < 3e-3,
            "{mean} {var}"
        );
        assert!(ours[2000..3000].iter().all(|&v| v == 0.0));
    }
}
