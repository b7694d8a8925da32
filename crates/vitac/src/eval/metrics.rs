//! Classification metrics the papers report: accuracy, macro and per-class
//! precision / recall / F1, and the confusion matrix.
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
