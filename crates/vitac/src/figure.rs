//! The pictures a person looks at (learning curves, confusion matrices,
//! contact sheets) are drawn with `plotters` into an RGB buffer, their text
//! in DejaVu Sans (shipped in `assets/`, under the Bitstream Vera licence
//! beside it) through plotters' pure-Rust `ab_glyph` renderer, so the
//! default build needs no system font library; PNGs are written with the
//! encoder the dataset format uses.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// The registered family name of the shipped font.
pub const FONT: &str = "sans-serif";

pub type Rgb = [u8; 3];

/// Line colours for series and heads (matplotlib's tab10), cycled.
pub const TAB10: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// A pixel rectangle: top-left corner and size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x: i64,
    pub y: i64,
    pub w: i64,
    pub h: i64,
}

impl Rect {
    pub fn new(x: i64, y: i64, w: i64, h: i64) -> Self {
        Rect { x, y, w, h }
    }
    pub fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x && y >= self.y && x < self.x + self.w && y < self.y + self.h
    }
    /// The rectangle covered by plotters pixel ranges.
    pub fn from_ranges(xs: std::ops::Range<i32>, ys: std::ops::Range<i32>) -> Self {
        Rect::new(
            xs.start as i64,
            ys.start as i64,
            (xs.end - xs.start) as i64,
            (ys.end - ys.start) as i64,
        )
    }
}

/// Drawing failed (plotters' backend error, as text).
#[derive(Debug, thiserror::Error)]
#[error("drawing: {0}")]
pub struct DrawError(pub String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for DrawError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        DrawError(e.to_string())
    }
}

/// The drawing area over a canvas.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// An RGB picture, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize, bg: Rgb) -> Self {
        Canvas {
            w,
            h,
            px: bg.iter().copied().cycle().take(w * h * 3).collect(),
        }
    }
    pub fn get(&self, x: i64, y: i64) -> Option<Rgb> {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            return None;
        }
        let i = (y as usize * self.w + x as usize) * 3;
        Some([self.px[i], self.px[i + 1], self.px[i + 2]])
    }
    /// A plotters drawing area over the whole canvas.
    pub fn area(&mut self) -> Area<'_> {
        ensure_font();
        BitMapBackend::with_buffer(&mut self.px, (self.w as u32, self.h as u32)).into_drawing_area()
    }
    /// Draws `[sh, sw, 3]` pixels resized into `dst` (area-averaged down,
    /// bilinear up), clipped to the canvas. False if `src` is not that size.
    pub fn blit(&mut self, src: &[u8], sw: usize, sh: usize, dst: Rect) -> bool {
        if src.len() != sw * sh * 3 || dst.w <= 0 || dst.h <= 0 || sw == 0 || sh == 0 {
            return false;
        }
        let (dw, dh) = (dst.w as usize, dst.h as usize);
        let scaled = vitac_data::prep::resize_rgb(src, sw, sh, dw, dh);
        for row in 0..dh {
            let y = dst.y + row as i64;
            if y < 0 || y as usize >= self.h {
                continue;
            }
            for col in 0..dw {
                let x = dst.x + col as i64;
                if x < 0 || x as usize >= self.w {
                    continue;
                }
                let s = (row * dw + col) * 3;
                let d = (y as usize * self.w + x as usize) * 3;
                self.px[d..d + 3].copy_from_slice(&scaled[s..s + 3]);
            }
        }
        true
    }
    pub fn encode_png(&self) -> Vec<u8> {
        vitac_data::format::png_io::encode_rgb(self.w, self.h, &self.px)
    }
    pub fn save_png(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.encode_png())
    }
}

fn ensure_font() {
    static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
    });
}

pub fn colour(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// The shipped font at `size` pixels in colour `c` (plotters places it:
/// captions, axis labels, legends).
pub fn font(size: f64, c: Rgb) -> TextStyle<'static> {
    ensure_font();
    let mut style = TextStyle::from((FONT, size).into_font());
    style.color = colour(c).to_backend_color();
    style
}

/// As [`font`], anchored at the text's top-left corner (free text).
pub fn text_style(size: f64, c: Rgb) -> TextStyle<'static> {
    font(size, c).pos(Pos::new(HPos::Left, VPos::Top))
}

/// Width in pixels of `s` at `size`.
pub fn text_width(s: &str, size: f64) -> i64 {
    ensure_font();
    (FONT, size)
        .into_font()
        .box_size(s)
        .map(|(w, _)| w as i64)
        .unwrap_or((s.chars().count() as f64 * size * 0.6) as i64)
}

/// Draws `s` with its top-left corner at (x, y); returns the x where it ends.
pub fn text(area: &Area<'_>, x: i64, y: i64, s: &str, size: f64, c: Rgb) -> Result<i64, DrawError> {
    if !s.is_empty() {
        area.draw(&Text::new(
            s.to_string(),
            (x as i32, y as i32),
            text_style(size, c),
        ))?;
    }
    Ok(x + text_width(s, size))
}

pub fn fill(area: &Area<'_>, r: Rect, c: Rgb) -> Result<(), DrawError> {
    if r.w > 0 && r.h > 0 {
        // A filled rectangle covers [x0, x1) x [y0, y1) of its corners.
        let corners = [
            (r.x as i32, r.y as i32),
            ((r.x + r.w) as i32, (r.y + r.h) as i32),
        ];
        area.draw(&Rectangle::new(corners, colour(c).filled()))?;
    }
    Ok(())
}

pub fn outline(area: &Area<'_>, r: Rect, c: Rgb) -> Result<(), DrawError> {
    if r.w > 0 && r.h > 0 {
        let corners = [
            (r.x as i32, r.y as i32),
            ((r.x + r.w - 1) as i32, (r.y + r.h - 1) as i32),
        ];
        area.draw(&Rectangle::new(corners, colour(c)))?;
    }
    Ok(())
}

pub fn line(area: &Area<'_>, from: (i64, i64), to: (i64, i64), c: Rgb) -> Result<(), DrawError> {
    let pts = vec![(from.0 as i32, from.1 as i32), (to.0 as i32, to.1 as i32)];
    area.draw(&PathElement::new(pts, colour(c)))?;
    Ok(())
}

/// (width, height) of a `w x h` picture scaled to fit `max_w x max_h`, aspect kept.
pub fn fit(w: usize, h: usize, max_w: usize, max_h: usize) -> (usize, usize) {
    if w == 0 || h == 0 {
        return (0, 0);
    }
    let s = (max_w as f64 / w as f64).min(max_h as f64 / h as f64);
    (
        ((w as f64 * s).round() as usize).clamp(1, max_w),
        ((h as f64 * s).round() as usize).clamp(1, max_h),
    )
}

/// A compact number for axis labels: at most 9 characters for usual values.
pub fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if !(0.01..10_000.0).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawn_text_has_ink_and_width_and_shapes_have_exact_colours() {
        let mut c = Canvas::new(120, 40, [255, 255, 255]);
        let end = {
            let area = c.area();
            fill(&area, Rect::new(2, 2, 10, 10), [200, 0, 0]).unwrap();
            line(&area, (0, 30), (119, 30), [0, 0, 200]).unwrap();
            text(&area, 20, 2, "slip 0.5s", 12.0, [0, 0, 0]).unwrap()
        };
        assert_eq!(c.get(2, 2), Some([200, 0, 0]));
        assert_eq!(c.get(11, 11), Some([200, 0, 0]));
        assert_eq!(c.get(12, 12), Some([255, 255, 255]));
        assert_eq!(c.get(0, 30), Some([0, 0, 200]));
        assert_eq!(c.get(119, 30), Some([0, 0, 200]));
        // The text leaves dark pixels inside its box and nowhere right of it.
        assert!(end > 40 && end < 110, "text ends at {end}");
        let dark = |x0: i64, x1: i64| {
            (0..25)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| c.get(x, y).is_some_and(|p| p[0] < 128))
                .count()
        };
        assert!(dark(20, end) > 20);
        assert_eq!(dark(end + 2, 120), 0);
    }

    #[test]
    fn blit_averages_down_keeps_flat_colours_and_fit_keeps_aspect() {
        let mut c = Canvas::new(10, 10, [0, 0, 0]);
        // A 4 x 2 picture: left half white, right half black, into 2 x 1.
        let src: Vec<u8> = (0..8)
            .flat_map(|i| if i % 4 < 2 { [255u8; 3] } else { [0u8; 3] })
            .collect();
        assert!(c.blit(&src, 4, 2, Rect::new(1, 1, 2, 1)));
        assert_eq!(c.get(1, 1), Some([255, 255, 255]));
        assert_eq!(c.get(2, 1), Some([0, 0, 0]));
        assert!(!c.blit(&src[..5], 4, 2, Rect::new(0, 0, 2, 2)));
        assert_eq!(fit(320, 240, 160, 120), (160, 120));
        assert_eq!(fit(100, 400, 160, 120), (30, 120));
    }
}
