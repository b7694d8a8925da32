//! JPEG frames of recordings (GelSight, DIGIT and camera sequences are often
//! saved as JPEG), decoded to 8-bit RGB with `zune-jpeg`.

use std::path::Path;

use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

use crate::error::{DataError, Result};

/// Decodes a baseline or progressive JPEG (grey, YCbCr, CMYK) to RGB:
/// (width, height, `[h, w, 3]` bytes).
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<u8>)> {
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut dec = JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let rgb = dec
        .decode()
        .map_err(|e| DataError::corrupt(path, format!("not a readable JPEG: {e:?}")))?;
    let info = dec
        .info()
        .ok_or_else(|| DataError::corrupt(path, "JPEG without a frame header"))?;
    let (w, h) = (info.width as usize, info.height as usize);
    if rgb.len() != w * h * 3 {
        return Err(DataError::corrupt(
            path,
            format!("JPEG decoded to {} bytes, not {w} x {h} x 3", rgb.len()),
        ));
    }
    Ok((w, h, rgb))
}

/// A PNG or JPEG frame, told apart by its signature, as RGB.
pub fn decode_frame(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<u8>)> {
    if bytes.starts_with(&[0xFF, 0xD8]) {
        decode_rgb(bytes, path)
    } else {
        super::png_io::decode_any(bytes, path)
    }
}
