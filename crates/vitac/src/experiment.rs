//! The papers' tables as data: `vitac experiment NAME --out DIR`.
//!
//! A spec (TOML; the project's live in `crates/vitac/experiments/` and are
//! built into the binary, and a user may copy one, edit it and pass its
//! path) names the dataset, the `vitac train` flags every row shares, and
//! the rows: model, preset, config overrides, flags of their own, and the
//! paper's figure. Every row is trained with the same seeds on one split
//! (the shared flags fix `--split-seed`), so `compare` pairs them sample by
//! sample; the rows share one simulated dataset, loaded once. A row whose
//! last seed has its test predictions is done, so an interrupted experiment
//! resumes at the first unfinished run. Written: `table.md` (the paired
//! comparison, then vitac beside the paper, the spec's caveats and compute
//! budget), `table.csv` and `table.png` (mean test accuracy with one
//! standard deviation either side; the paper's figure as a tick).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use serde::Deserialize;

use crate::compare::{compare, Comparison, Row};
use crate::figure::{colour, font, text_width, Canvas, DrawError, Rgb};
use crate::runs::{load_source, DataSpec};
use crate::train::{RunDir, Source, TrainError};

/// The specs shipped with vitac: (name, TOML text).
pub const SPECS: &[(&str, &str)] = &[
    ("gvt-table2", include_str!("../experiments/gvt-table2.toml")),
    ("gvt-table4", include_str!("../experiments/gvt-table4.toml")),
    (
        "str-cmfnet-table1",
        include_str!("../experiments/str-cmfnet-table1.toml"),
    ),
    (
        "str-cmfnet-table1-extended",
        include_str!("../experiments/str-cmfnet-table1-extended.toml"),
    ),
    (
        "str-cmfnet-table2",
        include_str!("../experiments/str-cmfnet-table2.toml"),
    ),
    (
        "str-cmfnet-table3",
        include_str!("../experiments/str-cmfnet-table3.toml"),
    ),
    (
        "str-cmfnet-table4",
        include_str!("../experiments/str-cmfnet-table4.toml"),
    ),
    (
        "vtfsa-table1",
        include_str!("../experiments/vtfsa-table1.toml"),
    ),
    (
        "vtfsa-table3",
        include_str!("../experiments/vtfsa-table3.toml"),
    ),
    ("vtn-table2", include_str!("../experiments/vtn-table2.toml")),
    ("vtn-table4", include_str!("../experiments/vtn-table4.toml")),
];

/// An experiment: one table of a paper.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    pub name: String,
    pub title: String,
    /// The paper and table it reproduces.
    pub source: String,
    pub budget: Budget,
    pub data: DataPlan,
    /// Seeds per row (`--seeds` overrides).
    #[serde(default = "three")]
    pub seeds: usize,
    /// `vitac train` flags every row shares (split, epochs, selection).
    #[serde(default)]
    pub train: Vec<String>,
    /// Flags appended at `--quick` size (fewer epochs, a smaller preset).
    #[serde(default)]
    pub quick: Vec<String>,
    /// The row the others are compared with.
    pub reference: String,
    /// The head compared (default: each run's first).
    #[serde(default)]
    pub head: Option<String>,
    /// A class whose precision, recall and F1 are reported (e.g. `slip`).
    #[serde(default)]
    pub class: Option<String>,
    /// Groupings of the test samples to break accuracy down by.
    #[serde(default)]
    pub by: Vec<String>,
    /// Where the paper is inconsistent or vitac's setting differs.
    #[serde(default)]
    pub caveats: Vec<String>,
    /// Values for `{NAME}` in any flag (e.g. a stage's epochs).
    #[serde(default)]
    pub vars: BTreeMap<String, String>,
    /// The values of `vars` at `--quick` size.
    #[serde(default)]
    pub quick_vars: BTreeMap<String, String>,
    pub rows: Vec<RowSpec>,
}

fn three() -> usize {
    3
}

/// What a spec costs on this project's 2-core machine.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    pub quick: String,
    pub full: String,
}

/// The simulated dataset of an experiment (`--data DIR` replaces it).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataPlan {
    pub sim: String,
    pub episodes: usize,
    pub quick_episodes: usize,
    #[serde(default)]
    pub seed: u64,
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowSpec {
    /// The row's name, also its run folder's.
    pub name: String,
    pub model: String,
    #[serde(default)]
    pub preset: Option<String>,
    /// Config overrides, `KEY=VALUE` as `--set` takes them.
    #[serde(default)]
    pub set: Vec<String>,
    /// Other `vitac train` flags of this row.
    #[serde(default)]
    pub flags: Vec<String>,
    /// The paper's figure for this row, as printed there.
    #[serde(default)]
    pub paper: Option<String>,
}

impl Spec {
    /// A shipped spec by name, or a spec file by path.
    pub fn named(name: &str) -> Result<Spec, TrainError> {
        let path = Path::new(name);
        if name.ends_with(".toml") || path.is_file() {
            let text = std::fs::read_to_string(path).map_err(|e| TrainError::file(path, e))?;
            return Spec::parse(&text, name);
        }
        match SPECS.iter().find(|(n, _)| *n == name) {
            Some((n, text)) => Spec::parse(text, n),
            None => Err(TrainError::Invalid(format!(
                "no experiment {name:?}; the experiments: {} (or a spec file's path)",
                SPECS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
            ))),
        }
    }

    /// Parses and checks a spec; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Spec, TrainError> {
        let spec: Spec = toml::from_str(text)
            .map_err(|e| TrainError::Invalid(format!("experiment {origin}: {e}")))?;
        spec.check()
            .map_err(|e| TrainError::Invalid(format!("experiment {origin}: {e}")))?;
        Ok(spec)
    }

    fn check(&self) -> Result<(), String> {
        if self.rows.is_empty() {
            return Err("no rows".into());
        }
        let mut names = BTreeSet::new();
        for r in &self.rows {
            let folder_safe = !r.name.is_empty()
                && !r.name.starts_with('.')
                && r.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.+".contains(c));
            if !folder_safe {
                return Err(format!(
                    "row name {:?}: letters, digits, '-', '_', '.' and '+' only (it names a folder)",
                    r.name
                ));
            }
            if !names.insert(r.name.as_str()) {
                return Err(format!("row {:?} twice", r.name));
            }
        }
        if let Some(r) = self
            .rows
            .iter()
            .find(|r| RESERVED.contains(&r.name.as_str()))
        {
            return Err(format!(
                "row name {:?} is taken by the experiment's own files",
                r.name
            ));
        }
        if !names.contains(self.reference.as_str()) {
            return Err(format!("reference {:?} is no row", self.reference));
        }
        if self.seeds == 0 || self.data.episodes == 0 || self.data.quick_episodes == 0 {
            return Err("seeds and episodes must be at least 1".into());
        }
        if let Some(k) = self.quick_vars.keys().find(|k| !self.vars.contains_key(*k)) {
            return Err(format!("quick_vars.{k} has no entry in vars"));
        }
        for row in &self.rows {
            for quick in [false, true] {
                let flags = self.train_flags(row, quick);
                if let Some(t) = flags.iter().find(|t| t.contains('{')) {
                    return Err(format!("row {:?}: {t:?} names no entry of vars", row.name));
                }
            }
        }
        Ok(())
    }

    /// `text` with each `{NAME}` of `vars` (at `--quick`, `quick_vars` first) replaced.
    fn substitute(&self, text: &str, quick: bool) -> String {
        let mut out = text.to_string();
        for (k, v) in &self.vars {
            let v = match quick {
                true => self.quick_vars.get(k).unwrap_or(v),
                false => v,
            };
            out = out.replace(&format!("{{{k}}}"), v);
        }
        out
    }

    /// The `vitac train` flags of `row` (without `--data`, `--seeds`,
    /// `--out`): the row's model, preset and settings, then the shared
    /// flags, the row's own and at `--quick` the quick ones, a later flag
    /// replacing an earlier one of the same name (`--set`, `--stage` and
    /// `--init-weights` add up instead).
    pub fn train_flags(&self, row: &RowSpec, quick: bool) -> Vec<String> {
        let mut f = vec!["--model".to_string(), row.model.clone()];
        if let Some(p) = &row.preset {
            f.extend(["--preset".to_string(), p.clone()]);
        }
        for s in &row.set {
            f.extend(["--set".to_string(), s.clone()]);
        }
        let mut f = merge_flags(f, &self.train);
        f = merge_flags(f, &row.flags);
        if quick {
            f = merge_flags(f, &self.quick);
        }
        f.iter().map(|t| self.substitute(t, quick)).collect()
    }
}

/// Flags `vitac train` takes more than once.
const REPEATABLE: [&str; 3] = ["--set", "--stage", "--init-weights"];

/// Flags as (name, value) groups: a value is the next token not starting
/// with `--`.
fn flag_groups(flags: &[String]) -> Vec<(String, Option<String>)> {
    let mut out: Vec<(String, Option<String>)> = Vec::new();
    for t in flags {
        match out.last_mut() {
            Some((_, v @ None)) if !t.starts_with("--") => *v = Some(t.clone()),
            _ => out.push((t.clone(), None)),
        }
    }
    out
}

/// `base` then `later`, where a flag of `later` drops `base`'s of the same
/// name unless it is [`REPEATABLE`].
fn merge_flags(base: Vec<String>, later: &[String]) -> Vec<String> {
    let later = flag_groups(later);
    let mut kept: Vec<(String, Option<String>)> = flag_groups(&base)
        .into_iter()
        .filter(|(name, _)| {
            REPEATABLE.contains(&name.as_str()) || !later.iter().any(|(l, _)| l == name)
        })
        .collect();
    kept.extend(later);
    kept.into_iter()
        .flat_map(|(name, value)| std::iter::once(name).chain(value))
        .collect()
}

/// How one experiment is run.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub out: PathBuf,
    /// Seeds per row (None: the spec's).
    pub seeds: Option<usize>,
    /// The spec's `--quick` size: its quick episodes and flags.
    pub quick: bool,
    /// A dataset folder in place of the spec's simulated one.
    pub data: Option<PathBuf>,
}

/// What a run of an experiment did.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub comparison: Comparison,
    /// Rows trained now, and rows found finished.
    pub trained: Vec<String>,
    pub skipped: Vec<String>,
    /// `table.md`; `table.csv` and `table.png` beside it.
    pub table: PathBuf,
}

/// Names in OUT the experiment writes itself.
const RESERVED: [&str; 4] = ["data", "table.md", "table.csv", "table.png"];

/// The file in a row's folder that says what its runs were trained with.
const ROW_STAMP: &str = "experiment-row.json";

/// Whether a row's runs are all finished (its last seed has test
/// predictions) as `stamp` says.
fn finished(dir: &Path, seed: u64, seeds: usize, stamp: &serde_json::Value) -> bool {
    let last = match seeds {
        1 => dir.to_path_buf(),
        k => dir.join(format!("seed-{}", seed + k as u64 - 1)),
    };
    RunDir::new(&last).test_predictions().exists() && stamped(dir, stamp)
}

/// Whether the row folder `dir` was begun as `stamp` says: the same flags,
/// seeds and data, and the same model config those flags resolved to (a
/// preset changed since makes the row start again). Stamps written before
/// the model was recorded are taken on their flags.
fn stamped(dir: &Path, stamp: &serde_json::Value) -> bool {
    let Some(stored) = std::fs::read_to_string(dir.join(ROW_STAMP))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return false;
    };
    ["flags", "seeds", "data"]
        .iter()
        .all(|k| stored.get(k) == stamp.get(k))
        && stored
            .get("model")
            .is_none_or(|m| Some(m) == stamp.get("model"))
}

/// The `--seed` a row's flags give (0 when none).
fn base_seed(flags: &[String]) -> u64 {
    flags
        .iter()
        .position(|f| f == "--seed")
        .and_then(|i| flags.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

/// Runs `spec`: each unfinished row through `train_row(args, source)`,
/// `args` being its `vitac train` flags with `--seeds` and `--out` (the
/// binary parses them as `vitac train` does), then the comparison.
/// `model_of(flags)` is the model config a row's flags resolve to (as
/// JSON), which its stamp records.
pub fn run(
    spec: &Spec,
    plan: &Plan,
    quiet: bool,
    model_of: impl Fn(&[String]) -> Result<serde_json::Value, TrainError>,
    mut train_row: impl FnMut(&[String], &Source) -> Result<(), TrainError>,
) -> Result<Outcome, TrainError> {
    let seeds = plan.seeds.unwrap_or(spec.seeds).max(1);
    let data = match &plan.data {
        Some(dir) => dir.clone(),
        None => simulated(spec, plan, quiet)?,
    };
    let source = load_source(&DataSpec::Folder(data.clone()), quiet)?;
    let (mut trained, mut skipped) = (Vec::new(), Vec::new());
    let mut rows = Vec::new();
    for row in &spec.rows {
        let dir = plan.out.join(&row.name);
        let flags = spec.train_flags(row, plan.quick);
        // A row is kept only if trained as asked now: a quick run, other
        // seeds or other data do not count as finished.
        let stamp = serde_json::json!({
            "flags": flags,
            "seeds": seeds,
            "data": data,
            "model": model_of(&flags)?,
        });
        let path = dir.join(ROW_STAMP);
        if finished(&dir, base_seed(&flags), seeds, &stamp) {
            skipped.push(row.name.clone());
        } else {
            let mut args = flags;
            args.extend(["--seeds".to_string(), seeds.to_string()]);
            args.extend(["--out".to_string(), dir.display().to_string()]);
            // A row begun with these flags, seeds and data continues: its
            // finished seeds are kept, an interrupted one resumes from its
            // last epoch (exactly: see `train`), the rest start. Anything
            // else in the folder was trained otherwise and starts again.
            if stamped(&dir, &stamp) {
                args.push("--resume".to_string());
            } else {
                if dir.exists() {
                    std::fs::remove_dir_all(&dir).map_err(|e| TrainError::file(&dir, e))?;
                }
                std::fs::create_dir_all(&dir).map_err(|e| TrainError::file(&dir, e))?;
                std::fs::write(&path, stamp.to_string()).map_err(|e| TrainError::file(&path, e))?;
            }
            train_row(&args, &source)?;
            trained.push(row.name.clone());
        }
        rows.push(Row::parse(&format!("{}={}", row.name, dir.display()))?);
    }
    let mut comparison = compare(
        &rows,
        &spec.reference,
        spec.head.as_deref(),
        spec.class.as_deref(),
    )?;
    if !spec.by.is_empty() {
        comparison.breakdowns = spec.by.clone();
    }
    let table = plan.out.join("table.md");
    let write = |path: &Path, text: String| {
        std::fs::write(path, text).map_err(|e| TrainError::file(path, e))
    };
    write(&table, markdown(spec, plan, seeds, &comparison))?;
    write(&table.with_extension("csv"), comparison.csv())?;
    let png = table.with_extension("png");
    chart(spec, &comparison)
        .map_err(|e| TrainError::file(&png, e))?
        .save_png(&png)
        .map_err(|e| TrainError::file(&png, e))?;
    Ok(Outcome {
        comparison,
        trained,
        skipped,
        table,
    })
}

/// The spec's dataset, simulated once into OUT/data.
fn simulated(spec: &Spec, plan: &Plan, quiet: bool) -> Result<PathBuf, TrainError> {
    let d = &spec.data;
    let n = if plan.quick {
        d.quick_episodes
    } else {
        d.episodes
    };
    let dir = plan
        .out
        .join("data")
        .join(format!("{}-{n}-seed{}", d.sim, d.seed));
    if !dir.join("dataset.json").exists() {
        if dir.exists() {
            // An interrupted simulation: its episodes are incomplete.
            std::fs::remove_dir_all(&dir).map_err(|e| TrainError::file(&dir, e))?;
        }
        crate::simulate::simulate_dataset(&d.sim, n, d.seed, &dir, quiet)
            .map_err(|e| TrainError::Invalid(format!("simulating {}: {e}", d.sim)))?;
    }
    Ok(dir)
}

/// The comparison, then vitac's figures beside the paper's.
fn markdown(spec: &Spec, plan: &Plan, seeds: usize, c: &Comparison) -> String {
    let mut md = format!("# {}\n\n{} ({})\n\n", spec.title, spec.source, spec.name);
    let size = match plan.quick {
        true => format!(
            "--quick size ({} episodes): a check that it runs, not a result",
            spec.data.quick_episodes
        ),
        false => format!("{} episodes", spec.data.episodes),
    };
    let _ = writeln!(
        md,
        "{seeds} seeds a row, {size}; budget: quick {}, full {}.\n",
        spec.budget.quick, spec.budget.full
    );
    md.push_str(&c.markdown());
    md.push_str("\n## Beside the paper\n\n| row | vitac test accuracy, mean (sd) | paper |\n|---|---|---|\n");
    for (row, r) in spec.rows.iter().zip(&c.rows) {
        let _ = writeln!(
            md,
            "| {} | {:.1} % ({:.1}) | {} |",
            row.name,
            100.0 * r.accuracy.0,
            100.0 * r.accuracy.1,
            row.paper.as_deref().unwrap_or("-")
        );
    }
    if !spec.caveats.is_empty() {
        md.push_str("\nCaveats:\n");
        for cv in &spec.caveats {
            let _ = writeln!(md, "- {cv}");
        }
    }
    md
}

/// The leading number of a paper figure ("88.9 %" -> 0.889), if it has one.
fn paper_fraction(text: &str) -> Option<f64> {
    let num: String = text
        .trim()
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == '.')
        .collect();
    num.parse::<f64>().ok().map(|v| v / 100.0)
}

const BAR: Rgb = [31, 119, 180];
const INK: Rgb = [40, 40, 40];

/// Mean test accuracy per row with one standard deviation either side; the
/// paper's figure as a black tick.
fn chart(spec: &Spec, c: &Comparison) -> Result<Canvas, DrawError> {
    let n = c.rows.len().max(1);
    let label_w = c
        .rows
        .iter()
        .map(|r| text_width(&r.name, 12.0))
        .max()
        .unwrap_or(40)
        .max(40) as u32;
    let mut img = Canvas::new(720, 90 + 28 * n, [255, 255, 255]);
    {
        let root = img.area();
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!(
                    "{} (bars: mean test accuracy, whiskers: 1 sd; tick: paper)",
                    spec.name
                ),
                font(14.0, INK),
            )
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(label_w + 12)
            .build_cartesian_2d(0.0..1.0, (0..n as i32 - 1).into_segmented())?;
        let segment = |k: usize| (n - 1 - k) as i32;
        let name_of = |v: &SegmentValue<i32>| match v {
            SegmentValue::CenterOf(k) if (0..n as i32).contains(k) => c
                .rows
                .get(n - 1 - *k as usize)
                .map(|r| r.name.clone())
                .unwrap_or_default(),
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .x_desc("test accuracy")
            .x_labels(6)
            .x_label_formatter(&|v| format!("{:.0} %", 100.0 * v))
            .y_labels(n)
            .y_label_formatter(&name_of)
            .label_style(font(12.0, INK))
            .disable_y_mesh()
            .max_light_lines(1)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        chart.draw_series(c.rows.iter().enumerate().map(|(k, r)| {
            let mut bar = Rectangle::new(
                [
                    (0.0, SegmentValue::Exact(segment(k))),
                    (r.accuracy.0, SegmentValue::Exact(segment(k) + 1)),
                ],
                colour(BAR).mix(0.8).filled(),
            );
            bar.set_margin(5, 5, 0, 0);
            bar
        }))?;
        for (k, r) in c.rows.iter().enumerate() {
            let (m, sd) = r.accuracy;
            let y = SegmentValue::CenterOf(segment(k));
            chart.draw_series(LineSeries::new(
                [
                    ((m - sd).max(0.0), y.clone()),
                    ((m + sd).min(1.0), y.clone()),
                ],
                colour(INK).stroke_width(2),
            ))?;
            let label = format!("{:.1} % ({:.1})", 100.0 * m, 100.0 * sd);
            // Beside the whisker, or inside the bar's end in white where it would not fit.
            let (x, style) = match m + sd > 0.8 {
                true => (
                    (m - sd).max(0.0) - 0.01,
                    font(11.0, [255, 255, 255]).pos(Pos::new(HPos::Right, VPos::Center)),
                ),
                false => (
                    m + sd + 0.01,
                    font(11.0, INK).pos(Pos::new(HPos::Left, VPos::Center)),
                ),
            };
            chart.draw_series(std::iter::once(Text::new(label, (x, y.clone()), style)))?;
            if let Some(p) = spec
                .rows
                .get(k)
                .and_then(|s| s.paper.as_deref())
                .and_then(paper_fraction)
            {
                chart.draw_series(std::iter::once(Rectangle::new(
                    [
                        (p - 0.002, SegmentValue::Exact(segment(k))),
                        (p + 0.002, SegmentValue::Exact(segment(k) + 1)),
                    ],
                    colour(INK).filled(),
                )))?;
            }
        }
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stamp matches on flags, seeds, data and the resolved model; an
    /// older stamp without the model matches on the rest.
    #[test]
    fn a_row_stamp_matches_only_the_same_row_and_model() {
        let dir = tempfile::tempdir().unwrap();
        let stamp = |model: &str| serde_json::json!({ "flags": ["--epochs", "1"], "seeds": 2, "data": "d", "model": model });
        assert!(!stamped(dir.path(), &stamp("a")), "no stamp yet");
        std::fs::write(dir.path().join(ROW_STAMP), stamp("a").to_string()).unwrap();
        assert!(stamped(dir.path(), &stamp("a")));
        assert!(!stamped(dir.path(), &stamp("b")), "the preset changed");
        let mut other_seeds = stamp("a");
        other_seeds["seeds"] = 3.into();
        assert!(!stamped(dir.path(), &other_seeds));
        let old = r#"{"data":"d","flags":["--epochs","1"],"seeds":2}"#;
        std::fs::write(dir.path().join(ROW_STAMP), old).unwrap();
        assert!(
            stamped(dir.path(), &stamp("b")),
            "an old stamp is taken on its flags"
        );
    }

    #[test]
    fn every_shipped_spec_parses_and_names_a_row_as_reference() {
        for (name, text) in SPECS {
            let spec = Spec::parse(text, name).unwrap();
            assert_eq!(&spec.name, name, "a spec's name is its file's");
            assert!(spec.rows.iter().any(|r| r.name == spec.reference));
        }
    }

    #[test]
    fn bad_specs_get_one_line() {
        let base = r#"
name = "t"
title = "t"
source = "t"
reference = "a"
budget = { quick = "1 min", full = "1 h" }
data = { sim = "slip-taxel", episodes = 10, quick_episodes = 4 }
"#;
        let rows = |names: &[&str]| {
            names
                .iter()
                .map(|n| format!("[[rows]]\nname = \"{n}\"\nmodel = \"gvt\"\n"))
                .collect::<String>()
        };
        let err = |text: String| Spec::parse(&text, "t").unwrap_err().to_string();
        assert!(err(format!("{base}{}", rows(&["b"]))).contains("reference \"a\" is no row"));
        assert!(err(format!("{base}{}", rows(&["a", "a"]))).contains("twice"));
        assert!(err(format!("{base}{}", rows(&["a", "x/y"]))).contains("names a folder"));
        assert!(err(format!("{base}{}", rows(&["a", "data"]))).contains("taken"));
        assert!(err(format!("{base}colour = 1\n{}", rows(&["a"]))).contains("colour"));
        let staged = format!(
            "{base}{}flags = [\"--stage\", \"{{n}},1e-3\"]\n",
            rows(&["a"])
        );
        assert!(err(staged.clone()).contains("names no entry of vars"));
        let with_vars = staged.replace(
            "[[rows]]",
            "vars = { n = \"10\" }\nquick_vars = { n = \"1\" }\n[[rows]]",
        );
        let spec = Spec::parse(&with_vars, "t").unwrap();
        assert_eq!(spec.train_flags(&spec.rows[0], false)[3], "10,1e-3");
        assert_eq!(spec.train_flags(&spec.rows[0], true)[3], "1,1e-3");
        assert!(Spec::named("no-such-table")
            .unwrap_err()
            .to_string()
            .contains("gvt-table4"));
    }

    #[test]
    fn flags_come_in_order_and_the_seed_is_read_back() {
        let spec = Spec::named("gvt-table4").unwrap();
        let row = &spec.rows[1];
        let f = spec.train_flags(row, true);
        assert_eq!(f[..2], ["--model".to_string(), row.model.clone()]);
        // Quick flags come last and replace the shared ones of their name.
        assert!(f.ends_with(&spec.quick));
        assert_eq!(f.iter().filter(|t| *t == "--epochs").count(), 1);
        assert_eq!(base_seed(&["--seed".into(), "4".into()]), 4);
        let v = |s: &str| s.split(' ').map(String::from).collect::<Vec<_>>();
        assert_eq!(
            merge_flags(
                v("--epochs 6 --set a=1 --no-augment"),
                &v("--set b=2 --epochs 1")
            ),
            v("--set a=1 --no-augment --set b=2 --epochs 1")
        );
        assert_eq!(paper_fraction("88.9 %"), Some(0.889));
        assert_eq!(paper_fraction("-"), None);
    }
}
