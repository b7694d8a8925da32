//! What the engine learns from the training part before a model is built:
//! standardisation statistics of the normalised inputs, and the data facts
//! (input shapes, classes per head) a model config may adapt to.

use vitac_data::task::TaskSpec;
use vitac_models::DataFacts;

use super::data::{load_sample, Loading};
use super::{Source, TrainError};
use crate::batch::{BatchError, ChannelStats, Normalisation, SampleRef};

/// At most this many training samples are read for series statistics
/// (spread evenly over the part): enough for a mean and std per channel, and
/// a bounded cost on a dataset folder.
const STATS_SAMPLES: usize = 256;

/// A spread-out subset of at most `n` of `samples`.
fn spread(samples: &[SampleRef], n: usize) -> Vec<SampleRef> {
    if samples.len() <= n {
        return samples.to_vec();
    }
    (0..n).map(|k| samples[k * samples.len() / n]).collect()
}

/// Per-channel mean and std (population; floored at 1e-3 so a constant
/// channel passes through centred) of the normalised inputs of `task`.
pub fn statistics(
    source: &Source,
    task: &TaskSpec,
    train: &[SampleRef],
) -> Result<Normalisation, TrainError> {
    let normalised: Vec<_> = task
        .inputs
        .iter()
        .filter(|i| i.normalised())
        .cloned()
        .collect();
    if normalised.is_empty() {
        return Ok(Normalisation::new());
    }
    // Only the normalised inputs are read (no frames decoded for them), all samples for
    // scalars (metadata only), a spread-out subset otherwise.
    // A stacked series is read on its clip's clock, so that clip is read too.
    let followed: Vec<&str> = normalised
        .iter()
        .filter_map(|i| match &i.kind {
            vitac_data::task::InputKind::Stacked { follow, .. } => Some(follow.as_str()),
            _ => None,
        })
        .collect();
    let read: Vec<_> = task
        .inputs
        .iter()
        .filter(|i| i.normalised() || followed.contains(&i.name.as_str()))
        .cloned()
        .collect();
    // Position in `normalised` of each read input (None: read for its clock only).
    let slot: Vec<Option<usize>> = read
        .iter()
        .map(|i| normalised.iter().position(|n| n.name == i.name))
        .collect();
    let only = TaskSpec {
        inputs: read,
        heads: vec![],
        ..task.clone()
    };
    let series = normalised
        .iter()
        .any(|i| !matches!(i.kind, vitac_data::task::InputKind::Scalars { .. }));
    let subset = if series {
        spread(train, STATS_SAMPLES)
    } else {
        train.to_vec()
    };
    let empty = Normalisation::new();
    let how = Loading {
        task: &only,
        norm: &empty,
        augment: None,
        seed: 0,
        epoch: 0,
        batch: 1,
    };
    let mut sums: Vec<(Vec<f64>, Vec<f64>, f64)> = vec![(vec![], vec![], 0.0); normalised.len()];
    for r in &subset {
        let s = if series {
            load_sample(source, &how, r)?
        } else {
            let ep = source.meta(r.episode)?;
            crate::batch::make_sample(&ep, &only, r.span, &empty, None)?
        };
        for (x, k) in s.inputs.iter().zip(&slot) {
            let Some(k) = *k else { continue };
            let c = x.shape.last().copied().unwrap_or(1).max(1);
            let (sum, sq, n) = &mut sums[k];
            if sum.is_empty() {
                *sum = vec![0.0; c];
                *sq = vec![0.0; c];
            }
            if sum.len() != c {
                let ep = source.meta(r.episode)?;
                return Err(BatchError::Shape {
                    input: normalised[k].name.clone(),
                    message: format!(
                        "episode {} has {c} channels, earlier training episodes {} (do all episodes have the same sensors?)",
                        ep.id,
                        sum.len()
                    ),
                }
                .into());
            }
            for row in x.values.chunks(c) {
                for (j, &v) in row.iter().enumerate() {
                    sum[j] += v as f64;
                    sq[j] += (v as f64) * (v as f64);
                }
                *n += 1.0;
            }
        }
    }
    let mut out = Normalisation::new();
    for (input, (sum, sq, n)) in normalised.iter().zip(sums) {
        let n = n.max(1.0);
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| ((q / n - m * m).max(0.0)).sqrt().max(1e-3) as f32)
            .collect();
        out.insert(
            input.name.clone(),
            ChannelStats {
                mean: mean.iter().map(|&m| m as f32).collect(),
                std,
            },
        );
    }
    Ok(out)
}

/// The shapes of the first training sample's inputs (the cap for
/// variable-length ones) and the classes of each head.
pub fn data_facts(
    source: &Source,
    task: &TaskSpec,
    first: &SampleRef,
    norm: &Normalisation,
) -> Result<DataFacts, TrainError> {
    let how = Loading {
        task,
        norm,
        augment: None,
        seed: 0,
        epoch: 0,
        batch: 1,
    };
    let s = load_sample(source, &how, first)?;
    let classes = source.classes();
    let mut facts = DataFacts {
        head_classes: task
            .heads
            .iter()
            .map(|h| h.label.class_names(&classes).len())
            .collect(),
        ..Default::default()
    };
    for (spec, x) in task.inputs.iter().zip(&s.inputs) {
        let mut shape = x.shape.clone();
        if spec.variable_length() {
            if let Some(cap) = match &spec.kind {
                vitac_data::task::InputKind::Clip { length, .. }
                | vitac_data::task::InputKind::Series { length, .. }
                | vitac_data::task::InputKind::Stacked { length, .. } => Some(length.max()),
                _ => None,
            } {
                shape[0] = cap;
            }
        }
        facts.shapes.insert(spec.name.clone(), shape);
    }
    Ok(facts)
}
