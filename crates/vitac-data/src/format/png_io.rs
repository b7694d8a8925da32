//! RGB8 PNG encode / decode with precise errors.

use std::path::Path;

use crate::error::{DataError, Result};

/// Encodes `[h, w, 3]` RGB bytes as PNG. Deterministic for equal input.
pub fn encode_rgb(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len() / 2);
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // `Fast` (fdeflate) is both smaller and several times faster than `Default`
        // on noisy sensor frames.
        enc.set_compression(png::Compression::Fast);
        enc.set_filter(png::FilterType::Paeth);
        // Writing into a Vec cannot fail, and the sizes are ours.
        let mut w = enc.write_header().expect("png header into memory");
        w.write_image_data(rgb).expect("png data into memory");
    }
    out
}

/// Decodes a PNG of any colour type and bit depth (a real sensor's frames:
/// grey, grey + alpha, RGB, RGBA, palette; 1 to 16 bits) to 8-bit RGB:
/// alpha is dropped, 16-bit samples keep their high byte. Returns
/// (width, height, `[h, w, 3]` bytes).
pub fn decode_any(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<u8>)> {
    let mut dec = png::Decoder::new(bytes);
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .map_err(|e| DataError::corrupt(path, format!("not a readable PNG: {e}")))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| DataError::corrupt(path, format!("PNG data is corrupt: {e}")))?;
    let (w, h) = (frame.width as usize, frame.height as usize);
    let px = &buf[..frame.buffer_size()];
    let channels = match frame.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(DataError::corrupt(path, "palette PNG was not expanded"));
        }
    };
    let stride = frame.line_size;
    let mut rgb = Vec::with_capacity(w * h * 3);
    for row in px.chunks(stride).take(h) {
        for p in row[..w * channels].chunks_exact(channels) {
            match channels {
                1 | 2 => rgb.extend_from_slice(&[p[0], p[0], p[0]]),
                _ => rgb.extend_from_slice(&p[..3]),
            }
        }
    }
    Ok((w, h, rgb))
}

/// Decodes an 8-bit RGB PNG, checking it is `width x height`.
pub fn decode_rgb(bytes: &[u8], path: &Path, width: usize, height: usize) -> Result<Vec<u8>> {
    let dec = png::Decoder::new(bytes);
    let mut reader = dec
        .read_info()
        .map_err(|e| DataError::corrupt(path, format!("not a readable PNG: {e}")))?;
    let info = reader.info();
    let (w, h, ct, bd) = (
        info.width as usize,
        info.height as usize,
        info.color_type,
        info.bit_depth,
    );
    if ct != png::ColorType::Rgb || bd != png::BitDepth::Eight {
        return Err(DataError::invalid(
            path,
            "color type",
            "8-bit RGB",
            format!("{ct:?} {bd:?}"),
        ));
    }
    if (w, h) != (width, height) {
        return Err(DataError::invalid(
            path,
            "size",
            format!("{width}x{height}"),
            format!("{w}x{h}"),
        ));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| DataError::corrupt(path, format!("PNG data is corrupt: {e}")))?;
    buf.truncate(frame.buffer_size());
    Ok(buf)
}
