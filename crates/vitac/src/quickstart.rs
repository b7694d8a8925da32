//! `vitac quickstart`: the main job on the built-in simulator. Simulates the
//! fruit-grasping preset in memory, shows one slip, one safe and one
//! over-force episode as contact sheets, trains the small STR-CMFNet,
//! evaluates it on held-out episodes, and measures the non-sensor baselines
//! (majority class, logistic regression on the force parameters, and on the
//! force parameters plus object id) on the same held-out episodes: the bar
//! the fusion model must clear.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use vitac_data::{split, Episode, GraspState};

use crate::baselines::{majority_rate, BaselineFeatures, LogisticRegression};
use crate::sheet::contact_sheet;

/// The run folder inside the quick start's output.
const RUN: &str = "run";

/// The quick start's STR-CMFNet preset: `small` as it learns best from
/// fresh episodes every epoch (`StrCmfNetConfig::small_online`).
pub const QUICKSTART_PRESET: &str = "small-online";

#[derive(Debug, thiserror::Error)]
pub enum QuickstartError {
    #[error(transparent)]
    Sim(#[from] vitac_sim::SimError),
    #[error(transparent)]
    Data(#[from] vitac_data::DataError),
    #[error(transparent)]
    Sheet(#[from] crate::sheet::SheetError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
}

/// Accuracies of the non-sensor baselines on the same held-out episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineTable {
    pub train: usize,
    pub test: usize,
    pub majority: f64,
    pub force_only: f64,
    pub force_and_object: f64,
    pub revealed_upper: f64,
    /// Reference: force parameters + object id + hand-made tactile statistics.
    pub tactile_statistics: f64,
    /// Label counts slip / safe / over-force over all episodes.
    pub counts: [usize; 3],
}

impl std::fmt::Display for BaselineTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n: usize = self.counts.iter().sum();
        let pct = |c: usize| 100.0 * c as f64 / n.max(1) as f64;
        writeln!(
            f,
            "labels: slip {} ({:.0}%), safe {} ({:.0}%), over-force {} ({:.0}%)",
            self.counts[0],
            pct(self.counts[0]),
            self.counts[1],
            pct(self.counts[1]),
            self.counts[2],
            pct(self.counts[2])
        )?;
        writeln!(
            f,
            "held-out accuracy ({} train / {} test episodes, stratified):",
            self.train, self.test
        )?;
        writeln!(
            f,
            "  | predictor                                             | accuracy |"
        )?;
        writeln!(
            f,
            "  |-------------------------------------------------------|----------|"
        )?;
        writeln!(
            f,
            "  | majority class                                        | {:>7.1}% |",
            100.0 * self.majority
        )?;
        writeln!(
            f,
            "  | logistic regression: force parameters                | {:>7.1}% |",
            100.0 * self.force_only
        )?;
        writeln!(
            f,
            "  | logistic regression: force parameters + object id     | {:>7.1}% |",
            100.0 * self.force_and_object
        )?;
        writeln!(
            f,
            "  | reference: + friction, size, stiffness (hidden truth) | {:>7.1}% |",
            100.0 * self.revealed_upper
        )?;
        write!(
            f,
            "  | reference: + tactile change, contact area per frame   | {:>7.1}% |",
            100.0 * self.tactile_statistics
        )
    }
}

/// Baselines on grasp-state episodes: fitted on `train`, scored on `test` (indices into `episodes`).
pub fn grasp_state_baselines_on(
    episodes: &[Episode],
    train: &[usize],
    test: &[usize],
    n_objects: usize,
) -> BaselineTable {
    let label = |i: usize| {
        episodes[i]
            .labels
            .grasp_state
            .map(|g| g.index())
            .unwrap_or(0)
    };
    let tr_x: Vec<&Episode> = train.iter().map(|&i| &episodes[i]).collect();
    let tr_y: Vec<usize> = train.iter().map(|&i| label(i)).collect();
    let te_x: Vec<&Episode> = test.iter().map(|&i| &episodes[i]).collect();
    let te_y: Vec<usize> = test.iter().map(|&i| label(i)).collect();
    let acc = |f| LogisticRegression::fit(&tr_x, &tr_y, 3, n_objects, f).accuracy(&te_x, &te_y);
    let mut counts = [0usize; 3];
    for e in episodes {
        if let Some(g) = e.labels.grasp_state {
            counts[g.index()] += 1;
        }
    }
    BaselineTable {
        train: tr_x.len(),
        test: te_x.len(),
        majority: majority_rate(&tr_y, &te_y, 3),
        force_only: acc(BaselineFeatures::Force),
        force_and_object: acc(BaselineFeatures::ForceAndObject),
        revealed_upper: acc(BaselineFeatures::ForceObjectAndRevealed),
        tactile_statistics: acc(BaselineFeatures::ForceObjectAndTactile),
        counts,
    }
}

/// Baselines on grasp-state episodes with a stratified split (25 % test).
pub fn grasp_state_baselines(episodes: &[Episode], n_objects: usize, seed: u64) -> BaselineTable {
    let y: Vec<usize> = episodes
        .iter()
        .map(|e| e.labels.grasp_state.map(|g| g.index()).unwrap_or(0))
        .collect();
    let s = split::stratified(&y, 0.0, 0.25, seed);
    grasp_state_baselines_on(episodes, &s.train, &s.test, n_objects)
}

/// What the quick start produced.
#[derive(Debug)]
pub struct QuickstartReport {
    pub out: PathBuf,
    pub episodes: usize,
    pub baselines: BaselineTable,
    pub model: Option<crate::eval::metrics::Metrics>,
    pub epochs: usize,
    /// Settings given over the preset's (`--set`).
    pub settings: Vec<String>,
    pub train_seconds: f64,
    pub sheets: Vec<(GraspState, String, PathBuf)>,
    pub seconds: f64,
}

impl std::fmt::Display for QuickstartReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "fruit-grasp, {} simulated episodes (in memory)",
            self.episodes
        )?;
        writeln!(f, "{}", self.baselines)?;
        if let Some(m) = &self.model {
            writeln!(
                f,
                "  | STR-CMFNet {QUICKSTART_PRESET}, {:>2} epochs, {:>4.0} s training  | {:>7.1}% |",
                self.epochs,
                self.train_seconds,
                100.0 * m.accuracy
            )?;
            if !self.settings.is_empty() {
                writeln!(
                    f,
                    "model settings over {QUICKSTART_PRESET}: {}",
                    self.settings.join(", ")
                )?;
            }
            writeln!(
                f,
                "model macro F1 {:.1} %; per class F1: {}",
                100.0 * m.macro_f1,
                m.per_class
                    .iter()
                    .map(|c| format!("{} {:.1} %", c.name, 100.0 * c.f1))
                    .collect::<Vec<_>>()
                    .join(", ")
            )?;
            let b = &self.baselines;
            let best = b.majority.max(b.force_only).max(b.force_and_object);
            let n = b.test.max(1) as f64;
            writeln!(
                f,
                "model minus the strongest baseline: {:+.1} points (one accuracy on {} episodes has a standard error of {:.1} points)",
                100.0 * (m.accuracy - best),
                b.test,
                100.0 * (m.accuracy * (1.0 - m.accuracy) / n).sqrt()
            )?;
            writeln!(
                f,
                "model minus the tactile-statistics reference: {:+.1} points (what a linear model reads from two numbers per tactile frame)",
                100.0 * (m.accuracy - b.tactile_statistics)
            )?;
        }
        for (g, id, p) in &self.sheets {
            writeln!(f, "sheet ({}): {} -> {}", g.name(), id, p.display())?;
        }
        write!(
            f,
            "done in {:.1} s; run and report: {}",
            self.seconds,
            crate::train::RunDir::new(self.out.join(RUN))
                .report()
                .display()
        )
    }
}

/// What a quick start runs.
#[derive(Debug, Clone)]
pub struct QuickstartOptions {
    /// Simulated episodes of the fixed set (train / validation / test).
    pub episodes: usize,
    /// Seed of the episodes, the split and the training.
    pub seed: u64,
    /// Training epochs (0: baselines only).
    pub epochs: usize,
    /// Model settings applied after the quick start's own (`KEY=VALUE`).
    pub settings: Vec<String>,
}

/// Runs the quick start into `out`: simulate in memory, train the small
/// STR-CMFNet for `epochs` (0: skip training), evaluate it and the
/// baselines on the same held-out episodes.
pub fn run(
    out: &Path,
    options: &QuickstartOptions,
    quiet: bool,
) -> Result<QuickstartReport, QuickstartError> {
    let QuickstartOptions {
        episodes,
        seed,
        epochs,
        ref settings,
    } = *options;
    let start = std::time::Instant::now();
    std::fs::create_dir_all(out).map_err(|e| QuickstartError::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    let source = crate::runs::load_source(
        &crate::runs::DataSpec::Sim {
            preset: "fruit-grasp".into(),
            episodes,
            seed,
            // Fresh training episodes every epoch: the small model memorises
            // a fixed set of 975 clips within 10 epochs (README).
            online: true,
        },
        quiet,
    )?;
    let crate::train::Source::Memory {
        episodes: eps,
        classes,
        ..
    } = &source
    else {
        unreachable!("simulated data is in memory")
    };
    let mut sheets = Vec::new();
    for g in GraspState::ALL {
        if let Some(ep) = eps.iter().find(|e| e.labels.grasp_state == Some(g)) {
            let p = out.join(format!("sheet-{}.png", g.name()));
            contact_sheet(ep, &p)?;
            sheets.push((g, ep.id.clone(), p));
        }
    }
    let mut model_cfg = vitac_models::ModelConfig::preset("str-cmfnet", QUICKSTART_PRESET)
        .map_err(crate::train::TrainError::from)?;
    crate::runs::apply_settings(&mut model_cfg, settings)?;
    let mut cfg = crate::train::TrainConfig::new(model_cfg);
    cfg.seed = seed;
    cfg.epochs = epochs.max(1);
    cfg.lr = 2e-3;
    let run_dir = out.join(RUN);
    if run_dir.exists() {
        std::fs::remove_dir_all(&run_dir).map_err(|e| QuickstartError::Io {
            path: run_dir.clone(),
            source: e,
        })?;
    }
    let split = crate::train::make_split(&cfg, &source)?;
    let baselines = grasp_state_baselines_on(eps, &split.train, &split.test, classes.len());
    let (model, train_seconds) = if epochs > 0 {
        let t = std::time::Instant::now();
        let outs = crate::runs::train_seeds(
            &cfg,
            &source,
            &run_dir,
            1,
            &crate::train::TrainOptions {
                quiet,
                ..Default::default()
            },
        )?;
        (
            outs.first().and_then(|o| o.primary_test()).cloned(),
            t.elapsed().as_secs_f64(),
        )
    } else {
        (None, 0.0)
    };
    let seconds = start.elapsed().as_secs_f64();
    let qs = QuickstartReport {
        out: out.to_path_buf(),
        episodes,
        baselines,
        model,
        epochs: cfg.epochs,
        settings: settings.clone(),
        train_seconds,
        sheets,
        seconds,
    };
    let mut md = String::new();
    let _ = writeln!(md, "# vitac quick start\n\n```\n{qs}\n```");
    let p = crate::train::RunDir::new(out).report();
    std::fs::write(&p, md).map_err(|e| QuickstartError::Io { path: p, source: e })?;
    Ok(qs)
}
