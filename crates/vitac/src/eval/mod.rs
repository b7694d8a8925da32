//! Evaluation of a trained run: metrics per head on its held-out episodes,
//! timing of inference, and single-episode prediction. Every function takes
//! the compute device; inputs are built on it.

pub mod metrics;

use std::path::Path;
use std::time::Instant;

use vitac_models::burn::module::Module;
use vitac_models::burn::tensor::Device;
use vitac_models::{Inputs, Model};

use crate::batch::{collate, make_inputs};
use crate::train::data::{for_each_batch, Loading};
use crate::train::predict::{argmax, check_outputs, head_classes, softmax};
use crate::train::{
    self, checkpoint, host_logits, to_inputs, HeadMetrics, RunDir, Source, TrainConfig, TrainError,
};

/// Which episodes `eval` scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvalPart {
    /// The run's own test split (the data must be the run's dataset).
    Test,
    /// Every episode of the data.
    All,
}

/// A run's config and best model, on `device`.
pub fn load_best(run_dir: &Path, device: &Device) -> Result<(TrainConfig, Model), TrainError> {
    let dir = RunDir::new(run_dir);
    let cfg = dir.read_config()?;
    let (model, _, _) = checkpoint::load(&dir.best(), &cfg, device)?;
    Ok((cfg, model))
}

/// Metrics per head of run `run_dir`'s best checkpoint on `source`.
pub fn evaluate(
    run_dir: &Path,
    source: &Source,
    part: EvalPart,
    device: &Device,
) -> Result<Vec<HeadMetrics>, TrainError> {
    let (cfg, model) = load_best(run_dir, device)?;
    let split = RunDir::new(run_dir).read_split()?;
    let episodes: Vec<usize> = match part {
        EvalPart::Test => {
            if let Some(&bad) = split.test.iter().find(|&&i| i >= source.len()) {
                return Err(TrainError::Invalid(format!("the run's test split names episode {bad}, but {} holds {} episodes: pass the run's own dataset, or --all", source.name(), source.len())));
            }
            split.test.clone()
        }
        EvalPart::All => (0..source.len()).collect(),
    };
    let task = cfg.model.task();
    let samples = train::samples(source, &task, &episodes)?;
    let p = train::predict(
        &model,
        source,
        &samples,
        &cfg.norm,
        cfg.batch_size.max(8),
        device,
    )?;
    Ok(p.metrics(&task, &source.classes()))
}

/// Inference latency of a run's model: (median and p99 at batch 1, median per batch of `batch`), seconds.
pub fn latency(
    run_dir: &Path,
    source: &Source,
    batch: usize,
    runs: usize,
    device: &Device,
) -> Result<(f64, f64, f64), TrainError> {
    let (cfg, model) = load_best(run_dir, device)?;
    let model = model.valid();
    let task = cfg.model.task();
    let samples = train::samples(
        source,
        &task,
        &(0..source.len().min(batch)).collect::<Vec<_>>(),
    )?;
    let how = Loading {
        task: &task,
        norm: &cfg.norm,
        augment: None,
        seed: 0,
        epoch: 0,
        batch,
    };
    let mut inputs = Vec::new();
    for_each_batch(source, &how, &samples[..batch.min(samples.len())], |b| {
        inputs.push(to_inputs(&b, device)?);
        Ok(())
    })?;
    for_each_batch(
        source,
        &Loading { batch: 1, ..how },
        &samples[..1.min(samples.len())],
        |b| {
            inputs.push(to_inputs(&b, device)?);
            Ok(())
        },
    )?;
    let (Some(one), Some(many)) = (inputs.last(), inputs.first()) else {
        return Err(TrainError::Invalid("no episodes to time".into()));
    };
    let time = |x: &Inputs, n: usize| -> Result<Vec<f64>, TrainError> {
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            let t = Instant::now();
            for l in model.forward(x).logits {
                host_logits(l)?;
            }
            v.push(t.elapsed().as_secs_f64());
        }
        v.sort_by(f64::total_cmp);
        Ok(v)
    };
    let single = time(one, runs.max(2))?;
    let batched = time(many, (runs / 5).max(3))?;
    let pct = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Ok((pct(&single, 0.5), pct(&single, 0.99), pct(&batched, 0.5)))
}

/// One head's prediction for one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadPrediction {
    pub head: String,
    pub classes: Vec<String>,
    pub probabilities: Vec<f64>,
    pub predicted: usize,
}

/// A prediction of every head for one sample, and how long the forward took.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// The sample's span on the episode clock (seconds).
    pub span: (f64, f64),
    pub heads: Vec<HeadPrediction>,
    /// Forward pass at batch 1, seconds (model loaded, input prepared).
    pub latency: f64,
}

/// Predicts every sample of one episode (one for per-episode tasks, one per
/// window otherwise) with run `run_dir`'s best checkpoint. The episode needs
/// no labels.
pub fn predict_episode(
    run_dir: &Path,
    ep: &vitac_data::Episode,
    object_classes: &[String],
    device: &Device,
) -> Result<Vec<Prediction>, TrainError> {
    let (cfg, model) = load_best(run_dir, device)?;
    let model = model.valid();
    let task = cfg.model.task();
    let spans = task.sampling.spans(ep);
    if spans.is_empty() {
        return Err(crate::batch::BatchError::MissingWindow {
            id: ep.id.clone(),
            window: task.sampling.window().name(),
        }
        .into());
    }
    let mut out = Vec::with_capacity(spans.len());
    for span in spans {
        let sample = crate::batch::Sample {
            inputs: make_inputs(ep, &task, span, &cfg.norm, None)?,
            labels: vec![],
        };
        let x = to_inputs(&collate(&task, vec![sample])?, device)?;
        model.check_inputs(&x)?;
        // One warm-up pass, then the timed one.
        let _ = model.forward(&x);
        let t = Instant::now();
        let raw = model.forward(&x).logits;
        let latency = t.elapsed().as_secs_f64();
        check_outputs(&raw, &task, &head_classes(&task, object_classes))?;
        let logits = raw
            .into_iter()
            .map(host_logits)
            .collect::<Result<Vec<_>, _>>()?;
        let heads = task
            .heads
            .iter()
            .zip(logits)
            .map(|(h, l)| HeadPrediction {
                head: h.name.clone(),
                classes: h.label.class_names(object_classes),
                probabilities: softmax(&l),
                predicted: argmax(&l),
            })
            .collect();
        out.push(Prediction {
            span,
            heads,
            latency,
        });
    }
    Ok(out)
}
