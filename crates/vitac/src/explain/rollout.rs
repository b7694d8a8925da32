//! Explanations from attention: attention rollout (Abnar and Zuidema,
//! "Quantifying Attention Flow in Transformers", ACL 2020) over the
//! per-layer maps a model returns (`vitac_models::AttentionMap`).
//!
//! Rules, as the paper states them and as `vitac explain` will compose them:
//! - heads are averaged: one `[L, L]` matrix a layer;
//! - the residual connection is the identity added at equal weight,
//!   0.5 A + 0.5 I, and each row renormalised to sum to 1;
//! - layers compose by matrix product, the first layer rightmost:
//!   R = A_n ... A_2 A_1, so R[i][j] is how much output token i draws on
//!   input token j;
//! - without a CLS token, a token's relevance is the mean of R's rows (how
//!   much the outputs, on average, draw on it).
//!
//! Patch merging and Conv1D steps, factorised space-time attention and
//! cross-attention (Chefer et al. 2021) enter as further mixing matrices in
//! the same product; they come with `vitac explain`.

/// A square row-major matrix of `n x n` values.
#[derive(Debug, Clone, PartialEq)]
pub struct Mixing {
    pub n: usize,
    pub values: Vec<f64>,
}

impl Mixing {
    pub fn identity(n: usize) -> Self {
        let mut values = vec![0.0; n * n];
        for i in 0..n {
            values[i * n + i] = 1.0;
        }
        Mixing { n, values }
    }

    fn at(&self, i: usize, j: usize) -> f64 {
        self.values[i * self.n + j]
    }

    /// `self x other`.
    pub fn then_after(&self, other: &Mixing) -> Mixing {
        let n = self.n;
        let mut values = vec![0.0; n * n];
        for i in 0..n {
            for k in 0..n {
                let a = self.at(i, k);
                for j in 0..n {
                    values[i * n + j] += a * other.at(k, j);
                }
            }
        }
        Mixing { n, values }
    }
}

/// One layer's heads `[heads][L * L]` (rows: queries, softmax-normalised)
/// as its rollout step: the heads' mean, 0.5 A + 0.5 I, rows renormalised.
/// None where the heads are not square maps of one size.
pub fn layer_step(heads: &[Vec<f32>]) -> Option<Mixing> {
    let len = heads.first()?.len();
    let n = (len as f64).sqrt().round() as usize;
    if n * n != len || heads.iter().any(|h| h.len() != len) {
        return None;
    }
    let mut values = vec![0.0; len];
    for h in heads {
        for (v, &a) in values.iter_mut().zip(h) {
            *v += a as f64 / heads.len() as f64;
        }
    }
    for i in 0..n {
        values[i * n + i] += 1.0;
        let row = &mut values[i * n..(i + 1) * n];
        let sum: f64 = row.iter().sum();
        row.iter_mut().for_each(|v| *v /= sum);
    }
    Some(Mixing { n, values })
}

/// The rollout of layers given first to last: A_n ... A_1.
pub fn rollout(layers: &[Mixing]) -> Option<Mixing> {
    let n = layers.first()?.n;
    if layers.iter().any(|l| l.n != n) {
        return None;
    }
    Some(
        layers
            .iter()
            .fold(Mixing::identity(n), |acc, layer| layer.then_after(&acc)),
    )
}

/// Each input token's relevance without a CLS token: the mean of the
/// rollout's rows.
pub fn relevance(r: &Mixing) -> Vec<f64> {
    (0..r.n)
        .map(|j| (0..r.n).map(|i| r.at(i, j)).sum::<f64>() / r.n as f64)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two tokens, two layers, worked by hand. Layer 1, heads [[1, 0], [1,
    /// 0]] and [[0, 1], [0, 1]]: mean [[.5, .5], [.5, .5]]; 0.5 A + 0.5 I =
    /// A1 = [[3/4, 1/4], [1/4, 3/4]]. Layer 2, one head [[1, 0], [1, 0]]:
    /// A2 = [[1, 0], [1/2, 1/2]]. R = A2 A1 = [[3/4, 1/4], [1/2, 1/2]];
    /// relevance, the column means, (5/8, 3/8).
    #[test]
    fn rollout_of_hand_built_maps_equals_the_hand_computation() {
        let l1 = layer_step(&[vec![1.0, 0.0, 1.0, 0.0], vec![0.0, 1.0, 0.0, 1.0]]).unwrap();
        let l2 = layer_step(&[vec![1.0, 0.0, 1.0, 0.0]]).unwrap();
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(&l1.values, &[0.75, 0.25, 0.25, 0.75]));
        assert!(close(&l2.values, &[1.0, 0.0, 0.5, 0.5]));
        let r = rollout(&[l1, l2]).unwrap();
        assert!(close(&r.values, &[0.75, 0.25, 0.5, 0.5]), "{:?}", r.values);
        assert!(close(&relevance(&r), &[5.0 / 8.0, 3.0 / 8.0]));
        // Rows of a rollout stay distributions.
        for i in 0..2 {
            assert!((r.values[2 * i] + r.values[2 * i + 1] - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn maps_that_are_not_square_or_disagree_in_size_are_refused() {
        assert!(layer_step(&[vec![1.0, 0.0, 0.0]]).is_none());
        assert!(layer_step(&[vec![1.0; 4], vec![1.0; 9]]).is_none());
        assert!(rollout(&[Mixing::identity(2), Mixing::identity(3)]).is_none());
        assert!(rollout(&[]).is_none());
    }
}
