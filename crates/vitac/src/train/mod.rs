//! The training engine: AdamW with warm-up and cosine decay, cross-entropy,
//! validation every epoch, early stopping, atomic checkpoints (best and
//! last) that hold everything needed to continue, `resume`, `init_from` for
//! fine-tuning. Nothing here names a particular model: models come from the
//! zoo and speak the interface of `vitac_models::io`.
//!
//! Randomness: shuffling and augmentation derive from (seed, epoch, index);
//! parameter initialisation and dropout from a device seed set from (seed,
//! epoch, step) before each step, under a process-wide lock (the CPU
//! backend's generator is global), so a resumed run ends where the
//! uninterrupted one would have.

pub mod checkpoint;
pub mod data;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use vitac_data::prep::Augment;
use vitac_data::rng::{splitmix64, Rng};
use vitac_data::split;
use vitac_models::burn::module::Module;
use vitac_models::burn::nn::loss::CrossEntropyLossConfig;
use vitac_models::burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use vitac_models::burn::tensor::{Device, Int, Tensor, TensorData};
use vitac_models::{Inputs, Model, ModelConfig};

use crate::batch::{label_of, BatchError, ClipTask, HostBatch};
use crate::eval::metrics::Metrics;
use crate::progress;
pub use data::Source;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] vitac_data::DataError),
    #[error(transparent)]
    Batch(#[from] BatchError),
    #[error(transparent)]
    Model(#[from] vitac_models::ZooError),
    #[error(transparent)]
    Input(#[from] vitac_models::InputError),
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("episode index {0} is out of range")]
    Index(usize),
    #[error("{0}")]
    Invalid(String),
}

impl TrainError {
    pub(crate) fn file(path: &Path, message: impl std::fmt::Display) -> Self {
        TrainError::File {
            path: path.to_path_buf(),
            message: message.to_string(),
        }
    }
}

/// Which validation figure picks the best checkpoint and drives early stopping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Lowest validation loss: smooth, where accuracy on a few hundred
    /// clips moves in steps of several tenths of a percent with the noise.
    #[default]
    ValLoss,
    /// Highest validation accuracy (ties: lower loss).
    ValAccuracy,
}

impl Selection {
    /// Whether epoch record `rec` beats the best so far.
    pub fn improves(self, rec: &EpochRecord, best_accuracy: f64, best_loss: f64) -> bool {
        match self {
            Selection::ValLoss => rec.val_loss < best_loss,
            Selection::ValAccuracy => {
                rec.val_accuracy > best_accuracy + 1e-12
                    || ((rec.val_accuracy - best_accuracy).abs() <= 1e-12
                        && rec.val_loss < best_loss)
            }
        }
    }
}

/// Everything that defines a training run (stored as `config.json` in the run folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub task: ClipTask,
    pub epochs: usize,
    pub batch_size: usize,
    /// Peak learning rate (AdamW; 1e-4 in the paper).
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_epochs: usize,
    /// Final learning rate of the cosine decay, as a fraction of `lr`.
    pub min_lr_ratio: f64,
    /// Stop after this many epochs without a better validation accuracy (0: never).
    pub patience: usize,
    pub seed: u64,
    /// Training-time augmentation (None: off).
    pub augment: Option<Augment>,
    /// Gradient-norm clipping (None: off).
    pub grad_clip: Option<f32>,
    /// Validation and test fractions of the stratified split.
    pub val_fraction: f64,
    pub test_fraction: f64,
    #[serde(default)]
    pub selection: Selection,
}

impl TrainConfig {
    /// Defaults of the paper's recipe around a model config.
    pub fn new(model: ModelConfig, task: ClipTask) -> Self {
        TrainConfig {
            model,
            task,
            epochs: 30,
            batch_size: 8,
            lr: 1e-4,
            weight_decay: 0.01,
            warmup_epochs: 1,
            min_lr_ratio: 0.05,
            patience: 8,
            seed: 0,
            augment: Some(Augment::default()),
            grad_clip: Some(1.0),
            val_fraction: 0.15,
            test_fraction: 0.2,
            selection: Selection::ValLoss,
        }
    }

    /// Learning rate at optimizer step `step` of `total`: linear warm-up, then cosine decay.
    pub fn lr_at(&self, step: usize, steps_per_epoch: usize) -> f64 {
        let warm = self.warmup_epochs * steps_per_epoch;
        let total = (self.epochs * steps_per_epoch).max(1);
        if step < warm {
            return self.lr * (step + 1) as f64 / warm as f64;
        }
        let p = ((step - warm) as f64 / (total - warm).max(1) as f64).min(1.0);
        let floor = self.lr * self.min_lr_ratio;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// One epoch's record in `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub lr: f64,
    pub train_loss: f64,
    pub train_accuracy: f64,
    pub val_loss: f64,
    pub val_accuracy: f64,
    pub val_macro_f1: f64,
    pub seconds: f64,
}

/// Train / val / test indices of a run (`split.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSplit {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub test: Vec<usize>,
}

/// Options of one call (not part of the run's definition).
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Continue the run in `run_dir` from its last checkpoint.
    pub resume: bool,
    /// Start from the weights of another run (what matches is loaded).
    pub init_from: Option<PathBuf>,
    pub quiet: bool,
    /// Stop after this many epochs in this call (simulates an interruption in tests).
    pub stop_after: Option<usize>,
    /// Compute device (None: the CPU backend).
    pub device: Option<Device>,
}

/// What a finished call produced.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    pub run_dir: PathBuf,
    pub history: Vec<EpochRecord>,
    pub best_epoch: usize,
    /// Test metrics of the best checkpoint (None if the run is not finished).
    pub test: Option<Metrics>,
    /// Parameter names loaded and re-initialised by `init_from`.
    pub init_report: Option<checkpoint::InitReport>,
    pub parameters: usize,
    pub seconds: f64,
}

static RNG_LOCK: Mutex<()> = Mutex::new(());

/// Runs `f` with the device's generator seeded to `seed`, holding the
/// process-wide lock (the flex generator is global; parallel users would
/// otherwise interleave draws).
pub fn seeded<T>(device: &Device, seed: u64, f: impl FnOnce() -> T) -> T {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|p| p.into_inner());
    device.seed(seed);
    f()
}

fn mix(parts: &[u64]) -> u64 {
    let mut h = 0x7A17_C0DEu64;
    for &p in parts {
        let mut x = h ^ p.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        h = splitmix64(&mut x);
    }
    h
}

/// A fresh model with parameters materialised under `seed`.
pub fn init_model(cfg: &ModelConfig, device: &Device, seed: u64) -> Result<Model, TrainError> {
    seeded(device, mix(&[seed, 0x1417]), || {
        let m = cfg.init(device)?;
        // Built-in layers initialise lazily; materialise now, in a fixed order.
        let record = m.clone().into_record();
        Ok(m.load_record(record))
    })
}

/// Host batch -> model inputs on `device`.
pub fn to_inputs(b: &HostBatch, task: &ClipTask, device: &Device) -> Inputs {
    let clip = |v: &[f32], size: Option<(usize, usize)>| {
        size.filter(|_| !v.is_empty()).map(|(w, h)| {
            Tensor::<5>::from_data(
                TensorData::new(v.to_vec(), [b.size, task.frames, 3, h, w]),
                device,
            )
        })
    };
    Inputs {
        vision: clip(&b.vision, task.vision),
        tactile: clip(&b.tactile, task.tactile),
        force: Some(Tensor::<2>::from_data(
            TensorData::new(b.force.clone(), [b.size, task.force_params]),
            device,
        )),
    }
}

/// Logits `[B, C]` back on the host, row-major.
pub fn host_logits(t: Tensor<2>) -> Result<Vec<f32>, TrainError> {
    t.try_into_vec_as::<f32>()
        .map_err(|e| TrainError::Invalid(format!("reading logits: {e:?}")))
}

/// Evaluates `model` (inference mode) on `indices`: predictions, mean loss.
pub fn predict(
    model: &Model,
    source: &Source,
    task: &ClipTask,
    indices: &[usize],
    batch: usize,
) -> Result<(Vec<usize>, Vec<usize>, f64), TrainError> {
    let device = Device::flex();
    let model = model.clone().valid();
    let (mut labels, mut preds, mut loss) = (Vec::new(), Vec::new(), 0.0);
    data::for_each_batch(source, task, indices, batch, None, 0, 0, |b| {
        let x = to_inputs(&b, task, &device);
        model.check_inputs(&x)?;
        let logits = host_logits(model.forward(&x).logits.remove(0))?;
        let k = logits.len() / b.size.max(1);
        for (row, &y) in logits.chunks(k).zip(&b.labels) {
            let m = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let lse = m + row.iter().map(|v| (v - m).exp()).sum::<f32>().ln();
            loss += (lse - row[y]) as f64;
            preds.push(
                row.iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map(|(i, _)| i)
                    .unwrap_or(0),
            );
            labels.push(y);
        }
        Ok(())
    })?;
    let n = labels.len().max(1) as f64;
    Ok((labels, preds, loss / n))
}

/// The stratified split of a run.
pub fn make_split(cfg: &TrainConfig, source: &Source) -> Result<RunSplit, TrainError> {
    let mut y = Vec::with_capacity(source.len());
    for i in 0..source.len() {
        let ep = source.meta(i)?;
        y.push(label_of(&ep, cfg.task.label)?);
    }
    let s = split::stratified(&y, cfg.val_fraction, cfg.test_fraction, cfg.seed);
    if s.train.is_empty() || s.val.is_empty() || s.test.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{} episodes are too few for train / val / test parts of {:.0} % / {:.0} %",
            y.len(),
            100.0 * cfg.val_fraction,
            100.0 * cfg.test_fraction
        )));
    }
    Ok(RunSplit {
        train: s.train,
        val: s.val,
        test: s.test,
    })
}

/// Force-parameter statistics of the training part, stored in the model config.
fn force_stats(
    source: &Source,
    idx: &[usize],
    params: usize,
) -> Result<(Vec<f32>, Vec<f32>), TrainError> {
    let mut rows = Vec::new();
    for &i in idx {
        let ep = source.meta(i)?;
        let mut r = vec![ep.force.force_threshold_n];
        if params > 1 {
            r.push(ep.force.gripper_width_mm.unwrap_or(0.0));
        }
        rows.push(r);
    }
    let n = rows.len().max(1) as f64;
    let mean: Vec<f64> = (0..params)
        .map(|j| rows.iter().map(|r| r[j]).sum::<f64>() / n)
        .collect();
    let std: Vec<f64> = (0..params)
        .map(|j| {
            (rows.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f64>() / n)
                .sqrt()
                .max(1e-3)
        })
        .collect();
    Ok((
        mean.iter().map(|&v| v as f32).collect(),
        std.iter().map(|&v| v as f32).collect(),
    ))
}

fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    let mut c = AdamWConfig::new().with_weight_decay(cfg.weight_decay as f32);
    if let Some(clip) = cfg.grad_clip {
        c = c.with_grad_clipping(Some(
            vitac_models::burn::optim::grad_clipping::GradientClippingConfig::Norm(clip),
        ));
    }
    c.init()
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| TrainError::file(path, e))?;
    checkpoint::write_atomic(path, text.as_bytes())
}

pub fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::file(path, e))?;
    serde_json::from_str(&text).map_err(|e| TrainError::file(path, e))
}

/// Trains (or resumes) the run in `run_dir` on `source`.
pub fn train(
    cfg: &TrainConfig,
    source: &Source,
    run_dir: &Path,
    opts: &TrainOptions,
) -> Result<TrainOutcome, TrainError> {
    let start = Instant::now();
    cfg.model.validate()?;
    let ad = opts.device.clone().unwrap_or_else(Device::flex).autodiff();
    let ckpt = run_dir.join("checkpoints");
    let (cfg, split, mut model, mut optim, mut state, init_report) = if opts.resume {
        let saved: TrainConfig = read_json(&run_dir.join("config.json"))?;
        let split: RunSplit = read_json(&run_dir.join("split.json"))?;
        let (model, optim, state) = checkpoint::load(&ckpt.join("last"), &saved, &ad)?;
        (saved, split, model, optim, state, None)
    } else {
        if run_dir.join("config.json").exists() {
            return Err(TrainError::file(
                run_dir,
                "already holds a run; pass --resume to continue it or choose a new --out",
            ));
        }
        std::fs::create_dir_all(&ckpt).map_err(|e| TrainError::file(&ckpt, e))?;
        let split = make_split(cfg, source)?;
        let mut cfg = cfg.clone();
        let (mean, std) = force_stats(source, &split.train, cfg.task.force_params)?;
        match &mut cfg.model {
            ModelConfig::StrCmfnet(c) => {
                c.force_mean = mean;
                c.force_std = std;
                c.force_params = cfg.task.force_params;
            }
        }
        let mut model = init_model(&cfg.model, &ad, cfg.seed)?;
        let mut report = None;
        if let Some(from) = &opts.init_from {
            let (m, r) = checkpoint::init_from(model, &cfg.model, from, &ad)?;
            model = m;
            report = Some(r);
        }
        write_json(&run_dir.join("config.json"), &cfg)?;
        write_json(&run_dir.join("split.json"), &split)?;
        let _ = std::fs::remove_file(run_dir.join("metrics.jsonl"));
        let optim = optimizer(&cfg);
        (
            cfg,
            split,
            model,
            optim,
            checkpoint::State::default(),
            report,
        )
    };
    cfg.model.validate()?;
    let class_names = cfg.task.label.class_names(&source.classes());
    let steps_per_epoch = split.train.len().div_ceil(cfg.batch_size.max(1));
    let ce = CrossEntropyLossConfig::new().init(&ad);
    let parameters = model.num_params();
    let mut calls_epochs = 0;
    let pb = progress::bar((cfg.epochs * steps_per_epoch) as u64, "train", opts.quiet);
    pb.set_position((state.epochs_done * steps_per_epoch) as u64);
    while state.epochs_done < cfg.epochs {
        if state.stopped_early || opts.stop_after.is_some_and(|n| calls_epochs >= n) {
            break;
        }
        let epoch = state.epochs_done;
        let t0 = Instant::now();
        let mut order = split.train.clone();
        Rng::stream(cfg.seed, &[0x5A0F, epoch as u64]).shuffle(&mut order);
        let (mut loss_sum, mut correct, mut seen) = (0.0f64, 0usize, 0usize);
        let mut lr = cfg.lr;
        let mut step_in_epoch = 0usize;
        data::for_each_batch(
            source,
            &cfg.task,
            &order,
            cfg.batch_size,
            cfg.augment.as_ref(),
            cfg.seed,
            epoch as u64,
            |b| {
                let x = to_inputs(&b, &cfg.task, &ad);
                model.check_inputs(&x)?;
                let labels = Tensor::<1, Int>::from_data(
                    TensorData::new(
                        b.labels.iter().map(|&y| y as i64).collect::<Vec<_>>(),
                        [b.size],
                    ),
                    &ad,
                );
                lr = cfg.lr_at(state.global_step, steps_per_epoch);
                let step_seed = mix(&[cfg.seed, epoch as u64, step_in_epoch as u64]);
                let (loss_v, logits) =
                    seeded(&ad, step_seed, || -> Result<(f32, Vec<f32>), TrainError> {
                        let out = model.forward(&x);
                        let logits = out.logits[0].clone();
                        let loss = ce.forward(logits.clone(), labels);
                        let loss_v = loss.clone().into_scalar::<f32>();
                        let grads = GradientsParams::from_grads(loss.backward(), &model);
                        model = optim.step(lr, model.clone(), grads);
                        Ok((loss_v, host_logits(logits.detach())?))
                    })?;
                let k = logits.len() / b.size.max(1);
                for (row, &y) in logits.chunks(k).zip(&b.labels) {
                    let p = row
                        .iter()
                        .enumerate()
                        .max_by(|a, b| a.1.total_cmp(b.1))
                        .map(|(i, _)| i)
                        .unwrap_or(0);
                    correct += (p == y) as usize;
                }
                loss_sum += loss_v as f64 * b.size as f64;
                seen += b.size;
                state.global_step += 1;
                step_in_epoch += 1;
                pb.inc(1);
                pb.set_message(format!(
                    "ep {} loss {:.3} acc {:.2}",
                    epoch + 1,
                    loss_sum / seen.max(1) as f64,
                    correct as f64 / seen.max(1) as f64
                ));
                Ok(())
            },
        )?;
        let (vy, vp, vloss) =
            predict(&model, source, &cfg.task, &split.val, cfg.batch_size.max(8))?;
        let vm = Metrics::from_predictions(&vy, &vp, &class_names);
        let rec = EpochRecord {
            epoch: epoch + 1,
            lr,
            train_loss: loss_sum / seen.max(1) as f64,
            train_accuracy: correct as f64 / seen.max(1) as f64,
            val_loss: vloss,
            val_accuracy: vm.accuracy,
            val_macro_f1: vm.macro_f1,
            seconds: t0.elapsed().as_secs_f64(),
        };
        let improved = state.best_epoch == 0
            || cfg
                .selection
                .improves(&rec, state.best_val_accuracy, state.best_val_loss);
        state.epochs_done = epoch + 1;
        if improved {
            state.best_epoch = epoch + 1;
            state.best_val_accuracy = rec.val_accuracy;
            state.best_val_loss = rec.val_loss;
            state.since_best = 0;
        } else {
            state.since_best += 1;
        }
        if cfg.patience > 0 && state.since_best >= cfg.patience {
            state.stopped_early = true;
        }
        state.history.push(rec.clone());
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(run_dir.join("metrics.jsonl"))
            .map_err(|e| TrainError::file(&run_dir.join("metrics.jsonl"), e))?;
        let line = serde_json::to_string(&rec).map_err(|e| TrainError::file(run_dir, e))?;
        writeln!(f, "{line}").map_err(|e| TrainError::file(&run_dir.join("metrics.jsonl"), e))?;
        checkpoint::save(&ckpt, "last", &model, &optim, &state)?;
        if improved {
            checkpoint::save(&ckpt, "best", &model, &optim, &state)?;
        }
        calls_epochs += 1;
    }
    pb.finish_and_clear();
    let finished = state.epochs_done >= cfg.epochs || state.stopped_early;
    let test = if finished {
        let (best, _, _) = checkpoint::load(&ckpt.join("best"), &cfg, &ad)?;
        let (ty, tp, _) = predict(&best, source, &cfg.task, &split.test, cfg.batch_size.max(8))?;
        let m = Metrics::from_predictions(&ty, &tp, &class_names);
        write_json(&run_dir.join("test_metrics.json"), &m)?;
        Some(m)
    } else {
        None
    };
    Ok(TrainOutcome {
        run_dir: run_dir.to_path_buf(),
        history: state.history.clone(),
        best_epoch: state.best_epoch,
        test,
        init_report,
        parameters,
        seconds: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(val_accuracy: f64, val_loss: f64) -> EpochRecord {
        EpochRecord {
            epoch: 1,
            lr: 1e-3,
            train_loss: 1.0,
            train_accuracy: 0.5,
            val_loss,
            val_accuracy,
            val_macro_f1: 0.5,
            seconds: 1.0,
        }
    }

    #[test]
    fn selection_by_loss_and_by_accuracy_disagree_where_they_should() {
        // Best so far: 70 % at loss 0.80. A later epoch at 68 % and loss 0.75
        // is better by loss, worse by accuracy.
        let later = rec(0.68, 0.75);
        assert!(Selection::ValLoss.improves(&later, 0.70, 0.80));
        assert!(!Selection::ValAccuracy.improves(&later, 0.70, 0.80));
        // Equal accuracy: the lower loss wins under both.
        let tie = rec(0.70, 0.79);
        assert!(Selection::ValAccuracy.improves(&tie, 0.70, 0.80));
        assert!(Selection::ValLoss.improves(&tie, 0.70, 0.80));
        // Higher accuracy at a higher loss: only accuracy selection takes it.
        let sharper = rec(0.72, 0.85);
        assert!(Selection::ValAccuracy.improves(&sharper, 0.70, 0.80));
        assert!(!Selection::ValLoss.improves(&sharper, 0.70, 0.80));
    }
}
