//! The vitac dataset layout on disk, its writer and its validating reader.
//!
//! ```text
//! dataset/
//!   dataset.json                 format version, name, classes, sensors, tasks, episode ids, provenance
//!   episodes/<id>/meta.json      object, labels, force parameters, phases, streams
//!   episodes/<id>/<stream>/      PNG frames 000000.png ... (image streams)
//!   episodes/<id>/<stream>.npy   float32 [T, ...] (array streams)
//!   episodes/<id>/<stream>.t.csv one timestamp (seconds) per line
//! ```
//!
//! The writer writes each episode under a temporary name and renames it into
//! place, and writes `dataset.json` last, so a crash never leaves a half
//! episode that looks complete. The reader validates on open (version, ids,
//! every episode's `meta.json` present) and on load (every field, file, shape
//! and timestamp). Importers for other layouts live beside this file.

pub mod avi;
pub mod calandra;
pub mod jpeg_io;
#[cfg(feature = "video")]
mod mp4_video;
pub mod npy;
pub mod png_io;
pub mod ros;
pub mod trials;
pub mod video;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::*;
use crate::error::{DataError, Result};

/// Runs an importer's `write` into `out` (which holds no dataset yet) and,
/// if it fails, removes what it wrote: the whole folder where the import
/// created it, else the episodes and the dataset file, so no half-written
/// dataset is left either way.
pub(crate) fn write_or_clean<T>(out: &Path, write: impl FnOnce() -> Result<T>) -> Result<T> {
    let created = !out.exists();
    let result = write();
    if result.is_err() {
        if created {
            let _ = fs::remove_dir_all(out);
        } else {
            let _ = fs::remove_dir_all(out.join("episodes"));
            let _ = fs::remove_file(out.join("dataset.json"));
        }
    }
    result
}

/// The on-disk format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Where a dataset came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// `vitac-sim 0.1.0`, or the recording rig's name.
    pub generator: String,
    /// Simulator preset, if simulated.
    pub preset: Option<String>,
    pub seed: Option<u64>,
    /// Free-form notes (rig, date, operator, ...).
    pub notes: BTreeMap<String, String>,
}

/// Contents of `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub format_version: u32,
    pub name: String,
    /// Object class names; `object.class_id` indexes this list.
    pub classes: Vec<String>,
    /// The streams every episode carries.
    pub sensors: Vec<StreamInfo>,
    /// Tasks the labels serve, e.g. `grasp_state`, `slip`, `outcome`, `object_class`, `hardness`.
    pub tasks: Vec<String>,
    pub episodes: Vec<String>,
    pub provenance: Provenance,
}

/// How one stream of `meta.json` is stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StreamEntry {
    #[serde(flatten)]
    info: StreamInfo,
    /// Number of samples.
    count: usize,
    /// `png` (a folder of frames) or `npy`.
    storage: String,
}

/// Contents of `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct EpisodeMeta {
    format_version: u32,
    id: String,
    object: ObjectInfo,
    force: ForceParams,
    labels: Labels,
    phases: Vec<PhaseMarker>,
    streams: Vec<StreamEntry>,
    hidden: BTreeMap<String, f64>,
}

/// An episode's metadata without its samples: cheap to read for summaries and splits.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeHeader {
    pub id: String,
    pub object: ObjectInfo,
    pub force: ForceParams,
    pub labels: Labels,
    pub phases: Vec<PhaseMarker>,
    /// Stream metadata with sample counts.
    pub streams: Vec<(StreamInfo, usize)>,
    pub hidden: BTreeMap<String, f64>,
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    fs::read(path).map_err(|e| DataError::io(path, e))
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    fs::write(&tmp, bytes).map_err(|e| DataError::io(&tmp, e))?;
    fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

fn to_json<T: Serialize>(value: &T) -> Vec<u8> {
    // Struct fields serialise in declaration order and maps are BTreeMaps, so
    // the bytes are a function of the value alone.
    let mut v = serde_json::to_vec_pretty(value).expect("our types serialise to JSON");
    v.push(b'\n');
    v
}

/// Writes a dataset folder. Episodes may be written from several threads.
pub struct DatasetWriter {
    root: PathBuf,
}

impl DatasetWriter {
    /// Creates `root` (it may exist but must not already hold a dataset).
    pub fn create(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let manifest = root.join("dataset.json");
        if manifest.exists() {
            return Err(DataError::Exists { path: manifest });
        }
        let episodes = root.join("episodes");
        fs::create_dir_all(&episodes).map_err(|e| DataError::io(&episodes, e))?;
        Ok(Self { root })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Validates and writes one episode, atomically (temporary folder, then rename).
    pub fn write_episode(&self, ep: &Episode, n_classes: usize) -> Result<()> {
        let final_dir = self.root.join("episodes").join(&ep.id);
        ep.validate(n_classes, &final_dir)?;
        if final_dir.exists() {
            return Err(DataError::Exists { path: final_dir });
        }
        let tmp = self.root.join("episodes").join(format!(".tmp-{}", ep.id));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        }
        fs::create_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        let result = write_episode_files(ep, &tmp)
            .and_then(|_| fs::rename(&tmp, &final_dir).map_err(|e| DataError::io(&final_dir, e)));
        if result.is_err() {
            let _ = fs::remove_dir_all(&tmp);
        }
        result
    }

    /// Writes `dataset.json` last; the dataset is complete only after this.
    pub fn finish(self, info: &DatasetInfo) -> Result<Dataset> {
        for id in &info.episodes {
            check_id(id)?;
        }
        write_atomic(&self.root.join("dataset.json"), &to_json(info))?;
        Dataset::open(&self.root)
    }
}

fn write_episode_files(ep: &Episode, dir: &Path) -> Result<()> {
    let mut entries = Vec::new();
    for s in &ep.streams {
        let name = &s.info.name;
        let mut csv = String::with_capacity(s.t.len() * 12);
        for t in &s.t {
            csv.push_str(&format!("{t}\n"));
        }
        let csv_path = dir.join(format!("{name}.t.csv"));
        fs::write(&csv_path, csv).map_err(|e| DataError::io(&csv_path, e))?;
        let storage = match &s.data {
            StreamData::Frames(_) => {
                let sd = dir.join(name);
                fs::create_dir_all(&sd).map_err(|e| DataError::io(&sd, e))?;
                let (h, w) = (s.info.sample_shape[0], s.info.sample_shape[1]);
                for i in 0..s.len() {
                    let frame = s.frame(i).expect("validated frame count");
                    let p = sd.join(format!("{i:06}.png"));
                    fs::write(&p, png_io::encode_rgb(w, h, frame))
                        .map_err(|e| DataError::io(&p, e))?;
                }
                "png"
            }
            StreamData::Array(v) => {
                let mut shape = vec![s.len()];
                shape.extend_from_slice(&s.info.sample_shape);
                let p = dir.join(format!("{name}.npy"));
                let bytes = npy::encode_f32(&shape, v).map_err(|e| DataError::io(&p, e))?;
                fs::write(&p, bytes).map_err(|e| DataError::io(&p, e))?;
                "npy"
            }
        };
        entries.push(StreamEntry {
            info: s.info.clone(),
            count: s.len(),
            storage: storage.to_string(),
        });
    }
    let meta = EpisodeMeta {
        format_version: FORMAT_VERSION,
        id: ep.id.clone(),
        object: ep.object.clone(),
        force: ep.force,
        labels: ep.labels.clone(),
        phases: ep.phases.clone(),
        streams: entries,
        hidden: ep.hidden.clone(),
    };
    let p = dir.join("meta.json");
    fs::write(&p, to_json(&meta)).map_err(|e| DataError::io(&p, e))
}

/// An opened, validated dataset folder.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    pub info: DatasetInfo,
}

impl Dataset {
    /// Opens and validates `dataset.json`: version, ids (no escape from the
    /// folder, no duplicates) and that every listed episode has a `meta.json`.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(DataError::invalid(
                &root,
                "dataset folder",
                "an existing folder",
                "nothing there",
            ));
        }
        let path = root.join("dataset.json");
        let bytes = read_bytes(&path)?;
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| DataError::Json {
                path: path.clone(),
                source: e,
            })?;
        check_version(&value, &path)?;
        let info: DatasetInfo = serde_json::from_value(value).map_err(|e| DataError::Json {
            path: path.clone(),
            source: e,
        })?;
        if info.classes.is_empty() {
            return Err(DataError::invalid(
                &path,
                "classes",
                "at least one class name",
                "[]",
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        for id in &info.episodes {
            check_id(id)?;
            if !seen.insert(id.as_str()) {
                return Err(DataError::invalid(
                    &path,
                    "episodes",
                    "unique episode ids",
                    format!("{id:?} twice"),
                ));
            }
            let meta = root.join("episodes").join(id).join("meta.json");
            if !meta.is_file() {
                return Err(DataError::invalid(
                    &path,
                    "episodes",
                    format!("a file {}", meta.display()),
                    "none",
                ));
            }
        }
        Ok(Self { root, info })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn len(&self) -> usize {
        self.info.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.info.episodes.is_empty()
    }

    fn episode_dir(&self, id: &str) -> Result<PathBuf> {
        check_id(id)?;
        if !self.info.episodes.iter().any(|e| e == id) {
            return Err(DataError::invalid(
                self.root.join("dataset.json"),
                "episodes",
                format!("an episode named {id:?}"),
                "no such id",
            ));
        }
        Ok(self.root.join("episodes").join(id))
    }

    fn read_meta(&self, id: &str) -> Result<(PathBuf, EpisodeMeta)> {
        let dir = self.episode_dir(id)?;
        let path = dir.join("meta.json");
        let bytes = read_bytes(&path)?;
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| DataError::Json {
                path: path.clone(),
                source: e,
            })?;
        check_version(&value, &path)?;
        let meta: EpisodeMeta = serde_json::from_value(value).map_err(|e| DataError::Json {
            path: path.clone(),
            source: e,
        })?;
        if meta.id != id {
            return Err(DataError::invalid(
                &path,
                "id",
                format!("{id:?} (the folder name)"),
                format!("{:?}", meta.id),
            ));
        }
        for (i, s) in meta.streams.iter().enumerate() {
            let want = if s.info.kind.is_image() { "png" } else { "npy" };
            if s.storage != want {
                return Err(DataError::invalid(
                    &path,
                    format!("streams[{i}].storage"),
                    format!("{want:?} for a {} stream", s.info.kind.name()),
                    format!("{:?}", s.storage),
                ));
            }
        }
        Ok((dir, meta))
    }

    /// Metadata of one episode, without loading its samples.
    pub fn header(&self, id: &str) -> Result<EpisodeHeader> {
        let (_, m) = self.read_meta(id)?;
        Ok(EpisodeHeader {
            id: m.id,
            object: m.object,
            force: m.force,
            labels: m.labels,
            phases: m.phases,
            streams: m.streams.into_iter().map(|s| (s.info, s.count)).collect(),
            hidden: m.hidden,
        })
    }

    /// One episode's metadata and every stream's timestamps, without its
    /// samples (streams hold empty data): what spans, windows and labels
    /// need, at the cost of the timestamp files. Never a model input.
    pub fn timeline(&self, id: &str) -> Result<Episode> {
        let (dir, m) = self.read_meta(id)?;
        let mut streams = Vec::with_capacity(m.streams.len());
        for entry in m.streams {
            check_id(&entry.info.name)?;
            let t = read_times(&dir.join(format!("{}.t.csv", entry.info.name)))?;
            let data = if entry.info.kind.is_image() {
                StreamData::Frames(vec![])
            } else {
                StreamData::Array(vec![])
            };
            streams.push(Stream {
                info: entry.info,
                t,
                data,
            });
        }
        Ok(Episode {
            id: m.id,
            object: m.object,
            force: m.force,
            labels: m.labels,
            phases: m.phases,
            streams,
            hidden: m.hidden,
        })
    }

    /// Loads and fully validates one episode.
    pub fn load(&self, id: &str) -> Result<Episode> {
        let (dir, meta) = self.read_meta(id)?;
        let meta_path = dir.join("meta.json");
        let mut streams = Vec::with_capacity(meta.streams.len());
        for entry in &meta.streams {
            let name = &entry.info.name;
            if name.is_empty()
                || !name
                    .chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
            {
                return Err(DataError::invalid(
                    &meta_path,
                    "streams.name",
                    "a name of [a-z0-9_]+",
                    format!("{name:?}"),
                ));
            }
            let t_path = dir.join(format!("{name}.t.csv"));
            let t = read_times(&t_path)?;
            if t.len() != entry.count {
                return Err(DataError::invalid(
                    &t_path,
                    "rows",
                    format!("{} timestamps (meta.json count)", entry.count),
                    t.len().to_string(),
                ));
            }
            let data = if entry.info.kind.is_image() {
                let shape = &entry.info.sample_shape;
                if shape.len() != 3 || shape[2] != 3 {
                    return Err(DataError::invalid(
                        &meta_path,
                        format!("streams.{name}.sample_shape"),
                        "[H, W, 3]",
                        format!("{shape:?}"),
                    ));
                }
                let (h, w) = (shape[0], shape[1]);
                let sd = dir.join(name);
                let mut px = Vec::with_capacity(entry.count * h * w * 3);
                for i in 0..entry.count {
                    let p = sd.join(format!("{i:06}.png"));
                    px.extend_from_slice(&png_io::decode_rgb(&read_bytes(&p)?, &p, w, h)?);
                }
                StreamData::Frames(px)
            } else {
                let p = dir.join(format!("{name}.npy"));
                let (shape, v) = npy::decode_f32(&read_bytes(&p)?, &p)?;
                let mut want = vec![entry.count];
                want.extend_from_slice(&entry.info.sample_shape);
                if shape != want {
                    return Err(DataError::invalid(
                        &p,
                        "shape",
                        format!("{want:?} (count and sample_shape in meta.json)"),
                        format!("{shape:?}"),
                    ));
                }
                StreamData::Array(v)
            };
            streams.push(Stream {
                info: entry.info.clone(),
                t,
                data,
            });
        }
        let ep = Episode {
            id: meta.id,
            object: meta.object,
            force: meta.force,
            labels: meta.labels,
            phases: meta.phases,
            streams,
            hidden: meta.hidden,
        };
        ep.validate(self.info.classes.len(), &meta_path)?;
        Ok(ep)
    }

    /// Loads the `i`-th episode of `dataset.json`.
    pub fn load_index(&self, i: usize) -> Result<Episode> {
        let id = self.info.episodes.get(i).ok_or_else(|| {
            DataError::invalid(
                self.root.join("dataset.json"),
                "episodes",
                format!("an index below {}", self.len()),
                i.to_string(),
            )
        })?;
        self.load(&id.clone())
    }
}

fn check_version(value: &serde_json::Value, path: &Path) -> Result<()> {
    match value.get("format_version").and_then(|v| v.as_u64()) {
        Some(v) if v == FORMAT_VERSION as u64 => Ok(()),
        Some(v) => Err(DataError::UnknownVersion {
            path: path.to_path_buf(),
            found: v.min(u32::MAX as u64) as u32,
            supported: FORMAT_VERSION,
        }),
        None => Err(DataError::invalid(
            path,
            "format_version",
            format!("the integer {FORMAT_VERSION}"),
            value
                .get("format_version")
                .map(|v| v.to_string())
                .unwrap_or_else(|| "nothing".into()),
        )),
    }
}

fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = String::from_utf8(read_bytes(path)?)
        .map_err(|_| DataError::corrupt(path, "not UTF-8 text"))?;
    let mut t = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let v: f64 = line.parse().map_err(|_| {
            DataError::invalid(
                path,
                format!("line {}", i + 1),
                "a time in seconds",
                format!("{line:?}"),
            )
        })?;
        t.push(v);
    }
    check_times(&t, path, "t")?;
    Ok(t)
}

#[cfg(test)]
mod tests;
