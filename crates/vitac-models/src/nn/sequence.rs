//! Blocks of sequence models over per-step features: a per-frame CNN for
//! image streams, sinusoidal positions, and each sample's last real step of
//! an end-padded batch.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};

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
        let [b, l, ch, h, w] = clip.dims();
        let frames = clip.reshape([b * l, ch, h * w]);
        // Standardise each frame's channels: no sensor's background or gain assumed.
        let mean = frames.clone().mean_dim(2); // [BL, 3, 1]
        let centred = frames - mean;
        let std = centred
            .clone()
            .powi_scalar(2)
            .mean_dim(2)
            .sqrt()
            .add_scalar(1e-3);
        let mut x = (centred / std).reshape([b * l, ch, h, w]);
        for conv in &self.convs {
            x = gelu(conv.forward(x));
        }
        let [_, d, gh, gw] = x.dims();
        x.reshape([b * l, d, gh * gw])
            .mean_dim(2)
            .reshape([b, l, d])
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
