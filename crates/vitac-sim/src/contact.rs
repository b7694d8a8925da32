//! Contact mechanics of a soft sensor pad pressed against an object.
//!
//! The pad (GelSight/DIGIT gel, or a taxel skin) is a thin elastomer layer,
//! bonded to a rigid back, usually much softer than the object. We model it
//! as a thin bonded incompressible layer in series with a Hertzian object:
//!
//! - Thin bonded incompressible layer (thickness h, modulus E_g, shear
//!   modulus G = E_g/3) indented by a rigid paraboloid of radius R. The
//!   layer's pressure obeys (h^3 / 3G) lap(p) = -w with w = delta - r^2/2R,
//!   p = dp/dr = 0 at the contact edge. Solving it gives
//!   p(r) = p0 (1 - r^2/a^2)^2, p0 = 3P / (pi a^2), delta_g = a^2 / 4R and
//!   P = pi E_g a^6 / (96 R h^3), i.e. a = (96 R h^3 P / (pi E_g))^(1/6)
//!   (cf. K. L. Johnson, Contact Mechanics, 1985, sec. 5.9 for thin layers).
//!   Note delta_g < a^2/2R: the incompressible gel bulges up at the edge.
//! - The object deforms as a Hertzian body against a flat: a_h =
//!   (3PR / 4E*)^(1/3), delta_o = a_h^2 / R, E* = E / (1 - nu^2).
//! - In series, the same load passes through both; the contact radius is
//!   taken as sqrt(a_g^2 + a_h^2), which reduces to either limit when the other
//!   body is rigid (an interpolation, not an exact solution).
//! - Non-spherical surfaces use the equivalent radius sqrt(Rx Ry) and an
//!   elliptical contact with semi-axes in the ratio sqrt(Rx / Ry).
//! - The contact is clipped to the sensor window; the load the clipped part
//!   no longer carries raises the pressure over the rest (flat faces press on
//!   the whole window).
//!
//! Tangential and torsional behaviour:
//! - Shear stiffness of the thin layer: k_t = G A / h.
//! - Cattaneo-Mindlin partial slip for monotonically rising Q at constant P:
//!   stick radius c = a (1 - Q / (mu P))^(1/3).
//! - Torsional friction limit for the thin-layer pressure profile:
//!   M_max = mu * int p r dA = (48/105) mu P a ~= 0.457 mu P a.
//! - Combined translation and rotation slip when
//!   (Q / mu P)^2 + (M / M_max)^2 >= 1 (elliptical limit surface).

/// The sensor pad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pad {
    /// Young's modulus of the elastomer, Pa (GelSight gels: ~0.1-1 MPa).
    pub modulus: f64,
    /// Layer thickness, m.
    pub thickness: f64,
    /// Sensing window, m: (width along the gel's x, height along y = vertical).
    pub window: (f64, f64),
    /// Tangential compliance over the bonded thin-layer estimate (>= 1). The
    /// bonded-layer G A / h is stiffer than real pads, whose coated membrane and
    /// surrounding gel let the markers travel a few tenths of a millimetre
    /// (several pixels at 640 x 480) before slip at a few newtons, as marker
    /// tracking on GelSight shows; this factor calibrates to that magnitude.
    pub shear_compliance: f64,
}

impl Pad {
    /// GelSight-style pad: 0.2 MPa gel, 3 mm thick, 24 x 18 mm window.
    pub fn gelsight() -> Self {
        Pad {
            modulus: 0.2e6,
            thickness: 3.0e-3,
            window: (24e-3, 18e-3),
            shear_compliance: 5.0,
        }
    }
    /// DIGIT-style pad: stiffer, thinner elastomer, 19 x 16 mm window (landscape here).
    pub fn digit() -> Self {
        Pad {
            modulus: 0.35e6,
            thickness: 2.5e-3,
            window: (19e-3, 16e-3),
            shear_compliance: 5.0,
        }
    }
    /// Silicone skin over a 4 x 4 taxel grid (XELA uSkin-like), 4.7 mm pitch.
    pub fn taxel_skin() -> Self {
        Pad {
            modulus: 0.8e6,
            thickness: 2.0e-3,
            window: (18.8e-3, 18.8e-3),
            shear_compliance: 1.0,
        }
    }
    pub fn shear_modulus(&self) -> f64 {
        self.modulus / 3.0
    }
    /// Shear modulus seen by tangential and torsional loads (with the compliance factor).
    pub fn tangential_shear_modulus(&self) -> f64 {
        self.shear_modulus() / self.shear_compliance.max(1.0)
    }
}

/// The normal contact at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Contact {
    /// Normal load, N.
    pub load: f64,
    /// Semi-axes of the unclipped elliptical contact, m (x horizontal, y vertical).
    pub ax: f64,
    pub ay: f64,
    /// Semi-extents after clipping to the window, m.
    pub cx: f64,
    pub cy: f64,
    /// Peak pressure after the clipping correction, Pa.
    pub p0: f64,
    /// Gel indentation at the centre, m.
    pub delta_gel: f64,
    /// Object indentation, m.
    pub delta_obj: f64,
    /// Clipped contact area, m^2.
    pub area: f64,
}

impl Contact {
    /// Equivalent contact radius of the clipped patch, m.
    pub fn radius(&self) -> f64 {
        (self.area / std::f64::consts::PI).sqrt()
    }
    /// Pressure at (x, y) relative to the contact centre, Pa (0 outside the window).
    pub fn pressure(&self, x: f64, y: f64) -> f64 {
        if self.load <= 0.0 || x.abs() > self.cx || y.abs() > self.cy {
            return 0.0;
        }
        let rho2 = (x / self.ax).powi(2) + (y / self.ay).powi(2);
        if rho2 >= 1.0 {
            0.0
        } else {
            self.p0 * (1.0 - rho2).powi(2)
        }
    }
    /// Per-finger approach (gel plus object indentation), m.
    pub fn approach(&self) -> f64 {
        self.delta_gel + self.delta_obj
    }
    /// Tangential stiffness of the pad over the contact, N/m.
    pub fn shear_stiffness(&self, pad: &Pad) -> f64 {
        pad.tangential_shear_modulus() * self.area / pad.thickness
    }
    /// Torsional friction limit divided by the friction coefficient, N m.
    pub fn torsion_limit_per_mu(&self) -> f64 {
        48.0 / 105.0 * self.load * self.radius()
    }
}

/// Object surface at the contact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    /// Radii of curvature (horizontal, vertical), m.
    pub radii: (f64, f64),
    /// Young's modulus, Pa.
    pub modulus: f64,
    pub poisson: f64,
}

/// Solves the normal contact for load `load` (N) per finger.
pub fn normal_contact(load: f64, surface: &Surface, pad: &Pad) -> Contact {
    if load <= 0.0 {
        return Contact::default();
    }
    let (rx, ry) = surface.radii;
    let r_eq = (rx * ry).sqrt();
    let h = pad.thickness;
    let a_gel =
        (96.0 * r_eq * h.powi(3) * load / (std::f64::consts::PI * pad.modulus)).powf(1.0 / 6.0);
    let e_star = surface.modulus / (1.0 - surface.poisson * surface.poisson);
    let a_obj = (3.0 * load * r_eq / (4.0 * e_star)).cbrt();
    let a = (a_gel * a_gel + a_obj * a_obj).sqrt();
    let ax = a * (rx / r_eq).sqrt();
    let ay = a * (ry / r_eq).sqrt();
    let cx = ax.min(pad.window.0 / 2.0);
    let cy = ay.min(pad.window.1 / 2.0);
    let carried = clipped_fraction(cx / ax, cy / ay);
    let p0 = 3.0 * load / (std::f64::consts::PI * ax * ay) / carried;
    // Thin-layer pressure scales with delta^2 at fixed geometry (p0 = k R delta^2 / 2),
    // so the clipped layer indents by 1/sqrt(carried) more.
    let delta_gel = a_gel * a_gel / (4.0 * r_eq) / carried.sqrt();
    let delta_obj = a_obj * a_obj / r_eq;
    let area = clipped_area(ax, ay, cx, cy);
    Contact {
        load,
        ax,
        ay,
        cx,
        cy,
        p0,
        delta_gel,
        delta_obj,
        area,
    }
}

/// Fraction of int (1 - rho^2)^2 dA over the unit disc that lies in |x| <= fx, |y| <= fy.
fn clipped_fraction(fx: f64, fy: f64) -> f64 {
    if fx >= 1.0 && fy >= 1.0 {
        return 1.0;
    }
    // Midpoint rule over the clipped quarter; 24^2 cells keep the error < 0.5 %.
    let n = 24;
    let (mut inside, mut total) = (0.0, 0.0);
    for i in 0..n {
        let x = (i as f64 + 0.5) / n as f64;
        for j in 0..n {
            let y = (j as f64 + 0.5) / n as f64;
            let rho2 = x * x + y * y;
            if rho2 < 1.0 {
                let w = (1.0 - rho2).powi(2);
                total += w;
                if x <= fx && y <= fy {
                    inside += w;
                }
            }
        }
    }
    (inside / total).max(1e-6)
}

/// Area of an ellipse (semi-axes ax, ay) clipped to |x| <= cx, |y| <= cy.
fn clipped_area(ax: f64, ay: f64, cx: f64, cy: f64) -> f64 {
    if cx >= ax && cy >= ay {
        return std::f64::consts::PI * ax * ay;
    }
    let n = 32;
    let mut inside = 0usize;
    for i in 0..n {
        let x = (i as f64 + 0.5) / n as f64 * cx;
        for j in 0..n {
            let y = (j as f64 + 0.5) / n as f64 * cy;
            if (x / ax).powi(2) + (y / ay).powi(2) < 1.0 {
                inside += 1;
            }
        }
    }
    4.0 * cx * cy * inside as f64 / (n * n) as f64
}

/// Per-finger load needed for a given per-finger approach (m), by bisection.
pub fn load_for_approach(approach: f64, surface: &Surface, pad: &Pad) -> f64 {
    if approach <= 0.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    while normal_contact(hi, surface, pad).approach() < approach && hi < 1e4 {
        hi *= 2.0;
    }
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if normal_contact(mid, surface, pad).approach() < approach {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Cattaneo-Mindlin stick radius ratio c/a for tangential load `q` at normal
/// load `p` and friction `mu` (0 when in gross slip).
pub fn stick_ratio(q: f64, p: f64, mu: f64) -> f64 {
    if p <= 0.0 {
        return 0.0;
    }
    let u = (q.abs() / (mu * p)).min(1.0);
    (1.0 - u).cbrt()
}

/// Utilisation of the combined translation-torsion friction limit (>= 1 slips).
pub fn friction_utilisation(q: f64, moment: f64, contact: &Contact, mu: f64) -> f64 {
    if contact.load <= 0.0 {
        return f64::INFINITY;
    }
    let qt = q / (mu * contact.load);
    let mt = moment / (mu * contact.torsion_limit_per_mu());
    (qt * qt + mt * mt).sqrt()
}

/// Force per finger needed to hold mass `m` under vertical acceleration `a`
/// with two fingers of friction `mu`: F_min = m (g + a) / (2 mu).
pub fn min_grip_force(m: f64, a: f64, mu: f64) -> f64 {
    m * (G + a) / (2.0 * mu)
}

/// Standard gravity, m/s^2.
pub const G: f64 = 9.81;

#[cfg(test)]
mod tests {
    use super::*;

    fn apple() -> Surface {
        Surface {
            radii: (0.038, 0.038),
            modulus: 4.0e6,
            poisson: 0.35,
        }
    }

    #[test]
    fn thin_layer_closed_form_matches_hand_computation() {
        // Rigid ball (huge modulus) on a wide pad: a = (96 R h^3 P / (pi E))^(1/6).
        let pad = Pad {
            modulus: 0.2e6,
            thickness: 3e-3,
            window: (1.0, 1.0),
            shear_compliance: 1.0,
        };
        let rigid = Surface {
            radii: (0.01, 0.01),
            modulus: 1e15,
            poisson: 0.3,
        };
        let c = normal_contact(2.0, &rigid, &pad);
        // By hand: 96 * 0.01 * 2.7e-8 * 2 / (pi * 2e5) = 8.2506e-14; ^(1/6) = 6.5980e-3 m.
        assert!((c.ax - 6.5980e-3).abs() < 1e-6, "a = {}", c.ax);
        // Force balance: integral of p0 (1 - r^2/a^2)^2 over the disc = p0 pi a^2 / 3 = P.
        let integral = c.p0 * std::f64::consts::PI * c.ax * c.ay / 3.0;
        assert!((integral - 2.0).abs() < 1e-9);
        assert!((c.delta_gel - c.ax * c.ax / (4.0 * 0.01)).abs() < 1e-8);
    }

    #[test]
    fn more_normal_force_gives_a_larger_contact() {
        let pad = Pad::gelsight();
        let mut last = 0.0;
        for f in [0.5, 1.0, 2.0, 4.0, 8.0, 16.0] {
            let c = normal_contact(f, &apple(), &pad);
            assert!(c.radius() > last, "radius did not grow at {f} N");
            assert!(c.approach() > 0.0);
            last = c.radius();
        }
        // Unclipped thin-layer scaling a ~ P^(1/6) (object rigid): doubling P gives 2^(1/6).
        let rigid = Surface {
            radii: (0.02, 0.02),
            modulus: 1e15,
            poisson: 0.3,
        };
        let big = Pad {
            window: (1.0, 1.0),
            ..Pad::gelsight()
        };
        let r1 = normal_contact(1.0, &rigid, &big).radius();
        let r2 = normal_contact(2.0, &rigid, &big).radius();
        assert!((r2 / r1 - 2f64.powf(1.0 / 6.0)).abs() < 1e-6);
    }

    #[test]
    fn clipping_raises_pressure_and_keeps_the_load() {
        let pad = Pad::gelsight();
        let flat = Surface {
            radii: (crate::objects::FLAT_RADIUS, crate::objects::FLAT_RADIUS),
            modulus: 1e9,
            poisson: 0.3,
        };
        let c = normal_contact(5.0, &flat, &pad);
        assert!(c.cx <= 12e-3 + 1e-12 && c.cy <= 9e-3 + 1e-12);
        assert!(c.ax > c.cx, "a flat face is clipped by the window");
        // Numerically integrate the clipped pressure: it must carry the full load.
        let n = 200;
        let mut total = 0.0;
        for i in 0..n {
            for j in 0..n {
                let x = -c.cx + (i as f64 + 0.5) * 2.0 * c.cx / n as f64;
                let y = -c.cy + (j as f64 + 0.5) * 2.0 * c.cy / n as f64;
                total += c.pressure(x, y);
            }
        }
        total *= 4.0 * c.cx * c.cy / (n * n) as f64;
        assert!(
            (total - 5.0).abs() < 0.05,
            "clipped pressure carries {total} N"
        );
    }

    #[test]
    fn softer_object_indents_more_and_load_for_approach_inverts() {
        let pad = Pad::gelsight();
        let soft = Surface {
            modulus: 0.4e6,
            ..apple()
        };
        assert!(
            normal_contact(5.0, &soft, &pad).approach()
                > normal_contact(5.0, &apple(), &pad).approach()
        );
        let c = normal_contact(7.0, &apple(), &pad);
        let back = load_for_approach(c.approach(), &apple(), &pad);
        assert!((back - 7.0).abs() < 1e-6);
    }

    #[test]
    fn cattaneo_mindlin_and_friction_limits() {
        assert_eq!(stick_ratio(0.0, 5.0, 0.5), 1.0);
        // Q / mu P = 0.875 -> c/a = 0.125^(1/3) = 0.5.
        assert!((stick_ratio(0.875 * 2.5, 5.0, 0.5) - 0.5).abs() < 1e-12);
        assert_eq!(stick_ratio(3.0, 5.0, 0.5), 0.0);
        // F_min = m (g + a) / (2 mu): heavier or slipperier needs more.
        assert!((min_grip_force(0.2, 0.0, 0.5) - 1.962).abs() < 1e-9);
        assert!(min_grip_force(0.3, 0.0, 0.5) > min_grip_force(0.2, 0.0, 0.5));
        assert!(min_grip_force(0.2, 0.0, 0.3) > min_grip_force(0.2, 0.0, 0.5));
        let c = normal_contact(4.0, &apple(), &Pad::gelsight());
        let pure = friction_utilisation(1.0, 0.0, &c, 0.5);
        assert!((pure - 0.5).abs() < 1e-12);
        assert!(
            friction_utilisation(1.0, 0.002, &c, 0.5) > pure,
            "a moment uses friction capacity"
        );
    }
}
