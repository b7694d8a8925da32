//! Relevance painted on the frames a model read: each heat's grid,
//! stretched over its frame, tints the frame in a dark-to-bright ramp whose
//! opacity grows with relevance, scaled from the row's smallest cell (left
//! as it is) to its largest, over all of the row's frames, so that how
//! relevance moves along time shows and a uniform map paints nothing.
//! Series inputs (taxel arrays) are drawn as channels x steps images, each
//! channel scaled to its own range, with the relevance of each step tinting
//! its column.

use crate::batch::HostInput;
use crate::figure::{fit, text, Canvas, DrawError, Rect, Rgb};

use super::heat::Heat;
use super::{Explanation, HeatRow};

const THUMB_W: usize = 150;
const THUMB_H: usize = 112;
const GAP: i64 = 6;
const MARGIN: i64 = 12;
const TEXT: f64 = 12.0;
const TITLE: f64 = 16.0;
const LINE: i64 = 16;
/// Thumbnails a row shows at most (frames picked evenly).
const MAX_THUMBS: usize = 10;
const BG: Rgb = [255, 255, 255];
const INK: Rgb = [20, 20, 20];
const MUTED: Rgb = [110, 110, 110];
/// Rows of the summary sheet at most.
const SUMMARY_ROWS: usize = 10;

/// The ramp relevance is painted in (dark violet to pale yellow, as
/// perceptual "inferno"-like maps go).
const RAMP: [Rgb; 5] = [
    [20, 11, 52],
    [120, 28, 109],
    [212, 72, 66],
    [250, 166, 26],
    [252, 255, 164],
];

/// The ramp's colour at `t` in [0, 1].
pub fn ramp(t: f64) -> Rgb {
    let t = t.clamp(0.0, 1.0) * (RAMP.len() - 1) as f64;
    let i = (t.floor() as usize).min(RAMP.len() - 2);
    let f = t - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + f * (b as f64 - a as f64)).round() as u8;
    let (a, b) = (RAMP[i], RAMP[i + 1]);
    [mix(a[0], b[0]), mix(a[1], b[1]), mix(a[2], b[2])]
}

/// An input as pictures: frames `[3, H, W]` in [0, 1], or a series.
#[derive(Debug, Clone, PartialEq)]
pub enum Pictures {
    Frames {
        w: usize,
        h: usize,
        /// RGB bytes, one buffer a frame.
        frames: Vec<Vec<u8>>,
    },
    Series {
        steps: usize,
        channels: usize,
        /// `[steps, channels]` values as the model read them.
        values: Vec<f32>,
    },
}

/// The pictures of one sample's input: clips and moments `[L, 3, H, W]`
/// (or with a batch axis of 1), one-channel images `[1, H, W]` (a tactile
/// image of sensors over time, grey, scaled to its range), series `[L, C]`.
pub fn pictures(input: &HostInput) -> Option<Pictures> {
    let shape: &[usize] = match input.shape.as_slice() {
        [1, rest @ ..] if rest.len() == 4 => rest,
        s => s,
    };
    let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    match *shape {
        [l, 3, h, w] => {
            let frames = (0..l)
                .map(|k| {
                    let plane = |c: usize| &input.values[((k * 3 + c) * h) * w..][..h * w];
                    let (r, g, b) = (plane(0), plane(1), plane(2));
                    (0..h * w)
                        .flat_map(|i| [byte(r[i]), byte(g[i]), byte(b[i])])
                        .collect()
                })
                .collect();
            Some(Pictures::Frames { w, h, frames })
        }
        [1, h, w] => {
            let v = &input.values[..h * w];
            let (lo, hi) = v
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
            let scale = |x: f32| if hi > lo { (x - lo) / (hi - lo) } else { 0.5 };
            let grey = v.iter().flat_map(|&x| [byte(scale(x)); 3]).collect();
            Some(Pictures::Frames {
                w,
                h,
                frames: vec![grey],
            })
        }
        [steps, channels] => Some(Pictures::Series {
            steps,
            channels,
            values: input.values.clone(),
        }),
        _ => None,
    }
}

/// The range a heat is painted over: `lo` leaves a pixel as it is, `hi`
/// paints it brightest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    pub lo: f64,
    pub hi: f64,
}

impl Scale {
    /// The range of `heat`'s cells; None where it is uniform (to 1e-9 of its largest).
    pub fn of(heat: &Heat) -> Option<Scale> {
        let lo = heat
            .frames
            .values()
            .flatten()
            .cloned()
            .fold(f64::INFINITY, f64::min);
        let hi = heat.max();
        (hi - lo > 1e-9 * hi.abs().max(f64::MIN_POSITIVE)).then_some(Scale { lo, hi })
    }
}

/// `rgb` (`size` = (w, h)) with `grid` (`cells` = (rows, cols), row-major,
/// stretched over the frame) painted over `scale` (None: left as it is).
pub fn overlay(
    rgb: &[u8],
    size: (usize, usize),
    grid: &[f64],
    cells: (usize, usize),
    scale: Option<Scale>,
) -> Vec<u8> {
    let ((w, h), (rows, cols)) = (size, cells);
    let mut out = rgb.to_vec();
    let Some(Scale { lo, hi }) = scale else {
        return out;
    };
    if rows == 0 || cols == 0 {
        return out;
    }
    for y in 0..h {
        let r = (y * rows / h).min(rows - 1);
        for x in 0..w {
            let c = (x * cols / w).min(cols - 1);
            let t = (grid[r * cols + c] - lo) / (hi - lo);
            let alpha = 0.75 * t.clamp(0.0, 1.0);
            let tint = ramp(t);
            let p = &mut out[(y * w + x) * 3..][..3];
            for (v, &k) in p.iter_mut().zip(&tint) {
                *v = ((1.0 - alpha) * *v as f64 + alpha * k as f64).round() as u8;
            }
        }
    }
    out
}

/// A series as a `steps x channels` picture (time across), each channel
/// scaled to its own range; at most 64 rows (channels averaged in bands).
fn series_picture(steps: usize, channels: usize, values: &[f32]) -> (usize, usize, Vec<u8>) {
    let rows = channels.clamp(1, 64);
    let band =
        |r: usize| (r * channels / rows)..((r + 1) * channels / rows).max(r * channels / rows + 1);
    let mut grid = vec![0.0f64; rows * steps];
    for r in 0..rows {
        for s in 0..steps {
            let b = band(r);
            let n = b.len() as f64;
            grid[r * steps + s] = b.map(|c| values[s * channels + c] as f64).sum::<f64>() / n;
        }
    }
    let mut px = vec![0u8; rows * steps * 3];
    for r in 0..rows {
        let row = &grid[r * steps..][..steps];
        let (lo, hi) = row
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        for s in 0..steps {
            let t = if hi > lo {
                (row[s] - lo) / (hi - lo)
            } else {
                0.5
            };
            let g = (40.0 + 200.0 * t).round() as u8;
            px[(r * steps + s) * 3..][..3].copy_from_slice(&[g, g, g]);
        }
    }
    (steps, rows, px)
}

/// One thumbnail: the picture and its caption.
struct Thumb {
    w: usize,
    h: usize,
    px: Vec<u8>,
    caption: String,
    /// A series picture: given a wide box.
    wide: bool,
}

/// The thumbnails of one heat row over its input's pictures.
fn thumbs(heat: &Heat, pics: &Pictures) -> Vec<Thumb> {
    let scale = Scale::of(heat);
    let total = heat.total().max(f64::MIN_POSITIVE);
    match pics {
        Pictures::Frames { w, h, frames } => {
            let shown: Vec<usize> = heat
                .frames
                .keys()
                .copied()
                .filter(|&f| f < frames.len())
                .collect();
            pick(&shown, MAX_THUMBS)
                .into_iter()
                .map(|f| {
                    let cells = &heat.frames[&f];
                    // A step heat (1 x 1) tints the whole frame.
                    let px = overlay(&frames[f], (*w, *h), cells, (heat.rows, heat.cols), scale);
                    let share = cells.iter().sum::<f64>() / total;
                    Thumb {
                        w: *w,
                        h: *h,
                        px,
                        caption: format!("#{f}  {:.0}%", 100.0 * share),
                        wide: false,
                    }
                })
                .collect()
        }
        Pictures::Series {
            steps,
            channels,
            values,
        } => {
            let (w, h, px) = series_picture(*steps, *channels, values);
            let per_step: Vec<f64> = (0..*steps)
                .map(|s| heat.frames.get(&s).map_or(0.0, |c| c.iter().sum()))
                .collect();
            let step_heat = Heat {
                input: heat.input.clone(),
                rows: 1,
                cols: 1,
                frames: per_step.iter().map(|&v| vec![v]).enumerate().collect(),
            };
            let px = overlay(&px, (w, h), &per_step, (1, *steps), Scale::of(&step_heat));
            let (peak, _) = per_step
                .iter()
                .enumerate()
                .fold((0, f64::MIN), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
            vec![Thumb {
                w,
                h,
                px,
                caption: format!("{steps} steps x {channels} channels, peak at step {peak}"),
                wide: true,
            }]
        }
    }
}

/// `k` of `items`, evenly spread, first and last kept.
fn pick(items: &[usize], k: usize) -> Vec<usize> {
    if items.len() <= k {
        return items.to_vec();
    }
    (0..k)
        .map(|i| items[i * (items.len() - 1) / (k - 1).max(1)])
        .collect()
}

/// The header lines of every sheet: model, episode, sample and predictions.
fn header(e: &Explanation) -> Vec<String> {
    let mut lines = vec![format!(
        "{} on episode {}, sample [{:.2}, {:.2}] s",
        e.model, e.episode, e.span.0, e.span.1
    )];
    for (h, truth) in e.heads.iter().zip(&e.truth) {
        let probs: Vec<String> = h
            .classes
            .iter()
            .zip(&h.probabilities)
            .map(|(c, p)| format!("{c} {p:.2}"))
            .collect();
        let truth = truth
            .as_deref()
            .map_or(String::new(), |t| format!("; truth {t}"));
        lines.push(format!(
            "{}: predicted {} ({}){truth}",
            h.head,
            h.classes[h.predicted],
            probs.join(", ")
        ));
    }
    lines
}

/// A sheet: a title, the header, then one labelled row of thumbnails per heat row.
pub fn rows_sheet(e: &Explanation, title: &str, rows: &[&HeatRow]) -> Result<Canvas, DrawError> {
    let lines = header(e);
    let laid: Vec<(String, Vec<Thumb>)> = rows
        .iter()
        .map(|r| {
            let pics = e
                .inputs
                .iter()
                .find(|(n, _)| *n == r.heat.input)
                .and_then(|(_, i)| pictures(i));
            let uniform = if Scale::of(&r.heat).is_none() {
                ", uniform"
            } else {
                ""
            };
            let label = format!(
                "{} on {} ({}x{} grid{uniform})",
                r.source, r.heat.input, r.heat.rows, r.heat.cols
            );
            (label, pics.map(|p| thumbs(&r.heat, &p)).unwrap_or_default())
        })
        .collect();
    // Each thumbnail fitted in its box; series pictures get a wide box.
    let boxed = |t: &Thumb| {
        let max_w = if t.wide {
            MAX_THUMBS * THUMB_W / 2
        } else {
            THUMB_W
        };
        fit(t.w, t.h, max_w, THUMB_H)
    };
    let row_h = LINE + THUMB_H as i64 + LINE + GAP * 2;
    let width = laid
        .iter()
        .map(|(_, ts)| ts.iter().map(|t| boxed(t).0 as i64 + GAP).sum::<i64>())
        .max()
        .unwrap_or(0)
        .max(640)
        + 2 * MARGIN;
    let top = MARGIN + LINE + 4 + lines.len() as i64 * LINE + GAP;
    let height = top + laid.len().max(1) as i64 * row_h + MARGIN;
    let mut canvas = Canvas::new(width as usize, height as usize, BG);
    let mut captions = Vec::new();
    for (k, (label, ts)) in laid.iter().enumerate() {
        let y = top + k as i64 * row_h;
        let mut x = MARGIN;
        for t in ts {
            let (w, h) = boxed(t);
            canvas.blit(&t.px, t.w, t.h, Rect::new(x, y + LINE, w as i64, h as i64));
            captions.push((x, y + LINE + h as i64 + 2, t.caption.clone()));
            x += w as i64 + GAP;
        }
        captions.push((MARGIN, y, label.clone()));
        if ts.is_empty() {
            captions.push((MARGIN, y + LINE, "(no pictures of this input)".into()));
        }
    }
    {
        let area = canvas.area();
        text(&area, MARGIN, MARGIN, title, TITLE, INK)?;
        for (i, l) in lines.iter().enumerate() {
            text(
                &area,
                MARGIN,
                MARGIN + LINE + 4 + i as i64 * LINE,
                l,
                TEXT,
                INK,
            )?;
        }
        for (x, y, s) in &captions {
            let colour = if s.starts_with('#') { MUTED } else { INK };
            text(&area, *x, *y, s, TEXT, colour)?;
        }
    }
    Ok(canvas)
}

/// The summary: the rollout rows (where the model has them), then the
/// cross-modal maps, then the other maps, at most [`SUMMARY_ROWS`] rows.
pub fn summary_sheet(e: &Explanation) -> Result<Canvas, DrawError> {
    // Uniform maps (the FRM's same-place maps, a 1 x 1 grid) show nothing.
    let shows = |r: &&HeatRow| Scale::of(&r.heat).is_some();
    let cross: Vec<&HeatRow> = e.layers.iter().filter(|r| r.cross).filter(shows).collect();
    let other: Vec<&HeatRow> = e.layers.iter().filter(|r| !r.cross).filter(shows).collect();
    let rows: Vec<&HeatRow> = e
        .rollout
        .iter()
        .chain(&e.cam)
        .chain(&e.features)
        .chain(cross)
        .chain(other)
        .take(SUMMARY_ROWS)
        .collect();
    let title = if !e.cam.is_empty() {
        "vitac explain: Grad-CAM of the predicted class"
    } else if e.rollout.is_empty() {
        "vitac explain: attention received"
    } else {
        "vitac explain: attention rollout, then the cross-modal maps"
    };
    rows_sheet(e, title, &rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The painted pixel that changes most lies in the cell with the most
    /// relevance, and a cell of zero relevance keeps the frame's pixels.
    #[test]
    fn overlay_peaks_in_the_most_relevant_cell_and_leaves_zero_cells_alone() {
        let (w, h) = (40, 30);
        let grey = vec![128u8; w * h * 3];
        let (rows, cols) = (3, 4);
        let mut grid = vec![0.0; rows * cols];
        grid[6] = 1.0; // row 1, col 2: x 20..30, y 10..20
        grid[0] = 0.25;
        let scale = Some(Scale { lo: 0.0, hi: 1.0 });
        let out = overlay(&grey, (w, h), &grid, (rows, cols), scale);
        let change =
            |i: usize| -> i32 { (0..3).map(|c| (out[i * 3 + c] as i32 - 128).abs()).sum() };
        let best = (0..w * h).max_by_key(|&i| change(i)).unwrap();
        let (x, y) = (best % w, best / w);
        assert!(
            (20..30).contains(&x) && (10..20).contains(&y),
            "peak at {x}, {y}"
        );
        // Cell (2, 3) has no relevance: untouched.
        assert_eq!(change(25 * w + 35), 0);
        // The weaker cell changes less than the peak.
        assert!(change(5 * w + 5) > 0 && change(5 * w + 5) < change(best));
    }

    #[test]
    fn clips_and_series_become_pictures() {
        // A one-channel image [1, 2, 2] is grey, scaled to its range.
        let image = HostInput {
            shape: vec![1, 2, 2],
            values: vec![0.0, 2.0, 4.0, 4.0],
            keys: None,
        };
        let Some(Pictures::Frames { frames, .. }) = pictures(&image) else {
            panic!("not an image");
        };
        assert_eq!(
            frames[0],
            vec![0, 0, 0, 128, 128, 128, 255, 255, 255, 255, 255, 255]
        );
        // [1, 2, 3, 1, 2]: two frames of 1 x 2 pixels.
        let values: Vec<f32> = (0..12).map(|k| k as f32 / 11.0).collect();
        let clip = HostInput {
            shape: vec![1, 2, 3, 1, 2],
            values,
            keys: None,
        };
        let Some(Pictures::Frames { w, h, frames }) = pictures(&clip) else {
            panic!("not frames");
        };
        assert_eq!((w, h, frames.len()), (2, 1, 2));
        // Frame 1, pixel 0: r = 6/11, g = 8/11, b = 10/11.
        let byte = |k: f32| (k / 11.0 * 255.0).round() as u8;
        assert_eq!(&frames[1][..3], &[byte(6.0), byte(8.0), byte(10.0)]);
        let series = HostInput {
            shape: vec![5, 4],
            values: vec![0.0; 20],
            keys: None,
        };
        assert!(matches!(
            pictures(&series),
            Some(Pictures::Series {
                steps: 5,
                channels: 4,
                ..
            })
        ));
    }

    #[test]
    fn the_ramp_runs_from_dark_to_bright() {
        let lum = |c: Rgb| c.iter().map(|&v| v as u32).sum::<u32>();
        assert_eq!(ramp(0.0), RAMP[0]);
        assert_eq!(ramp(1.0), RAMP[4]);
        assert!(lum(ramp(0.0)) < lum(ramp(0.5)) && lum(ramp(0.5)) < lum(ramp(1.0)));
    }
}
