//! The external RGB camera: a front view of the gripper and the object.
//!
//! Drawn from the simulated geometry at about 1.5 mm per pixel (160 px over
//! 240 mm): the object's silhouette, colour, pattern and pose, the fingers'
//! positions, the lift, and slip as the object moving down (and turning)
//! relative to the fingers. The pads' indentation of the object is well under
//! a pixel; it shows only as anti-aliased edge pixels, as it would.
//! Per-episode lighting varies; an optional occluder hides 1/3 or 2/3 of the
//! object from one side.

use vitac_data::rng::Rng;

use super::{to_u8, NoiseCursor, Tile};
use crate::grasp::{Hidden, State, Variation};
use crate::objects::{ObjectSpec, Shape};

/// Correlation between a specimen's ripeness score and its standardised
/// log-softness. Ripening softens flesh and changes skin colour together
/// (e.g. tomato firmness against colour through ripening: Batu 2004,
/// J. Food Eng. 61, 471-475); 0.7 is a modelling choice that makes colour
/// informative about firmness but not decisive.
pub const RIPENESS_FIRMNESS_CORRELATION: f64 = 0.7;
/// Correlation between a specimen's gloss score and its standardised
/// log-slipperiness (a modelling choice: cuticular wax makes skin both
/// glossier and more slippery against the pad; its strength is chosen
/// weaker than the tactile slide's read-out of friction).
pub const GLOSS_SLIPPERINESS_CORRELATION: f64 = 0.6;
/// Log-gloss per unit gloss score: a one-sd waxier skin shines ~1.8x.
const GLOSS_SPREAD: f64 = 0.6;
/// Blinn-Phong exponent of the highlight (a broad sheen, several pixels at 160 x 120).
const SHININESS: i32 = 24;

/// What one specimen shows the camera beyond its shape and pose: how ripe
/// its skin looks and how glossy it is. Each is a noisy, partial read-out of
/// a hidden mechanical value (`RIPENESS_FIRMNESS_CORRELATION`,
/// `GLOSS_SLIPPERINESS_CORRELATION`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Look {
    /// 0 (least ripe) to 1 (most ripe): `colour + (ripeness - 0.5) * ripening`.
    pub ripeness: f64,
    /// Specular strength, the catalogue's gloss scaled by this skin's wax.
    pub gloss: f64,
}

impl Look {
    /// Draws the look of a specimen with `hidden` values. The scores are
    /// standard normal; a score q = rho z + sqrt(1 - rho^2) e, with z the
    /// hidden value's standardised log deviation from the catalogue, has
    /// correlation rho with z.
    pub fn sample(spec: &ObjectSpec, hidden: &Hidden, v: &Variation, rng: &mut Rng) -> Look {
        let z = |value: f64, nominal: f64, sd: f64| {
            if sd > 0.0 && value > 0.0 && nominal > 0.0 {
                (value / nominal).ln() / sd
            } else {
                0.0
            }
        };
        let score =
            |rho: f64, z: f64, rng: &mut Rng| rho * z + (1.0 - rho * rho).sqrt() * rng.normal();
        let softness = -z(hidden.modulus, spec.modulus, v.modulus);
        let slipperiness = -z(hidden.friction, spec.friction, v.friction);
        let ripe = score(RIPENESS_FIRMNESS_CORRELATION, softness, rng);
        let waxy = score(GLOSS_SLIPPERINESS_CORRELATION, slipperiness, rng);
        Look {
            // Logistic of 1.6 q: about the normal CDF of q.
            ripeness: 1.0 / (1.0 + (-1.6 * ripe).exp()),
            gloss: (spec.appearance.gloss * (GLOSS_SPREAD * waxy).exp()).min(1.5),
        }
    }

    /// A median specimen.
    pub fn nominal(spec: &ObjectSpec) -> Look {
        Look {
            ripeness: 0.5,
            gloss: spec.appearance.gloss,
        }
    }

    /// The skin colour of this specimen (linear RGB in [0, 1]).
    pub fn colour(&self, spec: &ObjectSpec) -> [f64; 3] {
        let a = &spec.appearance;
        std::array::from_fn(|c| {
            let shift = a.ripening.map_or(0.0, |r| (self.ripeness - 0.5) * r[c]);
            (a.colour[c] + shift).clamp(0.0, 1.0)
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    pub width: usize,
    pub height: usize,
    pub rate_hz: f64,
    /// Horizontal field of view at the object, m.
    pub fov: f64,
    /// Gaussian pixel noise, grey levels.
    pub noise: f32,
}

impl CameraConfig {
    /// 160 x 120 at 60 Hz over 240 mm (1.5 mm per pixel).
    pub fn default_160() -> Self {
        CameraConfig {
            width: 160,
            height: 120,
            rate_hz: 60.0,
            fov: 0.24,
            noise: 1.0,
        }
    }
    pub fn pixel(&self) -> f64 {
        self.fov / self.width as f64
    }
}

/// How much of the object an occluder hides: 0, 1/3 or 2/3.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Occlusion {
    None,
    Third,
    TwoThirds,
}

impl Occlusion {
    pub fn fraction(self) -> f64 {
        match self {
            Occlusion::None => 0.0,
            Occlusion::Third => 1.0 / 3.0,
            Occlusion::TwoThirds => 2.0 / 3.0,
        }
    }
}

/// One object pixel before colouring.
struct ObjectPixel {
    /// Fraction of the pixel the object covers.
    cover: f32,
    /// Diffuse shading factor.
    shade: f32,
    /// Pattern value in [-1, 1] (second colour's weight).
    pattern: f32,
    /// Specular factor in [0, 1], times the skin's gloss.
    highlight: f32,
}

/// Finger geometry in the camera view, m.
const FINGER_WIDTH: f64 = 0.018;
const FINGER_HEIGHT: f64 = 0.05;
const PAD_THICK: f64 = 0.004;

pub struct CameraScene {
    cfg: CameraConfig,
    background: Vec<f32>,
    shape: Shape,
    colour: [f32; 3],
    colour2: [f32; 3],
    /// Highlight strength (`Look::gloss`), grey levels at full alignment.
    gloss: f32,
    pattern: Tile,
    fill: Option<f64>,
    light: [f32; 3],
    gain: f32,
    occlusion: Occlusion,
    occluder_colour: [f32; 3],
    /// World height of the image centre, m.
    view_z: f64,
    /// Fingers contact the object this high above its centre (three-finger hand: 0).
    three_finger: bool,
}

impl CameraScene {
    pub fn new(
        cfg: &CameraConfig,
        spec: &ObjectSpec,
        look: &Look,
        shape: Shape,
        occlusion: Occlusion,
        three_finger: bool,
        rng: &mut Rng,
    ) -> Self {
        let (w, h) = (cfg.width, cfg.height);
        let view_z = shape.height() / 2.0 + 0.035;
        let wall = [
            rng.range(150.0, 200.0) as f32,
            rng.range(150.0, 200.0) as f32,
            rng.range(150.0, 200.0) as f32,
        ];
        let table = [
            rng.range(90.0, 140.0) as f32,
            rng.range(70.0, 110.0) as f32,
            rng.range(50.0, 90.0) as f32,
        ];
        let grain = Tile::waves(rng, 64, 0.004, 0.02, 6);
        let mut background = vec![0f32; w * h * 3];
        let px = cfg.pixel();
        for j in 0..h {
            let z = view_z - (j as f64 + 0.5 - h as f64 / 2.0) * px;
            for i in 0..w {
                let x = (i as f64 + 0.5 - w as f64 / 2.0) * px;
                let o = (j * w + i) * 3;
                for c in 0..3 {
                    background[o + c] = if z > 0.0 {
                        wall[c] * (1.0 - 0.15 * (j as f32 / h as f32))
                    } else {
                        table[c] * (1.0 + 0.06 * grain.sample(x, z * 4.0))
                    };
                }
            }
        }
        let lx = rng.range(-0.6, 0.6);
        let lz = rng.range(0.3, 0.8);
        let ly = (1.0 - lx * lx - lz * lz).max(0.1).sqrt();
        let n = (lx * lx + ly * ly + lz * lz).sqrt();
        let jitter =
            |c: f64, rng: &mut Rng| ((c * rng.range(0.92, 1.08)).clamp(0.0, 1.0) * 255.0) as f32;
        let skin = look.colour(spec);
        let colour = [
            jitter(skin[0], rng),
            jitter(skin[1], rng),
            jitter(skin[2], rng),
        ];
        let second = spec.appearance.colour2;
        let colour2 = [
            jitter(second[0], rng),
            jitter(second[1], rng),
            jitter(second[2], rng),
        ];
        CameraScene {
            cfg: cfg.clone(),
            background,
            shape,
            colour,
            colour2,
            gloss: (look.gloss * 255.0) as f32,
            pattern: Tile::waves(
                rng,
                64,
                shape.grasp_width() / 24.0,
                shape.grasp_width() / 3.0,
                5,
            ),
            fill: spec.fill,
            light: [(lx / n) as f32, (lz / n) as f32, (ly / n) as f32],
            gain: rng.range(0.8, 1.2) as f32,
            occlusion,
            occluder_colour: [
                rng.range(40.0, 90.0) as f32,
                rng.range(60.0, 110.0) as f32,
                rng.range(80.0, 140.0) as f32,
            ],
            view_z,
            three_finger,
        }
    }

    /// Object centre in the world (x, z), m, for a state.
    pub fn object_centre(&self, s: &State) -> (f64, f64) {
        let rest = self.shape.height() / 2.0;
        let z = if s.dropped {
            rest
        } else {
            (rest + s.finger_z - s.drop).max(rest)
        };
        (0.0, z)
    }

    /// Renders one frame into `out` (`[H, W, 3]` bytes).
    pub fn render(&self, s: &State, noise: &mut NoiseCursor, out: &mut [u8]) {
        let cfg = &self.cfg;
        let (w, h) = (cfg.width, cfg.height);
        let px = cfg.pixel();
        let mut img = self.background.clone();
        let x_of = |i: usize| (i as f64 + 0.5 - w as f64 / 2.0) * px;
        let z_of = |j: usize| self.view_z - (j as f64 + 0.5 - h as f64 / 2.0) * px;
        // Pixel range covering world x in [x0, x1] and z in [z0, z1].
        let bbox = |x0: f64, x1: f64, z0: f64, z1: f64| {
            let i0 = ((x0 / px + w as f64 / 2.0).floor() - 1.0).clamp(0.0, w as f64) as usize;
            let i1 = ((x1 / px + w as f64 / 2.0).ceil() + 1.0).clamp(0.0, w as f64) as usize;
            let j0 = (((self.view_z - z1) / px + h as f64 / 2.0).floor() - 1.0).clamp(0.0, h as f64)
                as usize;
            let j1 = (((self.view_z - z0) / px + h as f64 / 2.0).ceil() + 1.0).clamp(0.0, h as f64)
                as usize;
            (i0, i1, j0, j1)
        };
        let (ox, oz) = self.object_centre(s);
        // Once it has fallen out, the object stands on the table again.
        let rotation = if s.dropped { 0.0 } else { s.rotation };
        let (sin_r, cos_r) = (rotation.sin(), rotation.cos());
        // The fingers sit where the exploratory slide left them on the object.
        let finger_zc = self.shape.height() / 2.0 + s.finger_z + s.explore_slid;
        let pad_x = s.finger_gap / 2.0;
        let outer = pad_x + PAD_THICK + FINGER_WIDTH;
        let top = finger_zc + FINGER_HEIGHT / 2.0;
        if !self.three_finger {
            // The gripper body first: a tall object stands in front of it.
            let body_col = [80.0 * self.gain, 82.0 * self.gain, 90.0 * self.gain];
            let (i0, i1, j0, j1) = bbox(-outer, outer, top, top + 0.02);
            for j in j0..j1 {
                let z = z_of(j);
                if z > top && z < top + 0.02 {
                    for i in i0..i1 {
                        if x_of(i).abs() < outer {
                            let o = (j * w + i) * 3;
                            img[o..o + 3].copy_from_slice(&body_col);
                        }
                    }
                }
            }
        }
        let half_w = self.shape.grasp_width() / 2.0;
        let half_h = self.shape.height() / 2.0;
        let squeeze = s.contact.approach();
        // Object, in its own rotated frame (the bounding circle covers any rotation).
        let reach = (half_w * half_w + half_h * half_h).sqrt();
        let (i0, i1, j0, j1) = bbox(ox - reach, ox + reach, oz - reach, oz + reach);
        for j in j0..j1 {
            let z = z_of(j);
            for i in i0..i1 {
                let (dx, dz) = (x_of(i) - ox, z - oz);
                let (u, v) = (dx * cos_r + dz * sin_r, -dx * sin_r + dz * cos_r);
                let Some(ObjectPixel {
                    cover,
                    shade,
                    pattern,
                    highlight,
                }) = self.object_pixel(u, v, half_w, half_h, squeeze, px)
                else {
                    continue;
                };
                let mix = (0.5 + 0.5 * pattern).clamp(0.0, 1.0);
                let mut col: [f32; 3] = std::array::from_fn(|c| {
                    ((self.colour[c] * (1.0 - 0.35 * mix) + self.colour2[c] * 0.35 * mix) * shade
                        + self.gloss * highlight)
                        * self.gain
                });
                let mut alpha = cover;
                if let Some(fill) = self.fill {
                    // Transparent bottle: water below the fill line is bluer and more opaque.
                    let water = v < -half_h + 2.0 * half_h * fill;
                    alpha *= if water { 0.75 } else { 0.35 };
                    if water {
                        col = [col[0] * 0.45, col[1] * 0.7, col[2]];
                    }
                }
                let o = (j * w + i) * 3;
                for c in 0..3 {
                    img[o + c] = img[o + c] * (1.0 - alpha) + col[c] * alpha;
                }
            }
        }
        // Fingers with their pads, in front of the object.
        if self.three_finger {
            let (i0, i1, j0, j1) = bbox(
                -outer,
                outer,
                finger_zc - FINGER_HEIGHT / 3.0,
                finger_zc + FINGER_HEIGHT / 3.0,
            );
            for j in j0..j1 {
                for i in i0..i1 {
                    if (x_of(i).abs() - pad_x).abs() < FINGER_WIDTH / 3.0 {
                        let o = (j * w + i) * 3;
                        img[o..o + 3].copy_from_slice(&[70.0, 70.0, 75.0]);
                    }
                }
            }
        } else {
            let (i0, i1, j0, j1) = bbox(-outer, outer, finger_zc - FINGER_HEIGHT / 2.0, top);
            let pad_col = [40.0 * self.gain, 40.0 * self.gain, 45.0 * self.gain];
            let fin_col = [110.0 * self.gain, 114.0 * self.gain, 124.0 * self.gain];
            for j in j0..j1 {
                let z = z_of(j);
                let cover_z = ((FINGER_HEIGHT / 2.0 - (z - finger_zc).abs()) / px + 0.5)
                    .clamp(0.0, 1.0) as f32;
                if cover_z <= 0.0 {
                    continue;
                }
                for i in i0..i1 {
                    let xa = x_of(i).abs();
                    let o = (j * w + i) * 3;
                    // Anti-aliased edges: sub-pixel finger motion still changes pixels.
                    let cover_pad = ((xa - pad_x) / px + 0.5).clamp(0.0, 1.0) as f32
                        * ((pad_x + PAD_THICK - xa) / px + 0.5).clamp(0.0, 1.0) as f32
                        * cover_z;
                    let cover_fin = ((xa - pad_x - PAD_THICK) / px + 0.5).clamp(0.0, 1.0) as f32
                        * ((outer - xa) / px + 0.5).clamp(0.0, 1.0) as f32
                        * cover_z;
                    for c in 0..3 {
                        let v = img[o + c] * (1.0 - cover_pad) + pad_col[c] * cover_pad;
                        img[o + c] = v * (1.0 - cover_fin) + fin_col[c] * cover_fin;
                    }
                }
            }
        }
        // Occluder in front of the object, from its left side.
        if self.occlusion != Occlusion::None {
            let occ_x = -half_w - 0.01 + (2.0 * half_w + 0.01) * self.occlusion.fraction();
            let (i0, i1, j0, j1) = bbox(-1.0, occ_x, -1.0, self.shape.height() + 0.12);
            for j in j0..j1 {
                for i in i0..i1 {
                    if x_of(i) < occ_x && z_of(j) < self.shape.height() + 0.12 {
                        let o = (j * w + i) * 3;
                        img[o..o + 3].copy_from_slice(&self.occluder_colour);
                    }
                }
            }
        }
        for (o, v) in out.iter_mut().zip(&img) {
            *o = to_u8(v + cfg.noise * noise.sample());
        }
    }

    /// The Blinn-Phong highlight for a unit normal (x right, z up, y towards
    /// the camera): the half vector of the light and the view direction.
    fn highlight(&self, n: [f32; 3]) -> f32 {
        let l = self.light;
        let h = [l[0], l[1], l[2] + 1.0];
        let norm = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt().max(1e-6);
        let cos = (n[0] * h[0] + n[1] * h[1] + n[2] * h[2]) / norm;
        cos.max(0.0).powi(SHININESS)
    }

    /// Coverage, shading, pattern value and highlight of the object at object-frame (u, v), m.
    fn object_pixel(
        &self,
        u: f64,
        v: f64,
        half_w: f64,
        half_h: f64,
        squeeze: f64,
        px: f64,
    ) -> Option<ObjectPixel> {
        let l = self.light;
        // Flattening at the two pads, sub-pixel: limits |u| to half_w - squeeze.
        let flat = ((half_w - squeeze - u.abs()) / px + 0.5).clamp(0.0, 1.0);
        match self.shape {
            Shape::Sphere { radius } => {
                let d = (u * u + v * v).sqrt();
                let cover = ((radius - d) / px + 0.5).clamp(0.0, 1.0) * flat;
                if cover <= 0.0 {
                    return None;
                }
                let (nx, nz) = ((u / radius) as f32, (v / radius) as f32);
                let ny = (1.0 - nx * nx - nz * nz).max(0.0).sqrt();
                let lambert = (nx * l[0] + nz * l[1] + ny * l[2]).max(0.0);
                Some(ObjectPixel {
                    cover: cover as f32,
                    shade: 0.35 + 0.65 * lambert,
                    pattern: self.pattern.sample(u, v),
                    highlight: self.highlight([nx, nz, ny]),
                })
            }
            Shape::Cylinder { radius, height } => {
                let cover = ((radius - u.abs()) / px + 0.5).clamp(0.0, 1.0)
                    * ((height / 2.0 - v.abs()) / px + 0.5).clamp(0.0, 1.0)
                    * flat;
                if cover <= 0.0 {
                    return None;
                }
                let nx = (u / radius) as f32;
                let ny = (1.0 - nx * nx).max(0.0).sqrt();
                let lambert = (nx * l[0] + ny * l[2]).max(0.0);
                // A label band around the middle shows the object's own motion.
                let band = if v.abs() < height * 0.15 {
                    1.0
                } else {
                    self.pattern.sample(u, v) * 0.5
                };
                Some(ObjectPixel {
                    cover: cover as f32,
                    shade: 0.4 + 0.6 * lambert,
                    pattern: band,
                    highlight: self.highlight([nx, 0.0, ny]),
                })
            }
            Shape::Box { .. } => {
                let cover = ((half_w - u.abs()) / px + 0.5).clamp(0.0, 1.0)
                    * ((half_h - v.abs()) / px + 0.5).clamp(0.0, 1.0)
                    * flat;
                if cover <= 0.0 {
                    return None;
                }
                let logo = if u.abs() < half_w * 0.5 && (v - half_h * 0.3).abs() < half_h * 0.2 {
                    1.0
                } else {
                    -1.0
                };
                Some(ObjectPixel {
                    cover: cover as f32,
                    shade: 0.55 + 0.45 * l[2].max(0.0),
                    pattern: logo,
                    highlight: self.highlight([0.0, 0.0, 1.0]),
                })
            }
        }
    }
}
