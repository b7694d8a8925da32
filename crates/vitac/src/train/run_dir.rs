//! The run folder: the one place its file names are written down, and the
//! JSON / atomic-write helpers every part of the engine uses.

use std::path::{Path, PathBuf};

use serde::{de::DeserializeOwned, Serialize};

use super::TrainError;

/// The files of one run folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        RunDir { root: root.into() }
    }
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `config.json`: the [`TrainConfig`](super::TrainConfig).
    pub fn config(&self) -> PathBuf {
        self.root.join("config.json")
    }
    /// `split.json`: episode indices of train / val / test.
    pub fn split(&self) -> PathBuf {
        self.root.join("split.json")
    }
    /// `facts.json`: the [`DataFacts`](vitac_models::DataFacts) the model was
    /// fitted to (input shapes, classes a head), so tools that feed the model
    /// without its data (an export's probe) give it inputs of its own shapes.
    pub fn facts(&self) -> PathBuf {
        self.root.join("facts.json")
    }
    /// `metrics.jsonl`: one epoch record a line.
    pub fn metrics_log(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// `checkpoints/best` or `checkpoints/last`.
    pub fn checkpoint(&self, which: &str) -> PathBuf {
        self.checkpoints().join(which)
    }
    pub fn best(&self) -> PathBuf {
        self.checkpoint("best")
    }
    pub fn last(&self) -> PathBuf {
        self.checkpoint("last")
    }
    /// `test_metrics.json`: per-head metrics of the best checkpoint on the test part.
    pub fn test_metrics(&self) -> PathBuf {
        self.root.join("test_metrics.json")
    }
    /// `test_predictions.json`: the best checkpoint's prediction of every
    /// test sample ([`SamplePredictions`](super::predict::SamplePredictions)).
    pub fn test_predictions(&self) -> PathBuf {
        self.root.join("test_predictions.json")
    }
    pub fn report(&self) -> PathBuf {
        self.root.join("report.md")
    }
    pub const LEARNING_CURVES: &'static str = "learning_curves.png";
    pub fn learning_curves(&self) -> PathBuf {
        self.root.join(Self::LEARNING_CURVES)
    }
    /// The confusion matrix of a head (`confusion.png` for a single-head task).
    pub fn confusion_name(head: &str, heads: usize) -> String {
        if heads > 1 {
            format!("confusion-{head}.png")
        } else {
            "confusion.png".into()
        }
    }
    /// The per-object accuracy chart of a head (`per_object.png` for a single-head task).
    pub fn per_object_name(head: &str, heads: usize) -> String {
        if heads > 1 {
            format!("per_object-{head}.png")
        } else {
            "per_object.png".into()
        }
    }
    pub fn confusion(&self, head: &str, heads: usize) -> PathBuf {
        self.root.join(Self::confusion_name(head, heads))
    }
    /// Whether a run has finished an epoch here (a start that failed before
    /// its first checkpoint left nothing to keep, and may start again); a
    /// crash inside a checkpoint's swap leaves only its previous copy, which
    /// `checkpoint::load` falls back to.
    pub fn holds_run(&self) -> bool {
        let previous = super::checkpoint::previous_copy(&self.checkpoints(), "last");
        self.config().exists() && (self.last().exists() || previous.exists())
    }
    pub fn read_config(&self) -> Result<super::TrainConfig, TrainError> {
        read_json(&self.config())
    }
    pub fn read_split(&self) -> Result<super::RunSplit, TrainError> {
        read_json(&self.split())
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| TrainError::file(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::file(path, e))
}

pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| TrainError::file(path, e))?;
    write_atomic(path, text.as_bytes())
}

pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::file(path, e))?;
    serde_json::from_str(&text).map_err(|e| TrainError::file(path, e))
}
