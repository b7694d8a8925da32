//! A ResNet image encoder to a feature map ("Deep Residual Learning for
//! Image Recognition", He et al., CVPR 2016): the 7x7 stride-2 stem, a 3x3
//! stride-2 max pool, then stages of basic blocks (two 3x3 convolutions with
//! BatchNorm and a shortcut), each stage after the first halving the grid
//! and doubling the width. [`ResNetConfig::resnet18`] is the paper's
//! ResNet-18 (2-2-2-2 blocks, widths 64-512): 224 x 224 -> 512 x 7 x 7.
//!
//! Field names follow torchvision's (`conv1`, `bn1`, blocks' `conv1`, `bn1`,
//! `conv2`, `bn2`, `downsample`), so its checkpoints map onto this module
//! by renaming stage indices; convolutions have no bias, as there.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};

use crate::nn::batch_norm::batch_norm;
use crate::nn::conv::conv2d;
use crate::nn::max_pool::max_pool2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Depth and width of a ResNet encoder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResNetConfig {
    /// Channels of the stem and the first stage; stage s has `width * 2^s`.
    pub width: usize,
    /// Basic blocks per stage.
    pub blocks: Vec<usize>,
}

impl ResNetConfig {
    /// ResNet-18 (He et al. 2016, Table 1): 2-2-2-2 blocks, 64 to 512 channels.
    pub fn resnet18() -> Self {
        ResNetConfig {
            width: 64,
            blocks: vec![2, 2, 2, 2],
        }
    }

    /// Channels of the output map.
    pub fn out_channels(&self) -> usize {
        self.width << self.blocks.len().saturating_sub(1)
    }

    /// Output grid (height, width) of an input of (height, width): the stem
    /// and the pool halve it (rounding up), so does every stage after the first.
    pub fn out_grid(&self, (h, w): (usize, usize)) -> (usize, usize) {
        let halvings = 2 + self.blocks.len().saturating_sub(1);
        let mut g = (h, w);
        for _ in 0..halvings {
            g = (g.0.div_ceil(2), g.1.div_ceil(2));
        }
        g
    }

    /// Multiply-adds x 2 of one image of (height, width).
    pub fn flops(&self, (h, w): (usize, usize)) -> f64 {
        let conv = |cin: usize, cout: usize, k: usize, g: (usize, usize)| {
            2.0 * (cin * cout * k * k * g.0 * g.1) as f64
        };
        let mut g = (h.div_ceil(2), w.div_ceil(2));
        let mut f = conv(3, self.width, 7, g);
        g = (g.0.div_ceil(2), g.1.div_ceil(2));
        let mut cin = self.width;
        for (s, &n) in self.blocks.iter().enumerate() {
            let cout = self.width << s;
            if s > 0 {
                g = (g.0.div_ceil(2), g.1.div_ceil(2));
            }
            for b in 0..n {
                let i = if b == 0 { cin } else { cout };
                f += conv(i, cout, 3, g) + conv(cout, cout, 3, g);
                if b == 0 && (s > 0 || cin != cout) {
                    f += conv(cin, cout, 1, g);
                }
            }
            cin = cout;
        }
        f
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.blocks.is_empty() || self.blocks.contains(&0) {
            return Err(format!(
                "a ResNet needs a positive width and at least one block per stage, found width {} and blocks {:?}",
                self.width, self.blocks
            ));
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> ResNet {
        let mut stages = Vec::new();
        let mut cin = self.width;
        for (s, &n) in self.blocks.iter().enumerate() {
            let cout = self.width << s;
            let stride = if s == 0 { 1 } else { 2 };
            let blocks = (0..n)
                .map(|b| match b {
                    0 => BasicBlock::new(cin, cout, stride, device),
                    _ => BasicBlock::new(cout, cout, 1, device),
                })
                .collect();
            stages.push(ResStage { blocks });
            cin = cout;
        }
        ResNet {
            conv1: conv(3, self.width, 7, 2, device),
            bn1: BatchNormConfig::new(self.width).init(device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            stages,
        }
    }
}

/// A k x k convolution without bias, padded to keep the grid at stride 1.
fn conv(cin: usize, cout: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .init(device)
}

/// The 1x1 projection of a shortcut whose width or grid changes.
#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

/// Two 3x3 convolutions and a shortcut: relu(bn2(conv2(relu(bn1(conv1 x)))) + x).
#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || cin != cout).then(|| Downsample {
            conv: conv(cin, cout, 1, stride, device),
            bn: BatchNormConfig::new(cout).init(device),
        });
        BasicBlock {
            conv1: conv(cin, cout, 3, stride, device),
            bn1: BatchNormConfig::new(cout).init(device),
            conv2: conv(cout, cout, 3, 1, device),
            bn2: BatchNormConfig::new(cout).init(device),
            downsample,
        }
    }

    /// x `[B, cin, H, W]` -> `[B, cout, H / stride, W / stride]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(batch_norm(&self.bn1, conv2d(&self.conv1, x.clone())));
        let y = batch_norm(&self.bn2, conv2d(&self.conv2, y));
        let shortcut = match &self.downsample {
            Some(d) => batch_norm(&d.bn, conv2d(&d.conv, x)),
            None => x,
        };
        relu(y + shortcut)
    }
}

#[derive(Module, Debug)]
pub struct ResStage {
    pub blocks: Vec<BasicBlock>,
}

#[derive(Module, Debug)]
pub struct ResNet {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub pool: MaxPool2d,
    pub stages: Vec<ResStage>,
}

impl ResNet {
    /// images `[B, 3, H, W]` -> feature map `[B, C, H', W']` (see
    /// [`ResNetConfig::out_grid`]).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        let x = relu(batch_norm(&self.bn1, conv2d(&self.conv1, images))); // [B, w, H/2, W/2]
        let mut x = max_pool2d(&self.pool, x); // [B, w, H/4, W/4]
        for stage in &self.stages {
            for block in &stage.blocks {
                x = block.forward(x); // [B, w 2^s, H/2^(s+2), W/2^(s+2)]
            }
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn resnet18_maps_224_to_512_by_7x7_and_counts_its_flops() {
        let c = ResNetConfig::resnet18();
        assert_eq!(c.out_channels(), 512);
        assert_eq!(c.out_grid((224, 224)), (7, 7));
        // He et al. 2016, Table 1: ResNet-18 is 1.8e9 multiply-adds; the
        // final FC (0.5 M) is not part of the encoder.
        let gmac = c.flops((224, 224)) / 2e9;
        assert!((gmac - 1.81).abs() < 0.03, "{gmac} GMAC");
        let small = ResNetConfig {
            width: 8,
            blocks: vec![1, 1, 1],
        };
        let device = Device::flex();
        let x = Tensor::<4>::random([2, 3, 50, 37], Distribution::Uniform(0.0, 1.0), &device);
        let y = small.init(&device).forward(x);
        let (gh, gw) = small.out_grid((50, 37));
        assert_eq!(y.dims(), [2, 32, gh, gw]);
        assert_eq!((gh, gw), (4, 3));
    }
}
