//! MCAP (rosbag2) trials: an MCAP file this test writes with the `mcap`
//! crate, ROS 2 messages CDR-encoded by hand, imported; frames, header
//! stamps and values must come back exactly.

use std::collections::BTreeMap;
use std::fs;
use std::io::BufWriter;
use std::path::Path;

use mcap::records::MessageHeader;
use vitac_data::format::png_io::encode_rgb;
use vitac_data::format::trials::{import, TrialsLayout};
use vitac_data::{Dataset, Outcome};

/// Little-endian CDR, aligned from the payload start.
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(vec![0x00, 0x01, 0x00, 0x00])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.u32(v.to_bits())
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.0.push(v);
        self
    }
    fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.0.extend_from_slice(b);
        self
    }
    fn string(&mut self, s: &str) -> &mut Self {
        let mut b = s.as_bytes().to_vec();
        b.push(0);
        self.bytes(&b)
    }
    fn header(&mut self, sec: u32, nanosec: u32) -> &mut Self {
        self.u32(sec).u32(nanosec).string("frame")
    }
}

/// Camera frame k, 4 x 3, as RGB.
fn camera_rgb(k: usize) -> Vec<u8> {
    (0..4 * 3 * 3).map(|i| (i * 11 + k * 40) as u8).collect()
}

fn write_bag(path: &Path) {
    let file = BufWriter::new(fs::File::create(path).unwrap());
    let mut w = mcap::Writer::new(file).unwrap();
    let mut channel = |schema: &str, topic: &str| {
        let s = w.add_schema(schema, "ros2msg", b"").unwrap();
        w.add_channel(s, topic, "cdr", &BTreeMap::new()).unwrap()
    };
    let cam = channel("sensor_msgs/msg/Image", "/camera/image_raw");
    let digit = channel("sensor_msgs/msg/CompressedImage", "/digit/compressed");
    let taxel = channel("std_msgs/msg/Float32MultiArray", "/hand/taxels");
    let ft = channel("geometry_msgs/msg/WrenchStamped", "/wrist/ft");
    let mut seq = 0;
    let mut put = |w: &mut mcap::Writer<_>, channel_id: u16, log_ns: u64, data: &[u8]| {
        seq += 1;
        let header = MessageHeader {
            channel_id,
            sequence: seq,
            log_time: log_ns,
            publish_time: log_ns,
        };
        w.write_to_known_channel(&header, data).unwrap();
    };
    for k in 0..3u32 {
        // BGR on the wire; logged 5 ms after its stamp.
        let rgb = camera_rgb(k as usize);
        let bgr: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
        let mut m = Cdr::new();
        m.header(100, 40_000_000 * k)
            .u32(3)
            .u32(4)
            .string("bgr8")
            .u8(0)
            .u32(12)
            .bytes(&bgr);
        put(&mut w, cam, 100_005_000_000 + 40_000_000 * k as u64, &m.0);
    }
    for k in 0..2u32 {
        let png = encode_rgb(2, 2, &[k as u8 * 50; 12]);
        let mut m = Cdr::new();
        m.header(100, 10_000_000 + 50_000_000 * k)
            .string("png")
            .bytes(&png);
        put(&mut w, digit, 100_020_000_000 + 50_000_000 * k as u64, &m.0);
    }
    for k in 0..4u32 {
        let mut m = Cdr::new();
        m.u32(1).string("taxels").u32(6).u32(6).u32(0).u32(6);
        for i in 0..6 {
            m.f32(k as f32 + i as f32 * 0.5);
        }
        put(&mut w, taxel, 100_000_000_000 + 20_000_000 * k as u64, &m.0);
    }
    for k in 0..3u32 {
        let mut m = Cdr::new();
        m.header(100, 30_000_000 * k + 1_000_000);
        for i in 0..6 {
            m.f64(-1.25 * i as f64 + k as f64);
        }
        put(&mut w, ft, 100_000_000_000 + 30_000_000 * k as u64, &m.0);
    }
    w.finish().unwrap();
}

const LAYOUT: &str = r#"
name = "bags"
levels = ["object", "trial"]
recording = "mcap"

[[streams]]
name = "camera"
kind = "rgb"
sensor = "realsense"
topic = "/camera/image_raw"

[[streams]]
name = "digit"
kind = "tactile_image"
sensor = "digit"
topic = "/digit/compressed"

[[streams]]
name = "taxel"
kind = "taxel"
sensor = "xela"
topic = "/hand/taxels"
sample_shape = [2, 3]

[[streams]]
name = "wrist"
kind = "force_array"
sensor = "ati-mini45"
topic = "/wrist/ft"
units = "N, N m"

[labels]
file = "labels.csv"
"#;

/// SRC with one trial, `cup/t1.mcap`, and its label row; the output path.
fn one_bag() -> (tempfile::TempDir, std::path::PathBuf, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let (src, out) = (dir.path().join("src"), dir.path().join("out"));
    fs::create_dir_all(src.join("cup")).unwrap();
    write_bag(&src.join("cup/t1.mcap"));
    fs::write(src.join("labels.csv"), "trial,outcome\nt1,success\n").unwrap();
    (dir, src, out)
}

#[test]
fn imports_an_mcap_recording_by_header_stamps() {
    let (_dir, src, out) = one_bag();
    let layout: TrialsLayout = toml::from_str(LAYOUT).unwrap();
    import(&src, &layout, &out, |_, _| {}).unwrap();
    let ep = Dataset::open(&out).unwrap().load("cup-t1").unwrap();
    assert_eq!(ep.object.name, "cup");
    assert_eq!(ep.labels.outcome, Some(Outcome::Success));
    // The trial starts at its earliest time: the camera's first stamp (100 s);
    // the taxels' first log time is 100 s as well.
    let cam = ep.stream("camera").unwrap();
    assert_eq!(cam.info.sample_shape, vec![3, 4, 3]);
    for k in 0..3 {
        assert_eq!(
            cam.frame(k).unwrap(),
            camera_rgb(k).as_slice(),
            "BGR becomes RGB"
        );
        assert!(
            (cam.t[k] - 0.04 * k as f64).abs() < 1e-9,
            "header stamps, not log times"
        );
    }
    let digit = ep.stream("digit").unwrap();
    assert_eq!(digit.frame(1).unwrap(), &[50u8; 12]);
    assert!((digit.t[1] - 0.06).abs() < 1e-9);
    let taxel = ep.stream("taxel").unwrap();
    assert_eq!(taxel.info.sample_shape, vec![2, 3]);
    assert_eq!(taxel.sample(3).unwrap(), &[3.0, 3.5, 4.0, 4.5, 5.0, 5.5]);
    assert!((taxel.t[2] - 0.04).abs() < 1e-9, "arrays: log times");
    let wrist = ep.stream("wrist").unwrap();
    assert_eq!(
        wrist.sample(2).unwrap(),
        &[2.0, 0.75, -0.5, -1.75, -3.0, -4.25]
    );
    assert!((wrist.t[1] - 0.031).abs() < 1e-9);
    assert_eq!(wrist.info.units.as_deref(), Some("N, N m"));
}

#[test]
fn a_missing_topic_is_named_with_the_topics_there() {
    let (_dir, src, out) = one_bag();
    let layout: TrialsLayout =
        toml::from_str(&LAYOUT.replace("/hand/taxels", "/hand/taxel_array")).unwrap();
    let e = import(&src, &layout, &out, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("/hand/taxel_array") && e.contains("/hand/taxels"),
        "{e}"
    );
    assert!(!out.exists());
}
