//! Classification metrics the papers report: accuracy, macro and per-class
//! precision / recall / F1, and the confusion matrix; for two-class heads
//! also the threshold-free ranking figures ([`Ranking`]), which a rare class
//! (slip windows are 1-3 %) needs: with a few dozen positives, an F1 at the
//! argmax threshold swings by the choice of checkpoint more than by the model.
//!
//! Macro averages run over the classes present in the true labels (as
//! scikit-learn's `labels=` of the classes seen): a head with more classes
//! than the data holds (a slip / safe dataset under the three-class grasp
//! state head) is not charged an F1 of 0 for a class it never had to find.
//! Predictions of an absent class still count as errors in accuracy and in
//! the recall of the true class.

use serde::{Deserialize, Serialize};

/// Per-class precision, recall and F1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassMetrics {
    pub name: String,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub support: usize,
}

/// Metrics of one evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub accuracy: f64,
    pub macro_precision: f64,
    pub macro_recall: f64,
    pub macro_f1: f64,
    pub per_class: Vec<ClassMetrics>,
    /// `confusion[true][predicted]`.
    pub confusion: Vec<Vec<usize>>,
    pub samples: usize,
    /// Classes of the head with no sample in the labels (left out of the macro averages).
    #[serde(default)]
    pub absent_classes: Vec<String>,
    /// Two-class heads with scores: how the second class's probability ranks the samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ranking: Option<Ranking>,
}

/// How well scores of the positive class (the second, e.g. slip) rank the
/// positives above the negatives, at no particular threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ranking {
    /// Area under the ROC curve: the chance that a random positive scores
    /// above a random negative (ties count half; Mann-Whitney U / (P N)).
    pub roc_auc: f64,
    /// Average precision: sum over thresholds of (R_k - R_k-1) P_k, a tie
    /// of scores one threshold (scikit-learn's `average_precision_score`).
    /// Chance level is the positives' share.
    pub average_precision: f64,
    pub positives: usize,
}

impl Ranking {
    /// From labels (positive: 1) and scores; None without both classes or
    /// with a score that is not finite (a diverged model).
    pub fn of(labels: &[usize], scores: &[f64]) -> Option<Ranking> {
        let positives = labels.iter().filter(|&&y| y == 1).count();
        let negatives = labels.len() - positives;
        if positives == 0
            || negatives == 0
            || labels.len() != scores.len()
            || scores.iter().any(|s| !s.is_finite())
        {
            return None;
        }
        let mut order: Vec<usize> = (0..labels.len()).collect();
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        // Walk down the scores a tie group at a time.
        let (mut tp, mut fp) = (0usize, 0usize);
        let (mut u, mut ap, mut last_recall) = (0.0, 0.0, 0.0);
        let mut k = 0;
        while k < order.len() {
            let mut end = k;
            let (mut group_tp, mut group_fp) = (0usize, 0usize);
            while end < order.len() && scores[order[end]] == scores[order[k]] {
                match labels[order[end]] == 1 {
                    true => group_tp += 1,
                    false => group_fp += 1,
                }
                end += 1;
            }
            // Negatives of this group sit below every earlier positive, and
            // tie with the group's own positives.
            u += group_fp as f64 * (tp as f64 + 0.5 * group_tp as f64);
            tp += group_tp;
            fp += group_fp;
            let recall = tp as f64 / positives as f64;
            ap += (recall - last_recall) * tp as f64 / (tp + fp) as f64;
            last_recall = recall;
            k = end;
        }
        Some(Ranking {
            roc_auc: u / (positives as f64 * negatives as f64),
            average_precision: ap,
            positives,
        })
    }
}

impl Metrics {
    /// From true labels and predictions in `0..names.len()`.
    pub fn from_predictions(labels: &[usize], predictions: &[usize], names: &[String]) -> Self {
        let k = names.len();
        let mut confusion = vec![vec![0usize; k]; k];
        for (&y, &p) in labels.iter().zip(predictions) {
            if y < k && p < k {
                confusion[y][p] += 1;
            }
        }
        let n = labels.len();
        let correct: usize = (0..k).map(|c| confusion[c][c]).sum();
        let per_class: Vec<ClassMetrics> = (0..k)
            .map(|c| {
                let tp = confusion[c][c] as f64;
                let predicted: usize = (0..k).map(|r| confusion[r][c]).sum();
                let support: usize = confusion[c].iter().sum();
                let precision = if predicted > 0 {
                    tp / predicted as f64
                } else {
                    0.0
                };
                let recall = if support > 0 {
                    tp / support as f64
                } else {
                    0.0
                };
                let f1 = if precision + recall > 0.0 {
                    2.0 * precision * recall / (precision + recall)
                } else {
                    0.0
                };
                ClassMetrics {
                    name: names[c].clone(),
                    precision,
                    recall,
                    f1,
                    support,
                }
            })
            .collect();
        let present: Vec<&ClassMetrics> = per_class.iter().filter(|c| c.support > 0).collect();
        let absent_classes = per_class
            .iter()
            .filter(|c| c.support == 0)
            .map(|c| c.name.clone())
            .collect();
        let mean = |f: fn(&ClassMetrics) -> f64| {
            present.iter().map(|c| f(c)).sum::<f64>() / present.len().max(1) as f64
        };
        Metrics {
            accuracy: correct as f64 / n.max(1) as f64,
            macro_precision: mean(|c| c.precision),
            macro_recall: mean(|c| c.recall),
            macro_f1: mean(|c| c.f1),
            per_class,
            confusion,
            samples: n,
            absent_classes,
            ranking: None,
        }
    }
}

/// Mean and (sample) standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (0.0, 0.0);
    }
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

#[cfg(test)]
mod tests {
    /// Sorted scores 0.9 (+), 0.8 (-), 0.7 (+), 0.1 (-): 3 of the 4
    /// positive-negative pairs are in order, AUC 3/4; precision at each
    /// positive is 1 and 2/3, recall steps of 1/2: AP = 1/2 + 1/3.
    #[test]
    fn ranking_figures_equal_the_hand_computation_with_ties_counted_half() {
        let r = Ranking::of(&[1, 0, 1, 0], &[0.9, 0.8, 0.7, 0.1]).unwrap();
        assert!((r.roc_auc - 0.75).abs() < 1e-12, "{r:?}");
        assert!(
            (r.average_precision - (0.5 + 1.0 / 3.0)).abs() < 1e-12,
            "{r:?}"
        );
        assert_eq!(r.positives, 2);
        // A tie of a positive and a negative is half a pair, and one threshold.
        let t = Ranking::of(&[1, 0], &[0.5, 0.5]).unwrap();
        assert_eq!((t.roc_auc, t.average_precision), (0.5, 0.5));
        // Reversed scores: every pair out of order.
        let w = Ranking::of(&[1, 0, 1, 0], &[0.1, 0.7, 0.2, 0.9]).unwrap();
        assert_eq!(w.roc_auc, 0.0);
        assert!(Ranking::of(&[0, 0], &[0.1, 0.2]).is_none());
        assert!(Ranking::of(&[1, 0], &[f64::NAN, 0.2]).is_none());
    }

    use super::*;

    #[test]
    fn hand_computed_confusion_and_f1() {
        // Reference computed by hand (and matches sklearn.metrics.classification_report):
        // y = [0,0,0,1,1,2], p = [0,0,1,1,2,2]
        // class 0: P 2/2, R 2/3, F1 0.8; class 1: P 1/2, R 1/2, F1 0.5; class 2: P 1/2, R 1, F1 2/3.
        let names: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let m = Metrics::from_predictions(&[0, 0, 0, 1, 1, 2], &[0, 0, 1, 1, 2, 2], &names);
        assert_eq!(
            m.confusion,
            vec![vec![2, 1, 0], vec![0, 1, 1], vec![0, 0, 1]]
        );
        assert!((m.accuracy - 4.0 / 6.0).abs() < 1e-12);
        assert!((m.per_class[0].f1 - 0.8).abs() < 1e-12);
        assert!((m.per_class[1].f1 - 0.5).abs() < 1e-12);
        assert!((m.per_class[2].f1 - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.macro_f1 - (0.8 + 0.5 + 2.0 / 3.0) / 3.0).abs() < 1e-12);
        assert!((m.macro_precision - (1.0 + 0.5 + 0.5) / 3.0).abs() < 1e-12);
        assert!(m.absent_classes.is_empty());
        let (mu, sd) = mean_std(&[0.83, 0.80, 0.86]);
        assert!((mu - 0.83).abs() < 1e-12 && (sd - 0.03).abs() < 1e-9);
    }

    #[test]
    fn macro_averages_skip_classes_the_data_does_not_hold() {
        // A slip / safe dataset under the three-class head. Hand-computed:
        // y = [0,0,1,1], p = [0,1,1,2]; slip P 1 R 1/2 F1 2/3; safe P 1/2 R 1/2 F1 1/2;
        // over_force absent (one false prediction of it).
        let names: Vec<String> = ["slip", "safe", "over_force"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let m = Metrics::from_predictions(&[0, 0, 1, 1], &[0, 1, 1, 2], &names);
        assert_eq!(m.absent_classes, vec!["over_force".to_string()]);
        assert!((m.macro_f1 - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12);
        assert!((m.macro_recall - 0.5).abs() < 1e-12);
        assert!((m.accuracy - 0.5).abs() < 1e-12);
    }
}
