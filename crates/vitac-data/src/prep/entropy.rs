//! VTN's tactile filtering (Ding et al., Front. Neurorobot. 2023, section
//! 2): the sample entropy of each sensor column of a tactile image, and a
//! median filter whose window grows with it, so noisy sensors are smoothed
//! more than regular ones.
//!
//! Sample entropy (Richman and Moorman, Am. J. Physiol. 2000): among the
//! templates of m and of m + 1 consecutive samples, B and A count the pairs
//! closer than r in Chebyshev distance, self-matches excluded; SampEn =
//! -ln(A / B). Two readings exist and both are here:
//! - [`Templates::Shared`] (the standard, the default): the same N - m
//!   templates for both lengths, so A / B is a conditional probability;
//! - [`Templates::PerLength`] (the VTN paper's eq. 5-10): N - m + 1 and N - m
//!   templates, each count divided by its own number of pairs.
//!
//! They agree to three decimals on long series and differ on VTN's 50-sample
//! columns (tests below). Matching is D <= r (Richman and Moorman) by
//! default, D < r (the paper's text) as an option. Where no pair of length
//! m + 1 matches (A = 0: common at N = 50), SampEn is infinite; it is capped
//! at ln((N - m)(N - m - 1) / 2), the value one matching pair out of all
//! would give, the largest finite sample entropy of the series. A constant
//! column is perfectly regular: 0.

/// Which templates the two counts use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Templates {
    /// N - m templates for both lengths (Richman and Moorman 2000).
    #[default]
    Shared,
    /// N - m + 1 templates of length m and N - m of length m + 1, each count
    /// normalised by its own pairs (the VTN paper's eq. 5-10).
    PerLength,
}

/// When two templates match.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Matching {
    /// Chebyshev distance D <= r (Richman and Moorman 2000).
    #[default]
    AtMost,
    /// D < r (the VTN paper's text).
    Below,
}

/// Sample-entropy settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SampleEntropy {
    /// Template length m (VTN: 2).
    pub m: usize,
    /// Tolerance r as a multiple of the series' population standard deviation (VTN: 0.25).
    pub r_factor: f64,
    /// Tolerance r in the series' own units, the same for every series, in
    /// place of `r_factor` x std. Richman and Moorman compare groups at one
    /// r for this reason: a per-series r judges each series against its own
    /// spread, so a quiet hold reads as irregular as a noisy one.
    #[serde(default)]
    pub r_absolute: Option<f64>,
    #[serde(default)]
    pub templates: Templates,
    #[serde(default)]
    pub matching: Matching,
}

impl Default for SampleEntropy {
    /// VTN's: m = 2, r = 0.25 x std, the standard definition, D <= r.
    fn default() -> Self {
        SampleEntropy {
            m: 2,
            r_factor: 0.25,
            r_absolute: None,
            templates: Templates::Shared,
            matching: Matching::AtMost,
        }
    }
}

/// Population standard deviation.
fn std_dev(x: &[f64]) -> f64 {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<f64>() / n;
    (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt()
}

impl SampleEntropy {
    /// Pairs (i < j) among the first `templates` windows of length `k` within `r`.
    fn matches(&self, x: &[f64], k: usize, templates: usize, r: f64) -> u64 {
        let close = |d: f64| match self.matching {
            Matching::AtMost => d <= r,
            Matching::Below => d < r,
        };
        let mut count = 0;
        for i in 0..templates {
            for j in i + 1..templates {
                let mut d: f64 = 0.0;
                for t in 0..k {
                    d = d.max((x[i + t] - x[j + t]).abs());
                    if !close(d) {
                        break;
                    }
                }
                count += close(d) as u64;
            }
        }
        count
    }

    /// The cap of a series of `n` samples: ln((n - m)(n - m - 1) / 2).
    pub fn cap(&self, n: usize) -> f64 {
        let t = n.saturating_sub(self.m) as f64;
        (t * (t - 1.0) / 2.0).max(1.0).ln()
    }

    /// SampEn of `x`, with r = `r_factor` x its standard deviation; 0 for a
    /// constant series, [`cap`](Self::cap) where a count is 0. A series too
    /// short for two templates of length m + 1 (fewer than m + 3 samples)
    /// gets `cap(n)`, which is 0 there: too short to measure, so never filtered.
    pub fn of(&self, x: &[f64]) -> f64 {
        let (n, m) = (x.len(), self.m);
        if n < m + 3 {
            return self.cap(n);
        }
        let sd = std_dev(x);
        if sd == 0.0 {
            return 0.0;
        }
        let r = self.r_absolute.unwrap_or(self.r_factor * sd);
        let pairs = |t: usize| (t * (t - 1) / 2) as f64;
        let ratio = match self.templates {
            Templates::Shared => {
                let b = self.matches(x, m, n - m, r);
                let a = self.matches(x, m + 1, n - m, r);
                (b > 0 && a > 0).then(|| a as f64 / b as f64)
            }
            Templates::PerLength => {
                let b = self.matches(x, m, n - m + 1, r);
                let a = self.matches(x, m + 1, n - m, r);
                (b > 0 && a > 0).then(|| (a as f64 / pairs(n - m)) / (b as f64 / pairs(n - m + 1)))
            }
        };
        match ratio {
            Some(q) => (-q.ln()).min(self.cap(n)),
            None => self.cap(n),
        }
    }
}

/// The entropy-driven median filter (VTN eq. 11-13): column i is filtered
/// with a window of T_i = ceil(T x En_i) samples, as the odd window 2 z + 1
/// with z = ceil((T_i - 1) / 2), at most `max_window`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdaptiveMedian {
    /// T (VTN: 3).
    pub scale: f64,
    /// Largest window, samples (odd; at 50 Hz, 11 samples span 220 ms).
    pub max_window: usize,
    pub entropy: SampleEntropy,
}

impl Default for AdaptiveMedian {
    fn default() -> Self {
        AdaptiveMedian {
            scale: 3.0,
            max_window: 11,
            entropy: SampleEntropy::default(),
        }
    }
}

impl AdaptiveMedian {
    /// The window 2 z + 1 for a column of entropy `en` (1: unfiltered).
    pub fn window(&self, en: f64) -> usize {
        let t = (self.scale * en.max(0.0)).ceil();
        let z = ((t - 1.0) / 2.0).ceil().max(0.0) as usize;
        (2 * z + 1).min(self.max_window.max(1) | 1)
    }

    /// `x` median-filtered with an odd `window`. Near the ends the window
    /// shrinks symmetrically (half-width min(z, t, N - 1 - t)), so it stays
    /// centred and the end samples are kept as they are.
    pub fn median_filter(x: &[f64], window: usize) -> Vec<f64> {
        let z = window / 2;
        let n = x.len();
        let mut buf = Vec::with_capacity(window);
        (0..n)
            .map(|t| {
                let h = z.min(t).min(n - 1 - t);
                buf.clear();
                buf.extend_from_slice(&x[t - h..=t + h]);
                buf.sort_by(f64::total_cmp);
                buf[h]
            })
            .collect()
    }

    /// Filters every column of a row-major `rows x cols` tactile image (rows:
    /// time, columns: sensors) in place; returns each column's (entropy, window).
    pub fn filter_image(&self, image: &mut [f32], rows: usize, cols: usize) -> Vec<(f64, usize)> {
        assert_eq!(image.len(), rows * cols, "image is not rows x cols");
        (0..cols)
            .map(|c| {
                let column: Vec<f64> = (0..rows).map(|t| image[t * cols + c] as f64).collect();
                let en = self.entropy.of(&column);
                let window = self.window(en);
                for (t, v) in Self::median_filter(&column, window).into_iter().enumerate() {
                    image[t * cols + c] = v as f32;
                }
                (en, window)
            })
            .collect()
    }
}

/// Tactile data quality judged from the data itself, as VTN does (section 2:
/// noise makes a sensor's series irregular, and irregularity is what sample
/// entropy measures): the mean sample entropy of a tactile image's columns,
/// binned into good / medium / poor by two bounds.
///
/// The grade compares recordings with each other, so its tolerance is one
/// absolute r for every series (`r_absolute`), not r = 0.25 x each column's
/// own std: scaled to its own spread, a quiet, clean hold is as irregular
/// as a noisy one, and a spike inflates the std until every template
/// matches (on the simulated `material` set the relative reading ranks the
/// noise levels backwards; the test in `vitac-sim/tests/tactile_quality.rs`
/// shows both). The defaults suit the simulated FSR dividers (0 - 3.3 V):
/// r = 0.08 V, bounds 0.15 and 0.85, where clean holds measure about 0.01,
/// 0.05 V of noise 0.3 - 0.4 and 0.15 V with spikes 1.3 - 1.6. A real
/// sensor's are set from a clean recording's noise and the distribution.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EntropyGrade {
    pub entropy: SampleEntropy,
    /// Mean entropies at the good | medium and medium | poor boundaries.
    pub bounds: [f64; 2],
}

impl Default for EntropyGrade {
    fn default() -> Self {
        EntropyGrade {
            entropy: SampleEntropy {
                r_absolute: Some(0.08),
                ..SampleEntropy::default()
            },
            bounds: [0.15, 0.85],
        }
    }
}

impl EntropyGrade {
    /// Bounds finite, non-negative and ascending; a positive absolute r.
    pub fn validate(&self) -> Result<(), String> {
        let [low, high] = self.bounds;
        if !(low.is_finite() && high.is_finite() && 0.0 <= low && low <= high) {
            return Err(format!(
                "the entropy grade's bounds {:?} must be finite, non-negative and ascending",
                self.bounds
            ));
        }
        match self.entropy.r_absolute {
            Some(r) if !(r.is_finite() && r > 0.0) => Err(format!(
                "the entropy grade's r_absolute {r} must be a positive number"
            )),
            _ => Ok(()),
        }
    }

    /// The mean sample entropy of the columns of a row-major `rows x cols` image.
    pub fn mean_entropy(&self, image: &[f32], rows: usize, cols: usize) -> f64 {
        assert_eq!(image.len(), rows * cols, "image is not rows x cols");
        if cols == 0 {
            return 0.0;
        }
        let total: f64 = (0..cols)
            .map(|c| {
                let column: Vec<f64> = (0..rows).map(|t| image[t * cols + c] as f64).collect();
                self.entropy.of(&column)
            })
            .sum();
        total / cols as f64
    }

    /// 0 good (below the first bound), 1 medium, 2 poor (at or above the second).
    pub fn grade(&self, mean_entropy: f64) -> usize {
        if mean_entropy < self.bounds[0] {
            0
        } else if mean_entropy < self.bounds[1] {
            1
        } else {
            2
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The logistic map x <- 3.9 x (1 - x) from 0.3, 50 samples: irregular,
    /// deterministic, the same in any language.
    fn logistic50() -> Vec<f64> {
        let mut x = vec![0.3];
        for _ in 1..50 {
            let last = x[x.len() - 1];
            x.push(3.9 * last * (1.0 - last));
        }
        x
    }

    #[test]
    fn sample_entropy_matches_independent_values() {
        // Sine of period 100 over 3000 samples, m = 2, r = 0.2 x std:
        // 0.16326 (B = 566823, A = 481443 pairs), from a brute-force Python
        // implementation of Richman and Moorman's definition; the issue's
        // figure is 0.1633. The paper's per-length counts give 0.16301.
        let sine: Vec<f64> = (0..3000)
            .map(|i| (2.0 * std::f64::consts::PI * i as f64 / 100.0).sin())
            .collect();
        let standard = SampleEntropy {
            r_factor: 0.2,
            ..Default::default()
        };
        let paper = SampleEntropy {
            templates: Templates::PerLength,
            ..standard
        };
        assert!((standard.of(&sine) - 0.163259).abs() < 1e-5);
        assert!((paper.of(&sine) - 0.163012).abs() < 1e-5);
        // At VTN's N = 50 they differ: 0.54362 (A = 72, B = 124) against
        // 0.50997, r = 0.25 x std (same Python implementation).
        let x = logistic50();
        let vtn = SampleEntropy::default();
        let vtn_paper = SampleEntropy {
            templates: Templates::PerLength,
            ..vtn
        };
        assert!((vtn.of(&x) - 0.543615).abs() < 1e-5, "{}", vtn.of(&x));
        assert!((vtn_paper.of(&x) - 0.509975).abs() < 1e-5);
        assert!((vtn.of(&x) - vtn_paper.of(&x)).abs() > 0.03);
    }

    #[test]
    fn sample_entropy_by_hand_and_at_its_limits() {
        // 1, 2, 1, 2, ...: every template matches its like, A = B = 6 of 8
        // samples (m = 2, r = 0.5 x std = 0.25): SampEn 0.
        let alt: Vec<f64> = (0..8).map(|i| 1.0 + (i % 2) as f64).collect();
        assert_eq!(SampleEntropy::default().of(&alt), 0.0);
        // A constant column is 0, not undefined (std 0 gives r = 0).
        assert_eq!(SampleEntropy::default().of(&[3.0; 50]), 0.0);
        // A ramp 0, 1, ..., 49 with r = 0.05 x std = 0.72, below one step:
        // no pair matches, the cap ln((50 - 2)(50 - 3) / 2) = ln(1128).
        let ramp: Vec<f64> = (0..50).map(f64::from).collect();
        let e = SampleEntropy {
            r_factor: 0.05,
            ..Default::default()
        };
        assert!((e.of(&ramp) - 1128f64.ln()).abs() < 1e-12);
        assert!((e.cap(50) - 1128f64.ln()).abs() < 1e-12);
        // Ties at D = r: on 0, 1, 0, 1, 0, 1 with r = 1, D <= r matches all
        // C(5, 2) = 10 pairs of length-2 templates, D < r only the 4 pairs
        // of equal ones (0-1 with 0-1: 3 of 3 choose 2, 1-0 with 1-0: 1).
        let alt: Vec<f64> = (0..6).map(|i| (i % 2) as f64).collect();
        let at_most = SampleEntropy::default();
        let below = SampleEntropy {
            matching: Matching::Below,
            ..at_most
        };
        assert_eq!(at_most.matches(&alt, 2, 5, 1.0), 10);
        assert_eq!(below.matches(&alt, 2, 5, 1.0), 4);
    }

    #[test]
    fn entropy_grade_averages_columns_and_bins_by_its_bounds() {
        // Columns: constant (0), and the logistic map at r = 0.08 absolute.
        let noise = logistic50();
        let grade = EntropyGrade::default();
        let alone = grade.entropy.of(&noise);
        let img: Vec<f32> = (0..50).flat_map(|t| [0.5, noise[t] as f32]).collect();
        let mean = grade.mean_entropy(&img, 50, 2);
        assert!((mean - alone / 2.0).abs() < 1e-6, "{mean} vs {alone}");
        // [0.15, 0.85): below good, between medium, at or above poor.
        let g: Vec<usize> = [0.0, 0.149, 0.15, 0.849, 0.85, 9.0]
            .iter()
            .map(|&e| grade.grade(e))
            .collect();
        assert_eq!(g, vec![0, 0, 1, 1, 2, 2]);
        let bad = EntropyGrade {
            bounds: [1.0, 0.5],
            ..grade
        };
        assert!(bad.validate().is_err() && grade.validate().is_ok());
    }

    #[test]
    fn median_filter_on_hand_made_columns() {
        // A spike in a flat column is removed by a window of 3, kept by 1.
        let col = [1.0, 1.0, 9.0, 1.0, 1.0];
        assert_eq!(AdaptiveMedian::median_filter(&col, 3), vec![1.0; 5]);
        assert_eq!(AdaptiveMedian::median_filter(&col, 1), col.to_vec());
        // Window 5 shrinks at the ends: t = 1 sees 0..=2 (median of 5, 3, 1 is 3).
        let col = [5.0, 3.0, 1.0, 4.0, 2.0];
        assert_eq!(
            AdaptiveMedian::median_filter(&col, 5),
            vec![5.0, 3.0, 3.0, 2.0, 2.0]
        );
        // Windows from entropies (T = 3): En 0 -> 1; 0.5 -> T_i 2 -> z 1 -> 3;
        // 1 -> 3 -> 3; 1.1 -> 4 -> z 2 -> 5; large -> the cap 11.
        let f = AdaptiveMedian::default();
        let w: Vec<usize> = [0.0, 0.5, 1.0, 1.1, 7.0]
            .iter()
            .map(|&e| f.window(e))
            .collect();
        assert_eq!(w, vec![1, 3, 3, 5, 11]);
        // Per column of an image: a noisy column is smoothed, a regular
        // (constant) one is left alone.
        let (rows, cols) = (50, 2);
        let noise = logistic50();
        let mut img: Vec<f32> = (0..rows).flat_map(|t| [noise[t] as f32, 0.5]).collect();
        let stats = f.filter_image(&mut img, rows, cols);
        assert!(stats[0].1 > 1 && stats[1] == (0.0, 1));
        assert!((0..rows).all(|t| img[t * cols + 1] == 0.5));
        let rough = |v: &[f32]| v.windows(2).map(|p| (p[1] - p[0]).abs()).sum::<f32>();
        let filtered: Vec<f32> = (0..rows).map(|t| img[t * cols]).collect();
        let raw: Vec<f32> = noise.iter().map(|&v| v as f32).collect();
        assert!(rough(&filtered) < 0.8 * rough(&raw));
    }
}
