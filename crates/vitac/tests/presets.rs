//! Every preset simulates, validates on disk and draws a contact sheet; the
//! fruit-grasping labels are balanced and not predictable from the force
//! parameters and the object's identity alone.

use vitac::baselines::{BaselineFeatures, LogisticRegression};
use vitac::data::{split, Episode, GraspState};
use vitac::sim::{presets, Preset};

#[test]
fn every_preset_simulates_validates_and_shows() {
    let dir = tempfile::tempdir().unwrap();
    for name in presets::NAMES {
        let out = dir.path().join(name);
        let ds = vitac::simulate::simulate_dataset(name, 4, 7, &out, true).unwrap();
        let report = vitac::inspect::inspect(&out, true).unwrap();
        assert!(report.is_valid(), "{name}: {report}");
        assert_eq!(report.episodes, 4);
        let ep = ds.load_index(1).unwrap();
        assert!(!ep.streams.is_empty(), "{name} records streams");
        for s in &ep.streams {
            assert!(
                !s.is_empty(),
                "{name}: stream {} recorded nothing",
                s.info.name
            );
        }
        let sheet = vitac::sheet::render_contact_sheet(&ep).unwrap();
        assert!(
            sheet.w >= 400 && sheet.h >= 200,
            "{name}: sheet {}x{}",
            sheet.w,
            sheet.h
        );
        vitac::sheet::contact_sheet(&ep, &dir.path().join(format!("{name}.png"))).unwrap();
    }
}

#[test]
fn unaligned_and_aligned_clocks_are_what_the_presets_say() {
    let ep = vitac::sim::episode(&Preset::by_name("slip-taxel").unwrap(), 3, 0);
    let (l, r) = (
        ep.stream("taxel_left").unwrap(),
        ep.stream("taxel_right").unwrap(),
    );
    let cam = ep.stream("camera").unwrap();
    assert_ne!(l.t[0], r.t[0], "each taxel sensor has its own clock");
    assert!((l.t[1] - l.t[0] - 0.01).abs() < 1e-9, "taxels at 100 Hz");
    assert!(cam.t.iter().all(|t| !l.t.contains(t)));
    let ep = vitac::sim::episode(&Preset::by_name("slip-gelsight").unwrap(), 3, 0);
    assert_eq!(
        ep.stream("camera").unwrap().t,
        ep.stream("tactile").unwrap().t,
        "aligned on one clock"
    );
}

/// fruit-grasp labels without rendering (labels do not depend on the sensors).
fn fruit_labels(n: usize, seed: u64) -> Vec<Episode> {
    let mut p = Preset::by_name("fruit-grasp").unwrap();
    p.camera = None;
    p.tactile = None;
    vitac::sim::simulate(&p, n, seed, &|| {})
}

#[test]
fn labels_do_not_depend_on_which_sensors_are_on() {
    let full = vitac::sim::simulate(&Preset::by_name("fruit-grasp").unwrap(), 6, 5, &|| {});
    let bare = fruit_labels(6, 5);
    for (a, b) in full.iter().zip(&bare) {
        assert_eq!(a.labels, b.labels);
        assert_eq!(a.force, b.force);
    }
}

#[test]
fn fruit_grasp_classes_balance_and_force_plus_object_stays_below_its_bound() {
    let eps = fruit_labels(2000, 11);
    let y: Vec<usize> = eps
        .iter()
        .map(|e| e.labels.grasp_state.unwrap().index())
        .collect();
    for g in GraspState::ALL {
        let share = y.iter().filter(|&&c| c == g.index()).count() as f64 / y.len() as f64;
        assert!((0.25..0.42).contains(&share), "{}: {share}", g.name());
    }
    let acc = |f| held_out_accuracy(&eps, 1, f);
    let force_obj = acc(BaselineFeatures::ForceAndObject);
    let revealed = acc(BaselineFeatures::ForceObjectAndRevealed);
    eprintln!("fruit-grasp, 2000 episodes, 30 % held out: force+object {force_obj:.3}, revealed {revealed:.3}, force only {:.3}", acc(BaselineFeatures::Force));
    // The stated bound (README, presets.rs): force + object id at most ~70 %.
    assert!(force_obj <= 0.72, "force + object id reaches {force_obj}");
    assert!(
        force_obj > 0.5,
        "the force parameters do carry signal ({force_obj})"
    );
    // What the exploration reveals (friction, size, stiffness) allows clearly more.
    assert!(
        revealed > force_obj + 0.1,
        "revealed {revealed} vs {force_obj}"
    );
}

/// The rendered exploration, not only the hidden truth, carries the physics:
/// two hand-made numbers per tactile frame (mean change since the first frame,
/// changed area) lift the linear baseline well above force + object id. If the
/// renderer stopped showing stiffness (pinch contact growth) or friction
/// (slide slip onset), this gap would close.
#[test]
fn tactile_clips_of_the_exploration_reveal_stiffness_and_friction() {
    let eps = vitac::sim::simulate(&Preset::by_name("fruit-grasp").unwrap(), 600, 3, &|| {});
    let acc = |f| held_out_accuracy(&eps, 2, f);
    let force_obj = acc(BaselineFeatures::ForceAndObject);
    let tactile = acc(BaselineFeatures::ForceObjectAndTactile);
    eprintln!(
        "fruit-grasp, 600 episodes: force+object {force_obj:.3}, + tactile statistics {tactile:.3}"
    );
    assert!(
        tactile > force_obj + 0.06,
        "tactile statistics {tactile} vs force + object {force_obj}"
    );
    // Finite, non-negative, and nonzero once the fingers have moved.
    let stats = vitac::baselines::tactile_statistics(&eps[0]);
    assert_eq!(stats.len(), 14);
    assert!(stats.iter().all(|v| v.is_finite() && *v >= 0.0));
    assert!(
        stats[2 * 6] > 0.0,
        "the slide's last frame differs from the first"
    );
}

/// Logistic regression on `features`, fitted on a stratified 70 % of the
/// fruit-grasp episodes (5 fruits) and scored on the other 30 %.
fn held_out_accuracy(eps: &[Episode], split_seed: u64, features: BaselineFeatures) -> f64 {
    let y: Vec<usize> = eps
        .iter()
        .map(|e| e.labels.grasp_state.unwrap().index())
        .collect();
    let s = split::stratified(&y, 0.0, 0.3, split_seed);
    let pick = |ix: &[usize]| {
        (
            ix.iter().map(|&i| &eps[i]).collect::<Vec<_>>(),
            ix.iter().map(|&i| y[i]).collect::<Vec<_>>(),
        )
    };
    let (tx, ty) = pick(&s.train);
    let (vx, vy) = pick(&s.test);
    LogisticRegression::fit(&tx, &ty, 3, 5, features).accuracy(&vx, &vy)
}
