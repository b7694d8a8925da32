//! Round trip, and one test per kind of bad input the reader must reject.

use super::*;

fn tiny_episode(id: &str) -> Episode {
    let (h, w) = (4, 5);
    let frames: Vec<u8> = (0..3 * h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
    let taxel: Vec<f32> = (0..6 * 2 * 3).map(|i| i as f32 * 0.25).collect();
    Episode {
        id: id.to_string(),
        object: ObjectInfo {
            name: "apple".into(),
            class_id: 1,
            material: "fruit".into(),
            hardness: Some(Hardness::Medium),
            shape: "sphere".into(),
        },
        force: ForceParams {
            force_threshold_n: Some(7.0),
            gripper_width_mm: Some(60.0),
        },
        labels: Labels {
            grasp_state: Some(GraspState::Safe),
            outcome: Some(Outcome::Success),
            slip: Some(SlipTrack {
                t: vec![0.0, 0.5, 1.0],
                slip: vec![0, 1, 1],
            }),
            quality: [("vision".to_string(), Quality::Good)]
                .into_iter()
                .collect(),
        },
        phases: vec![
            PhaseMarker {
                phase: Phase::Pinch,
                start: 0.0,
                end: 0.5,
            },
            PhaseMarker {
                phase: Phase::Lift,
                start: 0.5,
                end: 1.0,
            },
        ],
        streams: vec![
            Stream {
                info: StreamInfo {
                    name: "camera".into(),
                    kind: StreamKind::Rgb,
                    sensor: "rgb-camera".into(),
                    rate_hz: 60.0,
                    sample_shape: vec![h, w, 3],
                    units: None,
                    calibration: None,
                },
                t: vec![0.0, 1.0 / 60.0, 2.0 / 60.0],
                data: StreamData::Frames(frames),
            },
            Stream {
                info: StreamInfo {
                    name: "taxel_left".into(),
                    kind: StreamKind::Taxel,
                    sensor: "xela".into(),
                    rate_hz: 100.0,
                    sample_shape: vec![2, 3],
                    units: None,
                    calibration: None,
                },
                t: (0..6).map(|i| 0.003 + i as f64 * 0.01).collect(),
                data: StreamData::Array(taxel),
            },
        ],
        hidden: [("friction".to_string(), 0.42)].into_iter().collect(),
    }
}

fn info(ids: &[&str]) -> DatasetInfo {
    DatasetInfo {
        format_version: FORMAT_VERSION,
        name: "tiny".into(),
        classes: vec!["plum".into(), "apple".into()],
        sensors: tiny_episode("x")
            .streams
            .iter()
            .map(|s| s.info.clone())
            .collect(),
        tasks: vec!["grasp_state".into()],
        episodes: ids.iter().map(|s| s.to_string()).collect(),
        provenance: Provenance {
            generator: "test".into(),
            preset: None,
            seed: Some(1),
            notes: BTreeMap::new(),
        },
    }
}

/// Writes a two-episode dataset and returns its folder.
fn written() -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    let w = DatasetWriter::create(dir.path()).unwrap();
    for id in ["e0", "e1"] {
        w.write_episode(&tiny_episode(id), 2).unwrap();
    }
    let ds = w.finish(&info(&["e0", "e1"])).unwrap();
    (dir, ds)
}

fn err_of(ds_root: &Path, id: &str) -> String {
    match Dataset::open(ds_root) {
        Err(e) => e.to_string(),
        Ok(ds) => ds
            .load(id)
            .map(|_| "loaded".to_string())
            .unwrap_or_else(|e| e.to_string()),
    }
}

#[test]
fn round_trip_preserves_everything() {
    let (_d, ds) = written();
    assert_eq!(ds.len(), 2);
    let back = ds.load("e1").unwrap();
    assert_eq!(back, tiny_episode("e1"));
    let header = ds.header("e0").unwrap();
    assert_eq!(header.streams[0].1, 3);
    assert!(ds.root().join("episodes/e0/camera/000002.png").is_file());
    assert!(ds.root().join("episodes/e0/taxel_left.npy").is_file());
    // No temporary folders remain after a successful write.
    let leftovers: Vec<_> = fs::read_dir(ds.root().join("episodes"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn unrecorded_hardness_and_force_stay_unrecorded() {
    // A real trial may carry neither; they read back as absent, not as a
    // made-up value, and a hardness head then finds no label.
    let dir = tempfile::tempdir().unwrap();
    let w = DatasetWriter::create(dir.path()).unwrap();
    let mut ep = tiny_episode("e0");
    ep.object.hardness = None;
    ep.force.force_threshold_n = None;
    w.write_episode(&ep, 2).unwrap();
    let ds = w.finish(&info(&["e0"])).unwrap();
    let back = ds.load("e0").unwrap();
    assert_eq!(back, ep);
    let text = fs::read_to_string(ds.root().join("episodes/e0/meta.json")).unwrap();
    assert!(text.contains("\"hardness\": null"), "{text}");
    let span = (0.0, 1.0);
    assert_eq!(crate::task::LabelSource::Hardness.label(&back, span), None);
    // meta.json written before the fields were optional still reads.
    let old = text
        .replace("\"hardness\": null", "\"hardness\": \"soft\"")
        .replace("\"force_threshold_n\": null", "\"force_threshold_n\": 4.5");
    fs::write(ds.root().join("episodes/e0/meta.json"), old).unwrap();
    let back = Dataset::open(ds.root()).unwrap().load("e0").unwrap();
    assert_eq!(back.object.hardness, Some(Hardness::Soft));
    assert_eq!(back.force.force_threshold_n, Some(4.5));
}

#[test]
fn rejects_missing_manifest_and_missing_episode() {
    let (d, _ds) = written();
    fs::remove_dir_all(d.path().join("episodes/e1")).unwrap();
    let e = err_of(d.path(), "e1");
    assert!(e.contains("meta.json") && e.contains("episodes"), "{e}");
    fs::remove_file(d.path().join("dataset.json")).unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("dataset.json"), "{e}");
}

#[test]
fn rejects_unknown_format_version() {
    let (d, _ds) = written();
    let p = d.path().join("dataset.json");
    let text = fs::read_to_string(&p)
        .unwrap()
        .replace("\"format_version\": 1", "\"format_version\": 7");
    fs::write(&p, text).unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("unknown format version 7"), "{e}");
}

#[test]
fn rejects_ids_that_escape_the_folder() {
    for bad in ["../etc", "a/b", "..", ".hidden", "", "a\\b"] {
        assert!(check_id(bad).is_err(), "{bad:?} accepted");
    }
    let (d, _ds) = written();
    let p = d.path().join("dataset.json");
    let text = fs::read_to_string(&p)
        .unwrap()
        .replace("\"e1\"", "\"../../e1\"");
    fs::write(&p, text).unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("../../e1") && e.contains("not allowed"), "{e}");
    let w = DatasetWriter::create(d.path().join("other")).unwrap();
    assert!(w.write_episode(&tiny_episode("../x"), 2).is_err());
}

#[test]
fn rejects_corrupt_json_and_corrupt_png() {
    let (d, _ds) = written();
    fs::write(
        d.path().join("episodes/e0/camera/000001.png"),
        b"\x89PNG garbage",
    )
    .unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("000001.png") && e.contains("PNG"), "{e}");
    fs::write(
        d.path().join("episodes/e1/meta.json"),
        b"{ \"format_version\": 1, ",
    )
    .unwrap();
    let e = err_of(d.path(), "e1");
    assert!(e.contains("e1/meta.json") && e.contains("JSON"), "{e}");
}

#[test]
fn rejects_wrong_shapes() {
    let (d, _ds) = written();
    // A frame of the wrong size.
    let small = png_io::encode_rgb(2, 2, &[0u8; 12]);
    fs::write(d.path().join("episodes/e0/camera/000000.png"), small).unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("5x4") && e.contains("2x2"), "{e}");
    // An array whose shape disagrees with meta.json.
    fs::write(
        d.path().join("episodes/e1/taxel_left.npy"),
        npy::encode_f32(&[6, 3, 3], &[0.0; 54]).unwrap(),
    )
    .unwrap();
    let e = err_of(d.path(), "e1");
    assert!(
        e.contains("taxel_left.npy") && e.contains("[6, 2, 3]") && e.contains("[6, 3, 3]"),
        "{e}"
    );
}

#[test]
fn rejects_non_monotonic_and_miscounted_timestamps() {
    let (d, _ds) = written();
    fs::write(d.path().join("episodes/e0/camera.t.csv"), "0\n0.5\n0.25\n").unwrap();
    let e = err_of(d.path(), "e0");
    assert!(
        e.contains("camera.t.csv") && e.contains("strictly increasing"),
        "{e}"
    );
    fs::write(d.path().join("episodes/e1/camera.t.csv"), "0\n0.5\n").unwrap();
    let e = err_of(d.path(), "e1");
    assert!(e.contains("3 timestamps") && e.contains("found 2"), "{e}");
}

#[test]
fn rejects_labels_out_of_range() {
    let (d, _ds) = written();
    let p = d.path().join("episodes/e0/meta.json");
    let text = fs::read_to_string(&p).unwrap();
    fs::write(&p, text.replace("\"class_id\": 1", "\"class_id\": 9")).unwrap();
    let e = err_of(d.path(), "e0");
    assert!(
        e.contains("object.class_id") && e.contains("2 classes") && e.contains("found 9"),
        "{e}"
    );
    fs::write(&p, text.replace("\"safe\"", "\"wobbly\"")).unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("wobbly") && e.contains("over_force"), "{e}");
    fs::write(
        &p,
        text.replace("\"force_threshold_n\": 7.0", "\"force_threshold_n\": -3.0"),
    )
    .unwrap();
    let e = err_of(d.path(), "e0");
    assert!(e.contains("force_threshold_n") && e.contains("-3"), "{e}");
}

#[test]
fn writer_never_overwrites_and_refuses_invalid_episodes() {
    let (d, _ds) = written();
    assert!(matches!(
        DatasetWriter::create(d.path()),
        Err(DataError::Exists { .. })
    ));
    let w = DatasetWriter::create(d.path().join("fresh")).unwrap();
    let mut ep = tiny_episode("bad");
    ep.streams[0].t[2] = 0.0;
    let e = w.write_episode(&ep, 2).unwrap_err().to_string();
    assert!(e.contains("strictly increasing"), "{e}");
    assert!(
        !d.path().join("fresh/episodes/bad").exists(),
        "half-written episode left behind"
    );
    assert!(!d.path().join("fresh/episodes/.tmp-bad").exists());
}
