//! `vitac explain`: what a trained model looked at in one episode, as
//! pictures. The model runs once at batch 1 with every attention map it can
//! expose ([`vitac_models::Network::forward_explained`]); each map that
//! says where its tokens lie ([`vitac_models::TokenPlace`]) is painted as
//! the attention its keys receive, and a model whose maps cover all of its
//! token mixing (STR-CMFNet) is also rolled out to its input patches
//! ([`heat`] states the rules). The pictures: one PNG a map under
//! `layers/`, one summary sheet, and `explain.json` with the numbers.

pub mod heat;
pub mod paint;
pub mod rollout;

use std::path::{Path, PathBuf};

use serde::Serialize;
use vitac_models::burn::module::Module;
use vitac_models::burn::tensor::Device;

use crate::batch::{collate, labels_of, make_inputs, HostInput};
use crate::eval::{load_best, HeadPrediction};
use crate::train::predict::{argmax, check_outputs, head_classes, softmax};
use crate::train::{host_logits, to_inputs, TrainError};
use heat::{
    flow_rollout, grad_cam, place_tokens, received, strongest_channel, Heat, HeatError, HostMap,
    HostReadout,
};

/// Why an episode could not be explained.
#[derive(Debug, thiserror::Error)]
pub enum ExplainError {
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Batch(#[from] crate::batch::BatchError),
    #[error(transparent)]
    Heat(#[from] HeatError),
    #[error(transparent)]
    Draw(#[from] crate::figure::DrawError),
    #[error("model {0} returns no attention maps and no CNN maps to explain")]
    NoAttention(String),
    #[error("the episode has no sample for this model (no {0} window)")]
    NoSample(String),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Which sample of an episode to explain.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Pick {
    /// Per-episode tasks: the one sample. Windowed tasks: the window where
    /// the first head gives its class `slip` (its last class where it has
    /// none) the highest probability.
    #[default]
    Surest,
    /// The window ending nearest this time (seconds on the episode clock).
    EndingAt(f64),
}

/// One row of pictures: relevance on one input.
#[derive(Debug, Clone, PartialEq)]
pub struct HeatRow {
    /// `rollout`, or the map's name.
    pub source: String,
    /// A map whose queries and keys lie in different inputs.
    pub cross: bool,
    pub heat: Heat,
}

/// What `vitac explain` found for one sample.
#[derive(Debug, Clone)]
pub struct Explanation {
    pub model: String,
    pub episode: String,
    /// The sample's span on the episode clock (seconds).
    pub span: (f64, f64),
    pub heads: Vec<HeadPrediction>,
    /// Each head's true class, where the episode has the label.
    pub truth: Vec<Option<String>>,
    /// The model's inputs for this sample, by name, as it read them.
    pub inputs: Vec<(String, HostInput)>,
    /// Rolled-out relevance per stream (models whose maps cover every mixing).
    pub rollout: Vec<HeatRow>,
    /// Grad-CAM of the predicted class of the first head, per CNN (models
    /// without attention maps).
    pub cam: Vec<HeatRow>,
    /// The strongest channel of the feature maps a model shows as they are
    /// (VTFSA's Fig. 8: the attention output's visual channels averaged over
    /// the tactile cells, and the other way round).
    pub features: Vec<HeatRow>,
    /// Each placed map's received attention.
    pub layers: Vec<HeatRow>,
    /// Maps returned without a placement (listed, not painted).
    pub unplaced: Vec<String>,
}

/// What the attention maps of one explained forward give.
struct AttentionRows {
    rollout: Vec<HeatRow>,
    layers: Vec<HeatRow>,
    unplaced: Vec<String>,
}

/// Each placed map's received attention, and the rollout where the maps
/// cover the model.
fn attention_rows(out: &vitac_models::Outputs) -> Result<AttentionRows, ExplainError> {
    let maps = out
        .attention
        .iter()
        .map(HostMap::from_map)
        .collect::<Result<Vec<_>, _>>()?;
    let mut layers = Vec::new();
    let mut unplaced = Vec::new();
    for m in &maps {
        let cross = m.is_cross_modal();
        match received(m) {
            Some(heats) => layers.extend(heats.into_iter().map(|heat| HeatRow {
                source: m.name.clone(),
                cross,
                heat,
            })),
            None => unplaced.push(m.name.clone()),
        }
    }
    let mut rollout = Vec::new();
    if out.attention_complete {
        let readouts: Vec<HostReadout> = out
            .readouts
            .iter()
            .map(|r| HostReadout {
                after_step: r.after_step,
                tokens: r.tokens.clone(),
            })
            .collect();
        rollout = flow_rollout(&maps, &readouts)?
            .into_iter()
            .map(|heat| HeatRow {
                source: "rollout".into(),
                cross: false,
                heat,
            })
            .collect();
    }
    Ok(AttentionRows {
        rollout,
        layers,
        unplaced,
    })
}

/// The index of the class named `slip` in the first head (its last class
/// where there is none).
fn slip_class(task: &vitac_data::task::TaskSpec, object_classes: &[String]) -> usize {
    let names = task
        .heads
        .first()
        .map(|h| h.label.class_names(object_classes))
        .unwrap_or_default();
    names
        .iter()
        .position(|c| c == "slip")
        .unwrap_or(names.len().saturating_sub(1))
}

/// Explains one sample of `ep` with run `run_dir`'s best checkpoint: its
/// attention maps where they paint anything, else Grad-CAM of its CNNs.
pub fn explain_episode(
    run_dir: &Path,
    ep: &vitac_data::Episode,
    object_classes: &[String],
    pick: Pick,
    device: &Device,
) -> Result<Explanation, ExplainError> {
    let (cfg, model) = load_best(run_dir, device)?;
    let model = model.valid();
    let task = cfg.model.task();
    let spans = task.sampling.spans(ep);
    let classes = head_classes(&task, object_classes);
    let run = |span: (f64, f64), explained: bool| -> Result<_, ExplainError> {
        let sample = crate::batch::Sample {
            inputs: make_inputs(ep, &task, span, &cfg.norm, None)?,
            labels: vec![],
        };
        let x = to_inputs(&collate(&task, vec![sample.clone()])?, device)?;
        model.check_inputs(&x).map_err(TrainError::from)?;
        let out = if explained {
            model.forward_explained(&x)
        } else {
            model.forward(&x)
        };
        check_outputs(&out.logits, &task, &classes)?;
        let logits = out
            .logits
            .iter()
            .cloned()
            .map(host_logits)
            .collect::<Result<Vec<_>, _>>()?;
        Ok((sample, logits, out))
    };
    let span = match (pick, spans.len()) {
        (_, 0) => return Err(ExplainError::NoSample(task.sampling.window().name().into())),
        (_, 1) => spans[0],
        (Pick::EndingAt(t), _) => *spans
            .iter()
            .min_by(|a, b| (a.1 - t).abs().total_cmp(&(b.1 - t).abs()))
            .expect("spans are not empty"),
        (Pick::Surest, _) => {
            let slip = slip_class(&task, object_classes);
            let mut best = (f64::NEG_INFINITY, spans[0]);
            for &span in &spans {
                let (_, logits, _) = run(span, false)?;
                let p = softmax(&logits[0]).get(slip).copied().unwrap_or(0.0);
                if p > best.0 {
                    best = (p, span);
                }
            }
            best.1
        }
    };
    let (sample, logits, out) = run(span, true)?;
    let heads: Vec<HeadPrediction> = task
        .heads
        .iter()
        .zip(&logits)
        .map(|(h, l)| HeadPrediction {
            head: h.name.clone(),
            classes: h.label.class_names(object_classes),
            probabilities: softmax(l),
            predicted: argmax(l),
        })
        .collect();
    let truth = match labels_of(ep, &task, span) {
        Ok(labels) => heads
            .iter()
            .zip(labels)
            .map(|(h, y)| h.classes.get(y).cloned())
            .collect(),
        Err(_) => vec![None; heads.len()],
    };
    let rows = attention_rows(&out)?;
    let features = feature_rows(&out.features)?;
    // Nothing painted from attention: Grad-CAM, where the model has CNN maps.
    let painted = !(rows.rollout.is_empty() && rows.layers.is_empty() && features.is_empty());
    let cam = if painted {
        vec![]
    } else {
        let collated = collate(&task, vec![sample.clone()])?;
        let class = heads.first().map_or(0, |h| h.predicted);
        grad_cam_rows(run_dir, &collated, class, device)?
    };
    if !painted && cam.is_empty() {
        return Err(ExplainError::NoAttention(cfg.model.name().into()));
    }
    Ok(Explanation {
        model: cfg.model.name().into(),
        episode: ep.id.clone(),
        span,
        heads,
        truth,
        inputs: named_inputs(&task, sample.inputs),
        rollout: rows.rollout,
        cam,
        features,
        layers: rows.layers,
        unplaced: rows.unplaced,
    })
}

/// Each placed feature map's strongest channel as a row.
fn feature_rows(features: &[vitac_models::PlacedMaps]) -> Result<Vec<HeatRow>, ExplainError> {
    let mut rows = Vec::new();
    for f in features {
        let values = f
            .maps
            .clone()
            .try_into_vec_as::<f32>()
            .map_err(|e| TrainError::Invalid(format!("reading {}: {e:?}", f.name)))?;
        let (channel, groups) = strongest_channel(&values, f.maps.dims());
        let source = format!("{}, strongest channel {channel}", f.name);
        rows.extend(placed_rows(&f.place, &groups, &source));
    }
    Ok(rows)
}

/// Rows of per-group cell values (`[groups][cells]`) placed by `place`.
fn placed_rows(
    place: &vitac_models::TokenPlace,
    groups: &[Vec<f64>],
    source: &str,
) -> Vec<HeatRow> {
    let mut heats = Vec::new();
    for (g, cells) in groups.iter().enumerate() {
        place_tokens(&mut heats, place, g, cells);
    }
    heats
        .into_iter()
        .map(|heat| HeatRow {
            source: source.into(),
            cross: false,
            heat,
        })
        .collect()
}

fn named_inputs(
    task: &vitac_data::task::TaskSpec,
    inputs: Vec<HostInput>,
) -> Vec<(String, HostInput)> {
    task.inputs
        .iter()
        .map(|i| i.name.clone())
        .zip(inputs)
        .collect()
}

/// Grad-CAM rows of `class` (first head) for one collated sample: the run's
/// best model, frozen (no dropout, BatchNorm on its running statistics), on
/// the autodiff form of `device`; empty where the model has no CNN maps.
fn grad_cam_rows(
    run_dir: &Path,
    batch: &crate::batch::HostBatch,
    class: usize,
    device: &Device,
) -> Result<Vec<HeatRow>, ExplainError> {
    let ad = device.clone().autodiff();
    let (_, model) = load_best(run_dir, &ad)?;
    let model = model.freeze();
    let x = to_inputs(batch, &ad)?;
    let out = model.forward_cam(&x);
    let Some(logits) = out.logits.first().filter(|_| !out.cam.is_empty()) else {
        return Ok(vec![]);
    };
    let grads = logits.clone().narrow(1, class, 1).sum().backward();
    let mut rows = Vec::new();
    for cam in &out.cam {
        let dims = cam.maps.dims();
        let read = |t: vitac_models::burn::tensor::Tensor<4>| {
            t.try_into_vec_as::<f32>()
                .map_err(|e| TrainError::Invalid(format!("reading {}: {e:?}", cam.name)))
        };
        let grad = cam.maps.grad(&grads).ok_or_else(|| {
            TrainError::Invalid(format!("{}: no gradient reached the maps", cam.name))
        })?;
        let values = grad_cam(&read(cam.maps.clone())?, &read(grad)?, dims);
        rows.extend(placed_rows(
            &cam.place,
            &values,
            &format!("grad-cam {}", cam.name),
        ));
    }
    Ok(rows)
}

/// Where [`write`] put its files.
#[derive(Debug, Clone)]
pub struct Written {
    pub sheet: PathBuf,
    pub layers: Vec<PathBuf>,
    pub numbers: PathBuf,
}

/// The numbers behind the pictures, as `explain.json` holds them.
#[derive(Debug, Serialize)]
struct Numbers<'a> {
    model: &'a str,
    episode: &'a str,
    span: (f64, f64),
    predictions: Vec<PredictionJson<'a>>,
    rows: Vec<RowJson<'a>>,
    unplaced: &'a [String],
}

#[derive(Debug, Serialize)]
struct PredictionJson<'a> {
    head: &'a str,
    predicted: &'a str,
    truth: Option<&'a str>,
    probabilities: Vec<(&'a str, f64)>,
}

#[derive(Debug, Serialize)]
struct RowJson<'a> {
    source: &'a str,
    input: &'a str,
    grid: (usize, usize),
    /// Share of the row's relevance in each frame (or step) that has any.
    share_per_frame: Vec<(usize, f64)>,
    /// (frame, row, col) of the largest cell.
    peak: Option<(usize, usize, usize)>,
}

fn row_json(r: &HeatRow) -> RowJson<'_> {
    let total = r.heat.total().max(f64::MIN_POSITIVE);
    RowJson {
        source: &r.source,
        input: &r.heat.input,
        grid: (r.heat.rows, r.heat.cols),
        share_per_frame: r
            .heat
            .frames
            .iter()
            .map(|(&f, cells)| (f, cells.iter().sum::<f64>() / total))
            .collect(),
        peak: r.heat.peak(),
    }
}

/// Writes the summary sheet `sheet.png`, one PNG a map under `layers/`
/// and `explain.json` into `out` (created if missing).
pub fn write(e: &Explanation, out: &Path) -> Result<Written, ExplainError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ExplainError::Io { path, source }
    };
    let layer_dir = out.join("layers");
    std::fs::create_dir_all(&layer_dir).map_err(io(&layer_dir))?;
    let mut layers = Vec::new();
    let mut names: Vec<&str> = e.layers.iter().map(|r| r.source.as_str()).collect();
    names.dedup();
    for name in names {
        let rows: Vec<&HeatRow> = e.layers.iter().filter(|r| r.source == name).collect();
        let canvas = paint::rows_sheet(e, &format!("{name}: attention received"), &rows)?;
        let path = layer_dir.join(format!("{}.png", file_stem(name)));
        canvas.save_png(&path).map_err(io(&path))?;
        layers.push(path);
    }
    let sheet = out.join("sheet.png");
    paint::summary_sheet(e)?
        .save_png(&sheet)
        .map_err(io(&sheet))?;
    let numbers = out.join("explain.json");
    let json = Numbers {
        model: &e.model,
        episode: &e.episode,
        span: e.span,
        predictions: e
            .heads
            .iter()
            .zip(&e.truth)
            .map(|(h, t)| PredictionJson {
                head: &h.head,
                predicted: &h.classes[h.predicted],
                truth: t.as_deref(),
                probabilities: h
                    .classes
                    .iter()
                    .map(|c| c.as_str())
                    .zip(h.probabilities.iter().copied())
                    .collect(),
            })
            .collect(),
        rows: e
            .rollout
            .iter()
            .chain(&e.cam)
            .chain(&e.features)
            .chain(&e.layers)
            .map(row_json)
            .collect(),
        unplaced: &e.unplaced,
    };
    let text = serde_json::to_string_pretty(&json).map_err(|e| ExplainError::Io {
        path: numbers.clone(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&numbers, text).map_err(io(&numbers))?;
    Ok(Written {
        sheet,
        layers,
        numbers,
    })
}

/// A map name as a file name: letters, digits, `.`, `-` and `_` kept.
fn file_stem(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}
