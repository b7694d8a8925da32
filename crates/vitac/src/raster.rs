//! A tiny RGB raster for the PNG figures vitac writes (contact sheets, and
//! later confusion matrices, curves and heatmaps): filled rectangles, lines,
//! 8x8 bitmap text, scaled blits and PNG output. No dependency beyond `png`
//! (through `vitac_data`) and `font8x8`.

use std::path::Path;

/// One pixel, `[r, g, b]`.
pub type Rgb = [u8; 3];

/// Width and height of one glyph at scale 1, in pixels.
pub const GLYPH: usize = 8;

/// An 8-bit RGB image, row-major, `h * w * 3` bytes in `px`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

/// A rectangle on an image, in pixels; `x, y` is the top-left corner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x: i64,
    pub y: i64,
    pub w: i64,
    pub h: i64,
}

impl Rect {
    pub fn new(x: i64, y: i64, w: i64, h: i64) -> Self {
        Self { x, y, w, h }
    }
    /// Whether pixel `(x, y)` lies inside.
    pub fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x && y >= self.y && x < self.x + self.w && y < self.y + self.h
    }
}

impl RgbImage {
    /// A `w x h` image filled with `bg`.
    pub fn new(w: usize, h: usize, bg: Rgb) -> Self {
        let px = bg.iter().copied().cycle().take(w * h * 3).collect();
        Self { w, h, px }
    }

    /// The pixel at `(x, y)`, or `None` outside the image.
    pub fn get(&self, x: i64, y: i64) -> Option<Rgb> {
        let i = self.index(x, y)?;
        Some([self.px[i], self.px[i + 1], self.px[i + 2]])
    }

    fn index(&self, x: i64, y: i64) -> Option<usize> {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            return None;
        }
        Some((y as usize * self.w + x as usize) * 3)
    }

    /// Sets one pixel; coordinates outside the image are ignored, so callers
    /// may draw partly off the canvas.
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if let Some(i) = self.index(x, y) {
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Fills `r`, clipped to the image.
    pub fn fill_rect(&mut self, r: Rect, c: Rgb) {
        let x0 = r.x.max(0);
        let y0 = r.y.max(0);
        let x1 = (r.x + r.w).min(self.w as i64);
        let y1 = (r.y + r.h).min(self.h as i64);
        for y in y0..y1 {
            for x in x0..x1 {
                self.set(x, y, c);
            }
        }
    }

    /// Draws the 1-pixel border of `r`.
    pub fn outline(&mut self, r: Rect, c: Rgb) {
        if r.w <= 0 || r.h <= 0 {
            return;
        }
        let (x1, y1) = (r.x + r.w - 1, r.y + r.h - 1);
        self.line(r.x, r.y, x1, r.y, c);
        self.line(r.x, y1, x1, y1, c);
        self.line(r.x, r.y, r.x, y1, c);
        self.line(x1, r.y, x1, y1, c);
    }

    /// Draws a 1-pixel line from `(x0, y0)` to `(x1, y1)` inclusive (Bresenham).
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Writes `s` with its top-left corner at `(x, y)`, each glyph `8 * scale`
    /// pixels square. Characters outside ASCII print as `?`. Returns the
    /// x just after the last glyph.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Rgb) -> i64 {
        let scale = scale.max(1) as i64;
        let mut cx = x;
        for ch in s.chars() {
            let code = if ch.is_ascii() {
                ch as usize
            } else {
                '?' as usize
            };
            let glyph = font8x8::legacy::BASIC_LEGACY[code];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..GLYPH as i64 {
                    // font8x8 rows store the leftmost pixel in bit 0.
                    if bits >> col & 1 == 1 {
                        let (px, py) = (cx + col * scale, y + row as i64 * scale);
                        self.fill_rect(Rect::new(px, py, scale, scale), c);
                    }
                }
            }
            cx += GLYPH as i64 * scale;
        }
        cx
    }

    /// Copies the `[sh, sw, 3]` image `src` into `dst`, resampled to
    /// `dst.w x dst.h`: a box filter (the mean of the source pixels each
    /// output pixel covers) when shrinking, nearest neighbour when enlarging.
    /// Returns false, drawing nothing, when `src` does not hold `sw * sh * 3` bytes.
    pub fn blit_scaled(&mut self, src: &[u8], sw: usize, sh: usize, dst: Rect) -> bool {
        if sw == 0 || sh == 0 || src.len() != sw * sh * 3 || dst.w <= 0 || dst.h <= 0 {
            return false;
        }
        let (dw, dh) = (dst.w as usize, dst.h as usize);
        for oy in 0..dh {
            let y0 = oy * sh / dh;
            let y1 = ((oy + 1) * sh / dh).max(y0 + 1).min(sh);
            for ox in 0..dw {
                let x0 = ox * sw / dw;
                let x1 = ((ox + 1) * sw / dw).max(x0 + 1).min(sw);
                let mut sum = [0u64; 3];
                for y in y0..y1 {
                    for x in x0..x1 {
                        let i = (y * sw + x) * 3;
                        for (s, v) in sum.iter_mut().zip(&src[i..i + 3]) {
                            *s += *v as u64;
                        }
                    }
                }
                let n = ((y1 - y0) * (x1 - x0)) as u64;
                let c = sum.map(|s| ((s + n / 2) / n) as u8);
                self.set(dst.x + ox as i64, dst.y + oy as i64, c);
            }
        }
        true
    }

    /// The image as PNG bytes (deterministic for equal pixels).
    pub fn encode_png(&self) -> Vec<u8> {
        vitac_data::format::png_io::encode_rgb(self.w, self.h, &self.px)
    }

    /// Writes the image as a PNG file.
    pub fn save_png(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.encode_png())
    }
}

/// Width in pixels of `s` written at `scale`.
pub fn text_width(s: &str, scale: usize) -> i64 {
    (s.chars().count() * GLYPH * scale.max(1)) as i64
}

/// The largest `(w, h)` with the aspect ratio of `sw x sh` that fits in
/// `max_w x max_h` (at least 1 x 1).
pub fn fit(sw: usize, sh: usize, max_w: usize, max_h: usize) -> (usize, usize) {
    if sw == 0 || sh == 0 {
        return (1, 1);
    }
    let s = (max_w as f64 / sw as f64).min(max_h as f64 / sh as f64);
    let w = ((sw as f64 * s).floor() as usize).clamp(1, max_w.max(1));
    let h = ((sh as f64 * s).floor() as usize).clamp(1, max_h.max(1));
    (w, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: Rgb = [255, 255, 255];
    const K: Rgb = [0, 0, 0];

    #[test]
    fn line_reaches_both_ends_and_clips() {
        let mut img = RgbImage::new(10, 10, W);
        img.line(1, 2, 8, 7, K);
        assert_eq!(img.get(1, 2), Some(K));
        assert_eq!(img.get(8, 7), Some(K));
        // Off-canvas parts are dropped, not a panic.
        img.line(-5, -5, 20, 20, K);
        assert_eq!(img.get(9, 9), Some(K));
        assert_eq!(img.get(10, 10), None);
    }

    #[test]
    fn text_draws_the_glyph_bits() {
        let mut img = RgbImage::new(16, 8, W);
        let end = img.text(0, 0, "I", 1, K);
        assert_eq!(end, 8);
        // 'I' in font8x8 is 0x1E on its first row: pixels 1..=4 set.
        let row0: Vec<bool> = (0..8).map(|x| img.get(x, 0) == Some(K)).collect();
        assert_eq!(row0, [false, true, true, true, true, false, false, false]);
        assert_eq!(text_width("abc", 2), 48);
    }

    #[test]
    fn blit_box_filter_averages_and_nearest_enlarges() {
        // 2x1 source: black and white; shrunk to 1x1 gives mid grey.
        let src = [0, 0, 0, 255, 255, 255];
        let mut img = RgbImage::new(4, 2, W);
        assert!(img.blit_scaled(&src, 2, 1, Rect::new(0, 0, 1, 1)));
        assert_eq!(img.get(0, 0), Some([128, 128, 128]));
        assert!(img.blit_scaled(&src, 2, 1, Rect::new(0, 1, 4, 1)));
        assert_eq!(img.get(1, 1), Some(K));
        assert_eq!(img.get(2, 1), Some(W));
        assert!(!img.blit_scaled(&src[..5], 2, 1, Rect::new(0, 0, 1, 1)));
    }

    #[test]
    fn fit_keeps_aspect() {
        assert_eq!(fit(320, 240, 160, 120), (160, 120));
        assert_eq!(fit(100, 400, 160, 120), (30, 120));
        assert_eq!(fit(0, 5, 160, 120), (1, 1));
    }
}
