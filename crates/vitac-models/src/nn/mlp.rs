//! The transformer feed-forward block.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::linear::linear;

#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    /// `dim -> dim * ratio -> dim`.
    pub fn new(dim: usize, ratio: usize, device: &Device) -> Self {
        Mlp {
            fc1: LinearConfig::new(dim, dim * ratio).init(device),
            fc2: LinearConfig::new(dim * ratio, dim).init(device),
        }
    }

    /// x: `[..., dim]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let hidden = super::gelu::gelu(linear(&self.fc1, x));
        linear(&self.fc2, hidden)
    }
}
