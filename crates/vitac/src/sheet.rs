//! Contact sheet: one PNG that shows a person what happened in one grasp
//! trial. From top to bottom: a text header (object, force parameters,
//! labels, hidden ground truth), a phase bar with the slip flags under it,
//! one row of sample frames per image stream, and line plots of every array
//! stream. The phase bar and all plots share one time axis, so the eye can
//! follow a moment straight down the sheet. Drawn with plotters (see
//! [`crate::figure`]): the time axis and every plot's axes are plotters charts.

use std::path::{Path, PathBuf};

use vitac_data::{Episode, Phase, PhaseMarker, Stream, StreamKind};

use plotters::prelude::*;

use crate::figure::{
    colour, fill, fit, fmt_num, font, line, outline, text, text_width, Area, Canvas, DrawError,
    Rect, Rgb, TAB10,
};

/// Why a contact sheet could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SheetError {
    #[error(transparent)]
    Draw(#[from] DrawError),
    #[error("{}: cannot write the contact sheet: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Where the parts of a rendered sheet lie, for tests and for callers that
/// annotate the sheet further.
#[derive(Debug, Clone, PartialEq)]
pub struct SheetLayout {
    /// The phase bar; x follows the shared time axis.
    pub phase_bar: Rect,
    /// The slip strip under the phase bar (present when the episode has a slip track).
    pub slip_strip: Option<Rect>,
    /// Per image stream: its name and the rectangle of every thumbnail drawn.
    pub thumbs: Vec<(String, Vec<Rect>)>,
    /// Per plot: the stream name and the plot area.
    pub plots: Vec<(String, Rect)>,
    /// Left and right x of the time axis, and the episode duration it spans (s).
    pub time_axis: (i64, i64, f64),
}

const MAX_THUMBS: usize = 8;
const THUMB_W: usize = 160;
const THUMB_H: usize = 120;
const THUMB_GAP: i64 = 8;
const MARGIN: i64 = 12;
/// Room left of the time axis for row names and y-axis values (9 glyphs).
const GUTTER: i64 = 80;
const SHEET_W: i64 = 2 * MARGIN + MAX_THUMBS as i64 * (THUMB_W as i64 + THUMB_GAP);
const LINE: i64 = 12;
/// Text sizes (pixels) of body text and of the title line.
const TEXT: f64 = 11.0;
const TITLE: f64 = 18.0;
/// Average advance of a body-text character, for wrapping header lines.
const CHAR_W: i64 = 6;
const BAR_H: i64 = 18;
const SLIP_H: i64 = 6;
const PLOT_H: i64 = 80;
const SECTION_GAP: i64 = 10;

const BG: Rgb = [255, 255, 255];
const INK: Rgb = [20, 20, 20];
const MUTED: Rgb = [110, 110, 110];
const FAINT: Rgb = [222, 222, 222];
const FRAME: Rgb = [170, 170, 170];
const SLIP: Rgb = [220, 30, 30];
const NO_SLIP: Rgb = [215, 215, 215];
/// Line colours, cycled.
const PALETTE: [Rgb; 10] = TAB10;

/// The colour a phase has on the phase bar.
pub fn phase_colour(p: Phase) -> Rgb {
    match p {
        Phase::BeforeGrasp => [185, 185, 185],
        Phase::Pinch => [110, 165, 235],
        Phase::Slide => [100, 200, 205],
        Phase::Grasp => [130, 205, 115],
        Phase::Lift => [245, 185, 80],
        Phase::Hold => [180, 145, 225],
        Phase::Shake => [235, 130, 170],
    }
}

/// Renders the contact sheet of `ep` and writes it to `out` as PNG.
pub fn contact_sheet(ep: &Episode, out: &Path) -> Result<(), SheetError> {
    render_contact_sheet(ep)?
        .save_png(out)
        .map_err(|source| SheetError::Io {
            path: out.to_path_buf(),
            source,
        })
}

/// Renders the contact sheet of `ep` in memory.
pub fn render_contact_sheet(ep: &Episode) -> Result<Canvas, DrawError> {
    Ok(render_with_layout(ep)?.0)
}

/// Maps episode time to x on the sheet.
struct TimeAxis {
    x0: i64,
    x1: i64,
    dur: f64,
}

impl TimeAxis {
    fn x(&self, t: f64) -> i64 {
        let f = if t.is_finite() {
            (t / self.dur).clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.x0 + (f * (self.x1 - self.x0) as f64).round() as i64
    }
}

/// One line of a plot.
struct Series {
    label: String,
    colour: Rgb,
    /// `(time s, value)`.
    pts: Vec<(f64, f64)>,
}

/// A section of the sheet below the phase bar, planned before drawing so the
/// canvas can be allocated once at its final height.
enum Section<'a> {
    Frames(&'a Stream),
    Plots {
        stream: &'a Stream,
        /// One title and set of series per plot.
        plots: Vec<(String, Vec<Series>)>,
    },
    /// A stream that cannot be drawn, with the reason.
    Note(&'a Stream, String),
}

/// Renders the sheet and reports where its parts are.
pub fn render_with_layout(ep: &Episode) -> Result<(Canvas, SheetLayout), DrawError> {
    let header = header_lines(ep);
    let sections: Vec<Section> = ep.streams.iter().map(plan).collect();
    let header_h: i64 = header.iter().map(|(_, s, _)| line_h(*s)).sum();
    let bar_block = LINE + BAR_H + SLIP_H + 2 + LINE;
    let body: i64 = sections.iter().map(section_h).sum();
    let height = MARGIN + header_h + SECTION_GAP + bar_block + SECTION_GAP + body + MARGIN;

    let mut img = Canvas::new(SHEET_W as usize, height.max(1) as usize, BG);
    let dur = ep.duration();
    let axis = TimeAxis {
        x0: MARGIN + GUTTER,
        x1: SHEET_W - MARGIN - 1,
        dur: if dur.is_finite() && dur > 0.0 {
            dur
        } else {
            1.0
        },
    };
    let mut layout = SheetLayout {
        phase_bar: Rect::new(0, 0, 0, 0),
        slip_strip: None,
        thumbs: Vec::new(),
        plots: Vec::new(),
        time_axis: (axis.x0, axis.x1, axis.dur),
    };
    // Thumbnails are copied in after plotters has drawn the rest.
    let mut thumbs: Vec<(&Stream, Vec<(usize, Rect)>)> = Vec::new();
    {
        let area = img.area();
        let mut y = MARGIN;
        for (line_text, scale, c) in &header {
            text(&area, MARGIN, y, line_text, size(*scale), *c)?;
            y += line_h(*scale);
        }
        y += SECTION_GAP;
        (layout.phase_bar, layout.slip_strip) = draw_phase_bar(&area, ep, &axis, y)?;
        y += bar_block + SECTION_GAP;
        for sec in &sections {
            let h = section_h(sec);
            match sec {
                Section::Frames(s) => thumbs.push((s, draw_frame_row(&area, ep, s, y)?)),
                Section::Plots { stream, plots } => {
                    let mut py = y;
                    for (title, series) in plots {
                        text(&area, MARGIN, py, title, TEXT, INK)?;
                        let mut lx = axis.x1 - legend_width(series);
                        for s in series {
                            lx = text(&area, lx, py, &s.label, TEXT, s.colour)? + CHAR_W;
                        }
                        let r = draw_plot(&area, &axis, py + LINE, series, &ep.phases)?;
                        layout.plots.push((stream.info.name.clone(), r));
                        py += plot_h();
                    }
                }
                Section::Note(s, why) => {
                    text(&area, MARGIN, y, &stream_title(s), TEXT, INK)?;
                    text(&area, MARGIN, y + LINE, why, TEXT, MUTED)?;
                }
            }
            y += h;
        }
    }
    for (s, slots) in thumbs {
        let Some((h, w)) = image_dims(s) else {
            continue;
        };
        let mut rects = Vec::new();
        for (i, r) in slots {
            if s.frame(i).is_some_and(|f| img.blit(f, w, h, r)) {
                rects.push(r);
            }
        }
        layout.thumbs.push((s.info.name.clone(), rects));
    }
    Ok((img, layout))
}

fn size(scale: usize) -> f64 {
    if scale > 1 {
        TITLE
    } else {
        TEXT
    }
}

fn line_h(scale: usize) -> i64 {
    size(scale).ceil() as i64 + 4
}

fn plot_h() -> i64 {
    LINE + PLOT_H + LINE
}

fn section_h(sec: &Section) -> i64 {
    match sec {
        Section::Frames(s) => {
            let th = match image_dims(s) {
                Some((h, w)) if !s.is_empty() => fit(w, h, THUMB_W, THUMB_H).1 as i64,
                _ => 0,
            };
            LINE + 2 + th + 2 + 2 * (LINE - 2) + SECTION_GAP
        }
        Section::Plots { plots, .. } => plots.len() as i64 * plot_h() + SECTION_GAP,
        Section::Note(..) => 2 * LINE + SECTION_GAP,
    }
}

fn legend_width(series: &[Series]) -> i64 {
    series
        .iter()
        .map(|s| text_width(&s.label, TEXT) + CHAR_W)
        .sum()
}

/// `name: kind, sensor, rate, count x shape`.
fn stream_title(s: &Stream) -> String {
    format!(
        "{}: {}, {}, {} Hz, {} x {:?}",
        s.info.name,
        s.info.kind.name(),
        s.info.sensor,
        s.info.rate_hz,
        s.len(),
        s.info.sample_shape
    )
}

/// Header text lines with their scale and colour.
fn header_lines(ep: &Episode) -> Vec<(String, usize, Rgb)> {
    let o = &ep.object;
    let width_chars = ((SHEET_W - 2 * MARGIN) / CHAR_W) as usize;
    let mut lines = vec![(format!("episode {}", ep.id), 2, INK)];
    let push = |s: String, c: Rgb, lines: &mut Vec<(String, usize, Rgb)>| {
        lines.extend(wrap(&s, width_chars).into_iter().map(|l| (l, 1, c)));
    };
    push(
        format!(
            "object: {} (class {})   shape: {}   material: {}   hardness: {}",
            o.name,
            o.class_id,
            o.shape,
            o.material,
            o.hardness.map_or("unknown", |h| h.name())
        ),
        INK,
        &mut lines,
    );
    let width = match ep.force.gripper_width_mm {
        Some(w) => format!("   gripper width: {w:.1} mm"),
        None => String::new(),
    };
    let force = match ep.force.force_threshold_n {
        Some(f) => format!("{f:.2} N"),
        None => "not recorded".into(),
    };
    push(
        format!(
            "force threshold: {force}{width}   duration: {:.2} s",
            ep.duration()
        ),
        INK,
        &mut lines,
    );
    let l = &ep.labels;
    let mut labels = format!(
        "labels: grasp_state={}  outcome={}",
        l.grasp_state.map_or("-", |g| g.name()),
        l.outcome.map_or("-", |o| o.name())
    );
    for (m, q) in &l.quality {
        labels.push_str(&format!("  quality.{m}={}", q.name()));
    }
    if let Some(track) = &l.slip {
        let n = track.slip.len();
        let k = track.slip.iter().filter(|&&v| v == 1).count();
        let pct = if n > 0 {
            100.0 * k as f64 / n as f64
        } else {
            0.0
        };
        labels.push_str(&format!("  slip: {k} of {n} steps ({pct:.0}%)"));
    }
    push(labels, INK, &mut lines);
    if !ep.hidden.is_empty() {
        // key=value cells in columns, a smaller block in grey.
        let cells: Vec<String> = ep
            .hidden
            .iter()
            .map(|(k, v)| format!("{k}={v:.2}"))
            .collect();
        let cell_w = cells.iter().map(|c| c.len()).max().unwrap_or(1).min(40) + 3;
        let per_line = (width_chars / cell_w).max(1);
        lines.push(("hidden (simulator ground truth):".into(), 1, MUTED));
        for row in cells.chunks(per_line) {
            let s: String = row
                .iter()
                .map(|c| format!("{:<cell_w$}", truncate(c, cell_w - 3)))
                .collect();
            lines.push((format!("  {}", s.trim_end()), 1, MUTED));
        }
    }
    lines
}

/// Splits `s` at spaces into lines of at most `max` characters (longer words are cut).
fn wrap(s: &str, max: usize) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    for word in s.split(' ') {
        if !cur.is_empty() && cur.chars().count() + 1 + word.chars().count() > max {
            out.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
    }
    out.push(cur);
    out.into_iter().map(|l| truncate(&l, max)).collect()
}

fn truncate(s: &str, max: usize) -> String {
    s.chars().take(max).collect()
}

/// The phase `t` falls in (`[start, end)`, or the end of the last phase).
fn phase_at(phases: &[PhaseMarker], t: f64) -> Option<Phase> {
    phases
        .iter()
        .find(|p| p.start <= t && t < p.end)
        .or_else(|| phases.last().filter(|p| t == p.end))
        .map(|p| p.phase)
}

/// Draws the phase bar, the slip strip under it and the time axis (a
/// plotters chart over the bar's width) at `y`.
fn draw_phase_bar(
    area: &Area<'_>,
    ep: &Episode,
    axis: &TimeAxis,
    y: i64,
) -> Result<(Rect, Option<Rect>), DrawError> {
    text(area, MARGIN, y, "timeline", TEXT, INK)?;
    let bar = Rect::new(axis.x0, y + LINE, axis.x1 - axis.x0 + 1, BAR_H);
    let strip_y = bar.y + BAR_H + 1;
    // The chart's plotting area spans bar and strip; its x axis runs below them.
    let chart_area = area.clone().shrink(
        (bar.x as i32, bar.y as i32),
        (bar.w as u32, (BAR_H + 1 + SLIP_H + 2 + LINE) as u32),
    );
    ChartBuilder::on(&chart_area)
        .x_label_area_size(LINE as u32)
        .build_cartesian_2d(0.0..axis.dur, 0.0..1.0)?
        .configure_mesh()
        .disable_mesh()
        .disable_y_axis()
        .x_labels(10)
        .x_label_formatter(&|t| format!("{}s", fmt_num(*t)))
        .axis_style(colour(MUTED))
        .label_style(font(TEXT - 1.0, MUTED))
        .draw()?;
    fill(area, bar, [245, 245, 245])?;
    for p in &ep.phases {
        let (x0, x1) = (axis.x(p.start), axis.x(p.end));
        let seg = Rect::new(x0, bar.y, (x1 - x0).max(1), BAR_H);
        fill(area, seg, phase_colour(p.phase))?;
        // Label only where it fits, cut to the segment's width otherwise.
        let room = ((seg.w - 4) / CHAR_W).max(0) as usize;
        text(
            area,
            x0 + 3,
            bar.y + 3,
            &truncate(p.phase.name(), room),
            TEXT,
            INK,
        )?;
        line(area, (x0, bar.y), (x0, bar.y + BAR_H - 1), BG)?;
    }
    if ep.phases.is_empty() {
        text(
            area,
            bar.x + 4,
            bar.y + 3,
            "(no phase markers)",
            TEXT,
            MUTED,
        )?;
    }
    text(area, MARGIN, bar.y + 3, "phase", TEXT, MUTED)?;
    let slip = match ep.labels.slip.as_ref() {
        Some(track) => {
            let strip = Rect::new(axis.x0, strip_y, bar.w, SLIP_H);
            for (i, (&t, &flag)) in track.t.iter().zip(&track.slip).enumerate() {
                let t1 = track.t.get(i + 1).copied().unwrap_or(axis.dur);
                let (x0, x1) = (axis.x(t), axis.x(t1));
                let c = if flag == 1 { SLIP } else { NO_SLIP };
                fill(area, Rect::new(x0, strip_y, (x1 - x0).max(1), SLIP_H), c)?;
            }
            text(area, MARGIN, strip_y - 3, "slip", TEXT, SLIP)?;
            Some(strip)
        }
        None => None,
    };
    Ok((bar, slip))
}

/// `(h, w)` of an image stream's frames, when its sample shape is `[H, W, 3]`.
fn image_dims(s: &Stream) -> Option<(usize, usize)> {
    match s.info.sample_shape.as_slice() {
        &[h, w, 3] if h > 0 && w > 0 => Some((h, w)),
        _ => None,
    }
}

/// Up to `k` indices spread evenly over `0..n`, always with the first and last.
fn pick_indices(n: usize, k: usize) -> Vec<usize> {
    if n <= k {
        return (0..n).collect();
    }
    let mut v: Vec<usize> = (0..k)
        .map(|i| ((i * (n - 1)) as f64 / (k - 1) as f64).round() as usize)
        .collect();
    v.dedup();
    v
}

/// Works out how to draw one stream.
fn plan(s: &Stream) -> Section<'_> {
    if s.info.kind.is_image() {
        return match image_dims(s) {
            Some(_) => Section::Frames(s),
            None => Section::Note(
                s,
                format!("(sample_shape {:?} is not [H, W, 3])", s.info.sample_shape),
            ),
        };
    }
    let n = s.sample_len();
    let shape = s.info.sample_shape.as_slice();
    let samples = || (0..s.len()).filter_map(move |i| Some((*s.t.get(i)?, s.sample(i)?)));
    let title = stream_title(s);
    let plots = match (s.info.kind, shape) {
        (StreamKind::Taxel, &[taxels, 3]) if taxels > 0 => {
            let (mut z, mut shear) = (Vec::new(), Vec::new());
            for (t, v) in samples() {
                let sum = |c: usize| v.iter().skip(c).step_by(3).map(|&x| x as f64).sum::<f64>();
                z.push((t, sum(2)));
                shear.push((t, sum(0).hypot(sum(1))));
            }
            vec![(
                title,
                vec![
                    series("normal sum z (N)", 0, z),
                    series("shear |sum xy| (N)", 1, shear),
                ],
            )]
        }
        (StreamKind::ForceArray, &[sensors]) if sensors > 0 => {
            let lines = (0..sensors)
                .map(|k| {
                    let pts = samples().filter_map(|(t, v)| Some((t, *v.get(k)? as f64)));
                    // Name every sensor only while the legend fits on the title line.
                    let label = if sensors <= 8 {
                        format!("s{k}")
                    } else {
                        String::new()
                    };
                    series(&label, k, pts.collect())
                })
                .collect();
            vec![(title, lines)]
        }
        (StreamKind::Gripper, &[2]) => {
            let col = |c: usize| -> Vec<(f64, f64)> {
                samples()
                    .filter_map(|(t, v)| Some((t, *v.get(c)? as f64)))
                    .collect()
            };
            vec![
                (title, vec![series("force (N)", 3, col(0))]),
                (
                    format!("{}: width", s.info.name),
                    vec![series("width (mm)", 0, col(1))],
                ),
            ]
        }
        _ => {
            return Section::Note(
                s,
                format!(
                    "(sample_shape {:?} does not fit a {} stream; {n} values per sample)",
                    s.info.sample_shape,
                    s.info.kind.name()
                ),
            )
        }
    };
    Section::Plots { stream: s, plots }
}

fn series(label: &str, colour: usize, pts: Vec<(f64, f64)>) -> Series {
    Series {
        label: label.to_string(),
        colour: PALETTE[colour % PALETTE.len()],
        pts,
    }
}

/// Draws the title, frame outlines and captions of an image stream's
/// thumbnail row at `y`; returns (frame index, rectangle) of each thumbnail
/// to copy in.
fn draw_frame_row(
    area: &Area<'_>,
    ep: &Episode,
    s: &Stream,
    y: i64,
) -> Result<Vec<(usize, Rect)>, DrawError> {
    text(area, MARGIN, y, &stream_title(s), TEXT, INK)?;
    let Some((h, w)) = image_dims(s) else {
        return Ok(Vec::new());
    };
    if s.is_empty() {
        text(area, MARGIN, y + LINE + 2, "(no frames)", TEXT, MUTED)?;
        return Ok(Vec::new());
    }
    let (tw, th) = fit(w, h, THUMB_W, THUMB_H);
    let ty = y + LINE + 2;
    let mut slots = Vec::new();
    for (col, i) in pick_indices(s.len(), MAX_THUMBS).into_iter().enumerate() {
        let x = MARGIN + col as i64 * (THUMB_W as i64 + THUMB_GAP);
        let r = Rect::new(x, ty, tw as i64, th as i64);
        if s.frame(i).is_some_and(|f| f.len() == w * h * 3) {
            slots.push((i, r));
        } else {
            text(area, x, ty, "(missing)", TEXT, MUTED)?;
        }
        outline(area, Rect::new(r.x - 1, r.y - 1, r.w + 2, r.h + 2), FRAME)?;
        let t = s.t.get(i).copied().unwrap_or(f64::NAN);
        let below = ty + th as i64 + 3;
        text(area, x, below, &format!("t={t:.2}s #{i}"), TEXT, INK)?;
        let phase = phase_at(&ep.phases, t).map_or("-", |p| p.name());
        text(area, x, below + LINE - 2, phase, TEXT, MUTED)?;
    }
    Ok(slots)
}

/// Draws one plot at `y` as a plotters chart whose plotting area spans the
/// shared time axis (the value labels in the gutter left of it): phase
/// boundaries, the series' range, the lines. Returns the plotting area.
fn draw_plot(
    area: &Area<'_>,
    axis: &TimeAxis,
    y: i64,
    series: &[Series],
    phases: &[PhaseMarker],
) -> Result<Rect, DrawError> {
    let values = series.iter().flat_map(|s| s.pts.iter().map(|p| p.1));
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let empty = lo > hi;
    // A constant signal gets a unit range so it draws as a flat line mid-plot.
    let (lo, hi) = if empty {
        (0.0, 1.0)
    } else if hi - lo < 1e-12 {
        (lo - 1.0, hi + 1.0)
    } else {
        (lo, hi)
    };
    let plot_area = area.clone().shrink(
        (MARGIN as i32, y as i32),
        ((axis.x1 - MARGIN + 1) as u32, (PLOT_H + LINE) as u32),
    );
    let mut chart = ChartBuilder::on(&plot_area)
        .x_label_area_size(LINE as u32)
        .y_label_area_size(GUTTER as u32)
        .build_cartesian_2d(0.0..axis.dur, lo..hi)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(6)
        .y_labels(3)
        .x_label_formatter(&|t| format!("{}s", fmt_num(*t)))
        .y_label_formatter(&|v| fmt_num(*v))
        .axis_style(colour(FRAME))
        .label_style(font(TEXT - 1.0, MUTED))
        .draw()?;
    let (xs, ys) = chart.plotting_area().get_pixel_range();
    let r = Rect::from_ranges(xs, ys);
    for p in phases {
        for t in [p.start, p.end] {
            let x = axis.x(t);
            line(area, (x, r.y), (x, r.y + r.h - 1), FAINT)?;
        }
    }
    if empty {
        text(area, r.x + 4, r.y + 4, "(no samples)", TEXT, MUTED)?;
        return Ok(r);
    }
    for s in series {
        // Non-finite samples break the line rather than end the plot.
        let mut run: Vec<(f64, f64)> = Vec::new();
        let c = colour(s.colour);
        for &(t, v) in s.pts.iter().chain(std::iter::once(&(f64::NAN, f64::NAN))) {
            if t.is_finite() && v.is_finite() {
                run.push((t, v));
            } else if !run.is_empty() {
                chart.draw_series(LineSeries::new(std::mem::take(&mut run), c))?;
            }
        }
    }
    Ok(r)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use vitac_data::*;

    fn image_stream(
        name: &str,
        kind: StreamKind,
        h: usize,
        w: usize,
        n: usize,
        c: Rgb,
        rate: f64,
    ) -> Stream {
        Stream {
            info: StreamInfo {
                name: name.into(),
                kind,
                sensor: format!("{name}-sensor"),
                rate_hz: rate,
                sample_shape: vec![h, w, 3],
                units: None,
                calibration: None,
            },
            t: (0..n).map(|i| i as f64 / rate).collect(),
            data: StreamData::Frames(c.iter().copied().cycle().take(n * h * w * 3).collect()),
        }
    }

    /// A one-second trial: solid red 48x64 camera frames at 10 Hz, solid blue
    /// 240x320 tactile frames at 5 Hz, a 4-taxel array at 50 Hz, a gripper
    /// stream at 20 Hz, five phases of 0.2 s, and slip during the lift.
    pub(crate) fn synthetic_episode(id: &str) -> Episode {
        let taxel_t: Vec<f64> = (0..50).map(|i| i as f64 * 0.02).collect();
        let taxel: Vec<f32> = taxel_t
            .iter()
            .flat_map(|&t| (0..4).flat_map(move |_| [0.1 * t as f32, 0.0, 2.0 * t as f32]))
            .collect();
        let grip_t: Vec<f64> = (0..20).map(|i| i as f64 * 0.05).collect();
        let grip: Vec<f32> = grip_t
            .iter()
            .flat_map(|&t| [5.0 * t as f32, 60.0 - 20.0 * t as f32])
            .collect();
        let phases = [
            Phase::BeforeGrasp,
            Phase::Pinch,
            Phase::Slide,
            Phase::Lift,
            Phase::Hold,
        ];
        Episode {
            id: id.into(),
            object: ObjectInfo {
                name: "apple".into(),
                class_id: 1,
                material: "fruit flesh".into(),
                hardness: Some(Hardness::Medium),
                shape: "sphere".into(),
            },
            force: ForceParams {
                force_threshold_n: Some(7.5),
                gripper_width_mm: Some(60.0),
            },
            labels: Labels {
                grasp_state: Some(GraspState::Slip),
                outcome: Some(Outcome::Failure),
                slip: Some(SlipTrack {
                    t: (0..10).map(|i| i as f64 * 0.1).collect(),
                    slip: vec![0, 0, 0, 0, 0, 0, 1, 1, 0, 0],
                }),
                quality: [
                    ("vision".to_string(), Quality::Good),
                    ("tactile".to_string(), Quality::Poor),
                ]
                .into_iter()
                .collect(),
            },
            phases: phases
                .iter()
                .enumerate()
                .map(|(i, &phase)| PhaseMarker {
                    phase,
                    start: i as f64 * 0.2,
                    end: (i + 1) as f64 * 0.2,
                })
                .collect(),
            streams: vec![
                image_stream("camera", StreamKind::Rgb, 48, 64, 10, [255, 0, 0], 10.0),
                image_stream(
                    "gelsight",
                    StreamKind::TactileImage,
                    240,
                    320,
                    5,
                    [0, 0, 255],
                    5.0,
                ),
                Stream {
                    info: StreamInfo {
                        name: "taxel".into(),
                        kind: StreamKind::Taxel,
                        sensor: "xela-2x2".into(),
                        rate_hz: 50.0,
                        sample_shape: vec![4, 3],
                        units: None,
                        calibration: None,
                    },
                    t: taxel_t,
                    data: StreamData::Array(taxel),
                },
                Stream {
                    info: StreamInfo {
                        name: "gripper".into(),
                        kind: StreamKind::Gripper,
                        sensor: "parallel-jaw".into(),
                        rate_hz: 20.0,
                        sample_shape: vec![2],
                        units: None,
                        calibration: None,
                    },
                    t: grip_t,
                    data: StreamData::Array(grip),
                },
            ],
            hidden: [
                ("friction".to_string(), 0.4242),
                ("mass_kg".to_string(), 0.15),
            ]
            .into_iter()
            .collect(),
        }
    }

    #[test]
    fn sheet_grows_with_streams() {
        let ep = synthetic_episode("ep0");
        let full = render_contact_sheet(&ep).unwrap();
        let mut fewer = ep.clone();
        fewer.streams.truncate(2);
        let mut none = ep.clone();
        none.streams.clear();
        let (a, b, c) = (
            full.h,
            render_contact_sheet(&fewer).unwrap().h,
            render_contact_sheet(&none).unwrap().h,
        );
        assert!(a > b && b > c, "heights {a} {b} {c}");
        assert_eq!(full.w, SHEET_W as usize);
        assert_eq!(full.px.len(), full.w * full.h * 3);
    }

    #[test]
    fn phase_bar_has_phase_colours_and_slip_strip_is_red_in_lift() {
        let ep = synthetic_episode("ep0");
        let (img, lay) = render_with_layout(&ep).unwrap();
        let (x0, x1, dur) = lay.time_axis;
        assert_eq!(dur, 1.0);
        let x_at = |t: f64| x0 + ((x1 - x0) as f64 * t).round() as i64;
        // Bottom row of the bar stays clear of the label text.
        let yb = lay.phase_bar.y + lay.phase_bar.h - 2;
        assert_eq!(img.get(x_at(0.5), yb), Some(phase_colour(Phase::Slide)));
        assert_eq!(img.get(x_at(0.9), yb), Some(phase_colour(Phase::Hold)));
        let strip = lay.slip_strip.expect("the episode has a slip track");
        let ys = strip.y + strip.h / 2;
        assert_eq!(img.get(x_at(0.65), ys), Some(SLIP));
        assert_eq!(img.get(x_at(0.25), ys), Some(NO_SLIP));
    }

    #[test]
    fn thumbnails_show_frame_colours_and_include_first_and_last() {
        let ep = synthetic_episode("ep0");
        let (img, lay) = render_with_layout(&ep).unwrap();
        assert_eq!(lay.thumbs.len(), 2);
        let (name, cam) = &lay.thumbs[0];
        assert_eq!(name, "camera");
        // 10 frames -> 8 thumbnails; 64x48 fits 160x120 exactly.
        assert_eq!(cam.len(), 8);
        assert_eq!((cam[0].w, cam[0].h), (160, 120));
        let (_, gel) = &lay.thumbs[1];
        assert_eq!(gel.len(), 5);
        assert_eq!((gel[0].w, gel[0].h), (160, 120));
        for (rects, colour) in [(cam, [255, 0, 0]), (gel, [0, 0, 255])] {
            for r in rects {
                for (dx, dy) in [(0, 0), (r.w / 2, r.h / 2), (r.w - 1, r.h - 1)] {
                    assert_eq!(img.get(r.x + dx, r.y + dy), Some(colour));
                }
            }
        }
        assert_eq!(pick_indices(10, 8), vec![0, 1, 3, 4, 5, 6, 8, 9]);
        assert_eq!(pick_indices(3, 8), vec![0, 1, 2]);
    }

    #[test]
    fn plots_draw_series_inside_their_area() {
        let ep = synthetic_episode("ep0");
        let (img, lay) = render_with_layout(&ep).unwrap();
        let names: Vec<&str> = lay.plots.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["taxel", "gripper", "gripper"]);
        for (name, r) in &lay.plots {
            let coloured = (r.y + 1..r.y + r.h - 1)
                .flat_map(|y| (r.x + 1..r.x + r.w - 1).map(move |x| (x, y)))
                // Lines are anti-aliased: count clearly coloured (not grey) pixels.
                .filter(|&(x, y)| {
                    img.get(x, y).is_some_and(|c| {
                        c.iter().max().unwrap_or(&0) - c.iter().min().unwrap_or(&0) > 40
                    })
                })
                .count();
            assert!(coloured > 100, "{name}: {coloured} line pixels");
        }
    }

    #[test]
    fn empty_and_broken_episodes_still_render() {
        let mut ep = synthetic_episode("bare");
        ep.streams.clear();
        ep.phases.clear();
        ep.labels = Labels::default();
        ep.hidden.clear();
        let img = render_contact_sheet(&ep).unwrap();
        assert!(img.h > 40);
        // Data that does not match its shape is reported on the sheet, not a panic.
        let mut bad = synthetic_episode("bad");
        bad.streams[0].data = StreamData::Frames(vec![1, 2, 3]);
        bad.streams[2].info.sample_shape = vec![4];
        bad.streams[3].t.push(f64::NAN);
        let (_, lay) = render_with_layout(&bad).unwrap();
        assert!(lay.thumbs[0].1.is_empty());
        assert_eq!(lay.plots.len(), 2);
    }

    #[test]
    fn written_file_decodes_as_png_of_the_rendered_size() {
        let dir = tempfile::tempdir().expect("tempdir");
        let ep = synthetic_episode("ep0");
        let path = dir.path().join("sheet.png");
        contact_sheet(&ep, &path).expect("write sheet");
        let img = render_contact_sheet(&ep).unwrap();
        let bytes = std::fs::read(&path).expect("read back");
        let px =
            vitac_data::format::png_io::decode_rgb(&bytes, &path, img.w, img.h).expect("decodes");
        assert_eq!(px, img.px);
        let err = contact_sheet(&ep, &dir.path().join("no/such/dir/sheet.png")).unwrap_err();
        assert!(err.to_string().contains("no/such/dir/sheet.png"), "{err}");
    }
}
