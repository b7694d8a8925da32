//! The engine end to end on tiny models: real gradient flow (a micro
//! STR-CMFNet overfits 32 episodes), exact resume, and `eval` reproducing
//! the metrics a run reported.

use vitac::eval::{self, EvalPart};
use vitac::models::burn::tensor::Device;
use vitac::models::models::str_cmfnet::StrCmfNetConfig;
use vitac::models::ModelConfig;
use vitac::sim::Preset;
use vitac::train::{self, Source, TrainConfig, TrainOptions};

fn source(n: usize, seed: u64) -> Source {
    let p = Preset::by_name("fruit-grasp").unwrap();
    Source::Memory {
        name: "sim".into(),
        classes: p.class_names(),
        episodes: vitac::sim::simulate(&p, n, seed, &|| {}),
        redraw: None,
    }
}

/// Counts its calls and hands out fresh simulated episodes of the same object.
struct CountingRedraw {
    preset: Preset,
    count: usize,
    calls: std::sync::atomic::AtomicUsize,
}

impl train::data::Redraw for CountingRedraw {
    fn redraw(
        &self,
        epoch: u64,
        index: usize,
        within: Option<vitac::data::prep::Window>,
    ) -> vitac::data::Episode {
        self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let i = vitac::sim::online_index(&self.preset, self.count, epoch, index);
        let frames = within.map_or(vitac::sim::Frames::All, vitac::sim::Frames::Within);
        vitac::sim::episode_with(&self.preset, 3, i, frames)
    }
}

fn micro_config(epochs: usize) -> TrainConfig {
    let mut c = TrainConfig::new(ModelConfig::StrCmfnet(StrCmfNetConfig::micro()));
    c.epochs = epochs;
    c.lr = 3e-3;
    c.batch_size = 8;
    c.augment = None;
    c.patience = 0;
    c.warmup_epochs = 1;
    c.split = train::SplitKind::Stratified {
        head: None,
        val: 0.1,
        test: 0.1,
    };
    c
}

#[test]
fn micro_model_overfits_32_episodes() {
    let src = source(32, 3);
    let dir = tempfile::tempdir().unwrap();
    // Full batch, constant learning rate: 100 steps of pure optimisation.
    let mut cfg = micro_config(100);
    cfg.batch_size = 32;
    cfg.min_lr_ratio = 1.0;
    cfg.warmup_epochs = 0;
    let out = train::train(
        &cfg,
        &src,
        dir.path(),
        &TrainOptions {
            quiet: true,
            ..Default::default()
        },
    )
    .unwrap();
    let run = train::RunDir::new(dir.path());
    let split = run.read_split().unwrap();
    let saved = run.read_config().unwrap();
    let device = Device::flex();
    let (model, _, _) = train::checkpoint::load(&run.last(), &saved, &device).unwrap();
    let samples = train::samples(&src, &saved.model.task(), &split.train).unwrap();
    let p = train::predict(&model, &src, &samples, &saved.norm, 8, &device).unwrap();
    let h = &p.heads[0];
    let acc = h
        .labels
        .iter()
        .zip(&h.predicted)
        .filter(|(a, b)| a == b)
        .count() as f64
        / h.labels.len() as f64;
    let first = out.history.first().unwrap().train_loss;
    let last = out.history.last().unwrap().train_loss;
    assert!(
        acc == 1.0,
        "training accuracy {acc} (loss {first} -> {last})"
    );
    assert!(last < 0.2 * first, "loss fell from {first} to {last}");
}

#[test]
fn resume_ends_where_the_uninterrupted_run_ends_and_eval_reproduces_it() {
    let src = source(40, 4);
    let cfg = micro_config(4);
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let quiet = TrainOptions {
        quiet: true,
        ..Default::default()
    };
    let full = train::train(&cfg, &src, a.path(), &quiet).unwrap();
    let part = train::train(
        &cfg,
        &src,
        b.path(),
        &TrainOptions {
            stop_after: Some(2),
            ..quiet.clone()
        },
    )
    .unwrap();
    assert_eq!(part.history.len(), 2);
    assert!(
        part.test.is_none(),
        "an interrupted run has no test metrics yet"
    );
    let resumed = train::train(
        &cfg,
        &src,
        b.path(),
        &TrainOptions {
            resume: true,
            ..quiet.clone()
        },
    )
    .unwrap();
    // Same metrics epoch by epoch; losses agree to float rounding (the CPU backend's
    // parallel reductions are not bit-stable), wall times of course differ.
    assert_eq!(resumed.history.len(), full.history.len());
    for (r, f) in resumed.history.iter().zip(&full.history) {
        assert_eq!(
            (
                r.epoch,
                r.lr,
                r.train_accuracy,
                r.val_accuracy,
                r.val_macro_f1
            ),
            (
                f.epoch,
                f.lr,
                f.train_accuracy,
                f.val_accuracy,
                f.val_macro_f1
            )
        );
        assert!(
            (r.train_loss - f.train_loss).abs() < 1e-6 && (r.val_loss - f.val_loss).abs() < 1e-6,
            "{r:?} vs {f:?}"
        );
    }
    assert_eq!(resumed.test, full.test);
    // `eval` on the run reproduces its reported test metrics.
    let again = eval::evaluate(a.path(), &src, EvalPart::Test, &Device::flex()).unwrap();
    assert_eq!(Some(again), full.test);
    // A second run into the same folder is refused rather than mixed in.
    let e = train::train(&cfg, &src, a.path(), &quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("already holds a run"), "{e}");
}

/// Online mode: every epoch after the first trains on fresh episodes (one
/// draw per training episode and epoch), evaluation keeps the fixed ones,
/// and the run is the same when repeated.
#[test]
fn online_mode_draws_fresh_training_episodes_each_epoch() {
    let p = Preset::by_name("fruit-grasp").unwrap();
    let n = 30;
    let redraw = std::sync::Arc::new(CountingRedraw {
        preset: p.clone(),
        count: n,
        calls: Default::default(),
    });
    let online = |redraw: std::sync::Arc<CountingRedraw>| Source::Memory {
        name: "sim online".into(),
        classes: p.class_names(),
        episodes: vitac::sim::simulate(&p, n, 3, &|| {}),
        redraw: Some(redraw),
    };
    let cfg = micro_config(3);
    let quiet = TrainOptions {
        quiet: true,
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let a = train::train(&cfg, &online(redraw.clone()), dir.path(), &quiet).unwrap();
    let split = train::RunDir::new(dir.path()).read_split().unwrap();
    assert_eq!(
        redraw.calls.load(std::sync::atomic::Ordering::SeqCst),
        2 * split.train.len(),
        "epochs 2 and 3 draw every training episode once"
    );
    let fixed_dir = tempfile::tempdir().unwrap();
    let fixed = train::train(&cfg, &source(n, 3), fixed_dir.path(), &quiet).unwrap();
    // Epoch 1 sees the same episodes either way; later epochs do not.
    assert_eq!(a.history[0].train_loss, fixed.history[0].train_loss);
    assert_ne!(a.history[2].train_loss, fixed.history[2].train_loss);
    let again_dir = tempfile::tempdir().unwrap();
    let again = train::train(&cfg, &online(redraw.clone()), again_dir.path(), &quiet).unwrap();
    let losses =
        |o: &train::TrainOutcome| o.history.iter().map(|r| r.train_loss).collect::<Vec<_>>();
    assert_eq!(losses(&a), losses(&again));
    // The runs above draw epochs 2 and 3 while the epoch before trains; one
    // resumed an epoch at a time draws each when it starts: the same run.
    let stepped_dir = tempfile::tempdir().unwrap();
    let mut stepped = None;
    for k in 0..3 {
        let one_epoch = TrainOptions {
            quiet: true,
            stop_after: Some(1),
            resume: k > 0,
            ..Default::default()
        };
        let source = online(redraw.clone());
        stepped = Some(train::train(&cfg, &source, stepped_dir.path(), &one_epoch).unwrap());
    }
    assert_eq!(losses(&a), losses(&stepped.unwrap()));
}

/// Runs of two seeds on one split (`split_seed`) pair sample by sample in
/// `compare`; a run on another split is refused, not compared unpaired.
#[test]
fn compare_pairs_runs_on_one_split_and_refuses_others() {
    use vitac::compare::{compare, Row};
    let src = source(40, 6);
    let quiet = TrainOptions {
        quiet: true,
        ..Default::default()
    };
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    for (k, dir) in dirs.iter().enumerate() {
        let mut cfg = micro_config(1);
        cfg.seed = k as u64;
        // The third run keeps its own split.
        cfg.split_seed = (k < 2).then_some(7);
        train::train(&cfg, &src, dir.path(), &quiet).unwrap();
    }
    let row = |name: &str, k: usize| Row {
        name: name.into(),
        runs: vec![dirs[k].path().to_path_buf()],
    };
    let table = compare(&[row("a", 0), row("b", 1)], "a", None, Some("safe")).unwrap();
    let saved: train::SamplePredictions =
        train::read_json(&train::RunDir::new(dirs[0].path()).test_predictions()).unwrap();
    assert_eq!(table.samples, saved.samples.len());
    let b = &table.rows[1];
    let d = b.against_reference.as_ref().unwrap();
    // The difference is the accuracies' difference, from discordant counts.
    let diff = b.accuracy.0 - table.rows[0].accuracy.0;
    assert!(
        (d.difference - diff).abs() < 1e-9,
        "{} vs {diff}",
        d.difference
    );
    assert!(
        ((d.row_only as f64 - d.reference_only as f64) / table.samples as f64 - diff).abs() < 1e-9
    );
    let e = compare(&[row("a", 0), row("c", 2)], "a", None, None).unwrap_err();
    assert!(e.to_string().contains("other samples"), "{e}");
}
