//! Samples from a task spec, on the host: pick each head's label, read each
//! input from its streams inside the sample's span (or at its moments),
//! resize, standardise with the run's statistics and (in training only)
//! augment; then stack samples into batches, padding variable-length inputs
//! to the longest of the batch with a `[B, L]` mask. Models see
//! [`HostBatch`]es turned into tensors at the very end, so this module is
//! backend-free and knows no model.
//!
//! Span rules: fixed-length inputs take n samples spread evenly over the
//! half-open span `[start, end)` (a phase window); capped inputs and series
//! images take the samples with `start <= t <= end` (within
//! [`TIME_EPS`]), the most recent ones if there are more (a window ending
//! now includes now). Windowed samples are labelled at their end,
//! per-episode ones over their whole span.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use vitac_data::prep::{self, ClipAugment, SeriesAugment};
use vitac_data::task::{
    Clock, InputKind, InputSpec, Length, Sampling, StreamSel, TaskSpec, TIME_EPS,
};
use vitac_data::{Episode, Stream, StreamKind};

/// One sample of a task: an episode and the time span it reads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SampleRef {
    /// Index of the episode in its source.
    pub episode: usize,
    /// Position of this window among the episode's samples (0 for per-episode tasks).
    pub window: usize,
    pub span: (f64, f64),
}

#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    #[error("episode {id}: no {label} label (this dataset does not record it)")]
    MissingLabel { id: String, label: String },
    #[error("episode {id}: input {input:?} reads {what}, which the episode does not record")]
    MissingScalar {
        id: String,
        input: String,
        what: &'static str,
    },
    #[error("episode {id}: input {input:?} needs a {what}, the episode has none")]
    MissingStream {
        id: String,
        input: String,
        what: String,
    },
    #[error("episode {id}: input {input:?} reads at the {moment}, the episode has no such phase")]
    MissingMoment {
        id: String,
        input: String,
        moment: String,
    },
    #[error("episode {id}: no {window} phases to read a sample from")]
    MissingWindow { id: String, window: &'static str },
    #[error("episode {id}: input {input:?} finds {found} samples in [{start:.3}, {end:.3}] s, it reads {want}")]
    TooFew {
        id: String,
        input: String,
        found: usize,
        want: String,
        start: f64,
        end: f64,
    },
    #[error("input {input:?}: {message}")]
    Shape { input: String, message: String },
}

/// Per-channel standardisation of one input, from the training part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// Statistics of every standardised input, by input name (stored in the run).
pub type Normalisation = BTreeMap<String, ChannelStats>;

/// The augmentation drawn for one training sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleAugment {
    pub clip: ClipAugment,
    pub series: SeriesAugment,
}

/// One input of one sample: per-sample shape and row-major values.
#[derive(Debug, Clone, PartialEq)]
pub struct HostInput {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
    /// Per step, the identity of the frames read (clips read without
    /// augmentation only): see `vitac_models::Inputs::keys`.
    pub keys: Option<Vec<u64>>,
}

/// One prepared example: inputs in the order of the task's inputs, one label per head.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub inputs: Vec<HostInput>,
    pub labels: Vec<usize>,
}

/// The samples of episode `ep` (index `episode` of its source) under `task`.
pub fn samples_of(ep: &Episode, episode: usize, task: &TaskSpec) -> Vec<SampleRef> {
    task.sampling
        .spans(ep)
        .into_iter()
        .enumerate()
        .map(|(window, span)| SampleRef {
            episode,
            window,
            span,
        })
        .collect()
}

/// Prepares one sample; `aug` is Some only in training.
pub fn make_sample(
    ep: &Episode,
    task: &TaskSpec,
    span: (f64, f64),
    norm: &Normalisation,
    aug: Option<&SampleAugment>,
) -> Result<Sample, BatchError> {
    Ok(Sample {
        labels: labels_of(ep, task, span)?,
        inputs: make_inputs(ep, task, span, norm, aug)?,
    })
}

/// Each head's label for a sample of `ep` spanning `span`.
pub fn labels_of(
    ep: &Episode,
    task: &TaskSpec,
    span: (f64, f64),
) -> Result<Vec<usize>, BatchError> {
    let per_episode = matches!(task.sampling, Sampling::PerEpisode { .. });
    task.heads
        .iter()
        .map(|h| {
            let label = if per_episode {
                h.label.episode_label(ep, span)
            } else {
                h.label.label(ep, span)
            };
            label.ok_or_else(|| BatchError::MissingLabel {
                id: ep.id.clone(),
                label: h.label.name(),
            })
        })
        .collect()
}

/// The inputs of a sample, in the order of the task's inputs (no labels
/// needed: what a deployed model reads).
pub fn make_inputs(
    ep: &Episode,
    task: &TaskSpec,
    span: (f64, f64),
    norm: &Normalisation,
    aug: Option<&SampleAugment>,
) -> Result<Vec<HostInput>, BatchError> {
    // Clips on their own clock first: the others may follow their times.
    let mut times: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    let mut built: Vec<Option<HostInput>> = vec![None; task.inputs.len()];
    for pass in 0..2 {
        for (k, input) in task.inputs.iter().enumerate() {
            let follows = matches!(
                input.kind,
                InputKind::Clip {
                    clock: Clock::Follow(_),
                    ..
                } | InputKind::Stacked { .. }
            );
            if (pass == 0) == follows {
                continue;
            }
            let reader = Reader {
                ep,
                input,
                span,
                aug,
            };
            let (host, t) = reader.read(&times)?;
            let mut host = host;
            if let Some(stats) = norm.get(&input.name) {
                standardise(&mut host, stats, &input.name)?;
            }
            // Series are augmented after standardising; scalars (the commanded
            // force the labels are relative to) never are.
            let series = matches!(
                input.kind,
                InputKind::Series { .. }
                    | InputKind::SeriesImage { .. }
                    | InputKind::Stacked { .. }
            );
            if let (Some(a), true) = (aug, series && input.normalised()) {
                a.series.apply(&mut host.values);
            }
            if let Some(t) = t {
                times.insert(&input.name, t);
            }
            built[k] = Some(host);
        }
    }
    Ok(built.into_iter().flatten().collect())
}

/// Standardises the last dimension (channels) of `x` in place.
fn standardise(x: &mut HostInput, s: &ChannelStats, name: &str) -> Result<(), BatchError> {
    let c = x.shape.last().copied().unwrap_or(0);
    if c != s.mean.len() || c != s.std.len() {
        return Err(BatchError::Shape {
            input: name.to_string(),
            message: format!(
                "{c} channels, the run's statistics have {} (a dataset with other sensors?)",
                s.mean.len()
            ),
        });
    }
    for row in x.values.chunks_mut(c) {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (*v - s.mean[j]) / s.std[j];
        }
    }
    Ok(())
}

/// Reads one input of one sample.
struct Reader<'a> {
    ep: &'a Episode,
    input: &'a InputSpec,
    span: (f64, f64),
    aug: Option<&'a SampleAugment>,
}

impl Reader<'_> {
    /// The input's values, and the times it was read at (for clips others follow).
    fn read(
        &self,
        times: &BTreeMap<&str, Vec<f64>>,
    ) -> Result<(HostInput, Option<Vec<f64>>), BatchError> {
        match &self.input.kind {
            InputKind::Clip {
                streams,
                length,
                size,
                clock,
            } => {
                let found = self.streams(streams)?;
                let t = match clock {
                    Clock::Follow(other) => {
                        times
                            .get(other.as_str())
                            .cloned()
                            .ok_or_else(|| BatchError::Shape {
                                input: self.input.name.clone(),
                                message: format!("follows {other:?}, which was not read"),
                            })?
                    }
                    Clock::Own => {
                        let idx = self.indices(found[0], *length, 0)?;
                        idx.iter().map(|&i| found[0].t[i]).collect()
                    }
                };
                let host = self.images(&found, streams.kind, &t, *size)?;
                Ok((host, Some(t)))
            }
            InputKind::Moments {
                streams,
                moments,
                size,
            } => {
                let found = self.streams(streams)?;
                let t = moments
                    .iter()
                    .map(|m| {
                        m.time(self.ep).ok_or_else(|| BatchError::MissingMoment {
                            id: self.ep.id.clone(),
                            input: self.input.name.clone(),
                            moment: m.describe(),
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                Ok((self.images(&found, streams.kind, &t, *size)?, None))
            }
            InputKind::Series {
                streams,
                length,
                until,
                change,
                ..
            } => {
                let found = self.streams(streams)?;
                let shift = self.aug.map(|a| a.series.shift).unwrap_or(0);
                let span = match until {
                    Some(m) => {
                        let t = m.time(self.ep).ok_or_else(|| BatchError::MissingMoment {
                            id: self.ep.id.clone(),
                            input: self.input.name.clone(),
                            moment: m.describe(),
                        })?;
                        (self.span.0, self.span.1.min(t))
                    }
                    None => self.span,
                };
                let idx = self.indices_in(found[0], span, *length, shift)?;
                let (c, values) = series_rows_changing(&found, &idx, *change);
                Ok((
                    HostInput {
                        shape: vec![idx.len(), c],
                        values,
                        keys: None,
                    },
                    None,
                ))
            }
            InputKind::SeriesImage {
                streams,
                rows,
                filter,
                ..
            } => {
                let found = self.streams(streams)?;
                let shift = self.aug.map(|a| a.series.shift).unwrap_or(0);
                let idx = self.indices(found[0], Length::UpTo(*rows), shift)?;
                if idx.len() < *rows {
                    return Err(self.too_few(idx.len(), format!("{rows} rows")));
                }
                let (c, mut values) = series_rows(&found, &idx);
                if let Some(f) = filter {
                    f.filter_image(&mut values, *rows, c);
                }
                Ok((
                    HostInput {
                        shape: vec![1, *rows, c],
                        values,
                        keys: None,
                    },
                    None,
                ))
            }
            InputKind::Stacked {
                streams,
                follow,
                per_step,
                change,
                ..
            } => {
                let found = self.streams(streams)?;
                let t = times
                    .get(follow.as_str())
                    .ok_or_else(|| BatchError::Shape {
                        input: self.input.name.clone(),
                        message: format!("follows {follow:?}, which was not read"),
                    })?;
                let first = found[0];
                if first.is_empty() {
                    return Err(self.too_few(0, format!("{per_step} a step")));
                }
                let mut values = Vec::new();
                let mut c = 0;
                for &tf in t {
                    // The per_step samples up to tf, the first repeated before the stream starts.
                    let past = first.t.partition_point(|&ts| ts <= tf + TIME_EPS).max(1);
                    let idx: Vec<usize> = (0..*per_step)
                        .map(|k| (past + k).saturating_sub(*per_step))
                        .collect();
                    let (width, rows) = series_rows_changing(&found, &idx, *change);
                    c = width;
                    values.extend(rows);
                }
                Ok((
                    HostInput {
                        shape: vec![t.len(), per_step * c],
                        values,
                        keys: None,
                    },
                    None,
                ))
            }
            InputKind::Scalars { fields, .. } => {
                let values = fields
                    .iter()
                    .map(|f| {
                        f.of(self.ep)
                            .map(|v| v as f32)
                            .ok_or_else(|| BatchError::MissingScalar {
                                id: self.ep.id.clone(),
                                input: self.input.name.clone(),
                                what: f.name(),
                            })
                    })
                    .collect::<Result<Vec<f32>, _>>()?;
                Ok((
                    HostInput {
                        shape: vec![fields.len()],
                        values,
                        keys: None,
                    },
                    None,
                ))
            }
        }
    }

    fn streams(&self, sel: &StreamSel) -> Result<Vec<&Stream>, BatchError> {
        let found = sel.find(self.ep);
        let expected = sel.names.len().max(1);
        if found.is_empty() || (!sel.names.is_empty() && found.len() < expected) {
            return Err(BatchError::MissingStream {
                id: self.ep.id.clone(),
                input: self.input.name.clone(),
                what: sel.describe(),
            });
        }
        Ok(found)
    }

    fn too_few(&self, found: usize, want: String) -> BatchError {
        BatchError::TooFew {
            id: self.ep.id.clone(),
            input: self.input.name.clone(),
            found,
            want,
            start: self.span.0,
            end: self.span.1,
        }
    }

    /// Sample indices of `s` for `length` (see the module doc), the window
    /// moved by `shift` samples (training augmentation of series).
    fn indices(&self, s: &Stream, length: Length, shift: i64) -> Result<Vec<usize>, BatchError> {
        self.indices_in(s, self.span, length, shift)
    }

    /// [`indices`](Self::indices) within `(start, end)` instead of the sample's span.
    fn indices_in(
        &self,
        s: &Stream,
        (start, end): (f64, f64),
        length: Length,
        shift: i64,
    ) -> Result<Vec<usize>, BatchError> {
        match length {
            Length::Fixed(n) => prep::clip_indices(s, (start, end), n).ok_or_else(|| {
                let found = s.t.iter().filter(|&&t| t >= start && t < end).count();
                self.too_few(found, format!("T = {n}"))
            }),
            Length::UpTo(n) => {
                let first = s.t.partition_point(|&t| t < start - TIME_EPS) as i64;
                let past = s.t.partition_point(|&t| t <= end + TIME_EPS) as i64;
                // Shift the whole window, keeping it inside the recording.
                let shift = shift.clamp(-first, s.len() as i64 - past);
                let (first, past) = ((first + shift) as usize, (past + shift) as usize);
                if past <= first {
                    return Err(self.too_few(0, format!("up to {n}")));
                }
                Ok((past.saturating_sub(n).max(first)..past).collect())
            }
        }
    }

    /// Frames of `streams` nearest each time, each resized to `size` and
    /// stacked along the height: `[L, 3, n * H, W]`, augmented in training.
    fn images(
        &self,
        streams: &[&Stream],
        kind: StreamKind,
        times: &[f64],
        (w, h): (usize, usize),
    ) -> Result<HostInput, BatchError> {
        let n = streams.len();
        let mut out = Vec::with_capacity(times.len() * 3 * n * h * w);
        let mut stacked = Vec::with_capacity(n * h * w * 3);
        let mut keys = Vec::with_capacity(times.len());
        for &t in times {
            stacked.clear();
            let mut key = FrameKey::new(&self.ep.id, &self.input.name, (w, h));
            for s in streams {
                let i = s.nearest(t);
                key.add(&s.info.name, i.map_or(u64::MAX, |i| s.t[i].to_bits()));
                let frame =
                    i.and_then(|i| s.frame(i))
                        .ok_or_else(|| BatchError::MissingStream {
                            id: self.ep.id.clone(),
                            input: self.input.name.clone(),
                            what: format!("frame of an image stream ({})", s.info.name),
                        })?;
                let (sh, sw) = (s.info.sample_shape[0], s.info.sample_shape[1]);
                // Row-major [H, W, 3] images stack along the height by concatenation.
                stacked.extend(prep::resize_rgb(frame, sw, sh, w, h));
            }
            prep::to_chw(&stacked, w, n * h, &mut out);
            keys.push(key.0);
        }
        if let Some(a) = self.aug {
            match kind {
                StreamKind::TactileImage => a.clip.tactile(&mut out, w, n * h),
                _ => a.clip.camera(&mut out, w, n * h),
            }
        }
        Ok(HostInput {
            shape: vec![times.len(), 3, n * h, w],
            values: out,
            // Augmented frames are this sample's alone: no key.
            keys: self.aug.is_none().then_some(keys),
        })
    }
}

/// The identity of one step of an image input: episode, input, each
/// stream's sample time and the size read at (FNV-1a, 64 bits).
struct FrameKey(u64);

impl FrameKey {
    fn new(episode: &str, input: &str, (w, h): (usize, usize)) -> Self {
        let mut k = FrameKey(0xcbf2_9ce4_8422_2325);
        k.bytes(episode.as_bytes());
        k.bytes(input.as_bytes());
        k.bytes(&(w as u64).to_le_bytes());
        k.bytes(&(h as u64).to_le_bytes());
        k
    }
    /// A frame by its time (the bits of its f64), not its index: a
    /// recording cut to a time span keeps the keys of its frames.
    fn add(&mut self, stream: &str, time_bits: u64) {
        self.bytes(stream.as_bytes());
        self.bytes(&time_bits.to_le_bytes());
    }
    /// Each field ends with 0xff, a byte no UTF-8 text holds, so fields
    /// cannot run into each other.
    fn bytes(&mut self, b: &[u8]) {
        for &x in b.iter().chain(&[0xff]) {
            self.0 = (self.0 ^ x as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
}

/// Rows of the first stream's samples `idx`, each followed by the other
/// streams' nearest samples: (channels, `[L, C]` values).
fn series_rows(streams: &[&Stream], idx: &[usize]) -> (usize, Vec<f32>) {
    series_rows_changing(streams, idx, false)
}

/// [`series_rows`], with each row's C values followed, when `change`, by
/// their C changes: each stream's sample minus that stream's own sample
/// before it (0 at its first), so a slower stream matched by nearest time
/// is not differenced against itself. `2C` a row then.
fn series_rows_changing(streams: &[&Stream], idx: &[usize], change: bool) -> (usize, Vec<f32>) {
    let c: usize = streams.iter().map(|s| s.sample_len()).sum();
    let mut values = Vec::with_capacity(idx.len() * c * (1 + change as usize));
    let mut changes = Vec::with_capacity(c);
    for &i in idx {
        let t = streams[0].t[i];
        changes.clear();
        for (k, s) in streams.iter().enumerate() {
            let j = if k == 0 { Some(i) } else { s.nearest(t) };
            match j.and_then(|j| s.sample(j).map(|row| (j, row))) {
                Some((j, row)) => {
                    values.extend_from_slice(row);
                    if change {
                        let prev = s.sample(j.saturating_sub(1)).unwrap_or(row);
                        changes.extend(row.iter().zip(prev).map(|(x, p)| x - p));
                    }
                }
                None => {
                    values.extend(std::iter::repeat_n(0.0, s.sample_len()));
                    changes.extend(std::iter::repeat_n(0.0, s.sample_len() * change as usize));
                }
            }
        }
        values.extend_from_slice(&changes);
    }
    (c * (1 + change as usize), values)
}

/// One input of a batch: full shape with the batch first, values, and the
/// `[B, L]` mask of variable-length inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchInput {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
    pub mask: Option<Vec<f32>>,
    /// `[B * L]` sample keys (None at padding), where every sample has them.
    pub keys: Option<Vec<Option<u64>>>,
}

/// Samples stacked along a leading batch dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatch {
    pub size: usize,
    pub inputs: Vec<BatchInput>,
    /// `labels[head][sample]` (empty for unlabelled samples).
    pub labels: Vec<Vec<usize>>,
}

/// Stacks samples, padding variable-length inputs at the end (zeros) to the
/// longest of the batch.
pub fn collate(task: &TaskSpec, samples: Vec<Sample>) -> Result<HostBatch, BatchError> {
    let size = samples.len();
    let mut inputs = Vec::with_capacity(task.inputs.len());
    for (k, spec) in task.inputs.iter().enumerate() {
        let shapes: Vec<&Vec<usize>> = samples.iter().map(|s| &s.inputs[k].shape).collect();
        let Some(first) = shapes.first() else {
            continue;
        };
        let rest = &first[1..];
        if shapes
            .iter()
            .any(|s| s.len() != first.len() || &s[1..] != rest)
        {
            return Err(BatchError::Shape {
                input: spec.name.clone(),
                message: format!(
                    "samples of one batch differ beyond their length: {:?} and others",
                    first
                ),
            });
        }
        let variable = spec.variable_length();
        let longest = shapes.iter().map(|s| s[0]).max().unwrap_or(0);
        if !variable && shapes.iter().any(|s| s[0] != longest) {
            return Err(BatchError::Shape {
                input: spec.name.clone(),
                message: "fixed-length samples differ in length".into(),
            });
        }
        let step: usize = rest.iter().product();
        let mut values = Vec::with_capacity(size * longest * step);
        let mut mask = Vec::with_capacity(size * longest);
        let keyed = samples.iter().all(|s| s.inputs[k].keys.is_some());
        let mut keys = Vec::with_capacity(if keyed { size * longest } else { 0 });
        for s in &samples {
            let x = &s.inputs[k];
            values.extend_from_slice(&x.values);
            values.extend(std::iter::repeat_n(0.0, (longest - x.shape[0]) * step));
            mask.extend((0..longest).map(|i| (i < x.shape[0]) as u8 as f32));
            if let (true, Some(own)) = (keyed, &x.keys) {
                keys.extend(own.iter().map(|&key| Some(key)));
                keys.extend(std::iter::repeat_n(None, longest - own.len()));
            }
        }
        let mut shape = vec![size, longest];
        shape.extend_from_slice(rest);
        inputs.push(BatchInput {
            name: spec.name.clone(),
            shape,
            values,
            mask: variable.then_some(mask),
            keys: keyed.then_some(keys),
        });
    }
    // Unlabelled samples (prediction) give a batch without labels.
    let labelled = samples.iter().all(|s| s.labels.len() == task.heads.len());
    let labels = if labelled {
        (0..task.heads.len())
            .map(|h| samples.iter().map(|s| s.labels[h]).collect())
            .collect()
    } else {
        vec![]
    };
    Ok(HostBatch {
        size,
        inputs,
        labels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use vitac_data::prep::Window;
    use vitac_data::task::{HeadSpec, LabelSource, Moment, Sampling, Scalar};
    use vitac_data::*;

    /// A hand-made episode: an 8 x 6 camera at 10 Hz whose pixel values are
    /// the frame index, and a 3-sensor force array at 20 Hz whose sensor j
    /// reads 10 * j + sample index.
    fn toy() -> Episode {
        let cam_t: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        let mut px = Vec::new();
        for i in 0..20u8 {
            px.extend(std::iter::repeat_n(i, 6 * 8 * 3));
        }
        let fa_t: Vec<f64> = (0..40).map(|i| 0.025 + i as f64 * 0.05).collect();
        let fa: Vec<f32> = (0..40)
            .flat_map(|i| (0..3).map(move |j| (10 * j + i) as f32))
            .collect();
        let stream = |name: &str, kind, shape: Vec<usize>, t, data| Stream {
            info: StreamInfo {
                name: name.into(),
                kind,
                sensor: "test".into(),
                rate_hz: 10.0,
                sample_shape: shape,
                units: None,
                calibration: None,
            },
            t,
            data,
        };
        Episode {
            id: "toy".into(),
            object: ObjectInfo {
                name: "cube".into(),
                class_id: 1,
                material: "foam".into(),
                hardness: Some(Hardness::Soft),
                shape: "box".into(),
            },
            force: ForceParams {
                force_threshold_n: Some(6.0),
                gripper_width_mm: Some(40.0),
            },
            labels: Labels {
                outcome: Some(Outcome::Success),
                ..Default::default()
            },
            phases: vec![
                PhaseMarker::new(Phase::BeforeGrasp, 0.0, 0.5),
                PhaseMarker::new(Phase::Grasp, 0.5, 1.2),
                PhaseMarker::new(Phase::Lift, 1.2, 2.0),
            ],
            streams: vec![
                stream(
                    "camera",
                    StreamKind::Rgb,
                    vec![6, 8, 3],
                    cam_t,
                    StreamData::Frames(px),
                ),
                stream(
                    "fsr",
                    StreamKind::ForceArray,
                    vec![3],
                    fa_t,
                    StreamData::Array(fa),
                ),
            ],
            hidden: Default::default(),
        }
    }

    /// A stacked series on the camera's clock: at frame f (t = 0.1 f), the
    /// 2 most recent force samples at or before it (sample i at 0.025 +
    /// 0.05 i holds i, 10 + i, 20 + i), the first repeated before it starts.
    #[test]
    fn stacked_series_take_the_samples_up_to_each_frame() {
        let ep = toy();
        let task = TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::All,
            },
            inputs: vec![
                InputSpec::new(
                    "vision",
                    InputKind::Clip {
                        streams: StreamSel::kind(StreamKind::Rgb),
                        length: Length::Fixed(20),
                        size: (4, 3),
                        clock: Clock::Own,
                    },
                ),
                InputSpec::new(
                    "tactile",
                    InputKind::Stacked {
                        streams: StreamSel::kind(StreamKind::ForceArray),
                        follow: "vision".into(),
                        per_step: 2,
                        length: Length::Fixed(20),
                        normalise: false,
                        change: false,
                    },
                ),
            ],
            heads: vec![HeadSpec::new("outcome", LabelSource::Outcome)],
        };
        task.validate().unwrap();
        let span = task.sampling.spans(&ep)[0];
        let s = make_sample(&ep, &task, span, &Normalisation::new(), None).unwrap();
        let x = &s.inputs[1];
        assert_eq!(x.shape, vec![20, 6]);
        let row = |f: usize| x.values[f * 6..(f + 1) * 6].to_vec();
        // t = 0: no sample yet, the first twice; t = 0.1: samples 0 and 1.
        assert_eq!(row(0), vec![0.0, 10.0, 20.0, 0.0, 10.0, 20.0]);
        assert_eq!(row(1), vec![0.0, 10.0, 20.0, 1.0, 11.0, 21.0]);
        // t = 1.7: samples with 0.025 + 0.05 i <= 1.7 end at i = 33.
        assert_eq!(row(17), vec![32.0, 42.0, 52.0, 33.0, 43.0, 53.0]);
        // With changes, each stacked sample is followed by its change since
        // the sample before it (0 for the recording's first).
        let mut changing = task.clone();
        if let InputKind::Stacked { change, .. } = &mut changing.inputs[1].kind {
            *change = true;
        }
        let s = make_sample(&ep, &changing, span, &Normalisation::new(), None).unwrap();
        let x = &s.inputs[1];
        assert_eq!(x.shape, vec![20, 12]);
        let row = |f: usize| x.values[f * 12..(f + 1) * 12].to_vec();
        let (first, step) = ([0.0, 10.0, 20.0], [1.0, 1.0, 1.0]);
        assert_eq!(row(0), [first, [0.0; 3], first, [0.0; 3]].concat());
        assert_eq!(row(1), [first, [0.0; 3], [1.0, 11.0, 21.0], step].concat());
        assert_eq!(
            row(17),
            [[32.0, 42.0, 52.0], step, [33.0, 43.0, 53.0], step].concat()
        );
        // A stacked series must follow a clip of its own length.
        let mut bad = task.clone();
        if let InputKind::Stacked { length, .. } = &mut bad.inputs[1].kind {
            *length = Length::Fixed(5);
        }
        assert!(bad.validate().unwrap_err().contains("same length"));
    }

    #[test]
    fn clips_without_augmentation_carry_one_key_per_frame() {
        let ep = toy();
        let clip = |length: usize| TaskSpec {
            sampling: Sampling::Windows {
                within: Window::All,
                length_s: 0.5,
                stride_s: 0.1,
                reach_back: false,
            },
            inputs: vec![InputSpec::new(
                "vision",
                InputKind::Clip {
                    streams: StreamSel::kind(StreamKind::Rgb),
                    length: Length::Fixed(length),
                    size: (4, 3),
                    clock: Clock::Own,
                },
            )],
            heads: vec![HeadSpec::new("outcome", LabelSource::Outcome)],
        };
        let task = clip(5);
        let spans = task.sampling.spans(&ep);
        let read = |span, aug| make_sample(&ep, &task, span, &Normalisation::new(), aug).unwrap();
        let (a, b) = (read(spans[5], None), read(spans[6], None));
        // The toy camera's pixels are the frame index: a step's frame is its first value.
        let steps = |s: &Sample| -> Vec<(u64, u32)> {
            let x = &s.inputs[0];
            let step = x.values.len() / x.shape[0];
            let keys = x.keys.clone().unwrap();
            (0..x.shape[0])
                .map(|k| (keys[k], (x.values[k * step] * 255.0).round() as u32))
                .collect()
        };
        let (a, b) = (steps(&a), steps(&b));
        let mut shared = 0;
        for &(ka, fa) in &a {
            for &(kb, fb) in &b {
                assert_eq!(
                    ka == kb,
                    fa == fb,
                    "equal keys exactly where the frames are equal"
                );
                shared += (fa == fb) as usize;
            }
        }
        assert!(
            shared >= 3,
            "windows a stride apart share frames: {a:?} {b:?}"
        );
        // Augmented frames are the sample's own: no keys.
        let aug = SampleAugment {
            clip: ClipAugment::identity(),
            series: SeriesAugment::identity(),
        };
        assert_eq!(read(spans[5], Some(&aug)).inputs[0].keys, None);
    }

    /// VTN's filtering inside a series image: the last 5 force-array rows
    /// (35..40) with a spike of 999 at row 37 of sensor 0. No two templates
    /// of any column match (r = 0.25 x std is below every step), so each
    /// column's entropy is the cap ln(3) and its window ceil(3 ln 3) = 4 ->
    /// 5, shrinking at the ends: row 1 is the median of 35, 36, 999 (36),
    /// row 2 of all five (38), row 3 of 999, 38, 39 (39). The ramps of the
    /// other sensors, symmetric about each sample, stay as they are.
    #[test]
    fn a_filtered_series_image_loses_its_spike_and_keeps_its_ramps() {
        let mut ep = toy();
        let fsr = ep
            .streams
            .iter_mut()
            .find(|s| s.info.name == "fsr")
            .unwrap();
        if let StreamData::Array(v) = &mut fsr.data {
            v[37 * 3] = 999.0;
        }
        let task = |filter| TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::All,
            },
            inputs: vec![InputSpec::new(
                "tactile_image",
                InputKind::SeriesImage {
                    streams: StreamSel::kind(StreamKind::ForceArray),
                    rows: 5,
                    normalise: false,
                    filter,
                },
            )],
            heads: vec![HeadSpec::new("outcome", LabelSource::Outcome)],
        };
        let read = |t: &TaskSpec| {
            let span = t.sampling.spans(&ep)[0];
            make_sample(&ep, t, span, &Normalisation::new(), None)
                .unwrap()
                .inputs[0]
                .values
                .clone()
        };
        let raw = read(&task(None));
        assert_eq!(raw[2 * 3], 999.0);
        let filtered = read(&task(Some(vitac_data::prep::AdaptiveMedian::default())));
        let sensor = |v: &[f32], j: usize| (0..5).map(|t| v[t * 3 + j]).collect::<Vec<_>>();
        assert_eq!(sensor(&filtered, 0), vec![35.0, 36.0, 38.0, 39.0, 39.0]);
        assert_eq!(sensor(&filtered, 1), sensor(&raw, 1));
        assert_eq!(sensor(&filtered, 2), sensor(&raw, 2));
    }

    #[test]
    fn before_during_pairs_and_series_images_have_the_documented_shapes_and_values() {
        let ep = toy();
        let task = TaskSpec {
            sampling: Sampling::PerEpisode {
                window: Window::All,
            },
            inputs: vec![
                InputSpec::new(
                    "pair",
                    InputKind::Moments {
                        streams: StreamSel::kind(StreamKind::Rgb),
                        moments: vec![Moment::BEFORE, Moment::DURING],
                        size: (4, 3),
                    },
                ),
                InputSpec::new(
                    "tactile_image",
                    InputKind::SeriesImage {
                        streams: StreamSel::kind(StreamKind::ForceArray),
                        rows: 5,
                        normalise: false,
                        filter: None,
                    },
                ),
                InputSpec::new(
                    "force",
                    InputKind::Scalars {
                        fields: vec![Scalar::ForceThreshold, Scalar::GripperWidth],
                        normalise: false,
                    },
                ),
            ],
            heads: vec![
                HeadSpec::new("outcome", LabelSource::Outcome),
                HeadSpec::new("hardness", LabelSource::Hardness),
            ],
        };
        let span = task.sampling.spans(&ep)[0];
        let s = make_sample(&ep, &task, span, &Normalisation::new(), None).unwrap();
        assert_eq!(s.labels, vec![1, 0]);
        // Before = end of before_grasp (0.5 s: camera frame 5), during = end of
        // grasp (1.2 s: frame 12); area resizing keeps a constant frame's value.
        let pair = &s.inputs[0];
        assert_eq!(pair.shape, vec![2, 3, 3, 4]);
        assert!(pair.values[..36]
            .iter()
            .all(|&v| (v - 5.0 / 255.0).abs() < 1e-6));
        assert!(pair.values[36..]
            .iter()
            .all(|&v| (v - 12.0 / 255.0).abs() < 1e-6));
        // Rows = the last 5 force-array samples (indices 35..40), columns = sensors.
        let img = &s.inputs[1];
        assert_eq!(img.shape, vec![1, 5, 3]);
        assert_eq!(&img.values[..3], &[35.0, 45.0, 55.0]);
        assert_eq!(&img.values[12..], &[39.0, 49.0, 59.0]);
        assert_eq!(s.inputs[2].values, vec![6.0, 40.0]);
        // Standardising uses the run's statistics per channel.
        let mut norm = Normalisation::new();
        norm.insert(
            "force".into(),
            ChannelStats {
                mean: vec![5.0, 30.0],
                std: vec![2.0, 5.0],
            },
        );
        let mut task_n = task.clone();
        task_n.inputs[2].kind = InputKind::Scalars {
            fields: vec![Scalar::ForceThreshold, Scalar::GripperWidth],
            normalise: true,
        };
        let s = make_sample(&ep, &task_n, span, &norm, None).unwrap();
        assert_eq!(s.inputs[2].values, vec![0.5, 2.0]);
        // A missing phase is named.
        let mut no_grasp = ep.clone();
        no_grasp.phases.retain(|p| p.phase != Phase::Grasp);
        let e = make_sample(&no_grasp, &task, span, &Normalisation::new(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("end of grasp"), "{e}");
    }

    #[test]
    fn capped_series_are_padded_and_masked_in_batches() {
        let ep = toy();
        let task = TaskSpec {
            sampling: Sampling::Windows {
                within: Window::All,
                length_s: 0.2,
                stride_s: 0.5,
                reach_back: false,
            },
            inputs: vec![InputSpec::new(
                "fsr",
                InputKind::Series {
                    streams: StreamSel::kind(StreamKind::ForceArray),
                    length: Length::UpTo(8),
                    normalise: false,
                    until: None,
                    change: false,
                },
            )],
            heads: vec![HeadSpec::new("outcome", LabelSource::Outcome)],
        };
        let refs = samples_of(&ep, 0, &task);
        // Windows end at 0.2, 0.7, 1.2, 1.7 s (the episode ends at 2.0 s).
        assert_eq!(refs.len(), 4);
        let short = make_sample(&ep, &task, (0.0, 0.06), &Normalisation::new(), None).unwrap();
        let long = make_sample(&ep, &task, refs[1].span, &Normalisation::new(), None).unwrap();
        // (0.0, 0.06]: one sample at 0.025; [0.5, 0.7]: samples at 0.525 .. 0.675 (4).
        assert_eq!(short.inputs[0].shape, vec![1, 3]);
        assert_eq!(long.inputs[0].shape, vec![4, 3]);
        let b = collate(&task, vec![short, long]).unwrap();
        assert_eq!(b.inputs[0].shape, vec![2, 4, 3]);
        assert_eq!(
            b.inputs[0].mask.as_deref(),
            Some(&[1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0][..])
        );
        assert_eq!(&b.inputs[0].values[3..12], &[0.0; 9]);
        assert_eq!(b.labels, vec![vec![1, 1]]);
    }

    #[test]
    fn window_ends_include_the_sample_stamped_there_and_per_episode_slip_is_any_slip() {
        // Samples every 0.1 s: 3 * 0.1 is 0.30000000000000004, just past a
        // window ending at 0.0 + 0.3.
        let mut ep = toy();
        let t: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        ep.streams[1] = Stream {
            t: t.clone(),
            data: StreamData::Array((0..60).map(|v| v as f32).collect()),
            ..ep.streams[1].clone()
        };
        ep.labels.slip = Some(SlipTrack {
            t: t.clone(),
            slip: t.iter().map(|&x| (x > 0.25 && x < 0.35) as u8).collect(),
        });
        let series = |sampling| TaskSpec {
            sampling,
            inputs: vec![InputSpec::new(
                "fsr",
                InputKind::Series {
                    streams: StreamSel::kind(StreamKind::ForceArray),
                    length: Length::UpTo(3),
                    normalise: false,
                    until: None,
                    change: false,
                },
            )],
            heads: vec![HeadSpec::new("slip", LabelSource::SlipAtEnd)],
        };
        let windows = series(Sampling::Windows {
            within: Window::All,
            length_s: 0.3,
            stride_s: 0.3,
            reach_back: false,
        });
        let first = samples_of(&ep, 0, &windows)[0];
        let s = make_sample(&ep, &windows, first.span, &Normalisation::new(), None).unwrap();
        // The last 3 samples up to 0.3 s: indices 1, 2, 3 (sensor 0 reads 3 i).
        assert_eq!(s.inputs[0].shape, vec![3, 3]);
        assert_eq!(s.inputs[0].values[6], 9.0);
        // Slip is flagged at 0.3 s only: the window ending there slips.
        assert_eq!(s.labels, vec![1]);
        let later = samples_of(&ep, 0, &windows)[1];
        let s = make_sample(&ep, &windows, later.span, &Normalisation::new(), None).unwrap();
        assert_eq!(s.labels, vec![0]);
        // One sample per episode: slip anywhere in the span counts.
        let whole = series(Sampling::PerEpisode {
            window: Window::All,
        });
        let span = whole.sampling.spans(&ep)[0];
        let s = make_sample(&ep, &whole, span, &Normalisation::new(), None).unwrap();
        assert_eq!(s.labels, vec![1]);
    }

    #[test]
    fn a_series_with_changes_holds_each_sample_then_its_change_since_the_one_before() {
        let mut ep = toy();
        let t: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        ep.streams[1] = Stream {
            t,
            data: StreamData::Array((0..60).map(|v| (v as f32).powi(2)).collect()),
            ..ep.streams[1].clone()
        };
        ep.labels.slip = Some(SlipTrack {
            t: vec![0.0],
            slip: vec![0],
        });
        let task = |length| TaskSpec {
            sampling: Sampling::Windows {
                within: Window::All,
                length_s: 0.3,
                stride_s: 0.3,
                reach_back: false,
            },
            inputs: vec![InputSpec::new(
                "fsr",
                InputKind::Series {
                    streams: StreamSel::kind(StreamKind::ForceArray),
                    length,
                    normalise: false,
                    until: None,
                    change: true,
                },
            )],
            heads: vec![HeadSpec::new("slip", LabelSource::SlipAtEnd)],
        };
        // Channel k of sample i reads (3 i + k)^2, so its change since sample
        // i - 1 is (3 i + k)^2 - (3 i + k - 3)^2 = 18 i + 6 k - 9.
        let read = |length| {
            let spec = task(length);
            let first = samples_of(&ep, 0, &spec)[0];
            make_sample(&ep, &spec, first.span, &Normalisation::new(), None).unwrap()
        };
        // The last 3 samples up to 0.3 s (1, 2, 3): the first's change is
        // since sample 0, outside the window.
        let s = read(Length::UpTo(3));
        assert_eq!(s.inputs[0].shape, vec![3, 6]);
        let row = |r: usize| &s.inputs[0].values[6 * r..6 * r + 6];
        assert_eq!(row(0), &[9.0, 16.0, 25.0, 9.0, 15.0, 21.0]);
        assert_eq!(row(2), &[81.0, 100.0, 121.0, 45.0, 51.0, 57.0]);
        // From the recording's first sample: no change before it.
        let s = read(Length::UpTo(4));
        assert_eq!(&s.inputs[0].values[..6], &[0.0, 1.0, 4.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            &s.inputs[0].values[6..12],
            &[9.0, 16.0, 25.0, 9.0, 15.0, 21.0]
        );
    }

    #[test]
    fn fruit_grasp_clips_come_from_the_exploration_on_the_tactile_clock() {
        use vitac_models::ModelSpec;
        let ep = vitac_sim::episode(&vitac_sim::Preset::by_name("fruit-grasp").unwrap(), 1, 0);
        let cfg = vitac_models::models::str_cmfnet::StrCmfNetConfig::small();
        let task = cfg.task();
        let span = task.sampling.spans(&ep)[0];
        let s = make_sample(&ep, &task, span, &Normalisation::new(), None).unwrap();
        assert_eq!(s.inputs[0].shape, vec![8, 3, 75, 100]);
        assert_eq!(s.inputs[1].shape, vec![8, 3, 60, 80]);
        assert_eq!(s.labels, vec![ep.labels.grasp_state.unwrap().index()]);
        assert!(s.inputs[..2]
            .iter()
            .flat_map(|i| &i.values)
            .all(|v| (0.0..=1.0).contains(v)));
        // Asking for more frames than the exploration recorded is a clear error.
        let long = vitac_models::models::str_cmfnet::StrCmfNetConfig { frames: 20, ..cfg };
        let e = make_sample(&ep, &long.task(), span, &Normalisation::new(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("T = 20") && e.contains("tactile"), "{e}");
        let mat = vitac_sim::episode(&vitac_sim::Preset::by_name("material").unwrap(), 1, 0);
        let e = make_sample(&mat, &task, (0.0, 1.0), &Normalisation::new(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("grasp_state"), "{e}");
    }
}
