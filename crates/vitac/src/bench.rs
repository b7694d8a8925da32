//! `vitac bench --model NAME --preset P`: parameters, GFLOPs per forward,
//! inference latency at batch 1 (median and p99 over many runs), training
//! step time at batch 8, and samples per second. Random inputs of the
//! model's shapes; timings belong here and in notes, never in tests.

use std::time::Instant;

use vitac_data::prep::augment::Augment;
use vitac_data::rng::Rng;
use vitac_data::task::{InputKind, TaskSpec};
use vitac_models::burn::module::Module;
use vitac_models::burn::nn::loss::CrossEntropyLossConfig;
use vitac_models::burn::optim::{GradientsParams, ModuleOptimizer};
use vitac_models::burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use vitac_models::io::{expected_shape, Dim};
use vitac_models::{DataFacts, Inputs, ModelConfig};

use crate::batch::{BatchInput, HostBatch};
use crate::train::data::{for_each_batch, Loading};
use crate::train::norm::statistics;
use crate::train::{host_logits, init_model, samples, to_inputs, Source, TrainError};

#[derive(Debug, Clone)]
pub struct ModelBench {
    pub model: String,
    pub preset: String,
    pub parameters: usize,
    pub gflops: f64,
    pub latency_p50: f64,
    pub latency_p99: f64,
    pub runs: usize,
    pub train_step: f64,
    pub train_samples_per_s: f64,
    pub threads: usize,
    pub backend: String,
    /// GFLOP/s of the backend's best 1024^3 matmul on this machine ([`sgemm_peak`]).
    pub sgemm_peak: f64,
    /// Samples per second the host prepares for the task, and the simulator
    /// preset it read them from (None: no preset serves the task).
    pub host_preparation: Option<(String, f64)>,
}

impl ModelBench {
    /// GFLOP/s reached at batch 1.
    pub fn inference_gflops(&self) -> f64 {
        self.gflops / self.latency_p50
    }

    /// GFLOP/s reached in training, counting a step as three forward passes
    /// per sample (the backward pass costs about twice the forward).
    pub fn training_gflops(&self) -> f64 {
        3.0 * self.gflops * self.train_samples_per_s
    }
}

impl std::fmt::Display for ModelBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "model             {} ({} preset), {} backend, {} CPU threads",
            self.model, self.preset, self.backend, self.threads
        )?;
        writeln!(f, "parameters        {}", self.parameters)?;
        writeln!(f, "GFLOPs / forward  {:.3} (batch 1)", self.gflops)?;
        writeln!(
            f,
            "latency batch 1   p50 {:.2} ms, p99 {:.2} ms ({} runs)",
            1e3 * self.latency_p50,
            1e3 * self.latency_p99,
            self.runs
        )?;
        writeln!(
            f,
            "train step b=8    {:.1} ms ({:.1} samples/s)",
            1e3 * self.train_step,
            self.train_samples_per_s
        )?;
        writeln!(
            f,
            "achieved          inference {:.1} GFLOP/s, training {:.1} GFLOP/s (3 forward passes a sample); sgemm peak {:.0} GFLOP/s",
            self.inference_gflops(),
            self.training_gflops(),
            self.sgemm_peak
        )?;
        match &self.host_preparation {
            Some((preset, rate)) => write!(
                f,
                "host preparation  {rate:.0} samples/s ({preset} episodes, default augmentation)"
            ),
            None => write!(f, "host preparation  no simulator preset serves this task"),
        }
    }
}

/// Sizes the data would decide, for random inputs: 8 channels where the
/// spec leaves them to the data, 10 classes for an object head.
pub(crate) fn synthetic_facts(task: &TaskSpec) -> DataFacts {
    let mut facts = DataFacts::default();
    for input in &task.inputs {
        // Image streams of a kind stack along the height: one stream's worth.
        let stream_height = match &input.kind {
            InputKind::Clip { size, .. } | InputKind::Moments { size, .. } => Some(size.1),
            _ => None,
        };
        let shape = expected_shape(&input.kind)
            .iter()
            .enumerate()
            .map(|(i, d)| match (*d, stream_height) {
                (Dim::Is(n) | Dim::AtMost(n), _) => n,
                (Dim::Any, Some(h)) if i == 2 => h,
                (Dim::Any, _) => 8,
            })
            .collect();
        facts.shapes.insert(input.name.clone(), shape);
    }
    facts.head_classes = task
        .heads
        .iter()
        .map(|h| match h.label.class_names(&[]).len() {
            0 => 10,
            n => n,
        })
        .collect();
    facts
}

/// A batch of `b` random samples of the task's shapes (uniform in [0, 1]),
/// labels cycling through each head's classes.
pub(crate) fn random_batch(task: &TaskSpec, facts: &DataFacts, b: usize) -> HostBatch {
    let mut rng = Rng::stream(0, &[0xBE4C]);
    let inputs = task
        .inputs
        .iter()
        .map(|input| {
            let mut shape = vec![b];
            shape.extend(facts.shapes.get(&input.name).cloned().unwrap_or_default());
            let n: usize = shape.iter().product();
            BatchInput {
                name: input.name.clone(),
                mask: input.variable_length().then(|| vec![1.0; b * shape[1]]),
                shape,
                values: (0..n).map(|_| rng.uniform() as f32).collect(),
                keys: None,
            }
        })
        .collect();
    let labels = facts
        .head_classes
        .iter()
        .map(|&k| (0..b).map(|i| i % k.max(1)).collect())
        .collect();
    HostBatch {
        size: b,
        inputs,
        labels,
    }
}

/// Benchmarks a model preset; `runs` >= 50 inference runs at batch 1.
pub fn bench_model(
    model: &str,
    preset: &str,
    runs: usize,
    train_steps: usize,
    device: &Device,
) -> Result<ModelBench, TrainError> {
    crate::threads::on_pool(|| bench_on_pool(model, preset, runs, train_steps, device))
}

fn bench_on_pool(
    model: &str,
    preset: &str,
    runs: usize,
    train_steps: usize,
    device: &Device,
) -> Result<ModelBench, TrainError> {
    let mut cfg = ModelConfig::preset(model, preset)?;
    let task = cfg.task();
    let facts = synthetic_facts(&task);
    cfg.fit_to_data(&facts);
    let m = init_model(&cfg, device, 0)?.valid();
    let x = to_inputs(&random_batch(&task, &facts, 1), device)?;
    m.check_inputs(&x)?;
    let forward = |x: &Inputs| -> Result<(), TrainError> {
        for l in m.forward(x).logits {
            host_logits(l)?;
        }
        Ok(())
    };
    // Warm-up.
    for _ in 0..3 {
        forward(&x)?;
    }
    let mut t = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let s = Instant::now();
        forward(&x)?;
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    let pct = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize];
    let ad = device.clone().autodiff();
    let mut tm = init_model(&cfg, &ad, 0)?;
    // The engine's AdamW, as training uses it.
    let mut optim = ModuleOptimizer::from(vitac_models::optim::FusedAdamW::new(0.01));
    let ce = CrossEntropyLossConfig::new().init(&ad);
    let batch = random_batch(&task, &facts, 8);
    let xb = to_inputs(&batch, &ad)?;
    let ys: Vec<Tensor<1, Int>> = batch
        .labels
        .iter()
        .map(|y| {
            Tensor::from_data(
                TensorData::new(y.iter().map(|&v| v as i64).collect::<Vec<_>>(), [8]),
                &ad,
            )
        })
        .collect();
    let mut steps = Vec::new();
    for i in 0..train_steps.max(1) + 1 {
        let s = Instant::now();
        let logits = tm.forward(&xb).logits;
        let loss = logits
            .into_iter()
            .zip(ys.iter().cloned())
            .zip(&task.heads)
            .map(|((l, y), h)| ce.forward(l, y).mul_scalar(h.loss_weight))
            .reduce(|a, b| a + b)
            .ok_or_else(|| TrainError::Invalid("the model returned no logits".into()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &tm);
        tm = optim.step(1e-4, tm, grads);
        // The CPU backend runs eagerly; reading a value makes sure nothing is pending.
        let _ = ad.sync();
        if i > 0 {
            steps.push(s.elapsed().as_secs_f64());
        }
    }
    steps.sort_by(f64::total_cmp);
    let step = steps[steps.len() / 2];
    Ok(ModelBench {
        model: model.into(),
        preset: preset.into(),
        parameters: m.num_params(),
        gflops: cfg.flops() / 1e9,
        latency_p50: pct(0.5),
        latency_p99: pct(0.99),
        runs: t.len(),
        train_step: step,
        train_samples_per_s: 8.0 / step,
        threads: rayon::current_num_threads(),
        backend: format!("{device:?}"),
        sgemm_peak: sgemm_peak(device),
        host_preparation: host_preparation(&task),
    })
}

/// GFLOP/s of the best of six 1024 x 1024 x 1024 f32 matmuls on `device`
/// (2 n^3 FLOPs each): the ceiling a model's achieved figures are read against.
pub fn sgemm_peak(device: &Device) -> f64 {
    let n = 1024;
    let a = Tensor::<2>::random([n, n], Distribution::Default, device);
    let b = Tensor::<2>::random([n, n], Distribution::Default, device);
    let mut best = f64::INFINITY;
    for _ in 0..6 {
        let s = Instant::now();
        let c = a.clone().matmul(b.clone());
        let _ = c.into_data();
        best = best.min(s.elapsed().as_secs_f64());
    }
    2.0 * (n as f64).powi(3) / best / 1e9
}

/// Samples per second the engine's loader prepares for `task` (read, window,
/// resize, augment, normalise, collate; in parallel, as in training) from
/// 24 simulated episodes of the first preset whose episodes serve the task.
fn host_preparation(task: &TaskSpec) -> Option<(String, f64)> {
    let augment = Augment::default();
    for name in vitac_sim::presets::NAMES {
        let Ok(preset) = vitac_sim::Preset::by_name(name) else {
            continue;
        };
        let source = Source::Memory {
            name: name.into(),
            classes: preset.class_names(),
            episodes: vitac_sim::simulate(&preset, 24, 0, &|| {}),
            redraw: None,
        };
        let all: Vec<usize> = (0..24).collect();
        let Ok(refs) = samples(&source, task, &all) else {
            continue;
        };
        let Ok(norm) = statistics(&source, task, &refs) else {
            continue;
        };
        let how = Loading {
            task,
            norm: &norm,
            augment: Some(&augment),
            seed: 0,
            epoch: 0,
            batch: 8,
        };
        let start = Instant::now();
        let mut prepared = 0;
        let read = for_each_batch(&source, &how, &refs, |b| {
            prepared += b.size;
            Ok(())
        });
        if read.is_ok() && prepared > 0 {
            return Some((
                name.to_string(),
                prepared as f64 / start.elapsed().as_secs_f64(),
            ));
        }
    }
    None
}

/// One batch size of [`bench_attention`].
#[derive(Debug, Clone)]
pub struct AttentionTiming {
    pub batch: usize,
    /// Inference with the backend's fused kernel (no score matrix), seconds:
    /// what the chunked path is measured against.
    pub fused: f64,
    /// Inference on the explicit query-chunked path, seconds.
    pub chunked: f64,
    /// Forward and backward under autodiff, seconds.
    pub train: f64,
    /// Queries per chunk and the bytes of one chunk's scores.
    pub chunk_rows: usize,
    pub chunk_bytes: usize,
    /// Bytes of the whole score matrix `[B, N, N]` (what autodiff keeps).
    pub full_scores_bytes: usize,
    /// The process's peak resident memory after the three, bytes.
    pub peak_rss: usize,
}

/// `vitac bench attention`: VTFSA's fusion self-attention alone at N
/// positions of C channels (the paper's 7 x 7 maps: N = 2401, C = 1024, 32
/// key channels), per batch size.
#[derive(Debug, Clone)]
pub struct AttentionBench {
    pub positions: usize,
    pub channels: usize,
    pub key_channels: usize,
    pub budget_mib: usize,
    pub gflops_per_sample: f64,
    pub threads: usize,
    pub timings: Vec<AttentionTiming>,
}

impl std::fmt::Display for AttentionBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "self-attention    N = {} positions, C = {}, C~ = {}, budget {} MiB a chunk, {} CPU threads, {:.2} GFLOPs a sample",
            self.positions, self.channels, self.key_channels, self.budget_mib, self.threads, self.gflops_per_sample
        )?;
        writeln!(f, "| batch | fused inference | chunked inference | forward + backward | chunk (queries, MiB) | full scores MiB | peak RSS MiB |")?;
        writeln!(f, "|---|---|---|---|---|---|---|")?;
        let mib = |b: usize| b as f64 / (1u64 << 20) as f64;
        for t in &self.timings {
            writeln!(
                f,
                "| {} | {:.1} ms | {:.1} ms | {:.1} ms | {}, {:.0} | {:.0} | {:.0} |",
                t.batch,
                1e3 * t.fused,
                1e3 * t.chunked,
                1e3 * t.train,
                t.chunk_rows,
                mib(t.chunk_bytes),
                mib(t.full_scores_bytes),
                mib(t.peak_rss)
            )?;
        }
        Ok(())
    }
}

/// The process's peak resident set, bytes (0 where it cannot be read).
fn peak_rss() -> usize {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<usize>().ok())
        })
        .map_or(0, |kib| kib << 10)
}

/// Times the attention block at each batch size, smallest first (peak
/// memory only grows, so each row's peak includes the rows before it).
pub fn bench_attention(
    positions: usize,
    channels: usize,
    key_channels: usize,
    budget_mib: usize,
    batches: &[usize],
    device: &Device,
) -> Result<AttentionBench, TrainError> {
    use vitac_models::models::vtfsa::SelfAttention2d;
    crate::threads::on_pool(|| {
        let mut timings = Vec::new();
        for &b in batches {
            let block = crate::train::seeded(device, 0, || {
                SelfAttention2d::new(channels, key_channels, budget_mib, device)
            });
            let x = Tensor::<3>::random(
                [b, positions, channels],
                Distribution::Normal(0.0, 1.0),
                device,
            );
            let time = |f: &dyn Fn() -> Tensor<3>| -> Result<f64, TrainError> {
                host_logits(f().narrow(1, 0, 1).reshape([b, channels]))?;
                let t0 = Instant::now();
                host_logits(f().narrow(1, 0, 1).reshape([b, channels]))?;
                Ok(t0.elapsed().as_secs_f64())
            };
            let fused = time(&|| {
                use vitac_models::burn::tensor::ops::AttentionModuleOptions;
                let heads = |t: Tensor<3>| {
                    let [b, n, d] = t.dims();
                    t.reshape([b, 1, n, d])
                };
                let o = vitac_models::burn::tensor::module::attention(
                    heads(block.query.forward(x.clone())),
                    heads(block.key.forward(x.clone())),
                    heads(block.value.forward(x.clone())),
                    None,
                    None,
                    AttentionModuleOptions {
                        scale: Some(1.0),
                        ..Default::default()
                    },
                );
                o.reshape([b, positions, channels])
            })?;
            let chunked = time(&|| {
                let (q, k, v) = (
                    block.query.forward(x.clone()),
                    block.key.forward(x.clone()),
                    block.value.forward(x.clone()),
                );
                block.attend_chunked(q, k, v, false).0
            })?;
            let ad = device.clone().autodiff();
            let train_block = block.clone().fork(&ad);
            let xa = Tensor::<3>::from_inner(x.clone()).fork(&ad);
            let t0 = Instant::now();
            let (y, _) = train_block.forward(xa.require_grad(), false);
            let _grads = y.sum().backward();
            let train = t0.elapsed().as_secs_f64();
            let rows = block.chunk_rows(b, positions);
            timings.push(AttentionTiming {
                batch: b,
                fused,
                chunked,
                train,
                chunk_rows: rows,
                chunk_bytes: b * rows * positions * 4,
                full_scores_bytes: b * positions * positions * 4,
                peak_rss: peak_rss(),
            });
        }
        let (n, c, k) = (positions as f64, channels as f64, key_channels as f64);
        Ok(AttentionBench {
            positions,
            channels,
            key_channels,
            budget_mib,
            gflops_per_sample: 2.0 * (n * n * (k + c) + n * c * (2.0 * k + c)) / 1e9,
            threads: rayon::current_num_threads(),
            timings,
        })
    })
}
