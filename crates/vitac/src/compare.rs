//! Paired comparison of runs tested on one split (`vitac compare`): per row
//! (a model or ablation, one run per training seed), test accuracy and macro
//! F1 as mean (sd) over seeds; against a reference row, the paired
//! difference with a 95 % interval and McNemar's exact test.
//!
//! Rows pair run by run (the k-th run of a row with the k-th of the
//! reference: the same seed; a row of one run, such as a baseline, with
//! every run) and sample by sample, which needs the runs to
//! share their test samples (`--split-seed`); a mismatch is an error, never a
//! silent unpaired comparison. The interval and the test pool the discordant
//! samples of every pair: with several seeds the same test episode counts
//! once per seed, so they speak for these test episodes, and the seeds' sd
//! beside them says how much training noise adds.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::eval::metrics::{mean_std, Metrics};
use crate::train::{read_json, RunDir, SamplePredictions, TrainError};

/// One row of a comparison: a name and its runs, one per seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub name: String,
    pub runs: Vec<PathBuf>,
}

impl Row {
    /// `NAME=DIR[,DIR...]`; a DIR holding `seed-*` folders (`train --seeds K`)
    /// stands for them, in seed order.
    pub fn parse(text: &str) -> Result<Row, TrainError> {
        let (name, dirs) = text.split_once('=').ok_or_else(|| {
            TrainError::Invalid(format!("--row {text:?}: expected NAME=DIR[,DIR...]"))
        })?;
        let mut runs = Vec::new();
        for d in dirs.split(',').filter(|d| !d.is_empty()) {
            runs.extend(seed_folders(Path::new(d))?);
        }
        if name.is_empty() || runs.is_empty() {
            return Err(TrainError::Invalid(format!(
                "--row {text:?}: expected NAME=DIR[,DIR...]"
            )));
        }
        Ok(Row {
            name: name.to_string(),
            runs,
        })
    }
}

/// A run folder (or a baseline's, `vitac baseline`), or the `seed-N` run
/// folders inside it ordered by N.
fn seed_folders(dir: &Path) -> Result<Vec<PathBuf>, TrainError> {
    let run = RunDir::new(dir);
    if run.holds_run() || run.test_predictions().exists() {
        return Ok(vec![dir.to_path_buf()]);
    }
    let entries = std::fs::read_dir(dir).map_err(|e| TrainError::file(dir, e))?;
    let mut seeds: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let n = name.strip_prefix("seed-")?.parse().ok()?;
            Some((n, e.path()))
        })
        .collect();
    seeds.sort();
    if seeds.is_empty() {
        return Err(TrainError::file(
            dir,
            "is neither a run folder nor a folder of seed-N runs",
        ));
    }
    Ok(seeds.into_iter().map(|(_, p)| p).collect())
}

/// A row's paired difference from the reference, pooled over its pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct PairedDifference {
    /// Accuracy of the row minus the reference's, over all paired samples.
    pub difference: f64,
    /// 95 % Wald interval of the paired difference of proportions.
    pub interval: (f64, f64),
    /// Samples only the reference got right, and only this row.
    pub reference_only: usize,
    pub row_only: usize,
    /// Two-sided exact McNemar p-value (binomial test on the discordant samples).
    pub p_value: f64,
}

/// One row's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct RowResult {
    pub name: String,
    /// Distinct runs of the row (1 for a baseline paired with every seed).
    pub runs: usize,
    pub accuracies: Vec<f64>,
    /// (mean, sd) over the row's runs.
    pub accuracy: (f64, f64),
    pub macro_f1: (f64, f64),
    /// Precision, recall and F1 of the class asked for, means over runs.
    pub class: Option<(f64, f64, f64)>,
    /// ROC AUC and average precision of a two-class head's second class,
    /// means over the runs that kept scores.
    pub ranking: Option<(f64, f64)>,
    /// None for the reference row.
    pub against_reference: Option<PairedDifference>,
    /// Accuracy per value of each grouping of the test samples (`object`,
    /// `hardness`, `vision_quality`, ...: see `SamplePredictions::groups`),
    /// mean over the row's runs.
    pub per_group: BTreeMap<String, Vec<(String, f64)>>,
}

/// A comparison table.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    pub head: String,
    /// The class whose precision, recall and F1 rows carry (`--class`).
    pub class: Option<String>,
    pub reference: String,
    pub samples: usize,
    pub rows: Vec<RowResult>,
    /// The groupings `markdown` breaks accuracy down by (default: `object`).
    pub breakdowns: Vec<String>,
}

/// One run's test predictions for `head` (None: the first head).
fn load(run: &Path, head: Option<&str>) -> Result<(SamplePredictions, usize), TrainError> {
    let path = RunDir::new(run).test_predictions();
    if !path.exists() {
        return Err(TrainError::file(
            &path,
            "is missing (the run did not finish, or was trained by an older vitac)",
        ));
    }
    let p: SamplePredictions = read_json(&path)?;
    let h = match head {
        Some(name) => p
            .heads
            .iter()
            .position(|h| h.head == name)
            .ok_or_else(|| TrainError::file(&path, format!("has no head {name:?}")))?,
        None => 0,
    };
    if p.heads.is_empty() {
        return Err(TrainError::file(&path, "holds no head"));
    }
    Ok((p, h))
}

/// Compares `rows` against the row named `reference` on `head`, with the
/// precision, recall and F1 of the class named `class` where given.
pub fn compare(
    rows: &[Row],
    reference: &str,
    head: Option<&str>,
    class: Option<&str>,
) -> Result<Comparison, TrainError> {
    let r = rows
        .iter()
        .position(|row| row.name == reference)
        .ok_or_else(|| {
            TrainError::Invalid(format!(
                "the reference {reference:?} is none of the rows ({})",
                rows.iter()
                    .map(|r| r.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?;
    let seeds = rows[r].runs.len();
    // A row of one run (a baseline, which seeds do not change) pairs with
    // every run of the reference.
    let rows: Vec<Row> = rows
        .iter()
        .map(|row| match row.runs.as_slice() {
            [one] if seeds > 1 => Row {
                name: row.name.clone(),
                runs: vec![one.clone(); seeds],
            },
            _ => row.clone(),
        })
        .collect();
    let rows = rows.as_slice();
    let loaded = rows
        .iter()
        .map(|row| {
            row.runs
                .iter()
                .map(|run| load(run, head))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<Vec<_>, _>>()?;
    let (first, h0) = &loaded[r][0];
    let head_name = first.heads[*h0].head.clone();
    for (row, runs) in rows.iter().zip(&loaded) {
        if runs.len() != rows[r].runs.len() {
            return Err(TrainError::Invalid(format!(
                "row {:?} has {} runs and the reference {}: rows pair run by run (seed by seed)",
                row.name,
                runs.len(),
                rows[r].runs.len()
            )));
        }
        for (run, (p, _)) in row.runs.iter().zip(runs) {
            if p.samples != first.samples {
                return Err(TrainError::Invalid(format!(
                    "{} was tested on other samples than {}: train them on one split (--split-seed)",
                    run.display(),
                    rows[r].runs[0].display()
                )));
            }
        }
    }
    let correct = |(p, h): &(SamplePredictions, usize)| -> Vec<bool> {
        let hr = &p.heads[*h];
        hr.labels
            .iter()
            .zip(&hr.predicted)
            .map(|(a, b)| a == b)
            .collect()
    };
    let results: Vec<RowResult> = rows
        .iter()
        .zip(&loaded)
        .enumerate()
        .map(|(i, (row, runs))| {
            let accuracies: Vec<f64> = runs
                .iter()
                .map(|run| {
                    let c = correct(run);
                    c.iter().filter(|&&x| x).count() as f64 / c.len().max(1) as f64
                })
                .collect();
            let metrics: Vec<Metrics> = runs
                .iter()
                .map(|(p, h)| head_metrics(&p.heads[*h]))
                .collect();
            let f1s: Vec<f64> = metrics.iter().map(|m| m.macro_f1).collect();
            let class = class.and_then(|name| class_means(&metrics, name));
            let ranking = ranking_means(&metrics);
            let against_reference = (i != r).then(|| {
                let pairs = runs
                    .iter()
                    .zip(&loaded[r])
                    .map(|(a, b)| (correct(a), correct(b)));
                paired(pairs)
            });
            let per_group = per_group_means(runs);
            RowResult {
                per_group,
                name: row.name.clone(),
                runs: row
                    .runs
                    .iter()
                    .collect::<std::collections::BTreeSet<_>>()
                    .len(),
                accuracy: mean_std(&accuracies),
                macro_f1: mean_std(&f1s),
                class,
                ranking,
                accuracies,
                against_reference,
            }
        })
        .collect();
    if let Some(name) = class {
        if results.iter().all(|r| r.class.is_none()) {
            return Err(TrainError::Invalid(format!(
                "no run of the comparison has a class {name:?} in head {head_name:?}"
            )));
        }
    }
    Ok(Comparison {
        head: head_name,
        class: class.map(str::to_string),
        reference: reference.to_string(),
        samples: first.samples.len(),
        rows: results,
        breakdowns: vec![crate::train::predict::OBJECT_GROUP.to_string()],
    })
}

/// Accuracy per value of every grouping, mean over runs (values in name order).
fn per_group_means(runs: &[(SamplePredictions, usize)]) -> BTreeMap<String, Vec<(String, f64)>> {
    let keys = runs
        .first()
        .map(|(p, _)| p.group_names())
        .unwrap_or_default();
    keys.into_iter()
        .map(|key| {
            let mut sums: BTreeMap<String, (f64, usize)> = Default::default();
            for (p, h) in runs {
                for o in p.per_group(&key, *h) {
                    let e = sums.entry(o.object.clone()).or_default();
                    e.0 += o.accuracy();
                    e.1 += 1;
                }
            }
            let means = sums
                .into_iter()
                .map(|(o, (sum, n))| (o, sum / n.max(1) as f64))
                .collect();
            (key, means)
        })
        .filter(|(_, means): &(String, Vec<(String, f64)>)| !means.is_empty())
        .collect()
}

/// Metrics of one run's head, with its class names where the file has them.
fn head_metrics(hr: &crate::train::predict::HeadRecord) -> Metrics {
    let k = hr
        .labels
        .iter()
        .chain(&hr.predicted)
        .max()
        .map_or(1, |m| m + 1)
        .max(hr.classes.len());
    let names: Vec<String> = (0..k)
        .map(|c| hr.classes.get(c).cloned().unwrap_or_else(|| c.to_string()))
        .collect();
    let mut m = Metrics::from_predictions(&hr.labels, &hr.predicted, &names);
    m.ranking = crate::eval::metrics::Ranking::of(&hr.labels, &hr.scores);
    m
}

/// Mean ROC AUC and average precision over the runs that have them.
fn ranking_means(metrics: &[Metrics]) -> Option<(f64, f64)> {
    let r: Vec<_> = metrics.iter().filter_map(|m| m.ranking.as_ref()).collect();
    let n = r.len() as f64;
    (n > 0.0).then(|| {
        (
            r.iter().map(|r| r.roc_auc).sum::<f64>() / n,
            r.iter().map(|r| r.average_precision).sum::<f64>() / n,
        )
    })
}

/// Mean precision, recall and F1 of class `name` over runs that have it.
fn class_means(metrics: &[Metrics], name: &str) -> Option<(f64, f64, f64)> {
    let per: Vec<_> = metrics
        .iter()
        .filter_map(|m| m.per_class.iter().find(|c| c.name == name))
        .collect();
    let n = per.len() as f64;
    (n > 0.0).then(|| {
        (
            per.iter().map(|c| c.precision).sum::<f64>() / n,
            per.iter().map(|c| c.recall).sum::<f64>() / n,
            per.iter().map(|c| c.f1).sum::<f64>() / n,
        )
    })
}

/// Pooled paired difference of (row, reference) correctness vectors.
fn paired(pairs: impl Iterator<Item = (Vec<bool>, Vec<bool>)>) -> PairedDifference {
    let (mut row_only, mut reference_only, mut n) = (0usize, 0usize, 0usize);
    for (row, reference) in pairs {
        for (a, b) in row.iter().zip(&reference) {
            row_only += (*a && !*b) as usize;
            reference_only += (!*a && *b) as usize;
            n += 1;
        }
    }
    let nf = n.max(1) as f64;
    let (c, b) = (row_only as f64, reference_only as f64);
    let difference = (c - b) / nf;
    let se = ((b + c) - (c - b).powi(2) / nf).max(0.0).sqrt() / nf;
    PairedDifference {
        difference,
        interval: (difference - 1.96 * se, difference + 1.96 * se),
        reference_only,
        row_only,
        p_value: mcnemar_exact(reference_only, row_only),
    }
}

/// Two-sided exact McNemar test: twice the binomial(b + c, 1/2) tail at
/// min(b, c), capped at 1.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // ln pmf(0) = n ln(1/2); pmf(i + 1) = pmf(i) (n - i) / (i + 1).
    let mut ln_pmf = n as f64 * 0.5f64.ln();
    let mut tail = 0.0;
    for i in 0..=k {
        tail += ln_pmf.exp();
        ln_pmf += ((n - i) as f64 / (i + 1) as f64).ln();
    }
    (2.0 * tail).min(1.0)
}

impl Comparison {
    /// The table as Markdown.
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let _ = writeln!(
            md,
            "head {}, {} test samples per run, reference: {}\n",
            self.head, self.samples, self.reference
        );
        if self.rows.iter().any(|r| r.accuracies.len() > 1) {
            let _ = writeln!(
                md,
                "(several seeds: the interval and p pool every seed's pass over the same test episodes, so they are optimistic; the sd over seeds shows the training noise)\n"
            );
        }
        let class_header = self
            .class
            .as_ref()
            .map_or(String::new(), |c| format!(" {c} precision / recall / F1 |"));
        let ranked = self.rows.iter().any(|r| r.ranking.is_some());
        let ranking_header = match ranked {
            true => " ROC AUC / average precision |",
            false => "",
        };
        let _ = writeln!(
            md,
            "| row | runs | accuracy mean (sd) | macro F1 mean (sd) |{class_header}{ranking_header} difference vs reference [95 % CI] | only reference right / only row right | McNemar p |"
        );
        let rule = match (self.class.is_some(), ranked) {
            (true, true) => "---|---|",
            (true, false) | (false, true) => "---|",
            (false, false) => "",
        };
        let _ = writeln!(md, "|---|---|---|---|{rule}---|---|---|");
        for r in &self.rows {
            let distinct = r.runs > 1;
            let pct = |(m, s): (f64, f64)| match distinct {
                true => format!("{:.1} % ({:.1})", 100.0 * m, 100.0 * s),
                false => format!("{:.1} %", 100.0 * m),
            };
            let (diff, disc, p) = match &r.against_reference {
                Some(d) => (
                    format!(
                        "{:+.1} [{:+.1}, {:+.1}]",
                        100.0 * d.difference,
                        100.0 * d.interval.0,
                        100.0 * d.interval.1
                    ),
                    format!("{} / {}", d.reference_only, d.row_only),
                    format!("{:.3}", d.p_value),
                ),
                None => ("reference".into(), "".into(), "".into()),
            };
            let class = match (&self.class, r.class) {
                (Some(_), Some((p, rc, f))) => format!(
                    " {:.1} / {:.1} / {:.1} % |",
                    100.0 * p,
                    100.0 * rc,
                    100.0 * f
                ),
                (Some(_), None) => " - |".into(),
                (None, _) => String::new(),
            };
            let ranking = match (ranked, r.ranking) {
                (true, Some((auc, ap))) => format!(" {auc:.3} / {ap:.3} |"),
                (true, None) => " - |".into(),
                (false, _) => String::new(),
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} |{class}{ranking} {diff} | {disc} | {p} |",
                r.name,
                r.runs,
                pct(r.accuracy),
                pct(r.macro_f1)
            );
        }
        for key in &self.breakdowns {
            self.breakdown_markdown(key, &mut md);
        }
        md
    }

    /// Rows by the values of grouping `key`, where every row has the same few values.
    fn breakdown_markdown(&self, key: &str, md: &mut String) {
        fn of<'a>(r: &'a RowResult, key: &str) -> &'a [(String, f64)] {
            r.per_group.get(key).map_or(&[], |v| v.as_slice())
        }
        let Some(first) = self.rows.first() else {
            return;
        };
        let values: Vec<&String> = of(first, key).iter().map(|(o, _)| o).collect();
        let same = self
            .rows
            .iter()
            .all(|r| of(r, key).iter().map(|(o, _)| o).eq(values.iter().copied()));
        if values.is_empty() || values.len() > 30 || !same {
            return;
        }
        let names: Vec<&str> = values.iter().map(|o| o.as_str()).collect();
        let _ = writeln!(
            md,
            "\naccuracy per {key} (mean over runs)\n\n| row | {} |\n|---|{}",
            names.join(" | "),
            "---|".repeat(names.len())
        );
        for r in &self.rows {
            let cells: Vec<String> = of(r, key)
                .iter()
                .map(|(_, a)| format!("{:.1} %", 100.0 * a))
                .collect();
            let _ = writeln!(md, "| {} | {} |", r.name, cells.join(" | "));
        }
    }

    /// The table as CSV (fractions, not percentages).
    pub fn csv(&self) -> String {
        let mut out = String::from(
            "row,runs,accuracy_mean,accuracy_sd,macro_f1_mean,macro_f1_sd,class_precision,class_recall,class_f1,roc_auc,average_precision,difference,ci_low,ci_high,reference_only,row_only,mcnemar_p\n",
        );
        for r in &self.rows {
            let d = r.against_reference.as_ref();
            let _ = writeln!(
                out,
                "{},{},{:.4},{:.4},{:.4},{:.4},{},{},{},{},{},{},{},{},{},{},{}",
                r.name,
                r.runs,
                r.accuracy.0,
                r.accuracy.1,
                r.macro_f1.0,
                r.macro_f1.1,
                r.class.map_or(String::new(), |c| format!("{:.4}", c.0)),
                r.class.map_or(String::new(), |c| format!("{:.4}", c.1)),
                r.class.map_or(String::new(), |c| format!("{:.4}", c.2)),
                r.ranking.map_or(String::new(), |c| format!("{:.4}", c.0)),
                r.ranking.map_or(String::new(), |c| format!("{:.4}", c.1)),
                d.map_or(String::new(), |d| format!("{:.4}", d.difference)),
                d.map_or(String::new(), |d| format!("{:.4}", d.interval.0)),
                d.map_or(String::new(), |d| format!("{:.4}", d.interval.1)),
                d.map_or(String::new(), |d| d.reference_only.to_string()),
                d.map_or(String::new(), |d| d.row_only.to_string()),
                d.map_or(String::new(), |d| format!("{:.4}", d.p_value)),
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-computed: b = 2, c = 8, n = 10: P(X <= 2) = (1 + 10 + 45) / 1024,
    /// p = 112 / 1024 = 0.109375.
    #[test]
    fn mcnemar_matches_the_binomial_tail() {
        assert!((mcnemar_exact(2, 8) - 112.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(8, 2) - 112.0 / 1024.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // b = 0, c = 20: 2 / 2^20.
        assert!((mcnemar_exact(0, 20) - 2.0 / 1048576.0).abs() < 1e-15);
        // Large n stays finite (no underflow of 2^-n in the first term).
        let p = mcnemar_exact(500, 600);
        assert!(p > 0.0 && p < 0.01, "{p}");
    }

    #[test]
    fn paired_difference_counts_discordant_samples() {
        let row = vec![true, true, true, false, true];
        let reference = vec![true, false, false, false, true];
        let d = paired(std::iter::once((row, reference)));
        assert_eq!((d.reference_only, d.row_only), (0, 2));
        assert!((d.difference - 0.4).abs() < 1e-12);
        assert!(d.interval.0 < 0.4 && d.interval.1 > 0.4);
    }

    /// Run 1: mug 2 of 2, cup 0 of 1; run 2: mug 1 of 2, cup 1 of 1.
    /// Means: cup (0 + 1) / 2 = 0.5, mug (1 + 0.5) / 2 = 0.75.
    #[test]
    fn per_object_accuracy_averages_runs_object_by_object() {
        let run = |predicted: Vec<usize>| SamplePredictions {
            samples: (0..3).map(|i| (format!("ep{i}"), 1.0)).collect(),
            objects: vec!["mug".into(), "cup".into(), "mug".into()],
            groups: Default::default(),
            heads: vec![crate::train::predict::HeadRecord {
                head: "outcome".into(),
                classes: vec![],
                labels: vec![1, 0, 1],
                predicted,
                scores: vec![],
            }],
        };
        let runs = [(run(vec![1, 1, 1]), 0), (run(vec![1, 0, 0]), 0)];
        let one = runs[0].0.per_object(0);
        assert_eq!(
            (one[1].object.as_str(), one[1].correct, one[1].samples),
            ("mug", 2, 2)
        );
        assert_eq!(
            per_group_means(&runs)["object"],
            vec![("cup".to_string(), 0.5), ("mug".to_string(), 0.75)]
        );
    }

    /// Labels 1, 0, 1 scored 0.9, 0.8, 0.1: one of the two positives above
    /// the negative, AUC 1/2; precision 1 at recall 1/2, 2/3 at recall 1:
    /// AP 1/2 + 1/3. Scores 0.9, 0.2, 0.8 rank perfectly: AUC 1, AP 1.
    /// The row's figures are the means over its runs.
    #[test]
    fn ranking_figures_of_a_row_are_means_over_its_runs() {
        let head = |scores: Vec<f64>| crate::train::predict::HeadRecord {
            head: "slip".into(),
            classes: vec!["no_slip".into(), "slip".into()],
            labels: vec![1, 0, 1],
            predicted: vec![1, 1, 0],
            scores,
        };
        let metrics =
            [head(vec![0.9, 0.8, 0.1]), head(vec![0.9, 0.2, 0.8])].map(|h| head_metrics(&h));
        let (auc, ap) = ranking_means(&metrics).unwrap();
        assert!((auc - 0.75).abs() < 1e-12, "{auc}");
        assert!((ap - (0.5 + 1.0 / 3.0 + 1.0) / 2.0).abs() < 1e-12, "{ap}");
        // Files without scores have no ranking.
        assert!(ranking_means(&[head_metrics(&head(vec![]))]).is_none());
    }
}
