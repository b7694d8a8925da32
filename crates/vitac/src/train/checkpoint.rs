//! Checkpoints: weights, optimiser moments and the run state (epoch, step,
//! best so far, history), written to a temporary folder and renamed into
//! place, so a crash never leaves a half checkpoint.

use std::path::Path;

use serde::{Deserialize, Serialize};
use vitac_models::burn::module::{Module, ModuleVisitor, Param};
use vitac_models::burn::store::ModuleRecord;
use vitac_models::burn::tensor::{Device, Tensor};
use vitac_models::Model;

pub use super::run_dir::write_atomic;
use super::run_dir::{read_json, write_json, RunDir};
use super::{init_model, optimizer, EpochRecord, TrainConfig, TrainError};

/// Where a run stands after its last finished epoch.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct State {
    pub epochs_done: usize,
    /// Optimizer steps taken (the scheduler's position).
    pub global_step: usize,
    pub best_epoch: usize,
    pub best_val_accuracy: f64,
    pub best_val_loss: f64,
    pub since_best: usize,
    pub stopped_early: bool,
    pub history: Vec<EpochRecord>,
}

/// The previous copy of checkpoint `name` under `dir`, kept while a save
/// swaps the new one in (what [`load`] falls back to after a crash there).
pub fn previous_copy(dir: &Path, name: &str) -> std::path::PathBuf {
    dir.join(format!(".old-{name}"))
}

/// Saves checkpoint `name` (`last` or `best`) under `dir`.
pub fn save(
    dir: &Path,
    name: &str,
    model: &Model,
    optim: &vitac_models::burn::optim::ModuleOptimizer,
    state: &State,
) -> Result<(), TrainError> {
    let tmp = dir.join(format!(".tmp-{name}"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::file(&tmp, e))?;
    model
        .clone()
        .into_record()
        .save(tmp.join("model.bpk"))
        .map_err(|e| TrainError::file(&tmp.join("model.bpk"), e))?;
    optim
        .save(tmp.join("optim.bpk"))
        .map_err(|e| TrainError::file(&tmp.join("optim.bpk"), e))?;
    write_json(&tmp.join("state.json"), state)?;
    let target = dir.join(name);
    let old = previous_copy(dir, name);
    let _ = std::fs::remove_dir_all(&old);
    if target.exists() {
        std::fs::rename(&target, &old).map_err(|e| TrainError::file(&target, e))?;
    }
    std::fs::rename(&tmp, &target).map_err(|e| TrainError::file(&target, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Loads checkpoint folder `dir` (falling back to the previous copy if a
/// crash interrupted the swap) for the run configured by `cfg`.
pub fn load(
    dir: &Path,
    cfg: &TrainConfig,
    device: &Device,
) -> Result<(Model, vitac_models::burn::optim::ModuleOptimizer, State), TrainError> {
    let dir = if dir.join("state.json").exists() {
        dir.to_path_buf()
    } else {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let old = previous_copy(dir.parent().unwrap_or(Path::new("")), &name);
        if old.join("state.json").exists() {
            old
        } else {
            return Err(TrainError::file(
                dir,
                "no checkpoint here (was the run started?)",
            ));
        }
    };
    cfg.check_norm().map_err(TrainError::Invalid)?;
    let state: State = read_json(&dir.join("state.json"))?;
    let record = ModuleRecord::load(dir.join("model.bpk"))
        .map_err(|e| TrainError::file(&dir.join("model.bpk"), e))?;
    let model = init_model(&cfg.model, device, cfg.seed)?
        .try_load_record(record)
        .map_err(|e| TrainError::file(&dir.join("model.bpk"), e))?;
    let optim = optimizer(cfg)
        .load(dir.join("optim.bpk"))
        .map_err(|e| TrainError::file(&dir.join("optim.bpk"), e))?;
    Ok((model, optim, state))
}

/// Parameter paths and shapes of a module.
struct Shapes {
    path: Vec<String>,
    out: Vec<(String, Vec<usize>)>,
}

impl ModuleVisitor for Shapes {
    fn enter_module(&mut self, name: &str, _ty: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        self.out
            .push((self.path.join("."), p.lazy_shape().to_vec()));
    }
}

fn shapes(m: &Model) -> Vec<(String, Vec<usize>)> {
    let mut v = Shapes {
        path: vec![],
        out: vec![],
    };
    m.visit(&mut v);
    v.out
}

/// Which parameters `init_from` loaded and which it left freshly initialised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitReport {
    pub from: String,
    pub loaded: Vec<String>,
    pub reinitialised: Vec<String>,
}

/// Loads into `model` every parameter of run `from`'s best checkpoint whose
/// path and shape match; the others keep their fresh initialisation.
pub fn init_from(
    model: Model,
    from: &Path,
    device: &Device,
) -> Result<(Model, InitReport), TrainError> {
    let src = RunDir::new(from);
    let src_cfg: TrainConfig = src.read_config()?;
    let src_file = src.best().join("model.bpk");
    let src_shapes = shapes(&init_model(&src_cfg.model, device, src_cfg.seed)?);
    let mine = shapes(&model);
    let (mut loaded, mut reinitialised) = (Vec::new(), Vec::new());
    for (p, s) in &mine {
        if src_shapes.iter().any(|(q, t)| q == p && t == s) {
            loaded.push(p.clone());
        } else {
            reinitialised.push(p.clone());
        }
    }
    let record = ModuleRecord::load(&src_file)
        .map_err(|e| TrainError::file(&src_file, e))?
        .validate(false)
        .allow_partial(true)
        .allow_unused(true);
    let model = model
        .try_load_record(record)
        .map_err(|e| TrainError::file(&src_file, e))?;
    Ok((
        model,
        InitReport {
            from: from.display().to_string(),
            loaded,
            reinitialised,
        },
    ))
}
