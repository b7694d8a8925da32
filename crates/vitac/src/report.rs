//! What a run folder shows a person: `report.md`, the learning curves and
//! the confusion matrix as PNG (drawn with plotters, see [`crate::figure`]).

use std::fmt::Write as _;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::eval::metrics::Metrics;
use crate::figure::{colour, font, text_width, Canvas, DrawError, Rgb, TAB10};
use crate::train::{EpochRecord, HeadMetrics, RunDir};

const INK: Rgb = [30, 30, 30];
const TRAIN: Rgb = [40, 90, 200];
const VAL: Rgb = [220, 80, 40];

/// A plotted line: label, colour, stroke width, (epoch, value) points.
type Line = (String, Rgb, u32, Vec<(f64, f64)>);

fn line_of(
    history: &[EpochRecord],
    label: &str,
    c: Rgb,
    width: u32,
    f: impl Fn(&EpochRecord) -> f64,
) -> Line {
    let points = history.iter().map(|r| (r.epoch as f64, f(r))).collect();
    (label.to_string(), c, width, points)
}

/// The accuracy lines: train and val, or for several heads each head's
/// val (thick) and train (thin) in the head's colour.
fn accuracy_lines(history: &[EpochRecord]) -> Vec<Line> {
    let heads = history.first().map_or(0, |r| r.heads.len());
    if heads <= 1 {
        return vec![
            line_of(history, "train", TRAIN, 2, |r| r.train_accuracy),
            line_of(history, "val", VAL, 2, |r| r.val_accuracy),
        ];
    }
    let mut lines = Vec::new();
    for h in 0..heads {
        let name = &history[0].heads[h].head;
        let c = TAB10[h % TAB10.len()];
        let at = |r: &EpochRecord| r.heads.get(h).cloned();
        lines.push(line_of(history, &format!("{name} val"), c, 2, |r| {
            at(r).map_or(f64::NAN, |e| e.val_accuracy)
        }));
        lines.push(line_of(history, &format!("{name} train"), c, 1, |r| {
            at(r).map_or(f64::NAN, |e| e.train_accuracy)
        }));
    }
    lines
}

/// Loss and accuracy per epoch, train and validation (per head for a
/// multi-head run), as two panels.
pub fn learning_curves(history: &[EpochRecord]) -> Result<Canvas, DrawError> {
    let mut img = Canvas::new(760, 300, [255, 255, 255]);
    let panels = [
        (
            "loss",
            vec![
                line_of(history, "train", TRAIN, 2, |r| r.train_loss),
                line_of(history, "val", VAL, 2, |r| r.val_loss),
            ],
        ),
        ("accuracy", accuracy_lines(history)),
    ];
    {
        let root = img.area();
        let halves = root.split_evenly((1, 2));
        for (half, (title, lines)) in halves.iter().zip(&panels) {
            let top = if *title == "accuracy" {
                1.0
            } else {
                lines
                    .iter()
                    .flat_map(|l| l.3.iter().map(|p| p.1))
                    .filter(|v| v.is_finite())
                    .fold(1e-6, f64::max)
                    * 1.05
            };
            let last = history.len().max(2) as f64;
            let mut chart = ChartBuilder::on(half)
                .caption(*title, font(18.0, INK))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(45)
                .build_cartesian_2d(1.0..last, 0.0..top)?;
            chart
                .configure_mesh()
                .x_desc("epoch")
                .x_labels(history.len().clamp(2, 10))
                .y_labels(5)
                // Epochs are whole: label only integer ticks.
                .x_label_formatter(&|v| {
                    if (v - v.round()).abs() < 1e-6 {
                        format!("{v:.0}")
                    } else {
                        String::new()
                    }
                })
                .y_label_formatter(&|v| format!("{v:.2}"))
                .label_style(font(11.0, INK))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()?;
            for (name, c, width, points) in lines {
                let (c, width) = (*c, *width);
                let points: Vec<(f64, f64)> =
                    points.iter().copied().filter(|p| p.1.is_finite()).collect();
                chart
                    .draw_series(LineSeries::new(
                        points.clone(),
                        colour(c).stroke_width(width),
                    ))?
                    .label(name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], colour(c).stroke_width(width))
                    });
                chart.draw_series(
                    points
                        .into_iter()
                        .map(|p| Circle::new(p, 2, colour(c).filled())),
                )?;
            }
            chart
                .configure_series_labels()
                .position(if *title == "accuracy" {
                    SeriesLabelPosition::LowerRight
                } else {
                    SeriesLabelPosition::UpperRight
                })
                .label_font(font(11.0, INK))
                .background_style(WHITE.mix(0.8))
                .border_style(RGBColor(200, 200, 200))
                .draw()?;
        }
    }
    Ok(img)
}

/// Accuracy per object as horizontal bars, each labelled with its
/// accuracy and sample count, the mean over objects as a dashed line.
pub fn per_object_chart(
    rows: &[crate::train::predict::ObjectAccuracy],
    title: &str,
) -> Result<Canvas, DrawError> {
    let n = rows.len().max(1);
    let label_w = rows
        .iter()
        .map(|r| text_width(&r.object, 12.0))
        .max()
        .unwrap_or(40)
        .max(40) as u32;
    let mean = rows.iter().map(|r| r.accuracy()).sum::<f64>() / n as f64;
    let mut img = Canvas::new(640, 80 + 24 * n, [255, 255, 255]);
    {
        let root = img.area();
        let caption = format!("{title} (dashed: mean {:.1} %)", 100.0 * mean);
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, font(15.0, INK))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(label_w + 12)
            .build_cartesian_2d(0.0..1.0, (0..n as i32 - 1).into_segmented())?;
        // Row k from the top is segment n - 1 - k.
        let name_of = |v: &SegmentValue<i32>| match v {
            SegmentValue::CenterOf(k) if (0..n as i32).contains(k) => rows
                .get(n - 1 - *k as usize)
                .map(|r| r.object.clone())
                .unwrap_or_default(),
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .x_desc("test accuracy")
            .x_labels(6)
            .x_label_formatter(&|v| format!("{:.0} %", 100.0 * v))
            .y_labels(n)
            .y_label_formatter(&name_of)
            .label_style(font(12.0, INK))
            .disable_y_mesh()
            .max_light_lines(1)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        let segment = |k: usize| (n - 1 - k) as i32;
        chart.draw_series(rows.iter().enumerate().map(|(k, r)| {
            let mut bar = Rectangle::new(
                [
                    (0.0, SegmentValue::Exact(segment(k))),
                    (r.accuracy(), SegmentValue::Exact(segment(k) + 1)),
                ],
                colour(TRAIN).filled(),
            );
            bar.set_margin(3, 3, 0, 0);
            bar
        }))?;
        chart.draw_series(rows.iter().enumerate().map(|(k, r)| {
            let label = format!("{:.0} % of {}", 100.0 * r.accuracy(), r.samples);
            // Beside the bar, or inside its end in white where it would not fit.
            let (x, style) = if r.accuracy() > 0.85 {
                (
                    r.accuracy() - 0.01,
                    font(11.0, [255, 255, 255]).pos(Pos::new(HPos::Right, VPos::Center)),
                )
            } else {
                (
                    r.accuracy() + 0.01,
                    font(11.0, INK).pos(Pos::new(HPos::Left, VPos::Center)),
                )
            };
            Text::new(label, (x, SegmentValue::CenterOf(segment(k))), style)
        }))?;
        chart.draw_series(DashedLineSeries::new(
            vec![
                (mean, SegmentValue::Exact(0)),
                (mean, SegmentValue::Exact(n as i32)),
            ],
            5,
            4,
            colour(VAL).stroke_width(2),
        ))?;
    }
    Ok(img)
}

/// Confusion matrix heatmap, rows true, columns predicted, counts written in;
/// shade by the share of the true class.
pub fn confusion_image(m: &Metrics) -> Result<Canvas, DrawError> {
    let k = m.confusion.len().max(1);
    let names: Vec<String> = m.per_class.iter().map(|c| c.name.clone()).collect();
    let label_w = names.iter().map(|n| text_width(n, 12.0)).max().unwrap_or(0) + 16;
    let cell = (360 / k).clamp(24, 90) as i64;
    let side = (label_w + cell * k as i64 + 20) as usize;
    let mut img = Canvas::new(side, side + 30 - label_w as usize + 30, [255, 255, 255]);
    {
        let root = img.area();
        let mut chart = ChartBuilder::on(&root)
            .caption("true (rows) \\ predicted (columns)", font(14.0, INK))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(label_w as i32)
            .build_cartesian_2d(0.0..k as f64, k as f64..0.0)?;
        let name_at = |v: &f64| {
            let i = v.floor() as usize;
            if (v - i as f64 - 0.5).abs() < 1e-6 {
                names.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(2 * k + 1)
            .y_labels(2 * k + 1)
            .x_label_formatter(&name_at)
            .y_label_formatter(&name_at)
            .label_style(font(12.0, INK))
            .draw()?;
        for (i, row) in m.confusion.iter().enumerate() {
            let total = row.iter().sum::<usize>().max(1) as f64;
            for (j, &count) in row.iter().enumerate() {
                let share = count as f64 / total;
                let shade = (255.0 - 200.0 * share) as u8;
                let (x, y) = (j as f64, i as f64);
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x, y), (x + 1.0, y + 1.0)],
                    RGBColor(shade, shade, 255).filled(),
                )))?;
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x, y), (x + 1.0, y + 1.0)],
                    RGBColor(225, 225, 225),
                )))?;
                let ink = if share > 0.6 { [255, 255, 255] } else { INK };
                let style = font(13.0, ink).pos(Pos::new(HPos::Center, VPos::Center));
                chart.draw_series(std::iter::once(Text::new(
                    count.to_string(),
                    (x + 0.5, y + 0.5),
                    style,
                )))?;
            }
        }
    }
    Ok(img)
}

/// The metrics table in Markdown.
pub fn metrics_markdown(m: &Metrics) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "| metric | value |\n|---|---|");
    let _ = writeln!(s, "| accuracy | {:.1} % |", 100.0 * m.accuracy);
    let _ = writeln!(
        s,
        "| macro precision | {:.1} % |",
        100.0 * m.macro_precision
    );
    let _ = writeln!(s, "| macro recall | {:.1} % |", 100.0 * m.macro_recall);
    let _ = writeln!(s, "| macro F1 | {:.1} % |", 100.0 * m.macro_f1);
    if let (Some(r), Some(c)) = (&m.ranking, m.per_class.get(1)) {
        let _ = writeln!(s, "| {} ROC AUC | {:.3} |", c.name, r.roc_auc);
        let _ = writeln!(
            s,
            "| {} average precision | {:.3} (chance {:.3}) |",
            c.name,
            r.average_precision,
            r.positives as f64 / m.samples.max(1) as f64
        );
    }
    let _ = writeln!(s, "| samples | {} |\n", m.samples);
    if !m.absent_classes.is_empty() {
        let _ = writeln!(
            s,
            "The data holds fewer classes than the head: no sample of {}. Macro averages run over the {} classes present.\n",
            m.absent_classes.join(", "),
            m.per_class.len() - m.absent_classes.len()
        );
    }
    let _ = writeln!(
        s,
        "| class | precision | recall | F1 | support |\n|---|---|---|---|---|"
    );
    for c in &m.per_class {
        let _ = writeln!(
            s,
            "| {} | {:.1} % | {:.1} % | {:.1} % | {} |",
            c.name,
            100.0 * c.precision,
            100.0 * c.recall,
            100.0 * c.f1,
            c.support
        );
    }
    let _ = writeln!(s, "\nconfusion (rows true, columns predicted):\n\n```");
    for row in &m.confusion {
        let _ = writeln!(
            s,
            "{}",
            row.iter().map(|c| format!("{c:>5}")).collect::<String>()
        );
    }
    let _ = writeln!(s, "```");
    s
}

/// Markdown of every head's metrics, a section a head when there are several.
pub fn heads_markdown(heads: &[HeadMetrics]) -> String {
    if let [one] = heads {
        return metrics_markdown(&one.metrics);
    }
    heads
        .iter()
        .map(|h| format!("### head {}\n\n{}", h.head, metrics_markdown(&h.metrics)))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Writes the PNGs of a run: learning curves, one confusion matrix a head.
pub fn write_figures(
    dir: &RunDir,
    history: &[EpochRecord],
    test: Option<&[HeadMetrics]>,
) -> std::io::Result<()> {
    let drawn = |e: DrawError| std::io::Error::other(e.to_string());
    if !history.is_empty() {
        learning_curves(history)
            .map_err(drawn)?
            .save_png(&dir.learning_curves())?;
    }
    for h in test.unwrap_or_default() {
        confusion_image(&h.metrics)
            .map_err(drawn)?
            .save_png(&dir.confusion(&h.head, test.map_or(0, |t| t.len())))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::predict::ObjectAccuracy;

    /// Bars are as long as the accuracies: the 100 % bar is twice the 50 % one.
    #[test]
    fn per_object_bars_scale_with_accuracy() {
        let rows = [("mug", 10, 10), ("sponge", 5, 10)].map(|(o, c, n)| ObjectAccuracy {
            object: o.into(),
            correct: c,
            samples: n,
        });
        let img = per_object_chart(&rows, "outcome").unwrap();
        if let Ok(dir) = std::env::var("VITAC_KEEP_FIGURES") {
            img.save_png(&std::path::Path::new(&dir).join("per_object.png"))
                .unwrap();
        }
        // Longest run of bar-coloured pixels in each pixel row, per bar.
        let (w, h) = (img.w as i64, img.h as i64);
        let mut runs: Vec<(i64, i64)> = Vec::new();
        for y in 0..h {
            let len = (0..w).filter(|&x| img.get(x, y) == Some(TRAIN)).count() as i64;
            if len > 0 {
                runs.push((y, len));
            }
        }
        let top = runs.first().map(|r| r.1).unwrap_or(0);
        let bottom = runs.last().map(|r| r.1).unwrap_or(0);
        assert!(top > 100, "no bar drawn ({top} px)");
        let ratio = top as f64 / bottom as f64;
        assert!((ratio - 2.0).abs() < 0.05, "{top} vs {bottom} px");
    }
}
