//! Batching episodes into model inputs for a task, on the host: pick the
//! label, put the streams on one time grid, resize, normalise and (in
//! training only) augment. Models see [`HostBatch`]es; turning them into
//! tensors is the engine's last step, so this module is backend-free.

use vitac_data::prep::{self, ClipAugment, Window};
use vitac_data::{Episode, StreamKind};

/// Which label a task predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelKind {
    /// Slip / safe / over-force (3 classes).
    GraspState,
    /// Failure / success (2 classes).
    Outcome,
    /// Object class (as many classes as the dataset has).
    ObjectClass,
    /// Soft / medium / hard (3 classes).
    Hardness,
}

impl LabelKind {
    pub fn name(self) -> &'static str {
        match self {
            LabelKind::GraspState => "grasp_state",
            LabelKind::Outcome => "outcome",
            LabelKind::ObjectClass => "object_class",
            LabelKind::Hardness => "hardness",
        }
    }
    /// Class names, given the dataset's object classes.
    pub fn class_names(self, object_classes: &[String]) -> Vec<String> {
        match self {
            LabelKind::GraspState => vec!["slip".into(), "safe".into(), "over_force".into()],
            LabelKind::Outcome => vec!["failure".into(), "success".into()],
            LabelKind::ObjectClass => object_classes.to_vec(),
            LabelKind::Hardness => vec!["soft".into(), "medium".into(), "hard".into()],
        }
    }
    fn of(self, ep: &Episode) -> Option<usize> {
        match self {
            LabelKind::GraspState => ep.labels.grasp_state.map(|g| g.index()),
            LabelKind::Outcome => ep.labels.outcome.map(|o| o.index()),
            LabelKind::ObjectClass => Some(ep.object.class_id as usize),
            LabelKind::Hardness => Some(ep.object.hardness.index()),
        }
    }
}

/// The inputs a clip model reads (the model's config decides these).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClipTask {
    pub label: LabelKind,
    /// `exploration` (STR-CMFNet's default) or `through-lift`.
    pub window: WindowName,
    /// Frames per clip, T.
    pub frames: usize,
    /// Camera frame size (width, height), or None if the model has no vision stream.
    pub vision: Option<(usize, usize)>,
    /// Tactile frame size (width, height), or None.
    pub tactile: Option<(usize, usize)>,
    /// Force parameters fed to the head: 1 (threshold) or 2 (threshold, gripper width).
    pub force_params: usize,
}

/// Serialisable window names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WindowName {
    Exploration,
    ThroughLift,
}

impl WindowName {
    pub fn window(self) -> Window {
        match self {
            WindowName::Exploration => Window::Exploration,
            WindowName::ThroughLift => Window::ThroughLift,
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "exploration" => Some(WindowName::Exploration),
            "through-lift" => Some(WindowName::ThroughLift),
            _ => None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    #[error("episode {id}: no {label} label (this dataset's preset does not record it)")]
    MissingLabel { id: String, label: &'static str },
    #[error("episode {id}: no {kind} stream")]
    MissingStream { id: String, kind: &'static str },
    #[error("episode {id}: no {window} phases to read a clip from")]
    MissingWindow { id: String, window: &'static str },
    #[error("episode {id}: the {window} window holds {found} {stream} frames, the model reads T = {want}")]
    TooFewFrames {
        id: String,
        window: &'static str,
        stream: &'static str,
        found: usize,
        want: usize,
    },
}

/// One prepared example.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// `[T, 3, H, W]` in [0, 1] (empty if no vision).
    pub vision: Vec<f32>,
    /// `[T, 3, H, W]` in [0, 1] (empty if no tactile).
    pub tactile: Vec<f32>,
    /// Raw force parameters: N, mm.
    pub force: Vec<f32>,
    pub label: usize,
}

/// The label of `ep` for `label`, or an error naming the episode.
pub fn label_of(ep: &Episode, label: LabelKind) -> Result<usize, BatchError> {
    label.of(ep).ok_or_else(|| BatchError::MissingLabel {
        id: ep.id.clone(),
        label: label.name(),
    })
}

/// Prepares one example; `aug` is Some only in training.
pub fn make_sample(
    ep: &Episode,
    task: &ClipTask,
    aug: Option<&ClipAugment>,
) -> Result<Sample, BatchError> {
    let label = label_of(ep, task.label)?;
    let window = task.window.window();
    let span = prep::window_of(ep, window).ok_or_else(|| BatchError::MissingWindow {
        id: ep.id.clone(),
        window: window.name(),
    })?;
    let stream = |kind: StreamKind, name: &'static str| {
        ep.stream_of(kind).ok_or_else(|| BatchError::MissingStream {
            id: ep.id.clone(),
            kind: name,
        })
    };
    // The time grid: T samples on the tactile clock (the slower, and the one the
    // rectification pairs with), the camera frame nearest each.
    let (clock, clock_name) = if task.tactile.is_some() {
        (
            stream(StreamKind::TactileImage, "tactile image")?,
            "tactile",
        )
    } else {
        (stream(StreamKind::Rgb, "camera")?, "camera")
    };
    let idx =
        prep::clip_indices(clock, span, task.frames).ok_or_else(|| BatchError::TooFewFrames {
            id: ep.id.clone(),
            window: window.name(),
            stream: clock_name,
            found: clock
                .t
                .iter()
                .filter(|&&t| t >= span.0 && t < span.1)
                .count(),
            want: task.frames,
        })?;
    let times: Vec<f64> = idx.iter().map(|&i| clock.t[i]).collect();
    let frames = |kind: StreamKind,
                  name: &'static str,
                  size: (usize, usize)|
     -> Result<Vec<f32>, BatchError> {
        let s = stream(kind, name)?;
        let ix = if kind == clock.info.kind {
            idx.clone()
        } else {
            prep::nearest_indices(s, &times).ok_or_else(|| BatchError::MissingStream {
                id: ep.id.clone(),
                kind: name,
            })?
        };
        let (h, w) = (s.info.sample_shape[0], s.info.sample_shape[1]);
        let mut out = Vec::with_capacity(ix.len() * 3 * size.0 * size.1);
        for i in ix {
            let f = s.frame(i).ok_or_else(|| BatchError::MissingStream {
                id: ep.id.clone(),
                kind: name,
            })?;
            let r = prep::resize_rgb(f, w, h, size.0, size.1);
            prep::to_chw(&r, size.0, size.1, &mut out);
        }
        Ok(out)
    };
    let mut vision = match task.vision {
        Some(size) => frames(StreamKind::Rgb, "camera", size)?,
        None => vec![],
    };
    let mut tactile = match task.tactile {
        Some(size) => frames(StreamKind::TactileImage, "tactile image", size)?,
        None => vec![],
    };
    if let Some(a) = aug {
        if let Some((w, h)) = task.vision {
            a.camera(&mut vision, w, h);
        }
        if let Some((w, h)) = task.tactile {
            a.tactile(&mut tactile, w, h);
        }
    }
    let mut force = vec![ep.force.force_threshold_n as f32];
    if task.force_params > 1 {
        force.push(ep.force.gripper_width_mm.unwrap_or(0.0) as f32);
    }
    Ok(Sample {
        vision,
        tactile,
        force,
        label,
    })
}

/// Samples stacked along a leading batch dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatch {
    pub size: usize,
    /// `[B, T, 3, H, W]`.
    pub vision: Vec<f32>,
    pub tactile: Vec<f32>,
    /// `[B, P]`.
    pub force: Vec<f32>,
    pub labels: Vec<usize>,
}

/// Stacks samples.
pub fn collate(samples: Vec<Sample>) -> HostBatch {
    let size = samples.len();
    let mut b = HostBatch {
        size,
        vision: vec![],
        tactile: vec![],
        force: vec![],
        labels: vec![],
    };
    for s in samples {
        b.vision.extend_from_slice(&s.vision);
        b.tactile.extend_from_slice(&s.tactile);
        b.force.extend_from_slice(&s.force);
        b.labels.push(s.label);
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use vitac_sim::Preset;

    fn task() -> ClipTask {
        ClipTask {
            label: LabelKind::GraspState,
            window: WindowName::Exploration,
            frames: 8,
            vision: Some((80, 60)),
            tactile: Some((100, 75)),
            force_params: 1,
        }
    }

    #[test]
    fn fruit_grasp_clips_come_from_the_exploration_on_the_tactile_clock() {
        let ep = vitac_sim::episode(&Preset::by_name("fruit-grasp").unwrap(), 1, 0);
        let s = make_sample(&ep, &task(), None).unwrap();
        assert_eq!(s.vision.len(), 8 * 3 * 60 * 80);
        assert_eq!(s.tactile.len(), 8 * 3 * 75 * 100);
        assert_eq!(s.label, ep.labels.grasp_state.unwrap().index());
        assert!(s
            .vision
            .iter()
            .chain(&s.tactile)
            .all(|v| (0.0..=1.0).contains(v)));
        // Asking for more frames than the exploration recorded is a clear error.
        let e = make_sample(
            &ep,
            &ClipTask {
                frames: 20,
                ..task()
            },
            None,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("T = 20") && e.contains("exploration"), "{e}");
        let mat = vitac_sim::episode(&Preset::by_name("material").unwrap(), 1, 0);
        let e = make_sample(&mat, &task(), None).unwrap_err().to_string();
        assert!(e.contains("grasp_state"), "{e}");
    }
}
