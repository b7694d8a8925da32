//! `vitac bench --model NAME --preset P`: parameters, GFLOPs per forward,
//! inference latency at batch 1 (median and p99 over many runs), training
//! step time at batch 8, and samples per second. Random inputs of the
//! model's shapes; timings belong here and in notes, never in tests.

use std::time::Instant;

use vitac_models::burn::module::Module;
use vitac_models::burn::nn::loss::CrossEntropyLossConfig;
use vitac_models::burn::optim::{AdamWConfig, GradientsParams};
use vitac_models::burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use vitac_models::{Inputs, ModelConfig};

use crate::batch::WindowName;
use crate::runs::task_for;
use crate::train::{init_model, TrainError};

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
}

impl std::fmt::Display for ModelBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "model             {} ({} preset), CPU flex backend, {} threads",
            self.model, self.preset, self.threads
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
        write!(
            f,
            "train step b=8    {:.1} ms ({:.1} samples/s)",
            1e3 * self.train_step,
            self.train_samples_per_s
        )
    }
}

fn random_inputs(cfg: &ModelConfig, b: usize, device: &Device) -> Inputs {
    let task = task_for(cfg, WindowName::Exploration, 1);
    let clip = |size: Option<(usize, usize)>| {
        size.map(|(w, h)| {
            Tensor::<5>::random(
                [b, task.frames, 3, h, w],
                Distribution::Uniform(0.0, 1.0),
                device,
            )
        })
    };
    Inputs {
        vision: clip(task.vision),
        tactile: clip(task.tactile),
        force: Some(Tensor::random(
            [b, 1],
            Distribution::Uniform(4.0, 16.0),
            device,
        )),
    }
}

/// Benchmarks a model preset; `runs` >= 50 inference runs at batch 1.
pub fn bench_model(
    model: &str,
    preset: &str,
    runs: usize,
    train_steps: usize,
) -> Result<ModelBench, TrainError> {
    let cfg = ModelConfig::preset(model, preset)?;
    let device = Device::flex();
    let m = init_model(&cfg, &device, 0)?.valid();
    let x = random_inputs(&cfg, 1, &device);
    m.check_inputs(&x)?;
    // Warm-up.
    for _ in 0..3 {
        crate::train::host_logits(m.forward(&x).logits.remove(0))?;
    }
    let mut t = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let s = Instant::now();
        crate::train::host_logits(m.forward(&x).logits.remove(0))?;
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    let pct = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize];
    let ad = device.autodiff();
    let mut tm = init_model(&cfg, &ad, 0)?;
    let mut optim = AdamWConfig::new().with_weight_decay(0.01).init();
    let ce = CrossEntropyLossConfig::new().init(&ad);
    let xb = random_inputs(&cfg, 8, &ad);
    let y = Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 1, 2, 0, 1, 2, 0, 1], [8]), &ad);
    let mut steps = Vec::new();
    for i in 0..train_steps.max(1) + 1 {
        let s = Instant::now();
        let loss = ce.forward(tm.forward(&xb).logits.remove(0), y.clone());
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
    })
}
