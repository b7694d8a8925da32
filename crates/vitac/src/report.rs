//! What a run folder shows a person: `report.md`, the learning curves and
//! the confusion matrix as PNG.

use std::fmt::Write as _;

use crate::eval::metrics::Metrics;
use crate::raster::{text_width, Rect, Rgb, RgbImage};
use crate::train::{EpochRecord, HeadMetrics, RunDir};

const INK: Rgb = [30, 30, 30];
const GRID: Rgb = [225, 225, 225];

/// A plotted series: name, colour, value of an epoch.
type Series = (&'static str, Rgb, fn(&EpochRecord) -> f64);

/// Loss and accuracy per epoch, train and validation, as two panels.
pub fn learning_curves(history: &[EpochRecord]) -> RgbImage {
    let (w, h) = (760usize, 300usize);
    let mut img = RgbImage::new(w, h, [255, 255, 255]);
    let panels: [(&str, [Series; 2]); 2] = [
        (
            "loss",
            [
                ("train", [40, 90, 200], |r| r.train_loss),
                ("val", [220, 80, 40], |r| r.val_loss),
            ],
        ),
        (
            "accuracy",
            [
                ("train", [40, 90, 200], |r| r.train_accuracy),
                ("val", [220, 80, 40], |r| r.val_accuracy),
            ],
        ),
    ];
    for (p, (title, series)) in panels.iter().enumerate() {
        let area = Rect::new(50 + p as i64 * 370, 30, 300, 220);
        img.text(area.x, 8, title, 2, INK);
        let values: Vec<f64> = history
            .iter()
            .flat_map(|r| series.iter().map(move |s| (s.2)(r)))
            .filter(|v| v.is_finite())
            .collect();
        let (lo, hi) = if *title == "accuracy" {
            (0.0, 1.0)
        } else {
            (0.0, values.iter().cloned().fold(1e-6, f64::max))
        };
        for k in 0..=4 {
            let y = area.y + area.h - (k as i64 * area.h) / 4;
            img.line(area.x, y, area.x + area.w, y, GRID);
            let label = format!("{:.2}", lo + (hi - lo) * k as f64 / 4.0);
            img.text(area.x - text_width(&label, 1) - 4, y - 4, &label, 1, INK);
        }
        img.outline(area, INK);
        let n = history.len().max(2) - 1;
        let px = |i: usize| area.x + (i as i64 * area.w) / n as i64;
        let py = |v: f64| {
            area.y + area.h
                - (((v - lo) / (hi - lo).max(1e-12)).clamp(0.0, 1.0) * area.h as f64) as i64
        };
        for (k, (name, colour, f)) in series.iter().enumerate() {
            for i in 1..history.len() {
                img.line(
                    px(i - 1),
                    py(f(&history[i - 1])),
                    px(i),
                    py(f(&history[i])),
                    *colour,
                );
            }
            if history.len() == 1 {
                img.fill_rect(Rect::new(px(0) - 2, py(f(&history[0])) - 2, 5, 5), *colour);
            }
            img.text(
                area.x + 8 + k as i64 * 70,
                area.y + area.h + 28,
                name,
                1,
                *colour,
            );
        }
        img.text(
            area.x + area.w / 2 - 20,
            area.y + area.h + 12,
            "epoch",
            1,
            INK,
        );
        img.text(area.x, area.y + area.h + 12, "1", 1, INK);
        let last = format!("{}", history.len());
        img.text(
            area.x + area.w - text_width(&last, 1),
            area.y + area.h + 12,
            &last,
            1,
            INK,
        );
    }
    img
}

/// Confusion matrix heatmap, rows true, columns predicted, counts written in.
pub fn confusion_image(m: &Metrics) -> RgbImage {
    let k = m.confusion.len().max(1);
    let cell = (360 / k).clamp(24, 90) as i64;
    let names: Vec<String> = m.per_class.iter().map(|c| c.name.clone()).collect();
    let margin = names.iter().map(|n| text_width(n, 1)).max().unwrap_or(0) + 16;
    let (w, h) = (
        (margin + cell * k as i64 + 20) as usize,
        (margin + cell * k as i64 + 40) as usize,
    );
    let mut img = RgbImage::new(w, h, [255, 255, 255]);
    img.text(8, 8, "true \\ predicted", 1, INK);
    for (i, row) in m.confusion.iter().enumerate() {
        let total: usize = row.iter().sum::<usize>().max(1);
        for (j, &count) in row.iter().enumerate() {
            let share = count as f64 / total as f64;
            let shade = (255.0 - 200.0 * share) as u8;
            let r = Rect::new(
                margin + j as i64 * cell,
                margin + i as i64 * cell,
                cell,
                cell,
            );
            img.fill_rect(r, [shade, shade, 255]);
            img.outline(r, GRID);
            let label = count.to_string();
            let c = if share > 0.6 { [255, 255, 255] } else { INK };
            img.text(
                r.x + (cell - text_width(&label, 1)) / 2,
                r.y + cell / 2 - 4,
                &label,
                1,
                c,
            );
        }
        img.text(
            4,
            margin + i as i64 * cell + cell / 2 - 4,
            &names[i],
            1,
            INK,
        );
        img.text(
            margin + i as i64 * cell + 2,
            margin - 14,
            &names[i]
                .chars()
                .take((cell / 8) as usize)
                .collect::<String>(),
            1,
            INK,
        );
    }
    img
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
    if !history.is_empty() {
        learning_curves(history).save_png(&dir.learning_curves())?;
    }
    for h in test.unwrap_or_default() {
        confusion_image(&h.metrics)
            .save_png(&dir.confusion(&h.head, test.map_or(0, |t| t.len())))?;
    }
    Ok(())
}
