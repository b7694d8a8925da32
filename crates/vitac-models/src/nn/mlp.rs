//! The transformer feed-forward block.

use burn::module::Module;
use burn::nn::{Gelu, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
    pub act: Gelu,
}

impl Mlp {
    /// `dim -> dim * ratio -> dim`.
    pub fn new(dim: usize, ratio: usize, device: &Device) -> Self {
        Mlp {
            fc1: LinearConfig::new(dim, dim * ratio).init(device),
            fc2: LinearConfig::new(dim * ratio, dim).init(device),
            act: Gelu::new(),
        }
    }

    /// x: `[..., dim]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.fc2.forward(self.act.forward(self.fc1.forward(x)))
    }
}
