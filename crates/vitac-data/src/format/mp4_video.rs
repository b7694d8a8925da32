//! MP4 / MOV video with H.264 frames (the `video` feature): the container
//! is read with `mp4`, the frames are decoded with OpenH264.
//!
//! Frame k is presented at its sample's decode time plus its composition
//! offset, over the track's timescale. The decoder runs without a flush
//! after each packet, so its reorder buffer hands pictures out in
//! presentation order, and the k-th decoded picture pairs with the k-th
//! smallest presentation time (a picture count other than the samples' is
//! an error). An edit list's constant shift is not applied: a video stream
//! keeps its own clock and starts at its trial's earliest time anyway.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use mp4::{MediaType, Mp4Reader, TrackType};
use openh264::decoder::{Decoder, DecoderConfig, Flush};
use openh264::formats::YUVSource;
use openh264::OpenH264API;

use super::video::Frames;
use crate::error::{DataError, Result};

type Reader = Mp4Reader<BufReader<File>>;

fn import_err(path: &Path, what: impl Into<String>) -> DataError {
    DataError::import(path, what)
}

/// The file's reader and its H.264 video track.
fn open(path: &Path) -> Result<(Reader, u32)> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let size = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    let reader = Mp4Reader::read_header(BufReader::new(file), size)
        .map_err(|e| import_err(path, format!("is not a readable MP4: {e}")))?;
    let mut found = Vec::new();
    let mut ids: Vec<u32> = reader.tracks().keys().copied().collect();
    ids.sort_unstable();
    for id in ids {
        let track = &reader.tracks()[&id];
        if !matches!(track.track_type(), Ok(TrackType::Video)) {
            continue;
        }
        match track.media_type() {
            Ok(MediaType::H264) => return Ok((reader, id)),
            Ok(other) => found.push(other.to_string()),
            Err(_) => found.push("an unknown codec".into()),
        }
    }
    Err(import_err(
        path,
        match found.is_empty() {
            true => "holds no video track".to_string(),
            false => format!(
                "holds no H.264 video track (found {}): convert with `ffmpeg -i in -c:v libx264 out.mp4`",
                found.join(", ")
            ),
        },
    ))
}

/// Presentation times (s), ascending, of every sample of the video track.
fn sample_times(reader: &mut Reader, track: u32, path: &Path) -> Result<Vec<f64>> {
    let scale = reader.tracks()[&track].timescale();
    if scale == 0 {
        return Err(import_err(path, "video track with a timescale of 0"));
    }
    let n = reader.tracks()[&track].sample_count();
    let mut t = Vec::with_capacity(n as usize);
    for id in 1..=n {
        let s = read_sample(reader, track, id, path)?;
        t.push((s.start_time as i64 + s.rendering_offset as i64) as f64 / scale as f64);
    }
    t.sort_by(f64::total_cmp);
    Ok(t)
}

fn read_sample(reader: &mut Reader, track: u32, id: u32, path: &Path) -> Result<mp4::Mp4Sample> {
    reader
        .read_sample(track, id)
        .map_err(|e| import_err(path, format!("sample {id}: {e}")))?
        .ok_or_else(|| import_err(path, format!("sample {id} is missing")))
}

pub fn frame_times(path: &Path) -> Result<Vec<f64>> {
    let (mut reader, track) = open(path)?;
    sample_times(&mut reader, track, path)
}

/// A length-prefixed (AVCC) sample as an Annex B byte stream.
fn annex_b(sample: &[u8], length_size: usize, out: &mut Vec<u8>, path: &Path) -> Result<()> {
    let mut at = 0;
    while at < sample.len() {
        let len = sample
            .get(at..at + length_size)
            .ok_or_else(|| import_err(path, "truncated NAL unit length"))?
            .iter()
            .fold(0usize, |acc, &b| acc << 8 | b as usize);
        at += length_size;
        let nal = sample
            .get(at..at + len)
            .ok_or_else(|| import_err(path, "NAL unit runs past its sample"))?;
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(nal);
        at += len;
    }
    Ok(())
}

/// One decoded picture, appended as RGB; its size must be the stream's.
fn push_picture(
    yuv: &impl YUVSource,
    size: &mut Option<(usize, usize)>,
    rgb: &mut Vec<u8>,
    write: impl FnOnce(&mut [u8]),
    path: &Path,
) -> Result<()> {
    let (w, h) = yuv.dimensions();
    match *size {
        None => *size = Some((w, h)),
        Some(s) if s != (w, h) => {
            return Err(import_err(
                path,
                format!("picture of {w}x{h} in a {}x{} video", s.0, s.1),
            ))
        }
        _ => {}
    }
    let start = rgb.len();
    rgb.resize(start + w * h * 3, 0);
    write(&mut rgb[start..]);
    Ok(())
}

pub fn frames(path: &Path) -> Result<Frames> {
    let (mut reader, track) = open(path)?;
    let times = sample_times(&mut reader, track, path)?;
    let avcc = reader.tracks()[&track]
        .trak
        .mdia
        .minf
        .stbl
        .stsd
        .avc1
        .as_ref()
        .map(|a| a.avcc.clone())
        .ok_or_else(|| import_err(path, "H.264 track without its avcC parameter sets"))?;
    let length_size = (avcc.length_size_minus_one & 3) as usize + 1;
    let decode_err = |e: openh264::Error| import_err(path, format!("H.264 decoding failed: {e}"));
    // No flush after each packet: flushing pushes buffered reference
    // pictures out early, in decode order; the reorder buffer empties at the end.
    let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
    let mut decoder =
        Decoder::with_api_config(OpenH264API::from_source(), config).map_err(decode_err)?;
    let mut headers = Vec::new();
    for nal in avcc
        .sequence_parameter_sets
        .iter()
        .chain(&avcc.picture_parameter_sets)
    {
        headers.extend_from_slice(&[0, 0, 0, 1]);
        headers.extend_from_slice(&nal.bytes);
    }
    let mut size = None;
    let mut rgb = Vec::new();
    let mut stream = Vec::new();
    for id in 1..=times.len() as u32 {
        let sample = read_sample(&mut reader, track, id, path)?;
        stream.clear();
        if id == 1 {
            stream.extend_from_slice(&headers);
        }
        annex_b(&sample.bytes, length_size, &mut stream, path)?;
        if let Some(yuv) = decoder.decode(&stream).map_err(decode_err)? {
            push_picture(&yuv, &mut size, &mut rgb, |b| yuv.write_rgb8(b), path)?;
        }
    }
    for yuv in decoder.flush_remaining().map_err(decode_err)? {
        push_picture(&yuv, &mut size, &mut rgb, |b| yuv.write_rgb8(b), path)?;
    }
    let (width, height) = size.unwrap_or((0, 0));
    let decoded = rgb.len() / (width * height * 3).max(1);
    if decoded != times.len() {
        return Err(import_err(
            path,
            format!(
                "decoded {decoded} pictures of the {} samples the container lists",
                times.len()
            ),
        ));
    }
    Ok(Frames { width, height, rgb })
}
