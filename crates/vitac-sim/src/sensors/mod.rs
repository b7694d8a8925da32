//! Sensor renderers. Each sensor has its own rate, resolution and noise and
//! renders from the same physical [`crate::grasp::State`], so every modality
//! carries the cues it carries on a real robot.

pub mod camera;
pub mod force_array;
pub mod tactile;
pub mod taxel;

use vitac_data::rng::Rng;
use vitac_data::Phase;

/// Gaussian noise drawn once (from a fixed seed) and read from a random
/// start per frame: as random as a fresh draw for a model, at the cost of a
/// sequential read. The table is the same in every process, so output stays
/// a function of (seed, index) alone.
#[derive(Debug, Clone)]
pub struct NoiseTable {
    values: &'static [f32],
    key: u64,
}

static NOISE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();

// Larger than any frame, read sequentially from a random start: cache friendly.
const NOISE_LEN: usize = 1 << 18;

impl NoiseTable {
    pub fn new(rng: &mut Rng) -> Self {
        let values = NOISE.get_or_init(|| {
            let mut r = Rng::stream(0x0015_E000, &[]);
            (0..NOISE_LEN).map(|_| r.normal() as f32).collect()
        });
        NoiseTable {
            values,
            key: rng.next_u64(),
        }
    }
    /// A frame's view: a start offset chosen from `key`.
    pub fn frame(&self, key: u64) -> NoiseCursor<'_> {
        let mut k = key ^ self.key;
        let a = vitac_data::rng::splitmix64(&mut k);
        NoiseCursor {
            values: self.values,
            pos: (a as usize) & (NOISE_LEN - 1),
        }
    }
}

/// Sequential reader of a noise table.
pub struct NoiseCursor<'a> {
    values: &'a [f32],
    pos: usize,
}

impl NoiseCursor<'_> {
    #[inline]
    pub fn sample(&mut self) -> f32 {
        self.pos = (self.pos + 1) & (NOISE_LEN - 1);
        self.values[self.pos]
    }

    /// The next `out.len()` samples, as that many calls of
    /// [`sample`](Self::sample) would give them.
    pub fn fill(&mut self, out: &mut [f32]) {
        let mut filled = 0;
        while filled < out.len() {
            let start = (self.pos + 1) & (NOISE_LEN - 1);
            let run = (NOISE_LEN - start).min(out.len() - filled);
            out[filled..filled + run].copy_from_slice(&self.values[start..start + run]);
            filled += run;
            self.pos = (start + run - 1) & (NOISE_LEN - 1);
        }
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
                    if n.is_multiple_of(*stride.max(&1)) {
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
    // Round half up; `as` saturates, and NaN becomes 0.
    (v + 0.5).clamp(0.0, 255.0) as u8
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
        assert!(n.is_power_of_two(), "tile size must be a power of two");
        let size = n as f64 * spacing;
        let mut v = vec![0f32; n * n];
        for _ in 0..waves {
            // Integer wave numbers keep the tile periodic.
            let k = (size / period * rng.range(0.7, 1.4)).max(1.0);
            let ang = rng.range(0.0, std::f64::consts::TAU);
            let (kx, ky) = ((k * ang.cos()).round(), (k * ang.sin()).round());
            let phase = rng.range(0.0, std::f64::consts::TAU);
            // sin(A_i + B_j) = sin A_i cos B_j + cos A_i sin B_j: 4n sines per wave, not n^2.
            let tau = std::f64::consts::TAU;
            let ai: Vec<(f32, f32)> = (0..n)
                .map(|i| (tau * kx * i as f64 / n as f64 + phase).sin_cos())
                .map(|(s, c)| (s as f32, c as f32))
                .collect();
            let bj: Vec<(f32, f32)> = (0..n)
                .map(|j| (tau * ky * j as f64 / n as f64).sin_cos())
                .map(|(s, c)| (s as f32, c as f32))
                .collect();
            for (j, &(sb, cb)) in bj.iter().enumerate() {
                for (i, &(sa, ca)) in ai.iter().enumerate() {
                    v[j * n + i] += sa * cb + ca * sb;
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
        // Tiles are a power of two wide: wrapping is a mask.
        let mask = self.n - 1;
        let xi = (x0 as i64 as usize) & mask;
        let yi = (y0 as i64 as usize) & mask;
        let x1 = (xi + 1) & mask;
        let y1 = (yi + 1) & mask;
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

    /// `fill` gives what as many `sample` calls give, across the table's
    /// end, and leaves the cursor where they would.
    #[test]
    fn a_filled_run_equals_sequential_samples() {
        let table = NoiseTable::new(&mut Rng::stream(3, &[]));
        for key in [0u64, 7, 12345] {
            let mut a = table.frame(key);
            let mut b = table.frame(key);
            // Start 10 samples before the table's end, then cross it.
            let skip = NOISE_LEN.wrapping_sub(10 + a.pos) & (NOISE_LEN - 1);
            for _ in 0..skip {
                a.sample();
                b.sample();
            }
            let mut run = vec![0f32; 25];
            a.fill(&mut run);
            let one_by_one: Vec<f32> = (0..25).map(|_| b.sample()).collect();
            assert_eq!(run, one_by_one);
            assert_eq!(a.sample(), b.sample());
        }
    }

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
