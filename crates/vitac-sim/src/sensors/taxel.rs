//! Taxel arrays in the style of XELA uSkin sensors: a grid of 3-axis taxels
//! under a silicone skin, each reporting the force over its area.
//!
//! Normal force per taxel is the contact pressure integrated over the taxel
//! (3 x 3 sub-samples); shear follows the traction, which in the stick region
//! is proportional to pressure (q p / P), and twist adds a tangential traction
//! growing with the distance from the contact centre. While the object slides,
//! stick-slip micro-vibration adds broadband noise proportional to the slip
//! speed, the cue slip detectors learn from taxels. Each taxel has its own
//! offset, and white noise.

use vitac_data::rng::Rng;

use crate::contact::Pad;
use crate::grasp::State;

#[derive(Debug, Clone, PartialEq)]
pub struct TaxelConfig {
    /// Taxels per side (4 for a 4 x 4 array).
    pub grid: usize,
    /// Taxel pitch, m.
    pub pitch: f64,
    pub rate_hz: f64,
    pub pad: Pad,
    /// White noise per axis, N.
    pub noise: f64,
    /// Std dev of the per-taxel zero offsets, N.
    pub offset: f64,
    /// Vibration amplitude per m/s of slip speed, N.
    pub slip_vibration: f64,
}

impl TaxelConfig {
    /// 4 x 4 taxels, 4.7 mm pitch, 100 Hz.
    pub fn xela_4x4() -> Self {
        TaxelConfig {
            grid: 4,
            pitch: 4.7e-3,
            rate_hz: 100.0,
            pad: Pad::taxel_skin(),
            noise: 0.004,
            offset: 0.02,
            slip_vibration: 4.0,
        }
    }
}

/// Per-episode state of one taxel sensor.
pub struct TaxelScene {
    cfg: TaxelConfig,
    offsets: Vec<[f64; 3]>,
    centre: (f64, f64),
}

impl TaxelScene {
    pub fn new(cfg: &TaxelConfig, rng: &mut Rng) -> Self {
        let n = cfg.grid * cfg.grid;
        let offsets = (0..n)
            .map(|_| {
                [
                    rng.gauss(0.0, cfg.offset),
                    rng.gauss(0.0, cfg.offset),
                    rng.gauss(0.0, cfg.offset),
                ]
            })
            .collect();
        let centre = (rng.gauss(0.0, 1.5e-3), rng.gauss(0.0, 1.5e-3));
        TaxelScene {
            cfg: cfg.clone(),
            offsets,
            centre,
        }
    }

    /// Forces `[taxels, 3]` (x, y shear; z normal), N, for one state.
    /// `slip_speed`: object speed relative to the fingers, m/s.
    pub fn sample(&self, s: &State, slip_speed: f64, rng: &mut Rng, out: &mut Vec<f32>) {
        let g = self.cfg.grid;
        let pitch = self.cfg.pitch;
        let sub = 3;
        let da = (pitch / sub as f64).powi(2);
        let total = s.contact.load.max(1e-9);
        for j in 0..g {
            for i in 0..g {
                let cx = (i as f64 - (g - 1) as f64 / 2.0) * pitch - self.centre.0;
                let cy = (j as f64 - (g - 1) as f64 / 2.0) * pitch - self.centre.1;
                let mut fz = 0.0;
                for sj in 0..sub {
                    for si in 0..sub {
                        let x = cx + ((si as f64 + 0.5) / sub as f64 - 0.5) * pitch;
                        let y = cy + ((sj as f64 + 0.5) / sub as f64 - 0.5) * pitch;
                        fz += s.contact.pressure(x, y) * da;
                    }
                }
                let share = fz / total;
                // Twist traction ~ r, perpendicular to the radius; scaled to the pad's twist.
                let k_twist =
                    self.cfg.pad.shear_modulus() * da * (sub * sub) as f64 / self.cfg.pad.thickness;
                let tx = -s.twist * cy * k_twist * (fz > 0.0) as u8 as f64;
                let ty = s.twist * cx * k_twist * (fz > 0.0) as u8 as f64;
                let fx = tx;
                let fy = s.tangential * share + ty;
                let vib = self.cfg.slip_vibration * slip_speed * share.sqrt();
                let o = &self.offsets[j * g + i];
                let n = self.cfg.noise;
                out.push((fx + o[0] + rng.gauss(0.0, n) + vib * rng.normal()) as f32);
                out.push((fy + o[1] + rng.gauss(0.0, n) + vib * rng.normal()) as f32);
                out.push((fz + o[2] + rng.gauss(0.0, n) + vib * rng.normal()) as f32);
            }
        }
    }
}
