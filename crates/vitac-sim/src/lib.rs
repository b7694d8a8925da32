//! vitac-sim: a physics-grounded visual-tactile grasp simulator.
//!
//! Labels come from contact mechanics ([`contact`], [`grasp`]); every sensor
//! renders the same physical state ([`sensors`]); named presets mirror the
//! published setups ([`presets`]). [`simulate`] makes episodes in memory,
//! [`simulate_to_disk`] writes a dataset in the vitac format. Both are
//! deterministic in (preset, seed, count), whatever the thread count.

pub mod contact;
pub mod generate;
pub mod grasp;
pub mod objects;
pub mod presets;
pub mod sensors;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;
use vitac_data::{
    DataError, Dataset, DatasetInfo, DatasetWriter, Episode, Provenance, FORMAT_VERSION,
};

pub use generate::{episode, episode_with, Frames};
pub use presets::{Preset, UnknownPreset};

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Preset(#[from] UnknownPreset),
    #[error(transparent)]
    Data(#[from] DataError),
}

/// The episode index that stands in for episode `index` of a `count`-episode
/// set in `epoch` of online training: past every index of the set and of
/// the earlier epochs, of the same object (episode `i` grasps object
/// `i mod objects`), so fresh episodes never repeat a fixed one and
/// object-based splits keep their objects.
pub fn online_index(preset: &Preset, count: usize, epoch: u64, index: usize) -> usize {
    let objects = preset.objects.len().max(1);
    let stride = count.div_ceil(objects) * objects;
    index + epoch as usize * stride
}

/// Simulates `count` episodes in memory, in parallel; `progress` is called once per episode.
pub fn simulate(
    preset: &Preset,
    count: usize,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Vec<Episode> {
    (0..count)
        .into_par_iter()
        .map(|i| {
            let ep = generate::episode(preset, seed, i);
            progress();
            ep
        })
        .collect()
}

/// The `dataset.json` content for episodes `ids` of `preset`.
pub fn dataset_info(preset: &Preset, seed: u64, ids: Vec<String>) -> DatasetInfo {
    let mut sensors = Vec::new();
    // Stream metadata comes from a real episode so it cannot drift from what is written.
    for s in generate::episode(preset, seed, 0).streams {
        sensors.push(s.info);
    }
    let mut notes = std::collections::BTreeMap::new();
    notes.insert("summary".to_string(), preset.summary.to_string());
    DatasetInfo {
        format_version: FORMAT_VERSION,
        name: preset.name.to_string(),
        classes: preset.class_names(),
        sensors,
        tasks: preset.tasks.iter().map(|s| s.to_string()).collect(),
        episodes: ids,
        provenance: Provenance {
            generator: format!("vitac-sim {}", env!("CARGO_PKG_VERSION")),
            preset: Some(preset.name.to_string()),
            seed: Some(seed),
            notes,
        },
    }
}

/// Simulates `count` episodes into a dataset folder `out` (which must not hold one).
/// Each episode is written atomically as soon as it is made; `dataset.json` last.
pub fn simulate_to_disk(
    preset: &Preset,
    count: usize,
    seed: u64,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<Dataset, SimError> {
    let writer = DatasetWriter::create(out)?;
    let n_classes = preset.objects.len();
    let failed = AtomicBool::new(false);
    (0..count).into_par_iter().try_for_each(|i| {
        if failed.load(Ordering::Relaxed) {
            return Ok(());
        }
        let ep = generate::episode(preset, seed, i);
        let r = writer.write_episode(&ep, n_classes);
        if r.is_err() {
            failed.store(true, Ordering::Relaxed);
        }
        progress();
        r
    })?;
    let ids = (0..count).map(generate::episode_id).collect();
    Ok(writer.finish(&dataset_info(preset, seed, ids))?)
}
