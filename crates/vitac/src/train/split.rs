//! The run's split over episodes (never over windows), and the samples of
//! each part.

use serde::{Deserialize, Serialize};
use vitac_data::split;
use vitac_data::task::TaskSpec;

use super::{Source, SplitKind, TrainConfig, TrainError};
use crate::batch::{samples_of, BatchError, SampleRef};

/// Train / val / test episode indices of a run (`split.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSplit {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub test: Vec<usize>,
}

/// The split of a run, as its config asks.
pub fn make_split(cfg: &TrainConfig, source: &Source) -> Result<RunSplit, TrainError> {
    let task = cfg.model.task();
    let n = source.len();
    let seed = cfg.split_seed.unwrap_or(cfg.seed);
    let s =
        match &cfg.split {
            SplitKind::Stratified { head, val, test } => {
                let h = match head {
                    Some(name) => task.head_index(name).ok_or_else(|| {
                        TrainError::Invalid(format!(
                            "the split names head {name:?}, the model has none"
                        ))
                    })?,
                    None => 0,
                };
                let label = &task.heads[h].label;
                let mut y = Vec::with_capacity(n);
                for i in 0..n {
                    let ep = match label.reads_samples() {
                        true => source.get(i)?,
                        false => source.meta(i)?,
                    };
                    let span = task
                        .sampling
                        .episode_span(&ep)
                        .unwrap_or((0.0, f64::INFINITY));
                    y.push(label.episode_label(&ep, span).ok_or_else(|| {
                        BatchError::MissingLabel {
                            id: ep.id.clone(),
                            label: label.name(),
                        }
                    })?);
                }
                split::stratified(&y, *val, *test, seed)
            }
            SplitKind::HeldOutObjects {
                val_objects,
                test_objects,
            } => split::held_out_objects(&objects(source)?, *val_objects, *test_objects, seed),
            SplitKind::WithinObject { val, test } => {
                split::within_object(&objects(source)?, *val, *test, seed)
            }
        };
    if s.train.is_empty() || s.val.is_empty() || s.test.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{n} episodes are too few for non-empty train / val / test parts under {:?}",
            cfg.split
        )));
    }
    Ok(RunSplit {
        train: s.train,
        val: s.val,
        test: s.test,
    })
}

fn objects(source: &Source) -> Result<Vec<String>, TrainError> {
    (0..source.len())
        .map(|i| Ok(source.meta(i)?.object.name.clone()))
        .collect()
}

/// The samples of `episodes` under `task`, episode by episode, in time order.
/// Per-episode tasks need every episode to have its window; windowed tasks
/// skip episodes too short for one window.
pub fn samples(
    source: &Source,
    task: &TaskSpec,
    episodes: &[usize],
) -> Result<Vec<SampleRef>, TrainError> {
    let mut out = Vec::with_capacity(episodes.len());
    for &i in episodes {
        let ep = source.meta(i)?;
        let refs = samples_of(&ep, i, task);
        if refs.is_empty() && matches!(task.sampling, vitac_data::task::Sampling::PerEpisode { .. })
        {
            return Err(BatchError::MissingWindow {
                id: ep.id.clone(),
                window: task.sampling.window().name(),
            }
            .into());
        }
        out.extend(refs);
    }
    if out.is_empty() && !episodes.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{} episodes give no sample under {:?}",
            episodes.len(),
            task.sampling
        )));
    }
    Ok(out)
}
