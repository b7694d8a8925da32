//! Training runs as the CLI and the quick start ask for them: pick the data
//! (a dataset folder or the simulator in memory), apply the ablation flags
//! to a model preset, train one run per seed, write each run's report and
//! figures, and aggregate `--seeds K` as mean and standard deviation.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use vitac_models::models::str_cmfnet::{FrmMode, Modality, TimePooling};
use vitac_models::ModelConfig;

use crate::batch::{ClipTask, LabelKind, WindowName};
use crate::eval::metrics::{mean_std, Metrics};
use crate::report;
use crate::train::{self, Source, TrainConfig, TrainError, TrainOptions, TrainOutcome};

/// Model-level overrides of a preset (the paper's ablations).
#[derive(Debug, Clone, Default)]
pub struct Ablation {
    pub frm: Option<FrmMode>,
    pub cross_attention: Option<bool>,
    pub fusion_layers: Option<usize>,
    pub modality: Option<Modality>,
    pub shared_qkv: Option<bool>,
    pub frame_delta: Option<bool>,
    pub time_pooling: Option<TimePooling>,
}

impl Ablation {
    pub fn apply(&self, model: &mut ModelConfig) {
        match model {
            ModelConfig::StrCmfnet(c) => {
                if let Some(v) = self.frm {
                    c.frm = v;
                }
                if let Some(v) = self.cross_attention {
                    c.cross_attention = v;
                }
                if let Some(v) = self.fusion_layers {
                    c.fusion_layers = v;
                }
                if let Some(v) = self.modality {
                    c.modality = v;
                }
                if let Some(v) = self.shared_qkv {
                    c.shared_qkv = v;
                }
                if let Some(v) = self.frame_delta {
                    c.frame_delta = v;
                }
                if let Some(v) = self.time_pooling {
                    c.time_pooling = v;
                }
            }
        }
    }
}

/// The task a model config implies.
pub fn task_for(model: &ModelConfig, window: WindowName, force_params: usize) -> ClipTask {
    match model {
        ModelConfig::StrCmfnet(c) => ClipTask {
            label: LabelKind::GraspState,
            window,
            frames: c.frames,
            vision: c.modality.vision().then_some(c.vision_size),
            tactile: c.modality.tactile().then_some(c.tactile_size),
            force_params,
        },
    }
}

/// Where the episodes come from.
#[derive(Debug, Clone)]
pub enum DataSpec {
    Folder(PathBuf),
    Sim {
        preset: String,
        episodes: usize,
        seed: u64,
    },
}

/// Loads or simulates the episodes.
pub fn load_source(spec: &DataSpec, quiet: bool) -> Result<Source, TrainError> {
    match spec {
        DataSpec::Folder(dir) => Ok(Source::Disk(vitac_data::Dataset::open(dir)?)),
        DataSpec::Sim {
            preset,
            episodes,
            seed,
        } => {
            let p = vitac_sim::Preset::by_name(preset)
                .map_err(|e| TrainError::Invalid(e.to_string()))?;
            let pb = crate::progress::bar(*episodes as u64, "simulate", quiet);
            let eps = vitac_sim::simulate(&p, *episodes, *seed, &|| pb.inc(1));
            pb.finish_and_clear();
            Ok(Source::Memory {
                name: format!("{preset} (simulated, {episodes} episodes, seed {seed})"),
                classes: p.class_names(),
                episodes: eps,
            })
        }
    }
}

/// Writes `report.md` and the figures of one finished run.
pub fn write_run_report(
    out: &TrainOutcome,
    cfg: &TrainConfig,
    data: &str,
) -> Result<(), TrainError> {
    let dir = &out.run_dir;
    report::write_figures(dir, &out.history, out.test.as_ref())
        .map_err(|e| TrainError::file(dir, e))?;
    let mut md = String::new();
    let _ = writeln!(md, "# {} run\n", cfg.model.name());
    let _ = writeln!(md, "- data: {data}\n- task: {} from the {:?} window, T = {}\n- parameters: {}\n- GFLOPs per forward (batch 1): {:.3}\n- epochs run: {} (best: {})\n- wall time: {:.1} s\n", cfg.task.label.name(), cfg.task.window, cfg.task.frames, out.parameters, cfg.model.flops() / 1e9, out.history.len(), out.best_epoch, out.seconds);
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
    if let Some(m) = &out.test {
        let _ = writeln!(
            md,
            "## Test metrics (best checkpoint)\n\n{}",
            report::metrics_markdown(m)
        );
    }
    let _ = writeln!(md, "![learning curves](learning_curves.png)\n\n![confusion](confusion.png)\n\n## Epochs\n\n| epoch | lr | train loss | train acc | val loss | val acc | val macro F1 | s |\n|---|---|---|---|---|---|---|---|");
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
    crate::train::checkpoint::write_atomic(&dir.join("report.md"), md.as_bytes())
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
        let o = train::train(&c, source, &dir, opts)?;
        let saved: TrainConfig = train::read_json(&dir.join("config.json"))?;
        write_run_report(&o, &saved, &source.name())?;
        outcomes.push(o);
    }
    if seeds > 1 {
        let tests: Vec<&Metrics> = outcomes.iter().filter_map(|o| o.test.as_ref()).collect();
        let (acc, acc_sd) = mean_std(&tests.iter().map(|m| m.accuracy).collect::<Vec<_>>());
        let (f1, f1_sd) = mean_std(&tests.iter().map(|m| m.macro_f1).collect::<Vec<_>>());
        let mut md = format!("# {} over {} seeds\n\naccuracy {:.1} % ({:.1} %), macro F1 {:.1} % ({:.1} %)\n\n| seed | accuracy | macro F1 |\n|---|---|---|\n", cfg.model.name(), tests.len(), 100.0 * acc, 100.0 * acc_sd, 100.0 * f1, 100.0 * f1_sd);
        for (o, m) in outcomes.iter().zip(&tests) {
            let _ = writeln!(
                md,
                "| {} | {:.1} % | {:.1} % |",
                o.run_dir.display(),
                100.0 * m.accuracy,
                100.0 * m.macro_f1
            );
        }
        crate::train::checkpoint::write_atomic(&out.join("report.md"), md.as_bytes())?;
    }
    Ok(outcomes)
}
