//! Putting unaligned streams on one time grid.

use crate::episode::{Episode, Phase, PhaseMarker, Stream};

/// Which part of an episode a task reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Window {
    /// The exploratory pinch and slide, before the grasp (STR-CMFNet's input).
    Exploration,
    /// From the pinch through lift and hold: shows the outcome itself.
    ThroughLift,
    /// Lift and hold / shake only.
    Lift,
    /// The whole episode.
    All,
}

impl Window {
    pub fn name(self) -> &'static str {
        match self {
            Window::Exploration => "exploration",
            Window::ThroughLift => "through-lift",
            Window::Lift => "lift",
            Window::All => "all",
        }
    }
}

/// Time span `[start, end)` of `window` in `ep`, or None if its phases are absent.
pub fn window_of(ep: &Episode, window: Window) -> Option<(f64, f64)> {
    match window {
        Window::All => Some((0.0, ep.duration() + 1e-9)),
        _ => phase_window(&ep.phases, window),
    }
}

/// [`window_of`] from the phase markers alone; None for [`Window::All`]
/// (its end is the recording's, which the phases do not hold) and where the
/// window's phases are absent.
pub fn phase_window(phases: &[PhaseMarker], window: Window) -> Option<(f64, f64)> {
    let span = |from: &[Phase]| {
        let ms: Vec<_> = phases.iter().filter(|p| from.contains(&p.phase)).collect();
        if ms.is_empty() {
            None
        } else {
            Some((
                ms.iter().map(|p| p.start).fold(f64::INFINITY, f64::min),
                ms.iter().map(|p| p.end).fold(f64::NEG_INFINITY, f64::max),
            ))
        }
    };
    match window {
        Window::Exploration => span(&[Phase::Pinch, Phase::Slide]),
        Window::ThroughLift => span(&[
            Phase::Pinch,
            Phase::Slide,
            Phase::Grasp,
            Phase::Lift,
            Phase::Hold,
            Phase::Shake,
        ]),
        Window::Lift => span(&[Phase::Lift, Phase::Hold, Phase::Shake]),
        Window::All => None,
    }
}

/// The samples of a stream with sorted times `t` that a clip read inside
/// `[start, end)` can reach: every sample inside, and the nearest one on
/// either side (a clip's other streams take the sample nearest each of its
/// times, which may lie just outside the span). A recording cut to this
/// range gives every clip of the span the same samples as the whole one.
pub fn reachable_range(t: &[f64], (start, end): (f64, f64)) -> std::ops::Range<usize> {
    let first = t.partition_point(|&x| x < start).saturating_sub(1);
    let past = (t.partition_point(|&x| x < end) + 1).min(t.len());
    first..past.max(first)
}

/// `n` sample indices of `stream` inside `[start, end)`, spread evenly over
/// the samples there (first and last included). None if fewer than `n`.
pub fn clip_indices(stream: &Stream, (start, end): (f64, f64), n: usize) -> Option<Vec<usize>> {
    let inside: Vec<usize> = (0..stream.len())
        .filter(|&i| stream.t[i] >= start && stream.t[i] < end)
        .collect();
    if inside.len() < n || n == 0 {
        return None;
    }
    if n == 1 {
        return Some(vec![inside[inside.len() - 1]]);
    }
    Some(
        (0..n)
            .map(|k| inside[(k * (inside.len() - 1) + (n - 1) / 2) / (n - 1)])
            .collect(),
    )
}

/// For each time in `times`, the index of `stream`'s nearest sample.
pub fn nearest_indices(stream: &Stream, times: &[f64]) -> Option<Vec<usize>> {
    times.iter().map(|&t| stream.nearest(t)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::*;

    fn stream(t: Vec<f64>) -> Stream {
        let n = t.len();
        Stream {
            info: StreamInfo {
                name: "s".into(),
                kind: StreamKind::Gripper,
                sensor: "x".into(),
                rate_hz: 10.0,
                sample_shape: vec![2],
                units: None,
                calibration: None,
            },
            t,
            data: StreamData::Array(vec![0.0; 2 * n]),
        }
    }

    #[test]
    fn clips_spread_evenly_and_nearest_matches() {
        let s = stream((0..20).map(|i| i as f64 * 0.1).collect());
        let idx = clip_indices(&s, (0.5, 1.3), 3).unwrap();
        assert_eq!(idx, vec![5, 9, 12]);
        assert!(clip_indices(&s, (0.5, 0.7), 3).is_none());
        let cam = stream(vec![0.02, 0.51, 0.93, 1.24]);
        let times: Vec<f64> = idx.iter().map(|&i| s.t[i]).collect();
        assert_eq!(nearest_indices(&cam, &times).unwrap(), vec![1, 2, 3]);
    }

    #[test]
    fn reachable_range_keeps_the_span_and_one_sample_either_side() {
        let t: Vec<f64> = (0..10).map(|i| i as f64).collect();
        // Inside [2.5, 6.0): 3, 4, 5; then 2 before and 6 at the end.
        assert_eq!(reachable_range(&t, (2.5, 6.0)), 2..7);
        assert_eq!(reachable_range(&t, (-1.0, 0.5)), 0..2);
        assert_eq!(reachable_range(&t, (8.5, 20.0)), 8..10);
        assert_eq!(reachable_range(&[], (0.0, 1.0)), 0..0);
        // Every nearest sample of a time inside the span lies in the range.
        for k in 0..=35 {
            let time = 2.5 + 0.1 * k as f64;
            let i = stream(t.clone()).nearest(time).unwrap();
            assert!((2..7).contains(&i), "t = {time}: nearest {i}");
        }
    }
}
