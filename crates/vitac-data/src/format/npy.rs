//! Minimal `.npy` (NumPy format version 1.0) for little-endian float32 arrays,
//! C order. Enough for `numpy.load` to read what we write and for us to read
//! what numpy writes with `np.save(path, a.astype('<f4'))`.

use std::path::Path;

use crate::error::{DataError, Result};

const MAGIC: &[u8] = b"\x93NUMPY";

/// Encodes `values` with `shape` as an `.npy` file image.
pub fn encode_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    debug_assert_eq!(shape.iter().product::<usize>(), values.len());
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_txt}, }}");
    // Magic (6) + version (2) + header length (2) + header + '\n' must be a multiple of 64.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + header.len() + values.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Decodes a float32 `.npy` file image; `path` names the file in errors.
pub fn decode_f32(bytes: &[u8], path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bad = |what: String| DataError::corrupt(path, what);
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("not an .npy file (missing the \\x93NUMPY magic)".into()));
    }
    let (major, hlen, start) = match bytes[6] {
        1 => (1, u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            bytes[6],
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(format!("unsupported .npy version {v}"))),
    };
    let _ = major;
    let header = bytes
        .get(start..start + hlen)
        .ok_or_else(|| bad(format!("header of {hlen} bytes is cut off")))?;
    let header = std::str::from_utf8(header).map_err(|_| bad("header is not text".into()))?;
    let descr = dict_value(header, "descr").ok_or_else(|| bad("header has no 'descr'".into()))?;
    if descr.trim_matches(|c| c == '\'' || c == '"') != "<f4" {
        return Err(DataError::invalid(
            path,
            "descr",
            "'<f4' (little-endian float32)",
            descr.to_string(),
        ));
    }
    let fortran = dict_value(header, "fortran_order")
        .ok_or_else(|| bad("header has no 'fortran_order'".into()))?;
    if fortran != "False" {
        return Err(DataError::invalid(
            path,
            "fortran_order",
            "False (C order)",
            fortran.to_string(),
        ));
    }
    let shape_txt =
        dict_value(header, "shape").ok_or_else(|| bad("header has no 'shape'".into()))?;
    let inner = shape_txt
        .trim()
        .trim_start_matches('(')
        .trim_end_matches(')');
    let mut shape = Vec::new();
    for part in inner.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        shape.push(
            part.parse::<usize>()
                .map_err(|_| bad(format!("bad shape entry {part:?}")))?,
        );
    }
    let n: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    if body.len() != n * 4 {
        return Err(DataError::invalid(
            path,
            "data",
            format!("{} bytes for shape {:?}", n * 4, shape),
            format!("{} bytes", body.len()),
        ));
    }
    let values = body
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((shape, values))
}

/// The raw text of `key`'s value in a Python dict literal header.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat1 = format!("'{key}':");
    let pat2 = format!("\"{key}\":");
    let pos = header
        .find(&pat1)
        .map(|p| p + pat1.len())
        .or_else(|| header.find(&pat2).map(|p| p + pat2.len()))?;
    let rest = header[pos..].trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_header_alignment() {
        let v: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        let bytes = encode_f32(&[2, 4, 3], &v);
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0, "numpy requires 64-byte aligned data");
        let (shape, back) = decode_f32(&bytes, Path::new("x.npy")).unwrap();
        assert_eq!(shape, vec![2, 4, 3]);
        assert_eq!(back, v);
    }

    #[test]
    fn reads_numpy_written_header() {
        // Header exactly as numpy 1.26 writes it for np.zeros((3,), '<f4').
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        let mut h = "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }".to_string();
        while !(10 + h.len() + 1).is_multiple_of(64) {
            h.push(' ');
        }
        h.push('\n');
        bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bytes.extend_from_slice(h.as_bytes());
        bytes.extend_from_slice(&[0u8; 12]);
        let (shape, v) = decode_f32(&bytes, Path::new("z.npy")).unwrap();
        assert_eq!(shape, vec![3]);
        assert_eq!(v, vec![0.0; 3]);
    }

    #[test]
    fn rejects_float64_and_truncation() {
        let bytes = encode_f32(&[4], &[1.0; 4]);
        let mut f64_header = bytes.clone();
        let at = f64_header.windows(3).position(|w| w == b"<f4").unwrap();
        f64_header[at + 2] = b'8';
        let e = decode_f32(&f64_header, Path::new("a.npy"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("<f8") && e.contains("float32"), "{e}");
        let e = decode_f32(&bytes[..bytes.len() - 2], Path::new("a.npy"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("16 bytes") && e.contains("14 bytes"), "{e}");
    }
}
