//! The `trials` importer on a folder of real-format files this test makes:
//! frames, timestamps, series and labels must come back exactly, and bad
//! input must fail with one clear message and leave nothing behind.

use std::fs;
use std::path::Path;

use npyz::WriterBuilder;

use vitac_data::format::png_io::encode_rgb;
use vitac_data::format::trials::{import, TrialsLayout};
use vitac_data::{Dataset, Hardness, Outcome, StreamKind};

const LAYOUT: &str = r#"
name = "bench-grasps"
levels = ["object", "trial"]
notes = { rig = "test bench" }

[[streams]]
name = "camera"
kind = "rgb"
sensor = "webcam"
path = "camera"
timestamps = "camera_stamps.txt"

[[streams]]
name = "gelsight_left"
kind = "tactile_image"
sensor = "gelsight-mini"
path = "gelsight"
rate_hz = 25.0

[[streams]]
name = "force"
kind = "force_array"
sensor = "fsr-2"
path = "force.csv"
time_column = "stamp_ms"
time_unit = "ms"
units = "V"
calibration = "V = 3.3 F / (F + 2 N)"

[[streams]]
name = "taxel"
kind = "taxel"
sensor = "xela-2x2"
path = "taxel.npy"
rate_hz = 100.0
sample_shape = [4, 3]

[labels]
file = "labels.csv"
markers = { DROPPED = { outcome = "failure" } }
"#;

/// Frame k of a stream: a w x h gradient that differs per k and per trial.
fn frame(w: usize, h: usize, k: usize, trial: usize) -> Vec<u8> {
    (0..w * h * 3)
        .map(|i| ((i * 7 + k * 31 + trial * 53) % 256) as u8)
        .collect()
}

fn grey_png(w: usize, h: usize, px: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().unwrap();
    wr.write_image_data(px).unwrap();
    wr.finish().unwrap();
    out
}

fn npy_f64(shape: &[u64], values: &[f64]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::<f64>::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut out)
        .begin_nd()
        .unwrap();
    w.extend(values.iter().copied()).unwrap();
    w.finish().unwrap();
    out
}

/// Camera epoch time of frame k of trial n, seconds.
fn camera_time(n: usize, k: usize) -> f64 {
    1_700_000_000.0 + n as f64 * 100.0 + 0.040 * k as f64
}

/// Writes trial `n` of `object` (3 camera frames, GelSight frames 0, 1, 3
/// (frame 2 dropped), 4 force rows, 5 taxel samples).
fn write_trial(src: &Path, object: &str, n: usize) {
    let dir = src.join(object).join(format!("trial_{n:02}"));
    fs::create_dir_all(dir.join("camera")).unwrap();
    fs::create_dir_all(dir.join("gelsight")).unwrap();
    let mut stamps = String::from("time_s\n");
    for k in 0..3 {
        fs::write(
            dir.join(format!("camera/img_{k:04}.png")),
            encode_rgb(6, 4, &frame(6, 4, k, n)),
        )
        .unwrap();
        stamps.push_str(&format!("{:.3}\n", camera_time(n, k)));
    }
    fs::write(dir.join("camera_stamps.txt"), stamps).unwrap();
    for k in [0usize, 1, 3] {
        let grey: Vec<u8> = (0..5 * 5).map(|i| (i * 9 + k * 17 + n) as u8).collect();
        fs::write(
            dir.join(format!("gelsight/frame_{k}.png")),
            grey_png(5, 5, &grey),
        )
        .unwrap();
    }
    let mut csv = String::from("stamp_ms,f0,f1\n");
    for k in 0..4 {
        let t_ms = camera_time(n, 0) * 1e3 + 10.0 * k as f64 + 5.0;
        csv.push_str(&format!(
            "{t_ms:.1},{},{}\n",
            0.5 * k as f64,
            1.0 + n as f64
        ));
    }
    fs::write(dir.join("force.csv"), csv).unwrap();
    let taxel: Vec<f64> = (0..5 * 12).map(|i| i as f64 * 0.125 + n as f64).collect();
    fs::write(dir.join("taxel.npy"), npy_f64(&[5, 4, 3], &taxel)).unwrap();
}

fn make_source(src: &Path) {
    write_trial(src, "mug", 1);
    write_trial(src, "mug", 2);
    write_trial(src, "sponge", 3);
    fs::write(src.join("vitac-layout.toml"), LAYOUT).unwrap();
    let t0 = camera_time(1, 0);
    fs::write(
        src.join("labels.csv"),
        format!(
            "trial,outcome,hardness,force_n,slip_intervals,lift_start,lift_end\n\
             mug/trial_01,success,hard,4.5,{:.3}-{:.3},{:.3},{:.3}\n\
             trial_02,1,hard,,,,\n\
             sponge/trial_03,success,soft,2.0,,,\n",
            t0 + 0.02,
            t0 + 0.06,
            t0 + 0.01,
            t0 + 0.07
        ),
    )
    .unwrap();
    fs::write(src.join("sponge/trial_03/DROPPED"), "").unwrap();
}

/// A temporary folder with the source made, its layout read, and the output path.
fn prepared() -> (
    tempfile::TempDir,
    std::path::PathBuf,
    TrialsLayout,
    std::path::PathBuf,
) {
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    make_source(&src);
    let layout = TrialsLayout::read(&src.join("vitac-layout.toml")).unwrap();
    (dir, src, layout, out)
}

#[test]
fn imports_frames_times_series_and_labels_exactly() {
    let (_dir, src, layout, out) = prepared();
    let mut calls = Vec::new();
    let summary = import(&src, &layout, &out, |done, total| calls.push((done, total))).unwrap();
    assert_eq!(summary.episodes, 3);
    assert_eq!(calls, vec![(1, 3), (2, 3), (3, 3)]);
    assert_eq!(
        summary.classes,
        vec!["mug".to_string(), "sponge".to_string()]
    );

    let ds = Dataset::open(&out).unwrap();
    assert_eq!(
        ds.info.episodes,
        vec!["mug-trial_01", "mug-trial_02", "sponge-trial_03"]
    );
    assert_eq!(ds.info.provenance.notes["rig"], "test bench");
    let ep = ds.load("mug-trial_01").unwrap();
    assert_eq!(ep.object.name, "mug");
    assert_eq!(ep.object.hardness, Some(Hardness::Hard));
    assert_eq!(ep.force.force_threshold_n, Some(4.5));
    assert_eq!(ep.labels.outcome, Some(Outcome::Success));

    // Camera: frames in order, byte for byte; times from the file, shifted
    // to the trial's first sample (the camera's first frame here).
    let cam = ep.stream("camera").unwrap();
    assert_eq!(cam.info.sample_shape, vec![4, 6, 3]);
    for k in 0..3 {
        assert_eq!(cam.frame(k).unwrap(), frame(6, 4, k, 1).as_slice());
        let want = camera_time(1, k) - camera_time(1, 0);
        assert!((cam.t[k] - want).abs() < 1e-5, "{} vs {want}", cam.t[k]);
    }
    // GelSight: grey frames become RGB; times from the frame numbers at
    // 25 Hz, so the dropped frame 2 leaves a gap; sample 0 at the trial's
    // earliest recorded time (the camera's first frame).
    let gel = ep.stream("gelsight_left").unwrap();
    assert_eq!(gel.len(), 3);
    let grey3: Vec<u8> = (0..25).map(|i| (i * 9 + 3 * 17 + 1) as u8).collect();
    let rgb3: Vec<u8> = grey3.iter().flat_map(|&g| [g, g, g]).collect();
    assert_eq!(gel.frame(2).unwrap(), rgb3.as_slice());
    assert_eq!(gel.t, vec![0.0, 0.04, 0.12]);

    // Force: values from the CSV, times from its ms column.
    let force = ep.stream("force").unwrap();
    assert_eq!(force.info.units.as_deref(), Some("V"));
    assert_eq!(
        force.info.calibration.as_deref(),
        Some("V = 3.3 F / (F + 2 N)")
    );
    assert_eq!(force.sample(3).unwrap(), &[1.5, 2.0]);
    assert!((force.t[0] - 0.005).abs() < 1e-5 && (force.t[1] - 0.015).abs() < 1e-5);
    // Taxels: float64 .npy read as float32, in the stated shape.
    let taxel = ep.stream("taxel").unwrap();
    assert_eq!(taxel.info.sample_shape, vec![4, 3]);
    assert_eq!(taxel.sample(1).unwrap()[0], 12.0 * 0.125 + 1.0);
    assert_eq!(taxel.t[4], 0.04);
}

#[test]
fn labels_from_the_csv_and_the_marker_files() {
    let (_dir, src, layout, out) = prepared();
    import(&src, &layout, &out, |_, _| {}).unwrap();
    let ds = Dataset::open(&out).unwrap();
    let ep = ds.load("mug-trial_01").unwrap();
    // Slip intervals and phases are on the recording's clock, shifted with
    // it (the camera's first frame is 0).
    let slip = ep.labels.slip.as_ref().unwrap();
    assert_eq!(slip.slip, vec![0, 1, 0]);
    assert!(
        (slip.t[1] - 0.02).abs() < 1e-5 && (slip.t[2] - 0.06).abs() < 1e-5,
        "{slip:?}"
    );
    assert!(!slip.at(0.01) && slip.at(0.03) && !slip.at(0.07));
    let lift = ep.phases[0];
    assert!(
        ep.phases.len() == 1 && (lift.start - 0.01).abs() < 1e-5 && (lift.end - 0.07).abs() < 1e-5
    );
    // A trial named by its folder alone; "1" is success; no force recorded.
    let ep2 = ds.load("mug-trial_02").unwrap();
    assert_eq!(ep2.labels.outcome, Some(Outcome::Success));
    assert_eq!(ep2.force.force_threshold_n, None);
    assert!(ep2.labels.slip.is_none());
    // The marker file overrides the CSV's outcome.
    let ep3 = ds.load("sponge-trial_03").unwrap();
    assert_eq!(ep3.labels.outcome, Some(Outcome::Failure));
    assert_eq!(ep3.object.class_id, 1);
    assert_eq!(
        ds.info.sensors.iter().map(|s| s.kind).collect::<Vec<_>>(),
        vec![
            StreamKind::Rgb,
            StreamKind::TactileImage,
            StreamKind::ForceArray,
            StreamKind::Taxel
        ]
    );
}

/// Imports after `damage`; returns the error, checking no output remains.
fn error_after(damage: impl FnOnce(&Path)) -> String {
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    make_source(&src);
    damage(&src);
    let layout = TrialsLayout::read(&src.join("vitac-layout.toml"));
    let e = match layout {
        Err(e) => e.to_string(),
        Ok(l) => import(&src, &l, &out, |_, _| {})
            .map(|_| "imported".to_string())
            .unwrap_or_else(|e| e.to_string()),
    };
    assert!(!out.exists(), "nothing is left after a failed import ({e})");
    e
}

#[test]
fn bad_input_gets_one_clear_line_and_nothing_half_written() {
    let e = error_after(|src| {
        let text = fs::read_to_string(src.join("labels.csv")).unwrap();
        fs::write(
            src.join("labels.csv"),
            text + "mug/trial_09,success,hard,1,,,\n",
        )
        .unwrap();
    });
    assert!(
        e.contains("trial_09") && e.contains("not a trial folder"),
        "{e}"
    );
    let e = error_after(|src| fs::remove_file(src.join("mug/trial_02/force.csv")).unwrap());
    assert!(e.contains("force") && e.contains("missing"), "{e}");
    let e = error_after(|src| {
        fs::write(src.join("mug/trial_02/camera_stamps.txt"), "1.0\n2.0\n").unwrap()
    });
    assert!(e.contains("2 timestamps for 3 samples"), "{e}");
    let e = error_after(|src| {
        fs::write(
            src.join("mug/trial_02/camera_stamps.txt"),
            "1.0\n3.0\n2.0\n",
        )
        .unwrap()
    });
    assert!(e.contains("timestamps"), "{e}");
    // A corrupt frame is found while writing, after two trials were read:
    // the output folder is removed again.
    let e = error_after(|src| {
        fs::write(
            src.join("sponge/trial_03/camera/img_0001.png"),
            b"not a png",
        )
        .unwrap()
    });
    assert!(e.contains("img_0001.png") && e.contains("PNG"), "{e}");
    let e = error_after(|src| {
        let text = fs::read_to_string(src.join("labels.csv")).unwrap();
        fs::write(
            src.join("labels.csv"),
            text.replace("trial_02,1,", "trial_02,maybe,"),
        )
        .unwrap();
    });
    assert!(e.contains("outcome") && e.contains("maybe"), "{e}");
    let e = error_after(|src| {
        fs::remove_dir_all(src.join("mug/trial_01/camera")).unwrap();
        fs::write(src.join("mug/trial_01/camera"), b"").unwrap();
    });
    assert!(e.contains("folder of PNG or JPEG frames"), "{e}");
}

/// A layout of object / trial folders with one stream (sensor: its name).
fn one_stream(name: &str, kind: &str, path: &str, extra: &str) -> TrialsLayout {
    let text = format!(
        "name = \"one\"\nlevels = [\"object\", \"trial\"]\n[[streams]]\nname = \"{name}\"\n\
         kind = \"{kind}\"\nsensor = \"{name}\"\npath = \"{path}\"\n{extra}\n"
    );
    toml::from_str(&text).unwrap()
}

#[test]
fn jpeg_frames_decode_close_to_what_was_encoded() {
    // JPEG is lossy: a smooth 32 x 24 gradient at quality 100 comes back
    // within a few levels per channel on average, at the frame's size.
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    let trial = src.join("cup").join("t1");
    fs::create_dir_all(trial.join("digit")).unwrap();
    let (w, h) = (32usize, 24usize);
    let rgb: Vec<u8> = (0..w * h)
        .flat_map(|i| {
            let (x, y) = (i % w, i / w);
            [(x * 8) as u8, (y * 10) as u8, 128]
        })
        .collect();
    let mut bytes = Vec::new();
    jpeg_encoder::Encoder::new(&mut bytes, 100)
        .encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    for k in 0..2 {
        fs::write(trial.join(format!("digit/{k:03}.jpg")), &bytes).unwrap();
    }
    let layout = one_stream("digit", "tactile_image", "digit", "rate_hz = 30.0");
    import(&src, &layout, &out, |_, _| {}).unwrap();
    let ep = Dataset::open(&out).unwrap().load("cup-t1").unwrap();
    let s = ep.stream("digit").unwrap();
    assert_eq!(s.info.sample_shape, vec![h, w, 3]);
    assert_eq!(s.t, vec![0.0, 1.0 / 30.0]);
    let back = s.frame(1).unwrap();
    let mae = back
        .iter()
        .zip(&rgb)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .sum::<f64>()
        / rgb.len() as f64;
    assert!(mae < 3.0, "mean absolute error {mae}");
}

/// A RIFF chunk: id, little-endian size, data, a pad byte when odd.
fn chunk(id: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut c = id.to_vec();
    c.extend_from_slice(&(data.len() as u32).to_le_bytes());
    c.extend_from_slice(data);
    if data.len() % 2 == 1 {
        c.push(0);
    }
    c
}

fn list(kind: &[u8; 4], parts: &[Vec<u8>]) -> Vec<u8> {
    let mut body = kind.to_vec();
    for p in parts {
        body.extend_from_slice(p);
    }
    chunk(b"LIST", &body)
}

/// An uncompressed 24-bit AVI at 25 fps (dwScale 1, dwRate 25), bottom-up
/// BGR rows padded to 4 bytes, the given frames (None: a dropped frame).
fn avi(w: usize, h: usize, frames: &[Option<Vec<u8>>]) -> Vec<u8> {
    let le = |v: u32| v.to_le_bytes();
    let mut avih = Vec::new();
    for v in [
        40_000u32,
        0,
        0,
        0,
        frames.len() as u32,
        0,
        1,
        0,
        w as u32,
        h as u32,
        0,
        0,
        0,
        0,
    ] {
        avih.extend_from_slice(&le(v));
    }
    let mut strh = b"vids".to_vec();
    strh.extend_from_slice(&[0; 4]); // handler
    for v in [0u32, 0, 0, 1, 25, 0, frames.len() as u32, 0, 0, 0] {
        strh.extend_from_slice(&le(v)); // flags, priority+language, initial, scale, rate, start, length, ...
    }
    strh.extend_from_slice(&[0; 8]);
    let mut strf = Vec::new();
    for v in [40u32, w as u32, h as u32] {
        strf.extend_from_slice(&le(v));
    }
    strf.extend_from_slice(&1u16.to_le_bytes());
    strf.extend_from_slice(&24u16.to_le_bytes());
    strf.extend_from_slice(&[0; 24]); // BI_RGB, size, resolution, colours
    let stride = (w * 3).div_ceil(4) * 4;
    let movi: Vec<Vec<u8>> = frames
        .iter()
        .map(|f| match f {
            None => chunk(b"00db", &[]),
            Some(rgb) => {
                let mut data = vec![0u8; stride * h];
                for y in 0..h {
                    for x in 0..w {
                        let p = &rgb[(y * w + x) * 3..][..3];
                        let at = (h - 1 - y) * stride + x * 3;
                        data[at..at + 3].copy_from_slice(&[p[2], p[1], p[0]]);
                    }
                }
                chunk(b"00db", &data)
            }
        })
        .collect();
    let hdrl = list(
        b"hdrl",
        &[
            chunk(b"avih", &avih),
            list(b"strl", &[chunk(b"strh", &strh), chunk(b"strf", &strf)]),
        ],
    );
    let mut body = b"AVI ".to_vec();
    body.extend_from_slice(&hdrl);
    body.extend_from_slice(&list(b"movi", &movi));
    chunk(b"RIFF", &body)
}

#[test]
fn uncompressed_avi_frames_and_their_container_times_come_back_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    fs::create_dir_all(src.join("cup/t1")).unwrap();
    // 5 x 3 (rows of 15 bytes, padded to 16); frame 2 dropped.
    let (w, h) = (5, 3);
    let frames: Vec<Option<Vec<u8>>> = (0..4)
        .map(|k| (k != 2).then(|| frame(w, h, k, 0)))
        .collect();
    fs::write(src.join("cup/t1/camera.avi"), avi(w, h, &frames)).unwrap();
    let layout = one_stream("camera", "rgb", "camera.avi", "");
    import(&src, &layout, &out, |_, _| {}).unwrap();
    let ep = Dataset::open(&out).unwrap().load("cup-t1").unwrap();
    let cam = ep.stream("camera").unwrap();
    assert_eq!(cam.info.sample_shape, vec![h, w, 3]);
    assert_eq!(cam.len(), 3);
    for (i, k) in [0usize, 1, 3].into_iter().enumerate() {
        assert_eq!(
            cam.frame(i).unwrap(),
            frame(w, h, k, 0).as_slice(),
            "frame {k}"
        );
        assert!((cam.t[i] - k as f64 / 25.0).abs() < 1e-12, "{:?}", cam.t);
    }
    assert_eq!(cam.info.rate_hz, 25.0);
}
