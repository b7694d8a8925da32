//! Same preset, seed and count give the same episodes and the same bytes on
//! disk, whatever the thread count.

use std::collections::BTreeMap;
use std::path::Path;

use vitac_sim::Preset;

fn files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

fn with_threads<T: Send>(n: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn same_seed_same_bytes_whatever_the_thread_count() {
    let preset = Preset::by_name("fruit-grasp").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    with_threads(1, || {
        vitac_sim::simulate_to_disk(&preset, 5, 42, &a, &|| {})
    })
    .unwrap();
    with_threads(3, || {
        vitac_sim::simulate_to_disk(&preset, 5, 42, &b, &|| {})
    })
    .unwrap();
    let (fa, fb) = (files(&a), files(&b));
    assert!(
        fa.len() > 5 * 20,
        "frames, arrays, timestamps and metadata were written"
    );
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{k} differs between 1 and 3 threads");
    }
    // In memory too, and a different seed gives different episodes.
    let m1 = with_threads(2, || vitac_sim::simulate(&preset, 3, 42, &|| {}));
    let m2 = with_threads(1, || vitac_sim::simulate(&preset, 3, 42, &|| {}));
    assert_eq!(m1, m2);
    let other = vitac_sim::simulate(&preset, 3, 43, &|| {});
    assert_ne!(m1[0].streams, other[0].streams);
}

/// Online training's fresh episodes: beyond the fixed set and every earlier
/// epoch, of the same object, and different episodes from the ones they replace.
#[test]
fn online_episodes_keep_the_object_and_never_repeat() {
    let preset = Preset::by_name("fruit-grasp").unwrap();
    let objects = preset.objects.len();
    let count = 21; // not a multiple of the 5 objects
    let mut seen = std::collections::BTreeSet::new();
    for epoch in 0..4u64 {
        for i in 0..count {
            let j = vitac_sim::online_index(&preset, count, epoch, i);
            assert_eq!(j % objects, i % objects, "epoch {epoch}, episode {i}");
            assert!(
                epoch == 0 || j >= count,
                "epoch {epoch} reuses fixed episode {j}"
            );
            assert!(seen.insert(j), "index {j} drawn twice");
        }
    }
    let fixed = vitac_sim::generate::episode(&preset, 5, 3);
    let fresh =
        vitac_sim::generate::episode(&preset, 5, vitac_sim::online_index(&preset, count, 1, 3));
    assert_eq!(fixed.object.name, fresh.object.name);
    assert_ne!(fixed.hidden, fresh.hidden);
}

/// An episode rendered within a phase window is the whole episode cut to the
/// frames reachable from the window: the same times and bytes for each frame
/// kept, every other stream, label and hidden value untouched.
#[test]
fn frames_within_a_window_are_the_whole_episodes_frames() {
    use vitac_data::prep::{phase_window, reachable_range, Window};
    for name in ["fruit-grasp", "grasp-outcome", "material"] {
        let preset = Preset::by_name(name).unwrap();
        for index in [0, 7] {
            let whole = vitac_sim::episode(&preset, 9, index);
            let cut = vitac_sim::episode_with(
                &preset,
                9,
                index,
                vitac_sim::Frames::Within(Window::Exploration),
            );
            assert_eq!(
                (&whole.labels, &whole.hidden, &whole.phases, &whole.force),
                (&cut.labels, &cut.hidden, &cut.phases, &cut.force),
                "{name}"
            );
            assert_eq!(whole.streams.len(), cut.streams.len());
            let span = phase_window(&whole.phases, Window::Exploration);
            for (w, c) in whole.streams.iter().zip(&cut.streams) {
                let n = w.sample_len();
                let range = match (span, w.frame(0).is_some()) {
                    (Some(span), true) => reachable_range(&w.t, span),
                    _ => 0..w.len(),
                };
                assert!(!range.is_empty(), "{name} {}: nothing kept", w.info.name);
                if span.is_some() && w.frame(0).is_some() {
                    assert!(range.len() < w.len(), "{name} {}: all kept", w.info.name);
                }
                assert_eq!(c.info, w.info);
                assert_eq!(c.t, w.t[range.clone()].to_vec(), "{name} {}", w.info.name);
                for (k, i) in range.enumerate() {
                    match (w.frame(i), c.frame(k)) {
                        (Some(a), Some(b)) => assert!(a == b, "{name} {} frame {i}", w.info.name),
                        _ => assert_eq!(c.data, w.data, "{name} {}", w.info.name),
                    }
                }
                assert_eq!(
                    c.len() * n,
                    match &c.data {
                        vitac_data::StreamData::Frames(px) => px.len(),
                        vitac_data::StreamData::Array(v) => v.len(),
                    }
                );
            }
        }
    }
}
