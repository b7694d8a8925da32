//! Simulation entry points of the CLI, and the simulator benchmark.

use std::path::Path;
use std::time::Instant;

use vitac_sim::{Preset, SimError};

use crate::progress;

/// Simulates `count` episodes of `preset` into `out`, with a progress bar.
pub fn simulate_dataset(
    preset: &str,
    count: usize,
    seed: u64,
    out: &Path,
    quiet: bool,
) -> Result<vitac_data::Dataset, SimError> {
    let preset = Preset::by_name(preset)?;
    let pb = progress::bar(count as u64, "simulate", quiet);
    let ds = vitac_sim::simulate_to_disk(&preset, count, seed, out, &|| pb.inc(1))?;
    pb.finish_and_clear();
    Ok(ds)
}

/// Episodes per second of one preset, in memory and to disk.
#[derive(Debug, Clone)]
pub struct SimBench {
    pub preset: String,
    pub episodes: usize,
    pub threads: usize,
    pub in_memory_eps: f64,
    pub to_disk_eps: f64,
    pub bytes_per_episode: f64,
    /// Frames (images) per episode, summed over streams.
    pub frames_per_episode: f64,
}

impl std::fmt::Display for SimBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "preset            {}", self.preset)?;
        writeln!(
            f,
            "episodes          {} ({} threads)",
            self.episodes, self.threads
        )?;
        writeln!(f, "frames/episode    {:.1}", self.frames_per_episode)?;
        writeln!(f, "in memory         {:.1} episodes/s", self.in_memory_eps)?;
        writeln!(f, "to disk           {:.1} episodes/s", self.to_disk_eps)?;
        write!(
            f,
            "disk              {:.0} kB/episode ({:.0} MB per 600 episodes)",
            self.bytes_per_episode / 1e3,
            self.bytes_per_episode * 600.0 / 1e6
        )
    }
}

fn dir_size(p: &Path) -> u64 {
    let mut total = 0;
    if let Ok(rd) = std::fs::read_dir(p) {
        for e in rd.flatten() {
            let path = e.path();
            total += if path.is_dir() {
                dir_size(&path)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            };
        }
    }
    total
}

/// Measures generation speed of `preset` over `count` episodes.
pub fn bench_simulate(
    preset: &str,
    count: usize,
    seed: u64,
    scratch: &Path,
) -> Result<SimBench, SimError> {
    let p = Preset::by_name(preset)?;
    let start = Instant::now();
    let eps = vitac_sim::simulate(&p, count, seed, &|| {});
    let mem = start.elapsed().as_secs_f64();
    let frames: usize = eps
        .iter()
        .map(|e| {
            e.streams
                .iter()
                .filter(|s| s.info.kind.is_image())
                .map(|s| s.len())
                .sum::<usize>()
        })
        .sum();
    drop(eps);
    let out = scratch.join(format!("bench-{preset}-{seed}"));
    let _ = std::fs::remove_dir_all(&out);
    let start = Instant::now();
    vitac_sim::simulate_to_disk(&p, count, seed, &out, &|| {})?;
    let disk = start.elapsed().as_secs_f64();
    let bytes = dir_size(&out);
    let _ = std::fs::remove_dir_all(&out);
    Ok(SimBench {
        preset: preset.to_string(),
        episodes: count,
        threads: rayon::current_num_threads(),
        in_memory_eps: count as f64 / mem,
        to_disk_eps: count as f64 / disk,
        bytes_per_episode: bytes as f64 / count.max(1) as f64,
        frames_per_episode: frames as f64 / count.max(1) as f64,
    })
}
