//! ROS 2 messages in MCAP recordings (rosbag2's default storage), read with
//! the `mcap` crate, without ROS: the CDR encoding of the messages a
//! visual-tactile rig publishes, decoded by hand.
//!
//! Read: `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8, mono16:
//! its high byte), `sensor_msgs/msg/CompressedImage` (JPEG, PNG),
//! `std_msgs/msg/Float32MultiArray` and `Float64MultiArray` (taxel and
//! force arrays), `geometry_msgs/msg/WrenchStamped` (force x y z, torque x y
//! z). A message's time is its `header.stamp`; the arrays have no header,
//! so theirs is the MCAP log time.

use std::path::Path;

use crate::error::{DataError, Result};

/// A decoded message: its time (s) and its sample.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// `[h, w, 3]` RGB bytes.
    Frame {
        width: usize,
        height: usize,
        rgb: Vec<u8>,
    },
    Values(Vec<f32>),
}

/// Little- or big-endian CDR with alignment relative to the payload start
/// (after the 4-byte encapsulation header).
struct Cdr<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    fn new(data: &'a [u8]) -> Option<Self> {
        let little = match data.get(..2)? {
            [0x00, 0x01] | [0x00, 0x03] => true,
            [0x00, 0x00] | [0x00, 0x02] => false,
            _ => return None,
        };
        Some(Cdr {
            buf: data.get(4..)?,
            pos: 0,
            little,
        })
    }
    fn take(&mut self, n: usize, align: usize) -> Option<&'a [u8]> {
        self.pos = self.pos.div_ceil(align) * align;
        let s = self.buf.get(self.pos..self.pos.checked_add(n)?)?;
        self.pos += n;
        Some(s)
    }
    fn u8(&mut self) -> Option<u8> {
        self.take(1, 1).map(|b| b[0])
    }
    fn u32(&mut self) -> Option<u32> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().ok()?;
        Some(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }
    fn f32(&mut self) -> Option<f32> {
        self.u32().map(f32::from_bits)
    }
    fn f64(&mut self) -> Option<f64> {
        let b: [u8; 8] = self.take(8, 8)?.try_into().ok()?;
        Some(f64::from_bits(if self.little {
            u64::from_le_bytes(b)
        } else {
            u64::from_be_bytes(b)
        }))
    }
    fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n, 1)
    }
    fn string(&mut self) -> Option<String> {
        let b = self.bytes()?;
        let b = b.strip_suffix(&[0]).unwrap_or(b);
        Some(String::from_utf8_lossy(b).into_owned())
    }
    /// `std_msgs/Header`: the stamp in seconds (the frame id is skipped).
    fn header(&mut self) -> Option<f64> {
        let sec = self.u32()? as i32;
        let nanosec = self.u32()?;
        self.string()?;
        Some(sec as f64 + nanosec as f64 * 1e-9)
    }
    /// `std_msgs/MultiArrayLayout`, skipped.
    fn layout(&mut self) -> Option<()> {
        let dims = self.u32()?;
        for _ in 0..dims {
            self.string()?;
            self.u32()?;
            self.u32()?;
        }
        self.u32().map(|_| ())
    }
}

/// The schema names read, for errors.
pub const READABLE: &str = "sensor_msgs/msg/Image, sensor_msgs/msg/CompressedImage, \
std_msgs/msg/Float32MultiArray, std_msgs/msg/Float64MultiArray, geometry_msgs/msg/WrenchStamped";

/// Decodes one CDR message of `schema`; `log_time` (s) times the messages
/// without a header. `at` names the file in errors.
pub fn decode(schema: &str, data: &[u8], log_time: f64, at: &Path) -> Result<(f64, Sample)> {
    let bad = |what: &str| DataError::corrupt(at, format!("{schema} message: {what}"));
    let mut c = Cdr::new(data).ok_or_else(|| bad("not CDR-encoded"))?;
    let short = || bad("ends early");
    match schema {
        "sensor_msgs/msg/Image" | "sensor_msgs/Image" => {
            let t = c.header().ok_or_else(short)?;
            let height = c.u32().ok_or_else(short)? as usize;
            let width = c.u32().ok_or_else(short)? as usize;
            let encoding = c.string().ok_or_else(short)?;
            let big_endian = c.u8().ok_or_else(short)? != 0;
            let step = c.u32().ok_or_else(short)? as usize;
            let px = c.bytes().ok_or_else(short)?;
            let rgb =
                raw_to_rgb(&encoding, big_endian, width, height, step, px).map_err(|e| bad(&e))?;
            Ok((t, Sample::Frame { width, height, rgb }))
        }
        "sensor_msgs/msg/CompressedImage" | "sensor_msgs/CompressedImage" => {
            let t = c.header().ok_or_else(short)?;
            c.string().ok_or_else(short)?;
            let bytes = c.bytes().ok_or_else(short)?;
            let (width, height, rgb) = super::jpeg_io::decode_frame(bytes, at)?;
            Ok((t, Sample::Frame { width, height, rgb }))
        }
        "std_msgs/msg/Float32MultiArray" | "std_msgs/Float32MultiArray" => {
            c.layout().ok_or_else(short)?;
            let n = c.u32().ok_or_else(short)?;
            let v = (0..n).map(|_| c.f32()).collect::<Option<Vec<f32>>>();
            Ok((log_time, Sample::Values(v.ok_or_else(short)?)))
        }
        "std_msgs/msg/Float64MultiArray" | "std_msgs/Float64MultiArray" => {
            c.layout().ok_or_else(short)?;
            let n = c.u32().ok_or_else(short)?;
            let v = (0..n)
                .map(|_| c.f64().map(|x| x as f32))
                .collect::<Option<Vec<f32>>>();
            Ok((log_time, Sample::Values(v.ok_or_else(short)?)))
        }
        "geometry_msgs/msg/WrenchStamped" | "geometry_msgs/WrenchStamped" => {
            let t = c.header().ok_or_else(short)?;
            let v = (0..6)
                .map(|_| c.f64().map(|x| x as f32))
                .collect::<Option<Vec<f32>>>();
            Ok((t, Sample::Values(v.ok_or_else(short)?)))
        }
        other => Err(DataError::corrupt(
            at,
            format!("messages of schema {other:?} are not read (read: {READABLE})"),
        )),
    }
}

/// A raw `sensor_msgs/Image` buffer as RGB.
fn raw_to_rgb(
    encoding: &str,
    big_endian: bool,
    width: usize,
    height: usize,
    step: usize,
    px: &[u8],
) -> std::result::Result<Vec<u8>, String> {
    let (channels, bytes_per) = match encoding {
        "rgb8" | "bgr8" => (3, 1),
        "rgba8" | "bgra8" => (4, 1),
        "mono8" | "8UC1" => (1, 1),
        "mono16" | "16UC1" => (1, 2),
        e => {
            return Err(format!(
                "encoding {e:?} is not read (rgb8, bgr8, rgba8, bgra8, mono8, mono16)"
            ))
        }
    };
    let row = width * channels * bytes_per;
    if step < row || px.len() < step * height.saturating_sub(1) + row {
        return Err(format!(
            "{} bytes do not hold {height} rows of step {step}",
            px.len()
        ));
    }
    let mut rgb = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        let line = &px[y * step..y * step + row];
        for p in line.chunks_exact(channels * bytes_per) {
            match (encoding, bytes_per) {
                ("bgr8" | "bgra8", _) => rgb.extend_from_slice(&[p[2], p[1], p[0]]),
                (_, 2) => {
                    let hi = if big_endian { p[0] } else { p[1] };
                    rgb.extend_from_slice(&[hi, hi, hi]);
                }
                _ if channels == 1 => rgb.extend_from_slice(&[p[0], p[0], p[0]]),
                _ => rgb.extend_from_slice(&p[..3]),
            }
        }
    }
    Ok(rgb)
}

/// Every message of `topic` in an MCAP file: (time s, sample), sorted by time.
pub fn read_topic(path: &Path, topic: &str) -> Result<Vec<(f64, Sample)>> {
    read_topic_with(path, topic, |schema, data, log_time| {
        decode(schema, data, log_time, path)
    })
}

/// The times of `topic`'s messages, sorted, without decoding their samples
/// (the header alone is read), so an import can check a recording before
/// it decodes any frame.
pub fn read_topic_times(path: &Path, topic: &str) -> Result<Vec<f64>> {
    let timed = read_topic_with(path, topic, |schema, data, log_time| {
        Ok((stamp(schema, data, log_time, path)?, ()))
    })?;
    Ok(timed.into_iter().map(|(t, ())| t).collect())
}

/// A message's time: its header stamp, or `log_time` for the arrays.
fn stamp(schema: &str, data: &[u8], log_time: f64, at: &Path) -> Result<f64> {
    let headed = matches!(
        schema,
        "sensor_msgs/msg/Image"
            | "sensor_msgs/Image"
            | "sensor_msgs/msg/CompressedImage"
            | "sensor_msgs/CompressedImage"
            | "geometry_msgs/msg/WrenchStamped"
            | "geometry_msgs/WrenchStamped"
    );
    if !headed {
        // Arrays have no header; any other schema gets decode's error.
        return decode(schema, data, log_time, at).map(|(t, _)| t);
    }
    Cdr::new(data)
        .and_then(|mut c| c.header())
        .ok_or_else(|| DataError::corrupt(at, format!("{schema} message: no readable header")))
}

/// `decode_one(schema, data, log time s)` over the messages of `topic`, sorted by time.
fn read_topic_with<T>(
    path: &Path,
    topic: &str,
    decode_one: impl Fn(&str, &[u8], f64) -> Result<(f64, T)>,
) -> Result<Vec<(f64, T)>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let stream = mcap::MessageStream::new(&bytes)
        .map_err(|e| DataError::corrupt(path, format!("not a readable MCAP file: {e}")))?;
    let mut out = Vec::new();
    let mut topics = std::collections::BTreeSet::new();
    for m in stream {
        let m = m.map_err(|e| DataError::corrupt(path, format!("MCAP record: {e}")))?;
        if m.channel.topic != topic {
            topics.insert(m.channel.topic.clone());
            continue;
        }
        if m.channel.message_encoding != "cdr" {
            return Err(DataError::corrupt(
                path,
                format!(
                    "topic {topic}: message encoding {:?}, not cdr",
                    m.channel.message_encoding
                ),
            ));
        }
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("");
        out.push(decode_one(schema, &m.data, m.log_time as f64 * 1e-9)?);
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    if out.is_empty() {
        let list: Vec<String> = topics.into_iter().collect();
        return Err(DataError::Import {
            path: path.to_path_buf(),
            what: format!("no message on topic {topic} (topics: {})", list.join(", ")),
        });
    }
    Ok(out)
}
