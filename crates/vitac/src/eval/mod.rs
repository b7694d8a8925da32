//! Evaluation of a trained run: metrics on its held-out episodes, and
//! timing of inference.

pub mod metrics;

use std::path::Path;
use std::time::Instant;

use vitac_models::burn::module::Module;
use vitac_models::burn::tensor::Device;

use crate::train::{self, checkpoint, RunSplit, Source, TrainConfig, TrainError};
use metrics::Metrics;

/// Which episodes `eval` scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvalPart {
    /// The run's own test split (the data must be the run's dataset).
    Test,
    /// Every episode of the data.
    All,
}

/// Metrics of run `run_dir`'s best checkpoint on `source`.
pub fn evaluate(run_dir: &Path, source: &Source, part: EvalPart) -> Result<Metrics, TrainError> {
    let cfg: TrainConfig = train::read_json(&run_dir.join("config.json"))?;
    let split: RunSplit = train::read_json(&run_dir.join("split.json"))?;
    let device = Device::flex();
    let (model, _, _) = checkpoint::load(&run_dir.join("checkpoints").join("best"), &cfg, &device)?;
    let idx: Vec<usize> = match part {
        EvalPart::Test => {
            if let Some(&bad) = split.test.iter().find(|&&i| i >= source.len()) {
                return Err(TrainError::Invalid(format!("the run's test split names episode {bad}, but {} holds {} episodes: pass the run's own dataset, or --all", source.name(), source.len())));
            }
            split.test.clone()
        }
        EvalPart::All => (0..source.len()).collect(),
    };
    let (y, p, _) = train::predict(&model, source, &cfg.task, &idx, cfg.batch_size.max(8))?;
    Ok(Metrics::from_predictions(
        &y,
        &p,
        &cfg.task.label.class_names(&source.classes()),
    ))
}

/// Inference latency of a run's model: (median and p99 at batch 1, median per batch of `batch`), seconds.
pub fn latency(
    run_dir: &Path,
    source: &Source,
    batch: usize,
    runs: usize,
) -> Result<(f64, f64, f64), TrainError> {
    let cfg: TrainConfig = train::read_json(&run_dir.join("config.json"))?;
    let device = Device::flex();
    let (model, _, _) = checkpoint::load(&run_dir.join("checkpoints").join("best"), &cfg, &device)?;
    let model = model.valid();
    let mut one = None;
    let mut many = None;
    train::data::for_each_batch(
        source,
        &cfg.task,
        &(0..batch.min(source.len())).collect::<Vec<_>>(),
        batch,
        None,
        0,
        0,
        |b| {
            many = Some(train::to_inputs(&b, &cfg.task, &device));
            Ok(())
        },
    )?;
    train::data::for_each_batch(source, &cfg.task, &[0], 1, None, 0, 0, |b| {
        one = Some(train::to_inputs(&b, &cfg.task, &device));
        Ok(())
    })?;
    let (Some(one), Some(many)) = (one, many) else {
        return Err(TrainError::Invalid("no episodes to time".into()));
    };
    let time = |x: &vitac_models::Inputs, n: usize| -> Result<Vec<f64>, TrainError> {
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            let t = Instant::now();
            train::host_logits(model.forward(x).logits.remove(0))?;
            v.push(t.elapsed().as_secs_f64());
        }
        v.sort_by(f64::total_cmp);
        Ok(v)
    };
    let single = time(&one, runs.max(2))?;
    let batched = time(&many, (runs / 5).max(3))?;
    let pct = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Ok((pct(&single, 0.5), pct(&single, 0.99), pct(&batched, 0.5)))
}

/// A single prediction: class probabilities and how long the forward took.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub classes: Vec<String>,
    pub probabilities: Vec<f64>,
    pub predicted: usize,
    /// Forward pass at batch 1, seconds (model loaded, input prepared).
    pub latency: f64,
}

/// Predicts one episode with run `run_dir`'s best checkpoint.
pub fn predict_episode(
    run_dir: &Path,
    ep: &vitac_data::Episode,
    object_classes: &[String],
) -> Result<Prediction, TrainError> {
    let cfg: TrainConfig = train::read_json(&run_dir.join("config.json"))?;
    let device = Device::flex();
    let (model, _, _) = checkpoint::load(&run_dir.join("checkpoints").join("best"), &cfg, &device)?;
    let model = model.valid();
    let sample = crate::batch::make_sample(ep, &cfg.task, None)?;
    let x = train::to_inputs(&crate::batch::collate(vec![sample]), &cfg.task, &device);
    model.check_inputs(&x)?;
    // One warm-up pass, then the timed one.
    train::host_logits(model.forward(&x).logits.remove(0))?;
    let t = Instant::now();
    let logits = train::host_logits(model.forward(&x).logits.remove(0))?;
    let latency = t.elapsed().as_secs_f64();
    let m = logits.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f64> = logits.iter().map(|v| ((v - m) as f64).exp()).collect();
    let s: f64 = e.iter().sum();
    let probabilities: Vec<f64> = e.iter().map(|v| v / s).collect();
    let predicted = (0..probabilities.len())
        .max_by(|&a, &b| probabilities[a].total_cmp(&probabilities[b]))
        .unwrap_or(0);
    Ok(Prediction {
        classes: cfg.task.label.class_names(object_classes),
        probabilities,
        predicted,
        latency,
    })
}
