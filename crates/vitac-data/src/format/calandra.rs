//! The grasp-outcome HDF5 files of Calandra et al. 2017 ("The Feeling of
//! Success: Does Touch Sensing Help Predict Grasp Outcomes?", CoRL), read
//! with the pure-Rust `hdf5-reader` (no libhdf5).
//!
//! Layout, as the dataset's own loader (deepdish) writes it: a file holds a
//! list of grasps, `/data/i0`, `/data/i1`, ..., each a group with the key
//! frames `gelsightA_before`, `gelsightA_during`, `gelsightA_after`, the
//! same for `gelsightB`, and `kinectA_rgb_before` / `_during` / `_after`
//! (`[H, W, 3]` or `[H, W]` u8), with `is_gripping` (the outcome; PyTables
//! stores a bool as an 8-bit bitfield) and `object_name` as attributes or
//! scalar datasets. Any group holding a
//! `gelsightA_during` dataset is a grasp, so files re-saved with h5py (a
//! group per grasp, or a grasp per file) import too.
//!
//! The files hold key frames and no clock. Each frame gets the time of the
//! moment it shows, one second apart: before = 1 s, the end of the phase
//! before_grasp [0, 1]; during = 2 s, the end of grasp [1, 2]; after = 3 s,
//! the end of lift [2, 3]. So the task layer's "before" and "during"
//! moments (ends of phases) land on them exactly. The dataset's notes say so.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use hdf5_reader::group::Group;
use hdf5_reader::{Attribute, ByteOrder, Datatype, Hdf5File};

use super::trials::ImportSummary;
use super::{DatasetInfo, DatasetWriter, Provenance, FORMAT_VERSION};
use crate::episode::*;
use crate::error::{DataError, Result};

/// The streams of a grasp: (stream name, kind, sensor, key prefix).
const STREAMS: [(&str, StreamKind, &str, &str); 3] = [
    (
        "gelsight_a",
        StreamKind::TactileImage,
        "gelsight",
        "gelsightA",
    ),
    (
        "gelsight_b",
        StreamKind::TactileImage,
        "gelsight",
        "gelsightB",
    ),
    ("camera", StreamKind::Rgb, "kinect-rgb", "kinectA_rgb"),
];

/// The key frames, in time order: (key suffix, time in s).
const MOMENTS: [(&str, f64); 3] = [("before", 1.0), ("during", 2.0), ("after", 3.0)];

/// The phases whose ends the key frames show (start, end in s).
const PHASES: [(Phase, f64, f64); 3] = [
    (Phase::BeforeGrasp, 0.0, 1.0),
    (Phase::Grasp, 1.0, 2.0),
    (Phase::Lift, 2.0, 3.0),
];

/// The dataset whose presence marks a group as one grasp.
const GRASP_KEY: &str = "gelsightA_during";

/// One grasp found in a file: where it is and what it holds.
struct GraspRef {
    file: PathBuf,
    /// The group's path inside the file ("" for the root).
    group: String,
    id: String,
    object: String,
    outcome: Outcome,
}

/// A stream of the import: its key frames present in every grasp.
#[derive(Debug, Clone, PartialEq)]
struct StreamPlan {
    name: &'static str,
    kind: StreamKind,
    sensor: &'static str,
    /// Dataset keys and times of the key frames, in time order.
    frames: Vec<(String, f64)>,
}

/// Imports the `.h5` / `.hdf5` file SRC, or every such file in the folder
/// SRC, into a new dataset at `out`; `progress(done, total)` after each grasp.
pub fn import(
    src: &Path,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<ImportSummary> {
    if out.join("dataset.json").exists() || out.join("episodes").exists() {
        return Err(DataError::Exists {
            path: out.to_path_buf(),
        });
    }
    // Check every grasp's labels and keys before writing any.
    let mut grasps = Vec::new();
    for file in h5_files(src)? {
        grasps.extend(find_grasps(&file)?);
    }
    let first = grasps.first().ok_or_else(|| {
        DataError::import(
            src,
            format!("holds no grasp (no group with a `{GRASP_KEY}` dataset)"),
        )
    })?;
    let streams = plan_streams(first)?;
    let mut files = OpenFile::default();
    for g in &grasps {
        check_keys(files.get(&g.file)?, g, &streams)?;
    }
    let mut ids = BTreeSet::new();
    for g in &grasps {
        if !ids.insert(g.id.as_str()) {
            return Err(DataError::import(
                &g.file,
                format!("two grasps map to the episode id {:?}", g.id),
            ));
        }
    }
    let classes: Vec<String> = grasps
        .iter()
        .map(|g| g.object.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    super::write_or_clean(out, || {
        write_all(src, out, &grasps, &streams, &classes, &mut progress)
    })
}

fn h5_files(src: &Path) -> Result<Vec<PathBuf>> {
    if src.is_file() {
        return Ok(vec![src.to_path_buf()]);
    }
    let mut files = Vec::new();
    for e in fs::read_dir(src).map_err(|e| DataError::io(src, e))? {
        let p = e.map_err(|e| DataError::io(src, e))?.path();
        let ext = p
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        if p.is_file() && matches!(ext.as_deref(), Some("h5" | "hdf5")) {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DataError::import(src, "holds no .h5 or .hdf5 file"));
    }
    Ok(files)
}

fn h5_err(path: &Path, e: hdf5_reader::error::Error) -> DataError {
    DataError::import(path, format!("HDF5: {e}"))
}

fn open(file: &Path) -> Result<Hdf5File> {
    Hdf5File::open(file).map_err(|e| h5_err(file, e))
}

/// The open file of the last grasp read: a file's grasps come one after
/// another, so each file is opened once per pass, not once per grasp.
#[derive(Default)]
struct OpenFile(Option<(PathBuf, Hdf5File)>);

impl OpenFile {
    fn get(&mut self, file: &Path) -> Result<&Hdf5File> {
        if self.0.as_ref().is_none_or(|(p, _)| p != file) {
            self.0 = Some((file.to_path_buf(), open(file)?));
        }
        match &self.0 {
            Some((_, h5)) => Ok(h5),
            None => unreachable!("set just above"),
        }
    }
}

/// The names of a group's (subgroups, datasets).
fn members(g: &Group, file: &Path) -> Result<(Vec<String>, Vec<String>)> {
    g.member_names().map_err(|e| h5_err(file, e))
}

/// The grasps of one file, in list order (`i2` before `i10`).
fn find_grasps(file: &Path) -> Result<Vec<GraspRef>> {
    let h5 = open(file)?;
    let root = h5.root_group().map_err(|e| h5_err(file, e))?;
    let mut groups = Vec::new();
    collect_grasp_groups(&root, "", 0, &mut groups, file)?;
    groups.sort_by_key(|g| list_order(g));
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut out = Vec::with_capacity(groups.len());
    for group in groups {
        let g = group_at(&h5, &group, file)?;
        let at = |what: &str| format!("grasp {:?}: {what}", display_group(&group));
        let object = text_value(&g, "object_name", file)?
            .ok_or_else(|| DataError::import(file, at("no object_name")))?;
        let gripping = number_value(&g, "is_gripping", file)?
            .ok_or_else(|| DataError::import(file, at("no is_gripping")))?;
        let outcome = if gripping == 1.0 {
            Outcome::Success
        } else if gripping == 0.0 {
            Outcome::Failure
        } else {
            return Err(DataError::import(
                file,
                at(&format!("is_gripping = {gripping}, expected 0 or 1")),
            ));
        };
        let id = episode_id(&format!("{stem}_{}", group.replace('/', "_")));
        out.push(GraspRef {
            file: file.to_path_buf(),
            group,
            id,
            object: object.trim().to_string(),
            outcome,
        });
    }
    Ok(out)
}

fn group_at(h5: &Hdf5File, group: &str, file: &Path) -> Result<Group> {
    match group.is_empty() {
        true => h5.root_group(),
        false => h5.group(group),
    }
    .map_err(|e| h5_err(file, e))
}

/// Groups holding [`GRASP_KEY`], down to three levels (deepdish: `/data/iK`).
fn collect_grasp_groups(
    g: &Group,
    path: &str,
    depth: usize,
    out: &mut Vec<String>,
    file: &Path,
) -> Result<()> {
    let (groups, datasets) = members(g, file)?;
    if datasets.iter().any(|d| d == GRASP_KEY) {
        out.push(path.to_string());
        return Ok(());
    }
    if depth == 3 {
        return Ok(());
    }
    for name in groups {
        let child = g.group(&name).map_err(|e| h5_err(file, e))?;
        let child_path = match path.is_empty() {
            true => name,
            false => format!("{path}/{name}"),
        };
        collect_grasp_groups(&child, &child_path, depth + 1, out, file)?;
    }
    Ok(())
}

/// Sort key putting deepdish's list items in list order: the path with
/// each `i<number>` component as its number.
fn list_order(path: &str) -> Vec<(u64, String)> {
    path.split('/')
        .map(
            |c| match c.strip_prefix('i').and_then(|n| n.parse::<u64>().ok()) {
                Some(n) => (n, String::new()),
                None => (u64::MAX, c.to_string()),
            },
        )
        .collect()
}

fn display_group(group: &str) -> String {
    format!("/{group}")
}

/// The episode id of a file stem and group: anything outside
/// `[A-Za-z0-9_.-]` becomes `_`.
fn episode_id(raw: &str) -> String {
    raw.chars()
        .map(
            |c| match c.is_ascii_alphanumeric() || c == '_' || c == '.' || c == '-' {
                true => c,
                false => '_',
            },
        )
        .collect()
}

/// The group's attribute `key`, if it has one.
fn attribute(g: &Group, key: &str, file: &Path) -> Result<Option<Attribute>> {
    let attrs = g.attributes().map_err(|e| h5_err(file, e))?;
    Ok(attrs.into_iter().find(|a| a.name == key))
}

/// A string label: the group's attribute, or a scalar string / byte dataset.
fn text_value(g: &Group, key: &str, file: &Path) -> Result<Option<String>> {
    let clean = |s: String| s.trim_end_matches('\0').to_string();
    if let Some(a) = attribute(g, key, file)? {
        return match a.read_string() {
            Ok(s) => Ok(Some(clean(s))),
            Err(_) => Ok(Some(clean(
                String::from_utf8_lossy(&a.raw_data).into_owned(),
            ))),
        };
    }
    if !members(g, file)?.1.iter().any(|d| d == key) {
        return Ok(None);
    }
    let ds = g.dataset(key).map_err(|e| h5_err(file, e))?;
    match ds.read_string() {
        Ok(s) => Ok(Some(clean(s))),
        // A byte array (numpy `S` stored as u8) is its text.
        Err(_) => {
            let bytes = ds.read_raw_bytes().map_err(|e| h5_err(file, e))?;
            Ok(Some(clean(String::from_utf8_lossy(&bytes).into_owned())))
        }
    }
}

/// A number label: the group's attribute, or a scalar numeric dataset.
fn number_value(g: &Group, key: &str, file: &Path) -> Result<Option<f64>> {
    if let Some(a) = attribute(g, key, file)? {
        return Ok(scalar_number(&a.datatype, &a.raw_data));
    }
    if !members(g, file)?.1.iter().any(|d| d == key) {
        return Ok(None);
    }
    let ds = g.dataset(key).map_err(|e| h5_err(file, e))?;
    let bytes = ds.read_raw_bytes().map_err(|e| h5_err(file, e))?;
    Ok(scalar_number(ds.dtype(), &bytes))
}

/// The first value of raw integer, bitfield (PyTables' bool), enum (h5py's
/// bool) or float bytes.
fn scalar_number(dtype: &Datatype, raw: &[u8]) -> Option<f64> {
    let int = |size: u8, order: &ByteOrder, signed: bool| -> Option<f64> {
        let mut b: Vec<u8> = raw.get(..size as usize)?.to_vec();
        if matches!(order, ByteOrder::BigEndian) {
            b.reverse();
        }
        let v = b.iter().rev().fold(0u64, |acc, &x| acc << 8 | x as u64);
        let bits = 8 * size as u32;
        Some(match signed && bits < 64 && v >> (bits - 1) == 1 {
            true => v as i64 as f64 - (1u64 << bits) as f64,
            false if signed => v as i64 as f64,
            false => v as f64,
        })
    };
    match dtype {
        Datatype::FixedPoint {
            size,
            signed,
            byte_order,
        } => int(*size, byte_order, *signed),
        Datatype::Bitfield { size, byte_order } => int(*size, byte_order, false),
        Datatype::Enum { base, .. } => scalar_number(base, raw),
        Datatype::FloatingPoint {
            size: 4,
            byte_order,
        } => {
            let mut b: [u8; 4] = raw.get(..4)?.try_into().ok()?;
            if matches!(byte_order, ByteOrder::BigEndian) {
                b.reverse();
            }
            Some(f32::from_le_bytes(b) as f64)
        }
        Datatype::FloatingPoint {
            size: 8,
            byte_order,
        } => {
            let mut b: [u8; 8] = raw.get(..8)?.try_into().ok()?;
            if matches!(byte_order, ByteOrder::BigEndian) {
                b.reverse();
            }
            Some(f64::from_le_bytes(b))
        }
        _ => None,
    }
}

/// The streams and key frames the first grasp holds.
fn plan_streams(first: &GraspRef) -> Result<Vec<StreamPlan>> {
    let h5 = open(&first.file)?;
    let names = members(&group_at(&h5, &first.group, &first.file)?, &first.file)?.1;
    let mut plans = Vec::new();
    for (name, kind, sensor, prefix) in STREAMS {
        let frames: Vec<(String, f64)> = MOMENTS
            .iter()
            .map(|(m, t)| (format!("{prefix}_{m}"), *t))
            .filter(|(key, _)| names.contains(key))
            .collect();
        if !frames.is_empty() {
            plans.push(StreamPlan {
                name,
                kind,
                sensor,
                frames,
            });
        }
    }
    Ok(plans)
}

/// Every key frame the first grasp has, present in `g` as an image.
fn check_keys(h5: &Hdf5File, g: &GraspRef, streams: &[StreamPlan]) -> Result<()> {
    let group = group_at(h5, &g.group, &g.file)?;
    let names = members(&group, &g.file)?.1;
    for s in streams {
        for (key, _) in &s.frames {
            if !names.contains(key) {
                return Err(DataError::import(
                    &g.file,
                    format!(
                        "grasp {:?} has no {key}, which the first grasp has",
                        display_group(&g.group)
                    ),
                ));
            }
            let ds = group.dataset(key).map_err(|e| h5_err(&g.file, e))?;
            if !matches!(ds.dtype(), Datatype::FixedPoint { size: 1, .. }) {
                return Err(DataError::import(
                    &g.file,
                    format!(
                        "{}/{key}: {:?} pixels, expected 8-bit ones",
                        display_group(&g.group),
                        ds.dtype()
                    ),
                ));
            }
            let shape = ds.shape().to_vec();
            image_size(&shape).ok_or_else(|| {
                DataError::import(
                    &g.file,
                    format!(
                        "{}/{key}: shape {shape:?}, expected [H, W], [H, W, 3] or [H, W, 4]",
                        display_group(&g.group)
                    ),
                )
            })?;
        }
    }
    Ok(())
}

/// (height, width, channels) of an image dataset's shape.
fn image_size(shape: &[u64]) -> Option<(usize, usize, usize)> {
    match *shape {
        [h, w] => Some((h as usize, w as usize, 1)),
        [h, w, c] if c == 1 || c == 3 || c == 4 => Some((h as usize, w as usize, c as usize)),
        _ => None,
    }
}

/// `[H, W, C]` u8 pixels (C = 1, 3 or 4) as RGB.
fn to_rgb(px: &[u8], c: usize) -> Vec<u8> {
    match c {
        3 => px.to_vec(),
        1 => px.iter().flat_map(|&v| [v, v, v]).collect(),
        _ => px
            .chunks_exact(c)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
    }
}

fn load_stream(group: &Group, g: &GraspRef, plan: &StreamPlan) -> Result<Stream> {
    let mut rgb = Vec::new();
    let mut size = None;
    for (key, _) in &plan.frames {
        let at = format!("{}/{key}", display_group(&g.group));
        let ds = group.dataset(key).map_err(|e| h5_err(&g.file, e))?;
        let shape = ds.shape().to_vec();
        let (h, w, c) = image_size(&shape).ok_or_else(|| {
            DataError::import(&g.file, format!("{at}: shape {shape:?} is no image"))
        })?;
        match size {
            None => size = Some((h, w)),
            Some(s) if s != (h, w) => {
                return Err(DataError::import(
                    &g.file,
                    format!(
                        "{at}: {w}x{h} where the stream's first frame is {}x{}",
                        s.1, s.0
                    ),
                ))
            }
            _ => {}
        }
        let mut px = vec![0u8; h * w * c];
        ds.read_into(&mut px).map_err(|e| h5_err(&g.file, e))?;
        rgb.extend(to_rgb(&px, c));
    }
    let (h, w) = size.unwrap_or((0, 0));
    Ok(Stream {
        info: StreamInfo {
            name: plan.name.to_string(),
            kind: plan.kind,
            sensor: plan.sensor.to_string(),
            // Key frames one phase apart: one sample a second of episode time.
            rate_hz: 1.0,
            sample_shape: vec![h, w, 3],
            units: None,
            calibration: None,
        },
        t: plan.frames.iter().map(|(_, t)| *t).collect(),
        data: StreamData::Frames(rgb),
    })
}

fn load_episode(
    h5: &Hdf5File,
    g: &GraspRef,
    streams: &[StreamPlan],
    classes: &[String],
) -> Result<Episode> {
    let group = group_at(h5, &g.group, &g.file)?;
    let streams = streams
        .iter()
        .map(|s| load_stream(&group, g, s))
        .collect::<Result<Vec<_>>>()?;
    Ok(Episode {
        id: g.id.clone(),
        object: ObjectInfo {
            name: g.object.clone(),
            class_id: classes.iter().position(|c| c == &g.object).unwrap_or(0) as u32,
            material: String::new(),
            hardness: None,
            shape: String::new(),
        },
        force: ForceParams {
            force_threshold_n: None,
            gripper_width_mm: None,
        },
        labels: Labels {
            outcome: Some(g.outcome),
            ..Labels::default()
        },
        phases: PHASES
            .iter()
            .map(|&(p, s, e)| PhaseMarker::new(p, s, e))
            .collect(),
        streams,
        hidden: Default::default(),
    })
}

fn write_all(
    src: &Path,
    out: &Path,
    grasps: &[GraspRef],
    streams: &[StreamPlan],
    classes: &[String],
    progress: &mut impl FnMut(usize, usize),
) -> Result<ImportSummary> {
    let writer = DatasetWriter::create(out)?;
    let mut files = OpenFile::default();
    let mut sensors = Vec::new();
    for (k, g) in grasps.iter().enumerate() {
        let ep = load_episode(files.get(&g.file)?, g, streams, classes)?;
        if k == 0 {
            sensors = ep.streams.iter().map(|s| s.info.clone()).collect();
        }
        writer.write_episode(&ep, classes.len())?;
        progress(k + 1, grasps.len());
    }
    let mut notes = std::collections::BTreeMap::new();
    notes.insert("source".into(), src.display().to_string());
    notes.insert("layout".into(), "calandra".into());
    notes.insert(
        "times".into(),
        "key frames without recorded times, placed at the ends of their phases: before = 1 s, during = 2 s, after = 3 s".into(),
    );
    let info = DatasetInfo {
        format_version: FORMAT_VERSION,
        name: src
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "calandra".into()),
        classes: classes.to_vec(),
        sensors: sensors.clone(),
        tasks: vec!["object_class".into(), "outcome".into()],
        episodes: grasps.iter().map(|g| g.id.clone()).collect(),
        provenance: Provenance {
            generator: format!("vitac import calandra ({})", env!("CARGO_PKG_VERSION")),
            preset: None,
            seed: None,
            notes,
        },
    };
    writer.finish(&info)?;
    Ok(ImportSummary {
        episodes: grasps.len(),
        classes: classes.to_vec(),
        streams: sensors,
    })
}
