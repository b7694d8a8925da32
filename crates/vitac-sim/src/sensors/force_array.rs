//! Force-sensor arrays in the style of piezoresistive (FSR) sensors on a
//! three-finger hand: 3 fingers x 3 phalanges (proximal, middle, distal) plus
//! one palm sensor, one sample per 20 ms.
//!
//! The hand closes at a constant speed; each sensor meets the object when the
//! closing travel reaches its gap, which depends on the object's shape and
//! size (a sphere meets the distal and middle phalanges; a cylinder wraps all
//! three and the palm; a box meets distal and proximal pads at its faces).
//! Each contact is Hertzian, F = (4/3) E* sqrt(R) x^(3/2), with the sensor's
//! rubber cover in series with the object, so a softer object loads more
//! slowly; closing stops when the summed force reaches the target. Soft
//! foams relax (viscoelastic creep) during the hold. The output is the FSR
//! divider voltage V = Vcc F / (F + F0), plus noise whose level sets the
//! tactile quality label.

use vitac_data::rng::Rng;
use vitac_data::Quality;

use crate::objects::Shape;

pub const SENSORS: usize = 10;

#[derive(Debug, Clone, PartialEq)]
pub struct ForceArrayConfig {
    pub rate_hz: f64,
    /// Supply voltage, V.
    pub vcc: f64,
    /// Force at which the output is Vcc / 2, N.
    pub f_half: f64,
    /// Closing speed of each finger, m/s.
    pub close_speed: f64,
    /// Total grip force target, N.
    pub target_force: f64,
    /// Noise std dev per quality level (good, medium, poor), V.
    pub noise: [f64; 3],
    /// Fraction of samples replaced by spikes per quality level.
    pub spikes: [f64; 3],
}

impl ForceArrayConfig {
    pub fn fsr_10() -> Self {
        ForceArrayConfig {
            rate_hz: 50.0,
            vcc: 3.3,
            f_half: 1.5,
            close_speed: 0.002,
            target_force: 8.0,
            noise: [0.01, 0.05, 0.15],
            spikes: [0.0, 0.01, 0.05],
        }
    }
}

/// Time windows of the squeeze, s.
pub const T_APPROACH: f64 = 0.4;
pub const T_SQUEEZE: f64 = 1.6;
pub const T_HOLD: f64 = 1.4;
pub const T_RELEASE: f64 = 0.6;

/// Sensor gaps (m of closing travel before contact) and local radii for a shape.
fn layout(shape: &Shape, rng: &mut Rng) -> [(f64, f64); SENSORS] {
    let far = (f64::INFINITY, 0.01);
    let mut out = [far; SENSORS];
    let jitter = |rng: &mut Rng| rng.range(0.0, 1.5e-3);
    for f in 0..3 {
        let (prox, mid, dist) = (f * 3, f * 3 + 1, f * 3 + 2);
        match *shape {
            Shape::Sphere { radius } => {
                out[dist] = (jitter(rng), radius);
                out[mid] = (0.004 + jitter(rng), radius);
                if radius > 0.03 {
                    out[prox] = (0.010 + jitter(rng), radius);
                }
            }
            Shape::Cylinder { radius, .. } => {
                out[dist] = (jitter(rng), radius);
                out[mid] = (0.002 + jitter(rng), radius);
                out[prox] = (0.004 + jitter(rng), radius);
            }
            Shape::Box { .. } => {
                // Flat faces meet pad edges: a small effective radius.
                out[dist] = (jitter(rng), 0.004);
                out[prox] = (0.006 + jitter(rng), 0.004);
            }
        }
    }
    out[9] = match *shape {
        Shape::Sphere { radius } if radius > 0.028 => (0.008 + jitter(rng), radius),
        Shape::Cylinder { radius, .. } => (0.006 + jitter(rng), radius),
        Shape::Box { .. } => (0.005 + jitter(rng), 0.02),
        _ => far,
    };
    out
}

/// Simulates the squeeze and returns (times, `[T, 10]` volts).
pub fn squeeze(
    cfg: &ForceArrayConfig,
    shape: &Shape,
    modulus: f64,
    creep: f64,
    quality: Quality,
    rng: &mut Rng,
) -> (Vec<f64>, Vec<f32>) {
    let sensors = layout(shape, rng);
    // Sensor cover: 2 MPa rubber, in series with the object.
    let e_cover = 2.0e6;
    let e_star = 1.0 / ((1.0 - 0.35f64.powi(2)) / modulus + (1.0 - 0.5f64.powi(2)) / e_cover);
    let stiff: Vec<f64> = sensors
        .iter()
        .map(|&(_, r)| 4.0 / 3.0 * e_star * r.sqrt())
        .collect();
    let offset_t = rng.range(0.0, 1.0 / cfg.rate_hz);
    let end = T_APPROACH + T_SQUEEZE + T_HOLD + T_RELEASE;
    let target = cfg.target_force * rng.lognormal(1.0, 0.05);
    let noise = cfg.noise[quality.index()];
    let spikes = cfg.spikes[quality.index()];
    let offsets: Vec<f64> = (0..SENSORS).map(|_| rng.gauss(0.0, 0.02)).collect();
    let (mut times, mut values) = (Vec::new(), Vec::new());
    let dt = 1e-3;
    let mut travel = 0.0f64;
    let mut stop_at: Option<f64> = None;
    let mut k = 0usize;
    let mut t = 0.0;
    let forces = |travel: f64| -> Vec<f64> {
        sensors
            .iter()
            .zip(&stiff)
            .map(|(&(gap, _), &k)| k * (travel - gap).max(0.0).powf(1.5))
            .collect()
    };
    while t < end {
        if (T_APPROACH..T_APPROACH + T_SQUEEZE).contains(&t) && stop_at.is_none() {
            travel += cfg.close_speed * dt;
            if forces(travel).iter().sum::<f64>() >= target {
                stop_at = Some(t);
            }
        }
        if t >= T_APPROACH + T_SQUEEZE + T_HOLD {
            travel = (travel - 5.0 * cfg.close_speed * dt).max(0.0);
        }
        let sample_t = offset_t + k as f64 / cfg.rate_hz;
        if t >= sample_t {
            let relax = match stop_at {
                Some(t0) if t > t0 => 1.0 - creep * (1.0 - (-(t - t0) / 0.5).exp()),
                _ => 1.0,
            };
            for (i, f) in forces(travel).into_iter().enumerate() {
                let f = f * relax;
                let mut v = cfg.vcc * f / (f + cfg.f_half) + offsets[i] + rng.gauss(0.0, noise);
                if rng.chance(spikes) {
                    v = rng.range(0.0, cfg.vcc);
                }
                values.push(v as f32);
            }
            times.push(sample_t);
            k += 1;
        }
        t += dt;
    }
    (times, values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softer_objects_load_more_slowly_and_outputs_stay_in_range() {
        let cfg = ForceArrayConfig::fsr_10();
        let shape = Shape::Cylinder {
            radius: 0.025,
            height: 0.08,
        };
        let rise_time = |modulus: f64| {
            let (t, v) = squeeze(
                &cfg,
                &shape,
                modulus,
                0.0,
                Quality::Good,
                &mut Rng::stream(1, &[0]),
            );
            let total: Vec<f32> = v.chunks(SENSORS).map(|s| s.iter().sum()).collect();
            let peak = total.iter().cloned().fold(0.0, f32::max);
            let i = total.iter().position(|&x| x > 0.8 * peak).unwrap();
            assert!(v.iter().all(|x| (-0.2..3.5).contains(x)));
            t[i]
        };
        assert!(rise_time(0.08e6) > rise_time(2e9) + 0.05);
    }
}
