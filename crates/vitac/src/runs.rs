//! Training runs as the CLI and the quick start ask for them: pick the data
//! (a dataset folder or the simulator in memory), apply `--set` settings
//! to a model preset, train one run per seed, write each run's report and
//! figures, and aggregate `--seeds K` as mean and standard deviation.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use vitac_models::ModelConfig;

use crate::eval::metrics::{mean_std, Metrics};
use crate::report;
use crate::train::checkpoint::write_atomic;
use crate::train::{self, RunDir, Source, TrainConfig, TrainError, TrainOptions, TrainOutcome};

/// Applies `--set key=value` settings to a model config, in order. A key
/// names a field of the model's config (dotted for nested fields, a number
/// for a list element: `task.heads.0.loss_weight`); a value is read as JSON
/// (numbers, `true`, lists, objects) or else taken as a string. Each setting
/// is checked as it is applied, so an error names the key that broke it.
pub fn apply_settings(model: &mut ModelConfig, settings: &[String]) -> Result<(), TrainError> {
    for setting in settings {
        let (key, raw) = setting
            .split_once('=')
            .ok_or_else(|| TrainError::Invalid(format!("--set {setting}: expected key=value")))?;
        let mut tree =
            serde_json::to_value(&*model).map_err(|e| TrainError::Invalid(e.to_string()))?;
        let slot = field_mut(&mut tree, key, model.name())?;
        *slot = serde_json::from_str(raw).unwrap_or_else(|_| serde_json::Value::String(raw.into()));
        *model = serde_json::from_value(tree)
            .map_err(|e| TrainError::Invalid(format!("--set {key}={raw}: {e}")))?;
    }
    model.validate()?;
    Ok(())
}

/// The value at dotted `key` inside `tree`, or an error listing the fields there.
fn field_mut<'a>(
    tree: &'a mut serde_json::Value,
    key: &str,
    model: &str,
) -> Result<&'a mut serde_json::Value, TrainError> {
    let mut at = tree;
    let mut path = Vec::new();
    for part in key.split('.') {
        path.push(part);
        let here = path.join(".");
        at = match at {
            serde_json::Value::Object(map) => {
                let known: Vec<String> = map.keys().filter(|k| *k != "model").cloned().collect();
                if part == "model" || !map.contains_key(part) {
                    return Err(TrainError::Invalid(format!(
                        "--set {here}: {model} has no field {part:?}; the fields there: {}",
                        known.join(", ")
                    )));
                }
                map.get_mut(part).expect("checked above")
            }
            serde_json::Value::Array(items) => {
                let n = items.len();
                let i: usize = part.parse().map_err(|_| {
                    TrainError::Invalid(format!(
                        "--set {here}: a list: expected an index below {n}"
                    ))
                })?;
                items.get_mut(i).ok_or_else(|| {
                    TrainError::Invalid(format!(
                        "--set {here}: a list of {n}: expected an index below {n}"
                    ))
                })?
            }
            other => {
                return Err(TrainError::Invalid(format!(
                    "--set {here}: {} is a value ({other}), not a group of fields",
                    path[..path.len() - 1].join(".")
                )))
            }
        };
    }
    Ok(at)
}

/// Where the episodes come from.
#[derive(Debug, Clone)]
pub enum DataSpec {
    Folder(PathBuf),
    Sim {
        preset: String,
        episodes: usize,
        seed: u64,
        /// Fresh training episodes every epoch after the first.
        online: bool,
    },
}

/// The simulator's online mode: fresh episodes of the same objects.
struct SimRedraw {
    preset: vitac_sim::Preset,
    count: usize,
    seed: u64,
}

impl crate::train::data::Redraw for SimRedraw {
    fn redraw(
        &self,
        epoch: u64,
        index: usize,
        within: Option<vitac_data::prep::Window>,
    ) -> vitac_data::Episode {
        let i = vitac_sim::online_index(&self.preset, self.count, epoch, index);
        let frames = within.map_or(vitac_sim::Frames::All, vitac_sim::Frames::Within);
        vitac_sim::episode_with(&self.preset, self.seed, i, frames)
    }
}

/// Loads or simulates the episodes.
pub fn load_source(spec: &DataSpec, quiet: bool) -> Result<Source, TrainError> {
    match spec {
        DataSpec::Folder(dir) => Ok(Source::Disk(vitac_data::Dataset::open(dir)?)),
        DataSpec::Sim {
            preset,
            episodes,
            seed,
            online,
        } => {
            let p = vitac_sim::Preset::by_name(preset)
                .map_err(|e| TrainError::Invalid(e.to_string()))?;
            let pb = crate::progress::bar(*episodes as u64, "simulate", quiet);
            let eps = vitac_sim::simulate(&p, *episodes, *seed, &|| pb.inc(1));
            pb.finish_and_clear();
            let mode = if *online {
                ", fresh training episodes every epoch"
            } else {
                ""
            };
            Ok(Source::Memory {
                name: format!("{preset} (simulated, {episodes} episodes, seed {seed}{mode})"),
                classes: p.class_names(),
                episodes: eps,
                redraw: online.then(|| {
                    std::sync::Arc::new(SimRedraw {
                        preset: p.clone(),
                        count: *episodes,
                        seed: *seed,
                    }) as std::sync::Arc<dyn crate::train::data::Redraw>
                }),
            })
        }
    }
}

/// Test accuracy per held-out object of each head (the VTFSA paper's Fig.
/// 7): a table in the report and `per_object*.png`.
fn per_object_section(
    dir: &RunDir,
    task: &vitac_data::task::TaskSpec,
    md: &mut String,
) -> Result<(), TrainError> {
    let path = dir.test_predictions();
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let preds: train::SamplePredictions =
        serde_json::from_str(&text).map_err(|e| TrainError::file(&path, e))?;
    for (h, head) in task.heads.iter().enumerate() {
        let rows = preds.per_object(h);
        if rows.is_empty() {
            continue;
        }
        let name = RunDir::per_object_name(&head.name, task.heads.len());
        let title = format!("{} accuracy per held-out object", head.name);
        crate::report::per_object_chart(&rows, &title)
            .map_err(|e| TrainError::file(dir.root(), e.to_string()))?
            .save_png(&dir.root().join(&name))
            .map_err(|e| TrainError::file(dir.root(), e))?;
        let _ = writeln!(
            md,
            "### {title}\n\n| object | accuracy | samples |\n|---|---|---|"
        );
        for r in &rows {
            let _ = writeln!(
                md,
                "| {} | {:.1} % | {} |",
                r.object,
                100.0 * r.accuracy(),
                r.samples
            );
        }
        let _ = writeln!(md, "\n![{title}]({name})\n");
    }
    Ok(())
}

/// Writes `report.md` and the figures of one finished run.
pub fn write_run_report(
    out: &TrainOutcome,
    cfg: &TrainConfig,
    data: &str,
) -> Result<(), TrainError> {
    let dir = RunDir::new(&out.run_dir);
    report::write_figures(&dir, &out.history, out.test.as_deref())
        .map_err(|e| TrainError::file(dir.root(), e))?;
    let task = cfg.model.task();
    let mut md = String::new();
    let _ = writeln!(md, "# {} run\n", cfg.model.name());
    let _ = writeln!(md, "- data: {data}\n- heads: {}\n- inputs: {}\n- sampling: {:?}\n- split: {:?}\n- parameters: {}\n- GFLOPs per forward (batch 1): {:.3}\n- epochs run: {} (best: {})\n- wall time: {:.1} s\n", task.heads_summary(), task.inputs_summary(), task.sampling, cfg.split, out.parameters, cfg.model.flops() / 1e9, out.history.len(), out.best_epoch, out.seconds);
    if let Some(r) = &out.init_report {
        let _ = writeln!(
            md,
            "- initialised from {}: {} tensors loaded, {} re-initialised ({})\n",
            r.from,
            r.loaded.len(),
            r.reinitialised.len(),
            r.reinitialised.join(", ")
        );
    }
    for w in &out.weights {
        let _ = writeln!(
            md,
            "- {} from {}: {} tensors loaded, {} kept as initialised{}, {} of the file unused{}\n",
            w.part,
            w.file,
            w.loaded,
            w.missing.len(),
            if w.missing.is_empty() {
                String::new()
            } else {
                format!(" ({})", w.missing.join(", "))
            },
            w.unused.len(),
            if w.unused.is_empty() {
                String::new()
            } else {
                format!(" ({})", w.unused.join(", "))
            },
        );
    }
    if let Some(m) = &out.test {
        let _ = writeln!(
            md,
            "## Test metrics (best checkpoint)\n\n{}",
            report::heads_markdown(m)
        );
    }
    if matches!(cfg.split, crate::train::SplitKind::HeldOutObjects { .. }) {
        per_object_section(&dir, &task, &mut md)?;
    }
    let _ = writeln!(md, "![learning curves]({})\n", RunDir::LEARNING_CURVES);
    for h in &task.heads {
        let _ = writeln!(
            md,
            "![confusion {0}]({1})\n",
            h.name,
            RunDir::confusion_name(&h.name, task.heads.len())
        );
    }
    let _ = writeln!(md, "## Epochs\n\n| epoch | lr | train loss | train acc | val loss | val acc | val macro F1 | s |\n|---|---|---|---|---|---|---|---|");
    for h in &out.history {
        let _ = writeln!(
            md,
            "| {} | {:.2e} | {:.4} | {:.3} | {:.4} | {:.3} | {:.3} | {:.1} |",
            h.epoch,
            h.lr,
            h.train_loss,
            h.train_accuracy,
            h.val_loss,
            h.val_accuracy,
            h.val_macro_f1,
            h.seconds
        );
    }
    write_atomic(&dir.report(), md.as_bytes())
}

/// Trains `seeds` runs (seed, seed + 1, ...) under `out` (a single run: `out` itself).
pub fn train_seeds(
    cfg: &TrainConfig,
    source: &Source,
    out: &Path,
    seeds: usize,
    opts: &TrainOptions,
) -> Result<Vec<TrainOutcome>, TrainError> {
    let mut outcomes = Vec::new();
    for k in 0..seeds.max(1) {
        let mut c = cfg.clone();
        c.seed = cfg.seed + k as u64;
        let dir = if seeds > 1 {
            out.join(format!("seed-{}", c.seed))
        } else {
            out.to_path_buf()
        };
        std::fs::create_dir_all(&dir).map_err(|e| TrainError::file(&dir, e))?;
        // Resuming: a run not begun yet (a seed after the interrupted one)
        // starts.
        let opts = &TrainOptions {
            resume: opts.resume && RunDir::new(&dir).holds_run(),
            ..opts.clone()
        };
        let o = train::train(&c, source, &dir, opts)?;
        let saved = RunDir::new(&dir).read_config()?;
        write_run_report(&o, &saved, &source.name())?;
        outcomes.push(o);
    }
    if seeds > 1 {
        let mut md = format!("# {} over {} seeds\n\n", cfg.model.name(), outcomes.len());
        for (h, head) in cfg.model.task().heads.iter().enumerate() {
            // Runs with their test metrics, so names and figures stay paired.
            let runs: Vec<(&TrainOutcome, &Metrics)> = outcomes
                .iter()
                .filter_map(|o| Some((o, &o.test.as_ref()?.get(h)?.metrics)))
                .collect();
            let tests: Vec<&Metrics> = runs.iter().map(|r| r.1).collect();
            let (acc, acc_sd) = mean_std(&tests.iter().map(|m| m.accuracy).collect::<Vec<_>>());
            let (f1, f1_sd) = mean_std(&tests.iter().map(|m| m.macro_f1).collect::<Vec<_>>());
            let _ = writeln!(md, "## head {}\n\naccuracy {:.1} % ({:.1} %), macro F1 {:.1} % ({:.1} %)\n\n| run | accuracy | macro F1 |\n|---|---|---|", head.name, 100.0 * acc, 100.0 * acc_sd, 100.0 * f1, 100.0 * f1_sd);
            for (o, m) in &runs {
                let _ = writeln!(
                    md,
                    "| {} | {:.1} % | {:.1} % |",
                    o.run_dir.display(),
                    100.0 * m.accuracy,
                    100.0 * m.macro_f1
                );
            }
            md.push('\n');
        }
        // The seeds' folder reports like a run folder.
        write_atomic(&RunDir::new(out).report(), md.as_bytes())?;
    }
    Ok(outcomes)
}

/// A logistic-regression baseline as a run: fitted on the training part of
/// the split `cfg` defines (its model's task gives the labels, its
/// `split_seed` the split), scored on the test part, its predictions written
/// to `out/test_predictions.json` as a trained run's are, so `vitac compare`
/// pairs it with networks trained on that split. Returns the test accuracy.
pub fn baseline_run(
    cfg: &TrainConfig,
    source: &Source,
    features: crate::baselines::BaselineFeatures,
    out: &Path,
) -> Result<f64, TrainError> {
    let task = cfg.model.task();
    if !matches!(task.sampling, vitac_data::task::Sampling::PerEpisode { .. }) {
        return Err(TrainError::Invalid(
            "baselines predict one label per episode; this task samples windows".into(),
        ));
    }
    let head = task
        .heads
        .first()
        .ok_or_else(|| TrainError::Invalid("the task has no head".into()))?;
    let split = train::make_split(cfg, source)?;
    let classes = source.classes();
    let n_classes = head.label.class_names(&classes).len();
    let labelled = |idx: &[usize]| -> Result<(Vec<vitac_data::Episode>, Vec<usize>), TrainError> {
        let mut eps = Vec::with_capacity(idx.len());
        let mut labels = Vec::with_capacity(idx.len());
        for &i in idx {
            let ep = source.get(i)?.into_owned();
            let span = task
                .sampling
                .episode_span(&ep)
                .unwrap_or((0.0, f64::INFINITY));
            labels.push(head.label.episode_label(&ep, span).ok_or_else(|| {
                TrainError::Invalid(format!(
                    "episode {} has no {} label",
                    ep.id,
                    head.label.name()
                ))
            })?);
            eps.push(ep);
        }
        Ok((eps, labels))
    };
    let (train_eps, train_labels) = labelled(&split.train)?;
    let (test_eps, test_labels) = labelled(&split.test)?;
    let refs: Vec<&vitac_data::Episode> = train_eps.iter().collect();
    let model = crate::baselines::LogisticRegression::fit(
        &refs,
        &train_labels,
        n_classes,
        classes.len(),
        features,
    );
    let predicted: Vec<usize> = test_eps.iter().map(|e| model.predict(e)).collect();
    let test_samples = train::samples(source, &task, &split.test)?;
    let (objects, groups) = train::predict::describe(test_eps.iter());
    let per_sample = train::SamplePredictions {
        samples: test_samples
            .iter()
            .zip(&test_eps)
            .map(|(r, e)| (e.id.clone(), r.span.1))
            .collect(),
        objects,
        groups,
        heads: vec![train::predict::HeadRecord {
            head: head.name.clone(),
            classes: head.label.class_names(&classes),
            labels: test_labels.clone(),
            predicted: predicted.clone(),
            scores: vec![],
        }],
    };
    std::fs::create_dir_all(out).map_err(|e| TrainError::file(out, e))?;
    train::run_dir::write_json(&RunDir::new(out).test_predictions(), &per_sample)?;
    let hits = predicted
        .iter()
        .zip(&test_labels)
        .filter(|(a, b)| a == b)
        .count();
    Ok(hits as f64 / test_labels.len().max(1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_reach_nested_fields_and_name_what_is_wrong() {
        let mut m = ModelConfig::preset("probe", "slip-window").unwrap();
        apply_settings(
            &mut m,
            &[
                "task.sampling.windows.stride_s=0.05".into(),
                "task.heads.0.loss_weight=2".into(),
                "attention=false".into(),
            ],
        )
        .unwrap();
        let json = serde_json::to_value(&m).unwrap();
        assert_eq!(json["task"]["sampling"]["windows"]["stride_s"], 0.05);
        assert_eq!(json["task"]["heads"][0]["loss_weight"], 2.0);
        assert_eq!(json["attention"], false);
        let err = |s: &str| {
            let mut m = ModelConfig::preset("str-cmfnet", "micro").unwrap();
            apply_settings(&mut m, &[s.to_string()])
                .unwrap_err()
                .to_string()
        };
        let e = err("frame=4");
        assert!(
            e.contains("no field \"frame\"") && e.contains("frames"),
            "{e}"
        );
        let e = err("frames=-1");
        assert!(
            e.contains("frames=-1") && e.contains("invalid value"),
            "{e}"
        );
        let e = err("modality=touch");
        assert!(e.contains("both") && e.contains("tactile"), "{e}");
        let e = err("frames");
        assert!(e.contains("key=value"), "{e}");
        let e = err("dims.7=3");
        assert!(e.contains("below 4"), "{e}");
        // Strings need no quotes; JSON values parse as JSON.
        let mut m = ModelConfig::preset("str-cmfnet", "micro").unwrap();
        apply_settings(
            &mut m,
            &["window=through-lift".into(), "dims=[16,16,24,32]".into()],
        )
        .unwrap();
        let json = serde_json::to_value(&m).unwrap();
        assert_eq!(json["window"], "through-lift");
        assert_eq!(json["dims"][3], 32);
    }
}
