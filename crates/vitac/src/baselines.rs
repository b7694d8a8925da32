//! Non-sensor baselines: the majority class and multinomial logistic
//! regression on the force parameters (and object identity). A fusion model
//! is only worth its sensors if it beats the strongest of these on the same
//! held-out episodes. Two references beside them bound what sensing can add:
//! the hidden truth the exploration reveals, and hand-made tactile statistics.

use vitac_data::Episode;

/// Features a baseline may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BaselineFeatures {
    /// Force threshold and gripper width.
    Force,
    /// Force parameters plus a one-hot object id.
    ForceAndObject,
    /// Force parameters, object id, and the hidden physical values the
    /// exploration reveals (friction, size, stiffness) — an upper reference of
    /// what perfect sensing of the exploration would allow a linear model.
    ForceObjectAndRevealed,
    /// Force parameters, object id, and hand-made statistics of the
    /// exploration's tactile clip ([`tactile_statistics`]): a reference of
    /// how much of the hidden physics two numbers per frame already carry.
    ForceObjectAndTactile,
}

/// Frames of the tactile statistics: the model's clip (8 frames on the
/// tactile clock over pinch and slide) at the small preset's 100 x 75.
const STAT_FRAMES: usize = 8;

/// Per frame after the first: the mean absolute change of the tactile image
/// since the clip's first frame, and the fraction of pixel values that
/// changed by more than 0.05 (the contact's extent). `2 (T - 1)` numbers;
/// zeros where the episode has no exploration or no tactile images.
pub fn tactile_statistics(ep: &Episode) -> Vec<f64> {
    use vitac_data::task::{InputKind, InputSpec, Length, Sampling, StreamSel, TaskSpec};
    let (w, h) = (100, 75);
    let task = TaskSpec {
        sampling: Sampling::PerEpisode {
            window: vitac_data::prep::Window::Exploration,
        },
        inputs: vec![InputSpec::new(
            "tactile",
            InputKind::Clip {
                streams: StreamSel::kind(vitac_data::StreamKind::TactileImage),
                length: Length::Fixed(STAT_FRAMES),
                size: (w, h),
                clock: Default::default(),
            },
        )],
        heads: vec![],
    };
    let mut out = vec![0.0; 2 * (STAT_FRAMES - 1)];
    let Some(span) = task.sampling.spans(ep).first().copied() else {
        return out;
    };
    let Ok(sample) = crate::batch::make_sample(ep, &task, span, &Default::default(), None) else {
        return out;
    };
    let tactile = &sample.inputs[0].values;
    let size = 3 * w * h;
    let first = &tactile[..size];
    for t in 1..STAT_FRAMES {
        let frame = &tactile[t * size..(t + 1) * size];
        let (mut change, mut changed) = (0.0f64, 0usize);
        for (a, b) in frame.iter().zip(first) {
            let d = (a - b).abs();
            change += d as f64;
            changed += (d > 0.05) as usize;
        }
        out[2 * (t - 1)] = change / size as f64;
        out[2 * (t - 1) + 1] = changed as f64 / size as f64;
    }
    out
}

/// Multinomial logistic regression, trained by full-batch gradient descent
/// on standardised features with a small L2 penalty.
#[derive(Debug, Clone)]
pub struct LogisticRegression {
    features: BaselineFeatures,
    n_classes: usize,
    n_objects: usize,
    mean: Vec<f64>,
    std: Vec<f64>,
    /// `[n_classes][n_features + 1]` (last: bias).
    weights: Vec<Vec<f64>>,
}

fn raw_features(ep: &Episode, f: BaselineFeatures, n_objects: usize) -> Vec<f64> {
    let mut x = vec![
        ep.force.force_threshold_n,
        ep.force.gripper_width_mm.unwrap_or(0.0),
    ];
    let force = x[0];
    if f != BaselineFeatures::Force {
        let mut onehot = vec![0.0; n_objects];
        if let Some(v) = onehot.get_mut(ep.object.class_id as usize) {
            *v = 1.0;
        }
        // Per-object force terms let the model place a threshold per object.
        let mut per_object: Vec<f64> = onehot.iter().map(|o| o * force).collect();
        x.append(&mut onehot);
        x.append(&mut per_object);
    }
    if f == BaselineFeatures::ForceObjectAndTactile {
        x.extend(tactile_statistics(ep));
    }
    if f == BaselineFeatures::ForceObjectAndRevealed {
        let h = |k: &str| ep.hidden.get(k).copied().unwrap_or(1.0).max(1e-12).ln();
        let (mu, size, e) = (h("friction"), h("size_scale"), h("modulus_pa"));
        x.extend_from_slice(&[
            mu,
            size,
            e,
            force.ln() - mu - 3.0 * size,
            force.ln() - 0.5 * e,
        ]);
    }
    x
}

impl LogisticRegression {
    /// Fits on `episodes` with `labels` in `0..n_classes`.
    pub fn fit(
        episodes: &[&Episode],
        labels: &[usize],
        n_classes: usize,
        n_objects: usize,
        features: BaselineFeatures,
    ) -> Self {
        let xs: Vec<Vec<f64>> = episodes
            .iter()
            .map(|e| raw_features(e, features, n_objects))
            .collect();
        let d = xs.first().map(|x| x.len()).unwrap_or(0);
        let n = xs.len().max(1) as f64;
        let mean: Vec<f64> = (0..d)
            .map(|j| xs.iter().map(|x| x[j]).sum::<f64>() / n)
            .collect();
        let std: Vec<f64> = (0..d)
            .map(|j| {
                (xs.iter().map(|x| (x[j] - mean[j]).powi(2)).sum::<f64>() / n)
                    .sqrt()
                    .max(1e-9)
            })
            .collect();
        let z: Vec<Vec<f64>> = xs
            .iter()
            .map(|x| {
                x.iter()
                    .enumerate()
                    .map(|(j, v)| (v - mean[j]) / std[j])
                    .collect()
            })
            .collect();
        let mut w = vec![vec![0.0; d + 1]; n_classes];
        let lr = 0.5;
        let l2 = 1e-3;
        for _ in 0..600 {
            let mut grad = vec![vec![0.0; d + 1]; n_classes];
            for (x, &y) in z.iter().zip(labels) {
                let p = softmax(&w, x);
                for c in 0..n_classes {
                    let g = p[c] - if c == y { 1.0 } else { 0.0 };
                    for j in 0..d {
                        grad[c][j] += g * x[j];
                    }
                    grad[c][d] += g;
                }
            }
            for c in 0..n_classes {
                for j in 0..=d {
                    let reg = if j < d { l2 * w[c][j] } else { 0.0 };
                    w[c][j] -= lr * (grad[c][j] / n + reg);
                }
            }
        }
        LogisticRegression {
            features,
            n_classes,
            n_objects,
            mean,
            std,
            weights: w,
        }
    }

    pub fn predict(&self, ep: &Episode) -> usize {
        let x: Vec<f64> = raw_features(ep, self.features, self.n_objects)
            .iter()
            .enumerate()
            .map(|(j, v)| (v - self.mean[j]) / self.std[j])
            .collect();
        let p = softmax(&self.weights, &x);
        (0..self.n_classes)
            .max_by(|&a, &b| p[a].total_cmp(&p[b]))
            .unwrap_or(0)
    }

    /// Fraction of `episodes` predicted as `labels`.
    pub fn accuracy(&self, episodes: &[&Episode], labels: &[usize]) -> f64 {
        let hits = episodes
            .iter()
            .zip(labels)
            .filter(|(e, &y)| self.predict(e) == y)
            .count();
        hits as f64 / episodes.len().max(1) as f64
    }
}

fn softmax(w: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
    let d = x.len();
    let logits: Vec<f64> = w
        .iter()
        .map(|wc| wc[..d].iter().zip(x).map(|(a, b)| a * b).sum::<f64>() + wc[d])
        .collect();
    let m = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().map(|l| (l - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

/// Rate of the most frequent label of `train`, measured on `test`.
pub fn majority_rate(train: &[usize], test: &[usize], n_classes: usize) -> f64 {
    let mut counts = vec![0usize; n_classes];
    for &y in train {
        if y < n_classes {
            counts[y] += 1;
        }
    }
    let major = (0..n_classes).max_by_key(|&c| counts[c]).unwrap_or(0);
    test.iter().filter(|&&y| y == major).count() as f64 / test.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use vitac_data::*;

    fn ep(force: f64, class_id: u32) -> Episode {
        Episode {
            id: "e".into(),
            object: ObjectInfo {
                name: "o".into(),
                class_id,
                material: "m".into(),
                hardness: Hardness::Hard,
                shape: "sphere".into(),
            },
            force: ForceParams {
                force_threshold_n: force,
                gripper_width_mm: None,
            },
            labels: Labels::default(),
            phases: vec![],
            streams: vec![],
            hidden: Default::default(),
        }
    }

    #[test]
    fn learns_a_per_object_threshold_exactly() {
        // Object 0 slips below 5 N, object 1 below 10 N: separable with per-object force terms.
        let eps: Vec<Episode> = (0..200)
            .map(|i| ep((i % 20) as f64, (i / 20 % 2) as u32))
            .collect();
        let labels: Vec<usize> = eps
            .iter()
            .map(|e| {
                (e.force.force_threshold_n >= [5.0, 10.0][e.object.class_id as usize]) as usize
            })
            .collect();
        let refs: Vec<&Episode> = eps.iter().collect();
        let obj = LogisticRegression::fit(&refs, &labels, 2, 2, BaselineFeatures::ForceAndObject);
        assert!(obj.accuracy(&refs, &labels) > 0.97);
        // Force alone cannot place both thresholds: 5-10 N is ambiguous (25 % of the data).
        let force = LogisticRegression::fit(&refs, &labels, 2, 2, BaselineFeatures::Force);
        assert!(force.accuracy(&refs, &labels) < 0.9);
        assert_eq!(majority_rate(&[0, 1, 1], &[1, 1, 0, 0], 2), 0.5);
    }
}
