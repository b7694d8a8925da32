//! From a preset, a seed and an index to an [`Episode`]: sample the hidden
//! physics, run the grasp, render every sensor from the same states.
//!
//! Each episode's random stream is derived from (seed, index) alone, and
//! each sensor forks its own stream from it, so an episode's bytes do not
//! depend on thread count, on the other episodes, or on which sensors are on.

use std::collections::BTreeMap;

use vitac_data::rng::Rng;
use vitac_data::*;

use crate::grasp::{self, Body, GraspPlan, Hidden, State};
use crate::objects::ObjectSpec;
use crate::presets::{ForceSampling, Hand, Preset};
use crate::sensors::camera::{CameraScene, Look, Occlusion};
use crate::sensors::force_array::{self, T_APPROACH, T_HOLD, T_RELEASE, T_SQUEEZE};
use crate::sensors::tactile::TactileScene;
use crate::sensors::taxel::TaxelScene;
use crate::sensors::{sample_times, NoiseTable};

/// Physics step, s.
pub const DT: f64 = 2e-3;

/// Episode id for an index.
pub fn episode_id(index: usize) -> String {
    format!("ep{index:05}")
}

fn pick<T: Copy>(rng: &mut Rng, probs: &[f64; 3], values: [T; 3]) -> T {
    let u = rng.uniform() * probs.iter().sum::<f64>();
    if u < probs[0] {
        values[0]
    } else if u < probs[0] + probs[1] {
        values[1]
    } else {
        values[2]
    }
}

/// Path tag of an episode's look stream.
const LOOK_STREAM: u64 = 0x100C;

/// A catalogue entry and how this specimen of it looks.
struct Specimen<'a> {
    spec: &'a ObjectSpec,
    look: Look,
}

/// Which frames of its image streams an episode is rendered with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Frames {
    /// Every frame the sensors record.
    #[default]
    All,
    /// Only the frames a clip inside this phase window can reach
    /// ([`reachable_range`](vitac_data::prep::reachable_range)): the
    /// recording as a camera started just before the window and stopped just
    /// after it would give it. Every frame kept, and every other stream and
    /// draw of the episode, is byte-identical to [`Frames::All`]'s; the
    /// frames left out are those the GelSight and camera renders would spend
    /// most of an online epoch's simulation on.
    Within(vitac_data::prep::Window),
}

impl Frames {
    /// The indices of `times` (one image stream's) to render.
    fn kept(self, times: &[f64], phases: &[PhaseMarker]) -> std::ops::Range<usize> {
        let span = match self {
            Frames::All => None,
            Frames::Within(w) => vitac_data::prep::phase_window(phases, w),
        };
        match span {
            Some(span) => vitac_data::prep::reachable_range(times, span),
            None => 0..times.len(),
        }
    }
}

/// Simulates episode `index` of `preset` with `seed`.
pub fn episode(preset: &Preset, seed: u64, index: usize) -> Episode {
    episode_with(preset, seed, index, Frames::All)
}

/// [`episode`], its image streams rendered over `frames` only.
pub fn episode_with(preset: &Preset, seed: u64, index: usize, frames: Frames) -> Episode {
    let mut rng = Rng::stream(seed, &[index as u64]);
    let class_id = index % preset.objects.len();
    let spec = &preset.objects[class_id];
    let cal = &preset.calibration[class_id];
    let occlusion = pick(
        &mut rng,
        &preset.occlusion,
        [Occlusion::None, Occlusion::Third, Occlusion::TwoThirds],
    );
    let tactile_quality = pick(
        &mut rng,
        &preset.tactile_quality,
        [Quality::Good, Quality::Medium, Quality::Poor],
    );
    let mut quality = BTreeMap::new();
    quality.insert(
        "vision".to_string(),
        [Quality::Good, Quality::Medium, Quality::Poor][occlusion as usize],
    );
    quality.insert("tactile".to_string(), tactile_quality);
    let hidden = Hidden::sample(
        spec,
        cal,
        &preset.variation,
        preset.lift_accel,
        preset.shake_accel,
        &mut rng,
    );
    let object = ObjectInfo {
        name: spec.name.to_string(),
        class_id: class_id as u32,
        material: spec.material.to_string(),
        hardness: Some(spec.hardness),
        shape: spec.shape.name().to_string(),
    };
    let mut hidden_map = hidden.to_map();
    // The look has a stream of its own, so adding it left every other draw
    // of the episode as it was.
    let look = Look::sample(
        spec,
        &hidden,
        &preset.variation,
        &mut Rng::stream(seed, &[index as u64, LOOK_STREAM]),
    );
    hidden_map.insert("ripeness".into(), look.ripeness);
    hidden_map.insert("gloss".into(), look.gloss);
    let specimen = Specimen { spec, look };
    match preset.hand {
        Hand::ThreeFinger => three_finger_episode(
            preset,
            &specimen,
            &hidden,
            object,
            quality,
            occlusion,
            tactile_quality,
            &mut rng,
            index,
            hidden_map,
            frames,
        ),
        Hand::ParallelJaw => {
            let force = match preset.force {
                ForceSampling::CalibratedIntegers => {
                    rng.int(cal.force_range.0 as i64, cal.force_range.1 as i64) as f64
                }
                ForceSampling::AroundFmin(lo, hi) => {
                    (rng.range(lo, hi) * cal.f_min * 10.0).round() / 10.0
                }
            };
            let width = preset.width_mm.map(|(below, above)| {
                let d = spec.shape.grasp_width() * 1e3;
                (rng.range(d - below, d - above)).round() / 1e3
            });
            let mut plan = GraspPlan::fruit(force);
            plan.exploration = preset.exploration;
            plan.width = width;
            plan.shake = rng.chance(preset.shake_prob);
            if !plan.shake {
                hidden_map.insert("shake_accel".into(), 0.0);
            }
            let body = Body::new(spec, &hidden);
            let traj = grasp::simulate(&body, &hidden, &plan, &preset.pad(), DT);
            hidden_map.insert("peak_pressure_pa".into(), traj.peak_pressure);
            hidden_map.insert("max_slide_m".into(), traj.max_drop);
            hidden_map.insert("max_rotation_rad".into(), traj.max_rotation);
            hidden_map.insert("grasp_load_n".into(), traj.grasp_load);
            let streams = render_parallel_jaw(
                preset,
                &specimen,
                &Take {
                    body: &body,
                    traj: &traj,
                    plan: &plan,
                    occlusion,
                    frames,
                },
                &mut rng,
            );
            let tasks = &preset.tasks;
            let slip = preset.slip_rate.map(|rate| {
                let end = plan.duration();
                let n = (end * rate).floor() as usize;
                let t: Vec<f64> = (0..n).map(|k| k as f64 / rate).collect();
                let slip = t.iter().map(|&t| traj.at(t).slipping as u8).collect();
                SlipTrack { t, slip }
            });
            Episode {
                id: episode_id(index),
                object,
                force: ForceParams {
                    force_threshold_n: Some(force),
                    gripper_width_mm: width.map(|w| w * 1e3),
                },
                labels: Labels {
                    grasp_state: tasks.contains(&"grasp_state").then(|| traj.grasp_state()),
                    outcome: Some(traj.outcome()),
                    slip,
                    quality,
                },
                phases: traj.phases.clone(),
                streams,
                hidden: hidden_map,
            }
        }
    }
}

/// One take of a parallel-jaw grasp: what happened, and which frames of it
/// the image sensors render.
struct Take<'a> {
    body: &'a Body,
    traj: &'a grasp::Trajectory,
    plan: &'a GraspPlan,
    occlusion: Occlusion,
    frames: Frames,
}

fn render_parallel_jaw(
    preset: &Preset,
    specimen: &Specimen,
    take: &Take,
    rng: &mut Rng,
) -> Vec<Stream> {
    let Take {
        body,
        traj,
        plan,
        occlusion,
        frames,
    } = *take;
    let end = plan.duration();
    let mut streams = Vec::new();
    let tactile_clock = preset
        .tactile
        .as_ref()
        .map(|(cfg, _)| rng.range(0.0, 1.0 / cfg.rate_hz));
    let camera_clock = rng.range(0.0, 1.0);
    if let Some((cfg, rec)) = &preset.camera {
        let mut srng = rng.fork(1);
        let (rate, offset) = match (preset.aligned, &preset.tactile, tactile_clock) {
            (true, Some((t, _)), Some(off)) => (t.rate_hz, off),
            _ => (cfg.rate_hz, camera_clock / cfg.rate_hz),
        };
        let times = sample_times(rate, offset, rec, &traj.phases, end);
        let scene = CameraScene::new(
            cfg,
            specimen.spec,
            &specimen.look,
            body.shape,
            occlusion,
            false,
            &mut srng,
        );
        let noise = NoiseTable::new(&mut srng);
        streams.push(image_stream(
            "camera",
            StreamKind::Rgb,
            "rgb-camera",
            rate,
            (cfg.width, cfg.height),
            Kept::new(times, frames, &traj.phases),
            |k, t, out| scene.render(traj.at(t), &mut noise.frame(k as u64), out),
        ));
    }
    if let (Some((cfg, rec)), Some(offset)) = (&preset.tactile, tactile_clock) {
        let mut srng = rng.fork(2);
        let times = sample_times(cfg.rate_hz, offset, rec, &traj.phases, end);
        let scene = TactileScene::new(cfg, &specimen.spec.texture, body.surface.radii, &mut srng);
        let noise = NoiseTable::new(&mut srng);
        streams.push(image_stream(
            "tactile",
            StreamKind::TactileImage,
            cfg.sensor,
            cfg.rate_hz,
            (cfg.width, cfg.height),
            Kept::new(times, frames, &traj.phases),
            |k, t, out| scene.render(traj.at(t), &mut noise.frame(k as u64), out),
        ));
    }
    if let Some((cfg, rec)) = &preset.taxel {
        for (side, name) in ["taxel_left", "taxel_right"].iter().enumerate() {
            let mut srng = rng.fork(3 + side as u64);
            let offset = srng.range(0.0, 1.0 / cfg.rate_hz);
            let times = sample_times(cfg.rate_hz, offset, rec, &traj.phases, end);
            let scene = TaxelScene::new(cfg, &mut srng);
            let mut values = Vec::with_capacity(times.len() * cfg.grid * cfg.grid * 3);
            for &t in &times {
                let s = traj.at(t);
                let speed = slip_speed(traj, t);
                scene.sample(s, speed, &mut srng, &mut values);
            }
            streams.push(Stream {
                info: StreamInfo {
                    name: name.to_string(),
                    kind: StreamKind::Taxel,
                    sensor: "xela-4x4".into(),
                    rate_hz: cfg.rate_hz,
                    sample_shape: vec![cfg.grid * cfg.grid, 3],
                    units: Some("N".into()),
                    calibration: None,
                },
                t: times,
                data: StreamData::Array(values),
            });
        }
    }
    if let Some((rate, rec)) = &preset.gripper {
        let mut srng = rng.fork(6);
        let times = sample_times(*rate, srng.range(0.0, 1.0 / rate), rec, &traj.phases, end);
        let mut values = Vec::with_capacity(times.len() * 2);
        for &t in &times {
            let s = traj.at(t);
            let phase = traj
                .phases
                .iter()
                .rev()
                .find(|p| t >= p.start)
                .map(|p| p.phase)
                .unwrap_or(Phase::BeforeGrasp);
            let commanded = match phase {
                Phase::BeforeGrasp => 0.0,
                Phase::Pinch | Phase::Slide => plan.explore_force,
                _ => plan.force_threshold,
            };
            values.push(commanded as f32);
            values.push((s.finger_gap * 1e3 + srng.gauss(0.0, 0.02)) as f32);
        }
        streams.push(Stream {
            info: StreamInfo {
                name: "gripper".into(),
                kind: StreamKind::Gripper,
                sensor: "parallel-jaw".into(),
                rate_hz: *rate,
                sample_shape: vec![2],
                units: Some("N, mm".into()),
                calibration: None,
            },
            t: times,
            data: StreamData::Array(values),
        });
    }
    streams
}

/// A stream's sample times and the range of them that is rendered.
struct Kept {
    times: Vec<f64>,
    range: std::ops::Range<usize>,
}

impl Kept {
    fn new(times: Vec<f64>, frames: Frames, phases: &[PhaseMarker]) -> Self {
        let range = frames.kept(&times, phases);
        Kept { times, range }
    }
}

/// An image stream with one frame rendered per kept time by
/// `render(index, time, frame)`; the index is the frame's among all the
/// stream's times, so a frame's noise does not depend on which are kept.
fn image_stream(
    name: &str,
    kind: StreamKind,
    sensor: &str,
    rate_hz: f64,
    (w, h): (usize, usize),
    kept: Kept,
    mut render: impl FnMut(usize, f64, &mut [u8]),
) -> Stream {
    let n = w * h * 3;
    let times = kept.times[kept.range.clone()].to_vec();
    let mut px = vec![0u8; n * times.len()];
    for ((k, &t), out) in kept.range.zip(&times).zip(px.chunks_exact_mut(n)) {
        render(k, t, out);
    }
    Stream {
        info: StreamInfo {
            name: name.into(),
            kind,
            sensor: sensor.into(),
            rate_hz,
            sample_shape: vec![h, w, 3],
            units: None,
            calibration: None,
        },
        t: times,
        data: StreamData::Frames(px),
    }
}

/// Object speed relative to the fingers around time `t`, m/s.
fn slip_speed(traj: &grasp::Trajectory, t: f64) -> f64 {
    let a = traj.at(t - traj.dt);
    let b = traj.at(t);
    ((b.drop - a.drop) / traj.dt).max(0.0)
}

#[allow(clippy::too_many_arguments)]
fn three_finger_episode(
    preset: &Preset,
    specimen: &Specimen,
    hidden: &Hidden,
    object: ObjectInfo,
    quality: BTreeMap<String, Quality>,
    occlusion: Occlusion,
    tactile_quality: Quality,
    rng: &mut Rng,
    index: usize,
    hidden_map: BTreeMap<String, f64>,
    frames: Frames,
) -> Episode {
    let spec = specimen.spec;
    let shape = spec.shape.scaled(hidden.size_scale);
    let phases = vec![
        PhaseMarker {
            phase: Phase::BeforeGrasp,
            start: 0.0,
            end: T_APPROACH,
        },
        PhaseMarker {
            phase: Phase::Grasp,
            start: T_APPROACH,
            end: T_APPROACH + T_SQUEEZE,
        },
        PhaseMarker {
            phase: Phase::Hold,
            start: T_APPROACH + T_SQUEEZE,
            end: T_APPROACH + T_SQUEEZE + T_HOLD + T_RELEASE,
        },
    ];
    let mut streams = Vec::new();
    if let Some(cfg) = &preset.force_array {
        let mut srng = rng.fork(7);
        // Foams creep under load; rubber a little; hard plastic not at all.
        let creep = [0.25, 0.08, 0.01][spec.hardness.index()];
        let (t, v) = force_array::squeeze(
            cfg,
            &shape,
            hidden.modulus,
            creep,
            tactile_quality,
            &mut srng,
        );
        streams.push(Stream {
            info: StreamInfo {
                name: "force_array".into(),
                kind: StreamKind::ForceArray,
                sensor: "fsr-10".into(),
                rate_hz: cfg.rate_hz,
                sample_shape: vec![force_array::SENSORS],
                units: Some("V".into()),
                calibration: None,
            },
            t,
            data: StreamData::Array(v),
        });
    }
    if let Some((cfg, rec)) = &preset.camera {
        let mut srng = rng.fork(1);
        let times = sample_times(
            cfg.rate_hz,
            srng.range(0.0, 1.0 / cfg.rate_hz),
            rec,
            &phases,
            phases[2].end,
        );
        let scene = CameraScene::new(cfg, spec, &specimen.look, shape, occlusion, true, &mut srng);
        let noise = NoiseTable::new(&mut srng);
        let held = State {
            finger_gap: shape.grasp_width(),
            finger_z: 0.02,
            load: 1.0,
            ..State::default()
        };
        let camera = image_stream(
            "camera",
            StreamKind::Rgb,
            "rgb-camera",
            cfg.rate_hz,
            (cfg.width, cfg.height),
            Kept::new(times, frames, &phases),
            |k, _, out| scene.render(&held, &mut noise.frame(k as u64), out),
        );
        streams.insert(0, camera);
    }
    Episode {
        id: episode_id(index),
        object,
        force: ForceParams {
            force_threshold_n: preset.force_array.as_ref().map(|c| c.target_force),
            gripper_width_mm: None,
        },
        labels: Labels {
            grasp_state: None,
            outcome: None,
            slip: None,
            quality,
        },
        phases,
        streams,
        hidden: hidden_map,
    }
}
