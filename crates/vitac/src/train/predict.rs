//! Host batches into model inputs, and inference over a list of samples:
//! predictions and losses per head.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use vitac_data::task::TaskSpec;
use vitac_models::burn::module::Module;
use vitac_models::burn::tensor::{Device, Tensor, TensorData};
use vitac_models::{Inputs, Model, Values};

use super::data::{for_each_batch, Loading};
use super::{Source, TrainError};
use crate::batch::{HostBatch, Normalisation, SampleRef};
use crate::eval::metrics::Metrics;

/// Host batch -> model inputs on `device`.
pub fn to_inputs(b: &HostBatch, device: &Device) -> Result<Inputs, TrainError> {
    let mut x = Inputs::new();
    for input in &b.inputs {
        let data = |shape: Vec<usize>| TensorData::new(input.values.clone(), shape);
        let s = input.shape.clone();
        let values = match s.len() {
            2 => Values::R2(Tensor::from_data(data(s), device)),
            3 => Values::R3(Tensor::from_data(data(s), device)),
            4 => Values::R4(Tensor::from_data(data(s), device)),
            5 => Values::R5(Tensor::from_data(data(s), device)),
            n => {
                return Err(TrainError::Invalid(format!(
                    "input {:?} has rank {n}; models read ranks 2 to 5",
                    input.name
                )))
            }
        };
        let mask = input.mask.as_ref().map(|m| {
            Tensor::<2>::from_data(TensorData::new(m.clone(), [b.size, input.shape[1]]), device)
        });
        x.insert(&input.name, values, mask);
        if let Some(keys) = &input.keys {
            x.set_keys(&input.name, keys.clone());
        }
    }
    Ok(x)
}

/// Logits `[B, C]` back on the host, row-major.
pub fn host_logits(t: Tensor<2>) -> Result<Vec<f32>, TrainError> {
    t.try_into_vec_as::<f32>()
        .map_err(|e| TrainError::Invalid(format!("reading logits: {e:?}")))
}

/// The index of the largest value (0 for an empty row).
pub fn argmax(row: &[f32]) -> usize {
    row.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)
        .unwrap_or(0)
}

/// Softmax of one row of logits.
pub fn softmax(row: &[f32]) -> Vec<f64> {
    let m = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f64> = row.iter().map(|v| ((v - m) as f64).exp()).collect();
    let s: f64 = e.iter().sum();
    e.iter().map(|v| v / s).collect()
}

/// Cross-entropy of one row of logits against class `y`.
fn cross_entropy(row: &[f32], y: usize) -> f64 {
    let m = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let lse = m + row.iter().map(|v| (v - m).exp()).sum::<f32>().ln();
    (lse - row.get(y).copied().unwrap_or(f32::NEG_INFINITY)) as f64
}

/// Checks a model's logits against its task: one `[B, classes]` tensor a
/// head, as wide as the head's classes in this data (`classes`).
pub fn check_outputs(
    logits: &[Tensor<2>],
    task: &TaskSpec,
    classes: &[usize],
) -> Result<(), TrainError> {
    if logits.len() != task.heads.len() {
        return Err(TrainError::Invalid(format!(
            "the model returned {} logits tensors for {} heads ({})",
            logits.len(),
            task.heads.len(),
            task.heads_summary()
        )));
    }
    for ((l, h), &k) in logits.iter().zip(&task.heads).zip(classes) {
        let width = l.dims()[1];
        if width != k {
            return Err(TrainError::Invalid(format!(
                "head {:?}: the model predicts {width} classes, this data's {} labels have {k} (a dataset with other classes than the run's?)",
                h.name,
                h.label.name()
            )));
        }
        if let Some(w) = h.class_weights.as_ref().filter(|w| w.len() != k) {
            return Err(TrainError::Invalid(format!(
                "head {:?}: {} class weights for {k} classes",
                h.name,
                w.len()
            )));
        }
    }
    Ok(())
}

/// The number of classes of each head of `task` in data with `object_classes`.
pub fn head_classes(task: &TaskSpec, object_classes: &[String]) -> Vec<usize> {
    task.heads
        .iter()
        .map(|h| h.label.class_names(object_classes).len())
        .collect()
}

/// One head's true labels and predictions over a list of samples.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HeadPredictions {
    pub labels: Vec<usize>,
    pub predicted: Vec<usize>,
    /// Probability of the second class per sample (two-class heads only).
    pub scores: Vec<f64>,
    /// Mean cross-entropy.
    pub loss: f64,
}

/// A run's predictions sample by sample, with what identifies each sample
/// (`test_predictions.json`): runs on one split pair up episode by episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SamplePredictions {
    /// (episode id, end of the sample's span in seconds) of each sample, in order.
    pub samples: Vec<(String, f64)>,
    /// The object of each sample's episode (empty in files written before they were kept).
    #[serde(default)]
    pub objects: Vec<String>,
    /// Other groupings of the samples, each a value per sample: `hardness`,
    /// and `<modality>_quality` where the episodes record it (the camera's
    /// quality is its occlusion level: good none, medium 1/3, poor 2/3).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub groups: BTreeMap<String, Vec<String>>,
    pub heads: Vec<HeadRecord>,
}

/// Each sample's object, and its other groupings (see [`SamplePredictions::groups`]),
/// from the episodes the samples come from.
pub fn describe<'a>(
    episodes: impl ExactSizeIterator<Item = &'a vitac_data::Episode>,
) -> (Vec<String>, BTreeMap<String, Vec<String>>) {
    let n = episodes.len();
    let mut objects = Vec::with_capacity(n);
    let mut groups: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for (k, ep) in episodes.enumerate() {
        objects.push(ep.object.name.clone());
        let mut put = |key: String, value: &str| {
            groups.entry(key).or_insert_with(|| vec![String::new(); n])[k] = value.to_string();
        };
        put(
            "hardness".into(),
            ep.object.hardness.map_or("unknown", |h| h.name()),
        );
        for (modality, q) in &ep.labels.quality {
            put(format!("{modality}_quality"), q.name());
        }
    }
    (objects, groups)
}

/// The grouping of samples by their episode's object.
pub const OBJECT_GROUP: &str = "object";

/// One object's (or group's) test samples and how many a head got right.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectAccuracy {
    pub object: String,
    pub correct: usize,
    pub samples: usize,
}

impl ObjectAccuracy {
    pub fn accuracy(&self) -> f64 {
        self.correct as f64 / self.samples.max(1) as f64
    }
}

/// One head's labels and predictions, in the order of `SamplePredictions::samples`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadRecord {
    pub head: String,
    /// Class names by index (empty in files written before they were kept).
    #[serde(default)]
    pub classes: Vec<String>,
    pub labels: Vec<usize>,
    pub predicted: Vec<usize>,
    /// Probability of the second class per sample (two-class heads of runs
    /// trained since it was kept), for the ranking figures.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scores: Vec<f64>,
}

impl SamplePredictions {
    pub fn new(
        source: &Source,
        samples: &[SampleRef],
        task: &TaskSpec,
        p: &Predictions,
    ) -> Result<Self, TrainError> {
        let metas = samples
            .iter()
            .map(|r| source.meta(r.episode))
            .collect::<Result<Vec<_>, TrainError>>()?;
        let (objects, groups) = describe(metas.iter().map(|m| m.as_ref()));
        let samples = samples
            .iter()
            .zip(&metas)
            .map(|(r, meta)| (meta.id.clone(), r.span.1))
            .collect();
        let heads = task
            .heads
            .iter()
            .zip(&p.heads)
            .map(|(h, hp)| HeadRecord {
                head: h.name.clone(),
                classes: h.label.class_names(&source.classes()),
                labels: hp.labels.clone(),
                predicted: hp.predicted.clone(),
                // A diverged model's NaN would not read back from JSON.
                scores: match hp.scores.iter().all(|s| s.is_finite()) {
                    true => hp.scores.clone(),
                    false => vec![],
                },
            })
            .collect();
        Ok(SamplePredictions {
            samples,
            objects,
            groups,
            heads,
        })
    }

    /// Accuracy of head `head` per object, objects by name (empty without
    /// objects or the head).
    pub fn per_object(&self, head: usize) -> Vec<ObjectAccuracy> {
        self.per_group(OBJECT_GROUP, head)
    }

    /// The names a breakdown can be by: `object` and the keys of `groups`.
    pub fn group_names(&self) -> Vec<String> {
        let mut names = vec![OBJECT_GROUP.to_string()];
        names.extend(self.groups.keys().cloned());
        names
    }

    /// Accuracy of head `head` per value of grouping `key` (`object` or a
    /// key of `groups`), values in name order (empty without the grouping or the head).
    pub fn per_group(&self, key: &str, head: usize) -> Vec<ObjectAccuracy> {
        let values = match key {
            OBJECT_GROUP => &self.objects,
            other => match self.groups.get(other) {
                Some(v) => v,
                None => return vec![],
            },
        };
        let Some(h) = self.heads.get(head) else {
            return vec![];
        };
        let mut by: BTreeMap<&str, (usize, usize)> = Default::default();
        for ((object, y), p) in values.iter().zip(&h.labels).zip(&h.predicted) {
            let e = by.entry(object.as_str()).or_default();
            e.0 += (y == p) as usize;
            e.1 += 1;
        }
        by.into_iter()
            .map(|(object, (correct, samples))| ObjectAccuracy {
                object: object.to_string(),
                correct,
                samples,
            })
            .collect()
    }
}

/// Predictions of every head, and the loss-weighted total.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Predictions {
    pub heads: Vec<HeadPredictions>,
    pub loss: f64,
}

/// Metrics of one head, named (what `test_metrics.json` holds, one per head).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadMetrics {
    pub head: String,
    #[serde(flatten)]
    pub metrics: Metrics,
}

impl Predictions {
    /// Metrics per head, with class names from the task and the dataset's object classes.
    pub fn metrics(&self, task: &TaskSpec, object_classes: &[String]) -> Vec<HeadMetrics> {
        task.heads
            .iter()
            .zip(&self.heads)
            .map(|(h, p)| {
                let mut metrics = Metrics::from_predictions(
                    &p.labels,
                    &p.predicted,
                    &h.label.class_names(object_classes),
                );
                metrics.ranking = crate::eval::metrics::Ranking::of(&p.labels, &p.scores);
                HeadMetrics {
                    head: h.name.clone(),
                    metrics,
                }
            })
            .collect()
    }
}

/// Evaluates `model` in inference mode on `samples`, inputs built on `device`.
pub fn predict(
    model: &Model,
    source: &Source,
    samples: &[SampleRef],
    norm: &Normalisation,
    batch: usize,
    device: &Device,
) -> Result<Predictions, TrainError> {
    let model = model.clone().valid();
    let task = model.task();
    let how = Loading {
        task: &task,
        norm,
        augment: None,
        seed: 0,
        epoch: 0,
        batch,
    };
    let mut out = Predictions {
        heads: vec![HeadPredictions::default(); task.heads.len()],
        loss: 0.0,
    };
    let classes = head_classes(&task, &source.classes());
    for_each_batch(source, &how, samples, |b| {
        let x = to_inputs(&b, device)?;
        model.check_inputs(&x)?;
        let logits = model.forward(&x).logits;
        check_outputs(&logits, &task, &classes)?;
        for (h, (l, head)) in logits.into_iter().zip(&mut out.heads).enumerate() {
            let l = host_logits(l)?;
            let k = l.len() / b.size.max(1);
            for (row, &y) in l.chunks(k.max(1)).zip(&b.labels[h]) {
                head.loss += cross_entropy(row, y);
                head.predicted.push(argmax(row));
                if k == 2 {
                    head.scores.push(softmax(row)[1]);
                }
                head.labels.push(y);
            }
        }
        Ok(())
    })?;
    let n = samples.len().max(1) as f64;
    for (head, spec) in out.heads.iter_mut().zip(&task.heads) {
        head.loss /= n;
        out.loss += spec.loss_weight * head.loss;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::BatchInput;

    #[test]
    fn frame_keys_reach_the_model_inputs_with_padding_unkeyed() {
        let keys = vec![Some(7), Some(8), Some(9), None];
        let b = HostBatch {
            size: 2,
            inputs: vec![BatchInput {
                name: "vision".into(),
                shape: vec![2, 2, 3, 1, 1],
                values: vec![0.0; 12],
                mask: Some(vec![1.0, 1.0, 1.0, 0.0]),
                keys: Some(keys.clone()),
            }],
            labels: vec![],
        };
        let x = to_inputs(&b, &Device::flex()).unwrap();
        assert_eq!(x.keys("vision"), Some(keys.as_slice()));
    }
}
