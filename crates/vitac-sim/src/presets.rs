//! Named presets, each mirroring a published setup. `vitac simulate --preset
//! NAME` takes these names.
//!
//! | preset | mirrors | streams | labels |
//! |---|---|---|---|
//! | `fruit-grasp` | STR-CMFNet's fruit grasping (5 fruits, parallel jaw, pinch + slide exploration) | camera 160x120 @60 Hz, GelSight 200x150 @30 Hz, gripper @100 Hz | grasp state (slip/safe/over-force), outcome, slip per step |
//! | `fruit-grasp-extended` | its extended set (8 fruits), gripper width varies | camera, DIGIT 200x150 @30 Hz, gripper | as above, width in the force parameters |
//! | `slip-taxel` | GVT-Transformer's unaligned visual + taxel slip data | camera 128x96 @30 Hz, 2 x XELA 4x4x3 @100 Hz (own clocks), gripper | slip per step, outcome |
//! | `slip-gelsight` | aligned camera + GelSight slip sequences (CNN+LSTM baseline) | camera 160x120 and GelSight on one 30 Hz clock | slip per step, outcome |
//! | `grasp-outcome` | VTFSA / "feeling of success": images before and during the grasp | camera + GelSight key frames (before, during), two 4x4x3 taxel arrays through the closing | outcome success/failure; 24 daily objects for held-out splits |
//! | `material` | VTN's recognition set: 27 objects on a three-finger hand | camera 160x120 key frame, 10 FSR sensors @50 Hz | object class, hardness, per-modality quality |
//! | `bottle` | water bottles at three fill levels under occlusion | camera, GelSight, gripper | grasp state, outcome, slip, fill level as class, vision quality |
//!
//! Recorded frames: a preset records the samples its models use (the
//! exploration at a stride, or key frames), which keeps a 600-episode
//! `fruit-grasp` dataset under 500 MB (about 800 kB per episode).
//!
//! Class balance and the non-sensor bar, measured (2-core machine, seeds as
//! given; reproduce with `vitac quickstart` and the `presets` tests):
//! - `fruit-grasp`: slip 32 % / safe 34 % / over-force 34 % (600 episodes,
//!   seed 0). Held-out accuracy of logistic regression on the force
//!   parameters + object id: 63 % (2000 episodes, 30 % held out, seed 11;
//!   56 % on the quick start's 151 test episodes), majority class 34 %; the
//!   same model given the friction, size and stiffness the exploration
//!   reveals: 89 %. The test holds the force + object figure at or below 72 %.
//! - `fruit-grasp-extended`: slip 39 % / safe 30 % / over-force 31 % (240
//!   episodes, seed 3); widths that stop the fingers short of the threshold
//!   end in slip.
//! - `bottle`: slip 23 % / safe 36 % / over-force 41 % (120 episodes, seed 3).
//! - `grasp-outcome`: success 51 % / failure 49 % (240 episodes, seed 3).
//! - `slip-taxel`: 2.5 % of 100 Hz steps slipping, outcome success 54 %.

use vitac_data::Phase;

use crate::contact::Pad;
use crate::grasp::{Calibration, Variation};
use crate::objects::{self, ObjectSpec};
use crate::sensors::camera::CameraConfig;
use crate::sensors::force_array::ForceArrayConfig;
use crate::sensors::tactile::TactileConfig;
use crate::sensors::taxel::TaxelConfig;
use crate::sensors::Record;

/// The hand the setup uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hand {
    ParallelJaw,
    ThreeFinger,
}

/// How the commanded force threshold is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ForceSampling {
    /// Integers over each object's calibrated range (the fruit datasets).
    CalibratedIntegers,
    /// Uniform over [lo, hi] times each object's nominal F_min, 0.1 N steps.
    AroundFmin(f64, f64),
}

/// A simulator preset.
#[derive(Debug, Clone)]
pub struct Preset {
    pub name: &'static str,
    pub summary: &'static str,
    pub objects: Vec<ObjectSpec>,
    pub hand: Hand,
    pub camera: Option<(CameraConfig, Vec<Record>)>,
    pub tactile: Option<(TactileConfig, Vec<Record>)>,
    /// Taxel sensors, one per finger.
    pub taxel: Option<(TaxelConfig, Vec<Record>)>,
    pub force_array: Option<ForceArrayConfig>,
    /// Gripper state stream rate and recording.
    pub gripper: Option<(f64, Vec<Record>)>,
    /// Camera sampled on the tactile sensor's clock (same rate and times).
    pub aligned: bool,
    pub exploration: bool,
    pub shake_prob: f64,
    /// Nominal peak lift and shake accelerations, m/s^2.
    pub lift_accel: f64,
    pub shake_accel: f64,
    pub variation: Variation,
    pub force: ForceSampling,
    /// Gripper width drawn in [D - below, D - above] mm (D: nominal object width), whole mm.
    pub width_mm: Option<(f64, f64)>,
    /// Probabilities of no, 1/3 and 2/3 occlusion.
    pub occlusion: [f64; 3],
    /// Probabilities of good, medium, poor tactile quality (noise level).
    pub tactile_quality: [f64; 3],
    /// Rate of the per-step slip label, Hz (None: no slip track).
    pub slip_rate: Option<f64>,
    pub tasks: Vec<&'static str>,
    /// Per-object calibration, same order as `objects`.
    pub calibration: Vec<Calibration>,
}

/// Names accepted on the command line.
pub const NAMES: [&str; 7] = [
    "fruit-grasp",
    "fruit-grasp-extended",
    "slip-taxel",
    "slip-gelsight",
    "grasp-outcome",
    "material",
    "bottle",
];

/// Unknown preset name.
#[derive(Debug, thiserror::Error)]
#[error("unknown preset {0:?}; known presets: {known}", known = NAMES.join(", "))]
pub struct UnknownPreset(pub String);

impl Preset {
    pub fn by_name(name: &str) -> Result<Preset, UnknownPreset> {
        let p = match name {
            "fruit-grasp" => fruit_grasp(false),
            "fruit-grasp-extended" => fruit_grasp(true),
            "slip-taxel" => slip_taxel(),
            "slip-gelsight" => slip_gelsight(),
            "grasp-outcome" => grasp_outcome(),
            "material" => material(),
            "bottle" => bottle(),
            other => return Err(UnknownPreset(other.to_string())),
        };
        Ok(p.calibrated())
    }

    /// The pad whose contact decides the labels.
    pub fn pad(&self) -> Pad {
        match (&self.tactile, &self.taxel) {
            (Some((t, _)), _) => t.pad,
            (None, Some((x, _))) => x.pad,
            _ => Pad::gelsight(),
        }
    }

    /// Nominal peak acceleration the calibration assumes, m/s^2.
    pub fn nominal_peak_accel(&self) -> f64 {
        (1.0 - self.shake_prob) * self.lift_accel
            + self.shake_prob * self.lift_accel.max(self.shake_accel)
    }

    fn calibrated(mut self) -> Self {
        let pad = self.pad();
        let a = self.nominal_peak_accel();
        self.calibration = self
            .objects
            .iter()
            .map(|o| Calibration::new(o, &pad, a, &self.variation))
            .collect();
        self
    }

    pub fn class_names(&self) -> Vec<String> {
        self.objects.iter().map(|o| o.name.to_string()).collect()
    }
}

fn exploration_records(stride: usize, lift_stride: usize) -> Vec<Record> {
    vec![
        Record::Phases {
            from: Phase::Pinch,
            to: Phase::Slide,
            stride,
        },
        Record::Phases {
            from: Phase::Lift,
            to: Phase::Shake,
            stride: lift_stride,
        },
    ]
}

fn base(name: &'static str, summary: &'static str, objects: Vec<ObjectSpec>) -> Preset {
    Preset {
        name,
        summary,
        objects,
        hand: Hand::ParallelJaw,
        camera: None,
        tactile: None,
        taxel: None,
        force_array: None,
        gripper: Some((
            100.0,
            vec![Record::Phases {
                from: Phase::BeforeGrasp,
                to: Phase::Shake,
                stride: 1,
            }],
        )),
        aligned: false,
        exploration: false,
        shake_prob: 0.5,
        lift_accel: 4.0,
        shake_accel: 6.0,
        variation: Variation::fruit(),
        force: ForceSampling::CalibratedIntegers,
        width_mm: None,
        occlusion: [1.0, 0.0, 0.0],
        tactile_quality: [1.0, 0.0, 0.0],
        slip_rate: Some(100.0),
        tasks: vec![],
        calibration: vec![],
    }
}

/// STR-CMFNet's fruit grasping: 5 fruits, camera + GelSight, pinch and slide
/// before the grasp; the 3-class label is what the lift does at the commanded force.
/// Camera and GelSight are recorded at 4 Hz over the exploration (8 frames
/// each: 4 pinch, 4 slide, the clip STR-CMFNet reads) and at 1.5 Hz over
/// lift and hold (3 frames each, for the `through-lift` contrast and checks).
pub fn fruit_grasp(extended: bool) -> Preset {
    let fruits = objects::fruits();
    let objects = if extended {
        fruits
    } else {
        fruits.into_iter().take(5).collect()
    };
    let mut p = base(
        if extended {
            "fruit-grasp-extended"
        } else {
            "fruit-grasp"
        },
        if extended {
            "8 fruits, camera + DIGIT, gripper width varies; slip / safe / over-force"
        } else {
            "5 fruits, camera + GelSight, pinch and slide then grasp; slip / safe / over-force"
        },
        objects,
    );
    p.exploration = true;
    p.camera = Some((CameraConfig::default_160(), exploration_records(15, 40)));
    let tactile = if extended {
        TactileConfig::digit()
    } else {
        TactileConfig::gelsight()
    };
    p.tactile = Some((tactile, exploration_records(8, 20)));
    if extended {
        p.width_mm = Some((8.0, 2.0));
    }
    p.tasks = vec!["grasp_state", "outcome", "slip"];
    p
}

/// Unaligned visual and taxel sequences for slip detection at the current moment.
pub fn slip_taxel() -> Preset {
    let mut objs: Vec<ObjectSpec> = objects::fruits().into_iter().take(5).collect();
    objs.extend(objects::daily_objects().into_iter().take(10));
    let mut p = base(
        "slip-taxel",
        "15 objects, camera + two 4x4x3 taxel arrays on their own clocks; slip flag per step",
        objs,
    );
    p.camera = Some((
        CameraConfig {
            width: 128,
            height: 96,
            rate_hz: 30.0,
            ..CameraConfig::default_160()
        },
        vec![Record::Phases {
            from: Phase::Lift,
            to: Phase::Shake,
            stride: 2,
        }],
    ));
    p.taxel = Some((
        TaxelConfig::xela_4x4(),
        vec![Record::Phases {
            from: Phase::Grasp,
            to: Phase::Shake,
            stride: 1,
        }],
    ));
    p.force = ForceSampling::AroundFmin(0.5, 1.6);
    p.variation.com_offset = 0.2;
    p.tasks = vec!["slip", "outcome"];
    p
}

/// Camera and GelSight on one clock, for sequence models of slip.
pub fn slip_gelsight() -> Preset {
    let mut objs: Vec<ObjectSpec> = objects::fruits().into_iter().take(5).collect();
    objs.extend(objects::daily_objects().into_iter().take(10));
    let mut p = base(
        "slip-gelsight",
        "15 objects, camera + GelSight aligned at 30 Hz over lift and hold; slip flag per step",
        objs,
    );
    let rec = vec![Record::Phases {
        from: Phase::Lift,
        to: Phase::Shake,
        stride: 3,
    }];
    p.camera = Some((
        CameraConfig {
            rate_hz: 30.0,
            ..CameraConfig::default_160()
        },
        rec.clone(),
    ));
    p.tactile = Some((TactileConfig::gelsight(), rec));
    p.aligned = true;
    p.force = ForceSampling::AroundFmin(0.5, 1.6);
    p.variation.com_offset = 0.2;
    p.tasks = vec!["slip", "outcome"];
    p
}

/// Grasp outcome from camera and GelSight images before and during the grasp.
pub fn grasp_outcome() -> Preset {
    let mut p = base("grasp-outcome", "24 daily objects, camera + GelSight key frames before and during the grasp, taxels through the closing; success / failure", objects::daily_objects());
    let keys = vec![Record::Key(vec![
        (Phase::BeforeGrasp, 0.5),
        (Phase::Grasp, 0.95),
    ])];
    p.camera = Some((CameraConfig::default_160(), keys.clone()));
    p.tactile = Some((TactileConfig::gelsight(), keys));
    // VTFSA's D1 input: the taxel readings of the approach and the closing
    // (0.5 s of closing at 100 Hz: the paper's last 50 readings before "during").
    p.taxel = Some((
        TaxelConfig::xela_4x4(),
        vec![Record::Phases {
            from: Phase::BeforeGrasp,
            to: Phase::Grasp,
            stride: 1,
        }],
    ));
    p.gripper = None;
    p.force = ForceSampling::AroundFmin(0.4, 2.0);
    p.variation.com_offset = 0.35;
    p.variation.friction = 0.25;
    p.slip_rate = None;
    p.tasks = vec!["outcome"];
    p
}

/// VTN's recognition set on a three-finger hand.
pub fn material() -> Preset {
    let mut p = base("material", "27 objects (3 shapes x 3 hardness x 3 instances), camera + 10 FSR sensors on a three-finger hand", objects::recognition_objects());
    p.hand = Hand::ThreeFinger;
    p.camera = Some((
        CameraConfig::default_160(),
        vec![Record::Key(vec![(Phase::Hold, 0.5)])],
    ));
    p.force_array = Some(ForceArrayConfig::fsr_10());
    p.gripper = None;
    p.occlusion = [0.5, 0.25, 0.25];
    p.tactile_quality = [0.5, 0.25, 0.25];
    p.slip_rate = None;
    p.tasks = vec!["object_class", "hardness", "quality"];
    p
}

/// Water bottles at three fill levels, under occlusion.
pub fn bottle() -> Preset {
    let mut p = base("bottle", "PET bottle empty / half / full, camera + GelSight, occlusion none / 1/3 / 2/3; grasp state, fill level", objects::bottles());
    p.exploration = true;
    p.camera = Some((CameraConfig::default_160(), exploration_records(15, 40)));
    p.tactile = Some((TactileConfig::gelsight(), exploration_records(8, 20)));
    p.occlusion = [1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0];
    p.tasks = vec!["grasp_state", "outcome", "slip", "object_class", "quality"];
    p
}
