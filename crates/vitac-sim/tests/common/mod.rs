//! Helpers shared by the simulator's tests.

use vitac_sim::grasp::Hidden;
use vitac_sim::objects::ObjectSpec;

/// The catalogue's values for `spec` at nominal size, with `friction`, a
/// 4 m/s^2 lift, no shake or offset, and a damage pressure never reached.
pub fn nominal_hidden(spec: &ObjectSpec, friction: f64) -> Hidden {
    Hidden {
        friction,
        size_scale: 1.0,
        density_scale: 1.0,
        mass: spec.mass,
        modulus: spec.modulus,
        lift_accel: 4.0,
        shake_accel: 0.0,
        com_offset: 0.0,
        damage_pressure: 1e9,
    }
}

/// Mean row of the finger pads in a camera frame (the darkest grey pixels).
pub fn pad_row(px: &[u8], w: usize) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0.0f64);
    for (k, p) in px.chunks(3).enumerate() {
        let grey = (p[0] as i32 - p[2] as i32).abs() < 12 && (p[1] as i32 - p[2] as i32).abs() < 12;
        if grey && p[0] < 60 {
            sum += (k / w) as f64;
            n += 1.0;
        }
    }
    sum / n.max(1.0)
}

/// A parallel-jaw camera scene of `spec` drawn as `shape` with `look`, and
/// its noise table, from the random stream `seed` (scene first, then noise).
pub fn camera_scene(
    cfg: &vitac_sim::sensors::camera::CameraConfig,
    spec: &ObjectSpec,
    look: &vitac_sim::sensors::camera::Look,
    shape: vitac_sim::objects::Shape,
    seed: u64,
) -> (
    vitac_sim::sensors::camera::CameraScene,
    vitac_sim::sensors::NoiseTable,
) {
    let mut rng = vitac_data::rng::Rng::stream(seed, &[]);
    let scene = vitac_sim::sensors::camera::CameraScene::new(
        cfg,
        spec,
        look,
        shape,
        vitac_sim::sensors::camera::Occlusion::None,
        false,
        &mut rng,
    );
    let noise = vitac_sim::sensors::NoiseTable::new(&mut rng);
    (scene, noise)
}
