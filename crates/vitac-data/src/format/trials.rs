//! The `trials` import layout: one folder per trial, one frame folder or
//! series file per stream, labels from a CSV file and / or marker files.
//!
//! ```text
//! SRC/                          levels = ["object", "trial"]
//!   vitac-layout.toml           the layout (or --layout-file elsewhere)
//!   labels.csv                  trial,outcome,slip_intervals,...
//!   mug/
//!     trial_01/
//!       camera/000000.png ...   a frame folder (PNG of any bit depth / colour type, or JPEG)
//!       camera.t.csv            one timestamp per frame (or frame numbers + rate_hz)
//!       gelsight_left/...
//!       force.csv               t,f0,f1,...  (a time column and channels) or force.npy
//!       SLIP                    a marker file: its presence sets labels
//! ```
//!
//! Timestamps come from the recording: a timestamp file (one time per line;
//! a first line that is not a number is a header), a CSV's time column, or,
//! where the user states a rate, the frame number in each file name (so a
//! dropped frame leaves a gap instead of shifting every later frame). A
//! stream timed by its rate has no clock of its own: its sample 0 is put at
//! the trial's earliest recorded time (the streams are taken to start
//! together). Times are then shifted so each trial starts at 0 (label times
//! in the same shift); `time_origin = "recorded"` keeps the recording's clock.
//!
//! Every trial is read and checked before anything is written; a failure
//! while writing removes the output folder, so nothing half-written remains.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{npy, DatasetInfo, DatasetWriter, Provenance, FORMAT_VERSION};
use crate::episode::*;
use crate::error::{DataError, Result};

/// The file `vitac import --layout trials` reads from SRC when no layout file is named.
pub const LAYOUT_FILE: &str = "vitac-layout.toml";

/// A `trials` layout (TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrialsLayout {
    /// Dataset name.
    pub name: String,
    /// What each folder level below SRC names, down to the trial folder.
    pub levels: Vec<Level>,
    pub streams: Vec<StreamSpec>,
    #[serde(default)]
    pub labels: LabelSpec,
    #[serde(default)]
    pub time_origin: TimeOrigin,
    /// What a trial is: a folder of files, or one MCAP file.
    #[serde(default)]
    pub recording: Recording,
    /// Free-form notes kept in the dataset's provenance (rig, operator, ...).
    #[serde(default)]
    pub notes: BTreeMap<String, String>,
}

/// What a folder level's names mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Level {
    /// The object grasped (held-out-object splits group by it).
    Object,
    /// The object's class.
    Class,
    /// A grouping without meaning here (a session, a date).
    Skip,
    /// The trial folder itself; the last level.
    Trial,
}

/// What one trial is on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Recording {
    /// A folder: frame folders and series files (`path` of each stream).
    #[default]
    Folder,
    /// An `.mcap` file (rosbag2): each stream a topic (`topic`), its
    /// messages decoded as [`super::ros`] says; the trial's name is the file stem.
    Mcap,
}

/// Where trial times start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeOrigin {
    /// Each trial's earliest sample is 0 s.
    #[default]
    FirstSample,
    /// Times as recorded.
    Recorded,
}

/// One stream of every trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamSpec {
    /// The stream's name in the dataset (`[a-z0-9_]+`).
    pub name: String,
    pub kind: StreamKind,
    /// Sensor model, e.g. `gelsight-mini`, `digit`, `xela-uskin`, `realsense-d435`.
    pub sensor: String,
    /// Path inside the trial folder: a folder of frames for image streams,
    /// a `.csv` or `.npy` file for arrays.
    #[serde(default)]
    pub path: String,
    /// The topic of an MCAP recording.
    #[serde(default)]
    pub topic: Option<String>,
    /// A timestamp file inside the trial folder, one time per sample.
    #[serde(default)]
    pub timestamps: Option<String>,
    /// For CSV series: the column holding each row's time.
    #[serde(default)]
    pub time_column: Option<String>,
    /// The sensor's rate, Hz. Without timestamps, sample k of a frame
    /// folder is at (frame number in its file name) / rate; of a series,
    /// k / rate. With them it is the rate recorded in the metadata (default:
    /// 1 / the median interval; needed where a trial holds one sample).
    #[serde(default)]
    pub rate_hz: Option<f64>,
    #[serde(default)]
    pub time_unit: TimeUnit,
    /// For CSV series: the value columns, in order (default: every column but the time).
    #[serde(default)]
    pub columns: Option<Vec<String>>,
    /// Shape of one array sample, e.g. `[16, 3]` for a 4 x 4 taxel pad (default: flat).
    #[serde(default)]
    pub sample_shape: Option<Vec<usize>>,
    #[serde(default)]
    pub units: Option<String>,
    #[serde(default)]
    pub calibration: Option<String>,
}

/// The unit of recorded times.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeUnit {
    #[default]
    S,
    Ms,
    Us,
    Ns,
}

impl TimeUnit {
    fn seconds(self) -> f64 {
        match self {
            TimeUnit::S => 1.0,
            TimeUnit::Ms => 1e-3,
            TimeUnit::Us => 1e-6,
            TimeUnit::Ns => 1e-9,
        }
    }
}

/// Where labels come from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelSpec {
    /// A CSV file in SRC with a `trial` column (the trial folder's path
    /// below SRC, `/`-separated, or its name where that is unique) and
    /// label columns (see [`LABEL_COLUMNS`]); every trial needs a row.
    #[serde(default)]
    pub file: Option<String>,
    /// Marker files: a file of this name inside a trial folder sets these
    /// label columns, e.g. `SLIP = { slip = "1" }`.
    #[serde(default)]
    pub markers: BTreeMap<String, BTreeMap<String, String>>,
}

/// The label columns understood, for the labels CSV and marker files.
pub const LABEL_COLUMNS: &str = "object, class, material, shape, hardness (soft|medium|hard), \
outcome (success|failure|1|0), grasp_state (slip|safe|over_force), slip (1|0: the whole trial), \
slip_intervals (START-END;... s, or none), force_n, width_mm, <modality>_quality (good|medium|poor), \
<phase>_start and <phase>_end (s)";

/// A trial folder found under SRC.
#[derive(Debug, Clone)]
struct TrialRef {
    /// Path below SRC, `/`-separated.
    rel: String,
    dir: PathBuf,
    /// Level name -> folder name.
    levels: BTreeMap<&'static str, String>,
}

/// What an import wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportSummary {
    pub episodes: usize,
    pub classes: Vec<String>,
    pub streams: Vec<StreamInfo>,
}

fn import_err(path: impl AsRef<Path>, what: impl Into<String>) -> DataError {
    DataError::import(path, what)
}

impl TrialsLayout {
    /// Reads a layout file ([`import`] checks it).
    pub fn read(path: &Path) -> Result<Self> {
        let text = fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let layout: TrialsLayout = toml::from_str(&text)
            .map_err(|e| import_err(path, format!("not a trials layout: {e}")))?;
        Ok(layout)
    }

    /// Levels end with the trial; streams named once, each with a path
    /// (folders) or a topic (MCAP) and a way to time it. `at` names the
    /// layout in errors.
    pub fn check(&self, at: &Path) -> Result<()> {
        if self.levels.last() != Some(&Level::Trial)
            || self.levels.iter().filter(|&&l| l == Level::Trial).count() != 1
        {
            return Err(import_err(at, "`levels` must end with \"trial\", once"));
        }
        for l in [Level::Object, Level::Class] {
            if self.levels.iter().filter(|&&x| x == l).count() > 1 {
                return Err(import_err(at, format!("`levels` names {l:?} twice")));
            }
        }
        if self.streams.is_empty() {
            return Err(import_err(at, "the layout names no stream"));
        }
        let mut names = BTreeSet::new();
        for s in &self.streams {
            if !names.insert(&s.name) {
                return Err(import_err(
                    at,
                    format!("stream {:?} is named twice", s.name),
                ));
            }
            match (self.recording, &s.topic, s.path.is_empty()) {
                (Recording::Folder, _, true) => {
                    return Err(import_err(
                        at,
                        format!("stream {:?} needs a `path`", s.name),
                    ))
                }
                (Recording::Mcap, None, _) => {
                    return Err(import_err(
                        at,
                        format!("stream {:?} needs a `topic`", s.name),
                    ))
                }
                _ => {}
            }
            let timed_by_container = self.recording == Recording::Mcap
                || super::video::Container::of(Path::new(&s.path)).is_some();
            if !timed_by_container
                && s.timestamps.is_none()
                && s.time_column.is_none()
                && s.rate_hz.is_none()
            {
                return Err(import_err(
                    at,
                    format!(
                        "stream {:?} has no times: give `timestamps`, `time_column` or `rate_hz`",
                        s.name
                    ),
                ));
            }
            if let Some(r) = s.rate_hz {
                if !(r.is_finite() && r > 0.0) {
                    return Err(import_err(at, format!("stream {:?}: rate_hz {r}", s.name)));
                }
            }
        }
        Ok(())
    }
}

/// Imports SRC (laid out as `layout` says) into a new dataset at `out`.
/// `progress(done, total)` is called after each written trial.
pub fn import(
    src: &Path,
    layout: &TrialsLayout,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<ImportSummary> {
    layout.check(src)?;
    if out.join("dataset.json").exists() || out.join("episodes").exists() {
        return Err(DataError::Exists {
            path: out.to_path_buf(),
        });
    }
    let trials = find_trials(src, &layout.levels, layout.recording)?;
    if trials.is_empty() {
        return Err(import_err(
            src,
            "holds no trial folder at the layout's depth",
        ));
    }
    let rows = read_label_rows(src, layout, &trials)?;
    // Check every trial before writing any: structure, counts, times, labels.
    let mut plans = Vec::with_capacity(trials.len());
    for t in &trials {
        plans.push(plan_trial(t, layout, &rows[&t.rel])?);
    }
    let classes: Vec<String> = plans
        .iter()
        .map(|p| p.class.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    super::write_or_clean(out, || {
        write_all(layout, src, out, &plans, &classes, &mut progress)
    })
}

fn write_all(
    layout: &TrialsLayout,
    src: &Path,
    out: &Path,
    plans: &[TrialPlan],
    classes: &[String],
    progress: &mut impl FnMut(usize, usize),
) -> Result<ImportSummary> {
    let writer = DatasetWriter::create(out)?;
    let mut sensors: Vec<StreamInfo> = Vec::new();
    let mut tasks = BTreeSet::new();
    for (k, plan) in plans.iter().enumerate() {
        let ep = plan.load(classes)?;
        if k == 0 {
            sensors = ep.streams.iter().map(|s| s.info.clone()).collect();
        }
        tasks.extend(tasks_of(&ep));
        writer.write_episode(&ep, classes.len())?;
        progress(k + 1, plans.len());
    }
    let mut notes = layout.notes.clone();
    notes.insert("source".into(), src.display().to_string());
    notes.insert("layout".into(), "trials".into());
    let info = DatasetInfo {
        format_version: FORMAT_VERSION,
        name: layout.name.clone(),
        classes: classes.to_vec(),
        sensors: sensors.clone(),
        tasks: tasks.into_iter().collect(),
        episodes: plans.iter().map(|p| p.id.clone()).collect(),
        provenance: Provenance {
            generator: format!("vitac import trials ({})", env!("CARGO_PKG_VERSION")),
            preset: None,
            seed: None,
            notes,
        },
    };
    writer.finish(&info)?;
    Ok(ImportSummary {
        episodes: plans.len(),
        classes: classes.to_vec(),
        streams: sensors,
    })
}

fn tasks_of(ep: &Episode) -> Vec<String> {
    let mut t = vec!["object_class".to_string()];
    let l = &ep.labels;
    let mut add = |on: bool, name: &str| {
        if on {
            t.push(name.to_string());
        }
    };
    add(l.outcome.is_some(), "outcome");
    add(l.grasp_state.is_some(), "grasp_state");
    add(l.slip.is_some(), "slip");
    add(ep.object.hardness.is_some(), "hardness");
    add(!l.quality.is_empty(), "quality");
    t
}

/// Sorted visible entries of `dir`: (name, path, is a folder).
fn entries(dir: &Path) -> Result<Vec<(String, PathBuf, bool)>> {
    let mut out = Vec::new();
    for e in fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let path = e.path();
        out.push((name, path.clone(), path.is_dir()));
    }
    out.sort();
    Ok(out)
}

fn find_trials(src: &Path, levels: &[Level], recording: Recording) -> Result<Vec<TrialRef>> {
    let mut found = vec![TrialRef {
        rel: String::new(),
        dir: src.to_path_buf(),
        levels: BTreeMap::new(),
    }];
    for level in levels {
        let mut next = Vec::new();
        for t in &found {
            for (name, path, is_dir) in entries(&t.dir)? {
                let is_trial_file = *level == Level::Trial && recording == Recording::Mcap;
                let name = match (is_trial_file, is_dir, name.strip_suffix(".mcap")) {
                    (false, true, _) => name,
                    (true, false, Some(stem)) => stem.to_string(),
                    _ => continue,
                };
                let mut child = TrialRef {
                    rel: match t.rel.is_empty() {
                        true => name.clone(),
                        false => format!("{}/{name}", t.rel),
                    },
                    dir: path,
                    levels: t.levels.clone(),
                };
                let key = match level {
                    Level::Object => Some("object"),
                    Level::Class => Some("class"),
                    Level::Skip | Level::Trial => None,
                };
                if let Some(k) = key {
                    child.levels.insert(k, name);
                }
                next.push(child);
            }
        }
        found = next;
    }
    Ok(found)
}

/// Label columns per trial (rel path): the CSV's row, then marker files.
fn read_label_rows(
    src: &Path,
    layout: &TrialsLayout,
    trials: &[TrialRef],
) -> Result<BTreeMap<String, BTreeMap<String, String>>> {
    let mut rows: BTreeMap<String, BTreeMap<String, String>> = trials
        .iter()
        .map(|t| (t.rel.clone(), BTreeMap::new()))
        .collect();
    if let Some(file) = &layout.labels.file {
        let path = src.join(file);
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_path(&path)
            .map_err(|e| import_err(&path, format!("cannot read the labels file: {e}")))?;
        let header: Vec<String> = reader
            .headers()
            .map_err(|e| import_err(&path, format!("no header row: {e}")))?
            .iter()
            .map(str::to_string)
            .collect();
        let trial_col = header
            .iter()
            .position(|h| h == "trial")
            .ok_or_else(|| import_err(&path, "has no `trial` column"))?;
        let by_name = unique_names(trials);
        let mut seen = BTreeSet::new();
        for (i, record) in reader.records().enumerate() {
            let record = record.map_err(|e| import_err(&path, format!("row {}: {e}", i + 2)))?;
            let key = record.get(trial_col).unwrap_or("").to_string();
            let rel = if rows.contains_key(&key) {
                key.clone()
            } else if let Some(rel) = by_name.get(&key) {
                rel.clone()
            } else {
                return Err(import_err(
                    &path,
                    format!(
                        "row {} names trial {key:?}, which is not a trial folder under {}",
                        i + 2,
                        src.display()
                    ),
                ));
            };
            if !seen.insert(rel.clone()) {
                return Err(import_err(&path, format!("trial {key:?} has two rows")));
            }
            let row = rows.get_mut(&rel).expect("a known trial");
            for (h, v) in header.iter().zip(record.iter()) {
                if h != "trial" && !v.is_empty() {
                    row.insert(h.clone(), v.to_string());
                }
            }
        }
        if let Some(missing) = trials.iter().find(|t| !seen.contains(&t.rel)) {
            return Err(import_err(
                &path,
                format!("has no row for trial {:?}", missing.rel),
            ));
        }
    }
    for t in trials {
        for (marker, labels) in &layout.labels.markers {
            if t.dir.join(marker).exists() {
                let row = rows.get_mut(&t.rel).expect("a known trial");
                row.extend(labels.iter().map(|(k, v)| (k.clone(), v.clone())));
            }
        }
    }
    Ok(rows)
}

/// Trial folder names that occur once, to their rel paths.
fn unique_names(trials: &[TrialRef]) -> BTreeMap<String, String> {
    let mut count: BTreeMap<String, (usize, String)> = BTreeMap::new();
    for t in trials {
        let name = t.rel.rsplit('/').next().unwrap_or(&t.rel).to_string();
        let e = count.entry(name).or_insert((0, t.rel.clone()));
        e.0 += 1;
    }
    count
        .into_iter()
        .filter(|(_, (n, _))| *n == 1)
        .map(|(name, (_, rel))| (name, rel))
        .collect()
}

/// A trial checked and ready to load: its streams' files and times, its labels.
struct TrialPlan {
    id: String,
    dir: PathBuf,
    object: String,
    class: String,
    streams: Vec<StreamPlan>,
    labels: BTreeMap<String, String>,
    /// Seconds subtracted from every recorded time.
    origin: f64,
    /// Where rate-timed streams start, on the episode clock (recorded - origin).
    rate_start: f64,
}

struct StreamPlan {
    spec: StreamSpec,
    /// Times as recorded, seconds; for a rate-timed stream, from its sample 0.
    t: Vec<f64>,
    /// Timed by `rate_hz` rather than by the recording.
    from_rate: bool,
    source: Source,
}

enum Source {
    /// Frame files in time order.
    Frames(Vec<PathBuf>),
    /// An AVI file and its frame count, decoded when written.
    Video(PathBuf, usize),
    /// A topic of an MCAP file (only its times read so far), decoded when written.
    Topic { file: PathBuf, topic: String },
    /// Values `[T, C]` already read (CSV or .npy), C per sample.
    Array(Vec<f32>, usize),
}

/// The episode id of a trial path: separators become `-`, anything else
/// outside `[A-Za-z0-9_.-]` becomes `_`.
fn episode_id(rel: &str) -> String {
    rel.chars()
        .map(|c| match c {
            '/' => '-',
            c if c.is_ascii_alphanumeric() || c == '_' || c == '.' || c == '-' => c,
            _ => '_',
        })
        .collect()
}

fn plan_trial(
    t: &TrialRef,
    layout: &TrialsLayout,
    labels: &BTreeMap<String, String>,
) -> Result<TrialPlan> {
    let mut streams = Vec::with_capacity(layout.streams.len());
    for spec in &layout.streams {
        streams.push(match layout.recording {
            Recording::Folder => plan_stream(&t.dir, spec)?,
            Recording::Mcap => plan_topic(&t.dir, spec)?,
        });
    }
    let first = |rated: bool| {
        streams
            .iter()
            .filter(|s| s.from_rate == rated)
            .filter_map(|s| s.t.first().copied())
            .fold(f64::INFINITY, f64::min)
    };
    let clock_start = Some(first(false)).filter(|t| t.is_finite()).unwrap_or(0.0);
    let origin = match layout.time_origin {
        TimeOrigin::Recorded => 0.0,
        TimeOrigin::FirstSample => clock_start.min(clock_start + first(true)),
    };
    let object = labels
        .get("object")
        .or(t.levels.get("object"))
        .or(labels.get("class"))
        .or(t.levels.get("class"))
        .cloned()
        .unwrap_or_else(|| "unknown".into());
    let class = labels
        .get("class")
        .or(t.levels.get("class"))
        .cloned()
        .unwrap_or_else(|| object.clone());
    let plan = TrialPlan {
        id: episode_id(&t.rel),
        dir: t.dir.clone(),
        object,
        class,
        streams,
        labels: labels.clone(),
        origin,
        rate_start: clock_start - origin,
    };
    // Labels are parsed now so a bad value stops the import before writing.
    plan.parsed_labels()?;
    check_id(&plan.id)?;
    Ok(plan)
}

fn plan_stream(dir: &Path, spec: &StreamSpec) -> Result<StreamPlan> {
    let path = dir.join(&spec.path);
    if !path.exists() {
        return Err(import_err(
            &path,
            format!("stream {:?} is missing from this trial", spec.name),
        ));
    }
    let is_video = super::video::Container::of(&path).is_some();
    let (source, from_data) = match (spec.kind.is_image(), is_video && path.is_file()) {
        (true, true) => {
            let times = super::video::frame_times(&path)?;
            (Source::Video(path.clone(), times.len()), Some(times))
        }
        (true, false) if path.is_dir() => frame_folder(&path, spec)?,
        (true, false) => return Err(import_err(&path, video_or_not(&path))),
        (false, _) => read_series(&path, spec)?,
    };
    stream_times(dir, spec, &path, source, from_data)
}

/// The frames of a folder in frame-number order, and their times where
/// they come from the numbers and a stated rate.
fn frame_folder(path: &Path, spec: &StreamSpec) -> Result<(Source, Option<Vec<f64>>)> {
    let frames: Vec<(String, PathBuf)> = entries(path)?
        .into_iter()
        .filter(|(n, _, d)| !d && is_frame_file(n))
        .map(|(n, p, _)| (n, p))
        .collect();
    if frames.is_empty() {
        return Err(import_err(path, "holds no frame (.png, .jpg or .jpeg)"));
    }
    let numbers: Option<Vec<u64>> = frames.iter().map(|(n, _)| frame_number(n)).collect();
    let mut order: Vec<usize> = (0..frames.len()).collect();
    if let Some(nums) = &numbers {
        order.sort_by_key(|&i| nums[i]);
    }
    let times = match (&spec.timestamps, spec.rate_hz, &numbers) {
        (None, Some(rate), Some(nums)) => {
            Some(order.iter().map(|&i| nums[i] as f64 / rate).collect())
        }
        (None, Some(_), None) => {
            return Err(import_err(path, "rate_hz needs a frame number in every file name (frame_000123.png); give a timestamp file instead"));
        }
        _ => None,
    };
    let files = order.into_iter().map(|i| frames[i].1.clone()).collect();
    Ok((Source::Frames(files), times))
}

/// The stream's times: a timestamp file first, else the data's own (a CSV
/// time column, frame numbers, a video's clock), else k / rate.
fn stream_times(
    dir: &Path,
    spec: &StreamSpec,
    path: &Path,
    source: Source,
    from_data: Option<Vec<f64>>,
) -> Result<StreamPlan> {
    let n = match &source {
        Source::Frames(f) => f.len(),
        Source::Array(v, c) => v.len() / (*c).max(1),
        Source::Video(_, n) => *n,
        Source::Topic { .. } => 0,
    };
    // A clock of the stream's own (frame numbers, a video's, k / rate)
    // starts with the stream; a CSV time column or a timestamp file is the
    // recording's.
    let own_clock =
        matches!(source, Source::Video(..)) || spec.kind.is_image() || from_data.is_none();
    let from_rate = spec.timestamps.is_none() && own_clock;
    let t: Vec<f64> = match (from_data, &spec.timestamps) {
        (_, Some(file)) => {
            let tp = dir.join(file);
            let t = read_timestamps(&tp)?;
            if t.len() != n {
                return Err(import_err(
                    &tp,
                    format!(
                        "{} timestamps for {n} samples of stream {:?}",
                        t.len(),
                        spec.name
                    ),
                ));
            }
            let unit = spec.time_unit.seconds();
            t.into_iter().map(|x| x * unit).collect()
        }
        (Some(t), None) => t,
        (None, None) => match spec.rate_hz {
            Some(rate) => (0..n).map(|k| k as f64 / rate).collect(),
            None => {
                return Err(import_err(
                    path,
                    format!("stream {:?} has no times", spec.name),
                ))
            }
        },
    };
    check_times(&t, path, "timestamps")?;
    if spec.rate_hz.is_none() && t.len() < 2 {
        return Err(import_err(
            path,
            format!("stream {:?} holds {} sample(s), too few to tell its rate: give the sensor's rate_hz in the layout", spec.name, t.len()),
        ));
    }
    Ok(StreamPlan {
        spec: spec.clone(),
        t,
        from_rate,
        source,
    })
}

/// A stream of an MCAP trial: its message times now, its samples when written.
fn plan_topic(file: &Path, spec: &StreamSpec) -> Result<StreamPlan> {
    let topic = spec.topic.clone().unwrap_or_default();
    let t = super::ros::read_topic_times(file, &topic)?;
    check_times(&t, file, &format!("{topic} stamps"))?;
    if spec.rate_hz.is_none() && t.len() < 2 {
        return Err(import_err(
            file,
            format!("topic {topic} holds one message, too few to tell its rate: give the sensor's rate_hz"),
        ));
    }
    Ok(StreamPlan {
        spec: spec.clone(),
        t,
        from_rate: false,
        source: Source::Topic {
            file: file.to_path_buf(),
            topic,
        },
    })
}

fn video_or_not(path: &Path) -> String {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    match ext.as_deref() {
        Some("mkv" | "webm" | "mjpeg" | "h264" | "264") => "a video container vitac does not read: it reads AVI (uncompressed or MJPEG), MP4 / MOV with H.264 (the `video` feature) and frame folders; convert with `ffmpeg -i in -c:v mjpeg -q:v 2 out.avi`, or to frames (`ffmpeg -i in -vsync 0 frames/%06d.png`, with the presentation times as the stream's timestamp file)".into(),
        _ => "an image stream must be a folder of PNG or JPEG frames".into(),
    }
}

fn is_frame_file(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    [".png", ".jpg", ".jpeg"].iter().any(|e| lower.ends_with(e))
}

/// The last run of digits in a file stem: `frame_000123.png` -> 123.
fn frame_number(name: &str) -> Option<u64> {
    let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
    let digits: String = stem
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit())
        .collect();
    digits.chars().rev().collect::<String>().parse().ok()
}

/// One time per line; a first line that is not a number is a header; the
/// first comma-separated field of each line is the time.
fn read_timestamps(path: &Path) -> Result<Vec<f64>> {
    let text = fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let field = line.split(',').next().unwrap_or("").trim();
        if field.is_empty() || field.starts_with('#') {
            continue;
        }
        match field.parse::<f64>() {
            Ok(v) => out.push(v),
            Err(_) if out.is_empty() && i == 0 => continue,
            Err(_) => {
                return Err(import_err(
                    path,
                    format!("line {}: {field:?} is not a time", i + 1),
                ))
            }
        }
    }
    Ok(out)
}

/// A series file: `.npy` `[T, ...]` or a CSV with a header row.
/// Returns the values and, for a CSV with a time column, the times (s).
fn read_series(path: &Path, spec: &StreamSpec) -> Result<(Source, Option<Vec<f64>>)> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    match ext.as_deref() {
        Some("npy") => {
            let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
            let (shape, values) = npy::decode_f32(&bytes, path)?;
            if shape.is_empty() {
                return Err(import_err(path, "a 0-d array: expected [T, ...]"));
            }
            let c = shape[1..].iter().product::<usize>();
            Ok((Source::Array(values, c), None))
        }
        Some("csv") => read_csv_series(path, spec),
        _ => Err(import_err(
            path,
            "an array stream must be a .csv or .npy file",
        )),
    }
}

fn read_csv_series(path: &Path, spec: &StreamSpec) -> Result<(Source, Option<Vec<f64>>)> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| import_err(path, format!("cannot read: {e}")))?;
    let header: Vec<String> = reader
        .headers()
        .map_err(|e| import_err(path, format!("no header row: {e}")))?
        .iter()
        .map(str::to_string)
        .collect();
    let col = |name: &str| {
        header.iter().position(|h| h == name).ok_or_else(|| {
            import_err(
                path,
                format!("has no column {name:?} (columns: {})", header.join(", ")),
            )
        })
    };
    let time = spec.time_column.as_deref().map(col).transpose()?;
    let values: Vec<usize> = match &spec.columns {
        Some(names) => names.iter().map(|n| col(n)).collect::<Result<_>>()?,
        None => (0..header.len()).filter(|&i| Some(i) != time).collect(),
    };
    if values.is_empty() {
        return Err(import_err(path, "has no value column"));
    }
    let unit = spec.time_unit.seconds();
    let (mut t, mut v) = (Vec::new(), Vec::new());
    for (r, record) in reader.records().enumerate() {
        let record = record.map_err(|e| import_err(path, format!("row {}: {e}", r + 2)))?;
        let num = |i: usize| -> Result<f64> {
            let s = record.get(i).unwrap_or("");
            s.parse::<f64>().map_err(|_| {
                import_err(
                    path,
                    format!(
                        "row {}, column {:?}: {s:?} is not a number",
                        r + 2,
                        header[i]
                    ),
                )
            })
        };
        if let Some(i) = time {
            t.push(num(i)? * unit);
        }
        for &i in &values {
            v.push(num(i)? as f32);
        }
    }
    Ok((Source::Array(v, values.len()), time.map(|_| t)))
}

impl TrialPlan {
    fn parsed_labels(&self) -> Result<TrialLabels> {
        let at = self.dir.as_path();
        let mut parts = LabelParts::default();
        for (key, value) in &self.labels {
            parts.set(key, value, self.origin, at)?;
        }
        let end = self
            .streams
            .iter()
            .filter_map(|s| {
                let last = s.t.last()?;
                Some(match s.from_rate {
                    true => last + self.rate_start,
                    false => last - self.origin,
                })
            })
            .fold(0.0f64, f64::max);
        parts.finish(end, self.origin, at)
    }

    /// Reads every sample and builds the episode.
    fn load(&self, classes: &[String]) -> Result<Episode> {
        let TrialLabels {
            labels,
            force,
            hardness,
            phases,
        } = self.parsed_labels()?;
        let mut streams = Vec::with_capacity(self.streams.len());
        for s in &self.streams {
            let shift = match s.from_rate {
                true => self.rate_start,
                false => -self.origin,
            };
            streams.push(s.load(shift)?);
        }
        let class_id = classes.iter().position(|c| c == &self.class).unwrap_or(0) as u32;
        Ok(Episode {
            id: self.id.clone(),
            object: ObjectInfo {
                name: self.object.clone(),
                class_id,
                material: self.labels.get("material").cloned().unwrap_or_default(),
                hardness,
                shape: self.labels.get("shape").cloned().unwrap_or_default(),
            },
            force,
            labels,
            phases,
            streams,
            hidden: BTreeMap::new(),
        })
    }
}

/// A trial's labels, parsed.
struct TrialLabels {
    labels: Labels,
    force: ForceParams,
    hardness: Option<Hardness>,
    phases: Vec<PhaseMarker>,
}

/// Label columns as they are read, before the slip track and phases are built.
#[derive(Default)]
struct LabelParts {
    labels: Labels,
    force_n: Option<f64>,
    width_mm: Option<f64>,
    hardness: Option<Hardness>,
    /// Phase -> (start, end), episode clock.
    phases: BTreeMap<Phase, (Option<f64>, Option<f64>)>,
    slip_intervals: Option<Vec<(f64, f64)>>,
    slip_whole: Option<bool>,
}

impl LabelParts {
    /// Reads one label column; times are shifted by `origin`.
    fn set(&mut self, key: &str, value: &str, origin: f64, at: &Path) -> Result<()> {
        let bad = |expected: &str| {
            import_err(at, format!("label {key} = {value:?}: expected {expected}"))
        };
        let num = || value.parse::<f64>().map_err(|_| bad("a number"));
        let flag = || match value {
            "1" | "true" => Ok(true),
            "0" | "false" => Ok(false),
            _ => Err(bad("1 or 0")),
        };
        match key {
            "object" | "class" | "material" | "shape" => {}
            "hardness" => {
                self.hardness = Some(enum_value(value).ok_or_else(|| bad("soft, medium or hard"))?)
            }
            "outcome" => {
                self.labels.outcome = Some(match flag() {
                    Ok(true) => Outcome::Success,
                    Ok(false) => Outcome::Failure,
                    Err(_) => enum_value(value).ok_or_else(|| bad("success, failure, 1 or 0"))?,
                })
            }
            "grasp_state" => {
                self.labels.grasp_state =
                    Some(enum_value(value).ok_or_else(|| bad("slip, safe or over_force"))?)
            }
            "slip" => self.slip_whole = Some(flag()?),
            "slip_intervals" => {
                self.slip_intervals = Some(
                    parse_intervals(value)
                        .ok_or_else(|| bad("START-END;START-END in seconds, or none"))?,
                )
            }
            "force_n" => self.force_n = Some(num()?),
            "width_mm" => self.width_mm = Some(num()?),
            k if k.ends_with("_quality") => {
                let q: Quality = enum_value(value).ok_or_else(|| bad("good, medium or poor"))?;
                let modality = k.trim_end_matches("_quality").to_string();
                self.labels.quality.insert(modality, q);
            }
            k => {
                let (phase, start) = k
                    .strip_suffix("_start")
                    .map(|p| (p, true))
                    .or_else(|| k.strip_suffix("_end").map(|p| (p, false)))
                    .and_then(|(p, start)| enum_value::<Phase>(p).map(|p| (p, start)))
                    .ok_or_else(|| {
                        import_err(
                            at,
                            format!("unknown label column {k:?}; the columns: {LABEL_COLUMNS}"),
                        )
                    })?;
                let e = self.phases.entry(phase).or_default();
                let v = Some(num()? - origin);
                if start {
                    e.0 = v
                } else {
                    e.1 = v
                }
            }
        }
        Ok(())
    }

    /// The labels; a phase without an end lasts to `end`.
    fn finish(mut self, end: f64, origin: f64, at: &Path) -> Result<TrialLabels> {
        self.labels.slip = match (self.slip_intervals, self.slip_whole) {
            (Some(iv), _) => Some(slip_track(&iv, origin)),
            (None, Some(whole)) => Some(SlipTrack {
                t: vec![0.0],
                slip: vec![whole as u8],
            }),
            (None, None) => None,
        };
        let mut phases = Vec::new();
        for (phase, (start, stop)) in self.phases {
            match (start, stop) {
                (Some(s), e) => phases.push(PhaseMarker::new(phase, s, e.unwrap_or(end))),
                (None, _) => {
                    return Err(import_err(
                        at,
                        format!("phase {} has an end but no start", phase.name()),
                    ))
                }
            }
        }
        phases.sort_by(|a, b| a.start.total_cmp(&b.start));
        Ok(TrialLabels {
            labels: self.labels,
            force: ForceParams {
                force_threshold_n: self.force_n,
                gripper_width_mm: self.width_mm,
            },
            hardness: self.hardness,
            phases,
        })
    }
}

impl StreamPlan {
    /// The stream, `shift` added to its times.
    fn load(&self, shift: f64) -> Result<Stream> {
        let spec = &self.spec;
        let (data, sample_shape) = match &self.source {
            Source::Frames(files) => {
                let mut px = Vec::new();
                let mut size = None;
                for f in files {
                    let bytes = fs::read(f).map_err(|e| DataError::io(f, e))?;
                    let (w, h, rgb) = super::jpeg_io::decode_frame(&bytes, f)?;
                    match size {
                        None => size = Some((w, h)),
                        Some(s) if s != (w, h) => {
                            return Err(DataError::invalid(
                                f,
                                "size",
                                format!("{}x{} as the stream's first frame", s.0, s.1),
                                format!("{w}x{h}"),
                            ));
                        }
                        _ => {}
                    }
                    px.extend_from_slice(&rgb);
                }
                let (w, h) = size.unwrap_or((0, 0));
                (StreamData::Frames(px), vec![h, w, 3])
            }
            Source::Topic { file, topic } => topic_data(file, topic, spec)?,
            Source::Video(file, _) => {
                let video = super::video::frames(file)?;
                (
                    StreamData::Frames(video.rgb),
                    vec![video.height, video.width, 3],
                )
            }
            Source::Array(values, c) => {
                let shape = spec.sample_shape.clone().unwrap_or_else(|| vec![*c]);
                if shape.iter().product::<usize>() != *c {
                    return Err(import_err(
                        &spec.path,
                        format!(
                            "stream {:?}: sample_shape {shape:?} does not hold {c} values a sample",
                            spec.name
                        ),
                    ));
                }
                (StreamData::Array(values.clone()), shape)
            }
        };
        let rate_hz = spec.rate_hz.unwrap_or_else(|| median_rate(&self.t));
        Ok(Stream {
            info: StreamInfo {
                name: spec.name.clone(),
                kind: spec.kind,
                sensor: spec.sensor.clone(),
                rate_hz,
                sample_shape,
                units: spec.units.clone(),
                calibration: spec.calibration.clone(),
            },
            t: self.t.iter().map(|t| t + shift).collect(),
            data,
        })
    }
}

/// The samples of an MCAP topic as stream data and sample shape: frames of
/// one size, or arrays of one length.
fn topic_data(file: &Path, topic: &str, spec: &StreamSpec) -> Result<(StreamData, Vec<usize>)> {
    use super::ros::Sample;
    let messages = super::ros::read_topic(file, topic)?;
    let mismatch = |k: usize, what: String| {
        import_err(
            file,
            format!("topic {topic}, message {k}: {what}, unlike the first"),
        )
    };
    match (&messages[0].1, spec.kind.is_image()) {
        (Sample::Frame { width, height, .. }, true) => {
            let (w, h) = (*width, *height);
            let mut px = Vec::with_capacity(messages.len() * w * h * 3);
            for (k, (_, m)) in messages.iter().enumerate() {
                match m {
                    Sample::Frame { width, height, rgb } if (*width, *height) == (w, h) => {
                        px.extend_from_slice(rgb)
                    }
                    _ => return Err(mismatch(k, "another size or type".into())),
                }
            }
            Ok((StreamData::Frames(px), vec![h, w, 3]))
        }
        (Sample::Values(first), false) => {
            let c = first.len();
            let shape = spec.sample_shape.clone().unwrap_or_else(|| vec![c]);
            if shape.iter().product::<usize>() != c {
                return Err(import_err(
                    file,
                    format!(
                        "topic {topic}: sample_shape {shape:?} does not hold {c} values a message"
                    ),
                ));
            }
            let mut v = Vec::with_capacity(messages.len() * c);
            for (k, (_, m)) in messages.iter().enumerate() {
                match m {
                    Sample::Values(x) if x.len() == c => v.extend_from_slice(x),
                    _ => return Err(mismatch(k, format!("not {c} values"))),
                }
            }
            Ok((StreamData::Array(v), shape))
        }
        (_, image) => Err(import_err(
            file,
            format!(
                "topic {topic} carries {} for a stream of kind {}",
                if image { "arrays" } else { "images" },
                spec.kind.name()
            ),
        )),
    }
}

/// 1 / the (lower) median sample interval, to 6 decimals (0 for fewer than
/// two samples): dropped samples lengthen intervals, never shorten them.
fn median_rate(t: &[f64]) -> f64 {
    let mut dt: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    if dt.is_empty() {
        return 0.0;
    }
    dt.sort_by(f64::total_cmp);
    (1e6 / dt[(dt.len() - 1) / 2]).round() / 1e6
}

fn enum_value<T: serde::de::DeserializeOwned>(v: &str) -> Option<T> {
    serde_json::from_value(serde_json::Value::String(v.trim().to_ascii_lowercase())).ok()
}

/// `START-END;...` in seconds; `none` for a trial without slip (an empty
/// cell is a label not recorded).
fn parse_intervals(v: &str) -> Option<Vec<(f64, f64)>> {
    if v.eq_ignore_ascii_case("none") {
        return Some(Vec::new());
    }
    v.split(';')
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            let (a, b) = s.split_once('-')?;
            let (a, b) = (a.trim().parse::<f64>().ok()?, b.trim().parse::<f64>().ok()?);
            (a < b).then_some((a, b))
        })
        .collect()
}

/// Slip flags from intervals on the recording clock: 1 from each start,
/// 0 from each end (and before the first start).
fn slip_track(intervals: &[(f64, f64)], origin: f64) -> SlipTrack {
    let mut iv = intervals.to_vec();
    iv.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut t = vec![f64::min(0.0, iv.first().map_or(0.0, |i| i.0 - origin))];
    let mut slip = vec![0u8];
    for (a, b) in iv {
        let (a, b) = (a - origin, b - origin);
        if a > *t.last().unwrap_or(&f64::NEG_INFINITY) {
            t.push(a);
            slip.push(1);
        } else if let Some(last) = slip.last_mut() {
            *last = 1;
        }
        if b > *t.last().unwrap_or(&f64::NEG_INFINITY) {
            t.push(b);
            slip.push(0);
        }
    }
    SlipTrack { t, slip }
}
