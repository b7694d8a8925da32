//! MP4 (H.264) streams. With the `video` feature: frames this test encodes
//! with OpenH264 and muxes with `mp4`, at jittered container times, are
//! imported; the times must come back exactly and the frames close (H.264
//! is lossy) and in order. Without it: one line naming the feature.

use std::fs;
use std::path::Path;

use vitac_data::format::trials::{import, TrialsLayout};

/// SRC with one trial `cup/t1` holding `camera.mp4` (bytes); the output.
fn one_video_trial(bytes: &[u8]) -> (tempfile::TempDir, std::path::PathBuf, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    fs::create_dir_all(src.join("cup/t1")).unwrap();
    fs::write(src.join("cup/t1/camera.mp4"), bytes).unwrap();
    (dir, src, out)
}

fn camera_layout() -> TrialsLayout {
    toml::from_str(
        "name = \"v\"\nlevels = [\"object\", \"trial\"]\n[[streams]]\nname = \"camera\"\n\
         kind = \"rgb\"\nsensor = \"webcam\"\npath = \"camera.mp4\"\n",
    )
    .unwrap()
}

fn import_error(src: &Path, out: &Path) -> String {
    let e = import(src, &camera_layout(), out, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(!out.exists(), "nothing half-written");
    e
}

#[cfg(not(feature = "video"))]
#[test]
fn an_mp4_without_the_feature_names_the_feature() {
    let (_dir, src, out) = one_video_trial(b"\0\0\0\x18ftypisom");
    let e = import_error(&src, &out);
    assert!(
        e.contains("camera.mp4") && e.contains("--features video"),
        "{e}"
    );
}

#[cfg(feature = "video")]
mod with_the_feature {
    use super::*;
    use mp4::{AvcConfig, MediaConfig, Mp4Config, Mp4Sample, Mp4Writer, TrackConfig, TrackType};
    use openh264::encoder::{Encoder, EncoderConfig, QpRange};
    use openh264::formats::{RgbSliceU8, YUVBuffer};
    use openh264::OpenH264API;
    use vitac_data::Dataset;

    const W: usize = 48;
    const H: usize = 32;
    /// Presentation times, ms: a 30 fps camera with jitter.
    const TIMES_MS: [u64; 8] = [0, 33, 67, 100, 140, 166, 200, 233];

    /// Frame k: a smooth gradient and an 8 x 8 bright square moving right.
    fn frame(k: usize) -> Vec<u8> {
        (0..W * H)
            .flat_map(|i| {
                let (x, y) = (i % W, i / W);
                let inside = (4 * k..4 * k + 8).contains(&x) && (12..20).contains(&y);
                match inside {
                    true => [235, 235, 235],
                    false => [(x * 4) as u8, (y * 6) as u8, 96],
                }
            })
            .collect()
    }

    /// The NAL units of an Annex B stream.
    fn nal_units(annex_b: &[u8]) -> Vec<&[u8]> {
        let mut starts = Vec::new();
        let mut i = 0;
        while i + 3 <= annex_b.len() {
            if annex_b[i..i + 3] == [0, 0, 1] {
                starts.push(i + 3);
                i += 3;
            } else {
                i += 1;
            }
        }
        starts
            .iter()
            .enumerate()
            .map(|(n, &s)| {
                let mut end = starts.get(n + 1).map_or(annex_b.len(), |&e| e - 3);
                // A four-byte start code's leading zero belongs to no unit.
                while end > s && annex_b[end - 1] == 0 {
                    end -= 1;
                }
                &annex_b[s..end]
            })
            .collect()
    }

    /// The frames as H.264 in an MP4 at [`TIMES_MS`].
    fn encode_mp4() -> Vec<u8> {
        let config = EncoderConfig::new()
            .qp(QpRange::new(0, 12))
            .skip_frames(false);
        let mut encoder = Encoder::with_api_config(OpenH264API::from_source(), config).unwrap();
        let (mut sps, mut pps) = (None, None);
        let mut samples = Vec::new();
        for k in 0..TIMES_MS.len() {
            let rgb = frame(k);
            let yuv = YUVBuffer::from_rgb8_source(RgbSliceU8::new(&rgb, (W, H)));
            let bits = encoder.encode(&yuv).unwrap().to_vec();
            let mut avcc = Vec::new();
            for nal in nal_units(&bits) {
                match nal[0] & 0x1f {
                    7 => sps = sps.or(Some(nal.to_vec())),
                    8 => pps = pps.or(Some(nal.to_vec())),
                    _ => {
                        avcc.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                        avcc.extend_from_slice(nal);
                    }
                }
            }
            samples.push(avcc);
        }
        let config = Mp4Config {
            major_brand: "isom".parse().unwrap(),
            minor_version: 512,
            compatible_brands: vec!["isom".parse().unwrap(), "avc1".parse().unwrap()],
            timescale: 1000,
        };
        let mut w = Mp4Writer::write_start(std::io::Cursor::new(Vec::new()), &config).unwrap();
        w.add_track(&TrackConfig {
            track_type: TrackType::Video,
            timescale: 1000,
            language: "und".into(),
            media_conf: MediaConfig::AvcConfig(AvcConfig {
                width: W as u16,
                height: H as u16,
                seq_param_set: sps.unwrap(),
                pic_param_set: pps.unwrap(),
            }),
        })
        .unwrap();
        for (k, bytes) in samples.into_iter().enumerate() {
            let next = TIMES_MS.get(k + 1).copied().unwrap_or(TIMES_MS[k] + 33);
            w.write_sample(
                1,
                &Mp4Sample {
                    start_time: TIMES_MS[k],
                    duration: (next - TIMES_MS[k]) as u32,
                    rendering_offset: 0,
                    is_sync: k == 0,
                    bytes: bytes.into(),
                },
            )
            .unwrap();
        }
        w.write_end().unwrap();
        w.into_writer().into_inner()
    }

    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        let sum: u64 = a.iter().zip(b).map(|(&x, &y)| x.abs_diff(y) as u64).sum();
        sum as f64 / a.len() as f64
    }

    #[test]
    fn h264_frames_and_their_container_times_come_back() {
        let (_dir, src, out) = one_video_trial(&encode_mp4());
        import(&src, &camera_layout(), &out, |_, _| {}).unwrap();
        let ep = Dataset::open(&out).unwrap().load("cup-t1").unwrap();
        let cam = ep.stream("camera").unwrap();
        assert_eq!(cam.info.sample_shape, vec![H, W, 3]);
        let want: Vec<f64> = TIMES_MS.iter().map(|&ms| ms as f64 / 1000.0).collect();
        assert_eq!(cam.t, want, "the container's times, not k / rate");
        let sources: Vec<Vec<u8>> = (0..TIMES_MS.len()).map(frame).collect();
        for k in 0..TIMES_MS.len() {
            let got = cam.frame(k).unwrap();
            let err = mean_abs_diff(got, &sources[k]);
            assert!(err < 4.0, "frame {k}: mean abs error {err:.2} levels");
            for (j, other) in sources.iter().enumerate().filter(|(j, _)| *j != k) {
                assert!(
                    err < mean_abs_diff(got, other),
                    "frame {k} is closer to source frame {j}: out of order"
                );
            }
        }
    }

    #[test]
    fn an_unreadable_mp4_gets_one_line() {
        let (_dir, src, out) = one_video_trial(b"\0\0\0\x18ftypisom but nothing after");
        let e = import_error(&src, &out);
        assert!(e.contains("camera.mp4") && e.contains("MP4"), "{e}");
    }
}
