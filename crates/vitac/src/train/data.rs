//! Where episodes come from (memory or a dataset folder) and the loader that
//! prepares batches on other threads while the model trains.

use std::borrow::Cow;
use std::sync::mpsc;

use rayon::prelude::*;
use vitac_data::prep::{Augment, ClipAugment};
use vitac_data::rng::Rng;
use vitac_data::{Dataset, Episode};

use crate::batch::{collate, make_sample, ClipTask, HostBatch};
use crate::train::TrainError;

/// Episodes for training and evaluation.
pub enum Source {
    Memory {
        name: String,
        classes: Vec<String>,
        episodes: Vec<Episode>,
    },
    Disk(Dataset),
}

impl Source {
    pub fn len(&self) -> usize {
        match self {
            Source::Memory { episodes, .. } => episodes.len(),
            Source::Disk(d) => d.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn name(&self) -> String {
        match self {
            Source::Memory { name, .. } => name.clone(),
            Source::Disk(d) => d.root().display().to_string(),
        }
    }
    pub fn classes(&self) -> Vec<String> {
        match self {
            Source::Memory { classes, .. } => classes.clone(),
            Source::Disk(d) => d.info.classes.clone(),
        }
    }
    /// Episode `i` without its samples where that is cheaper (labels, force
    /// parameters, object, phases): a folder reads only `meta.json`.
    pub fn meta(&self, i: usize) -> Result<Cow<'_, Episode>, TrainError> {
        match self {
            Source::Memory { .. } => self.get(i),
            Source::Disk(d) => {
                let id = d.info.episodes.get(i).ok_or(TrainError::Index(i))?;
                let h = d.header(id)?;
                Ok(Cow::Owned(Episode {
                    id: h.id,
                    object: h.object,
                    force: h.force,
                    labels: h.labels,
                    phases: h.phases,
                    streams: vec![],
                    hidden: h.hidden,
                }))
            }
        }
    }

    pub fn get(&self, i: usize) -> Result<Cow<'_, Episode>, TrainError> {
        match self {
            Source::Memory { episodes, .. } => episodes
                .get(i)
                .map(Cow::Borrowed)
                .ok_or(TrainError::Index(i)),
            Source::Disk(d) => Ok(Cow::Owned(d.load_index(i)?)),
        }
    }
}

/// Prepares the batches of `order` (chunks of `batch`) on a background thread,
/// samples in parallel, two batches ahead, and hands them to `consume` in order.
/// Augmentation of sample `i` in epoch `epoch` is drawn from (seed, epoch, i).
#[allow(clippy::too_many_arguments)]
pub fn for_each_batch<F>(
    source: &Source,
    task: &ClipTask,
    order: &[usize],
    batch: usize,
    augment: Option<&Augment>,
    seed: u64,
    epoch: u64,
    mut consume: F,
) -> Result<(), TrainError>
where
    F: FnMut(HostBatch) -> Result<(), TrainError>,
{
    let chunks: Vec<&[usize]> = order.chunks(batch.max(1)).collect();
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::sync_channel::<Result<HostBatch, TrainError>>(2);
        let producer = scope.spawn(move || {
            for chunk in chunks {
                let samples: Result<Vec<_>, TrainError> = chunk
                    .par_iter()
                    .map(|&i| {
                        let ep = source.get(i)?;
                        let aug = augment.map(|a| {
                            ClipAugment::draw(a, &mut Rng::stream(seed, &[0xA06, epoch, i as u64]))
                        });
                        Ok(make_sample(&ep, task, aug.as_ref())?)
                    })
                    .collect();
                if tx.send(samples.map(collate)).is_err() {
                    return;
                }
            }
        });
        let mut result = Ok(());
        for b in rx.iter() {
            match b.and_then(&mut consume) {
                Ok(()) => {}
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        drop(rx);
        let _ = producer.join();
        result
    })
}
