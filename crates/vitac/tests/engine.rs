//! The engine on task specs it was not written for: two heads on a
//! separable set, windows of a sequence with a known slip track, the split
//! kinds, and `--set` / `--device` at the command line. Episodes are made
//! by hand so each expected figure can be worked out.

use std::process::Command;

use vitac::data::rng::Rng;
use vitac::data::*;
use vitac::models::models::probe::ProbeConfig;
use vitac::models::ModelConfig;
use vitac::train::{self, Selection, Source, SplitKind, TrainConfig, TrainOptions};

fn stream(name: &str, kind: StreamKind, shape: Vec<usize>, t: Vec<f64>, v: Vec<f32>) -> Stream {
    Stream {
        info: StreamInfo {
            name: name.into(),
            kind,
            sensor: "test".into(),
            rate_hz: 50.0,
            sample_shape: shape,
            units: None,
            calibration: None,
        },
        t,
        data: StreamData::Array(v),
    }
}

fn episode(id: String, object: String, class_id: u32, hardness: Hardness) -> Episode {
    Episode {
        id,
        object: ObjectInfo {
            name: object,
            class_id,
            material: "foam".into(),
            hardness: Some(hardness),
            shape: "box".into(),
        },
        force: ForceParams {
            force_threshold_n: Some(5.0),
            gripper_width_mm: None,
        },
        labels: Labels::default(),
        phases: vec![],
        streams: vec![],
        hidden: Default::default(),
    }
}

/// 3 object classes x 3 hardness levels, `per` episodes each: a 10-sensor
/// force array at 50 Hz for 1.2 s where sensor 0 reads the class and
/// sensor 1 the hardness (plus noise), the others noise only.
fn recognition_set(per: usize) -> Source {
    let mut episodes = Vec::new();
    for c in 0..3u32 {
        for h in Hardness::ALL {
            for k in 0..per {
                let i = episodes.len();
                let mut rng = Rng::stream(5, &[i as u64]);
                let t: Vec<f64> = (0..60).map(|j| j as f64 * 0.02).collect();
                let v: Vec<f32> = (0..60 * 10)
                    .map(|j| {
                        let base = match j % 10 {
                            0 => c as f64,
                            1 => h.index() as f64,
                            _ => 0.0,
                        };
                        (base + 0.2 * rng.normal()) as f32
                    })
                    .collect();
                let mut ep = episode(
                    format!("ep{i:03}"),
                    format!("obj{c}-{}-{}", h.name(), k % 2),
                    c,
                    h,
                );
                ep.phases = vec![PhaseMarker::new(Phase::Grasp, 0.0, 1.2)];
                ep.streams = vec![stream("fsr", StreamKind::ForceArray, vec![10], t, v)];
                episodes.push(ep);
            }
        }
    }
    Source::Memory {
        name: "recognition (hand-made)".into(),
        classes: vec!["a".into(), "b".into(), "c".into()],
        episodes,
        redraw: None,
    }
}

/// `n` episodes, lift from 1.0 to 2.0 s; every other one slips from 1.45 s.
/// One 4 x 4 x 3 taxel array at 100 Hz whose first channel reads 1 while
/// slipping (plus noise).
fn slip_set(n: usize) -> Source {
    let episodes = (0..n)
        .map(|i| {
            let slips = i % 2 == 1;
            let mut rng = Rng::stream(9, &[i as u64]);
            let t: Vec<f64> = (0..200).map(|j| 0.005 + j as f64 * 0.01).collect();
            let flag = |x: f64| slips && x >= 1.45;
            let v: Vec<f32> = t
                .iter()
                .flat_map(|&x| {
                    let f = flag(x) as u8 as f64;
                    (0..48).map(move |ch| if ch == 0 { f } else { 0.0 })
                })
                .map(|b| (b + 0.1 * rng.normal()) as f32)
                .collect();
            let track_t: Vec<f64> = (0..41).map(|j| j as f64 * 0.05).collect();
            let slip = track_t.iter().map(|&x| flag(x) as u8).collect();
            let mut ep = episode(format!("s{i:03}"), format!("o{}", i % 5), 0, Hardness::Hard);
            ep.labels.slip = Some(SlipTrack { t: track_t, slip });
            ep.phases = vec![
                PhaseMarker::new(Phase::Grasp, 0.0, 1.0),
                PhaseMarker::new(Phase::Lift, 1.0, 2.0),
            ];
            ep.streams = vec![stream("taxel", StreamKind::Taxel, vec![16, 3], t, v)];
            ep
        })
        .collect();
    Source::Memory {
        name: "slip (hand-made)".into(),
        classes: vec!["o".into()],
        episodes,
        redraw: None,
    }
}

fn quiet() -> TrainOptions {
    TrainOptions {
        quiet: true,
        ..Default::default()
    }
}

#[test]
fn two_heads_train_on_both_losses_report_each_and_select_by_the_named_head() {
    let src = recognition_set(8);
    let mut cfg = TrainConfig::new(ModelConfig::Probe(ProbeConfig::recognition()));
    cfg.epochs = 12;
    cfg.lr = 1e-2;
    cfg.augment = None;
    cfg.patience = 0;
    cfg.selection = Selection::ValAccuracy;
    cfg.select_head = Some("hardness".into());
    let dir = tempfile::tempdir().unwrap();
    let out = vitac::runs::train_seeds(&cfg, &src, dir.path(), 1, &quiet())
        .unwrap()
        .remove(0);
    let test = out.test.as_ref().unwrap();
    assert_eq!(test.len(), 2);
    assert_eq!(
        (test[0].head.as_str(), test[1].head.as_str()),
        ("object", "hardness")
    );
    // Chance is 1/3 for both; the set is linearly separable through the pooling.
    for h in test {
        assert!(
            h.metrics.accuracy > 0.7,
            "{}: {:.3}",
            h.head,
            h.metrics.accuracy
        );
        assert_eq!(h.metrics.per_class.len(), 3);
    }
    // The best epoch is the one the hardness head's validation accuracy picks
    // (ties: its lower loss), worked out again from the history.
    let (mut best, mut acc, mut loss) = (0, -1.0, f64::INFINITY);
    for r in &out.history {
        assert_eq!(r.heads.len(), 2);
        let h = &r.heads[1];
        assert_eq!(h.head, "hardness");
        if Selection::ValAccuracy.improves((h.val_accuracy, h.val_loss), acc, loss) || best == 0 {
            (best, acc, loss) = (r.epoch, h.val_accuracy, h.val_loss);
        }
    }
    assert_eq!(out.best_epoch, best);
    let run = train::RunDir::new(dir.path());
    let saved: Vec<train::HeadMetrics> = train::read_json(&run.test_metrics()).unwrap();
    for (a, b) in saved.iter().zip(test) {
        assert_eq!(
            (&a.head, &a.metrics.confusion),
            (&b.head, &b.metrics.confusion)
        );
    }
    for head in ["object", "hardness"] {
        assert!(
            run.confusion(head, 2).exists(),
            "no confusion picture for {head}"
        );
    }
    let report = std::fs::read_to_string(run.report()).unwrap();
    assert!(report.contains("### head object") && report.contains("### head hardness"));
}

#[test]
fn windows_follow_the_slip_track_and_never_straddle_the_split() {
    let src = slip_set(24);
    let mut cfg = TrainConfig::new(ModelConfig::Probe(ProbeConfig::slip_window()));
    cfg.epochs = 6;
    cfg.lr = 1e-2;
    cfg.patience = 0;
    let split = train::make_split(&cfg, &src).unwrap();
    let task = cfg.model.task();
    let parts: Vec<Vec<vitac::batch::SampleRef>> = [&split.train, &split.val, &split.test]
        .iter()
        .map(|p| train::samples(&src, &task, p).unwrap())
        .collect();
    // Lift 1.0 - 2.0 s, windows of 0.3 s every 0.1 s reaching back before
    // the lift: ends 1.1 .. 2.0, 10 per episode.
    for (part, eps) in parts.iter().zip([&split.train, &split.val, &split.test]) {
        assert_eq!(part.len(), 10 * eps.len());
    }
    let episodes = |p: &[vitac::batch::SampleRef]| -> std::collections::BTreeSet<usize> {
        p.iter().map(|r| r.episode).collect()
    };
    let (tr, va, te) = (
        episodes(&parts[0]),
        episodes(&parts[1]),
        episodes(&parts[2]),
    );
    assert!(tr.is_disjoint(&va) && tr.is_disjoint(&te) && va.is_disjoint(&te));
    // Stratified by "slips at all": both kinds of episode in every part.
    for p in [&split.train, &split.val, &split.test] {
        assert!(p.iter().any(|i| i % 2 == 0) && p.iter().any(|i| i % 2 == 1));
    }
    let dir = tempfile::tempdir().unwrap();
    let out = train::train(&cfg, &src, dir.path(), &quiet()).unwrap();
    let m = &out.test.as_ref().unwrap()[0].metrics;
    assert_eq!(m.samples, 10 * split.test.len());
    // Slipping windows: ends 1.5 .. 2.0 of the slipping half, 6 / 20 of all;
    // the model must beat calling every window "no slip" (70 %).
    assert!(m.accuracy > 0.8, "accuracy {:.3}", m.accuracy);
    // A deployed model reads an episode without labels: one prediction a window.
    let mut ep = src.get(split.test[0]).unwrap().into_owned();
    ep.labels.slip = None;
    let device = vitac::models::burn::tensor::Device::flex();
    let preds = vitac::eval::predict_episode(dir.path(), &ep, &src.classes(), &device).unwrap();
    assert_eq!(preds.len(), 10);
    for p in &preds {
        let probs = &p.heads[0].probabilities;
        assert_eq!(p.heads[0].classes, vec!["no_slip", "slip"]);
        assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    }
}

#[test]
fn within_object_shares_every_object_and_held_out_objects_shares_none() {
    let src = recognition_set(8);
    let names = |idx: &[usize]| -> std::collections::BTreeSet<String> {
        idx.iter()
            .map(|&i| src.meta(i).unwrap().object.name.clone())
            .collect()
    };
    let mut cfg = TrainConfig::new(ModelConfig::Probe(ProbeConfig::recognition()));
    cfg.split = SplitKind::WithinObject {
        val: 0.25,
        test: 0.25,
    };
    let s = train::make_split(&cfg, &src).unwrap();
    let all = names(&(0..src.len()).collect::<Vec<_>>());
    assert_eq!(all.len(), 18);
    // 4 episodes an object: 1 test, 1 val, 2 train.
    assert_eq!(names(&s.train), all);
    assert_eq!(names(&s.test), all);
    cfg.split = SplitKind::HeldOutObjects {
        val_objects: 2,
        test_objects: 4,
    };
    let s = train::make_split(&cfg, &src).unwrap();
    let (tr, va, te) = (names(&s.train), names(&s.val), names(&s.test));
    assert_eq!((va.len(), te.len()), (2, 4));
    assert!(tr.is_disjoint(&te) && tr.is_disjoint(&va) && va.is_disjoint(&te));
}

#[test]
fn a_dataset_folder_gives_the_samples_of_the_same_episodes_in_memory() {
    // Window::All ends where the recording ends, which only the streams' timestamps tell.
    let Source::Memory {
        episodes,
        classes,
        name,
        ..
    } = recognition_set(1)
    else {
        unreachable!()
    };
    // The phase markers end at 0.6 s, the force array runs on to 1.18 s.
    let episodes: Vec<Episode> = episodes
        .into_iter()
        .map(|mut e| {
            e.phases = vec![PhaseMarker::new(Phase::Grasp, 0.0, 0.6)];
            e
        })
        .collect();
    let src = Source::Memory {
        name,
        classes,
        episodes: episodes.clone(),
        redraw: None,
    };
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("d");
    let w = DatasetWriter::create(&root).unwrap();
    for ep in &episodes {
        w.write_episode(ep, 3).unwrap();
    }
    let info = DatasetInfo {
        format_version: FORMAT_VERSION,
        name: "hand-made".into(),
        classes: vec!["a".into(), "b".into(), "c".into()],
        sensors: episodes[0].streams.iter().map(|s| s.info.clone()).collect(),
        tasks: vec!["object_class".into(), "hardness".into()],
        episodes: episodes.iter().map(|e| e.id.clone()).collect(),
        provenance: Provenance {
            generator: "engine test".into(),
            preset: None,
            seed: None,
            notes: Default::default(),
        },
    };
    let disk = Source::Disk(w.finish(&info).unwrap());
    let mut task = ProbeConfig::recognition().task;
    task.sampling = vitac::data::task::Sampling::Windows {
        within: vitac::data::prep::Window::All,
        length_s: 0.5,
        stride_s: 0.25,
        reach_back: false,
    };
    let all: Vec<usize> = (0..src.len()).collect();
    let a = train::samples(&src, &task, &all).unwrap();
    let b = train::samples(&disk, &task, &all).unwrap();
    assert_eq!(a, b);
    // Windows end at 0.5, 0.75 and 1.0 s, past the last phase marker.
    assert_eq!(a.len(), 3 * src.len());
}

#[test]
fn a_run_without_its_normalisation_statistics_is_refused() {
    let src = recognition_set(4);
    let mut cfg = TrainConfig::new(ModelConfig::Probe(ProbeConfig::recognition()));
    cfg.epochs = 1;
    let dir = tempfile::tempdir().unwrap();
    train::train(&cfg, &src, dir.path(), &quiet()).unwrap();
    let run = train::RunDir::new(dir.path());
    let mut saved: serde_json::Value = train::read_json(&run.config()).unwrap();
    assert!(saved["norm"]["tactile_image"]["mean"].is_array());
    saved.as_object_mut().unwrap().remove("norm");
    std::fs::write(run.config(), serde_json::to_string(&saved).unwrap()).unwrap();
    let e = vitac::eval::evaluate(
        dir.path(),
        &src,
        vitac::eval::EvalPart::Test,
        &vitac::models::burn::tensor::Device::flex(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("normalisation statistics") && e.contains("tactile_image"),
        "{e}"
    );
}

fn vitac(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vitac"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn set_rejects_unknown_keys_and_wrong_types_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = out.to_str().unwrap();
    let train = |extra: &[&str]| {
        let mut args = vec!["train", "--sim", "fruit-grasp", "--out", o, "--quiet"];
        args.extend_from_slice(extra);
        vitac(&args)
    };
    let (ok, err) = train(&["--set", "bogus=1"]);
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
    assert!(
        err.contains("no field \"bogus\"") && err.contains("frames"),
        "{err}"
    );
    let (ok, err) = train(&["--set", "frames=eight"]);
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
    assert!(
        err.contains("frames=eight") && err.contains("invalid type"),
        "{err}"
    );
    let (ok, err) = train(&["--set", "frm=half"]);
    assert!(
        !ok && err.contains("time-only") && err.contains("space-only"),
        "{err}"
    );
    // A value that parses but breaks the model is refused by its validation.
    let (ok, err) = train(&["--set", "force_params=3"]);
    assert!(!ok && err.contains("force_params"), "{err}");
    let (ok, err) = train(&["--model", "probe", "--set", "dim=0"]);
    assert!(!ok && err.contains("dim 0"), "{err}");
    assert!(
        !out.exists(),
        "nothing is written before the settings are checked"
    );
}

#[cfg(not(feature = "cuda"))]
#[test]
fn device_reaches_eval_predict_and_bench() {
    for args in [
        vec!["eval", "run", "--data", "data", "--device", "cuda"],
        vec!["predict", "run", "data/episodes/ep1", "--device", "cuda"],
        vec!["bench", "--model", "probe", "--device", "cuda"],
    ] {
        let (ok, err) = vitac(&args);
        assert!(!ok && err.trim().lines().count() == 1, "{err}");
        assert!(err.contains("--features cuda"), "{args:?}: {err}");
    }
}

/// A staged schedule through the engine: the first stage, encoders frozen,
/// leaves every encoder tensor (BatchNorm statistics included) as
/// initialised while the fusion trains; the second stage trains them.
#[test]
fn a_frozen_stage_keeps_the_encoders_and_the_next_stage_trains_them() {
    use std::collections::BTreeMap;
    use vitac::models::burn::tensor::Device;
    let p = vitac::sim::Preset::by_name("grasp-outcome").unwrap();
    let src = Source::Memory {
        name: "sim".into(),
        classes: p.class_names(),
        episodes: vitac::sim::simulate(&p, 24, 4, &|| {}),
        redraw: None,
    };
    let mut cfg = TrainConfig::new(ModelConfig::preset("vtfsa", "micro").unwrap());
    cfg.stages = ["1,1e-2,frozen=encoders", "1,1e-2"]
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    cfg.epochs = 2;
    cfg.patience = 0;
    cfg.selection = vitac::train::Selection::ValLoss;
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let tensors = snapshot;
    let initial = tensors(&train::init_model(&cfg.model, &device, cfg.seed).unwrap());
    let once = TrainOptions {
        stop_after: Some(1),
        ..quiet()
    };
    train::train(&cfg, &src, dir.path(), &once).unwrap();
    let (_, after_one) = vitac::eval::load_best(dir.path(), &device).unwrap();
    let after_one = tensors(&after_one);
    let changed = |a: &BTreeMap<String, Vec<f32>>, prefix: &str| {
        a.iter()
            .filter(|(k, v)| k.starts_with(prefix) && initial[*k] != **v)
            .count()
    };
    assert_eq!(changed(&after_one, "vision_encoder."), 0);
    assert_eq!(changed(&after_one, "tactile_encoder."), 0);
    assert!(
        changed(&after_one, "fc1.") > 0,
        "the fusion head trains in stage 1"
    );
    let resume = TrainOptions {
        resume: true,
        ..quiet()
    };
    let out = train::train(&cfg, &src, dir.path(), &resume).unwrap();
    assert_eq!(out.history.len(), 2);
    assert!(out.history.iter().all(|r| (r.lr - 1e-2).abs() < 1e-12));
    let run = vitac::train::RunDir::new(dir.path());
    let stored: TrainConfig = run.read_config().unwrap();
    let (model, _, _) = train::checkpoint::load(&run.last(), &stored, &device).unwrap();
    assert!(
        changed(&tensors(&model), "vision_encoder.") > 0,
        "stage 2 trains the encoders"
    );
}

/// A start that failed before its first epoch (its config written, no
/// checkpoint) leaves nothing to keep: training there again starts afresh,
/// while a folder with a finished epoch is refused.
#[test]
fn a_folder_whose_run_never_finished_an_epoch_starts_again() {
    let src = recognition_set(4);
    let mut cfg = TrainConfig::new(ModelConfig::Probe(ProbeConfig::recognition()));
    cfg.epochs = 1;
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.json"), "{}").unwrap();
    let out = train::train(&cfg, &src, dir.path(), &quiet()).unwrap();
    assert_eq!(out.history.len(), 1);
    let e = train::train(&cfg, &src, dir.path(), &quiet())
        .unwrap_err()
        .to_string();
    assert!(e.contains("already holds a run"), "{e}");
}

/// VTN's two steps through the engine: the judgers train while the
/// recognition part is frozen, then the second stage copies the judgers'
/// CNNs into the recognition branches when it starts (at a learning rate too
/// small to move them, so they must equal the frozen judgers' afterwards).
#[test]
fn a_stage_copies_one_part_into_another_when_it_starts() {
    use vitac::models::burn::tensor::Device;
    let p = vitac::sim::Preset::by_name("material").unwrap();
    let src = Source::Memory {
        name: "sim".into(),
        classes: p.class_names(),
        episodes: vitac::sim::simulate(&p, 54, 2, &|| {}),
        redraw: None,
    };
    let mut cfg = TrainConfig::new(ModelConfig::preset("vtn", "micro").unwrap());
    cfg.stages = [
        "1,1e-2,frozen=recognition",
        "1,1e-12,frozen=judgers,copy=vision_judger.cnn>vision_branch+tactile_judger.cnn>tactile_branch",
    ]
    .iter()
    .map(|s| s.parse().unwrap())
    .collect();
    cfg.epochs = 2;
    cfg.split = SplitKind::Stratified {
        head: Some("hardness".into()),
        val: 0.15,
        test: 0.2,
    };
    let dir = tempfile::tempdir().unwrap();
    train::train(&cfg, &src, dir.path(), &quiet()).unwrap();
    let run = vitac::train::RunDir::new(dir.path());
    let stored: TrainConfig = run.read_config().unwrap();
    let device = Device::flex();
    let (model, _, _) = train::checkpoint::load(&run.last(), &stored, &device).unwrap();
    let t = snapshot(&model);
    let mut compared = 0;
    for (k, v) in &t {
        for (branch, judger) in [
            ("vision_branch.", "vision_judger.cnn."),
            ("tactile_branch.", "tactile_judger.cnn."),
        ] {
            if let Some(rest) = k.strip_prefix(branch) {
                let j = &t[&format!("{judger}{rest}")];
                let d = v
                    .iter()
                    .zip(j)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(d < 1e-5, "{k} differs from the judger's by {d}");
                compared += 1;
            }
        }
    }
    assert!(compared >= 10, "{compared} tensors compared");
    // A copy between parts of different layouts is refused before training.
    cfg.stages[1].copy = vec![("vision_judger.cnn".into(), "tactile_branch".into())];
    let e = train::train(&cfg, &src, tempfile::tempdir().unwrap().path(), &quiet())
        .unwrap_err()
        .to_string();
    assert!(e.contains("copy vision_judger.cnn > tactile_branch"), "{e}");
}

/// Every tensor of `m` by path (running statistics synchronised), in Burn's names.
fn snapshot(m: &vitac::models::Model) -> std::collections::BTreeMap<String, Vec<f32>> {
    use vitac::models::burn::module::Module;
    use vitac::models::burn::store::{ModuleSnapshot, SafetensorsStore};
    let mut store = SafetensorsStore::from_bytes(None).skip_enum_variants(true);
    m.valid().save_into(&mut store).unwrap();
    let bytes = store.get_bytes().unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(k, v)| {
            let f = v
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
            (k, f.collect())
        })
        .collect()
}
