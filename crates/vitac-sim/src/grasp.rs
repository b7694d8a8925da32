//! The grasp timeline and its physics: exploratory pinch and slide, grasp at
//! the commanded force (and width), lift with acceleration, hold or shake.
//!
//! Labels come out of the mechanics, never from a coin flip:
//! - slip: during lift and hold, the per-finger load q = m (g + a) / 2 and
//!   moment M = m (g + a) d / 2 (d: centre-of-mass offset) exceed the combined
//!   friction limit of `contact`; the object then slides down (and turns)
//!   relative to the fingers under kinetic friction until it sticks again or
//!   falls out;
//! - over-force: the peak contact pressure at the commanded force exceeds the
//!   object's damage pressure, calibrated per object (see [`Calibration`]);
//! - when both happen, over-force wins: the squeeze that damages comes first
//!   in time (before the lift) and cannot be undone by holding on.
//!
//! Which observation reveals which hidden variable (`Hidden`):
//! - size (and so most of the mass): the camera (object silhouette), the
//!   gripper width at contact, the contact curvature in the tactile image;
//! - friction: the slide; the fingers pull along the surface with a rising
//!   tangential force, markers shear with the object until it reaches mu P,
//!   then the texture slips through the contact — the slip onset time and
//!   the marker shear at onset are proportional to mu, and the texture's
//!   travel by the end of the slide falls with it. The camera sees the
//!   fingers travel up the object after an early slip (a few pixels), and
//!   the skin's gloss, which waxier (more slippery) skin raises — partly
//!   informative, see `sensors::camera::Look`;
//! - stiffness: the pinch; at a constant closing speed the load, contact
//!   radius and indentation grow more slowly on a softer object, and the
//!   gripper width travels further. The camera sees ripeness in the skin's
//!   colour, which follows firmness loosely (`Look`), and so the damage
//!   pressure that firmness sets;
//! - density, lift acceleration, shake and centre-of-mass offset: not
//!   observed before the lift; they keep labels near the thresholds uncertain.

use vitac_data::rng::Rng;
use vitac_data::{GraspState, Outcome, Phase, PhaseMarker};

use crate::contact::{self, normal_contact, Contact, Pad, Surface, G};
use crate::objects::{ObjectSpec, Shape};

/// Per-episode physical values the sensors see only in part.
#[derive(Debug, Clone, PartialEq)]
pub struct Hidden {
    /// Static friction coefficient against the pad.
    pub friction: f64,
    /// Size scale relative to the catalogue.
    pub size_scale: f64,
    /// Density scale relative to the catalogue.
    pub density_scale: f64,
    /// Resulting mass, kg.
    pub mass: f64,
    /// Young's modulus, Pa.
    pub modulus: f64,
    /// Peak lift acceleration, m/s^2.
    pub lift_accel: f64,
    /// Shake acceleration amplitude, m/s^2 (0: static hold).
    pub shake_accel: f64,
    /// Horizontal centre-of-mass offset from the grasp axis, m.
    pub com_offset: f64,
    /// Pressure above which the object is damaged, Pa.
    pub damage_pressure: f64,
}

/// How widely hidden values vary around the catalogue (relative std devs, lognormal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Variation {
    pub friction: f64,
    pub size: f64,
    pub density: f64,
    pub modulus: f64,
    pub lift_accel: f64,
    pub shake_accel: f64,
    /// Max |centre-of-mass offset| as a fraction of the grasp half-width.
    pub com_offset: f64,
    /// Relative spread of the damage pressure left after stiffness.
    pub damage: f64,
}

impl Variation {
    /// Fruit: natural variability of size, ripeness (stiffness) and skin.
    pub fn fruit() -> Self {
        Variation {
            friction: 0.35,
            size: 0.04,
            density: 0.05,
            modulus: 0.45,
            lift_accel: 0.20,
            shake_accel: 0.30,
            com_offset: 0.10,
            damage: 0.08,
        }
    }
}

/// The grasp to execute and its timeline (seconds).
#[derive(Debug, Clone, PartialEq)]
pub struct GraspPlan {
    /// Pinch and slide before the grasp (fruit-grasping setups).
    pub exploration: bool,
    /// Normal load of the exploratory pinch, N.
    pub explore_force: f64,
    /// Commanded force threshold per finger, N.
    pub force_threshold: f64,
    /// Commanded gripper opening, m; the fingers stop there even below the threshold.
    pub width: Option<f64>,
    /// Shake instead of a static hold.
    pub shake: bool,
    pub shake_freq: f64,
    pub t_before: f64,
    pub t_pinch: f64,
    pub t_slide: f64,
    pub t_grasp: f64,
    pub t_lift: f64,
    pub t_hold: f64,
    /// Closing speed after contact during the pinch, m/s per finger.
    pub close_speed: f64,
    /// Finger speed along the surface once the slide slips, m/s.
    pub slide_speed: f64,
    /// Peak tangential over normal force of the exploratory slide.
    pub slide_force_ratio: f64,
    /// Lift height, m.
    pub lift_height: f64,
}

impl GraspPlan {
    pub fn fruit(force_threshold: f64) -> Self {
        GraspPlan {
            exploration: true,
            explore_force: 2.0,
            force_threshold,
            width: None,
            shake: false,
            shake_freq: 3.0,
            t_before: 0.3,
            t_pinch: 1.0,
            t_slide: 1.0,
            t_grasp: 0.5,
            t_lift: 0.8,
            t_hold: 1.2,
            close_speed: 1.0e-3,
            slide_speed: 4.0e-3,
            slide_force_ratio: 0.6,
            lift_height: 0.05,
        }
    }

    /// Phase markers of this plan.
    pub fn phases(&self) -> Vec<PhaseMarker> {
        let mut out = Vec::new();
        let mut t = 0.0;
        let mut push = |phase, d: f64, t: &mut f64| {
            if d > 0.0 {
                out.push(PhaseMarker {
                    phase,
                    start: *t,
                    end: *t + d,
                });
                *t += d;
            }
        };
        push(Phase::BeforeGrasp, self.t_before, &mut t);
        if self.exploration {
            push(Phase::Pinch, self.t_pinch, &mut t);
            push(Phase::Slide, self.t_slide, &mut t);
        }
        push(Phase::Grasp, self.t_grasp, &mut t);
        push(Phase::Lift, self.t_lift, &mut t);
        push(
            if self.shake {
                Phase::Shake
            } else {
                Phase::Hold
            },
            self.t_hold,
            &mut t,
        );
        out
    }

    pub fn duration(&self) -> f64 {
        self.phases().last().map(|p| p.end).unwrap_or(0.0)
    }
}

/// The physical state at one instant, everything a sensor renders from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct State {
    pub t: f64,
    /// Normal load per finger, N.
    pub load: f64,
    pub contact: Contact,
    /// In-plane displacement of the stick region of the pad surface, m, in
    /// sensor coordinates (x right, y down = gravity).
    pub shear: (f64, f64),
    /// Cattaneo-Mindlin stick radius over contact radius (1 = full stick, 0 = gross slip).
    pub stick_ratio: f64,
    /// Object surface position relative to the sensor back, m (texture offset).
    pub surface_offset: (f64, f64),
    /// Twist of the pad surface about the contact normal, rad.
    pub twist: f64,
    /// Tangential load per finger, N (vertical).
    pub tangential: f64,
    /// Distance between the finger pads' backs, m.
    pub finger_gap: f64,
    /// Finger lift height above the start, m.
    pub finger_z: f64,
    /// Object slid down relative to the fingers, m.
    pub drop: f64,
    /// How far the fingers slid up along the object in the exploratory
    /// slide, m (kept afterwards: they grasp where the slide left them).
    pub explore_slid: f64,
    /// Object rotation about the grasp axis, rad (rotational slip).
    pub rotation: f64,
    /// Object sliding relative to the fingers right now (lift and hold only).
    pub slipping: bool,
    /// Object has fallen out of the grasp.
    pub dropped: bool,
    /// Finger vertical acceleration, m/s^2.
    pub accel: f64,
}

/// What happened in a trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub dt: f64,
    pub states: Vec<State>,
    pub phases: Vec<PhaseMarker>,
    /// Peak contact pressure while grasping, Pa.
    pub peak_pressure: f64,
    pub damaged: bool,
    /// Max slide relative to the fingers, m, and rotation, rad.
    pub max_drop: f64,
    pub max_rotation: f64,
    pub dropped: bool,
    /// Per-finger load at the end of the grasp phase (after any width cap), N.
    pub grasp_load: f64,
    /// Load at which the pinch's gel shear would have first slipped (mu P), N.
    pub object_width: f64,
}

/// Slide (m) or turn (rad) beyond which a grasp counts as slipped.
pub const SLIP_DROP: f64 = 1.0e-3;
pub const SLIP_ROTATION: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// Slide beyond which the object has left the fingers.
pub const DROP_OUT: f64 = 25e-3;

impl Trajectory {
    /// The state nearest time `t`.
    pub fn at(&self, t: f64) -> &State {
        let i = ((t / self.dt).round().max(0.0) as usize).min(self.states.len() - 1);
        &self.states[i]
    }

    pub fn grasp_state(&self) -> GraspState {
        if self.damaged {
            GraspState::OverForce
        } else if self.dropped || self.max_drop > SLIP_DROP || self.max_rotation > SLIP_ROTATION {
            GraspState::Slip
        } else {
            GraspState::Safe
        }
    }

    /// Success: still held at the end, less than 10 mm slid, not damaged.
    pub fn outcome(&self) -> Outcome {
        if !self.dropped && !self.damaged && self.max_drop < 10e-3 {
            Outcome::Success
        } else {
            Outcome::Failure
        }
    }
}

/// The object as the mechanics sees it in one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Body {
    pub shape: Shape,
    pub surface: Surface,
    pub mass: f64,
    pub friction: f64,
}

impl Body {
    pub fn new(spec: &ObjectSpec, hidden: &Hidden) -> Self {
        let shape = spec.shape.scaled(hidden.size_scale);
        Body {
            surface: Surface {
                radii: shape.contact_radii(),
                modulus: hidden.modulus,
                poisson: spec.poisson,
            },
            shape,
            mass: hidden.mass,
            friction: hidden.friction,
        }
    }
}

/// Load-to-approach table of one body on one pad, for fast inversion.
struct ApproachTable {
    loads: Vec<f64>,
    approach: Vec<f64>,
}

impl ApproachTable {
    fn new(surface: &Surface, pad: &Pad, max_load: f64) -> Self {
        let n = 160;
        let loads: Vec<f64> = (0..=n)
            .map(|i| max_load * (i as f64 / n as f64).powi(2))
            .collect();
        let approach = loads
            .iter()
            .map(|&l| normal_contact(l, surface, pad).approach())
            .collect();
        ApproachTable { loads, approach }
    }
    fn load_at(&self, approach: f64) -> f64 {
        if approach <= 0.0 {
            return 0.0;
        }
        let i = self.approach.partition_point(|&a| a < approach);
        if i == 0 {
            return 0.0;
        }
        if i >= self.approach.len() {
            return *self.loads.last().unwrap_or(&0.0);
        }
        let (a0, a1) = (self.approach[i - 1], self.approach[i]);
        let w = (approach - a0) / (a1 - a0).max(1e-15);
        self.loads[i - 1] + w * (self.loads[i] - self.loads[i - 1])
    }
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// Kinetic over static friction.
const KINETIC_RATIO: f64 = 0.85;

/// Runs the trial at `dt` seconds per step.
pub fn simulate(body: &Body, hidden: &Hidden, plan: &GraspPlan, pad: &Pad, dt: f64) -> Trajectory {
    let phases = plan.phases();
    let end = plan.duration();
    let n = (end / dt).ceil() as usize + 1;
    let span = |p: Phase| {
        phases
            .iter()
            .find(|m| m.phase == p)
            .map(|m| (m.start, m.end))
    };
    let width0 = body.shape.grasp_width();
    let table = ApproachTable::new(
        &body.surface,
        pad,
        4.0 * plan.force_threshold.max(plan.explore_force).max(5.0),
    );
    // Width cap: the fingers stop at `width`, so the load is at most what that squeeze gives.
    let target_load = match plan.width {
        Some(w) => plan.force_threshold.min(table.load_at((width0 - w) / 2.0)),
        None => plan.force_threshold,
    };
    let mu_s = body.friction;
    let mu_k = KINETIC_RATIO * mu_s;
    let m = body.mass;
    let d = hidden.com_offset;

    let mut states = Vec::with_capacity(n);
    let mut cache_load = f64::NAN;
    let mut cache_contact = Contact::default();
    let mut contact_at = |load: f64| {
        // NaN (the first call) also recomputes.
        let fresh = (load - cache_load).abs() <= 1e-3 * load.max(1e-3);
        if !fresh {
            cache_load = load;
            cache_contact = normal_contact(load, &body.surface, pad);
        }
        cache_contact
    };

    let (mut finger_z, mut finger_v) = (0.0f64, 0.0f64);
    let (mut drop, mut drop_v, mut rotation) = (0.0f64, 0.0f64, 0.0f64);
    let mut dropped = false;
    let mut surface_offset = (0.0f64, 0.0f64);
    let mut shear_y = 0.0f64;
    let mut explore_slid = 0.0f64; // distance slid along the object in the exploration
    let mut slide_onset: Option<f64> = None;
    let mut peak_pressure = 0.0f64;
    let mut pinch_load = 0.0f64;
    let mut grasp_load = 0.0f64;
    let (mut max_drop, mut max_rot) = (0.0f64, 0.0f64);
    // The lift's net travel is `lift_height`: a(t) = A sin(2 pi t / T), travel A T^2 / (2 pi).
    let lift_amp_nominal =
        2.0 * std::f64::consts::PI * plan.lift_height / (plan.t_lift * plan.t_lift);
    let lift_amp = hidden.lift_accel.max(lift_amp_nominal);
    let lift_t = (2.0 * std::f64::consts::PI * plan.lift_height / lift_amp).sqrt();

    for i in 0..n {
        let t = i as f64 * dt;
        let mut s = State {
            t,
            ..State::default()
        };
        let phase = phases
            .iter()
            .rev()
            .find(|p| t >= p.start)
            .map(|p| p.phase)
            .unwrap_or(Phase::BeforeGrasp);
        let mut load;
        let mut approach_gap = 0.0;
        match phase {
            Phase::BeforeGrasp => {
                load = 0.0;
                let (t0, t1) = span(Phase::BeforeGrasp).unwrap_or((0.0, 0.0));
                let frac = ((t - t0) / (t1 - t0).max(1e-9)).clamp(0.0, 1.0);
                approach_gap = (1.0 - smoothstep(frac)) * 0.02;
            }
            Phase::Pinch => {
                let (t0, _) = span(Phase::Pinch).unwrap_or((0.0, 0.0));
                load = table
                    .load_at(plan.close_speed * (t - t0))
                    .min(plan.explore_force);
                pinch_load = load;
            }
            Phase::Slide => {
                load = pinch_load;
                let (t0, t1) = span(Phase::Slide).unwrap_or((0.0, 1.0));
                let c = contact_at(load);
                let k_t = c.shear_stiffness(pad).max(1e-6);
                // The fingers pull along the surface with a tangential force rising
                // to `slide_force_ratio` P over the phase: stick (markers shear by
                // Q / k_t, the stick region shrinking) until Q = mu_s P, then gross
                // slip at mu_k P with the fingers sliding at `slide_speed`. The slip
                // onset time and the texture's travel thus read out mu.
                let q = plan.slide_force_ratio * load * ((t - t0) / (t1 - t0).max(1e-9));
                match slide_onset {
                    None if q < mu_s * load => shear_y = q / k_t,
                    None => {
                        slide_onset = Some(t);
                        shear_y = mu_k * load / k_t;
                    }
                    Some(onset) => {
                        shear_y = mu_k * load / k_t;
                        explore_slid = plan.slide_speed * (t - onset);
                    }
                }
                // Fingers move up along the object: the object surface moves down in the sensor.
                surface_offset.1 = explore_slid;
            }
            _ => {
                let (g0, g1) = span(Phase::Grasp).unwrap_or((0.0, 0.0));
                let from = if plan.exploration { pinch_load } else { 0.0 };
                if phase == Phase::Grasp {
                    let ramp = smoothstep((t - g0) / ((g1 - g0) * 0.6).max(1e-9));
                    if !plan.exploration {
                        // Close onto the object first (contact at ramp 0).
                        approach_gap = 0.0;
                    }
                    load = from + (target_load - from) * ramp;
                    // Fingers re-centre after the slide: the exploratory shear relaxes.
                    shear_y *= 1.0 - ramp;
                    grasp_load = load;
                } else {
                    load = if dropped { 0.0 } else { target_load };
                }
            }
        }
        if phase >= Phase::Grasp && phase != Phase::BeforeGrasp {
            // The squeeze that matters for damage is the grasp's, not the exploration's.
            let c = contact_at(load);
            peak_pressure = peak_pressure.max(c.p0);
        }

        // Lift and hold dynamics.
        let mut accel = 0.0;
        if matches!(phase, Phase::Lift | Phase::Hold | Phase::Shake) {
            let (l0, _) = span(Phase::Lift).unwrap_or((0.0, 0.0));
            let tl = t - l0;
            if phase == Phase::Lift {
                if tl < lift_t {
                    accel = lift_amp * (2.0 * std::f64::consts::PI * tl / lift_t).sin();
                }
            } else if phase == Phase::Shake {
                let (h0, _) = span(Phase::Shake).unwrap_or((0.0, 0.0));
                // Cosine with a quarter-period fade-in: no net drift of the fingers.
                let w = 2.0 * std::f64::consts::PI * plan.shake_freq;
                let fade = smoothstep((t - h0) * plan.shake_freq * 4.0);
                accel = hidden.shake_accel * fade * (w * (t - h0)).cos();
            }
            finger_v += accel * dt;
            finger_z += finger_v * dt;
            if phase == Phase::Hold {
                finger_v = 0.0;
            }
        }
        s.accel = accel;

        let c = contact_at(load);
        let lifting = matches!(phase, Phase::Lift | Phase::Hold | Phase::Shake);
        let mut q = 0.0;
        let mut moment = 0.0;
        if lifting && !dropped {
            // Whole vertical load on the fingers, split between two.
            let demand = m * (G + accel);
            q = demand / 2.0;
            moment = q * d;
            let r = c.radius().max(1e-6);
            let lever = 48.0 / 105.0 * r;
            let share = 1.0 / (1.0 + (d / lever).powi(2)).sqrt();
            let util = contact::friction_utilisation(q, moment, &c, mu_s);
            if drop_v <= 0.0 && util < 1.0 {
                drop_v = 0.0;
            } else {
                // Sliding: kinetic capacity along the limit surface.
                let capacity = 2.0 * mu_k * load * share;
                drop_v += (demand - capacity) / m * dt;
                if drop_v <= 0.0 {
                    drop_v = 0.0;
                }
            }
            if drop_v > 0.0 {
                drop += drop_v * dt;
                // Until the lift has raised it, the object rests on the table: the
                // fingers slide up along it rather than it falling below the table.
                if drop > finger_z {
                    drop = finger_z.max(0.0);
                    drop_v = drop_v.min(finger_v.max(0.0));
                }
                // Slip direction normal to the limit surface: omega / v = d / lever^2.
                rotation += drop_v * d / (lever * lever) * dt;
                s.slipping = true;
                q = mu_k * load * share;
                moment = q * d;
            }
            if drop > DROP_OUT {
                dropped = true;
            }
            let k_t = c.shear_stiffness(pad).max(1e-6);
            shear_y = q / k_t;
            s.stick_ratio = if s.slipping {
                0.0
            } else {
                (1.0 - util.min(1.0)).cbrt()
            };
            surface_offset.1 = explore_slid + drop;
        } else if phase == Phase::Slide {
            let k_t = c.shear_stiffness(pad).max(1e-6);
            s.stick_ratio = contact::stick_ratio(k_t * shear_y, load, mu_s);
        } else {
            s.stick_ratio = if load > 0.0 { 1.0 } else { 0.0 };
        }
        if dropped {
            load = 0.0;
            shear_y = 0.0;
        }
        let c = if dropped { Contact::default() } else { c };
        max_drop = max_drop.max(drop);
        max_rot = max_rot.max(rotation.abs());
        s.load = load;
        s.contact = c;
        s.shear = (0.0, shear_y);
        s.surface_offset = surface_offset;
        // Torsional stiffness of the thin layer: G (pi r^4 / 2) / h.
        let r = c.radius();
        let k_theta =
            pad.tangential_shear_modulus() * std::f64::consts::PI * r.powi(4) / 2.0 / pad.thickness;
        s.twist = if k_theta > 0.0 { moment / k_theta } else { 0.0 };
        s.tangential = q;
        s.finger_gap = width0 - 2.0 * c.approach() + 2.0 * approach_gap;
        s.finger_z = finger_z;
        s.drop = drop;
        s.explore_slid = explore_slid;
        s.rotation = rotation;
        s.dropped = dropped;
        states.push(s);
    }
    let damaged = peak_pressure > hidden.damage_pressure;
    Trajectory {
        dt,
        states,
        phases,
        peak_pressure,
        damaged,
        max_drop,
        max_rotation: max_rot,
        dropped,
        grasp_load,
        object_width: width0,
    }
}

/// Per-object calibration of the force range and the damage pressure.
///
/// Anchors: the lower edge of the safe band is physics, the nominal
/// F_min = m (g + a_peak) / (2 mu) inflated by the nominal centre-of-mass
/// moment; the sampled force range puts F_min one third of the way up, and
/// the damage force two thirds, so slip / safe / over-force come out roughly
/// balanced over each object's range. The damage pressure is the peak contact
/// pressure at that damage force on the nominal object. The pressures this
/// gives (tens of kPa through the soft gel) are far below published bruising
/// stresses of fruit flesh (~0.1-1 MPa under rigid indenters), which a
/// 4-16 N grasp through a gel would never reach: the label is a calibrated
/// stand-in for "squeezed too hard" as the datasets' annotators judged it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// Inclusive integer force range sampled for this object, N.
    pub force_range: (f64, f64),
    /// Nominal minimum force to avoid slip, N.
    pub f_min: f64,
    /// Nominal force at which damage starts, N.
    pub f_damage: f64,
    /// Nominal damage pressure, Pa.
    pub damage_pressure: f64,
}

impl Calibration {
    /// `peak_accel`: nominal peak finger acceleration of the setup (lift or shake), m/s^2.
    pub fn new(spec: &ObjectSpec, pad: &Pad, peak_accel: f64, variation: &Variation) -> Self {
        let half = spec.shape.grasp_width() / 2.0;
        // Typical |d| is half the maximum offset; its moment lowers the capacity.
        let d = 0.5 * variation.com_offset * half;
        let surface = Surface {
            radii: spec.shape.contact_radii(),
            modulus: spec.modulus,
            poisson: spec.poisson,
        };
        let base = contact::min_grip_force(spec.mass, peak_accel, spec.friction);
        let r = normal_contact(base, &surface, pad).radius().max(1e-6);
        let f_min = base * (1.0 + (d / (48.0 / 105.0 * r)).powi(2)).sqrt();
        let lo = (f_min / 2.0).round().max(1.0);
        let hi = (lo + 3.0 * (f_min - lo)).round().max(lo + 3.0);
        let f_damage = lo + 2.0 * (hi - lo) / 3.0;
        let damage_pressure = normal_contact(f_damage, &surface, pad).p0;
        Calibration {
            force_range: (lo, hi),
            f_min,
            f_damage,
            damage_pressure,
        }
    }
}

impl Hidden {
    /// Draws the hidden values of one episode.
    pub fn sample(
        spec: &ObjectSpec,
        cal: &Calibration,
        v: &Variation,
        nominal_lift: f64,
        nominal_shake: f64,
        rng: &mut Rng,
    ) -> Self {
        let size_scale = rng.lognormal(1.0, v.size);
        let density_scale = rng.lognormal(1.0, v.density);
        let mass = spec.mass * size_scale.powi(3) * density_scale;
        let modulus = rng.lognormal(spec.modulus, v.modulus);
        let half = spec.shape.grasp_width() / 2.0 * size_scale;
        // Firmer (less ripe) tissue tolerates more pressure: p_dmg ~ E^(3/4), a modelling
        // choice that makes the pinch (which reveals E) informative about damage.
        let damage_pressure = cal.damage_pressure
            * (modulus / spec.modulus).powf(0.75)
            * rng.lognormal(1.0, v.damage);
        Hidden {
            friction: rng.lognormal(spec.friction, v.friction),
            size_scale,
            density_scale,
            mass,
            modulus,
            lift_accel: rng.lognormal(nominal_lift, v.lift_accel),
            shake_accel: if nominal_shake > 0.0 {
                rng.lognormal(nominal_shake, v.shake_accel)
            } else {
                0.0
            },
            com_offset: rng.range(-1.0, 1.0) * v.com_offset * half,
            damage_pressure,
        }
    }

    /// Name-value pairs for the episode's `hidden` map.
    pub fn to_map(&self) -> std::collections::BTreeMap<String, f64> {
        [
            ("friction", self.friction),
            ("size_scale", self.size_scale),
            ("density_scale", self.density_scale),
            ("mass_kg", self.mass),
            ("modulus_pa", self.modulus),
            ("lift_accel", self.lift_accel),
            ("shake_accel", self.shake_accel),
            ("com_offset_m", self.com_offset),
            ("damage_pressure_pa", self.damage_pressure),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::fruits;

    fn apple_setup(force: f64) -> (Body, Hidden, GraspPlan, Pad) {
        let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
        let hidden = Hidden {
            friction: spec.friction,
            size_scale: 1.0,
            density_scale: 1.0,
            mass: spec.mass,
            modulus: spec.modulus,
            lift_accel: 3.0,
            shake_accel: 0.0,
            com_offset: 0.0,
            damage_pressure: 1e9,
        };
        let body = Body::new(&spec, &hidden);
        (body, hidden, GraspPlan::fruit(force), Pad::gelsight())
    }

    /// Smallest integer-tenth force that holds the object without slip.
    fn threshold(body: &Body, hidden: &Hidden, plan: &GraspPlan, pad: &Pad) -> f64 {
        (1..400)
            .map(|i| i as f64 * 0.1)
            .find(|&f| state_at(body, hidden, plan, pad, f) == GraspState::Safe)
            .unwrap_or(f64::INFINITY)
    }

    #[test]
    fn holding_threshold_follows_f_min() {
        let (body, hidden, plan, pad) = apple_setup(1.0);
        let f = threshold(&body, &hidden, &plan, &pad);
        // No COM offset: the static threshold is m (g + a_peak) / (2 mu), a_peak = lift amplitude.
        let f_min = contact::min_grip_force(body.mass, hidden.lift_accel, body.friction);
        assert!(
            f >= f_min * 0.9 && f <= f_min * 1.25,
            "threshold {f} vs F_min {f_min}"
        );
    }

    #[test]
    fn heavier_or_slipperier_objects_need_more_force() {
        let (body, hidden, plan, pad) = apple_setup(1.0);
        let base = threshold(&body, &hidden, &plan, &pad);
        let heavy = Body {
            mass: body.mass * 1.5,
            ..body.clone()
        };
        let slippery = Body {
            friction: body.friction * 0.7,
            ..body.clone()
        };
        assert!(threshold(&heavy, &hidden, &plan, &pad) > base * 1.3);
        assert!(threshold(&slippery, &hidden, &plan, &pad) > base * 1.3);
        // A centre-of-mass offset adds rotational slip: more force needed.
        let offset = Hidden {
            com_offset: 0.01,
            ..hidden.clone()
        };
        assert!(threshold(&body, &offset, &plan, &pad) > base);
    }

    /// Grasp state of the plan run at force threshold `f`.
    fn state_at(body: &Body, hidden: &Hidden, plan: &GraspPlan, pad: &Pad, f: f64) -> GraspState {
        let p = GraspPlan {
            force_threshold: f,
            ..plan.clone()
        };
        simulate(body, hidden, &p, pad, 2e-3).grasp_state()
    }

    #[test]
    fn over_force_appears_above_the_damage_limit() {
        let (body, hidden, plan, pad) = apple_setup(10.0);
        let p_at_8 = normal_contact(8.0, &body.surface, &pad).p0;
        let h = Hidden {
            damage_pressure: p_at_8,
            ..hidden
        };
        let state = |f: f64| state_at(&body, &h, &plan, &pad, f);
        assert_eq!(state(7.5), GraspState::Safe);
        assert_eq!(state(8.5), GraspState::OverForce);
        assert_eq!(state(14.0), GraspState::OverForce);
    }

    #[test]
    fn slide_shows_stick_then_slip_proportional_to_friction() {
        let (body, hidden, plan, pad) = apple_setup(10.0);
        let slide = plan
            .phases()
            .into_iter()
            .find(|p| p.phase == Phase::Slide)
            .unwrap();
        let onset = |mu: f64| {
            let b = Body {
                friction: mu,
                ..body.clone()
            };
            let tr = simulate(&b, &hidden, &plan, &pad, 1e-3);
            let first = tr
                .states
                .iter()
                .find(|s| s.t > slide.start && s.surface_offset.1 > 0.0)
                .unwrap();
            (
                first.t - slide.start,
                tr.states
                    .iter()
                    .filter(|s| s.t < slide.end)
                    .map(|s| s.shear.1)
                    .fold(0.0, f64::max),
            )
        };
        let (t_lo, u_lo) = onset(0.2);
        let (t_hi, u_hi) = onset(0.4);
        assert!(
            (t_hi / t_lo - 2.0).abs() < 0.15,
            "onset time ~ mu: {t_lo} {t_hi}"
        );
        assert!(
            (u_hi / u_lo - 2.0).abs() < 0.1,
            "peak marker shear ~ mu: {u_lo} {u_hi}"
        );
    }

    #[test]
    fn over_force_starts_at_the_calibrated_damage_force() {
        let spec = fruits().into_iter().find(|o| o.name == "apple").unwrap();
        let pad = Pad::gelsight();
        let cal = Calibration::new(&spec, &pad, 5.0, &Variation::fruit());
        let (body, hidden, plan, _) = apple_setup(1.0);
        let h = Hidden {
            damage_pressure: cal.damage_pressure,
            ..hidden
        };
        let state = |f: f64| state_at(&body, &h, &plan, &pad, f);
        assert_eq!(state(cal.f_damage - 0.2), GraspState::Safe);
        assert_eq!(state(cal.f_damage + 0.2), GraspState::OverForce);
    }

    #[test]
    fn calibration_brackets_the_safe_band() {
        let v = Variation::fruit();
        for spec in fruits() {
            let cal = Calibration::new(&spec, &Pad::gelsight(), 6.0, &v);
            let (lo, hi) = cal.force_range;
            assert!(
                lo < cal.f_min && cal.f_min < cal.f_damage && cal.f_damage < hi,
                "{}: {cal:?}",
                spec.name
            );
        }
    }
}
