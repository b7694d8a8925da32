//! Multi-head scaled dot-product attention that returns its weights, for
//! self-attention and for cross-attention (queries from one sequence, keys
//! and values from another).

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};

/// Attention output and the weights that produced it.
#[derive(Debug, Clone)]
pub struct Attended {
    /// `[N, Lq, C]`.
    pub context: Tensor<3>,
    /// `[N, heads, Lq, Lk]`, rows sum to 1.
    pub weights: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct MultiHeadAttention {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub output: Linear,
    pub heads: usize,
}

impl MultiHeadAttention {
    /// `dim` channels split into `heads` heads (`dim % heads == 0`).
    pub fn new(dim: usize, heads: usize, device: &Device) -> Self {
        assert!(
            heads > 0 && dim.is_multiple_of(heads),
            "dim {dim} is not divisible by {heads} heads"
        );
        MultiHeadAttention {
            query: LinearConfig::new(dim, dim).init(device),
            key: LinearConfig::new(dim, dim).init(device),
            value: LinearConfig::new(dim, dim).init(device),
            output: LinearConfig::new(dim, dim).init(device),
            heads,
        }
    }

    /// q: `[N, Lq, C]`, kv: `[N, Lk, C]` -> context `[N, Lq, C]`, weights `[N, h, Lq, Lk]`.
    /// softmax(Q K^T / sqrt(d_head)) V, then the output projection.
    pub fn forward(&self, q: Tensor<3>, kv: Tensor<3>) -> Attended {
        let [n, lq, c] = q.dims();
        let lk = kv.dims()[1];
        let h = self.heads;
        let d = c / h;
        let split = |x: Tensor<3>, l: usize| x.reshape([n, l, h, d]).swap_dims(1, 2);
        let q = split(self.query.forward(q), lq);
        let k = split(self.key.forward(kv.clone()), lk);
        let v = split(self.value.forward(kv), lk);
        let scores = q.matmul(k.swap_dims(2, 3)).div_scalar((d as f32).sqrt());
        let weights = softmax(scores, 3);
        let context = weights
            .clone()
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([n, lq, c]);
        Attended {
            context: self.output.forward(context),
            weights,
        }
    }
}
