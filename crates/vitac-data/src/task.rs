//! Task specs: what a model reads and what it predicts, declared by the
//! model's config. The engine builds samples from a [`TaskSpec`] and nothing
//! else, so a new model needs no change to training, evaluation or the CLI.
//!
//! A spec has three parts:
//! - [`Sampling`]: one sample per episode (a clip of a phase window), or many
//!   per episode (windows of a fixed duration ending at times t, labelled at t);
//! - [`InputSpec`]s: named inputs, each read from one or more streams inside
//!   the sample's time span (or at named moments of the episode);
//! - [`HeadSpec`]s: named outputs, each with a label source and a loss weight.

use serde::{Deserialize, Serialize};

use crate::episode::{Episode, Phase, Stream, StreamKind};
use crate::prep::{window_of, EntropyGrade, Window};

/// Slack of time comparisons at span edges, seconds: window ends are sums
/// of floats, and a sample stamped at the end must count as inside.
pub const TIME_EPS: f64 = 1e-9;

/// Which streams an input reads: the streams named in `names`, else every
/// stream of `kind` if `all` (in episode order), else the first of `kind`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamSel {
    pub kind: StreamKind,
    #[serde(default)]
    pub names: Vec<String>,
    #[serde(default)]
    pub all: bool,
}

impl StreamSel {
    pub fn kind(kind: StreamKind) -> Self {
        StreamSel {
            kind,
            names: vec![],
            all: false,
        }
    }
    /// Every stream of `kind`.
    pub fn all_of(kind: StreamKind) -> Self {
        StreamSel {
            all: true,
            ..Self::kind(kind)
        }
    }
    /// How many streams are selected, where the spec alone says (None: all of a kind).
    pub fn count(&self) -> Option<usize> {
        if !self.names.is_empty() {
            Some(self.names.len())
        } else if self.all {
            None
        } else {
            Some(1)
        }
    }
    /// The selected streams of `ep`, in the order of `names` (or episode order).
    pub fn find<'a>(&self, ep: &'a Episode) -> Vec<&'a Stream> {
        if self.names.is_empty() {
            let of_kind = ep.streams.iter().filter(|s| s.info.kind == self.kind);
            if self.all {
                of_kind.collect()
            } else {
                of_kind.take(1).collect()
            }
        } else {
            self.names
                .iter()
                .filter_map(|n| ep.stream(n).filter(|s| s.info.kind == self.kind))
                .collect()
        }
    }
    pub fn describe(&self) -> String {
        if self.names.is_empty() {
            format!(
                "{} stream{}",
                self.kind.name(),
                if self.all { "s" } else { "" }
            )
        } else {
            format!("{} stream(s) {}", self.kind.name(), self.names.join(", "))
        }
    }
}

/// How many samples of a stream an input takes from its span.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Length {
    /// Exactly n samples spread evenly over the span (first and last
    /// included); fewer in the span is an error.
    Fixed(usize),
    /// Every sample in the span, the most recent n if there are more:
    /// samples of one batch differ in length and the model gets a mask.
    UpTo(usize),
}

impl Length {
    pub fn max(self) -> usize {
        match self {
            Length::Fixed(n) | Length::UpTo(n) => n,
        }
    }
}

/// Whose timestamps an image clip is read at.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Clock {
    /// Its own stream's samples in the span.
    #[default]
    Own,
    /// The frames nearest the sample times of another input (by name), so
    /// two clips share one time grid.
    Follow(String),
}

/// A moment of an episode: the start or end of a phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Moment {
    pub phase: Phase,
    /// true: the phase's end; false: its start.
    pub end: bool,
}

impl Moment {
    /// Before the grasp: the end of the approach, just before contact.
    pub const BEFORE: Moment = Moment {
        phase: Phase::BeforeGrasp,
        end: true,
    };
    /// During the grasp: the end of closing, just before the lift.
    pub const DURING: Moment = Moment {
        phase: Phase::Grasp,
        end: true,
    };
    pub fn time(&self, ep: &Episode) -> Option<f64> {
        ep.phase(self.phase)
            .map(|p| if self.end { p.end } else { p.start })
    }
    pub fn describe(&self) -> String {
        format!(
            "{} of {}",
            if self.end { "end" } else { "start" },
            self.phase.name()
        )
    }
}

/// A scalar read from the episode's force parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scalar {
    /// Commanded force threshold, N.
    ForceThreshold,
    /// Commanded gripper width, mm (0 where the setup does not record it).
    GripperWidth,
}

impl Scalar {
    /// The value, None where the episode does not record the force.
    pub fn of(self, ep: &Episode) -> Option<f64> {
        match self {
            Scalar::ForceThreshold => ep.force.force_threshold_n,
            Scalar::GripperWidth => Some(ep.force.gripper_width_mm.unwrap_or(0.0)),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Scalar::ForceThreshold => "the commanded force threshold",
            Scalar::GripperWidth => "the commanded gripper width",
        }
    }
}

/// What one input is, and its per-sample shape (the batch dimension comes first in tensors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum InputKind {
    /// An image clip `[L, 3, H, W]` in [0, 1]. Several selected streams
    /// (e.g. two GelSight fingers) are resized each and stacked along the
    /// height, the first on top: `[L, 3, n * H, W]`.
    Clip {
        streams: StreamSel,
        length: Length,
        /// (width, height) of each stream's frames after resizing.
        size: (usize, usize),
        #[serde(default)]
        clock: Clock,
    },
    /// Images at named moments `[K, 3, H, W]` (e.g. before / during the
    /// grasp), streams stacked along the height as for clips.
    Moments {
        streams: StreamSel,
        moments: Vec<Moment>,
        size: (usize, usize),
    },
    /// An array series `[L, C]`: C = the concatenated sample lengths of the
    /// selected streams (e.g. 2 x 16 taxels x 3 = 96), read on the first
    /// stream's clock (the others' nearest samples).
    Series {
        streams: StreamSel,
        length: Length,
        /// Standardise each channel with training-set statistics.
        #[serde(default)]
        normalise: bool,
        /// Read up to this moment of the episode instead of the span's end
        /// (e.g. the taxel readings before the "during" image of a grasp).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        until: Option<Moment>,
        /// Append each channel's change since the sample before it (the one
        /// before the window for the first): `[L, 2C]`, each step's C values
        /// then their C changes (why: [`InputKind::Stacked`]'s `change`).
        #[serde(default)]
        change: bool,
    },
    /// A series as a one-channel image `[1, rows, C]`: rows = the last `rows`
    /// samples of the span (time downwards), columns = channels (sensors).
    SeriesImage {
        streams: StreamSel,
        rows: usize,
        #[serde(default)]
        normalise: bool,
        /// Median-filter each column with a window set by its sample
        /// entropy (VTN's filtering), before standardising.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        filter: Option<crate::prep::AdaptiveMedian>,
    },
    /// A series on a clip's clock, for early fusion: at each sample time of
    /// the clip input `follow`, the `per_step` most recent samples of the
    /// selected streams at or before that time, concatenated: `[L, per_step * C]`
    /// with L and the mask the clip's (`length` must be the clip's). Before
    /// the stream's first sample, its first sample is repeated.
    Stacked {
        streams: StreamSel,
        follow: String,
        per_step: usize,
        length: Length,
        #[serde(default)]
        normalise: bool,
        /// Each sample followed by its change since the sample before it
        /// (`[L, per_step * 2C]`): slip shows in how fast shear changes
        /// more than in its level, and a change is hard for a network to
        /// form from standardised levels whose spread across grasps dwarfs
        /// it. The first sample of the recording has no change (0); the
        /// changes get their own training-set statistics.
        #[serde(default)]
        change: bool,
    },
    /// Scalars `[P]` from the force parameters.
    Scalars {
        fields: Vec<Scalar>,
        #[serde(default)]
        normalise: bool,
    },
}

/// One named input of a task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputSpec {
    pub name: String,
    #[serde(flatten)]
    pub kind: InputKind,
}

impl InputSpec {
    pub fn new(name: &str, kind: InputKind) -> Self {
        InputSpec {
            name: name.to_string(),
            kind,
        }
    }
    /// Whether samples of this input differ in length (padded and masked in batches).
    pub fn variable_length(&self) -> bool {
        matches!(
            self.kind,
            InputKind::Clip {
                length: Length::UpTo(_),
                ..
            } | InputKind::Series {
                length: Length::UpTo(_),
                ..
            } | InputKind::Stacked {
                length: Length::UpTo(_),
                ..
            }
        )
    }
    /// Whether the engine standardises this input's channels.
    pub fn normalised(&self) -> bool {
        match &self.kind {
            InputKind::Series { normalise, .. }
            | InputKind::SeriesImage { normalise, .. }
            | InputKind::Stacked { normalise, .. }
            | InputKind::Scalars { normalise, .. } => *normalise,
            _ => false,
        }
    }
}

/// Where a head's label comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LabelSource {
    /// Slip / safe / over-force.
    GraspState,
    /// Failure / success after lift and hold.
    Outcome,
    /// No slip / slip at the sample's end time (windowed tasks); for
    /// per-episode tasks, slip anywhere in the span.
    SlipAtEnd,
    /// The object's class, as many classes as the dataset lists.
    ObjectClass,
    /// Soft / medium / hard.
    Hardness,
    /// Good / medium / poor data quality of a named modality (`vision`,
    /// `tactile`), as the dataset records it.
    Quality(String),
    /// Good / medium / poor tactile quality read from the data (VTN): the
    /// mean sample entropy of the last `rows` samples before the span's end
    /// of the selected series, each channel a column, graded by `grade`.
    EntropyQuality {
        streams: StreamSel,
        rows: usize,
        #[serde(default)]
        grade: EntropyGrade,
    },
}

impl LabelSource {
    /// A short name for errors and reports.
    pub fn name(&self) -> String {
        match self {
            LabelSource::GraspState => "grasp_state".into(),
            LabelSource::Outcome => "outcome".into(),
            LabelSource::SlipAtEnd => "slip".into(),
            LabelSource::ObjectClass => "object_class".into(),
            LabelSource::Hardness => "hardness".into(),
            LabelSource::Quality(m) => format!("{m}_quality"),
            LabelSource::EntropyQuality { streams, .. } => {
                format!("entropy quality of {}", streams.describe())
            }
        }
    }
    /// Class names, given the dataset's object classes.
    pub fn class_names(&self, object_classes: &[String]) -> Vec<String> {
        let v = |s: &[&str]| s.iter().map(|x| x.to_string()).collect();
        match self {
            LabelSource::GraspState => v(&["slip", "safe", "over_force"]),
            LabelSource::Outcome => v(&["failure", "success"]),
            LabelSource::SlipAtEnd => v(&["no_slip", "slip"]),
            LabelSource::ObjectClass => object_classes.to_vec(),
            LabelSource::Hardness => v(&["soft", "medium", "hard"]),
            LabelSource::Quality(_) | LabelSource::EntropyQuality { .. } => {
                v(&["good", "medium", "poor"])
            }
        }
    }
    /// The label of `ep` for a window spanning `span`, read at its end
    /// (None: the episode does not record it).
    pub fn label(&self, ep: &Episode, span: (f64, f64)) -> Option<usize> {
        match self {
            LabelSource::GraspState => ep.labels.grasp_state.map(|g| g.index()),
            LabelSource::Outcome => ep.labels.outcome.map(|o| o.index()),
            LabelSource::SlipAtEnd => ep
                .labels
                .slip
                .as_ref()
                .map(|s| s.at(span.1 + TIME_EPS) as usize),
            LabelSource::ObjectClass => Some(ep.object.class_id as usize),
            LabelSource::Hardness => ep.object.hardness.map(|h| h.index()),
            LabelSource::Quality(m) => ep.labels.quality.get(m).map(|q| q.index()),
            LabelSource::EntropyQuality {
                streams,
                rows,
                grade,
            } => {
                let mut total = 0.0;
                let mut columns = 0;
                for s in streams.find(ep) {
                    let (image, n) = last_rows(s, span.1, *rows)?;
                    let c = s.sample_len();
                    total += grade.mean_entropy(&image, n, c) * c as f64;
                    columns += c;
                }
                (columns > 0).then(|| grade.grade(total / columns as f64))
            }
        }
    }
    /// Whether the label is read from the streams' samples (so an episode's
    /// timeline alone does not give it).
    pub fn reads_samples(&self) -> bool {
        matches!(self, LabelSource::EntropyQuality { .. })
    }
    /// One label per episode (per-episode samples, stratified splits): for
    /// slip, whether the episode slips anywhere in `span`.
    pub fn episode_label(&self, ep: &Episode, span: (f64, f64)) -> Option<usize> {
        match self {
            LabelSource::SlipAtEnd => ep.labels.slip.as_ref().map(|s| {
                s.t.iter()
                    .zip(&s.slip)
                    .any(|(&t, &f)| f != 0 && t >= span.0 - TIME_EPS && t <= span.1 + TIME_EPS)
                    as usize
            }),
            other => other.label(ep, span),
        }
    }
}

/// The last (at most) `rows` samples of `s` at or before `end`, row-major,
/// and how many there are; None where the samples are not loaded.
fn last_rows(s: &Stream, end: f64, rows: usize) -> Option<(Vec<f32>, usize)> {
    let stop = s.t.partition_point(|&t| t <= end + TIME_EPS);
    let start = stop.saturating_sub(rows);
    let mut image = Vec::with_capacity((stop - start) * s.sample_len());
    for i in start..stop {
        image.extend_from_slice(s.sample(i)?);
    }
    Some((image, stop - start))
}

/// One named output of a task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadSpec {
    pub name: String,
    pub label: LabelSource,
    /// Weight of this head's cross-entropy in the total loss.
    pub loss_weight: f64,
    /// Per-class weights of the cross-entropy (None: equal), for rare
    /// classes such as slip steps; the loss is the weighted mean.
    #[serde(default)]
    pub class_weights: Option<Vec<f32>>,
}

impl HeadSpec {
    pub fn new(name: &str, label: LabelSource) -> Self {
        HeadSpec {
            name: name.to_string(),
            label,
            loss_weight: 1.0,
            class_weights: None,
        }
    }
}

/// How samples are cut from episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sampling {
    /// One sample per episode, spanning a phase window.
    PerEpisode { window: Window },
    /// Windows of `length_s` seconds ending at t = start + length_s,
    /// start + length_s + stride_s, ... up to the end of `within`; with
    /// `reach_back`, ending at t = start + stride_s, start + 2 stride_s, ...
    /// instead (the first at or after t = length_s, so no window starts
    /// before the recording), each reading the `length_s` before t even
    /// where that lies before `within` starts.
    Windows {
        within: Window,
        length_s: f64,
        stride_s: f64,
        /// Only the windows' ends lie within `within`: "slip now" at every
        /// moment of the lift, the first ones included. Without it, the
        /// first `length_s` of `within` end no window, and on `slip-taxel`
        /// that is where most slip is (measured: 63 % of slipping steps
        /// come in the first 0.4 s of lift).
        #[serde(default)]
        reach_back: bool,
    },
}

impl Sampling {
    /// The phase window samples are cut from.
    pub fn window(&self) -> Window {
        match self {
            Sampling::PerEpisode { window } | Sampling::Windows { within: window, .. } => *window,
        }
    }
    /// The span `[start, end]` of the phase window in `ep`. For
    /// [`Window::All`] the slip track's last time counts too, so that
    /// metadata without streams gives the same windows as the full episode.
    pub fn episode_span(&self, ep: &Episode) -> Option<(f64, f64)> {
        let (s, e) = window_of(ep, self.window())?;
        let e = match (self.window(), &ep.labels.slip) {
            (Window::All, Some(track)) => e.max(track.t.last().copied().unwrap_or(0.0)),
            _ => e,
        };
        Some((s, e))
    }
    /// The time spans of `ep`'s samples, in time order (empty: the episode
    /// has no such window, or it is shorter than one sample window).
    pub fn spans(&self, ep: &Episode) -> Vec<(f64, f64)> {
        let Some((start, end)) = self.episode_span(ep) else {
            return vec![];
        };
        match *self {
            Sampling::PerEpisode { .. } => vec![(start, end)],
            Sampling::Windows {
                length_s,
                stride_s,
                reach_back,
                ..
            } => {
                if !(length_s > 0.0 && stride_s > 0.0) {
                    return vec![];
                }
                let mut v = Vec::new();
                let first = match reach_back {
                    // The first end after `start` that leaves length_s of recording behind it.
                    true => ((length_s - start).max(0.0) / stride_s - TIME_EPS)
                        .ceil()
                        .max(1.0) as usize,
                    false => 0,
                };
                let mut k = first;
                loop {
                    // Multiples of the stride rather than a running sum keep
                    // window ends free of accumulated rounding.
                    let t = match reach_back {
                        true => start + k as f64 * stride_s,
                        false => start + length_s + k as f64 * stride_s,
                    };
                    if t > end + TIME_EPS {
                        break;
                    }
                    v.push((t - length_s, t));
                    k += 1;
                }
                v
            }
        }
    }
    pub fn validate(&self) -> Result<(), String> {
        if let Sampling::Windows {
            length_s, stride_s, ..
        } = self
        {
            if !(length_s.is_finite() && *length_s > 0.0 && stride_s.is_finite() && *stride_s > 0.0)
            {
                return Err(format!(
                    "sampling windows need length_s > 0 and stride_s > 0, found {length_s} and {stride_s}"
                ));
            }
        }
        Ok(())
    }
}

/// Everything the engine needs to build a model's samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    pub sampling: Sampling,
    pub inputs: Vec<InputSpec>,
    pub heads: Vec<HeadSpec>,
}

impl TaskSpec {
    /// The phase window outside which this task reads no image frame beyond
    /// [`reachable_range`](crate::prep::reachable_range), where there is one:
    /// one sample per episode over a phase window, every image input a clip
    /// (clips read inside the sample's span; moments may lie anywhere). A
    /// simulator need render only those frames for it.
    pub fn image_frames_within(&self) -> Option<Window> {
        let Sampling::PerEpisode { window } = self.sampling else {
            return None;
        };
        let moments = self
            .inputs
            .iter()
            .any(|i| matches!(i.kind, InputKind::Moments { .. }));
        (window != Window::All && !moments).then_some(window)
    }
    pub fn input(&self, name: &str) -> Option<&InputSpec> {
        self.inputs.iter().find(|i| i.name == name)
    }
    pub fn head_index(&self, name: &str) -> Option<usize> {
        self.heads.iter().position(|h| h.name == name)
    }
    /// `name (label source)` of every head, comma-separated (reports, listings).
    pub fn heads_summary(&self) -> String {
        let v: Vec<String> = self
            .heads
            .iter()
            .map(|h| format!("{} ({})", h.name, h.label.name()))
            .collect();
        v.join(", ")
    }
    /// The input names, comma-separated.
    pub fn inputs_summary(&self) -> String {
        let v: Vec<&str> = self.inputs.iter().map(|i| i.name.as_str()).collect();
        v.join(", ")
    }
    /// Checks names, sizes and references; the message says what to change.
    pub fn validate(&self) -> Result<(), String> {
        self.sampling.validate()?;
        if self.heads.is_empty() {
            return Err("a task needs at least one head".into());
        }
        let mut names = std::collections::BTreeSet::new();
        for i in &self.inputs {
            if !names.insert(i.name.as_str()) {
                return Err(format!("two inputs are named {:?}", i.name));
            }
            let bad_len = |l: Length| l.max() == 0;
            let (images, streams) = match &i.kind {
                InputKind::Clip { streams, .. } | InputKind::Moments { streams, .. } => {
                    (true, Some(streams))
                }
                InputKind::Series { streams, .. }
                | InputKind::SeriesImage { streams, .. }
                | InputKind::Stacked { streams, .. } => (false, Some(streams)),
                InputKind::Scalars { .. } => (false, None),
            };
            if let Some(sel) = streams {
                if sel.kind.is_image() != images {
                    return Err(format!(
                        "input {:?} reads a {} stream, which holds {}",
                        i.name,
                        sel.kind.name(),
                        if sel.kind.is_image() {
                            "images (use a clip or moments input)"
                        } else {
                            "arrays (use a series or series-image input)"
                        }
                    ));
                }
            }
            match &i.kind {
                InputKind::Clip {
                    length,
                    size,
                    clock,
                    ..
                } => {
                    if bad_len(*length) || size.0 == 0 || size.1 == 0 {
                        return Err(format!("input {:?}: empty clip", i.name));
                    }
                    if let Clock::Follow(other) = clock {
                        match self.input(other).map(|o| &o.kind) {
                            Some(InputKind::Clip {
                                clock: Clock::Own,
                                length: l,
                                ..
                            }) if l == length => {}
                            _ => {
                                return Err(format!(
                                "input {:?} follows {other:?}, which must be a clip of the same length on its own clock",
                                i.name
                            ))
                            }
                        }
                    }
                }
                InputKind::Moments { moments, size, .. } => {
                    if moments.is_empty() || size.0 == 0 || size.1 == 0 {
                        return Err(format!("input {:?}: no moments or an empty size", i.name));
                    }
                }
                InputKind::Series { length, .. } => {
                    if bad_len(*length) {
                        return Err(format!("input {:?}: zero length", i.name));
                    }
                }
                InputKind::SeriesImage { rows, .. } => {
                    if *rows == 0 {
                        return Err(format!("input {:?}: zero rows", i.name));
                    }
                }
                InputKind::Stacked {
                    follow,
                    per_step,
                    length,
                    ..
                } => {
                    if *per_step == 0 {
                        return Err(format!("input {:?}: zero samples per step", i.name));
                    }
                    match self.input(follow).map(|o| &o.kind) {
                        Some(InputKind::Clip {
                            clock: Clock::Own,
                            length: l,
                            ..
                        }) if l == length => {}
                        _ => {
                            return Err(format!(
                                "input {:?} follows {follow:?}, which must be a clip of the same length on its own clock",
                                i.name
                            ))
                        }
                    }
                }
                InputKind::Scalars { fields, .. } => {
                    if fields.is_empty() {
                        return Err(format!("input {:?}: no scalars", i.name));
                    }
                }
            }
        }
        let mut heads = std::collections::BTreeSet::new();
        for h in &self.heads {
            if !heads.insert(h.name.as_str()) {
                return Err(format!("two heads are named {:?}", h.name));
            }
            if !(h.loss_weight.is_finite() && h.loss_weight >= 0.0) {
                return Err(format!(
                    "head {:?}: loss weight {} must be >= 0",
                    h.name, h.loss_weight
                ));
            }
            if let Some(w) = &h.class_weights {
                if w.is_empty() || w.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                    return Err(format!(
                        "head {:?}: class weights {w:?} must be positive",
                        h.name
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::*;
    use std::collections::BTreeMap;

    fn episode_with_slip() -> Episode {
        // Lift from 1.0 s to 2.0 s; slip flagged from 1.45 s on, steps of 0.05 s.
        let t: Vec<f64> = (0..41).map(|i| i as f64 * 0.05).collect();
        let slip = t.iter().map(|&x| (x >= 1.45) as u8).collect();
        Episode {
            id: "toy".into(),
            object: ObjectInfo {
                name: "cup".into(),
                class_id: 0,
                material: "PET".into(),
                hardness: Some(Hardness::Medium),
                shape: "cylinder".into(),
            },
            force: ForceParams {
                force_threshold_n: Some(5.0),
                gripper_width_mm: None,
            },
            labels: Labels {
                slip: Some(SlipTrack { t, slip }),
                ..Default::default()
            },
            phases: vec![
                PhaseMarker::new(Phase::Grasp, 0.0, 1.0),
                PhaseMarker::new(Phase::Lift, 1.0, 2.0),
            ],
            streams: vec![],
            hidden: BTreeMap::new(),
        }
    }

    #[test]
    fn windows_end_on_the_stride_and_are_labelled_at_their_end() {
        let ep = episode_with_slip();
        let s = Sampling::Windows {
            within: Window::Lift,
            length_s: 0.3,
            stride_s: 0.1,
            reach_back: false,
        };
        let spans = s.spans(&ep);
        // Ends at 1.3, 1.4, ..., 2.0: 8 windows, each 0.3 s long.
        assert_eq!(spans.len(), 8);
        for (k, &(a, b)) in spans.iter().enumerate() {
            assert!((b - (1.3 + 0.1 * k as f64)).abs() < 1e-9);
            assert!((b - a - 0.3).abs() < 1e-9);
        }
        let labels: Vec<usize> = spans
            .iter()
            .map(|&sp| LabelSource::SlipAtEnd.label(&ep, sp).unwrap())
            .collect();
        // Slip from 1.45 s: windows ending at 1.3 and 1.4 are no-slip, the rest slip.
        assert_eq!(labels, vec![0, 0, 1, 1, 1, 1, 1, 1]);
        assert_eq!(
            LabelSource::SlipAtEnd.episode_label(&ep, (1.0, 2.0)),
            Some(1)
        );
        assert_eq!(
            LabelSource::SlipAtEnd.episode_label(&ep, (1.0, 1.4)),
            Some(0)
        );
        // A window longer than the lift gives no sample.
        let long = Sampling::Windows {
            within: Window::Lift,
            length_s: 1.5,
            stride_s: 0.1,
            reach_back: false,
        };
        assert!(long.spans(&ep).is_empty());
        // Reaching back, every stride of the lift ends a window: 1.1 ... 2.0,
        // the first ones reading from before the lift (0.8 - 1.1) ...
        let back = Sampling::Windows {
            within: Window::Lift,
            length_s: 0.3,
            stride_s: 0.1,
            reach_back: true,
        };
        let spans = back.spans(&ep);
        assert_eq!(spans.len(), 10, "{spans:?}");
        assert!((spans[0].1 - 1.1).abs() < 1e-9 && (spans[0].0 - 0.8).abs() < 1e-9);
        assert!((spans[9].1 - 2.0).abs() < 1e-9);
        // ... but none reaching before the recording starts: 1.5 s windows
        // end at 1.5 ... 2.0.
        let spans = Sampling::Windows {
            within: Window::Lift,
            length_s: 1.5,
            stride_s: 0.1,
            reach_back: true,
        }
        .spans(&ep);
        assert_eq!(spans.len(), 6, "{spans:?}");
        assert!(spans[0].0.abs() < 1e-9 && (spans[0].1 - 1.5).abs() < 1e-9);
        let whole = Sampling::Windows {
            within: Window::All,
            length_s: 0.35,
            stride_s: 0.1,
            reach_back: true,
        };
        assert!((whole.spans(&ep)[0].1 - 0.4).abs() < 1e-9);
    }

    #[test]
    fn specs_round_trip_through_json_and_bad_specs_are_named() {
        let spec = TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::Exploration,
            },
            inputs: vec![
                InputSpec::new(
                    "tactile",
                    InputKind::Clip {
                        streams: StreamSel::kind(StreamKind::TactileImage),
                        length: Length::Fixed(8),
                        size: (100, 75),
                        clock: Clock::Own,
                    },
                ),
                InputSpec::new(
                    "vision",
                    InputKind::Clip {
                        streams: StreamSel::kind(StreamKind::Rgb),
                        length: Length::Fixed(8),
                        size: (80, 60),
                        clock: Clock::Follow("tactile".into()),
                    },
                ),
            ],
            heads: vec![HeadSpec::new("state", LabelSource::GraspState)],
        };
        spec.validate().unwrap();
        let json = serde_json::to_string(&spec).unwrap();
        assert_eq!(serde_json::from_str::<TaskSpec>(&json).unwrap(), spec);
        let mut bad = spec.clone();
        bad.inputs[1].kind = InputKind::Clip {
            streams: StreamSel::kind(StreamKind::Rgb),
            length: Length::Fixed(8),
            size: (80, 60),
            clock: Clock::Follow("camera".into()),
        };
        assert!(bad.validate().unwrap_err().contains("follows \"camera\""));
        let mut no_heads = spec.clone();
        no_heads.heads.clear();
        assert!(no_heads.validate().is_err());
        // A series over an image stream would read nothing: refused by name.
        let mut wrong_kind = spec;
        wrong_kind.inputs[0].kind = InputKind::Series {
            streams: StreamSel::kind(StreamKind::Rgb),
            length: Length::UpTo(4),
            normalise: false,
            until: None,
            change: false,
        };
        let e = wrong_kind.validate().unwrap_err();
        assert!(
            e.contains("\"tactile\"") && e.contains("clip or moments"),
            "{e}"
        );
    }
}
