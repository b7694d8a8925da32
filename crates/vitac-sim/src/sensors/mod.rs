//! Sensor renderers. Each sensor has its own rate, resolution and noise and
//! renders from the same physical [`crate::grasp::State`], so every modality
//! carries the cues it carries on a real robot.

pub mod camera;
pub mod force_array;
pub mod tactile;
pub mod taxel;

use vitac_data::rng::Rng;
use vitac_data::Phase;

/// Gaussian noise drawn once per episode and read with per-frame offsets:
/// as random as a fresh draw for a model, at the cost of a table lookup.
#[derive(Debug, Clone)]
pub struct NoiseTable {
    values: Vec<f32>,
}

const NOISE_LEN: usize = 1 << 16;

impl NoiseTable {
    pub fn new(rng: &mut Rng) -> Self {
        NoiseTable {
            values: (0..NOISE_LEN).map(|_| rng.normal() as f32).collect(),
        }
    }
    /// A frame's view: start offset and stride chosen from `key`.
    pub fn frame(&self, key: u64) -> NoiseCursor<'_> {
        let mut k = key;
        let a = vitac_data::rng::splitmix64(&mut k);
        NoiseCursor {
            values: &self.values,
            pos: (a as usize) & (NOISE_LEN - 1),
            step: (((a >> 32) as usize) | 1) & (NOISE_LEN - 1) | 1,
        }
    }
}

/// Sequential reader of a noise table.
pub struct NoiseCursor<'a> {
    values: &'a [f32],
    pos: usize,
    step: usize,
}

impl NoiseCursor<'_> {
    #[inline]
    pub fn next(&mut self) -> f32 {
        self.pos = (self.pos + self.step) & (NOISE_LEN - 1);
        self.values[self.pos]
    }
}

/// Which samples of a sensor an episode records.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// Every `stride`-th sample inside phases `from..=to`.
    Phases {
        from: Phase,
        to: Phase,
        stride: usize,
    },
    /// The sample nearest each of these points: (phase, fraction of the phase).
    Key(Vec<(Phase, f64)>),
}

/// Sample times of a sensor at `rate_hz` whose clock starts at `offset`
/// (seconds, in [0, 1/rate)), restricted to what `plan` records.
pub fn sample_times(
    rate_hz: f64,
    offset: f64,
    plan: &[Record],
    phases: &[vitac_data::PhaseMarker],
    end: f64,
) -> Vec<f64> {
    let period = 1.0 / rate_hz;
    let span = |p: Phase| {
        phases
            .iter()
            .find(|m| m.phase == p)
            .map(|m| (m.start, m.end))
    };
    let mut out: Vec<f64> = Vec::new();
    for rec in plan {
        match rec {
            Record::Phases { from, to, stride } => {
                let start = phases
                    .iter()
                    .filter(|m| m.phase >= *from && m.phase <= *to)
                    .map(|m| m.start)
                    .fold(f64::INFINITY, f64::min);
                let stop = phases
                    .iter()
                    .filter(|m| m.phase >= *from && m.phase <= *to)
                    .map(|m| m.end)
                    .fold(f64::NEG_INFINITY, f64::max)
                    .min(end);
                if !start.is_finite() || !stop.is_finite() {
                    continue;
                }
                let mut k = ((start - offset) / period).ceil().max(0.0) as i64;
                let mut n = 0usize;
                loop {
                    let t = offset + k as f64 * period;
                    if t >= stop {
                        break;
                    }
                    if n % stride.max(&1) == 0 {
                        out.push(t);
                    }
                    n += 1;
                    k += 1;
                }
            }
            Record::Key(points) => {
                for (p, frac) in points {
                    if let Some((a, b)) = span(*p) {
                        let want = a + (b - a) * frac.clamp(0.0, 1.0);
                        let k = ((want - offset) / period).round().max(0.0);
                        out.push(offset + k * period);
                    }
                }
            }
        }
    }
    out.sort_by(f64::total_cmp);
    out.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    out
}

/// Clamp a float to a byte.
#[inline]
pub fn to_u8(v: f32) -> u8 {
    v.clamp(0.0, 255.0).round() as u8
}

/// A tileable height/colour pattern sampled bilinearly.
#[derive(Debug, Clone)]
pub struct Tile {
    pub n: usize,
    /// Sample spacing, m.
    pub spacing: f64,
    pub v: Vec<f32>,
}

impl Tile {
    /// Sum of `waves` random plane waves of wavelength around `period` (m),
    /// normalised to unit standard deviation.
    pub fn waves(rng: &mut Rng, n: usize, spacing: f64, period: f64, waves: usize) -> Self {
        let size = n as f64 * spacing;
        let mut v = vec![0f32; n * n];
        for _ in 0..waves {
            // Integer wave numbers keep the tile periodic.
            let k = (size / period * rng.range(0.7, 1.4)).max(1.0);
            let ang = rng.range(0.0, std::f64::consts::TAU);
            let (kx, ky) = ((k * ang.cos()).round(), (k * ang.sin()).round());
            let phase = rng.range(0.0, std::f64::consts::TAU);
            for j in 0..n {
                for i in 0..n {
                    let a =
                        std::f64::consts::TAU * (kx * i as f64 + ky * j as f64) / n as f64 + phase;
                    v[j * n + i] += a.sin() as f32;
                }
            }
        }
        let sd = (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32)
            .sqrt()
            .max(1e-6);
        v.iter_mut().for_each(|x| *x /= sd);
        Tile { n, spacing, v }
    }

    /// Bilinear sample at (x, y) metres, wrapping.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let fx = x / self.spacing;
        let fy = y / self.spacing;
        let (x0, y0) = (fx.floor(), fy.floor());
        let (wx, wy) = ((fx - x0) as f32, (fy - y0) as f32);
        let n = self.n as i64;
        let xi = (x0 as i64).rem_euclid(n) as usize;
        let yi = (y0 as i64).rem_euclid(n) as usize;
        let x1 = (xi + 1) % self.n;
        let y1 = (yi + 1) % self.n;
        let a = self.v[yi * self.n + xi];
        let b = self.v[yi * self.n + x1];
        let c = self.v[y1 * self.n + xi];
        let d = self.v[y1 * self.n + x1];
        let top = a + (b - a) * wx;
        let bot = c + (d - c) * wx;
        top + (bot - top) * wy
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vitac_data::PhaseMarker;

    #[test]
    fn sample_times_follow_rate_stride_and_phases() {
        let phases = vec![
            PhaseMarker {
                phase: Phase::Pinch,
                start: 0.0,
                end: 1.0,
            },
            PhaseMarker {
                phase: Phase::Lift,
                start: 1.0,
                end: 2.0,
            },
        ];
        let t = sample_times(
            10.0,
            0.05,
            &[Record::Phases {
                from: Phase::Pinch,
                to: Phase::Pinch,
                stride: 2,
            }],
            &phases,
            2.0,
        );
        assert_eq!(t.len(), 5);
        assert!((t[0] - 0.05).abs() < 1e-12 && (t[1] - 0.25).abs() < 1e-12);
        let k = sample_times(
            10.0,
            0.05,
            &[Record::Key(vec![(Phase::Lift, 0.5)])],
            &phases,
            2.0,
        );
        assert_eq!(k.len(), 1);
        assert!((k[0] - 1.45).abs() < 1e-9 || (k[0] - 1.55).abs() < 1e-9);
    }
}
