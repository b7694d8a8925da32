//! Area-weighted resizing of RGB frames: each output pixel averages the
//! source area it covers (fractional edges weighted), so downscaling does not
//! alias marker grids or textures; upscaling falls back to bilinear.

/// Separable weights: for each output index, (first source index, weights).
fn axis_weights(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            if scale <= 1.0 {
                // Bilinear for upscaling (pixel centres aligned).
                let x = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
                let i = x.floor() as usize;
                let f = (x - i as f64) as f32;
                if i + 1 < src {
                    (i, vec![1.0 - f, f])
                } else {
                    (i, vec![1.0])
                }
            } else {
                let (a, b) = (o as f64 * scale, (o as f64 + 1.0) * scale);
                let first = a.floor() as usize;
                let last = (b.ceil() as usize).min(src);
                let w: Vec<f32> = (first..last)
                    .map(|i| ((b.min(i as f64 + 1.0) - a.max(i as f64)) / scale) as f32)
                    .collect();
                (first, w)
            }
        })
        .collect()
}

/// Resizes `[h, w, 3]` u8 to `[nh, nw, 3]` u8.
pub fn resize_rgb(src: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
    assert_eq!(src.len(), w * h * 3, "a {w}x{h} RGB frame");
    if (w, h) == (nw, nh) {
        return src.to_vec();
    }
    if nw == 0 || nh == 0 {
        return Vec::new();
    }
    let wx = axis_weights(w, nw);
    let wy = axis_weights(h, nh);
    // Horizontal pass into floats, then vertical; each output is summed over
    // its taps in source order (the vertical pass a whole row at a time, so it
    // vectorises; the sums are the same in every element).
    let mut tmp = vec![0f32; h * nw * 3];
    let mut row_f32 = vec![0f32; w * 3];
    for (row, out) in src.chunks_exact(w * 3).zip(tmp.chunks_exact_mut(nw * 3)) {
        for (f, &v) in row_f32.iter_mut().zip(row) {
            *f = v as f32;
        }
        for ((first, ws), px) in wx.iter().zip(out.chunks_exact_mut(3)) {
            let taps = &row_f32[first * 3..(first + ws.len()) * 3];
            let mut acc = [0f32; 3];
            for (wgt, tap) in ws.iter().zip(taps.chunks_exact(3)) {
                acc[0] += wgt * tap[0];
                acc[1] += wgt * tap[1];
                acc[2] += wgt * tap[2];
            }
            px.copy_from_slice(&acc);
        }
    }
    let mut out = vec![0u8; nh * nw * 3];
    let mut acc = vec![0f32; nw * 3];
    for ((first, ws), out_row) in wy.iter().zip(out.chunks_exact_mut(nw * 3)) {
        acc.fill(0.0);
        for (k, wgt) in ws.iter().enumerate() {
            let tmp_row = &tmp[(first + k) * nw * 3..(first + k + 1) * nw * 3];
            for (a, t) in acc.iter_mut().zip(tmp_row) {
                *a += wgt * t;
            }
        }
        for (o, a) in out_row.iter_mut().zip(&acc) {
            *o = (a + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// The first version of [`resize_rgb`], index by index: the reference its
/// rewrite must equal byte for byte.
#[cfg(test)]
fn resize_rgb_indexed(src: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
    let wx = axis_weights(w, nw);
    let wy = axis_weights(h, nh);
    let mut tmp = vec![0f32; h * nw * 3];
    for y in 0..h {
        for (ox, (first, ws)) in wx.iter().enumerate() {
            for c in 0..3 {
                let mut acc = 0.0;
                for (k, wgt) in ws.iter().enumerate() {
                    acc += wgt * src[(y * w + first + k) * 3 + c] as f32;
                }
                tmp[(y * nw + ox) * 3 + c] = acc;
            }
        }
    }
    let mut out = vec![0u8; nh * nw * 3];
    for (oy, (first, ws)) in wy.iter().enumerate() {
        for x in 0..nw {
            for c in 0..3 {
                let mut acc = 0.0;
                for (k, wgt) in ws.iter().enumerate() {
                    acc += wgt * tmp[((first + k) * nw + x) * 3 + c];
                }
                out[(oy * nw + x) * 3 + c] = (acc + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halving_averages_two_by_two_blocks() {
        // 4x2 image: left block values 10/20/30/40, right block 100s.
        let mut src = vec![0u8; 4 * 2 * 3];
        let vals = [10u8, 20, 100, 100, 30, 40, 100, 100];
        for (k, v) in vals.iter().enumerate() {
            src[k * 3..k * 3 + 3].copy_from_slice(&[*v, *v, *v]);
        }
        let out = resize_rgb(&src, 4, 2, 2, 1);
        assert_eq!(out, vec![25, 25, 25, 100, 100, 100]);
    }

    #[test]
    fn non_integer_ratios_preserve_the_mean() {
        let (w, h) = (200, 150);
        let src: Vec<u8> = (0..w * h * 3).map(|k| ((k * 37) % 251) as u8).collect();
        let out = resize_rgb(&src, w, h, 80, 60);
        let mean = |v: &[u8]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        assert!((mean(&src) - mean(&out)).abs() < 0.6);
        let same = resize_rgb(&src, w, h, w, h);
        assert_eq!(same, src);
    }

    #[test]
    fn the_row_passes_equal_the_indexed_version_byte_for_byte() {
        let (w, h) = (200, 150);
        let src: Vec<u8> = (0..w * h * 3)
            .map(|k| ((k * 37 + k / 7) % 256) as u8)
            .collect();
        for (nw, nh) in [
            (100, 75),
            (80, 60),
            (64, 64),
            (199, 149),
            (320, 240),
            (7, 3),
        ] {
            let fast = resize_rgb(&src, w, h, nw, nh);
            assert_eq!(fast.len(), nw * nh * 3);
            assert!(fast == resize_rgb_indexed(&src, w, h, nw, nh), "{nw}x{nh}");
        }
    }
}
