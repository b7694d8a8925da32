//! Video streams of a trial, whatever the container: AVI (uncompressed or
//! Motion-JPEG, every build) and MP4 / MOV with H.264 frames (the `video`
//! feature). Times are the container's presentation times in seconds, never
//! frame indices; frames come out as 8-bit RGB.

use std::fs;
use std::path::Path;

use crate::error::{DataError, Result};

/// The containers a video stream may come in, told by the file's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Container {
    Avi,
    /// ISO base media (`.mp4`, `.m4v`, `.mov`).
    Mp4,
}

impl Container {
    /// The container of `path`, or `None` where it is no video this module knows.
    pub fn of(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_string_lossy().to_ascii_lowercase();
        match ext.as_str() {
            "avi" => Some(Self::Avi),
            "mp4" | "m4v" | "mov" => Some(Self::Mp4),
            _ => None,
        }
    }
}

/// Every frame of a video, decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct Frames {
    pub width: usize,
    pub height: usize,
    /// `[n, height, width, 3]` RGB bytes, frames in presentation order.
    pub rgb: Vec<u8>,
}

/// The presentation time (s) of each frame, from the container's headers.
pub fn frame_times(path: &Path) -> Result<Vec<f64>> {
    match Container::of(path) {
        Some(Container::Avi) => {
            let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
            Ok(super::avi::Avi::parse(&bytes, path)?.times)
        }
        Some(Container::Mp4) => mp4_times(path),
        None => Err(not_a_video(path)),
    }
}

/// Every frame, decoded, in presentation order (the order of [`frame_times`]).
pub fn frames(path: &Path) -> Result<Frames> {
    match Container::of(path) {
        Some(Container::Avi) => {
            let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
            let video = super::avi::Avi::parse(&bytes, path)?;
            let mut rgb = Vec::with_capacity(video.times.len() * video.width * video.height * 3);
            for k in 0..video.times.len() {
                rgb.extend_from_slice(&video.frame(&bytes, k, path)?);
            }
            Ok(Frames {
                width: video.width,
                height: video.height,
                rgb,
            })
        }
        Some(Container::Mp4) => mp4_frames(path),
        None => Err(not_a_video(path)),
    }
}

fn not_a_video(path: &Path) -> DataError {
    DataError::import(
        path,
        "is no video this build reads (.avi, and .mp4 / .m4v / .mov with the `video` feature)",
    )
}

#[cfg(feature = "video")]
fn mp4_times(path: &Path) -> Result<Vec<f64>> {
    super::mp4_video::frame_times(path)
}

#[cfg(feature = "video")]
fn mp4_frames(path: &Path) -> Result<Frames> {
    super::mp4_video::frames(path)
}

#[cfg(not(feature = "video"))]
fn mp4_times(path: &Path) -> Result<Vec<f64>> {
    Err(no_video_feature(path))
}

#[cfg(not(feature = "video"))]
fn mp4_frames(path: &Path) -> Result<Frames> {
    Err(no_video_feature(path))
}

/// The one line a default build gives for an MP4: the feature that reads
/// it, and the conversions that need no feature.
#[cfg(not(feature = "video"))]
fn no_video_feature(path: &Path) -> DataError {
    DataError::import(
        path,
        "is an MP4 / MOV video, which this build does not decode: build vitac with \
         `--features video` (H.264), or convert it to MJPEG AVI \
         (`ffmpeg -i in.mp4 -c:v mjpeg -q:v 2 out.avi`) or to a frame folder",
    )
}
