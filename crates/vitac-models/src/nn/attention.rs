//! Multi-head scaled dot-product attention that returns its weights, for
//! self-attention and for cross-attention (queries from one sequence, keys
//! and values from another), with optional padding and causal masks.

use super::linear::linear;
use super::softmax::softmax;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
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
        self.forward_masked(q, kv, None, false)
    }

    /// Queries of `q` `[N, Lq, C]`, keys and values of `kv` `[N, Lk, C]`,
    /// split into heads: `[N, h, L, C / h]` each.
    fn project_heads(&self, q: Tensor<3>, kv: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [n, lq, c] = q.dims();
        let lk = kv.dims()[1];
        let (h, d) = (self.heads, c / self.heads);
        let split = |x: Tensor<3>, l: usize| x.reshape([n, l, h, d]).swap_dims(1, 2);
        (
            split(linear(&self.query, q), lq),
            split(linear(&self.key, kv.clone()), lk),
            split(linear(&self.value, kv), lk),
        )
    }

    /// The context of [`forward`](Self::forward) without the weights, by
    /// [`fused_attention`](super::fused_attention::attention): on the CPU
    /// backend one op, per head scores, softmax and both products in one
    /// task (no score tensor of the whole batch), with its own backward
    /// pass in training; elsewhere the backend's attention at inference and
    /// the explicit path in training.
    pub fn forward_context(&self, q: Tensor<3>, kv: Tensor<3>) -> Tensor<3> {
        self.forward_context_masked(q, kv, None)
    }

    /// [`forward_context`](Self::forward_context) with the `key_mask` of
    /// [`forward_masked`](Self::forward_masked).
    pub fn forward_context_masked(
        &self,
        q: Tensor<3>,
        kv: Tensor<3>,
        key_mask: Option<Tensor<2>>,
    ) -> Tensor<3> {
        let [n, lq, c] = q.dims();
        let (query, key, value) = self.project_heads(q, kv);
        let context = super::fused_attention::attention_masked(query, key, value, key_mask);
        linear(&self.output, context.swap_dims(1, 2).reshape([n, lq, c]))
    }

    /// As [`forward`](Self::forward), with `key_mask` `[N, Lk]` (1: a real
    /// position, 0: padding) and, if `causal`, query i attending only keys
    /// j <= i + (Lk - Lq) (the sequences' ends aligned). Masked keys get a
    /// score of -1e9, whose softmax weight is exactly 0 in f32. Every query
    /// must keep at least one key.
    pub fn forward_masked(
        &self,
        q: Tensor<3>,
        kv: Tensor<3>,
        key_mask: Option<Tensor<2>>,
        causal: bool,
    ) -> Attended {
        let lag = causal.then(|| vec![kv.dims()[1] as i64 - q.dims()[1] as i64]);
        self.forward_banded(q, kv, key_mask, lag.as_deref())
    }

    /// As [`forward_masked`](Self::forward_masked), with query i attending
    /// only keys j <= i + lag where `lag` is given: one lag for the batch, or
    /// one per sample (MulT's mask uses lag = |Lk - Lq| of each sample's
    /// real lengths).
    pub fn forward_banded(
        &self,
        q: Tensor<3>,
        kv: Tensor<3>,
        key_mask: Option<Tensor<2>>,
        lag: Option<&[i64]>,
    ) -> Attended {
        let [n, lq, c] = q.dims();
        let lk = kv.dims()[1];
        let d = c / self.heads;
        let (q, k, v) = self.project_heads(q, kv);
        let mut scores = q.matmul(k.swap_dims(2, 3)).div_scalar((d as f32).sqrt());
        let device = scores.device();
        if let Some(mask) = key_mask {
            // [N, Lk] -> [N, 1, 1, Lk]: 0 where real, -1e9 where padded.
            let penalty = mask.sub_scalar(1.0).mul_scalar(1e9).reshape([n, 1, 1, lk]);
            scores = scores + penalty;
        }
        if let Some(lags) = lag.filter(|l| !l.is_empty()) {
            let allowed: Vec<f32> = lags
                .iter()
                .flat_map(|&offset| {
                    (0..lq).flat_map(move |i| {
                        (0..lk).map(move |j| (j as i64 <= i as i64 + offset) as u8 as f32)
                    })
                })
                .collect();
            let penalty = Tensor::<1>::from_floats(allowed.as_slice(), &device)
                .sub_scalar(1.0)
                .mul_scalar(1e9)
                .reshape([lags.len(), 1, lq, lk]);
            // One lag broadcasts over the batch.
            scores = scores + penalty;
        }
        let weights = softmax(scores, 3);
        let context = weights
            .clone()
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([n, lq, c]);
        Attended {
            context: linear(&self.output, context),
            weights,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    #[test]
    fn padding_changes_nothing_and_gets_zero_weight() {
        let device = Device::flex();
        let attn = MultiHeadAttention::new(8, 2, &device);
        let real = Tensor::<3>::random([1, 5, 8], Distribution::Normal(0.0, 1.0), &device);
        // The same sequence padded with 3 positions of large garbage.
        let garbage = Tensor::<3>::random([1, 3, 8], Distribution::Uniform(50.0, 90.0), &device);
        let padded = Tensor::cat(vec![real.clone(), garbage], 1);
        let mask = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0], [1, 8]),
            &device,
        );
        let plain = attn.forward(real.clone(), real);
        let masked = attn.forward_masked(padded.clone(), padded, Some(mask), false);
        let a: Vec<f32> = plain.context.into_data().try_to_vec::<f32>().unwrap();
        let b: Vec<f32> = masked
            .context
            .slice([0..1, 0..5, 0..8])
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        let w: Vec<f32> = masked.weights.into_data().try_to_vec::<f32>().unwrap();
        // [1, 2, 8, 8]: every row puts exactly zero weight on keys 5..8.
        for row in w.chunks(8) {
            assert!(row[5..].iter().all(|&v| v == 0.0), "{row:?}");
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn causal_queries_see_no_later_keys() {
        let device = Device::flex();
        let attn = MultiHeadAttention::new(4, 1, &device);
        let x = Tensor::<3>::random([2, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let w: Vec<f32> = attn
            .forward_masked(x.clone(), x, None, true)
            .weights
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for (r, row) in w.chunks(4).enumerate() {
            let i = r % 4;
            assert!(row[i + 1..].iter().all(|&v| v == 0.0), "query {i}: {row:?}");
            assert!(row[..=i].iter().all(|&v| v > 0.0));
        }
        // The first query attends only to itself.
        assert!((w[0] - 1.0).abs() < 1e-6);
    }

    /// The fused inference path computes the explicit path's context, for
    /// sequences short (naive kernel) and long (tiled kernel) and for cross
    /// attention; under autodiff the context and its gradients are the
    /// explicit path's.
    #[test]
    fn fused_context_equals_the_explicit_path() {
        let device = Device::flex();
        let attn = MultiHeadAttention::new(16, 4, &device);
        for (lq, lk) in [(5, 5), (7, 3), (40, 600)] {
            let q = Tensor::<3>::random([3, lq, 16], Distribution::Normal(0.0, 1.0), &device);
            let kv = Tensor::<3>::random([3, lk, 16], Distribution::Normal(0.0, 1.0), &device);
            let fused = attn.forward_context(q.clone(), kv.clone());
            let explicit = attn.forward(q, kv).context;
            let diff = (fused - explicit).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "({lq}, {lk}): {diff}");
        }
        let ad = device.autodiff();
        let attn = MultiHeadAttention::new(8, 2, &ad);
        let x = Tensor::<3>::random([2, 6, 8], Distribution::Normal(0.0, 1.0), &ad).require_grad();
        let a = attn.forward_context(x.clone(), x.clone());
        let b = attn.forward(x.clone(), x.clone()).context;
        assert!((a.clone() - b.clone()).abs().max().into_scalar::<f32>() < 1e-6);
        let (ga, gb) = (a.sum().backward(), b.sum().backward());
        let (ga, gb) = (x.grad(&ga).unwrap(), x.grad(&gb).unwrap());
        assert!((ga - gb).abs().max().into_scalar::<f32>() < 1e-6);
    }
}
