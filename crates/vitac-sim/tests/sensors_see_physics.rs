//! Slip must be visible where it is on a robot: the object moving down
//! relative to the fingers in the camera, the markers and texture moving in
//! the tactile image. Checked from rendered pixels, not from internal state.

mod common;

use vitac_data::rng::Rng;
use vitac_sim::contact::Pad;
use vitac_sim::grasp::{simulate, Body, GraspPlan, Hidden, State, Trajectory};
use vitac_sim::objects::fruits;
use vitac_sim::sensors::camera::{CameraConfig, Look};
use vitac_sim::sensors::tactile::{TactileConfig, TactileScene};
use vitac_sim::sensors::NoiseTable;

fn apple(friction: f64, force: f64) -> (Body, Hidden, GraspPlan, Trajectory) {
    let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
    let hidden = common::nominal_hidden(&spec, friction);
    let body = Body::new(&spec, &hidden);
    let plan = GraspPlan::fruit(force);
    let traj = simulate(&body, &hidden, &plan, &Pad::gelsight(), 2e-3);
    (body, hidden, plan, traj)
}

/// Mean row of pixels whose red channel clearly exceeds green and blue (the apple).
fn red_centroid_row(px: &[u8], w: usize) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0.0f64);
    for (k, p) in px.chunks(3).enumerate() {
        if p[0] as f64 > 1.6 * p[1] as f64 && p[0] > 60 {
            sum += (k / w) as f64;
            n += 1.0;
        }
    }
    sum / n.max(1.0)
}

#[test]
fn slip_moves_the_object_down_relative_to_the_fingers_in_the_camera() {
    // Friction well below what 3 N holds: the apple slides during the lift.
    let (body, _, _, slip) = apple(0.12, 3.0);
    let (_, _, _, held) = apple(0.6, 3.0);
    assert!(
        slip.max_drop > 5e-3,
        "the low-friction grasp slides ({} m)",
        slip.max_drop
    );
    assert!(held.max_drop < 1e-4);
    let cfg = CameraConfig::default_160();
    let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
    let (scene, noise) = common::camera_scene(&cfg, &spec, &Look::nominal(&spec), body.shape, 5);
    let n = cfg.width * cfg.height * 3;
    let render = |s: &State| {
        let mut px = vec![0u8; n];
        scene.render(s, &mut noise.frame(0), &mut px);
        px
    };
    // Object row minus finger row, before the lift and at the end.
    let gap = |t: &Trajectory, time: f64| {
        let px = render(t.at(time));
        red_centroid_row(&px, cfg.width) - common::pad_row(&px, cfg.width)
    };
    let lift_start = held
        .phases
        .iter()
        .find(|p| p.phase == vitac_data::Phase::Lift)
        .unwrap()
        .start;
    let end = held.phases.last().unwrap().end - 0.01;
    let held_shift = gap(&held, end) - gap(&held, lift_start - 0.05);
    assert!(
        held_shift.abs() < 0.5,
        "a held apple stays put relative to the fingers ({held_shift} px)"
    );
    // The last state before the apple leaves the fingers: it has slid `drop` metres.
    let sliding = slip.states.iter().rfind(|s| !s.dropped).unwrap();
    assert!(sliding.drop > 10e-3);
    let slip_shift = gap(&slip, sliding.t) - gap(&slip, lift_start - 0.05);
    let expected = sliding.drop / cfg.pixel();
    // Within 20 %: the fingers hide a different part of the disc once it has slid.
    assert!(
        (slip_shift - expected).abs() < 0.2 * expected,
        "slip shows as {slip_shift} px (expected ~{expected})"
    );
}

/// Darkness-weighted centroid of the marker dot near pixel (cx, cy), within +-5 px.
fn dot_centroid(px: &[u8], w: usize, h: usize, cx: f64, cy: f64) -> (f64, f64) {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
    for j in (cy as i64 - 5).max(0)..(cy as i64 + 6).min(h as i64) {
        for i in (cx as i64 - 5).max(0)..(cx as i64 + 6).min(w as i64) {
            let o = (j as usize * w + i as usize) * 3;
            let wgt = (300.0 - (px[o] as f64 + px[o + 1] as f64 + px[o + 2] as f64)).max(0.0);
            sx += wgt * i as f64;
            sy += wgt * j as f64;
            n += wgt;
        }
    }
    (sx / n.max(1e-9), sy / n.max(1e-9))
}

/// Mean displacement (px) of the markers within `radius` m of the window centre, b relative to a.
fn marker_shift(
    a: &[u8],
    b: &[u8],
    scene: &TactileScene,
    cfg: &TactileConfig,
    radius: f64,
) -> (f64, f64) {
    let (w, h) = (cfg.width, cfg.height);
    let (mut dx, mut dy, mut n) = (0.0, 0.0, 0.0);
    for &(mx, my) in scene.markers() {
        if (mx * mx + my * my).sqrt() > radius {
            continue;
        }
        let (cx, cy) = (
            mx / cfg.pixel() + w as f64 / 2.0,
            my / cfg.pixel() + h as f64 / 2.0,
        );
        let (ax, ay) = dot_centroid(a, w, h, cx, cy);
        let (bx, by) = dot_centroid(b, w, h, cx, cy);
        dx += bx - ax;
        dy += by - ay;
        n += 1.0;
    }
    (dx / n, dy / n)
}

#[test]
fn shear_and_slip_move_the_markers_and_the_texture_in_the_tactile_image() {
    let (body, _, _, traj) = apple(0.3, 10.0);
    let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
    let cfg = TactileConfig::gelsight();
    let mut rng = Rng::stream(9, &[]);
    let scene = TactileScene::new(&cfg, &spec.texture, body.surface.radii, &mut rng);
    let noise = NoiseTable::new(&mut rng);
    let n = cfg.width * cfg.height * 3;
    let render = |s: &State| {
        let mut px = vec![0u8; n];
        scene.render(s, &mut noise.frame(1), &mut px);
        px
    };
    let slide = traj
        .phases
        .iter()
        .find(|p| p.phase == vitac_data::Phase::Slide)
        .unwrap();
    let before = traj.at(slide.start + 0.01);
    let sliding = traj.at(slide.end - 0.01);
    assert!(
        sliding.surface_offset.1 > 1e-3,
        "the slide reaches gross slip"
    );
    // Same state without the shear: only the marker field differs.
    let unsheared = State {
        shear: (0.0, 0.0),
        ..*sliding
    };
    let (dx, dy) = marker_shift(&render(&unsheared), &render(sliding), &scene, &cfg, 3e-3);
    // Markers near the contact centre are dragged down by the shear (mu_k P / k_t), not sideways.
    let expected_px = sliding.shear.1 / cfg.pixel();
    // Sub-pixel at 0.12 mm/px, but the anti-aliased dots still move their centroids.
    assert!(expected_px > 0.5);
    assert!(
        dy > 0.5 * expected_px && dy < 1.2 * expected_px,
        "markers moved {dy} px down, shear {expected_px} px"
    );
    assert!(
        dx.abs() < 0.2 * dy,
        "markers moved sideways {dx} px (down {dy})"
    );
    let _ = before;
    // Gross slip slides the texture through the contact: the image changes where markers are not.
    let a = render(traj.at(slide.end - 0.21));
    let b = render(sliding);
    let diff: f64 = a
        .iter()
        .zip(&b)
        .map(|(p, q)| (*p as f64 - *q as f64).abs())
        .sum::<f64>()
        / n as f64;
    let static_diff: f64 = {
        let c = render(traj.at(slide.start - 0.21));
        let d = render(traj.at(slide.start - 0.01));
        c.iter()
            .zip(&d)
            .map(|(p, q)| (*p as f64 - *q as f64).abs())
            .sum::<f64>()
            / n as f64
    };
    assert!(
        diff > 2.0 * static_diff + 0.5,
        "sliding texture changes the image ({diff} vs {static_diff})"
    );
}

/// Left-right asymmetry of the red channel's change where the pad presses:
/// sum of (pressed - unpressed) red right of the contact's centre minus left
/// of it. A GelSight's red light shines from one fixed side, so the sign of
/// this is a property of the sensor.
fn red_asymmetry(pressed: &[f32], unpressed: &[f32], w: usize, h: usize) -> f64 {
    let plane = w * h;
    let d: Vec<f64> = (0..plane)
        .map(|k| (pressed[k] - unpressed[k]) as f64)
        .collect();
    let total: f64 = d.iter().map(|v| v.abs()).sum();
    let cx: f64 = d
        .iter()
        .enumerate()
        .map(|(k, v)| (k % w) as f64 * v.abs())
        .sum::<f64>()
        / total;
    d.iter()
        .enumerate()
        .map(|(k, v)| if ((k % w) as f64) > cx { *v } else { -*v })
        .sum()
}

/// `[3, H, W]` planes in [0, 1] from `[H, W, 3]` bytes.
fn planes(px: &[u8], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * w * h];
    for (k, p) in px.chunks(3).enumerate() {
        for c in 0..3 {
            out[c * w * h + k] = p[c] as f32 / 255.0;
        }
    }
    out
}

/// The default training augmentation keeps tactile frames physical: with a
/// flip drawn, the camera mirrors, and the tactile frame keeps its shading on
/// the side its fixed light makes (no channel swap can mirror a GelSight:
/// no light shines from the mirrored side).
#[test]
fn default_augmentation_keeps_tactile_shading_on_the_lit_side() {
    use vitac_data::prep::{Augment, ClipAugment};
    let (body, _, _, traj) = apple(0.6, 10.0);
    let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
    let cfg = TactileConfig::gelsight();
    let (w, h) = (cfg.width, cfg.height);
    let mut rng = Rng::stream(9, &[]);
    let scene = TactileScene::new(&cfg, &spec.texture, body.surface.radii, &mut rng);
    let noise = NoiseTable::new(&mut rng);
    let render = |s: &State| {
        let mut px = vec![0u8; w * h * 3];
        scene.render(s, &mut noise.frame(1), &mut px);
        planes(&px, w, h)
    };
    let grasp = traj
        .phases
        .iter()
        .find(|p| p.phase == vitac_data::Phase::Grasp)
        .unwrap();
    let pressed = render(traj.at(grasp.end - 0.01));
    let unpressed = render(&State::default());
    let raw = red_asymmetry(&pressed, &unpressed, w, h);
    assert!(raw.abs() > 1.0, "the press shades one side: {raw}");
    // Draw until a flip comes up (about every other draw).
    let a = Augment {
        tactile_noise: 0.0,
        ..Augment::default()
    };
    let mut draw_rng = Rng::stream(2, &[]);
    let aug = std::iter::repeat_with(|| ClipAugment::draw(&a, &mut draw_rng))
        .find(|c| c.flip)
        .unwrap();
    let augmented = |mut f: Vec<f32>| {
        aug.tactile(&mut f, w, h);
        f
    };
    let kept = red_asymmetry(
        &augmented(pressed.clone()),
        &augmented(unpressed.clone()),
        w,
        h,
    );
    assert!(
        kept.signum() == raw.signum() && kept.abs() > 0.5 * raw.abs(),
        "augmented tactile shading {kept} against the sensor's {raw}"
    );
    // The camera does mirror: a clip is flipped, only not its tactile frames.
    let mut cam: Vec<f32> = (0..3 * 4 * 2).map(|k| (k % 4) as f32 / 4.0).collect();
    aug.camera(&mut cam, 4, 2);
    assert!(cam[0] > cam[3], "camera row mirrored: {:?}", &cam[..4]);
    // Flipping the tactile frame too mirrors the light, which no sensor does.
    let mut mirrored = aug;
    mirrored.flip_tactile = true;
    let (mut p, mut u) = (pressed, unpressed);
    mirrored.tactile(&mut p, w, h);
    mirrored.tactile(&mut u, w, h);
    assert!(red_asymmetry(&p, &u, w, h).signum() != raw.signum());
}
