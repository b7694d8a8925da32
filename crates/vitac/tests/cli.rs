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
