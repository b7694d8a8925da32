//! AVI video (RIFF) with uncompressed (`BI_RGB`, 24-bit) or Motion-JPEG
//! frames, read without a system library: what `ffmpeg -c:v rawvideo` or
//! `-c:v mjpeg` writes and many lab cameras record. Frame k of the first
//! video stream is presented at (dwStart + k) x dwScale / dwRate seconds
//! (the stream header's clock); a zero-length frame chunk is a dropped
//! frame, so it is skipped and leaves a gap. Other codecs (H.264, ...) need
//! a decoder this build does not carry.

use std::path::Path;

use crate::error::{DataError, Result};

/// A video's frames: presentation times (s) and the byte ranges of each frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Avi {
    pub width: usize,
    pub height: usize,
    /// `true`: Motion-JPEG; `false`: bottom-up (or top-down) 24-bit BGR rows.
    mjpeg: bool,
    top_down: bool,
    pub times: Vec<f64>,
    frames: Vec<(usize, usize)>,
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}

/// One RIFF chunk: its fourcc, its list type (LIST / RIFF), its data range.
#[derive(Debug, Clone, Copy)]
struct Chunk {
    id: [u8; 4],
    kind: Option<[u8; 4]>,
    start: usize,
    end: usize,
}

/// The chunks of `b[start..end]`.
fn chunks(b: &[u8], start: usize, end: usize) -> Vec<Chunk> {
    let mut out = Vec::new();
    let mut at = start;
    while at + 8 <= end {
        let Ok(id) = <[u8; 4]>::try_from(&b[at..at + 4]) else {
            break;
        };
        let Some(size) = u32_at(b, at + 4).map(|s| s as usize) else {
            break;
        };
        let data = at + 8;
        let stop = (data + size).min(end);
        if &id == b"LIST" || &id == b"RIFF" {
            let kind = b
                .get(data..data + 4)
                .and_then(|k| <[u8; 4]>::try_from(k).ok());
            out.push(Chunk {
                id,
                kind,
                start: data + 4,
                end: stop,
            });
        } else {
            out.push(Chunk {
                id,
                kind: None,
                start: data,
                end: stop,
            });
        }
        at = data + size + (size & 1);
    }
    out
}

impl Avi {
    /// Reads the headers and frame index of an AVI file image.
    pub fn parse(b: &[u8], path: &Path) -> Result<Self> {
        let bad = |what: &str| DataError::corrupt(path, format!("not a readable AVI: {what}"));
        let top = chunks(b, 0, b.len());
        let riff = *top.first().ok_or_else(|| bad("no RIFF chunk"))?;
        if riff.kind != Some(*b"AVI ") {
            return Err(bad("no RIFF 'AVI ' chunk"));
        }
        let body = chunks(b, riff.start, riff.end);
        let list = |name: &[u8; 4]| {
            body.iter()
                .find(|c| &c.id == b"LIST" && c.kind == Some(*name))
        };
        let hdrl = list(b"hdrl").ok_or_else(|| bad("no header list"))?;
        // The first stream list whose header is a video stream.
        let mut video = None;
        for (k, strl) in chunks(b, hdrl.start, hdrl.end)
            .into_iter()
            .filter(|c| c.kind == Some(*b"strl"))
            .enumerate()
        {
            let inner = chunks(b, strl.start, strl.end);
            let strh = inner.iter().find(|c| &c.id == b"strh");
            let strf = inner.iter().find(|c| &c.id == b"strf");
            if let (Some(h), Some(f)) = (strh, strf) {
                if b.get(h.start..h.start + 4) == Some(b"vids") {
                    video = Some((k, h.start, f.start));
                    break;
                }
            }
        }
        let (stream, strh, strf) = video.ok_or_else(|| bad("no video stream"))?;
        let scale = u32_at(b, strh + 20).ok_or_else(|| bad("short stream header"))? as f64;
        let rate = u32_at(b, strh + 24).ok_or_else(|| bad("short stream header"))? as f64;
        let first = u32_at(b, strh + 28).ok_or_else(|| bad("short stream header"))? as f64;
        if !(scale > 0.0 && rate > 0.0) {
            return Err(bad("the stream header gives no frame rate"));
        }
        let width = u32_at(b, strf + 4).ok_or_else(|| bad("short format"))? as i32;
        let height = u32_at(b, strf + 8).ok_or_else(|| bad("short format"))? as i32;
        let bits = u16_at(b, strf + 14).ok_or_else(|| bad("short format"))?;
        let compression = b
            .get(strf + 16..strf + 20)
            .ok_or_else(|| bad("short format"))?;
        let mjpeg = match compression {
            b"MJPG" | b"mjpg" => true,
            [0, 0, 0, 0] if bits == 24 => false,
            c => {
                return Err(DataError::corrupt(
                    path,
                    format!(
                        "video codec {:?} ({bits} bits) is not read: AVI with uncompressed 24-bit or MJPEG frames only (re-encode with `ffmpeg -i IN -c:v mjpeg -q:v 2 OUT.avi`, or decode to a frame folder)",
                        String::from_utf8_lossy(c)
                    ),
                ))
            }
        };
        let movi = list(b"movi").ok_or_else(|| bad("no frame list"))?;
        let tag = format!("{stream:02}");
        let (mut times, mut frames) = (Vec::new(), Vec::new());
        let mut index = 0u64;
        for c in chunks(b, movi.start, movi.end) {
            let inner = match c.kind {
                Some(t) if &t == b"rec " => chunks(b, c.start, c.end),
                _ => vec![c],
            };
            for f in inner {
                let id = f.id;
                if &id[..2] != tag.as_bytes() || !(&id[2..] == b"dc" || &id[2..] == b"db") {
                    continue;
                }
                if f.end > f.start {
                    times.push((first + index as f64) * scale / rate);
                    frames.push((f.start, f.end));
                }
                index += 1;
            }
        }
        if frames.is_empty() {
            return Err(bad("no frame"));
        }
        Ok(Avi {
            width: width.unsigned_abs() as usize,
            height: height.unsigned_abs() as usize,
            mjpeg,
            top_down: height < 0,
            times,
            frames,
        })
    }

    /// Frame `k` of the file image `b` as `[h, w, 3]` RGB.
    pub fn frame(&self, b: &[u8], k: usize, path: &Path) -> Result<Vec<u8>> {
        let (s, e) = self.frames[k];
        let data = &b[s..e];
        if self.mjpeg {
            let (w, h, rgb) = super::jpeg_io::decode_rgb(data, path)?;
            if (w, h) != (self.width, self.height) {
                return Err(DataError::corrupt(
                    path,
                    format!(
                        "frame {k} is {w}x{h}, the stream {}x{}",
                        self.width, self.height
                    ),
                ));
            }
            return Ok(rgb);
        }
        let (w, h) = (self.width, self.height);
        let stride = (w * 3).div_ceil(4) * 4;
        if data.len() < stride * h {
            return Err(DataError::corrupt(
                path,
                format!(
                    "frame {k} holds {} bytes, not {h} rows of {stride}",
                    data.len()
                ),
            ));
        }
        let mut rgb = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            let row = if self.top_down { y } else { h - 1 - y };
            for p in data[row * stride..row * stride + w * 3].chunks_exact(3) {
                rgb.extend_from_slice(&[p[2], p[1], p[0]]);
            }
        }
        Ok(rgb)
    }
}
