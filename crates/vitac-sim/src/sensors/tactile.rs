//! GelSight / DIGIT-style photometric tactile images.
//!
//! The gel surface's indentation field is built from the contact: inside the
//! contact it takes the object's shape (its paraboloid, clipped to the
//! window) plus its surface texture, shifted by the object's slide; outside,
//! the incompressible layer's bulge decays over about one gel thickness. The
//! image is rendered from the surface normals under three coloured
//! directional lights (Lambertian, relative to the flat gel), over a sensor
//! background with vignetting, so the opaque membrane hides the object's
//! colour. A printed marker grid moves with the in-plane displacement field:
//! outward under normal load, with the object in the stick region under
//! shear while the slip annulus lags, and with the pad's twist.
//!
//! Reference magnitudes (real GelSight photos of a ball pressed into the gel,
//! from the `taxim` calibration pack, MIT licence; checked by statistics, not
//! used at run time): no-contact background about (152, 143, 150) at the
//! centre, falling to (0.67, 0.85, 0.90) of that in the corners; contact
//! colour shifts up to about +-75 grey levels at the steepest slopes; red
//! brightens on the right flank of a dent, green on the top, blue on the
//! bottom; residual noise about 1 grey level at 640 x 480, so about 0.5 after
//! the averaging that brings a frame down to 200 x 150.

use vitac_data::rng::Rng;

use super::{to_u8, NoiseCursor, Tile};
use crate::contact::Pad;
use crate::grasp::State;
use crate::objects::Texture;

/// Fraction of the ideal incompressible thin-layer bulge a real gel shows.
const BULGE: f64 = 0.35;

/// Tactile sensor configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct TactileConfig {
    /// Sensor model written into the stream: `gelsight` or `digit`.
    pub sensor: &'static str,
    pub width: usize,
    pub height: usize,
    pub rate_hz: f64,
    pub pad: Pad,
    /// Background at the image centre, grey levels.
    pub background: [f32; 3],
    /// Brightness of the corner squares (1/8 of the width) over the centre
    /// third, per channel: the statistic measured on the reference photos.
    pub vignette: [f32; 3],
    /// In-plane light directions (unit, image coordinates, y down) of R, G, B.
    pub light_dirs: [(f32, f32); 3],
    /// Light elevation above the gel plane, radians.
    pub light_elevation: f32,
    /// Marker grid spacing, m (0: no markers).
    pub marker_spacing: f64,
    pub marker_radius: f64,
    /// Gaussian pixel noise, grey levels.
    pub noise: f32,
}

impl TactileConfig {
    /// GelSight-style sensor: 200 x 150 at 30 Hz over a 24 x 18 mm window.
    pub fn gelsight() -> Self {
        TactileConfig {
            sensor: "gelsight",
            width: 200,
            height: 150,
            rate_hz: 30.0,
            pad: Pad::gelsight(),
            background: [152.0, 143.0, 150.0],
            vignette: [0.67, 0.85, 0.90],
            // Flanks facing a light brighten in its colour: red on the right
            // flank (surface normal tilted left), green top, blue bottom.
            light_dirs: [(-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)],
            light_elevation: 35f32.to_radians(),
            marker_spacing: 2.0e-3,
            marker_radius: 0.28e-3,
            noise: 0.5,
        }
    }
    /// DIGIT-style sensor: LEDs at other positions, stronger vignetting.
    pub fn digit() -> Self {
        TactileConfig {
            sensor: "digit",
            pad: Pad::digit(),
            background: [137.0, 112.0, 146.0],
            vignette: [0.45, 0.80, 0.65],
            light_dirs: [(0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)],
            light_elevation: 32f32.to_radians(),
            marker_spacing: 1.6e-3,
            marker_radius: 0.22e-3,
            noise: 0.6,
            ..Self::gelsight()
        }
    }
    /// Metres per pixel.
    pub fn pixel(&self) -> f64 {
        self.pad.window.0 / self.width as f64
    }
}

/// Per-frame constants of the depth field.
struct DepthConsts {
    inv_ax2: f64,
    inv_ay2: f64,
    inv_2rx: f64,
    inv_2ry: f64,
    /// Equivalent contact radius, m.
    a: f64,
    /// Decay length of the rim outside the contact, m.
    len: f64,
    /// Depth at the contact edge (negative: raised), m.
    z_edge: f64,
    /// Linear coefficient that makes the rim leave the edge with the object's slope.
    lin: f64,
}

/// Per-episode rendering state of one tactile sensor.
pub struct TactileScene {
    cfg: TactileConfig,
    background: Vec<f32>,
    texture: Option<(Tile, f64)>,
    /// Contact centre in the window, m from the window centre.
    centre: (f64, f64),
    /// Surface curvature radii (x, y), m.
    radii: (f64, f64),
    markers: Vec<(f64, f64)>,
    /// Per-episode gain of the lights (sensor-to-sensor and LED variation).
    gain: f32,
}

impl TactileScene {
    pub fn new(cfg: &TactileConfig, texture: &Texture, radii: (f64, f64), rng: &mut Rng) -> Self {
        let (w, h) = (cfg.width, cfg.height);
        let tint: [f32; 3] = [
            rng.range(0.97, 1.03) as f32,
            rng.range(0.97, 1.03) as f32,
            rng.range(0.97, 1.03) as f32,
        ];
        // Quadratic falloff 1 - k r^2 (r^2 = 1 at the corner) whose corner squares
        // (mean r^2 ~ 0.73) over the centre third (mean r^2 ~ 0.037) give `vignette`.
        let falloff = cfg.vignette.map(|t| (1.0 - t) / (0.73 - 0.037 * t));
        let mut background = vec![0f32; w * h * 3];
        for j in 0..h {
            let yn = (j as f32 + 0.5) / h as f32 * 2.0 - 1.0;
            for i in 0..w {
                let xn = (i as f32 + 0.5) / w as f32 * 2.0 - 1.0;
                let r2 = (xn * xn + yn * yn) / 2.0;
                for c in 0..3 {
                    let v = 1.0 - falloff[c] * r2;
                    // A faint LED gradient toward the bottom, as on the reference frames.
                    let grad = [-6.0 * yn, 0.0, 5.0 * yn][c];
                    background[(j * w + i) * 3 + c] = cfg.background[c] * v * tint[c] + grad;
                }
            }
        }
        let texture = match *texture {
            Texture::Smooth => None,
            Texture::Rough { amplitude, period } => {
                Some((Tile::waves(rng, 128, period / 6.0, period, 32), amplitude))
            }
            Texture::Dimpled { amplitude, period } => {
                Some((Tile::waves(rng, 128, period / 6.0, period, 4), amplitude))
            }
            Texture::Ribbed { amplitude, period } => {
                let n = 128;
                let spacing = period / 8.0;
                let v = (0..n * n)
                    .map(|k| {
                        ((k / n) as f64 / 8.0 * std::f64::consts::TAU).sin() as f32
                            * std::f32::consts::SQRT_2
                    })
                    .collect();
                Some((Tile { n, spacing, v }, amplitude))
            }
        };
        let (ww, wh) = cfg.pad.window;
        let mut markers = Vec::new();
        if cfg.marker_spacing > 0.0 {
            let nx = (ww / cfg.marker_spacing).floor() as i64;
            let ny = (wh / cfg.marker_spacing).floor() as i64;
            for j in 0..ny {
                for i in 0..nx {
                    let x = (i as f64 - (nx - 1) as f64 / 2.0) * cfg.marker_spacing;
                    let y = (j as f64 - (ny - 1) as f64 / 2.0) * cfg.marker_spacing;
                    markers.push((x, y));
                }
            }
        }
        // Where on the window the object lands varies a little from grasp to grasp.
        let centre = (
            rng.gauss(0.0, 0.8e-3).clamp(-2e-3, 2e-3),
            rng.gauss(0.0, 0.8e-3).clamp(-2e-3, 2e-3),
        );
        TactileScene {
            cfg: cfg.clone(),
            background,
            texture,
            centre,
            radii,
            markers,
            gain: rng.range(0.9, 1.1) as f32,
        }
    }

    /// Indentation depth into the gel (m, positive into the gel) at window
    /// point (x, y), with per-frame constants `k`.
    #[inline]
    fn depth(&self, s: &State, k: &DepthConsts, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.centre.0, y - self.centre.1);
        let rho2 = dx * dx * k.inv_ax2 + dy * dy * k.inv_ay2;
        if rho2 < 1.0 {
            let shape = s.contact.delta_gel - dx * dx * k.inv_2rx - dy * dy * k.inv_2ry;
            let tex = match &self.texture {
                Some((tile, amp)) => {
                    amp * tile.sample(dx - s.surface_offset.0, dy - s.surface_offset.1) as f64
                        * ((1.0 - rho2).min(0.3) / 0.3)
                }
                None => 0.0,
            };
            // The raised rim (negative depth) keeps a fraction of the ideal bulge, see below.
            shape.max(BULGE * shape) + tex
        } else {
            // Outside, the raised gel returns to its rest level over about half a gel
            // thickness, leaving the contact edge with the object's slope (the
            // pressure is C1 at the edge). An ideal incompressible thin layer would
            // bulge by the full a^2/4R; real gels (nu ~ 0.45-0.49, finite pads) bulge
            // far less, so the ring keeps a fraction BULGE of it.
            let dist = (rho2.sqrt() - 1.0) * k.a;
            if dist > 6.0 * k.len {
                return 0.0;
            }
            (k.z_edge + k.lin * dist) * (-dist / k.len).exp()
        }
    }

    /// In-plane displacement (m) of the gel surface point at rest position (x, y).
    pub fn displacement(&self, s: &State, x: f64, y: f64) -> (f64, f64) {
        let c = &s.contact;
        if c.load <= 0.0 {
            return (0.0, 0.0);
        }
        let (dx, dy) = (x - self.centre.0, y - self.centre.1);
        let rho = ((dx / c.ax).powi(2) + (dy / c.ay).powi(2)).sqrt();
        let r = (dx * dx + dy * dy).sqrt().max(1e-9);
        let h = self.cfg.pad.thickness;
        let a = (c.ax * c.ay).sqrt();
        let outside = (-(rho - 1.0).max(0.0) * a / h).exp();
        // Normal load: incompressible flow pushes the surface outward, peaking inside the contact.
        let ur = if rho < 1.0 {
            1.2 * c.delta_gel * rho * (1.0 - rho * rho)
        } else {
            0.0
        };
        // Shear: the stick region moves with the object; the slip annulus lags.
        let stick = s.stick_ratio;
        let f = if rho <= stick {
            1.0
        } else if rho < 1.0 {
            1.0 - 0.6 * (rho - stick) / (1.0 - stick).max(1e-6)
        } else {
            0.4 * outside
        };
        let twist = s.twist * if rho < 1.0 { 1.0 } else { outside };
        (
            ur * dx / r + f * s.shear.0 - twist * dy,
            ur * dy / r + f * s.shear.1 + twist * dx,
        )
    }

    /// Renders one frame into `out` (`[H, W, 3]` bytes).
    pub fn render(&self, s: &State, noise: &mut NoiseCursor, out: &mut [u8]) {
        let cfg = &self.cfg;
        let (w, h) = (cfg.width, cfg.height);
        let px = cfg.pixel();
        let x_of = |i: usize| (i as f64 + 0.5 - w as f64 / 2.0) * px;
        let y_of = |j: usize| (j as f64 + 0.5 - h as f64 / 2.0) * px;
        // Depth map over the image (plus a one-pixel border for gradients).
        let mut depth = vec![0f32; (w + 2) * (h + 2)];
        let active = s.contact.load > 0.0;
        if active {
            let c = &s.contact;
            let a = (c.ax * c.ay).sqrt();
            let r = (self.radii.0 * self.radii.1).sqrt().max(1e-6);
            let len = 0.5 * cfg.pad.thickness;
            let z_edge = BULGE * (c.delta_gel - a * a / (2.0 * r)).min(0.0);
            let k = DepthConsts {
                inv_ax2: 1.0 / (c.ax * c.ax),
                inv_ay2: 1.0 / (c.ay * c.ay),
                inv_2rx: 0.5 / self.radii.0,
                inv_2ry: 0.5 / self.radii.1,
                a,
                len,
                z_edge,
                lin: -BULGE * a / r + z_edge / len,
            };
            for j in 0..h + 2 {
                let y = y_of(j) - px;
                for i in 0..w + 2 {
                    depth[j * (w + 2) + i] = self.depth(s, &k, x_of(i) - px, y) as f32;
                }
            }
        }
        let el = cfg.light_elevation;
        let (ce, se) = (el.cos(), el.sin());
        let inv2px = 1.0 / (2.0 * px as f32);
        // Shading factors first, then one pass over the channels that
        // vectorises; without contact the gel is flat and every factor is 1
        // (exactly: the Lambert ratio is se / se).
        let mut shade = vec![1f32; w * h * 3];
        if active {
            for (j, row) in shade.chunks_exact_mut(w * 3).enumerate() {
                for (i, px_shade) in row.chunks_exact_mut(3).enumerate() {
                    let k = (j + 1) * (w + 2) + (i + 1);
                    let gx = (depth[k + 1] - depth[k - 1]) * inv2px;
                    let gy = (depth[k + w + 2] - depth[k - w - 2]) * inv2px;
                    // Gel height is minus the depth: normal ~ (dz/dx, dz/dy, 1) in image axes.
                    let inv_n = 1.0 / (1.0 + gx * gx + gy * gy).sqrt();
                    for (f, &(lx, ly)) in px_shade.iter_mut().zip(&cfg.light_dirs) {
                        let lambert = ((gx * lx + gy * ly) * ce + se) * inv_n / se;
                        *f = 1.0 + self.gain * (lambert - 1.0);
                    }
                }
            }
        }
        let mut sensor_noise = vec![0f32; w * h * 3];
        noise.fill(&mut sensor_noise);
        for (((o, &b), &f), &n) in out
            .iter_mut()
            .zip(&self.background)
            .zip(&shade)
            .zip(&sensor_noise)
        {
            *o = to_u8(b * f + cfg.noise * n);
        }
        self.draw_markers(s, out);
    }

    fn draw_markers(&self, s: &State, out: &mut [u8]) {
        let cfg = &self.cfg;
        let (w, h) = (cfg.width as i64, cfg.height as i64);
        let px = cfg.pixel();
        let rad = cfg.marker_radius / px;
        for &(mx, my) in &self.markers {
            let (ux, uy) = self.displacement(s, mx, my);
            let cx = (mx + ux) / px + w as f64 / 2.0;
            let cy = (my + uy) / px + h as f64 / 2.0;
            let r = rad.ceil() as i64 + 1;
            for j in (cy as i64 - r).max(0)..(cy as i64 + r + 1).min(h) {
                for i in (cx as i64 - r).max(0)..(cx as i64 + r + 1).min(w) {
                    let d = ((i as f64 + 0.5 - cx).powi(2) + (j as f64 + 0.5 - cy).powi(2)).sqrt();
                    // Anti-aliased dot: sub-pixel marker motion changes edge pixels.
                    let cover = (rad + 0.5 - d).clamp(0.0, 1.0) as f32;
                    if cover > 0.0 {
                        let o = ((j * w + i) * 3) as usize;
                        for c in 0..3 {
                            let v = out[o + c] as f32;
                            out[o + c] = to_u8(v * (1.0 - 0.7 * cover));
                        }
                    }
                }
            }
        }
    }

    pub fn config(&self) -> &TactileConfig {
        &self.cfg
    }

    /// Where the contact centre lands in this episode, m from the window centre.
    pub fn contact_centre(&self) -> (f64, f64) {
        self.centre
    }

    /// Rest positions of the markers, m from the window centre.
    pub fn markers(&self) -> &[(f64, f64)] {
        &self.markers
    }
}
