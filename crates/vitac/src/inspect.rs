//! `vitac inspect`: what a dataset folder holds (labels, objects, streams and
//! their rates) and whether it is valid. Errors of single episodes are
//! collected, not fatal, so one broken file does not hide the rest.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use vitac_data::format::EpisodeHeader;
use vitac_data::{DataError, Dataset, Provenance, StreamInfo, StreamKind};

/// One stream name, summarised over the episodes that carry it.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamSummary {
    pub name: String,
    pub kind: StreamKind,
    pub sensor: String,
    /// Native sensor rate, Hz (from `dataset.json`, else the first episode).
    pub rate_hz: f64,
    pub sample_shape: Vec<usize>,
    /// Units and calibration, as recorded (imports; the simulator's arrays).
    pub units: Option<String>,
    pub calibration: Option<String>,
    /// Episodes that carry this stream.
    pub episodes: usize,
    /// Episodes whose metadata for this stream (kind, sensor, rate, shape)
    /// differs from the one reported here.
    pub mismatched: usize,
    pub mean_samples: f64,
    pub min_samples: usize,
    pub max_samples: usize,
    /// Mean over fully loaded episodes of `(samples - 1) / (last - first
    /// timestamp)`; `None` unless the report is `full` (headers hold no timestamps).
    pub mean_effective_rate_hz: Option<f64>,
}

/// Summary of a dataset folder; `Display` prints it as `vitac inspect` does.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectReport {
    pub root: PathBuf,
    pub name: String,
    pub format_version: u32,
    pub provenance: Provenance,
    pub classes: Vec<String>,
    pub tasks: Vec<String>,
    /// Episodes listed in `dataset.json`.
    pub episodes: usize,
    /// Whether every episode was loaded and validated file by file.
    pub full: bool,
    /// Counts per label value; `(none)` counts episodes without the label.
    pub grasp_state: BTreeMap<String, usize>,
    pub outcome: BTreeMap<String, usize>,
    pub object_class: BTreeMap<String, usize>,
    pub hardness: BTreeMap<String, usize>,
    /// Modality -> quality -> count.
    pub quality: BTreeMap<String, BTreeMap<String, usize>>,
    /// Slip steps flagged 1, and all slip steps, over all episodes.
    pub slip_steps: usize,
    pub slip_total_steps: usize,
    /// Counts per object name.
    pub objects: BTreeMap<String, usize>,
    /// Streams in `dataset.json` order, then any others in order of appearance.
    pub streams: Vec<StreamSummary>,
    /// `(episode id, error)` for every episode that failed to read or validate.
    pub errors: Vec<(String, String)>,
}

impl InspectReport {
    /// Fraction of slip steps flagged 1, if any episode has a slip track.
    pub fn slip_fraction(&self) -> Option<f64> {
        (self.slip_total_steps > 0).then(|| self.slip_steps as f64 / self.slip_total_steps as f64)
    }

    /// Number of distinct episodes with an error.
    pub fn invalid_episodes(&self) -> usize {
        let ids: std::collections::BTreeSet<&str> =
            self.errors.iter().map(|(id, _)| id.as_str()).collect();
        ids.len()
    }

    pub fn is_valid(&self) -> bool {
        self.errors.is_empty()
    }
}

/// Per-stream running totals.
struct StreamAcc {
    info: StreamInfo,
    mismatched: usize,
    counts: Vec<usize>,
    rates: Vec<f64>,
}

/// Opens the dataset at `dir` (validating `dataset.json`), reads every
/// episode header, and when `full` loads and validates every episode with
/// all its files. Only a dataset that cannot be opened is an `Err`; episode
/// errors are listed in the report.
pub fn inspect(dir: &Path, full: bool) -> Result<InspectReport, DataError> {
    let ds = Dataset::open(dir)?;
    let info = &ds.info;
    let mut r = InspectReport {
        root: dir.to_path_buf(),
        name: info.name.clone(),
        format_version: info.format_version,
        provenance: info.provenance.clone(),
        classes: info.classes.clone(),
        tasks: info.tasks.clone(),
        episodes: ds.len(),
        full,
        grasp_state: BTreeMap::new(),
        outcome: BTreeMap::new(),
        object_class: BTreeMap::new(),
        hardness: BTreeMap::new(),
        quality: BTreeMap::new(),
        slip_steps: 0,
        slip_total_steps: 0,
        objects: BTreeMap::new(),
        streams: Vec::new(),
        errors: Vec::new(),
    };
    let mut acc: Vec<StreamAcc> = info
        .sensors
        .iter()
        .map(|s| StreamAcc {
            info: s.clone(),
            mismatched: 0,
            counts: Vec::new(),
            rates: Vec::new(),
        })
        .collect();

    for id in &info.episodes {
        let h = match ds.header(id) {
            Ok(h) => h,
            Err(e) => {
                r.errors.push((id.clone(), e.to_string()));
                // The full load would fail on the same meta.json.
                continue;
            }
        };
        count_labels(&mut r, &h);
        for (si, n) in &h.streams {
            let a = match acc.iter().position(|a| a.info.name == si.name) {
                Some(i) => &mut acc[i],
                None => {
                    acc.push(StreamAcc {
                        info: si.clone(),
                        mismatched: 0,
                        counts: Vec::new(),
                        rates: Vec::new(),
                    });
                    let last = acc.len() - 1;
                    &mut acc[last]
                }
            };
            if a.info != *si {
                a.mismatched += 1;
            }
            a.counts.push(*n);
        }
        if full {
            match ds.load(id) {
                Ok(ep) => {
                    for s in &ep.streams {
                        let (Some(a), Some(&t0), Some(&t1)) = (
                            acc.iter_mut().find(|a| a.info.name == s.info.name),
                            s.t.first(),
                            s.t.last(),
                        ) else {
                            continue;
                        };
                        // n samples span n - 1 intervals.
                        if s.len() >= 2 && t1 > t0 {
                            a.rates.push((s.len() - 1) as f64 / (t1 - t0));
                        }
                    }
                }
                Err(e) => r.errors.push((id.clone(), e.to_string())),
            }
        }
    }

    r.streams = acc
        .into_iter()
        .map(|a| {
            let n = a.counts.len();
            StreamSummary {
                mean_samples: if n > 0 {
                    a.counts.iter().sum::<usize>() as f64 / n as f64
                } else {
                    0.0
                },
                min_samples: a.counts.iter().copied().min().unwrap_or(0),
                max_samples: a.counts.iter().copied().max().unwrap_or(0),
                mean_effective_rate_hz: (full && !a.rates.is_empty())
                    .then(|| a.rates.iter().sum::<f64>() / a.rates.len() as f64),
                episodes: n,
                mismatched: a.mismatched,
                name: a.info.name,
                kind: a.info.kind,
                sensor: a.info.sensor,
                rate_hz: a.info.rate_hz,
                sample_shape: a.info.sample_shape,
                units: a.info.units,
                calibration: a.info.calibration,
            }
        })
        .collect();
    Ok(r)
}

fn bump(map: &mut BTreeMap<String, usize>, key: &str) {
    *map.entry(key.to_string()).or_insert(0) += 1;
}

fn count_labels(r: &mut InspectReport, h: &EpisodeHeader) {
    const NONE: &str = "(none)";
    let l = &h.labels;
    bump(&mut r.grasp_state, l.grasp_state.map_or(NONE, |g| g.name()));
    bump(&mut r.outcome, l.outcome.map_or(NONE, |o| o.name()));
    let class = match r.classes.get(h.object.class_id as usize) {
        Some(c) => c.clone(),
        None => format!("#{} (not in dataset.json)", h.object.class_id),
    };
    bump(&mut r.object_class, &class);
    bump(
        &mut r.hardness,
        h.object.hardness.map_or("(none)", |h| h.name()),
    );
    bump(&mut r.objects, &h.object.name);
    for (m, q) in &l.quality {
        bump(r.quality.entry(m.clone()).or_default(), q.name());
    }
    if let Some(track) = &l.slip {
        r.slip_total_steps += track.slip.len();
        r.slip_steps += track.slip.iter().filter(|&&v| v == 1).count();
    }
}

/// `a 2   b 1`.
fn counts(map: &BTreeMap<String, usize>) -> String {
    let parts: Vec<String> = map.iter().map(|(k, v)| format!("{k} {v}")).collect();
    if parts.is_empty() {
        "-".into()
    } else {
        parts.join("   ")
    }
}

/// Left-aligned columns separated by two spaces, each line indented by `indent`.
fn table(rows: &[Vec<String>], indent: &str) -> String {
    let cols = rows.iter().map(|r| r.len()).max().unwrap_or(0);
    let widths: Vec<usize> = (0..cols)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = String::new();
    for row in rows {
        let line: Vec<String> = row
            .iter()
            .zip(&widths)
            .map(|(s, &w)| format!("{s:<w$}"))
            .collect();
        out.push_str(indent);
        out.push_str(line.join("  ").trim_end());
        out.push('\n');
    }
    out
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let p = &self.provenance;
        let mut gen = p.generator.clone();
        if let Some(preset) = &p.preset {
            gen.push_str(&format!(", preset {preset}"));
        }
        if let Some(seed) = p.seed {
            gen.push_str(&format!(", seed {seed}"));
        }
        let mode = if self.full {
            "every file loaded and validated"
        } else {
            "headers only; --full loads and validates every file"
        };
        let mut rows = vec![
            vec!["dataset".into(), self.name.clone()],
            vec!["path".into(), self.root.display().to_string()],
            vec!["format".into(), format!("v{}", self.format_version)],
            vec!["generator".into(), gen],
        ];
        if !p.notes.is_empty() {
            let notes: Vec<String> = p.notes.iter().map(|(k, v)| format!("{k}={v}")).collect();
            rows.push(vec!["notes".into(), notes.join(", ")]);
        }
        rows.push(vec!["classes".into(), self.classes.join(", ")]);
        rows.push(vec!["tasks".into(), self.tasks.join(", ")]);
        rows.push(vec![
            "episodes".into(),
            format!("{} ({mode})", self.episodes),
        ]);
        f.write_str(&table(&rows, ""))?;

        let quality: Vec<String> = self
            .quality
            .iter()
            .map(|(m, q)| format!("{m}: {}", counts(q)))
            .collect();
        let slip = match self.slip_fraction() {
            Some(x) => format!(
                "{:.1}% of {} steps ({} slipping)",
                100.0 * x,
                self.slip_total_steps,
                self.slip_steps
            ),
            None => "-".into(),
        };
        let labels = vec![
            vec!["grasp_state".into(), counts(&self.grasp_state)],
            vec!["outcome".into(), counts(&self.outcome)],
            vec!["class".into(), counts(&self.object_class)],
            vec!["hardness".into(), counts(&self.hardness)],
            vec![
                "quality".into(),
                if quality.is_empty() {
                    "-".into()
                } else {
                    quality.join(" | ")
                },
            ],
            vec!["slip".into(), slip],
            vec!["objects".into(), counts(&self.objects)],
        ];
        writeln!(f, "\nlabels")?;
        f.write_str(&table(&labels, "  "))?;

        writeln!(f, "\nstreams")?;
        let mut rows = vec![[
            "name",
            "kind",
            "sensor",
            "rate Hz",
            "sample",
            "episodes",
            "samples mean",
            "min",
            "max",
            "effective Hz",
        ]
        .map(String::from)
        .to_vec()];
        for s in &self.streams {
            let mut eps = format!("{}/{}", s.episodes, self.episodes);
            if s.mismatched > 0 {
                eps.push_str(&format!(" ({} differ)", s.mismatched));
            }
            rows.push(vec![
                s.name.clone(),
                s.kind.name().into(),
                s.sensor.clone(),
                format!("{}", s.rate_hz),
                format!("{:?}", s.sample_shape),
                eps,
                format!("{:.1}", s.mean_samples),
                s.min_samples.to_string(),
                s.max_samples.to_string(),
                s.mean_effective_rate_hz
                    .map_or("-".into(), |r| format!("{r:.2}")),
            ]);
        }
        f.write_str(&table(&rows, "  "))?;
        let described: Vec<&StreamSummary> = self
            .streams
            .iter()
            .filter(|s| s.units.is_some() || s.calibration.is_some())
            .collect();
        if !described.is_empty() {
            writeln!(f, "units")?;
            for s in described {
                let mut line = format!("  {}: {}", s.name, s.units.as_deref().unwrap_or("-"));
                if let Some(c) = &s.calibration {
                    line.push_str(&format!("   calibration: {c}"));
                }
                writeln!(f, "{line}")?;
            }
        }

        writeln!(f)?;
        if self.is_valid() {
            writeln!(f, "valid: {} episodes", self.episodes)
        } else {
            writeln!(
                f,
                "INVALID: {} of {} episodes",
                self.invalid_episodes(),
                self.episodes
            )?;
            for (id, e) in &self.errors {
                writeln!(f, "  {id}: {e}")?;
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sheet::tests::synthetic_episode;
    use vitac_data::*;

    /// Three episodes; ep1's fourth camera frame is overwritten with junk.
    fn broken_dataset(root: &Path) {
        let w = DatasetWriter::create(root).expect("create");
        let mut eps = vec![
            synthetic_episode("ep0"),
            synthetic_episode("ep1"),
            synthetic_episode("ep2"),
        ];
        eps[0].labels.grasp_state = Some(GraspState::Safe);
        eps[0].labels.outcome = Some(Outcome::Success);
        eps[2].labels.grasp_state = Some(GraspState::OverForce);
        eps[2].labels.outcome = None;
        eps[2].object.name = "plum".into();
        eps[2].object.class_id = 0;
        eps[2].object.hardness = Some(Hardness::Hard);
        // ep2's gripper stream holds only its first 10 samples.
        let g = &mut eps[2].streams[3];
        g.t.truncate(10);
        if let StreamData::Array(v) = &mut g.data {
            v.truncate(20);
        }
        for ep in &eps {
            w.write_episode(ep, 2).expect("write");
        }
        let info = DatasetInfo {
            format_version: FORMAT_VERSION,
            name: "tiny".into(),
            classes: vec!["plum".into(), "apple".into()],
            sensors: eps[0].streams.iter().map(|s| s.info.clone()).collect(),
            tasks: vec!["grasp_state".into(), "slip".into()],
            episodes: eps.iter().map(|e| e.id.clone()).collect(),
            provenance: Provenance {
                generator: "test".into(),
                preset: None,
                seed: Some(7),
                notes: Default::default(),
            },
        };
        w.finish(&info).expect("finish");
        let frame = root.join("episodes/ep1/camera/000003.png");
        std::fs::write(&frame, b"not a png").expect("corrupt");
    }

    #[test]
    fn full_inspect_lists_exactly_the_corrupt_episode() {
        let dir = tempfile::tempdir().expect("tempdir");
        broken_dataset(dir.path());
        let r = inspect(dir.path(), true).expect("opens");
        assert_eq!(r.episodes, 3);
        assert_eq!(r.errors.len(), 1, "{:?}", r.errors);
        assert_eq!(r.errors[0].0, "ep1");
        assert!(r.errors[0].1.contains("000003.png"), "{}", r.errors[0].1);
        assert_eq!(r.invalid_episodes(), 1);
        let text = r.to_string();
        assert!(text.contains("INVALID: 1 of 3 episodes"), "{text}");
        assert!(text.contains("  ep1: "), "{text}");

        let m = |pairs: &[(&str, usize)]| -> BTreeMap<String, usize> {
            pairs.iter().map(|&(k, v)| (k.to_string(), v)).collect()
        };
        assert_eq!(
            r.grasp_state,
            m(&[("over_force", 1), ("safe", 1), ("slip", 1)])
        );
        assert_eq!(
            r.outcome,
            m(&[("(none)", 1), ("failure", 1), ("success", 1)])
        );
        assert_eq!(r.object_class, m(&[("apple", 2), ("plum", 1)]));
        assert_eq!(r.objects, m(&[("apple", 2), ("plum", 1)]));
        assert_eq!(r.hardness, m(&[("hard", 1), ("medium", 2)]));
        assert_eq!(r.quality["vision"], m(&[("good", 3)]));
        assert_eq!((r.slip_steps, r.slip_total_steps), (6, 30));
        assert!((r.slip_fraction().unwrap_or(0.0) - 0.2).abs() < 1e-12);

        let names: Vec<&str> = r.streams.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["camera", "gelsight", "taxel", "gripper"]);
        let cam = &r.streams[0];
        assert_eq!(
            (cam.kind, cam.sample_shape.as_slice()),
            (StreamKind::Rgb, &[48, 64, 3][..])
        );
        assert_eq!(
            (cam.min_samples, cam.max_samples, cam.episodes),
            (10, 10, 3)
        );
        // 10 frames 0.1 s apart, from the two episodes that loaded.
        let rate = cam.mean_effective_rate_hz.unwrap_or(0.0);
        assert!((rate - 10.0).abs() < 1e-9, "{rate}");
        let grip = &r.streams[3];
        assert_eq!((grip.min_samples, grip.max_samples), (10, 20));
        assert!((grip.mean_samples - 50.0 / 3.0).abs() < 1e-9);
        assert_eq!(grip.mismatched, 0);
    }

    #[test]
    fn header_inspect_does_not_open_frames() {
        let dir = tempfile::tempdir().expect("tempdir");
        broken_dataset(dir.path());
        let r = inspect(dir.path(), false).expect("opens");
        assert!(r.is_valid(), "{:?}", r.errors);
        assert!(r.streams.iter().all(|s| s.mean_effective_rate_hz.is_none()));
        let text = r.to_string();
        assert!(text.trim_end().ends_with("valid: 3 episodes"), "{text}");
        assert!(inspect(&dir.path().join("missing"), false).is_err());
    }
}
