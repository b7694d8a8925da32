//! The camera carries real, noisy cues about the hidden mechanics, as on real
//! fruit: ripeness in the skin's colour (following firmness), wax in its
//! sheen (following slipperiness), and an early slip of the exploratory slide
//! in how far the fingers travel up the object. Each is checked from its
//! documented strength or from rendered pixels.

mod common;

use vitac_data::rng::Rng;
use vitac_data::Episode;
use vitac_sim::contact::Pad;
use vitac_sim::grasp::{simulate, Body, GraspPlan, Hidden, State};
use vitac_sim::objects::fruits;
use vitac_sim::sensors::camera::{
    CameraConfig, Look, GLOSS_SLIPPERINESS_CORRELATION, RIPENESS_FIRMNESS_CORRELATION,
};
use vitac_sim::Preset;

fn correlation(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    sxy / (sxx * syy).sqrt()
}

/// Over many specimens of one fruit, the look's scores correlate with the
/// hidden values as the constants say: logit(ripeness) is linear in the
/// ripeness score and ln(gloss) in the gloss score, so their correlations
/// with ln E and ln mu are minus the documented ones (apple: gloss 0.5, so
/// the cap at 1.5 is rarely reached).
#[test]
fn look_follows_firmness_and_friction_with_the_documented_strength() {
    let preset = Preset::by_name("fruit-grasp").unwrap();
    let k = preset
        .objects
        .iter()
        .position(|o| o.name == "apple")
        .unwrap();
    let (spec, cal) = (&preset.objects[k], &preset.calibration[k]);
    let (mut ln_e, mut ln_mu, mut logit_ripe, mut ln_gloss) = (vec![], vec![], vec![], vec![]);
    for i in 0..3000u64 {
        let mut rng = Rng::stream(11, &[i]);
        let hidden = Hidden::sample(
            spec,
            cal,
            &preset.variation,
            preset.lift_accel,
            preset.shake_accel,
            &mut rng,
        );
        let look = Look::sample(spec, &hidden, &preset.variation, &mut rng.fork(1));
        ln_e.push(hidden.modulus.ln());
        ln_mu.push(hidden.friction.ln());
        logit_ripe.push((look.ripeness / (1.0 - look.ripeness)).ln());
        ln_gloss.push(look.gloss.ln());
    }
    let ripe = correlation(&logit_ripe, &ln_e);
    let gloss = correlation(&ln_gloss, &ln_mu);
    assert!(
        (ripe + RIPENESS_FIRMNESS_CORRELATION).abs() < 0.05,
        "ripeness vs ln E: {ripe:.3}"
    );
    assert!(
        (gloss + GLOSS_SLIPPERINESS_CORRELATION).abs() < 0.06,
        "gloss vs ln mu: {gloss:.3}"
    );
}

/// Median of a channel ratio over the central disc of the object in the
/// first camera frame (the object stands centred in view before the grasp;
/// the median ignores the highlight and the pattern's blotches).
fn median_redness(ep: &Episode) -> f64 {
    let cam = ep.streams.iter().find(|s| s.info.name == "camera").unwrap();
    let frame = cam.frame(0).unwrap();
    let cfg = CameraConfig::default_160();
    let px = cfg.pixel();
    let radius = 0.032 * ep.hidden["size_scale"] / px;
    // Centre row: view_z - z_centre = 35 mm below the image centre.
    let (ci, cj) = (cfg.width as f64 / 2.0, cfg.height as f64 / 2.0 + 0.035 / px);
    let mut values = vec![];
    for j in 0..cfg.height {
        for i in 0..cfg.width {
            let (dx, dy) = (i as f64 + 0.5 - ci, j as f64 + 0.5 - cj);
            if (dx * dx + dy * dy).sqrt() < 0.6 * radius {
                let o = (j * cfg.width + i) * 3;
                let (r, g, b) = (frame[o] as f64, frame[o + 1] as f64, frame[o + 2] as f64);
                values.push(r / (r + g + b).max(1.0));
            }
        }
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Across tomatoes, the camera's skin colour reddens as firmness falls: the
/// correlation of redness with ln E is clearly negative, and far from -1
/// (colour is a cue, not the answer).
#[test]
fn softer_tomatoes_look_redder() {
    let preset = Preset::by_name("fruit-grasp").unwrap();
    let n = preset.objects.len();
    let k = preset
        .objects
        .iter()
        .position(|o| o.name == "tomato")
        .unwrap();
    let (mut ln_e, mut redness) = (vec![], vec![]);
    for m in 0..80 {
        let ep = vitac_sim::generate::episode(&preset, 4, k + m * n);
        assert_eq!(ep.object.name, "tomato");
        ln_e.push(ep.hidden["modulus_pa"].ln());
        redness.push(median_redness(&ep));
    }
    let r = correlation(&redness, &ln_e);
    assert!((-0.9..-0.35).contains(&r), "redness vs ln E: {r:.3}");
}

/// Two renders of one scene that differ only in gloss: the glossier skin's
/// brightest pixel is much brighter, and nothing off the object changes.
#[test]
fn waxier_skin_shines_brighter() {
    let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
    let cfg = CameraConfig::default_160();
    let render = |gloss: f64| {
        let look = Look {
            ripeness: 0.5,
            gloss,
        };
        let (scene, noise) = common::camera_scene(&cfg, &spec, &look, spec.shape, 8);
        let mut px = vec![0u8; cfg.width * cfg.height * 3];
        let open = State {
            finger_gap: spec.shape.grasp_width() + 0.04,
            ..State::default()
        };
        scene.render(&open, &mut noise.frame(0), &mut px);
        px
    };
    let (matte, waxy) = (render(0.1), render(0.8));
    let brightest = |px: &[u8]| {
        px.chunks(3)
            .map(|p| p.iter().map(|&v| v as u32).sum::<u32>())
            .max()
            .unwrap()
    };
    let changed = matte.iter().zip(&waxy).filter(|(a, b)| a != b).count();
    assert!(changed > 0);
    assert!(
        brightest(&waxy) > brightest(&matte) + 150,
        "highlight {} vs {}",
        brightest(&waxy),
        brightest(&matte)
    );
    // Only object pixels differ: within the apple's bounding box.
    let px = cfg.pixel();
    let r = 0.038 / px + 1.5;
    let cj = cfg.height as f64 / 2.0 + 0.035 / px;
    for (k, (a, b)) in matte.chunks(3).zip(waxy.chunks(3)).enumerate() {
        let (i, j) = ((k % cfg.width) as f64 + 0.5, (k / cfg.width) as f64 + 0.5);
        if (i - cfg.width as f64 / 2.0).abs() > r || (j - cj).abs() > r {
            assert_eq!(a, b, "pixel ({i}, {j}) off the object changed");
        }
    }
}

/// A slippery apple slips early in the exploratory slide and the fingers
/// travel up it; the camera shows them higher by that distance, where a
/// grippy apple's fingers stay put.
#[test]
fn an_early_slip_in_the_slide_shows_as_finger_travel() {
    let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
    let run = |friction: f64| {
        let hidden = common::nominal_hidden(&spec, friction);
        let body = Body::new(&spec, &hidden);
        let traj = simulate(
            &body,
            &hidden,
            &GraspPlan::fruit(6.0),
            &Pad::gelsight(),
            2e-3,
        );
        (body, traj)
    };
    let cfg = CameraConfig::default_160();
    let rise = |friction: f64| {
        let (body, traj) = run(friction);
        let slide = traj
            .phases
            .iter()
            .find(|p| p.phase == vitac_data::Phase::Slide)
            .unwrap();
        let (scene, noise) =
            common::camera_scene(&cfg, &spec, &Look::nominal(&spec), body.shape, 3);
        let row = |s: &State| {
            let mut px = vec![0u8; cfg.width * cfg.height * 3];
            scene.render(s, &mut noise.frame(0), &mut px);
            common::pad_row(&px, cfg.width)
        };
        let (before, after) = (traj.at(slide.start + 0.01), traj.at(slide.end - 0.01));
        // Rows grow downwards: travelling up lowers the row.
        (row(before) - row(after), after.explore_slid)
    };
    let (slippery_rise, slid) = rise(0.2);
    let (grippy_rise, grippy_slid) = rise(0.9);
    assert!(slid > 2e-3, "the slippery apple slid {slid} m");
    assert_eq!(grippy_slid, 0.0);
    let expected = slid / cfg.pixel();
    assert!(
        (slippery_rise - expected).abs() < 0.25 * expected,
        "fingers rose {slippery_rise} px, expected ~{expected}"
    );
    assert!(grippy_rise.abs() < 0.1, "grippy: {grippy_rise} px");
}
