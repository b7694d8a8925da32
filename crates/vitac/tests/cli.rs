//! The binary reports bad input as one clear line and a non-zero exit, never a panic.

use std::process::Command;

fn vitac(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vitac"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn errors_are_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let (ok, _, err) = vitac(&[
        "simulate",
        "--preset",
        "banana",
        "--episodes",
        "2",
        "--out",
        d,
        "--quiet",
    ]);
    assert!(!ok);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("unknown preset \"banana\"") && err.contains("fruit-grasp"),
        "{err}"
    );
    let (ok, _, err) = vitac(&["inspect", &format!("{d}/missing")]);
    assert!(
        !ok && err.trim().lines().count() == 1 && err.contains("missing"),
        "{err}"
    );
    assert!(!err.contains("panicked"));
}

#[test]
fn simulate_inspect_show_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let d = data.to_str().unwrap();
    let (ok, out, err) = vitac(&[
        "simulate",
        "--preset",
        "fruit-grasp",
        "--episodes",
        "3",
        "--seed",
        "1",
        "--out",
        d,
        "--quiet",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote 3 episodes"));
    let (ok, out, _) = vitac(&["inspect", d]);
    assert!(ok && out.contains("valid: 3 episodes"), "{out}");
    // Writing again into the same folder is refused, not merged.
    let (ok, _, err) = vitac(&[
        "simulate",
        "--preset",
        "fruit-grasp",
        "--episodes",
        "3",
        "--out",
        d,
        "--quiet",
    ]);
    assert!(!ok && err.contains("already exists"), "{err}");
    let png = dir.path().join("s.png");
    let (ok, _, err) = vitac(&[
        "show",
        d,
        "--episode",
        "ep00001",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let (ok, _, err) = vitac(&[
        "show",
        d,
        "--episode",
        "../../etc",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("not allowed"), "{err}");
}

/// Copies the files a recording rig would leave of each simulated episode
/// (frame folder, timestamp files, the force series) into object / trial
/// folders, with a labels CSV: a recordings folder to import.
fn lay_out_as_recordings(data: &std::path::Path, src: &std::path::Path) {
    use std::fs;
    let ds = vitac::data::Dataset::open(data).unwrap();
    let mut labels = String::from("trial,hardness,vision_quality,hold_start,hold_end\n");
    for id in &ds.info.episodes {
        let ep = ds.load(id).unwrap();
        let from = data.join("episodes").join(id);
        let to = src.join(&ep.object.name).join(id);
        fs::create_dir_all(to.join("camera")).unwrap();
        for f in fs::read_dir(from.join("camera")).unwrap() {
            let f = f.unwrap();
            fs::copy(f.path(), to.join("camera").join(f.file_name())).unwrap();
        }
        for f in ["camera.t.csv", "force_array.npy", "force_array.t.csv"] {
            fs::copy(from.join(f), to.join(f)).unwrap();
        }
        let hold = ep.phase(vitac::data::Phase::Hold).unwrap();
        labels.push_str(&format!(
            "{}/{id},{},{},{},{}\n",
            ep.object.name,
            ep.object.hardness.unwrap().name(),
            ep.labels.quality["vision"].name(),
            hold.start,
            hold.end
        ));
    }
    fs::write(src.join("labels.csv"), labels).unwrap();
    fs::write(
        src.join("vitac-layout.toml"),
        r#"
name = "rig"
levels = ["object", "trial"]
[[streams]]
name = "camera"
kind = "rgb"
sensor = "rgb-camera"
path = "camera"
timestamps = "camera.t.csv"
rate_hz = 60.0
[[streams]]
name = "force_array"
kind = "force_array"
sensor = "fsr-10"
path = "force_array.npy"
timestamps = "force_array.t.csv"
units = "V"
calibration = "divider, 3.3 V"
[labels]
file = "labels.csv"
"#,
    )
    .unwrap();
}

#[test]
fn recordings_import_inspect_and_train() {
    let dir = tempfile::tempdir().unwrap();
    let path = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    let (data, src, imported, run) = (path("sim"), path("src"), path("imported"), path("run"));
    let args = [
        "simulate",
        "--preset",
        "material",
        "--episodes",
        "81",
        "--out",
        &data,
        "--quiet",
    ];
    let (ok, _, err) = vitac(&args);
    assert!(ok, "{err}");
    lay_out_as_recordings(
        dir.path().join("sim").as_path(),
        dir.path().join("src").as_path(),
    );
    let (ok, out, err) = vitac(&[
        "--quiet", "import", "--layout", "trials", &src, "--out", &imported,
    ]);
    assert!(
        ok && out.contains("wrote 81 episodes of 27 classes"),
        "{out}{err}"
    );
    let (ok, out, _) = vitac(&["inspect", &imported]);
    assert!(ok && out.contains("valid: 81 episodes"), "{out}");
    assert!(
        out.contains("force_array: V   calibration: divider, 3.3 V"),
        "{out}"
    );
    let train = [
        "--quiet",
        "train",
        "--model",
        "vtn",
        "--preset",
        "micro",
        "--data",
        &imported,
        "--split",
        "within-object",
        "--val-fraction",
        "0.34",
        "--test-fraction",
        "0.34",
        "--epochs",
        "1",
        "--out",
        &run,
    ];
    let (ok, out, err) = vitac(&train);
    assert!(ok && out.contains("hardness: test accuracy"), "{out}{err}");
    // Importing into the same folder again is refused, in one line.
    let (ok, _, err) = vitac(&[
        "--quiet", "import", "--layout", "trials", &src, "--out", &imported,
    ]);
    assert!(
        !ok && err.trim().lines().count() == 1 && err.contains("already exists"),
        "{err}"
    );
}

/// Slip runs of a per-step track as `START-END;...` (END: the first step
/// after the run, or the last step's time).
fn slip_intervals(track: &vitac::data::SlipTrack) -> String {
    let mut runs = Vec::new();
    let mut start = None;
    for (k, (&t, &s)) in track.t.iter().zip(&track.slip).enumerate() {
        match (s == 1, start) {
            (true, None) => start = Some(t),
            (false, Some(a)) => {
                runs.push(format!("{a}-{t}"));
                start = None;
            }
            _ => {}
        }
        if k + 1 == track.t.len() {
            if let Some(a) = start {
                runs.push(format!("{a}-{t}"));
            }
        }
    }
    match runs.is_empty() {
        true => "none".into(),
        false => runs.join(";"),
    }
}

/// Simulated episodes laid out as a rig records them: the GelSight frame
/// folder and its timestamps (and the camera's, with `camera`), and a labels
/// CSV with the grasp state, the commanded force, the phases and slip, as
/// intervals (even trials) or one flag for the whole trial (odd ones).
fn lay_out_recordings(data: &std::path::Path, src: &std::path::Path, camera: bool) {
    use std::fs;
    let ds = vitac::data::Dataset::open(data).unwrap();
    use vitac::data::Phase;
    let phases = [
        Phase::BeforeGrasp,
        Phase::Pinch,
        Phase::Slide,
        Phase::Grasp,
        Phase::Lift,
        Phase::Hold,
    ];
    let mut header = vec!["trial", "grasp_state", "force_n", "slip", "slip_intervals"];
    let columns: Vec<String> = phases
        .iter()
        .flat_map(|p| [format!("{}_start", p.name()), format!("{}_end", p.name())])
        .collect();
    header.extend(columns.iter().map(String::as_str));
    let mut labels = header.join(",") + "\n";
    for (k, id) in ds.info.episodes.iter().enumerate() {
        let ep = ds.load(id).unwrap();
        let from = data.join("episodes").join(id);
        let to = src.join(&ep.object.name).join(id);
        fs::create_dir_all(to.join("gelsight")).unwrap();
        for f in fs::read_dir(from.join("tactile")).unwrap() {
            let f = f.unwrap();
            fs::copy(f.path(), to.join("gelsight").join(f.file_name())).unwrap();
        }
        fs::copy(from.join("tactile.t.csv"), to.join("gelsight.t.csv")).unwrap();
        if camera {
            fs::create_dir_all(to.join("camera")).unwrap();
            for f in fs::read_dir(from.join("camera")).unwrap() {
                let f = f.unwrap();
                fs::copy(f.path(), to.join("camera").join(f.file_name())).unwrap();
            }
            fs::copy(from.join("camera.t.csv"), to.join("camera.t.csv")).unwrap();
        }
        let slip = ep.labels.slip.as_ref().unwrap();
        let (whole, intervals) = match k % 2 {
            0 => (String::new(), slip_intervals(slip)),
            _ => ((slip.slip.contains(&1) as u8).to_string(), String::new()),
        };
        let mut row = vec![
            format!("{}/{id}", ep.object.name),
            ep.labels
                .grasp_state
                .map(|g| g.name().to_string())
                .unwrap_or_default(),
            ep.force
                .force_threshold_n
                .map(|f| f.to_string())
                .unwrap_or_default(),
            whole,
            intervals,
        ];
        for p in phases {
            let m = ep.phase(p);
            row.push(m.map(|m| m.start.to_string()).unwrap_or_default());
            row.push(m.map(|m| m.end.to_string()).unwrap_or_default());
        }
        labels += &(row.join(",") + "\n");
    }
    fs::write(src.join("labels.csv"), labels).unwrap();
    let mut layout = String::from(
        "name = \"rig\"\nlevels = [\"object\", \"trial\"]\n[labels]\nfile = \"labels.csv\"\n\
         [[streams]]\nname = \"gelsight\"\nkind = \"tactile_image\"\nsensor = \"gelsight-mini\"\n\
         path = \"gelsight\"\ntimestamps = \"gelsight.t.csv\"\nrate_hz = 30.0\n",
    );
    if camera {
        layout += "[[streams]]\nname = \"camera\"\nkind = \"rgb\"\nsensor = \"webcam\"\n\
                   path = \"camera\"\ntimestamps = \"camera.t.csv\"\nrate_hz = 30.0\n";
    }
    fs::write(src.join("vitac-layout.toml"), layout).unwrap();
}

/// Simulates `episodes` of `preset`, lays them out (see
/// [`lay_out_recordings`]) and imports them into DIR/PRESET[-camera]-imported;
/// checks the slip labels came through.
fn import_recordings(dir: &std::path::Path, preset: &str, episodes: usize, camera: bool) -> String {
    let path = |p: String| dir.join(p).to_str().unwrap().to_string();
    let (data, src, imported) = (
        path(format!("{preset}-{camera}")),
        path(format!("{preset}-{camera}-src")),
        path(format!("{preset}-{camera}-imported")),
    );
    let n = episodes.to_string();
    let (ok, _, err) = vitac(&[
        "simulate",
        "--preset",
        preset,
        "--episodes",
        &n,
        "--out",
        &data,
        "--quiet",
    ]);
    assert!(ok, "{err}");
    lay_out_recordings(data.as_ref(), src.as_ref(), camera);
    let (ok, out, err) = vitac(&[
        "--quiet", "import", "--layout", "trials", &src, "--out", &imported,
    ]);
    assert!(ok, "{out}{err}");
    let (ok, out, _) = vitac(&["inspect", &imported]);
    assert!(ok && out.contains(&format!("valid: {n} episodes")), "{out}");
    // Whole-trial slip flags and slip intervals both become slip tracks.
    let (sim, imp) = (
        vitac::data::Dataset::open(&data).unwrap(),
        vitac::data::Dataset::open(&imported).unwrap(),
    );
    let runs_of = |t: &vitac::data::SlipTrack| {
        t.slip.windows(2).filter(|w| w[0] < w[1]).count() + t.slip[0] as usize
    };
    for (k, id) in sim.info.episodes.iter().enumerate() {
        let ep = sim.load(id).unwrap();
        let want = ep.labels.slip.unwrap();
        let name = format!("{}-{id}", ep.object.name);
        let got = imp.load(&name).unwrap().labels.slip.unwrap();
        match k % 2 {
            0 => assert_eq!(
                runs_of(&got),
                runs_of(&want),
                "{name}: one run per interval"
            ),
            _ => assert_eq!(got.slip, vec![want.slip.contains(&1) as u8], "{name}"),
        }
    }
    imported
}

#[test]
fn tactile_only_recordings_train_each_sequence_model() {
    let dir = tempfile::tempdir().unwrap();
    let path = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    // Grasp-state clips come from fruit grasps (the tactile stream covers
    // the exploration), slip windows from slip-gelsight (lift and hold).
    let grasps = import_recordings(dir.path(), "fruit-grasp", 12, false);
    let slips = import_recordings(dir.path(), "slip-gelsight", 8, false);
    // The tactile-only configuration of each sequence model; the fusion-only
    // models (early fusion, MulT) refuse a single modality by design.
    let runs: [(&str, &str, &[&str], &String); 4] = [
        ("str-cmfnet", "micro", &["modality=tactile"], &grasps),
        (
            "timesformer",
            "micro",
            &["inputs.modality=tactile"],
            &grasps,
        ),
        ("cnn-lstm", "micro", &["samples.modality=tactile"], &grasps),
        (
            "gvt",
            "small",
            &["modality=tactile", "tactile_format=images"],
            &slips,
        ),
    ];
    for (model, preset, sets, data) in runs {
        train_one_epoch(model, preset, sets, data, &path(&format!("run-{model}")));
    }
}

#[test]
fn camera_and_gelsight_recordings_train_the_fusion_baselines() {
    let dir = tempfile::tempdir().unwrap();
    let slips = import_recordings(dir.path(), "slip-gelsight", 8, true);
    for (model, set) in [
        ("mult", "inputs.tactile_format=images"),
        ("early-fusion", "inputs.tactile_format=images"),
        ("gvt", "tactile_format=images"),
    ] {
        let run = dir.path().join(format!("run-{model}"));
        let (ok, out, err) = vitac(&[
            "--quiet",
            "train",
            "--model",
            model,
            "--preset",
            "small",
            "--set",
            set,
            "--data",
            &slips,
            "--split",
            "stratified",
            "--val-fraction",
            "0.25",
            "--test-fraction",
            "0.25",
            "--epochs",
            "1",
            "--out",
            run.to_str().unwrap(),
        ]);
        assert!(ok && out.contains("test accuracy"), "{model}: {out}{err}");
    }
}

#[test]
fn every_experiment_runs_at_quick_size_and_an_interrupted_one_resumes() {
    use std::fs;
    let dir = tempfile::tempdir().unwrap();
    let (ok, out, _) = vitac(&["experiment", "--list"]);
    assert!(ok && out.contains("gvt-table4"), "{out}");
    for (name, _) in vitac::experiment::SPECS {
        let out = dir.path().join(name);
        let (ok, stdout, err) = vitac(&[
            "--quiet",
            "experiment",
            name,
            "--quick",
            "--seeds",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{name}: {stdout}{err}");
        let table = fs::read_to_string(out.join("table.md")).unwrap();
        for row in vitac::experiment::Spec::named(name).unwrap().rows {
            assert!(
                table.contains(&format!("| {} |", row.name)),
                "{name}: {}",
                row.name
            );
        }
        assert!(out.join("table.csv").exists() && out.join("table.png").exists());
    }
    // Two seeds; the last row's second seed lost, as an interruption leaves it.
    let out = dir.path().join("resume");
    let args = [
        "--quiet",
        "experiment",
        "gvt-table2",
        "--quick",
        "--seeds",
        "2",
        "--out",
        out.to_str().unwrap(),
    ];
    let (ok, stdout, err) = vitac(&args);
    assert!(
        ok && stdout.contains("trained 2 rows, kept 0 finished"),
        "{stdout}{err}"
    );
    let first = fs::read_to_string(out.join("table.md")).unwrap();
    let row = out.join("early-fusion");
    // Per-epoch records hold wall times: a retrained seed would not match.
    let seed0_history = fs::read_to_string(row.join("seed-0").join("metrics.jsonl")).unwrap();
    fs::remove_dir_all(row.join("seed-1")).unwrap();
    let (ok, stdout, err) = vitac(&args);
    assert!(
        ok && stdout.contains("trained 1 rows, kept 1 finished"),
        "{stdout}{err}"
    );
    let second = fs::read_to_string(out.join("table.md")).unwrap();
    assert_eq!(first, second, "the same table after resuming");
    assert_eq!(
        fs::read_to_string(row.join("seed-0").join("metrics.jsonl")).unwrap(),
        seed0_history,
        "the row's finished seed is kept, not trained again"
    );
    // Other seeds are not the finished rows.
    let mut one_seed = args;
    one_seed[5] = "1";
    let (ok, stdout, err) = vitac(&one_seed);
    assert!(
        ok && stdout.contains("trained 2 rows, kept 0 finished"),
        "{stdout}{err}"
    );
}

/// Trains `model` (`preset`, `sets`) for one epoch on `data` into `run`.
fn train_one_epoch(model: &str, preset: &str, sets: &[&str], data: &str, run: &str) {
    let mut args = vec!["--quiet", "train", "--model", model, "--preset", preset];
    for set in sets {
        args.extend(["--set", set]);
    }
    args.extend([
        "--data",
        data,
        "--split",
        "stratified",
        "--val-fraction",
        "0.25",
        "--test-fraction",
        "0.25",
        "--epochs",
        "1",
        "--out",
        run,
    ]);
    let (ok, out, err) = vitac(&args);
    assert!(ok && out.contains("test accuracy"), "{model}: {out}{err}");
}

/// The first episode folder of a dataset.
fn first_episode(data: &std::path::Path) -> String {
    let mut ids: Vec<_> = std::fs::read_dir(data.join("episodes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    ids.sort();
    ids[0].to_str().unwrap().to_string()
}

#[test]
fn explain_paints_the_rollout_of_str_cmfnet_and_the_cross_maps_of_gvt() {
    let dir = tempfile::tempdir().unwrap();
    let path = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    for (preset, n) in [("fruit-grasp", "8"), ("slip-taxel", "8")] {
        let args = [
            "simulate",
            "--preset",
            preset,
            "--episodes",
            n,
            "--out",
            &path(preset),
            "--quiet",
        ];
        let (ok, _, err) = vitac(&args);
        assert!(ok, "{err}");
    }
    train_one_epoch(
        "str-cmfnet",
        "micro",
        &[],
        &path("fruit-grasp"),
        &path("run-str"),
    );
    let episode = first_episode(&dir.path().join("fruit-grasp"));
    let out = path("explain-str");
    let (ok, stdout, err) = vitac(&["explain", &path("run-str"), &episode, "--out", &out]);
    assert!(ok, "{stdout}{err}");
    assert!(
        stdout.contains("2 rollout rows, 0 Grad-CAM rows, 0 feature rows"),
        "{stdout}"
    );
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("explain-str/explain.json")).unwrap(),
    )
    .unwrap();
    let rows = json["rows"].as_array().unwrap();
    let rollout: Vec<_> = rows.iter().filter(|r| r["source"] == "rollout").collect();
    assert_eq!(rollout.len(), 2, "one rollout row a stream");
    // The micro preset reads 4 frames; the rollout covers each.
    for r in &rollout {
        assert_eq!(r["share_per_frame"].as_array().unwrap().len(), 4, "{r}");
    }
    assert!(rows
        .iter()
        .any(|r| r["source"].as_str().unwrap().contains("vision_to_tactile")));
    let sheet = std::fs::read(dir.path().join("explain-str/sheet.png")).unwrap();
    assert_eq!(&sheet[1..4], b"PNG");
    assert!(
        std::fs::read_dir(dir.path().join("explain-str/layers"))
            .unwrap()
            .count()
            > 4
    );

    // GVT on taxel windows: cross maps over time steps; the window nearest 2.0 s.
    train_one_epoch("gvt", "small", &[], &path("slip-taxel"), &path("run-gvt"));
    let episode = first_episode(&dir.path().join("slip-taxel"));
    let out = path("explain-gvt");
    let (ok, stdout, err) = vitac(&[
        "explain",
        &path("run-gvt"),
        &episode,
        "--out",
        &out,
        "--at",
        "2.0",
    ]);
    assert!(ok, "{stdout}{err}");
    assert!(
        stdout
            .contains("0 rollout rows, 0 Grad-CAM rows, 0 feature rows, 2 attention maps painted"),
        "{stdout}"
    );
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("explain-gvt/explain.json")).unwrap(),
    )
    .unwrap();
    let end = json["span"][1].as_f64().unwrap();
    assert!((end - 2.0).abs() < 0.06, "window ends at {end}");

    // A CNN model: Grad-CAM of its per-frame CNNs, one row a modality.
    train_one_epoch(
        "cnn-lstm",
        "micro",
        &[],
        &path("fruit-grasp"),
        &path("run-cnn"),
    );
    let episode = first_episode(&dir.path().join("fruit-grasp"));
    let out = path("explain-cnn");
    let (ok, stdout, err) = vitac(&["explain", &path("run-cnn"), &episode, "--out", &out]);
    assert!(
        ok && stdout.contains("0 rollout rows, 2 Grad-CAM rows"),
        "{stdout}{err}"
    );
    // VTFSA: its slice attention on both images, Fig. 8's strongest
    // channels; its direct-fusion baseline, Grad-CAM of both encoders.
    let outcome = path("grasp-outcome");
    let args = [
        "simulate",
        "--preset",
        "grasp-outcome",
        "--episodes",
        "8",
        "--out",
        &outcome,
        "--quiet",
    ];
    assert!(vitac(&args).0);
    let outcome_episode = first_episode(&dir.path().join("grasp-outcome"));
    for (sets, expect) in [
        (
            &[][..],
            "0 rollout rows, 0 Grad-CAM rows, 2 feature rows, 1 attention maps painted",
        ),
        (
            &["fusion=direct"][..],
            "0 rollout rows, 2 Grad-CAM rows, 0 feature rows",
        ),
    ] {
        let run = path(&format!("run-vtfsa{}", sets.len()));
        train_one_epoch("vtfsa", "micro", sets, &outcome, &run);
        let out = path(&format!("explain-vtfsa{}", sets.len()));
        let (ok, stdout, err) = vitac(&["explain", &run, &outcome_episode, "--out", &out]);
        assert!(ok && stdout.contains(expect), "{sets:?}: {stdout}{err}");
    }
    // VTN: Grad-CAM of its camera and tactile-image branches.
    let material = path("material");
    let args = [
        "simulate",
        "--preset",
        "material",
        "--episodes",
        "81",
        "--out",
        &material,
        "--quiet",
    ];
    assert!(vitac(&args).0);
    let run = path("run-vtn");
    let train = [
        "--quiet",
        "train",
        "--model",
        "vtn",
        "--preset",
        "micro",
        "--data",
        &material,
        "--split",
        "within-object",
        "--val-fraction",
        "0.34",
        "--test-fraction",
        "0.34",
        "--epochs",
        "1",
        "--out",
        &run,
    ];
    let (ok, stdout, err) = vitac(&train);
    assert!(ok, "{stdout}{err}");
    let vtn_episode = first_episode(&dir.path().join("material"));
    let (ok, stdout, err) = vitac(&["explain", &run, &vtn_episode, "--out", &path("explain-vtn")]);
    assert!(
        ok && stdout.contains("0 rollout rows, 2 Grad-CAM rows"),
        "{stdout}{err}"
    );
    // TimeSformer (a CLS token a frame): rolled out from the CLS tokens.
    train_one_epoch(
        "timesformer",
        "micro",
        &[],
        &path("fruit-grasp"),
        &path("run-tsf"),
    );
    let out = path("explain-tsf");
    let (ok, stdout, err) = vitac(&["explain", &path("run-tsf"), &episode, "--out", &out]);
    assert!(ok && stdout.contains("2 rollout rows"), "{stdout}{err}");
    // ViViT's factorised heads: rolled out like STR-CMFNet, per stream.
    train_one_epoch(
        "vivit",
        "micro",
        &[],
        &path("fruit-grasp"),
        &path("run-vivit"),
    );
    let out = path("explain-vivit");
    let (ok, stdout, err) = vitac(&["explain", &path("run-vivit"), &episode, "--out", &out]);
    assert!(ok && stdout.contains("2 rollout rows"), "{stdout}{err}");
    // A model with neither: one clear line.
    train_one_epoch(
        "early-fusion",
        "small",
        &[],
        &path("slip-taxel"),
        &path("run-ef"),
    );
    let slip_episode = first_episode(&dir.path().join("slip-taxel"));
    let (ok, _, err) = vitac(&[
        "explain",
        &path("run-ef"),
        &slip_episode,
        "--out",
        &path("x"),
    ]);
    assert!(
        !ok && err.trim().lines().count() == 1 && err.contains("no attention maps"),
        "{err}"
    );
}
