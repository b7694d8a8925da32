//! Scaled dot-product attention, `softmax(Q K^T / sqrt(d)) V`, as one
//! differentiable op on the CPU backend.
//!
//! Why: under autodiff the explicit path records two batched matmuls and a
//! softmax per attention, and their backward passes four more batched
//! matmuls. The divided space-time attention of TimeSformer and of
//! STR-CMFNet's blocks has hundreds of heads of a few tokens each (8 frames
//! of time attention per patch), and the backend runs a batched matmul as
//! one GEMM call per head, whose setup and packing outweigh products of
//! 8 x 24 x 8: batched GEMMs, these and the linear layers' (`nn::linear`),
//! were 40 % of a TimeSformer training step (README's performance section). Here each head is one pass over its rows: scores
//! (for many keys as `d` passes over the transposed keys, which vectorise
//! over the keys however few the head dimensions are), softmax and the
//! weighted values forward; `dV = P^T dO`,
//! `dS = P (dO V^T - rowsum(P dO V^T))`, `dQ = dS K / sqrt(d)`,
//! `dK = dS^T Q / sqrt(d)` backward, with the weights `P` kept from the
//! forward pass (what the explicit path keeps too). Heads run in parallel.
//!
//! Without autodiff the backend's fused attention kernel runs; on other
//! backends and dtypes, the explicit path.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use super::softmax::softmax;
use crate::cpu::dense;

/// `softmax(Q K^T / sqrt(d)) V` per head: query `[N, h, Lq, d]`, key
/// `[N, h, Lk, d]`, value `[N, h, Lk, dv]` -> `[N, h, Lq, dv]`.
pub fn attention(query: Tensor<4>, key: Tensor<4>, value: Tensor<4>) -> Tensor<4> {
    attention_masked(query, key, value, None)
}

/// [`attention`] with `key_mask` `[N, Lk]` (1: a real key, 0: padding):
/// masked keys get a score of -1e9, as [`explicit`] gives them, so their
/// weight is exactly 0 in f32 and a query without one real key spreads
/// evenly instead of dividing 0 by 0.
pub fn attention_masked(
    query: Tensor<4>,
    key: Tensor<4>,
    value: Tensor<4>,
    key_mask: Option<Tensor<2>>,
) -> Tensor<4> {
    let tracked = query.is_require_grad() || key.is_require_grad() || value.is_require_grad();
    // The mask on the host, read only once a CPU path is taken.
    let host_mask = || {
        key_mask
            .clone()
            .map(|m| m.into_data().convert::<f32>().try_into_vec::<f32>())
            .transpose()
    };
    if [query.dtype(), key.dtype(), value.dtype()] == [DType::F32; 3] {
        if let (Ok(q), Ok(k), Ok(v)) = (
            query.clone().try_into_primitive::<Autodiff<Flex>>(),
            key.clone().try_into_primitive::<Autodiff<Flex>>(),
            value.clone().try_into_primitive::<Autodiff<Flex>>(),
        ) {
            if let Ok(mask) = host_mask() {
                return Tensor::from_primitive::<Autodiff<Flex>>(attention_tracked(q, k, v, mask));
            }
        } else if key_mask.is_some() {
            if let (Ok(q), Ok(k), Ok(v)) = (
                query.clone().try_into_primitive::<Flex>(),
                key.clone().try_into_primitive::<Flex>(),
                value.clone().try_into_primitive::<Flex>(),
            ) {
                if let Ok(Some(mask)) = host_mask() {
                    // The backend's kernel masks with -inf (0 / 0 on a query
                    // without a real key): this op's forward pass instead.
                    let (q, k, v) = (dense(&q), dense(&k), dense(&v));
                    let sizes = Sizes::new(&q, &v);
                    let (out, _) = forward(Operands::of(&q, &k, &v, Some(&mask)), sizes);
                    return Tensor::from_primitive::<Flex>(sizes.output(out));
                }
            }
        }
    }
    match key_mask {
        None if !tracked => burn::tensor::module::attention(
            // Scale 1 / sqrt(d), no mask: the same function.
            query,
            key,
            value,
            None,
            None,
            burn::tensor::ops::AttentionModuleOptions::default(),
        ),
        mask => explicit(query, key, value, mask),
    }
}

/// The explicit path: what the op computes, in Burn's recorded ops.
pub fn explicit(
    query: Tensor<4>,
    key: Tensor<4>,
    value: Tensor<4>,
    key_mask: Option<Tensor<2>>,
) -> Tensor<4> {
    let [n, _, _, d] = query.dims();
    let lk = key.dims()[2];
    let mut scores = query
        .matmul(key.swap_dims(2, 3))
        .div_scalar((d as f32).sqrt());
    if let Some(mask) = key_mask {
        scores = scores + mask.sub_scalar(1.0).mul_scalar(1e9).reshape([n, 1, 1, lk]);
    }
    softmax(scores, 3).matmul(value)
}

/// Sizes of one attention: `groups` = N h heads.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    /// `N h`.
    groups: usize,
    heads: usize,
    lq: usize,
    lk: usize,
    d: usize,
    dv: usize,
}

impl Sizes {
    fn new(q: &FlexTensor, v: &FlexTensor) -> Self {
        let (qs, vs) = (q.layout().shape(), v.layout().shape());
        Sizes {
            groups: qs[0] * qs[1],
            heads: qs[1],
            lq: qs[2],
            lk: vs[2],
            d: qs[3],
            dv: vs[3],
        }
    }

    fn scale(&self) -> f32 {
        1.0 / (self.d as f32).sqrt()
    }

    /// Whether scores go over transposed keys: where a row of them fills
    /// several vectors (measured: ViViT's 100-token frames gain, TimeSformer's
    /// 8-frame time attention loses).
    fn by_columns(&self) -> bool {
        self.lk >= 32
    }

    /// `[N h, Lq, dv]` values as the `[N, h, Lq, dv]` output.
    fn output(&self, values: Vec<f32>) -> FlexTensor {
        let n = self.groups / self.heads.max(1);
        FlexTensor::from_data(TensorData::new(values, [n, self.heads, self.lq, self.dv]))
    }
}

fn attention_tracked(
    q: FloatTensor<Autodiff<Flex>>,
    k: FloatTensor<Autodiff<Flex>>,
    v: FloatTensor<Autodiff<Flex>>,
    mask: Option<Vec<f32>>,
) -> FloatTensor<Autodiff<Flex>> {
    #[derive(Debug)]
    struct AttentionBackward;

    impl Backward<Flex, 3> for AttentionBackward {
        /// Dense query, key, value and the weights `[N h, Lq, Lk]`.
        type State = (FlexTensor, FlexTensor, FlexTensor, Vec<f32>);

        fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
            let [node_q, node_k, node_v] = ops.parents;
            let grad = dense(&grads.consume::<Flex>(&ops.node));
            let (q, k, v, weights) = ops.state;
            let sizes = Sizes::new(&q, &v);
            // Masked keys have weight 0, so the backward pass needs no mask.
            let (dq, dk, dv) = backward(
                Operands::of(&q, &k, &v, None),
                &weights,
                grad.storage::<f32>(),
                sizes,
            );
            let shaped = |values: Vec<f32>, like: &FlexTensor| {
                let dims = like.layout().shape();
                FlexTensor::from_data(TensorData::new(
                    values,
                    [dims[0], dims[1], dims[2], dims[3]],
                ))
            };
            for (node, values, like) in [(node_q, dq, &q), (node_k, dk, &k), (node_v, dv, &v)] {
                if let Some(node) = node {
                    grads.register::<Flex>(node.id, shaped(values, like));
                }
            }
        }
    }

    let (qd, kd, vd) = (
        dense(q.primitive()),
        dense(k.primitive()),
        dense(v.primitive()),
    );
    let sizes = Sizes::new(&qd, &vd);
    let (out, weights) = forward(Operands::of(&qd, &kd, &vd, mask.as_deref()), sizes);
    let out = sizes.output(out);
    match AttentionBackward
        .prepare::<NoCheckpointing>([q.node(), k.node(), v.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((qd, kd, vd, weights), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

/// Dense `[N h, L, d]` operands and the key mask `[N, Lk]`.
#[derive(Clone, Copy)]
struct Operands<'a> {
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    mask: Option<&'a [f32]>,
}

impl<'a> Operands<'a> {
    fn of(
        q: &'a FlexTensor,
        k: &'a FlexTensor,
        v: &'a FlexTensor,
        mask: Option<&'a [f32]>,
    ) -> Self {
        Operands {
            q: q.storage::<f32>(),
            k: k.storage::<f32>(),
            v: v.storage::<f32>(),
            mask,
        }
    }
}

/// `out_j = scale x . y_j` for the rows `y_j` of `y` `[L, d]`: as `d`
/// passes over `y_t` (`y` transposed, `[d, L]`) where given, which
/// vectorise over the rows however short `d` is, else one dot product a row.
fn scores(x: &[f32], y: &[f32], y_t: Option<&[f32]>, scale: f32, out: &mut [f32]) {
    match y_t {
        Some(y_t) => {
            out.fill(0.0);
            for (&xc, column) in x.iter().zip(y_t.chunks_exact(out.len())) {
                axpy(xc * scale, column, out);
            }
        }
        None => {
            for (o, yj) in out.iter_mut().zip(y.chunks_exact(x.len())) {
                *o = dot(x, yj) * scale;
            }
        }
    }
}

/// `sum a b` in eight independent lanes, so it vectorises.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (a8, a_rest) = a.as_chunks::<8>();
    let (b8, b_rest) = b.as_chunks::<8>();
    for (x, y) in a8.iter().zip(b8) {
        for l in 0..8 {
            lanes[l] += x[l] * y[l];
        }
    }
    let tail: f32 = a_rest.iter().zip(b_rest).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + tail
}

/// `[rows, cols]` -> `[cols, rows]`.
fn transposed(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; rows * cols];
    for (r, row) in x.chunks_exact(cols).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            t[c * rows + r] = v;
        }
    }
    t
}

/// `out += a x`.
fn axpy(a: f32, x: &[f32], out: &mut [f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// Softmax of one row of scores, in place.
fn softmax_row(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for s in row.iter_mut() {
        *s = (*s - max).exp();
        sum += *s;
    }
    let inv = 1.0 / sum;
    for s in row.iter_mut() {
        *s *= inv;
    }
}

/// `(O [N h, Lq, dv], P [N h, Lq, Lk])`, one head a task.
fn forward(x: Operands, s: Sizes) -> (Vec<f32>, Vec<f32>) {
    let mut out = vec![0.0f32; s.groups * s.lq * s.dv];
    let mut weights = vec![0.0f32; s.groups * s.lq * s.lk];
    let scale = s.scale();
    out.par_chunks_mut(s.lq * s.dv)
        .zip(weights.par_chunks_mut(s.lq * s.lk))
        .enumerate()
        .for_each(|(g, (out, weights))| {
            let q = &x.q[g * s.lq * s.d..][..s.lq * s.d];
            let k = &x.k[g * s.lk * s.d..][..s.lk * s.d];
            let v = &x.v[g * s.lk * s.dv..][..s.lk * s.dv];
            let mask = x.mask.map(|m| &m[(g / s.heads) * s.lk..][..s.lk]);
            let k_t = s.by_columns().then(|| transposed(k, s.lk, s.d)); // [d, Lk]
            for ((qi, oi), pi) in q
                .chunks_exact(s.d)
                .zip(out.chunks_exact_mut(s.dv))
                .zip(weights.chunks_exact_mut(s.lk))
            {
                scores(qi, k, k_t.as_deref(), scale, pi);
                if let Some(mask) = mask {
                    for (p, m) in pi.iter_mut().zip(mask) {
                        *p += (m - 1.0) * 1e9;
                    }
                }
                softmax_row(pi);
                for (&p, vj) in pi.iter().zip(v.chunks_exact(s.dv)) {
                    axpy(p, vj, oi);
                }
            }
        });
    (out, weights)
}

/// `(dQ, dK, dV)` from the output gradient `grad` `[N h, Lq, dv]` and the
/// forward pass's weights, one head a task.
fn backward(
    x: Operands,
    weights: &[f32],
    grad: &[f32],
    s: Sizes,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut dq = vec![0.0f32; s.groups * s.lq * s.d];
    let mut dk = vec![0.0f32; s.groups * s.lk * s.d];
    let mut dv = vec![0.0f32; s.groups * s.lk * s.dv];
    let scale = s.scale();
    dq.par_chunks_mut(s.lq * s.d)
        .zip(dk.par_chunks_mut(s.lk * s.d))
        .zip(dv.par_chunks_mut(s.lk * s.dv))
        .enumerate()
        .for_each(|(g, ((dq, dk), dv))| {
            let q = &x.q[g * s.lq * s.d..][..s.lq * s.d];
            let k = &x.k[g * s.lk * s.d..][..s.lk * s.d];
            let v = &x.v[g * s.lk * s.dv..][..s.lk * s.dv];
            let p = &weights[g * s.lq * s.lk..][..s.lq * s.lk];
            let dout = &grad[g * s.lq * s.dv..][..s.lq * s.dv];
            let v_t = s.by_columns().then(|| transposed(v, s.lk, s.dv)); // [dv, Lk]
            let mut ds = vec![0.0f32; s.lk];
            for i in 0..s.lq {
                let (pi, doi) = (&p[i * s.lk..][..s.lk], &dout[i * s.dv..][..s.dv]);
                // dV_j += P_ij dO_i.
                for (&pij, dvj) in pi.iter().zip(dv.chunks_exact_mut(s.dv)) {
                    axpy(pij, doi, dvj);
                }
                // dP_ij = dO_i . V_j.
                scores(doi, v, v_t.as_deref(), 1.0, &mut ds);
                // Softmax's backward: dS_ij = P_ij (dP_ij - sum_j P_ij dP_ij).
                let row: f32 = pi.iter().zip(&ds).map(|(p, d)| p * d).sum();
                for (d, &pij) in ds.iter_mut().zip(pi) {
                    *d = pij * (*d - row) * scale;
                }
                let (qi, dqi) = (&q[i * s.d..][..s.d], &mut dq[i * s.d..][..s.d]);
                for ((&dsij, kj), dkj) in ds
                    .iter()
                    .zip(k.chunks_exact(s.d))
                    .zip(dk.chunks_exact_mut(s.d))
                {
                    axpy(dsij, kj, dqi);
                    axpy(dsij, qi, dkj);
                }
            }
        });
    (dq, dk, dv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::tensor::{Device, Distribution};

    /// Under autodiff the op gives the explicit path's output and its
    /// gradients of the query, key and value: self-attention of a few
    /// tokens (time attention), cross-attention with more keys than queries
    /// and a value width other than the key's, head sizes that are not a
    /// multiple of the dot product's 8 lanes, inputs that are strided views
    /// (heads split by `swap_dims`), a key that needs no gradient, and key
    /// masks (padding at the end; one sample without a real key). Without
    /// autodiff, the masked forward pass is the explicit path's as well.
    #[test]
    fn equals_the_explicit_path_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(11);
        /// `real`: real keys per sample (empty: no mask).
        struct Case {
            n: usize,
            heads: usize,
            lq: usize,
            lk: usize,
            d: usize,
            dv: usize,
            key_grad: bool,
            real: &'static [usize],
        }
        let case = |n, heads, lq, lk, d, dv| Case {
            n,
            heads,
            lq,
            lk,
            d,
            dv,
            key_grad: true,
            real: &[],
        };
        let cases = [
            case(3, 4, 8, 8, 24, 24),
            case(2, 2, 5, 13, 16, 7),
            Case {
                key_grad: false,
                ..case(1, 3, 21, 21, 11, 11)
            },
            Case {
                real: &[6, 4, 1],
                ..case(3, 2, 6, 6, 8, 8)
            },
            Case {
                real: &[3, 0],
                ..case(2, 2, 4, 5, 9, 9)
            },
            // Enough keys for scores over the transposed keys.
            Case {
                real: &[40, 33],
                ..case(2, 2, 7, 40, 16, 12)
            },
        ];
        for c in cases {
            let Case {
                n,
                heads: h,
                lq,
                lk,
                d,
                dv,
                key_grad,
                real,
            } = c;
            // Made as [N, L, h, d] and split as the model splits heads.
            let make = |l: usize, width: usize, grad: bool| {
                let x =
                    Tensor::<4>::random([n, l, h, width], Distribution::Normal(0.0, 1.5), &device);
                if grad {
                    x.require_grad()
                } else {
                    x
                }
            };
            let mask = (!real.is_empty()).then(|| {
                let m: Vec<f32> = real
                    .iter()
                    .flat_map(|&r| (0..lk).map(move |j| (j < r) as u8 as f32))
                    .collect();
                Tensor::<2>::from_data(TensorData::new(m, [n, lk]), &device)
            });
            let (q, k, v) = (make(lq, d, true), make(lk, d, key_grad), make(lk, dv, true));
            let heads = |x: &Tensor<4>| x.clone().swap_dims(1, 2);
            let ours = attention_masked(heads(&q), heads(&k), heads(&v), mask.clone());
            let reference = explicit(heads(&q), heads(&k), heads(&v), mask.clone());
            assert_eq!(ours.dims(), [n, h, lq, dv]);
            let close = |a: Vec<f32>, b: Vec<f32>| {
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-5, "value {x} vs {y}");
                }
            };
            close(values(ours.clone()), values(reference.clone()));
            let inner = |x: &Tensor<4>| heads(x).inner();
            let plain = attention_masked(
                inner(&q),
                inner(&k),
                inner(&v),
                mask.clone().map(|m| m.inner()),
            );
            close(values(plain), values(reference.clone().inner()));
            let probe = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (reference * probe).sum().backward();
            for (name, x, wanted) in [
                ("query", &q, true),
                ("key", &k, key_grad),
                ("value", &v, true),
            ] {
                match (x.grad(&ga), x.grad(&gb)) {
                    (Some(p), Some(r)) => {
                        let scale = r.clone().abs().max().into_scalar::<f32>();
                        let diff = (p - r).abs().max().into_scalar::<f32>();
                        assert!(
                            scale > 1e-3 && diff < 1e-5 * scale.max(1.0),
                            "{name}: {diff} of {scale}"
                        );
                    }
                    (None, None) => assert!(!wanted, "{name}: no gradient"),
                    _ => panic!("{name}: a gradient on one path only"),
                }
            }
        }
    }

    /// The weights the backward pass reads are each row's softmax: a row of
    /// equal scores (identical keys) spreads evenly, so the output is the
    /// values' mean, computed here by hand.
    #[test]
    fn identical_keys_give_the_mean_of_the_values() {
        let device = Device::flex().autodiff();
        let q = Tensor::<4>::random([1, 1, 2, 4], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let k = Tensor::<4>::ones([1, 1, 3, 4], &device);
        let v = Tensor::<4>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], [1, 1, 3, 2]),
            &device,
        );
        // Scores q . 1 are equal along each row whatever q is.
        let out = values(attention(q, k, v));
        for (got, want) in out.iter().zip([3.0f32, 4.0, 3.0, 4.0]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
    }
}
