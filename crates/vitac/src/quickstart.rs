//! `vitac quickstart`: the main job on the built-in simulator. Simulates the
//! fruit-grasping preset, validates what was written, shows one slip, one
//! safe and one over-force episode as contact sheets, and measures the
//! non-sensor baselines on held-out episodes, the bar any fusion model must
//! clear. (Training the fusion networks joins this job with the engine.)

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use vitac_data::{split, Episode, GraspState};

use crate::baselines::{majority_rate, BaselineFeatures, LogisticRegression};
use crate::inspect::{inspect, InspectReport};
use crate::sheet::contact_sheet;
use crate::simulate::simulate_dataset;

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
    #[error("the simulated dataset failed validation:\n{0}")]
    Invalid(String),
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
        write!(
            f,
            "  | reference: + friction, size, stiffness (hidden truth) | {:>7.1}% |",
            100.0 * self.revealed_upper
        )
    }
}

/// Baselines on grasp-state episodes with a stratified split (25 % test).
pub fn grasp_state_baselines(episodes: &[Episode], n_objects: usize, seed: u64) -> BaselineTable {
    let labelled: Vec<&Episode> = episodes
        .iter()
        .filter(|e| e.labels.grasp_state.is_some())
        .collect();
    let y: Vec<usize> = labelled
        .iter()
        .filter_map(|e| e.labels.grasp_state.map(|g| g.index()))
        .collect();
    let s = split::stratified(&y, 0.0, 0.25, seed);
    let pick = |ix: &[usize]| -> (Vec<&Episode>, Vec<usize>) {
        (
            ix.iter().map(|&i| labelled[i]).collect(),
            ix.iter().map(|&i| y[i]).collect(),
        )
    };
    let (tr_x, tr_y) = pick(&s.train);
    let (te_x, te_y) = pick(&s.test);
    let acc = |f| LogisticRegression::fit(&tr_x, &tr_y, 3, n_objects, f).accuracy(&te_x, &te_y);
    let mut counts = [0usize; 3];
    for &c in &y {
        counts[c] += 1;
    }
    BaselineTable {
        train: tr_x.len(),
        test: te_x.len(),
        majority: majority_rate(&tr_y, &te_y, 3),
        force_only: acc(BaselineFeatures::Force),
        force_and_object: acc(BaselineFeatures::ForceAndObject),
        revealed_upper: acc(BaselineFeatures::ForceObjectAndRevealed),
        counts,
    }
}

/// What the quick start produced.
#[derive(Debug)]
pub struct QuickstartReport {
    pub out: PathBuf,
    pub inspect: InspectReport,
    pub baselines: BaselineTable,
    pub sheets: Vec<(GraspState, String, PathBuf)>,
    pub seconds: f64,
}

impl std::fmt::Display for QuickstartReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "dataset: {} ({} episodes, valid: {})",
            self.out.display(),
            self.inspect.episodes,
            self.inspect.is_valid()
        )?;
        writeln!(f, "{}", self.baselines)?;
        for (g, id, p) in &self.sheets {
            writeln!(f, "sheet ({}): {} -> {}", g.name(), id, p.display())?;
        }
        write!(
            f,
            "done in {:.1} s; report: {}",
            self.seconds,
            self.out.join("report.md").display()
        )
    }
}

/// Runs the quick start into `out`.
pub fn run(
    out: &Path,
    episodes: usize,
    seed: u64,
    quiet: bool,
) -> Result<QuickstartReport, QuickstartError> {
    let start = std::time::Instant::now();
    let data = out.join("fruit-grasp");
    let ds = simulate_dataset("fruit-grasp", episodes, seed, &data, quiet)?;
    let report = inspect(&data, true)?;
    if !report.is_valid() {
        return Err(QuickstartError::Invalid(report.to_string()));
    }
    let mut loaded = Vec::with_capacity(ds.len());
    for i in 0..ds.len() {
        loaded.push(ds.load_index(i)?);
    }
    let baselines = grasp_state_baselines(&loaded, ds.info.classes.len(), seed);
    let mut sheets = Vec::new();
    for g in GraspState::ALL {
        if let Some(ep) = loaded.iter().find(|e| e.labels.grasp_state == Some(g)) {
            let p = out.join(format!("sheet-{}.png", g.name()));
            contact_sheet(ep, &p)?;
            sheets.push((g, ep.id.clone(), p));
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let qs = QuickstartReport {
        out: out.to_path_buf(),
        inspect: report,
        baselines,
        sheets,
        seconds,
    };
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# vitac quick start\n\n```\n{qs}\n```\n\n## Dataset\n\n```\n{}\n```",
        qs.inspect
    );
    let p = out.join("report.md");
    std::fs::write(&p, md).map_err(|e| QuickstartError::Io { path: p, source: e })?;
    Ok(qs)
}
