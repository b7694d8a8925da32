//! The grasp episode: one trial, with its object, labels for every task it can
//! serve, force parameters, phase markers and a set of timestamped streams.
//!
//! Streams are not aligned: each keeps its own timestamps (seconds from the
//! start of the episode). Alignment is a preprocessing step a model asks for.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// Material hardness level (VTN's three hardness classes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Hardness {
    Soft,
    Medium,
    Hard,
}

impl Hardness {
    pub const ALL: [Hardness; 3] = [Hardness::Soft, Hardness::Medium, Hardness::Hard];
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn name(self) -> &'static str {
        ["soft", "medium", "hard"][self as usize]
    }
}

/// STR-CMFNet's three grasp states. Index order is the paper's class order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraspState {
    Slip,
    Safe,
    OverForce,
}

impl GraspState {
    pub const ALL: [GraspState; 3] = [GraspState::Slip, GraspState::Safe, GraspState::OverForce];
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn name(self) -> &'static str {
        ["slip", "safe", "over_force"][self as usize]
    }
}

/// Grasp outcome after lift and hold (VTFSA's two classes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Failure,
    Success,
}

impl Outcome {
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn name(self) -> &'static str {
        ["failure", "success"][self as usize]
    }
}

/// Per-modality data quality (VTN's quality judgers are trained on these).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quality {
    Good,
    Medium,
    Poor,
}

impl Quality {
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn name(self) -> &'static str {
        ["good", "medium", "poor"][self as usize]
    }
}

/// Phases of a grasp trial, in time order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Fingers open, approaching; no contact.
    BeforeGrasp,
    /// Exploratory pinch: normal load rises to the exploration force.
    Pinch,
    /// Exploratory slide of the fingers along the surface at the pinch force.
    Slide,
    /// Closing to the commanded force threshold (and gripper width).
    Grasp,
    /// Lift with acceleration.
    Lift,
    /// Static hold.
    Hold,
    /// Hold with an imposed shake.
    Shake,
}

impl Phase {
    pub fn name(self) -> &'static str {
        match self {
            Phase::BeforeGrasp => "before_grasp",
            Phase::Pinch => "pinch",
            Phase::Slide => "slide",
            Phase::Grasp => "grasp",
            Phase::Lift => "lift",
            Phase::Hold => "hold",
            Phase::Shake => "shake",
        }
    }
}

/// A phase marker: `[start, end)` in seconds on the episode clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhaseMarker {
    pub phase: Phase,
    pub start: f64,
    pub end: f64,
}

impl PhaseMarker {
    pub fn new(phase: Phase, start: f64, end: f64) -> Self {
        PhaseMarker { phase, start, end }
    }
}

/// The grasped object as a label source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectInfo {
    /// Catalogue name, e.g. `apple` or `sphere-soft-2`.
    pub name: String,
    /// Index into the dataset's `classes` list.
    pub class_id: u32,
    /// Material name, e.g. `fruit flesh`, `foam`, `PET`.
    pub material: String,
    /// None where the recording does not say (a real trial without that label).
    #[serde(default)]
    pub hardness: Option<Hardness>,
    /// `sphere`, `cylinder` or `box`.
    pub shape: String,
}

/// Force parameters given to the gripper (STR-CMFNet's P_force).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ForceParams {
    /// Commanded normal force per finger, newtons (None where the setup
    /// does not record it: models that read it then refuse the episode).
    #[serde(default)]
    pub force_threshold_n: Option<f64>,
    /// Commanded gripper opening, millimetres (None where the setup does not vary it).
    pub gripper_width_mm: Option<f64>,
}

/// Slip flag per time step, on its own clock (seconds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlipTrack {
    pub t: Vec<f64>,
    /// 1 where the object slips (gross or rotational slip) relative to the fingers.
    pub slip: Vec<u8>,
}

impl SlipTrack {
    /// Slip flag at time `t` (the last step at or before `t`; false before the first).
    pub fn at(&self, t: f64) -> bool {
        let i = self.t.partition_point(|&x| x <= t);
        i > 0 && self.slip[i - 1] != 0
    }
}

/// Labels for every task an episode can serve; absent where the setup does not define one.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Labels {
    pub grasp_state: Option<GraspState>,
    pub outcome: Option<Outcome>,
    pub slip: Option<SlipTrack>,
    /// Quality per modality name (`vision`, `tactile`).
    pub quality: BTreeMap<String, Quality>,
}

/// What a stream carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StreamKind {
    /// RGB camera frames, `[T, H, W, 3]` u8, stored as PNG.
    Rgb,
    /// GelSight / DIGIT-style photometric tactile images, `[T, H, W, 3]` u8, PNG.
    TactileImage,
    /// Taxel array, `[T, taxels, 3]` f32 newtons (x, y shear; z normal), `.npy`.
    Taxel,
    /// Force-sensor array, `[T, sensors]` f32 (sensor output, volts), `.npy`.
    ForceArray,
    /// Gripper state, `[T, 2]` f32: commanded force (N), width (mm), `.npy`.
    Gripper,
}

impl StreamKind {
    pub fn is_image(self) -> bool {
        matches!(self, StreamKind::Rgb | StreamKind::TactileImage)
    }
    pub fn name(self) -> &'static str {
        match self {
            StreamKind::Rgb => "rgb",
            StreamKind::TactileImage => "tactile_image",
            StreamKind::Taxel => "taxel",
            StreamKind::ForceArray => "force_array",
            StreamKind::Gripper => "gripper",
        }
    }
}

/// Stream metadata, without samples (what `meta.json` and `dataset.json` hold).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamInfo {
    /// Stream name, also its file/folder name: `[a-z0-9_]+`.
    pub name: String,
    pub kind: StreamKind,
    /// Sensor model, e.g. `gelsight`, `digit`, `xela-4x4`, `fsr-10`, `rgb-camera`.
    pub sensor: String,
    /// Native sampling rate of the sensor in Hz (recorded samples may be a subset).
    pub rate_hz: f64,
    /// Shape of one sample: `[H, W, 3]` for images, `[taxels, 3]`, `[sensors]`, `[2]`.
    pub sample_shape: Vec<usize>,
    /// Units of an array stream's values, e.g. `V`, `N`, `raw ADC counts`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub units: Option<String>,
    /// How raw readings relate to `units`, as the recording states it
    /// (free text: a gain and offset, a calibration file's name, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<String>,
}

/// Samples of a stream: `T` samples of `sample_shape` each, row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamData {
    /// Images, `T * H * W * 3` bytes.
    Frames(Vec<u8>),
    /// Arrays, `T * prod(sample_shape)` values.
    Array(Vec<f32>),
}

/// One timestamped stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Stream {
    pub info: StreamInfo,
    /// Timestamps in seconds, strictly increasing, one per sample.
    pub t: Vec<f64>,
    pub data: StreamData,
}

impl Stream {
    pub fn len(&self) -> usize {
        self.t.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
    /// Number of scalars in one sample.
    pub fn sample_len(&self) -> usize {
        self.info.sample_shape.iter().product()
    }
    /// Image `i` as `[H, W, 3]` bytes, if this is an image stream.
    pub fn frame(&self, i: usize) -> Option<&[u8]> {
        match &self.data {
            StreamData::Frames(px) => {
                let n = self.sample_len();
                px.get(i * n..(i + 1) * n)
            }
            StreamData::Array(_) => None,
        }
    }
    /// Sample `i` of an array stream.
    pub fn sample(&self, i: usize) -> Option<&[f32]> {
        match &self.data {
            StreamData::Array(v) => {
                let n = self.sample_len();
                v.get(i * n..(i + 1) * n)
            }
            StreamData::Frames(_) => None,
        }
    }
    /// Index of the sample nearest in time to `t`.
    pub fn nearest(&self, t: f64) -> Option<usize> {
        if self.t.is_empty() {
            return None;
        }
        let i = self.t.partition_point(|&x| x < t);
        if i == 0 {
            return Some(0);
        }
        if i == self.t.len() {
            return Some(i - 1);
        }
        Some(if (self.t[i] - t) < (t - self.t[i - 1]) {
            i
        } else {
            i - 1
        })
    }
}

/// One grasp trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub id: String,
    pub object: ObjectInfo,
    pub force: ForceParams,
    pub labels: Labels,
    pub phases: Vec<PhaseMarker>,
    pub streams: Vec<Stream>,
    /// Ground truth a simulator knows and a real recording usually does not
    /// (friction, mass, stiffness, ...). For analysis and tests, never a model input.
    pub hidden: BTreeMap<String, f64>,
}

impl Episode {
    pub fn stream(&self, name: &str) -> Option<&Stream> {
        self.streams.iter().find(|s| s.info.name == name)
    }
    /// The first stream of a kind.
    pub fn stream_of(&self, kind: StreamKind) -> Option<&Stream> {
        self.streams.iter().find(|s| s.info.kind == kind)
    }
    pub fn phase(&self, phase: Phase) -> Option<&PhaseMarker> {
        self.phases.iter().find(|p| p.phase == phase)
    }
    /// End of the episode: the latest phase end or stream timestamp.
    pub fn duration(&self) -> f64 {
        let p = self.phases.iter().map(|p| p.end).fold(0.0, f64::max);
        let s = self
            .streams
            .iter()
            .filter_map(|s| s.t.last().copied())
            .fold(0.0, f64::max);
        p.max(s)
    }

    /// Checks everything that can be checked without the dataset around it.
    /// `n_classes` bounds `object.class_id`. `at` names the place in errors.
    pub fn validate(&self, n_classes: usize, at: &Path) -> Result<()> {
        check_id(&self.id)?;
        if (self.object.class_id as usize) >= n_classes {
            return Err(DataError::invalid(
                at,
                "object.class_id",
                format!("an index below the dataset's {n_classes} classes"),
                self.object.class_id.to_string(),
            ));
        }
        if let Some(f) = self.force.force_threshold_n {
            if !(f.is_finite() && f >= 0.0) {
                return Err(DataError::invalid(
                    at,
                    "force.force_threshold_n",
                    "a finite force >= 0 N",
                    f.to_string(),
                ));
            }
        }
        if let Some(w) = self.force.gripper_width_mm {
            if !(w.is_finite() && w >= 0.0) {
                return Err(DataError::invalid(
                    at,
                    "force.gripper_width_mm",
                    "a finite width >= 0 mm",
                    w.to_string(),
                ));
            }
        }
        let mut last_end = f64::NEG_INFINITY;
        for (i, p) in self.phases.iter().enumerate() {
            if !(p.start.is_finite()
                && p.end.is_finite()
                && p.start <= p.end
                && p.start >= last_end - 1e-9)
            {
                return Err(DataError::invalid(
                    at,
                    format!("phases[{i}]"),
                    "finite, start <= end, not before the previous phase",
                    format!("{} [{}, {}]", p.phase.name(), p.start, p.end),
                ));
            }
            last_end = p.end;
        }
        if let Some(track) = &self.labels.slip {
            if track.t.len() != track.slip.len() {
                return Err(DataError::invalid(
                    at,
                    "labels.slip",
                    format!("as many flags as timestamps ({})", track.t.len()),
                    track.slip.len().to_string(),
                ));
            }
            check_times(&track.t, at, "labels.slip.t")?;
            if let Some(v) = track.slip.iter().find(|&&v| v > 1) {
                return Err(DataError::invalid(
                    at,
                    "labels.slip.slip",
                    "0 or 1",
                    v.to_string(),
                ));
            }
        }
        let mut names = std::collections::BTreeSet::new();
        for s in &self.streams {
            check_stream_name(&s.info.name, at)?;
            if !names.insert(s.info.name.as_str()) {
                return Err(DataError::invalid(
                    at,
                    "streams",
                    "unique stream names",
                    s.info.name.clone(),
                ));
            }
            s.validate(at)?;
        }
        Ok(())
    }
}

impl Stream {
    /// Shape, length and timestamp checks of one stream.
    pub fn validate(&self, at: &Path) -> Result<()> {
        let field = |f: &str| format!("streams.{}.{f}", self.info.name);
        if !(self.info.rate_hz.is_finite() && self.info.rate_hz > 0.0) {
            return Err(DataError::invalid(
                at,
                field("rate_hz"),
                "a rate > 0 Hz",
                self.info.rate_hz.to_string(),
            ));
        }
        let shape = &self.info.sample_shape;
        let shape_ok = match self.info.kind {
            StreamKind::Rgb | StreamKind::TactileImage => {
                shape.len() == 3 && shape[2] == 3 && shape[0] > 0 && shape[1] > 0
            }
            StreamKind::Taxel => shape.len() == 2 && shape[1] == 3 && shape[0] > 0,
            StreamKind::ForceArray => shape.len() == 1 && shape[0] > 0,
            StreamKind::Gripper => shape == &[2],
        };
        if !shape_ok {
            let expected = match self.info.kind {
                StreamKind::Rgb | StreamKind::TactileImage => "[H, W, 3]",
                StreamKind::Taxel => "[taxels, 3]",
                StreamKind::ForceArray => "[sensors]",
                StreamKind::Gripper => "[2]",
            };
            return Err(DataError::invalid(
                at,
                field("sample_shape"),
                expected,
                format!("{shape:?}"),
            ));
        }
        check_times(&self.t, at, &field("t"))?;
        let want = self.t.len() * self.sample_len();
        let (found, kind_ok) = match &self.data {
            StreamData::Frames(px) => (px.len(), self.info.kind.is_image()),
            StreamData::Array(v) => (v.len(), !self.info.kind.is_image()),
        };
        if !kind_ok {
            return Err(DataError::invalid(
                at,
                field("data"),
                format!(
                    "{} data for a {} stream",
                    if self.info.kind.is_image() {
                        "image"
                    } else {
                        "array"
                    },
                    self.info.kind.name()
                ),
                "the other kind",
            ));
        }
        if found != want {
            return Err(DataError::invalid(
                at,
                field("data"),
                format!("{} values ({} samples of {:?})", want, self.t.len(), shape),
                found.to_string(),
            ));
        }
        if let StreamData::Array(v) = &self.data {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(DataError::invalid(
                    at,
                    field("data"),
                    "finite values",
                    format!("{} at flat index {i}", v[i]),
                ));
            }
        }
        Ok(())
    }
}

/// Timestamps must be finite, >= 0 and strictly increasing.
pub fn check_times(t: &[f64], at: &Path, field: &str) -> Result<()> {
    for (i, &x) in t.iter().enumerate() {
        if !(x.is_finite() && x >= 0.0) {
            return Err(DataError::invalid(
                at,
                format!("{field}[{i}]"),
                "a finite time >= 0 s",
                x.to_string(),
            ));
        }
        if i > 0 && x <= t[i - 1] {
            return Err(DataError::invalid(
                at,
                format!("{field}[{i}]"),
                format!("strictly increasing timestamps (after {})", t[i - 1]),
                x.to_string(),
            ));
        }
    }
    Ok(())
}

/// Episode ids become folder names: they must not escape the dataset folder.
pub fn check_id(id: &str) -> Result<()> {
    let bad = |reason: &str| {
        Err(DataError::BadId {
            id: id.to_string(),
            reason: reason.to_string(),
        })
    };
    if id.is_empty() || id.len() > 128 {
        return bad("must have 1 to 128 characters");
    }
    if id.starts_with('.') {
        return bad(
            "must not start with '.' (that would name a hidden, parent or temporary folder)",
        );
    }
    if !id
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
    {
        return bad("may hold only ASCII letters, digits, '-', '_' and '.' (no path separators)");
    }
    Ok(())
}

fn check_stream_name(name: &str, at: &Path) -> Result<()> {
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
    {
        return Err(DataError::invalid(
            at,
            "streams.name",
            "a name of [a-z0-9_]+",
            format!("{name:?}"),
        ));
    }
    Ok(())
}
