//! Non-sensor baselines: the majority class and multinomial logistic
//! regression on the force parameters (and object identity). A fusion model
//! is only worth its sensors if it beats the strongest of these on the same
//! held-out episodes. Two references beside them bound what sensing can add:
//! the hidden truth the exploration reveals, and hand-made tactile statistics.

use linfa::traits::{Fit, Predict};
use linfa::Dataset;
use linfa_logistic::{MultiFittedLogisticRegression, MultiLogisticRegression};
use ndarray::{Array1, Array2};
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

/// Multinomial logistic regression on standardised features with a small
/// L2 penalty, fitted by `linfa-logistic` (L-BFGS).
#[derive(Debug, Clone)]
pub struct LogisticRegression {
    features: BaselineFeatures,
    n_objects: usize,
    mean: Vec<f64>,
    std: Vec<f64>,
    /// None where the training labels hold one class (or the fit failed):
    /// then `fallback`, the most frequent training label, is predicted.
    model: Option<MultiFittedLogisticRegression<f64, usize>>,
    fallback: usize,
}

/// L2 penalty per training sample (linfa's `alpha` multiplies a summed
/// loss, so the fit uses `L2 * n`): enough to keep one-hot terms of rare
/// objects finite, small against the data.
const L2: f64 = 1e-3;

fn raw_features(ep: &Episode, f: BaselineFeatures, n_objects: usize) -> Vec<f64> {
    // An episode that does not record its commanded force reads 0 here:
    // these baselines explain the simulator's force-set labels.
    let mut x = vec![
        ep.force.force_threshold_n.unwrap_or(0.0),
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
        let fallback = majority(labels, n_classes);
        let distinct = labels
            .iter()
            .collect::<std::collections::BTreeSet<_>>()
            .len();
        let flat: Vec<f64> = xs
            .iter()
            .flat_map(|x| standardise(x, &mean, &std))
            .collect();
        let model = Array2::from_shape_vec((xs.len(), d), flat)
            .ok()
            .filter(|_| distinct > 1)
            .and_then(|x| {
                let data = Dataset::new(x, Array1::from(labels.to_vec()));
                MultiLogisticRegression::default()
                    .alpha(L2 * n)
                    .max_iterations(300)
                    .fit(&data)
                    .ok()
            });
        LogisticRegression {
            features,
            n_objects,
            mean,
            std,
            model,
            fallback,
        }
    }

    pub fn predict(&self, ep: &Episode) -> usize {
        let x = standardise(
            &raw_features(ep, self.features, self.n_objects),
            &self.mean,
            &self.std,
        );
        let d = x.len();
        match (&self.model, Array2::from_shape_vec((1, d), x)) {
            (Some(m), Ok(row)) => m.predict(&row).first().copied().unwrap_or(self.fallback),
            _ => self.fallback,
        }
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

fn standardise(x: &[f64], mean: &[f64], std: &[f64]) -> Vec<f64> {
    x.iter()
        .enumerate()
        .map(|(j, v)| (v - mean[j]) / std[j])
        .collect()
}

/// The most frequent label in `0..n_classes` (ties: the highest).
fn majority(labels: &[usize], n_classes: usize) -> usize {
    let mut counts = vec![0usize; n_classes.max(1)];
    for &y in labels {
        if y < counts.len() {
            counts[y] += 1;
        }
    }
    (0..counts.len()).max_by_key(|&c| counts[c]).unwrap_or(0)
}

/// Rate of the most frequent label of `train`, measured on `test`.
pub fn majority_rate(train: &[usize], test: &[usize], n_classes: usize) -> f64 {
    let major = majority(train, n_classes);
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
                hardness: Some(Hardness::Hard),
                shape: "sphere".into(),
            },
            force: ForceParams {
                force_threshold_n: Some(force),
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
                (e.force.force_threshold_n.unwrap_or(0.0)
                    >= [5.0, 10.0][e.object.class_id as usize]) as usize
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
