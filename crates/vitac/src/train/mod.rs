//! The training engine: AdamW with warm-up and cosine decay, the weighted sum
//! of per-head cross-entropies plus any auxiliary loss the model returns,
//! validation every epoch, early stopping, atomic checkpoints (best and
//! last) that hold everything needed to continue, `resume`, `init_from` for
//! fine-tuning. Nothing here names a model: models come from the zoo, say
//! what they read through their task spec, and speak the interface of
//! `vitac_models::io`.
//!
//! Files: [`config`] (what defines a run), [`split`] (episodes into parts,
//! parts into samples), [`norm`] (statistics of the training part),
//! [`data`] (sources and the loader), [`predict`] (inference), [`checkpoint`],
//! [`run_dir`] (the run folder's paths); the loop is here.
//!
//! Randomness: shuffling and augmentation derive from (seed, epoch, index);
//! parameter initialisation and dropout from a device seed set from (seed,
//! epoch, step) before each step, under a process-wide lock (the CPU
//! backend's generator is global), so a resumed run ends where the
//! uninterrupted one would have.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod norm;
pub mod predict;
pub mod run_dir;
pub mod split;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use vitac_data::rng::{splitmix64, Rng};
use vitac_data::task::TaskSpec;
use vitac_models::burn::module::Module;
use vitac_models::burn::nn::loss::CrossEntropyLossConfig;
use vitac_models::burn::optim::{GradientsParams, ModuleOptimizer};
use vitac_models::burn::tensor::{Device, Int, Tensor, TensorData};
use vitac_models::{Model, ModelConfig};

use crate::batch::{HostBatch, SampleRef};
use crate::progress;
pub use config::{OptimizerKind, Selection, SplitKind, Stage, TrainConfig};
pub use data::Source;
pub use error::TrainError;
pub use predict::{host_logits, predict, to_inputs, HeadMetrics, Predictions, SamplePredictions};
pub use run_dir::{read_json, RunDir};
pub use split::{make_split, samples, RunSplit};

/// One head's figures in an epoch record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadEpoch {
    pub head: String,
    pub train_accuracy: f64,
    pub val_loss: f64,
    pub val_accuracy: f64,
    pub val_macro_f1: f64,
}

/// One epoch's record in `metrics.jsonl`. The top-level accuracy and F1
/// are those of the selection head (the first head unless `select_head`
/// names another); the losses are the weighted totals.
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
    #[serde(default)]
    pub heads: Vec<HeadEpoch>,
}

/// Options of one call (not part of the run's definition).
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Continue the run in `run_dir` from its last checkpoint.
    pub resume: bool,
    /// Start from the weights of another run (what matches is loaded).
    pub init_from: Option<PathBuf>,
    /// Pretrained weights for parts of the model (safetensors files), loaded
    /// after `init_from`.
    pub init_weights: Vec<crate::weights::PartWeights>,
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
    /// Test metrics of the best checkpoint per head (None if the run is not finished).
    pub test: Option<Vec<HeadMetrics>>,
    /// Parameter names loaded and re-initialised by `init_from`.
    pub init_report: Option<checkpoint::InitReport>,
    /// What each `init_weights` file set.
    pub weights: Vec<crate::weights::WeightsReport>,
    pub parameters: usize,
    pub seconds: f64,
}

impl TrainOutcome {
    /// Test metrics of the first head.
    pub fn primary_test(&self) -> Option<&crate::eval::metrics::Metrics> {
        self.test
            .as_ref()
            .and_then(|t| t.first())
            .map(|h| &h.metrics)
    }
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

fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    use vitac_models::burn::optim::decay::WeightDecayConfig;
    use vitac_models::burn::optim::grad_clipping::GradientClippingConfig;
    use vitac_models::burn::optim::momentum::MomentumConfig;
    use vitac_models::burn::optim::SgdConfig;
    let clip = cfg.grad_clip.map(GradientClippingConfig::Norm);
    match cfg.optimizer {
        OptimizerKind::AdamW => {
            let optim = ModuleOptimizer::from(vitac_models::optim::FusedAdamW::new(
                cfg.weight_decay as f32,
            ));
            match clip {
                Some(clip) => optim.with_grad_clipping(clip.init()),
                None => optim,
            }
        }
        OptimizerKind::Sgd { momentum } => SgdConfig::new()
            .with_momentum(Some(MomentumConfig {
                momentum,
                dampening: 0.0,
                nesterov: false,
            }))
            .with_weight_decay((cfg.weight_decay > 0.0).then_some(WeightDecayConfig {
                penalty: cfg.weight_decay as f32,
            }))
            .with_gradient_clipping(clip)
            .init(),
    }
}

/// The samples of a run's three parts.
struct Parts {
    train: Vec<SampleRef>,
    val: Vec<SampleRef>,
    test: Vec<SampleRef>,
}

impl Parts {
    fn of(source: &Source, task: &TaskSpec, split: &RunSplit) -> Result<Self, TrainError> {
        Ok(Parts {
            train: samples(source, task, &split.train)?,
            val: samples(source, task, &split.val)?,
            test: samples(source, task, &split.test)?,
        })
    }
}

/// A run ready for its next epoch.
struct Session {
    cfg: TrainConfig,
    split: RunSplit,
    model: Model,
    optim: ModuleOptimizer,
    state: checkpoint::State,
    init_report: Option<checkpoint::InitReport>,
    weights: Vec<crate::weights::WeightsReport>,
    /// Classes of each head in this data.
    head_classes: Vec<usize>,
}

/// Opens the run in `dir` (resume) or starts it: split, statistics, data
/// facts, model, and the files that define it.
fn open_session(
    cfg: &TrainConfig,
    source: &Source,
    dir: &RunDir,
    opts: &TrainOptions,
    ad: &Device,
) -> Result<Session, TrainError> {
    if opts.resume {
        let cfg = dir.read_config()?;
        let split = dir.read_split()?;
        let (model, optim, state) = checkpoint::load(&dir.last(), &cfg, ad)?;
        let task = cfg.model.task();
        if !dir.facts().exists() {
            // A run from before facts.json: its data gives them again.
            let train = samples(source, &task, &split.train)?;
            if let Some(first) = train.first() {
                let facts = norm::data_facts(source, &task, first, &cfg.norm)?;
                run_dir::write_json(&dir.facts(), &facts)?;
            }
        }
        let head_classes = predict::head_classes(&task, &source.classes());
        return Ok(Session {
            cfg,
            split,
            model,
            optim,
            state,
            init_report: None,
            weights: vec![],
            head_classes,
        });
    }
    if dir.holds_run() {
        return Err(TrainError::file(
            dir.root(),
            "already holds a run; pass --resume to continue it or choose a new --out",
        ));
    }
    cfg.validate().map_err(TrainError::Invalid)?;
    std::fs::create_dir_all(dir.checkpoints())
        .map_err(|e| TrainError::file(&dir.checkpoints(), e))?;
    let split = make_split(cfg, source)?;
    let mut cfg = cfg.clone();
    let task = cfg.model.task();
    let train = samples(source, &task, &split.train)?;
    cfg.norm = norm::statistics(source, &task, &train)?;
    let facts = norm::data_facts(source, &task, &train[0], &cfg.norm)?;
    cfg.model.fit_to_data(&facts);
    let mut model = init_model(&cfg.model, ad, cfg.seed)?;
    let mut init_report = None;
    if let Some(from) = &opts.init_from {
        let (m, r) = checkpoint::init_from(model, from, ad)?;
        model = m;
        init_report = Some(r);
    }
    // A stage's copy that cannot run fails now, not after the stages before it.
    for (from, to) in cfg.stages.iter().flat_map(|st| &st.copy) {
        crate::weights::copy_part(model.clone(), from, to)?;
    }
    let mut weights = Vec::new();
    for w in &opts.init_weights {
        let (m, r) = crate::weights::load_part(model, w)?;
        model = m;
        weights.push(r);
    }
    run_dir::write_json(&dir.config(), &cfg)?;
    run_dir::write_json(&dir.split(), &split)?;
    run_dir::write_json(&dir.facts(), &facts)?;
    let _ = std::fs::remove_file(dir.metrics_log());
    let optim = optimizer(&cfg);
    Ok(Session {
        cfg,
        split,
        model,
        optim,
        state: checkpoint::State::default(),
        init_report,
        weights,
        head_classes: facts.head_classes,
    })
}

/// Figures of one epoch's training pass.
#[derive(Default)]
struct TrainTally {
    loss_sum: f64,
    seen: usize,
    correct: Vec<usize>,
    lr: f64,
}

/// One optimizer step on batch `b`; returns the loss and each head's logits.
fn step(
    s: &mut Session,
    b: &HostBatch,
    ad: &Device,
    lr: f64,
    step_seed: u64,
) -> Result<(f32, Vec<Vec<f32>>), TrainError> {
    let x = to_inputs(b, ad)?;
    s.model.check_inputs(&x)?;
    let task = s.cfg.model.task();
    let losses: Vec<_> = task
        .heads
        .iter()
        .map(|h| {
            CrossEntropyLossConfig::new()
                .with_weights(h.class_weights.clone())
                .init(ad)
        })
        .collect();
    let labels: Vec<Tensor<1, Int>> = b
        .labels
        .iter()
        .map(|y| {
            Tensor::from_data(
                TensorData::new(y.iter().map(|&v| v as i64).collect::<Vec<_>>(), [b.size]),
                ad,
            )
        })
        .collect();
    seeded(ad, step_seed, || {
        let out = s.model.forward(&x);
        predict::check_outputs(&out.logits, &task, &s.head_classes)?;
        let mut loss: Option<Tensor<1>> = None;
        for (((logits, y), head), ce) in out.logits.iter().zip(labels).zip(&task.heads).zip(&losses)
        {
            let l = ce.forward(logits.clone(), y);
            let l = if head.loss_weight == 1.0 {
                l
            } else {
                l.mul_scalar(head.loss_weight)
            };
            loss = Some(match loss {
                Some(acc) => acc + l,
                None => l,
            });
        }
        for aux in out.aux_losses {
            loss = Some(match loss {
                Some(acc) => acc + aux,
                None => aux,
            });
        }
        let loss =
            loss.ok_or_else(|| TrainError::Invalid("the model returned no logits".into()))?;
        let loss_v = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &s.model);
        s.model = s.optim.step(lr, s.model.clone(), grads);
        let logits = out
            .logits
            .into_iter()
            .map(|l| host_logits(l.detach()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((loss_v, logits))
    })
}

/// The training pass of one epoch, on `fresh` episodes where the source
/// redraws them (online mode) or on `train` of `source`.
fn train_epoch(
    s: &mut Session,
    source: &Source,
    train: &[SampleRef],
    fresh: Option<Source>,
    ad: &Device,
    pb: &indicatif::ProgressBar,
) -> Result<TrainTally, TrainError> {
    let epoch = s.state.epochs_done;
    if !s.cfg.stages.is_empty() {
        // A stage's copies run when it starts: a resume inside the stage
        // finds them in its checkpoint already.
        let copies = s
            .cfg
            .stage_starting_at(epoch)
            .map(|st| st.copy.clone())
            .unwrap_or_default();
        for (from, to) in &copies {
            s.model = crate::weights::copy_part(s.model.clone(), from, to)?;
        }
        if epoch > 0 && s.cfg.stage_starting_at(epoch).is_some() {
            // Patience counts within a stage: a frozen stage's plateau says
            // nothing about the next one.
            s.state.since_best = 0;
        }
        let frozen = s
            .cfg
            .stage_at(epoch)
            .map(|st| st.frozen.clone())
            .unwrap_or_default();
        s.model = s.model.clone().with_frozen(&frozen)?;
    }
    let task = s.cfg.model.task();
    // The schedule counts the fixed training set's steps, so fresh episodes
    // with another number of windows do not move it.
    let steps_per_epoch = train.len().div_ceil(s.cfg.batch_size.max(1));
    // Online mode: this epoch's own episodes, with their own samples.
    let (source, train) = match &fresh {
        Some(f) => (f, samples(f, &task, &(0..f.len()).collect::<Vec<_>>())?),
        None => (source, train.to_vec()),
    };
    let mut order = train;
    Rng::stream(s.cfg.seed, &[0x5A0F, epoch as u64]).shuffle(&mut order);
    let norm = s.cfg.norm.clone();
    let augment = s.cfg.augment;
    let how = data::Loading {
        task: &task,
        norm: &norm,
        augment: augment.as_ref(),
        seed: s.cfg.seed,
        epoch: epoch as u64,
        batch: s.cfg.batch_size,
    };
    let mut tally = TrainTally {
        correct: vec![0; task.heads.len()],
        lr: s.cfg.lr,
        ..Default::default()
    };
    let mut step_in_epoch = 0usize;
    data::for_each_batch(source, &how, &order, |b| {
        tally.lr = match s.cfg.stage_at(epoch) {
            // By epoch, so a redrawn epoch with more or fewer batches never
            // runs one stage's lr with another's frozen parts.
            Some(stage) => stage.lr,
            None => s.cfg.lr_at(s.state.global_step, steps_per_epoch),
        };
        let step_seed = mix(&[s.cfg.seed, epoch as u64, step_in_epoch as u64]);
        let (loss, logits) = step(s, &b, ad, tally.lr, step_seed)?;
        for (h, l) in logits.iter().enumerate() {
            let k = l.len() / b.size.max(1);
            for (row, &y) in l.chunks(k.max(1)).zip(&b.labels[h]) {
                tally.correct[h] += (predict::argmax(row) == y) as usize;
            }
        }
        tally.loss_sum += loss as f64 * b.size as f64;
        tally.seen += b.size;
        s.state.global_step += 1;
        step_in_epoch += 1;
        pb.inc(1);
        pb.set_message(format!(
            "ep {} loss {:.3} acc {:.2}",
            epoch + 1,
            tally.loss_sum / tally.seen.max(1) as f64,
            tally.correct[0] as f64 / tally.seen.max(1) as f64
        ));
        Ok(())
    })?;
    Ok(tally)
}

/// The epoch's record from its training tally and validation predictions.
fn record(
    cfg: &TrainConfig,
    epoch: usize,
    tally: &TrainTally,
    val: &Predictions,
    val_metrics: &[HeadMetrics],
    seconds: f64,
) -> EpochRecord {
    let seen = tally.seen.max(1) as f64;
    let heads: Vec<HeadEpoch> = val_metrics
        .iter()
        .zip(&val.heads)
        .zip(&tally.correct)
        .map(|((m, p), &c)| HeadEpoch {
            head: m.head.clone(),
            train_accuracy: c as f64 / seen,
            val_loss: p.loss,
            val_accuracy: m.metrics.accuracy,
            val_macro_f1: m.metrics.macro_f1,
        })
        .collect();
    let sel = selection_head(cfg, &heads);
    EpochRecord {
        epoch,
        lr: tally.lr,
        train_loss: tally.loss_sum / seen,
        train_accuracy: heads[sel].train_accuracy,
        val_loss: val.loss,
        val_accuracy: heads[sel].val_accuracy,
        val_macro_f1: heads[sel].val_macro_f1,
        seconds,
        heads,
    }
}

fn selection_head(cfg: &TrainConfig, heads: &[HeadEpoch]) -> usize {
    cfg.select_head
        .as_ref()
        .and_then(|n| heads.iter().position(|h| &h.head == n))
        .unwrap_or(0)
}

/// (accuracy, loss) that selection compares: the named head's, or the
/// first head's accuracy with the total loss.
fn selection_figures(cfg: &TrainConfig, rec: &EpochRecord) -> (f64, f64) {
    let f1 = cfg.selection == Selection::ValMacroF1;
    match cfg.select_head.as_ref() {
        Some(_) => {
            let h = &rec.heads[selection_head(cfg, &rec.heads)];
            let score = if f1 { h.val_macro_f1 } else { h.val_accuracy };
            (score, h.val_loss)
        }
        None => {
            let score = if f1 {
                rec.val_macro_f1
            } else {
                rec.val_accuracy
            };
            (score, rec.val_loss)
        }
    }
}

/// Trains (or resumes) the run in `run_dir` on `source`.
pub fn train(
    cfg: &TrainConfig,
    source: &Source,
    run_dir: &Path,
    opts: &TrainOptions,
) -> Result<TrainOutcome, TrainError> {
    crate::threads::on_pool(|| train_on_pool(cfg, source, run_dir, opts))
}

fn train_on_pool(
    cfg: &TrainConfig,
    source: &Source,
    run_dir: &Path,
    opts: &TrainOptions,
) -> Result<TrainOutcome, TrainError> {
    let start = Instant::now();
    cfg.model.validate()?;
    let device = opts.device.clone().unwrap_or_else(Device::flex);
    let ad = device.clone().autodiff();
    let dir = RunDir::new(run_dir);
    let mut s = open_session(cfg, source, &dir, opts, &ad)?;
    s.cfg.model.validate()?;
    let task = s.cfg.model.task();
    let parts = Parts::of(source, &task, &s.split)?;
    let classes = source.classes();
    let steps_per_epoch = parts.train.len().div_ceil(s.cfg.batch_size.max(1));
    let parameters = s.model.num_params();
    let eval_batch = s.cfg.batch_size.max(8);
    let mut calls_epochs = 0;
    // The next online epoch's episodes, drawn while this one trains.
    let mut ahead: Option<data::DrawAhead> = None;
    let pb = progress::bar((s.cfg.epochs * steps_per_epoch) as u64, "train", opts.quiet);
    pb.set_position((s.state.epochs_done * steps_per_epoch) as u64);
    while s.state.epochs_done < s.cfg.epochs {
        if s.state.stopped_early || opts.stop_after.is_some_and(|n| calls_epochs >= n) {
            break;
        }
        let t0 = Instant::now();
        let epoch = s.state.epochs_done as u64;
        let fresh = match ahead.take() {
            Some(a) if a.epoch == epoch => Some(a.finish()),
            _ => source.redrawn(epoch, &s.split.train, &task),
        };
        let more = s.state.epochs_done + 1 < s.cfg.epochs
            && opts.stop_after.is_none_or(|n| calls_epochs + 1 < n);
        if more {
            ahead = source.redraw_ahead(epoch + 1, &s.split.train, &task);
        }
        let tally = train_epoch(&mut s, source, &parts.train, fresh, &ad, &pb)?;
        let val = predict(
            &s.model,
            source,
            &parts.val,
            &s.cfg.norm,
            eval_batch,
            &device,
        )?;
        let vm = val.metrics(&task, &classes);
        let epoch = s.state.epochs_done + 1;
        let rec = record(&s.cfg, epoch, &tally, &val, &vm, t0.elapsed().as_secs_f64());
        let figures = selection_figures(&s.cfg, &rec);
        let st = &mut s.state;
        let improved = st.best_epoch == 0
            || s.cfg
                .selection
                .improves(figures, st.best_val_accuracy, st.best_val_loss);
        st.epochs_done = epoch;
        if improved {
            st.best_epoch = epoch;
            (st.best_val_accuracy, st.best_val_loss) = figures;
            st.since_best = 0;
        } else {
            st.since_best += 1;
        }
        let last_stage = s.cfg.stages.is_empty()
            || s.cfg.stages.last() == s.cfg.stage_at(epoch.saturating_sub(1));
        if s.cfg.patience > 0 && st.since_best >= s.cfg.patience && last_stage {
            st.stopped_early = true;
        }
        st.history.push(rec.clone());
        append_record(&dir, &rec)?;
        checkpoint::save(&dir.checkpoints(), "last", &s.model, &s.optim, &s.state)?;
        if improved {
            checkpoint::save(&dir.checkpoints(), "best", &s.model, &s.optim, &s.state)?;
        }
        calls_epochs += 1;
    }
    // Stopped early: no use for the next epoch's episodes.
    drop(ahead);
    pb.finish_and_clear();
    let finished = s.state.epochs_done >= s.cfg.epochs || s.state.stopped_early;
    let test = if finished {
        let (best, _, _) = checkpoint::load(&dir.best(), &s.cfg, &ad)?;
        let p = predict(&best, source, &parts.test, &s.cfg.norm, eval_batch, &device)?;
        let m = p.metrics(&task, &classes);
        run_dir::write_json(&dir.test_metrics(), &m)?;
        let per_sample = predict::SamplePredictions::new(source, &parts.test, &task, &p)?;
        run_dir::write_json(&dir.test_predictions(), &per_sample)?;
        Some(m)
    } else {
        None
    };
    Ok(TrainOutcome {
        run_dir: run_dir.to_path_buf(),
        history: s.state.history.clone(),
        best_epoch: s.state.best_epoch,
        test,
        init_report: s.init_report,
        weights: s.weights,
        parameters,
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn append_record(dir: &RunDir, rec: &EpochRecord) -> Result<(), TrainError> {
    let path = dir.metrics_log();
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(|e| TrainError::file(&path, e))?;
    let line = serde_json::to_string(rec).map_err(|e| TrainError::file(&path, e))?;
    writeln!(f, "{line}").map_err(|e| TrainError::file(&path, e))
}
