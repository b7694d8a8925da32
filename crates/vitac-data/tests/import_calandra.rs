//! The Calandra et al. 2017 grasp-outcome HDF5 layout: fixtures written by
//! the dataset's own tool (deepdish over PyTables) and by h5py over libhdf5
//! (fixtures/make_calandra_fixture.py), and files this test writes with
//! `hdf5-pure`; imported, frames, times and labels must come back exactly.

use std::fs;
use std::path::{Path, PathBuf};

use hdf5_pure::{AttrValue, FileBuilder};
use vitac_data::format::calandra::import;
use vitac_data::{Dataset, Outcome, Phase};

/// The fixtures (fixtures/make_calandra_fixture.py) and the episode ids
/// their grasps become.
const FIXTURES: [(&str, [&str; 3]); 2] = [
    (
        "calandra_deepdish.h5",
        [
            "calandra_deepdish_data_i0",
            "calandra_deepdish_data_i1",
            "calandra_deepdish_data_i2",
        ],
    ),
    (
        "calandra_h5py.h5",
        [
            "calandra_h5py_grasp_0",
            "calandra_h5py_grasp_1",
            "calandra_h5py_grasp_2",
        ],
    ),
];

/// The fixtures' pixel formula.
fn fixture_frame(k: usize, moment: usize, h: usize, w: usize, sensor_b: bool) -> Vec<u8> {
    (0..h * w * 3)
        .map(|i| ((i * (k + 1) + 40 * moment + 7 * sensor_b as usize) % 256) as u8)
        .collect()
}

fn dirs() -> (tempfile::TempDir, PathBuf, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    fs::create_dir_all(&src).unwrap();
    (dir, src, out)
}

#[test]
fn files_of_deepdish_and_h5py_import_frames_labels_and_moments_exactly() {
    for (file, ids) in FIXTURES {
        let (_dir, src, out) = dirs();
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(file);
        fs::copy(fixture, src.join(file)).unwrap();
        let summary = import(&src, &out, |_, _| {}).unwrap();
        assert_eq!(summary.episodes, 3, "{file}");
        assert_eq!(summary.classes, vec!["mug", "sponge"], "{file}");
        let ds = Dataset::open(&out).unwrap();
        assert_eq!(ds.info.episodes, ids, "{file}: list order");
        let outcomes = [Outcome::Success, Outcome::Failure, Outcome::Success];
        for (k, id) in ids.iter().enumerate() {
            let ep = ds.load(id).unwrap();
            assert_eq!(ep.labels.outcome, Some(outcomes[k]), "{id}: the bool");
            assert_eq!(ep.object.name, ["mug", "sponge", "mug"][k]);
            for (name, (h, w), b) in [
                ("gelsight_a", (12, 16), false),
                ("gelsight_b", (12, 16), true),
                ("camera", (6, 8), false),
            ] {
                let s = ep.stream(name).unwrap();
                assert_eq!(s.info.sample_shape, vec![h, w, 3]);
                assert_eq!(s.t, vec![1.0, 2.0, 3.0]);
                for m in 0..3 {
                    let want = fixture_frame(k, m, h, w, b);
                    assert_eq!(
                        s.frame(m).unwrap(),
                        want.as_slice(),
                        "{id} {name} frame {m}"
                    );
                }
            }
            // "before" and "during" (ends of phases) are the key frames' times.
            assert_eq!(ep.phase(Phase::BeforeGrasp).unwrap().end, 1.0);
            assert_eq!(ep.phase(Phase::Grasp).unwrap().end, 2.0);
        }
    }
}

/// An h5py-style file: a group per grasp at the root, labels as datasets,
/// grey GelSight frames, no camera.
fn write_h5py_style(path: &Path, grippings: &[u8], drop_key: Option<&str>) {
    let mut b = FileBuilder::new();
    for (k, &gripping) in grippings.iter().enumerate() {
        let mut g = b.create_group(&format!("grasp_{k:03}"));
        g.create_dataset("is_gripping").with_u8_data(&[gripping]);
        g.set_attr("object_name", AttrValue::String(format!("obj{}", k % 2)));
        for sensor in ["gelsightA", "gelsightB"] {
            for (m, moment) in ["before", "during"].iter().enumerate() {
                let key = format!("{sensor}_{moment}");
                if drop_key == Some(key.as_str()) && k == grippings.len() - 1 {
                    continue;
                }
                let px: Vec<u8> = (0..4 * 5).map(|i| (i * 3 + m * 50 + k) as u8).collect();
                g.create_dataset(&key).with_u8_data(&px).with_shape(&[4, 5]);
            }
        }
        b.add_group(g.finish());
    }
    b.write(path).unwrap();
}

#[test]
fn group_per_grasp_files_with_grey_frames_import() {
    let (_dir, src, out) = dirs();
    write_h5py_style(&src.join("a.h5"), &[1, 0], None);
    write_h5py_style(&src.join("b.hdf5"), &[0], None);
    let summary = import(&src, &out, |_, _| {}).unwrap();
    assert_eq!(summary.episodes, 3);
    let names: Vec<&str> = summary.streams.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        vec!["gelsight_a", "gelsight_b"],
        "no camera in these files"
    );
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(
        ds.info.episodes,
        vec!["a_grasp_000", "a_grasp_001", "b_grasp_000"]
    );
    let ep = ds.load("a_grasp_001").unwrap();
    assert_eq!(ep.labels.outcome, Some(Outcome::Failure));
    assert_eq!(ep.object.name, "obj1");
    let s = ep.stream("gelsight_b").unwrap();
    assert_eq!(s.t, vec![1.0, 2.0]);
    // Grey value v becomes (v, v, v).
    let during = s.frame(1).unwrap();
    assert_eq!(&during[..6], &[51, 51, 51, 54, 54, 54]);
}

#[test]
fn bad_files_stop_the_import_before_anything_is_written() {
    let (_dir, src, out) = dirs();
    write_h5py_style(&src.join("a.h5"), &[1, 1], Some("gelsightB_during"));
    let e = import(&src, &out, |_, _| {}).unwrap_err().to_string();
    assert!(
        e.contains("grasp_001") && e.contains("gelsightB_during"),
        "{e}"
    );
    assert!(!out.exists(), "nothing half-written");

    let (_dir2, src, out) = dirs();
    write_h5py_style(&src.join("a.h5"), &[1, 2], None);
    let e = import(&src, &out, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("is_gripping = 2"), "{e}");
    assert!(!out.exists());

    let (_dir3, src, out) = dirs();
    let e = import(&src, &out, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("no .h5"), "{e}");
    fs::write(src.join("x.h5"), b"not hdf5 at all").unwrap();
    let e = import(&src, &out, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("x.h5") && e.contains("HDF5"), "{e}");
}
