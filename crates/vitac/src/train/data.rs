//! Where episodes come from (memory or a dataset folder) and the loader that
//! prepares batches on other threads while the model trains.

use std::borrow::Cow;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, OnceLock};

use rayon::prelude::*;
use vitac_data::prep::{Augment, ClipAugment, SeriesAugment, Window};
use vitac_data::rng::Rng;
use vitac_data::task::TaskSpec;
use vitac_data::{Dataset, Episode};

use crate::batch::{
    collate, make_sample, HostBatch, Normalisation, Sample, SampleAugment, SampleRef,
};
use crate::train::TrainError;

/// Fresh training episodes for later epochs (the simulator's online mode):
/// whatever a network memorises of one epoch's clips is no help in the next,
/// so only what generalises is learned. Validation and test episodes stay
/// the fixed ones.
pub trait Redraw: Send + Sync {
    /// The episode standing in for training episode `index` in `epoch`
    /// (>= 1): the same object (so object-based splits hold), a new draw of
    /// everything else, determined by (epoch, index) alone. With `within`,
    /// its image streams need hold only the frames a clip inside that phase
    /// window reaches ([`TaskSpec::image_frames_within`]): the task reads no
    /// other, so they need not be made.
    fn redraw(&self, epoch: u64, index: usize, within: Option<Window>) -> Episode;
}

/// Episodes for training and evaluation.
pub enum Source {
    Memory {
        name: String,
        classes: Vec<String>,
        episodes: Vec<Episode>,
        /// Some: training episodes are drawn afresh every epoch after the first.
        redraw: Option<Arc<dyn Redraw>>,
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
    /// parameters, object, phases, stream timestamps): a folder reads
    /// `meta.json` and the timestamp files, so spans and windows come out as
    /// they do for the full episode.
    pub fn meta(&self, i: usize) -> Result<Cow<'_, Episode>, TrainError> {
        match self {
            Source::Memory { .. } => self.get(i),
            Source::Disk(d) => {
                let id = d.info.episodes.get(i).ok_or(TrainError::Index(i))?;
                Ok(Cow::Owned(d.timeline(id)?))
            }
        }
    }

    /// The training episodes of `epoch` in place of `train` (indices into
    /// this source), where the source draws fresh ones, with what `task`
    /// reads of them; None where it keeps its episodes (every folder, and
    /// the first epoch).
    pub fn redrawn(&self, epoch: u64, train: &[usize], task: &TaskSpec) -> Option<Source> {
        let plan = RedrawPlan::of(self, epoch, train, task)?;
        let episodes = plan
            .train
            .par_iter()
            .map(|&i| plan.redraw.redraw(epoch, i, plan.within))
            .collect();
        Some(plan.source(episodes))
    }

    /// [`redrawn`](Self::redrawn), begun on threads of its own at the
    /// lowest CPU priority while the caller goes on (training the epoch
    /// before): they take only the cycles training leaves idle (the quick
    /// start's training keeps about 1.6 of 2 cores busy; README), and
    /// [`DrawAhead::finish`] draws what is left at the caller's priority.
    /// The episodes are those of `redrawn`, whatever the timing.
    pub fn redraw_ahead(&self, epoch: u64, train: &[usize], task: &TaskSpec) -> Option<DrawAhead> {
        let plan = Arc::new(RedrawPlan::of(self, epoch, train, task)?);
        let shared = Arc::new(Shared::new(plan.train.len()));
        let workers = (0..rayon::current_num_threads().max(1))
            .filter_map(|k| {
                let (plan, shared) = (plan.clone(), shared.clone());
                std::thread::Builder::new()
                    .name(format!("vitac-draw-{k}"))
                    .spawn(move || {
                        crate::threads::lowest_priority();
                        while !shared.stop.load(Ordering::Relaxed) {
                            let k = shared.next.fetch_add(1, Ordering::Relaxed);
                            let Some(&i) = plan.train.get(k) else { break };
                            let _ = shared.slots[k].set(plan.redraw.redraw(epoch, i, plan.within));
                        }
                    })
                    .ok()
            })
            .collect();
        Some(DrawAhead {
            epoch,
            plan,
            shared,
            workers,
        })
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

/// What a redrawn epoch is made of.
struct RedrawPlan {
    name: String,
    classes: Vec<String>,
    redraw: Arc<dyn Redraw>,
    train: Vec<usize>,
    within: Option<Window>,
}

impl RedrawPlan {
    fn of(source: &Source, epoch: u64, train: &[usize], task: &TaskSpec) -> Option<Self> {
        let Source::Memory {
            name,
            classes,
            redraw: Some(redraw),
            ..
        } = source
        else {
            return None;
        };
        (epoch > 0).then(|| RedrawPlan {
            name: format!("{name}, epoch {epoch}"),
            classes: classes.clone(),
            redraw: redraw.clone(),
            train: train.to_vec(),
            within: task.image_frames_within(),
        })
    }

    fn source(&self, episodes: Vec<Episode>) -> Source {
        Source::Memory {
            name: self.name.clone(),
            classes: self.classes.clone(),
            episodes,
            redraw: None,
        }
    }
}

/// What the drawing threads share: the next episode to take, and a slot
/// for each.
struct Shared {
    next: AtomicUsize,
    stop: AtomicBool,
    slots: Vec<OnceLock<Episode>>,
}

impl Shared {
    fn new(episodes: usize) -> Self {
        Shared {
            next: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            slots: (0..episodes).map(|_| OnceLock::new()).collect(),
        }
    }
}

/// A redrawn epoch being drawn in the background ([`Source::redraw_ahead`]).
/// Dropped unfinished (training stopped early), it stops its threads once
/// each has finished the episode in hand.
pub struct DrawAhead {
    pub epoch: u64,
    plan: Arc<RedrawPlan>,
    shared: Arc<Shared>,
    workers: Vec<std::thread::JoinHandle<()>>,
}

impl DrawAhead {
    /// The epoch's episodes: the drawing threads stop taking new ones, and
    /// those not drawn yet are drawn here, on the caller's pool and at its
    /// priority (a busy machine gives the lowest priority almost nothing). A
    /// drawing thread's panic is raised here.
    pub fn finish(mut self) -> Source {
        if let Some(panic) = self.stop_workers() {
            std::panic::resume_unwind(panic);
        }
        let (plan, epoch) = (&self.plan, self.epoch);
        // The threads are joined, so this handle holds the only reference.
        let shared = std::mem::replace(&mut self.shared, Arc::new(Shared::new(0)));
        let drawn: Vec<Option<Episode>> = match Arc::into_inner(shared) {
            Some(shared) => shared.slots.into_iter().map(OnceLock::into_inner).collect(),
            None => vec![None; plan.train.len()],
        };
        let episodes = drawn
            .into_par_iter()
            .zip(&plan.train)
            .map(|(drawn, &i)| drawn.unwrap_or_else(|| plan.redraw.redraw(epoch, i, plan.within)))
            .collect();
        plan.source(episodes)
    }

    /// Stops the drawing threads once each has finished the episode in hand
    /// and joins them; the first one's panic, if any.
    fn stop_workers(&mut self) -> Option<Box<dyn std::any::Any + Send>> {
        self.shared.stop.store(true, Ordering::Relaxed);
        let joined: Vec<_> = std::mem::take(&mut self.workers)
            .into_iter()
            .map(|w| w.join())
            .collect();
        joined.into_iter().find_map(Result::err)
    }
}

impl Drop for DrawAhead {
    fn drop(&mut self) {
        let _ = self.stop_workers();
    }
}

/// How the loader prepares samples.
#[derive(Debug, Clone, Copy)]
pub struct Loading<'a> {
    pub task: &'a TaskSpec,
    pub norm: &'a Normalisation,
    /// Training augmentation (None: inference, or augmentation off).
    pub augment: Option<&'a Augment>,
    pub seed: u64,
    pub epoch: u64,
    pub batch: usize,
}

impl Loading<'_> {
    /// The augmentation of sample `r`, drawn from (seed, epoch, episode,
    /// window). The first window of an episode keeps the stream the
    /// per-episode engine drew from, so per-episode runs are unchanged.
    fn augment_of(&self, r: &SampleRef) -> Option<SampleAugment> {
        self.augment.map(|a| {
            let mut path = vec![0xA06, self.epoch, r.episode as u64];
            if r.window > 0 {
                path.push(r.window as u64);
            }
            let mut rng = Rng::stream(self.seed, &path);
            let clip = ClipAugment::draw(a, &mut rng);
            let series = SeriesAugment::draw(a, &mut rng.fork(0x5E21));
            SampleAugment { clip, series }
        })
    }
}

/// One prepared sample.
pub fn load_sample(
    source: &Source,
    how: &Loading<'_>,
    r: &SampleRef,
) -> Result<Sample, TrainError> {
    let ep = source.get(r.episode)?;
    prepare(&ep, how, r)
}

fn prepare(ep: &Episode, how: &Loading<'_>, r: &SampleRef) -> Result<Sample, TrainError> {
    let aug = how.augment_of(r);
    Ok(make_sample(ep, how.task, r.span, how.norm, aug.as_ref())?)
}

/// The samples of one batch: each episode read once (windows of one episode
/// share it; in evaluation order they come together), episodes and samples
/// prepared in parallel.
fn load_chunk(
    source: &Source,
    how: &Loading<'_>,
    chunk: &[SampleRef],
) -> Result<Vec<Sample>, TrainError> {
    let mut ids: Vec<usize> = chunk.iter().map(|r| r.episode).collect();
    ids.sort_unstable();
    ids.dedup();
    let episodes = ids
        .par_iter()
        .map(|&i| source.get(i))
        .collect::<Result<Vec<_>, TrainError>>()?;
    chunk
        .par_iter()
        .map(|r| {
            let k = ids
                .binary_search(&r.episode)
                .map_err(|_| TrainError::Index(r.episode))?;
            prepare(&episodes[k], how, r)
        })
        .collect()
}

/// Prepares the batches of `order` (chunks of `how.batch`) on a background
/// thread, samples in parallel, two batches ahead, and hands them to
/// `consume` in order.
pub fn for_each_batch<F>(
    source: &Source,
    how: &Loading<'_>,
    order: &[SampleRef],
    mut consume: F,
) -> Result<(), TrainError>
where
    F: FnMut(HostBatch) -> Result<(), TrainError>,
{
    let chunks: Vec<&[SampleRef]> = order.chunks(how.batch.max(1)).collect();
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::sync_channel::<Result<HostBatch, TrainError>>(2);
        let producer = scope.spawn(move || {
            // Its own workers: the consumer may be a worker of the global
            // pool, blocked until this batch arrives, and so may every other
            // worker (several trainings at once), so work sent to that pool
            // from here could wait forever.
            // Half the cores: preparing a batch costs about half of training
            // on it (README), and more threads only take turns with training's.
            let pool = match rayon::ThreadPoolBuilder::new()
                .num_threads((rayon::current_num_threads() / 2).max(1))
                .thread_name(|i| format!("vitac-loader-{i}"))
                .build()
            {
                Ok(pool) => pool,
                Err(e) => {
                    let _ = tx.send(Err(TrainError::Invalid(format!(
                        "starting the sample loader's threads: {e}"
                    ))));
                    return;
                }
            };
            for chunk in chunks {
                let batch = pool.install(|| {
                    load_chunk(source, how, chunk)
                        .and_then(|samples| Ok(collate(how.task, samples)?))
                });
                if tx.send(batch).is_err() {
                    return;
                }
            }
        });
        let mut result = Ok(());
        for b in rx.iter() {
            if let Err(e) = b.and_then(&mut consume) {
                result = Err(e);
                break;
            }
        }
        drop(rx);
        // A panic while preparing samples must not pass for a short epoch.
        if producer.join().is_err() && result.is_ok() {
            result = Err(TrainError::Invalid(
                "preparing a batch failed (a panic in the sample loader)".into(),
            ));
        }
        result
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runs::{load_source, DataSpec};

    /// The batches a clip task's loader makes from episodes rendered only
    /// within its window, augmented and not, are those of the whole episodes.
    #[test]
    fn frames_within_the_window_make_the_same_batches() {
        let source = load_source(
            &DataSpec::Sim {
                preset: "fruit-grasp".into(),
                episodes: 6,
                seed: 2,
                online: true,
            },
            true,
        )
        .unwrap();
        let Source::Memory {
            redraw: Some(redraw),
            classes,
            ..
        } = &source
        else {
            panic!("the online simulator redraws")
        };
        let task = vitac_models::ModelConfig::preset("str-cmfnet", "small")
            .unwrap()
            .task();
        let within = task.image_frames_within();
        assert_eq!(within, Some(Window::Exploration));
        let memory = |within: Option<Window>| Source::Memory {
            name: "redrawn".into(),
            classes: classes.clone(),
            episodes: (0..6).map(|i| redraw.redraw(1, i, within)).collect(),
            redraw: None,
        };
        let (full, cut) = (memory(None), memory(within));
        let frames = |s: &Source| -> usize {
            (0..6)
                .map(|i| {
                    let ep = s.get(i).unwrap();
                    let images = ep.streams.iter().filter(|st| st.frame(0).is_some());
                    images.map(|st| st.len()).sum::<usize>()
                })
                .sum()
        };
        let (full_frames, cut_frames) = (frames(&full), frames(&cut));
        // The preset records the lift sparsely (README): 9 of 11 frames kept.
        assert!(
            cut_frames < full_frames,
            "{cut_frames} frames kept of {full_frames}"
        );
        let order = crate::train::samples(&full, &task, &(0..6).collect::<Vec<_>>()).unwrap();
        assert_eq!(
            order,
            crate::train::samples(&cut, &task, &(0..6).collect::<Vec<_>>()).unwrap()
        );
        let augment = Augment::default();
        for augment in [None, Some(&augment)] {
            let norm = Normalisation::default();
            let how = Loading {
                task: &task,
                norm: &norm,
                augment,
                seed: 5,
                epoch: 1,
                batch: 4,
            };
            let batches = |s: &Source| {
                let mut out = Vec::new();
                for_each_batch(s, &how, &order, |b| {
                    out.push(b);
                    Ok(())
                })
                .unwrap();
                out
            };
            let (a, b) = (batches(&full), batches(&cut));
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(x.labels, y.labels);
                for (xi, yi) in x.inputs.iter().zip(&y.inputs) {
                    assert_eq!(
                        (&xi.name, &xi.shape, &xi.mask, &xi.keys),
                        (&yi.name, &yi.shape, &yi.mask, &yi.keys)
                    );
                    assert!(xi.values == yi.values, "input {} differs", xi.name);
                }
            }
        }
    }
}
