//! The object catalogue: geometry, mass, elasticity, friction, appearance.
//!
//! Where magnitudes come from (orders of magnitude; per-episode values vary
//! around these, see `grasp::Hidden`):
//! - Fruit mass and size: typical retail fruit (apple 150-250 g, 70-80 mm;
//!   plum 50-70 g; tomato 100-150 g), as in the fruit-grasping datasets.
//! - Fruit elastic moduli: whole-fruit compression moduli of the order of
//!   1-6 MPa for apple and pear, 0.2-1 MPa for tomato and citrus, collected in
//!   N. N. Mohsenin, "Physical Properties of Plant and Animal Materials"
//!   (Gordon & Breach, 1986).
//! - Friction against the sensor's coated silicone membrane: 0.2-0.5 for
//!   waxy fruit skin and smooth plastics, up to 0.8 for rubber and foam
//!   (silicone-elastomer friction literature; the membrane's reflective paint
//!   makes it less grippy than bare silicone).
//! - Foams and rubbers of the recognition set: soft polyurethane foam
//!   ~0.05-0.2 MPa, rubber ~1-5 MPa, hard plastics and wood >= 1 GPa.
//! - Water bottle: 500 ml PET bottle, ~20 g empty, 65 mm diameter.
//! - Appearance: albedo from typical skin colours; `ripening` from the
//!   colour change of ripening (green to red for tomato, green to yellow for
//!   lemon and pear, a deepening red or orange for the others); `gloss` from
//!   how shiny the surface is (waxy apple and persimmon, glossy tomato, a
//!   matte bloom on plum; glazed ceramic and glass high, paper and foam near
//!   zero). Magnitudes are judgement, not measurement: the camera cues they
//!   make are checked for their documented strength, not for a colour value.

use vitac_data::Hardness;

/// Object geometry in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Sphere {
        radius: f64,
    },
    /// Axis vertical (along the lift), grasped on its side.
    Cylinder {
        radius: f64,
        height: f64,
    },
    /// Grasped across `width` (the jaw direction); `depth` faces the camera.
    Box {
        width: f64,
        depth: f64,
        height: f64,
    },
}

impl Shape {
    pub fn name(&self) -> &'static str {
        match self {
            Shape::Sphere { .. } => "sphere",
            Shape::Cylinder { .. } => "cylinder",
            Shape::Box { .. } => "box",
        }
    }
    /// Extent across the jaws, metres.
    pub fn grasp_width(&self) -> f64 {
        match *self {
            Shape::Sphere { radius } | Shape::Cylinder { radius, .. } => 2.0 * radius,
            Shape::Box { width, .. } => width,
        }
    }
    /// Vertical extent, metres.
    pub fn height(&self) -> f64 {
        match *self {
            Shape::Sphere { radius } => 2.0 * radius,
            Shape::Cylinder { height, .. } | Shape::Box { height, .. } => height,
        }
    }
    pub fn volume(&self) -> f64 {
        match *self {
            Shape::Sphere { radius } => 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3),
            Shape::Cylinder { radius, height } => std::f64::consts::PI * radius * radius * height,
            Shape::Box {
                width,
                depth,
                height,
            } => width * depth * height,
        }
    }
    /// Principal radii of curvature of the surface at the contact, metres:
    /// (horizontal, vertical). Flat is represented by a large radius.
    pub fn contact_radii(&self) -> (f64, f64) {
        match *self {
            Shape::Sphere { radius } => (radius, radius),
            Shape::Cylinder { radius, .. } => (radius, FLAT_RADIUS),
            Shape::Box { .. } => (FLAT_RADIUS, FLAT_RADIUS),
        }
    }
    /// Uniform scale (per-episode size variation).
    pub fn scaled(&self, s: f64) -> Shape {
        match *self {
            Shape::Sphere { radius } => Shape::Sphere { radius: radius * s },
            Shape::Cylinder { radius, height } => Shape::Cylinder {
                radius: radius * s,
                height: height * s,
            },
            Shape::Box {
                width,
                depth,
                height,
            } => Shape::Box {
                width: width * s,
                depth: depth * s,
                height: height * s,
            },
        }
    }
}

/// Radius standing for a flat face: far larger than any sensor window, so the
/// contact is clipped by the window, as a flat face is on a real sensor.
pub const FLAT_RADIUS: f64 = 1.0;

/// Surface micro-texture, seen by the tactile sensor (the camera sees it as
/// colour speckle).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Texture {
    Smooth,
    /// Pores / dimples (citrus peel): bumps of `amplitude` m every `period` m.
    Dimpled {
        amplitude: f64,
        period: f64,
    },
    /// Random fine roughness (apple, plum skin; foam cells).
    Rough {
        amplitude: f64,
        period: f64,
    },
    /// Parallel ridges (bottle label ribs, knurled grips).
    Ribbed {
        amplitude: f64,
        period: f64,
    },
}

/// How an object looks to the camera (nominal; episodes vary it, see
/// `sensors::camera::Look`).
#[derive(Debug, Clone, PartialEq)]
pub struct Appearance {
    /// Linear RGB albedo in [0, 1] of a specimen of median ripeness.
    pub colour: [f64; 3],
    /// Second colour for blush / label / pattern.
    pub colour2: [f64; 3],
    /// Change of `colour` from the least to the most ripe specimen (fruit;
    /// None where colour does not follow firmness).
    pub ripening: Option<[f64; 3]>,
    /// Strength of the specular highlight of a median specimen, 0 (matte)
    /// to 1 (glazed or wet): waxy skin, glaze, gloss paint.
    pub gloss: f64,
}

/// One catalogue entry (nominal values; episodes vary them).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSpec {
    pub name: &'static str,
    pub material: &'static str,
    pub hardness: Hardness,
    pub shape: Shape,
    /// Nominal mass, kg.
    pub mass: f64,
    /// Young's modulus of the object near its surface, Pa.
    pub modulus: f64,
    pub poisson: f64,
    /// Static friction coefficient against the sensor membrane.
    pub friction: f64,
    pub appearance: Appearance,
    pub texture: Texture,
    /// Fill fraction for containers (water bottles), else None.
    pub fill: Option<f64>,
}

impl ObjectSpec {
    pub fn density(&self) -> f64 {
        self.mass / self.shape.volume()
    }
}

const fn sphere(r: f64) -> Shape {
    Shape::Sphere { radius: r }
}

/// The eight fruits of the fruit-grasping datasets (five public, three in the
/// extended set).
pub fn fruits() -> Vec<ObjectSpec> {
    use Hardness::*;
    let rough = |a: f64| Texture::Rough {
        amplitude: a,
        period: 0.6e-3,
    };
    let peel = Texture::Dimpled {
        amplitude: 25e-6,
        period: 1.0e-3,
    };
    vec![
        ObjectSpec {
            name: "apple",
            material: "fruit",
            hardness: Hard,
            shape: sphere(0.038),
            mass: 0.19,
            modulus: 4.0e6,
            poisson: 0.35,
            friction: 0.30,
            appearance: Appearance {
                colour: [0.62, 0.08, 0.06],
                colour2: [0.75, 0.62, 0.15],
                ripening: Some([0.10, -0.12, -0.02]),
                gloss: 0.5,
            },
            texture: rough(8e-6),
            fill: None,
        },
        ObjectSpec {
            name: "orange",
            material: "fruit",
            hardness: Medium,
            shape: sphere(0.039),
            mass: 0.20,
            modulus: 1.2e6,
            poisson: 0.35,
            friction: 0.38,
            appearance: Appearance {
                colour: [0.85, 0.38, 0.04],
                colour2: [0.80, 0.45, 0.08],
                ripening: Some([0.05, -0.15, -0.02]),
                gloss: 0.3,
            },
            texture: peel,
            fill: None,
        },
        ObjectSpec {
            name: "tomato",
            material: "fruit",
            hardness: Soft,
            shape: sphere(0.032),
            mass: 0.12,
            modulus: 0.45e6,
            poisson: 0.35,
            friction: 0.28,
            appearance: Appearance {
                colour: [0.78, 0.10, 0.05],
                colour2: [0.30, 0.45, 0.10],
                ripening: Some([0.30, -0.18, -0.02]),
                gloss: 0.6,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "lemon",
            material: "fruit",
            hardness: Medium,
            shape: sphere(0.029),
            mass: 0.11,
            modulus: 1.5e6,
            poisson: 0.35,
            friction: 0.36,
            appearance: Appearance {
                colour: [0.90, 0.80, 0.10],
                colour2: [0.75, 0.75, 0.15],
                ripening: Some([0.20, 0.05, -0.05]),
                gloss: 0.35,
            },
            texture: peel,
            fill: None,
        },
        ObjectSpec {
            name: "plum",
            material: "fruit",
            hardness: Soft,
            shape: sphere(0.025),
            mass: 0.065,
            modulus: 0.8e6,
            poisson: 0.35,
            friction: 0.27,
            appearance: Appearance {
                colour: [0.30, 0.07, 0.22],
                colour2: [0.40, 0.20, 0.35],
                ripening: Some([-0.12, -0.05, 0.05]),
                gloss: 0.15,
            },
            texture: rough(5e-6),
            fill: None,
        },
        ObjectSpec {
            name: "pear",
            material: "fruit",
            hardness: Hard,
            shape: sphere(0.036),
            mass: 0.18,
            modulus: 3.0e6,
            poisson: 0.35,
            friction: 0.32,
            appearance: Appearance {
                colour: [0.60, 0.68, 0.15],
                colour2: [0.55, 0.40, 0.12],
                ripening: Some([0.25, 0.05, -0.04]),
                gloss: 0.25,
            },
            texture: rough(12e-6),
            fill: None,
        },
        ObjectSpec {
            name: "persimmon",
            material: "fruit",
            hardness: Medium,
            shape: sphere(0.038),
            mass: 0.20,
            modulus: 1.5e6,
            poisson: 0.35,
            friction: 0.30,
            appearance: Appearance {
                colour: [0.90, 0.45, 0.08],
                colour2: [0.60, 0.35, 0.05],
                ripening: Some([0.05, -0.20, -0.04]),
                gloss: 0.55,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "tangerine",
            material: "fruit",
            hardness: Soft,
            shape: sphere(0.029),
            mass: 0.10,
            modulus: 0.6e6,
            poisson: 0.35,
            friction: 0.40,
            appearance: Appearance {
                colour: [0.95, 0.50, 0.05],
                colour2: [0.85, 0.45, 0.05],
                ripening: Some([0.03, -0.18, -0.02]),
                gloss: 0.3,
            },
            texture: peel,
            fill: None,
        },
    ]
}

/// Daily objects for the grasp-outcome setup (many objects, so some can be held out).
pub fn daily_objects() -> Vec<ObjectSpec> {
    use Hardness::*;
    let cyl = |r: f64, h: f64| Shape::Cylinder {
        radius: r,
        height: h,
    };
    let bx = |w: f64, d: f64, h: f64| Shape::Box {
        width: w,
        depth: d,
        height: h,
    };
    let ribs = Texture::Ribbed {
        amplitude: 30e-6,
        period: 1.5e-3,
    };
    let rough = Texture::Rough {
        amplitude: 15e-6,
        period: 0.8e-3,
    };
    vec![
        ObjectSpec {
            name: "soda-can",
            material: "aluminium",
            hardness: Hard,
            shape: cyl(0.033, 0.122),
            mass: 0.37,
            modulus: 70e9,
            poisson: 0.35,
            friction: 0.25,
            appearance: Appearance {
                colour: [0.75, 0.05, 0.05],
                colour2: [0.9, 0.9, 0.9],
                ripening: None,
                gloss: 0.7,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "mug",
            material: "ceramic",
            hardness: Hard,
            shape: cyl(0.041, 0.095),
            mass: 0.32,
            modulus: 60e9,
            poisson: 0.35,
            friction: 0.35,
            appearance: Appearance {
                colour: [0.92, 0.92, 0.88],
                colour2: [0.2, 0.3, 0.7],
                ripening: None,
                gloss: 0.6,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "paper-cup",
            material: "paper",
            hardness: Soft,
            shape: cyl(0.040, 0.090),
            mass: 0.01 + 0.20,
            modulus: 0.4e9,
            poisson: 0.35,
            friction: 0.45,
            appearance: Appearance {
                colour: [0.95, 0.95, 0.95],
                colour2: [0.8, 0.6, 0.3],
                ripening: None,
                gloss: 0.05,
            },
            texture: rough,
            fill: None,
        },
        ObjectSpec {
            name: "spray-bottle",
            material: "HDPE",
            hardness: Medium,
            shape: cyl(0.030, 0.200),
            mass: 0.45,
            modulus: 1.0e9,
            poisson: 0.35,
            friction: 0.30,
            appearance: Appearance {
                colour: [0.2, 0.5, 0.9],
                colour2: [0.9, 0.9, 0.9],
                ripening: None,
                gloss: 0.3,
            },
            texture: ribs,
            fill: None,
        },
        ObjectSpec {
            name: "glue-stick",
            material: "PP",
            hardness: Hard,
            shape: cyl(0.012, 0.090),
            mass: 0.04,
            modulus: 1.5e9,
            poisson: 0.35,
            friction: 0.30,
            appearance: Appearance {
                colour: [0.95, 0.85, 0.1],
                colour2: [0.1, 0.1, 0.1],
                ripening: None,
                gloss: 0.35,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "marker",
            material: "PP",
            hardness: Hard,
            shape: cyl(0.009, 0.130),
            mass: 0.02,
            modulus: 1.5e9,
            poisson: 0.35,
            friction: 0.28,
            appearance: Appearance {
                colour: [0.1, 0.1, 0.1],
                colour2: [0.9, 0.1, 0.1],
                ripening: None,
                gloss: 0.35,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "tennis-ball",
            material: "felt rubber",
            hardness: Medium,
            shape: sphere(0.033),
            mass: 0.058,
            modulus: 3.0e6,
            poisson: 0.35,
            friction: 0.70,
            appearance: Appearance {
                colour: [0.8, 0.9, 0.2],
                colour2: [0.95, 0.95, 0.9],
                ripening: None,
                gloss: 0.02,
            },
            texture: Texture::Rough {
                amplitude: 60e-6,
                period: 0.5e-3,
            },
            fill: None,
        },
        ObjectSpec {
            name: "foam-ball",
            material: "PU foam",
            hardness: Soft,
            shape: sphere(0.035),
            mass: 0.010,
            modulus: 0.08e6,
            poisson: 0.35,
            friction: 0.75,
            appearance: Appearance {
                colour: [0.9, 0.4, 0.6],
                colour2: [0.8, 0.3, 0.5],
                ripening: None,
                gloss: 0.02,
            },
            texture: Texture::Rough {
                amplitude: 80e-6,
                period: 0.7e-3,
            },
            fill: None,
        },
        ObjectSpec {
            name: "golf-ball",
            material: "ionomer",
            hardness: Hard,
            shape: sphere(0.0214),
            mass: 0.046,
            modulus: 50e6,
            poisson: 0.35,
            friction: 0.35,
            appearance: Appearance {
                colour: [0.97, 0.97, 0.97],
                colour2: [0.9, 0.9, 0.9],
                ripening: None,
                gloss: 0.5,
            },
            texture: Texture::Dimpled {
                amplitude: 150e-6,
                period: 3.5e-3,
            },
            fill: None,
        },
        ObjectSpec {
            name: "baseball",
            material: "leather",
            hardness: Hard,
            shape: sphere(0.037),
            mass: 0.145,
            modulus: 20e6,
            poisson: 0.35,
            friction: 0.50,
            appearance: Appearance {
                colour: [0.95, 0.93, 0.85],
                colour2: [0.8, 0.1, 0.1],
                ripening: None,
                gloss: 0.2,
            },
            texture: rough,
            fill: None,
        },
        ObjectSpec {
            name: "cereal-box",
            material: "cardboard",
            hardness: Medium,
            shape: bx(0.060, 0.190, 0.270),
            mass: 0.35,
            modulus: 0.5e9,
            poisson: 0.35,
            friction: 0.40,
            appearance: Appearance {
                colour: [0.9, 0.7, 0.1],
                colour2: [0.7, 0.1, 0.1],
                ripening: None,
                gloss: 0.08,
            },
            texture: rough,
            fill: None,
        },
        ObjectSpec {
            name: "tissue-box",
            material: "cardboard",
            hardness: Medium,
            shape: bx(0.110, 0.230, 0.090),
            mass: 0.15,
            modulus: 0.5e9,
            poisson: 0.35,
            friction: 0.40,
            appearance: Appearance {
                colour: [0.3, 0.6, 0.8],
                colour2: [0.95, 0.95, 0.95],
                ripening: None,
                gloss: 0.08,
            },
            texture: rough,
            fill: None,
        },
        ObjectSpec {
            name: "sponge",
            material: "PU foam",
            hardness: Soft,
            shape: bx(0.060, 0.090, 0.040),
            mass: 0.012,
            modulus: 0.05e6,
            poisson: 0.35,
            friction: 0.80,
            appearance: Appearance {
                colour: [0.95, 0.85, 0.2],
                colour2: [0.2, 0.6, 0.2],
                ripening: None,
                gloss: 0.02,
            },
            texture: Texture::Rough {
                amplitude: 120e-6,
                period: 1.0e-3,
            },
            fill: None,
        },
        ObjectSpec {
            name: "wood-block",
            material: "wood",
            hardness: Hard,
            shape: bx(0.050, 0.050, 0.100),
            mass: 0.15,
            modulus: 10e9,
            poisson: 0.35,
            friction: 0.45,
            appearance: Appearance {
                colour: [0.70, 0.50, 0.30],
                colour2: [0.6, 0.4, 0.2],
                ripening: None,
                gloss: 0.12,
            },
            texture: Texture::Ribbed {
                amplitude: 20e-6,
                period: 0.9e-3,
            },
            fill: None,
        },
        ObjectSpec {
            name: "soap-bar",
            material: "soap",
            hardness: Hard,
            shape: bx(0.040, 0.090, 0.060),
            mass: 0.11,
            modulus: 0.2e9,
            poisson: 0.35,
            friction: 0.22,
            appearance: Appearance {
                colour: [0.9, 0.85, 0.95],
                colour2: [0.8, 0.7, 0.9],
                ripening: None,
                gloss: 0.35,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "phone",
            material: "glass",
            hardness: Hard,
            shape: bx(0.009, 0.075, 0.150),
            mass: 0.18,
            modulus: 70e9,
            poisson: 0.35,
            friction: 0.20,
            appearance: Appearance {
                colour: [0.1, 0.1, 0.12],
                colour2: [0.3, 0.3, 0.35],
                ripening: None,
                gloss: 0.8,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "book",
            material: "paper",
            hardness: Hard,
            shape: bx(0.030, 0.150, 0.220),
            mass: 0.40,
            modulus: 2e9,
            poisson: 0.35,
            friction: 0.40,
            appearance: Appearance {
                colour: [0.2, 0.3, 0.6],
                colour2: [0.9, 0.9, 0.8],
                ripening: None,
                gloss: 0.05,
            },
            texture: rough,
            fill: None,
        },
        ObjectSpec {
            name: "rubber-duck",
            material: "PVC",
            hardness: Soft,
            shape: sphere(0.040),
            mass: 0.05,
            modulus: 1.0e6,
            poisson: 0.35,
            friction: 0.65,
            appearance: Appearance {
                colour: [0.98, 0.85, 0.05],
                colour2: [0.95, 0.45, 0.05],
                ripening: None,
                gloss: 0.45,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "water-bottle",
            material: "PET",
            hardness: Medium,
            shape: cyl(0.0325, 0.210),
            mass: 0.30,
            modulus: 2.0e9,
            poisson: 0.35,
            friction: 0.30,
            appearance: Appearance {
                colour: [0.75, 0.85, 0.95],
                colour2: [0.3, 0.5, 0.9],
                ripening: None,
                gloss: 0.6,
            },
            texture: ribs,
            fill: None,
        },
        ObjectSpec {
            name: "shampoo",
            material: "HDPE",
            hardness: Medium,
            shape: cyl(0.028, 0.180),
            mass: 0.35,
            modulus: 1.0e9,
            poisson: 0.35,
            friction: 0.22,
            appearance: Appearance {
                colour: [0.1, 0.6, 0.6],
                colour2: [0.95, 0.95, 0.95],
                ripening: None,
                gloss: 0.3,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "banana-toy",
            material: "PVC",
            hardness: Soft,
            shape: cyl(0.018, 0.160),
            mass: 0.06,
            modulus: 2.0e6,
            poisson: 0.35,
            friction: 0.55,
            appearance: Appearance {
                colour: [0.95, 0.85, 0.2],
                colour2: [0.4, 0.3, 0.1],
                ripening: None,
                gloss: 0.45,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "chips-tube",
            material: "cardboard",
            hardness: Medium,
            shape: cyl(0.038, 0.230),
            mass: 0.19,
            modulus: 0.5e9,
            poisson: 0.35,
            friction: 0.35,
            appearance: Appearance {
                colour: [0.8, 0.1, 0.1],
                colour2: [0.95, 0.8, 0.2],
                ripening: None,
                gloss: 0.08,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "tape-roll",
            material: "plastic",
            hardness: Hard,
            shape: cyl(0.024, 0.025),
            mass: 0.03,
            modulus: 2e9,
            poisson: 0.35,
            friction: 0.40,
            appearance: Appearance {
                colour: [0.85, 0.80, 0.6],
                colour2: [0.6, 0.55, 0.4],
                ripening: None,
                gloss: 0.4,
            },
            texture: Texture::Smooth,
            fill: None,
        },
        ObjectSpec {
            name: "steel-can",
            material: "steel",
            hardness: Hard,
            shape: cyl(0.037, 0.110),
            mass: 0.42,
            modulus: 200e9,
            poisson: 0.35,
            friction: 0.28,
            appearance: Appearance {
                colour: [0.75, 0.75, 0.78],
                colour2: [0.2, 0.6, 0.2],
                ripening: None,
                gloss: 0.6,
            },
            texture: Texture::Ribbed {
                amplitude: 100e-6,
                period: 4.0e-3,
            },
            fill: None,
        },
    ]
}

/// The 27 recognition objects: 3 shapes x 3 hardness levels x 3 instances
/// (sizes and colours differ between instances; colour does not encode hardness).
pub fn recognition_objects() -> Vec<ObjectSpec> {
    let mut out = Vec::with_capacity(27);
    let palette = [
        [0.80, 0.20, 0.20],
        [0.20, 0.55, 0.80],
        [0.25, 0.70, 0.30],
        [0.85, 0.75, 0.20],
        [0.55, 0.30, 0.70],
        [0.90, 0.50, 0.15],
        [0.35, 0.35, 0.35],
        [0.90, 0.90, 0.85],
        [0.60, 0.40, 0.25],
    ];
    let names = ["sphere", "cylinder", "box"];
    for (si, shape_name) in names.iter().enumerate() {
        for h in Hardness::ALL {
            // (material, modulus Pa, friction, density kg/m^3, gloss, texture)
            let (material, modulus, friction, density, gloss, texture) = match h {
                Hardness::Soft => (
                    "foam",
                    0.08e6,
                    0.75,
                    60.0,
                    0.02,
                    Texture::Rough {
                        amplitude: 100e-6,
                        period: 0.9e-3,
                    },
                ),
                Hardness::Medium => (
                    "rubber",
                    2.0e6,
                    0.65,
                    1100.0,
                    0.15,
                    Texture::Rough {
                        amplitude: 15e-6,
                        period: 0.6e-3,
                    },
                ),
                Hardness::Hard => ("plastic", 2.0e9, 0.35, 900.0, 0.4, Texture::Smooth),
            };
            for inst in 0..3 {
                let s = [0.85, 1.0, 1.15][inst];
                let shape = match si {
                    0 => Shape::Sphere { radius: 0.030 * s },
                    1 => Shape::Cylinder {
                        radius: 0.025 * s,
                        height: 0.080 * s,
                    },
                    _ => Shape::Box {
                        width: 0.050 * s,
                        depth: 0.050 * s,
                        height: 0.060 * s,
                    },
                };
                let ci = (si * 3 + h.index() * 2 + inst * 4) % palette.len();
                let name: &'static str =
                    Box::leak(format!("{shape_name}-{}-{}", h.name(), inst + 1).into_boxed_str());
                let mass = (density * shape.volume()).max(0.005);
                out.push(ObjectSpec {
                    name,
                    material,
                    hardness: h,
                    shape,
                    mass,
                    modulus,
                    poisson: 0.35,
                    friction,
                    appearance: Appearance {
                        colour: palette[ci],
                        colour2: palette[(ci + 4) % 9],
                        ripening: None,
                        gloss,
                    },
                    texture,
                    fill: None,
                });
            }
        }
    }
    out
}

/// A 500 ml PET water bottle at three fill levels (empty, half, full).
pub fn bottles() -> Vec<ObjectSpec> {
    let shape = Shape::Cylinder {
        radius: 0.0325,
        height: 0.210,
    };
    [
        ("bottle-empty", 0.0, Hardness::Soft),
        ("bottle-half", 0.5, Hardness::Medium),
        ("bottle-full", 1.0, Hardness::Hard),
    ]
    .into_iter()
    .map(|(name, fill, hardness)| {
        // 20 g of PET plus 500 g of water when full. The thin wall is
        // compliant when empty; water pressure stiffens it as it fills
        // (an effective, not a material, modulus).
        ObjectSpec {
            name,
            material: "PET + water",
            hardness,
            shape,
            mass: 0.020 + 0.5 * fill,
            modulus: 0.6e6 + 2.4e6 * fill,
            poisson: 0.35,
            friction: 0.30,
            appearance: Appearance {
                colour: [0.80, 0.88, 0.95],
                colour2: [0.25, 0.45, 0.85],
                ripening: None,
                gloss: 0.6,
            },
            texture: Texture::Ribbed {
                amplitude: 40e-6,
                period: 2.0e-3,
            },
            fill: Some(fill),
        }
    })
    .collect()
}

/// Every object the simulator knows, by name.
pub fn catalogue() -> Vec<ObjectSpec> {
    let mut all = fruits();
    all.extend(daily_objects());
    all.extend(recognition_objects());
    all.extend(bottles());
    all
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_has_what_the_setups_need() {
        assert_eq!(fruits().len(), 8);
        assert_eq!(recognition_objects().len(), 27);
        assert_eq!(bottles().len(), 3);
        assert!(daily_objects().len() >= 20);
        let names: std::collections::BTreeSet<_> = catalogue().iter().map(|o| o.name).collect();
        assert_eq!(names.len(), catalogue().len(), "names are unique");
        // Densities stay physical: foam ~ 10-100 kg/m^3, fruit ~ 800-1000, metal cans < 3000 (hollow).
        for o in catalogue() {
            let d = o.density();
            assert!((5.0..3000.0).contains(&d), "{} has density {d}", o.name);
        }
        for f in fruits() {
            assert!(
                (750.0..1100.0).contains(&f.density()),
                "{} density {}",
                f.name,
                f.density()
            );
        }
    }
}
