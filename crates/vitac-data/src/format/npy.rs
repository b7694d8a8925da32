//! `.npy` arrays through the `npyz` crate. Streams are written as
//! little-endian float32 in C order (what `np.save(path, a.astype('<f4'))`
//! writes); real recordings are read in any plain numeric dtype numpy writes
//! (bool, u8 to u64, i8 to i64, float32, float64, either byte order) and in
//! C or Fortran order, and come back as float32 in C order.

use std::path::Path;

use npyz::{DType, NpyFile, Order, TypeChar, WriterBuilder};

use crate::error::{DataError, Result};

/// Encodes `values` with `shape` as a float32, C-order `.npy` file image.
pub fn encode_f32(shape: &[usize], values: &[f32]) -> std::io::Result<Vec<u8>> {
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut out = Vec::with_capacity(128 + 4 * values.len());
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(&mut out)
        .begin_nd()?;
    w.extend(values.iter().copied())?;
    w.finish()?;
    Ok(out)
}

/// The dtypes read, as numpy names them.
const READABLE: &str = "bool, uint8-64, int8-64, float32 or float64";

/// Decodes an `.npy` file image into float32 values in C order; `path`
/// names the file in errors.
pub fn decode_f32(bytes: &[u8], path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let npy = NpyFile::new(bytes)
        .map_err(|e| DataError::corrupt(path, format!("not a readable .npy file: {e}")))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let order = npy.order();
    let DType::Plain(ts) = npy.dtype() else {
        return Err(DataError::invalid(
            path,
            "descr",
            format!("a plain numeric dtype ({READABLE})"),
            "a structured or array dtype",
        ));
    };
    let descr = ts.to_string();
    let short = |e: std::io::Error| {
        DataError::invalid(
            path,
            "data",
            format!(
                "{} values of {descr} for shape {shape:?}",
                shape.iter().product::<usize>()
            ),
            format!("a file that ends early or cannot be read ({e})"),
        )
    };
    macro_rules! read_as {
        ($t:ty) => {
            npy.into_vec::<$t>()
                .map_err(short)?
                .into_iter()
                .map(|v| v as f32)
                .collect::<Vec<f32>>()
        };
    }
    let values = match (ts.type_char(), ts.size_field()) {
        (TypeChar::Float, 4) => npy.into_vec::<f32>().map_err(short)?,
        (TypeChar::Float, 8) => read_as!(f64),
        (TypeChar::Uint, 1) => read_as!(u8),
        (TypeChar::Uint, 2) => read_as!(u16),
        (TypeChar::Uint, 4) => read_as!(u32),
        (TypeChar::Uint, 8) => read_as!(u64),
        (TypeChar::Int, 1) => read_as!(i8),
        (TypeChar::Int, 2) => read_as!(i16),
        (TypeChar::Int, 4) => read_as!(i32),
        (TypeChar::Int, 8) => read_as!(i64),
        (TypeChar::Bool, 1) => npy
            .into_vec::<bool>()
            .map_err(short)?
            .into_iter()
            .map(|b| b as u8 as f32)
            .collect(),
        _ => {
            return Err(DataError::invalid(
                path,
                "descr",
                format!("a numeric dtype ({READABLE})"),
                descr,
            ))
        }
    };
    let values = match order {
        Order::Fortran if shape.len() > 1 => fortran_to_c(&shape, &values),
        _ => values,
    };
    Ok((shape, values))
}

/// Reorders column-major values of `shape` into row-major order.
fn fortran_to_c(shape: &[usize], values: &[f32]) -> Vec<f32> {
    // Fortran strides: the first axis varies fastest.
    let mut strides = vec![1usize; shape.len()];
    for j in 1..shape.len() {
        strides[j] = strides[j - 1] * shape[j - 1];
    }
    let mut index = vec![0usize; shape.len()];
    let mut out = Vec::with_capacity(values.len());
    for _ in 0..values.len() {
        let at: usize = index.iter().zip(&strides).map(|(i, s)| i * s).sum();
        out.push(values[at]);
        // Advance the C-order multi-index: the last axis varies fastest.
        for j in (0..shape.len()).rev() {
            index[j] += 1;
            if index[j] < shape[j] {
                break;
            }
            index[j] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_header_alignment() {
        let v: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        let bytes = encode_f32(&[2, 4, 3], &v).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0, "numpy requires 64-byte aligned data");
        assert!(std::str::from_utf8(&bytes[10..10 + hlen])
            .unwrap()
            .contains("'descr': '<f4'"));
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

    /// An `.npy` image of `values` with numpy dtype `descr`, in `order`.
    fn npy_of<T: npyz::Serialize>(
        descr: &str,
        shape: &[u64],
        order: Order,
        values: &[T],
    ) -> Vec<u8> {
        let dtype = DType::Plain(descr.parse().unwrap());
        let mut out = vec![];
        let mut w = npyz::WriteOptions::new()
            .dtype(dtype)
            .shape(shape)
            .order(order)
            .writer(&mut out)
            .begin_nd()
            .unwrap();
        for v in values {
            w.push(v).unwrap();
        }
        w.finish().unwrap();
        out
    }

    #[test]
    fn other_dtypes_and_fortran_order_come_back_as_c_order_float32() {
        let p = Path::new("a.npy");
        let (s, v) = decode_f32(&npy_of("|u1", &[4], Order::C, &[0u8, 7, 200, 255]), p).unwrap();
        assert_eq!((s, v), (vec![4], vec![0.0, 7.0, 200.0, 255.0]));
        let (_, v) = decode_f32(&npy_of("<i2", &[3], Order::C, &[-300i16, 0, 12]), p).unwrap();
        assert_eq!(v, vec![-300.0, 0.0, 12.0]);
        let (_, v) = decode_f32(&npy_of(">f8", &[2], Order::C, &[0.25f64, -1.5e3]), p).unwrap();
        assert_eq!(v, vec![0.25, -1500.0]);
        // The 2 x 3 matrix [[1, 2, 3], [4, 5, 6]] stored column by column.
        let f = npy_of(
            "<f4",
            &[2, 3],
            Order::Fortran,
            &[1.0f32, 4.0, 2.0, 5.0, 3.0, 6.0],
        );
        let (s, v) = decode_f32(&f, p).unwrap();
        assert_eq!((s, v), (vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
        // 2 x 2 x 2 in Fortran order: element (i, j, k) at i + 2 j + 4 k.
        let vals: Vec<f32> = (0..8).map(|x| x as f32).collect();
        let (_, v) = decode_f32(&npy_of("<f4", &[2, 2, 2], Order::Fortran, &vals), p).unwrap();
        assert_eq!(v, vec![0.0, 4.0, 2.0, 6.0, 1.0, 5.0, 3.0, 7.0]);
    }

    #[test]
    fn rejects_strings_and_truncation() {
        let p = Path::new("a.npy");
        let bytes = encode_f32(&[4], &[1.0; 4]).unwrap();
        let e = decode_f32(&bytes[..bytes.len() - 2], p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("4 values of <f4") && e.contains("ends early"),
            "{e}"
        );
        let mut text = bytes.clone();
        let at = text.windows(3).position(|w| w == b"<f4").unwrap();
        text[at..at + 3].copy_from_slice(b"<U1");
        let e = decode_f32(&text, p).unwrap_err().to_string();
        assert!(e.contains("<U1") && e.contains("float64"), "{e}");
        let e = decode_f32(b"not numpy", p).unwrap_err().to_string();
        assert!(e.contains("not a readable .npy"), "{e}");
    }
}
