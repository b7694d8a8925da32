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
