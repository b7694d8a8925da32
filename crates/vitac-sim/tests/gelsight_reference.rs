//! The GelSight renderer held against statistics of real GelSight photos: the
//! no-contact frame and frames of a ball pressed into the gel from the
//! calibration pack of the `taxim` package (MIT licence; measured once by
//! hand from `taxim/calib/gelsight/dataPack.npz`, 640 x 480, RGB):
//! - background mean (129.7, 133.5, 140.2); corner squares over the centre
//!   third (0.67, 0.85, 0.91);
//! - ball contact minus background: up to about +-75 grey levels; red rises
//!   on the right flank (+44), green on the top (+31), blue on the bottom
//!   (+26); the flat centre shifts by less than 5 levels.

use vitac_data::rng::Rng;
use vitac_sim::contact::{normal_contact, Surface};
use vitac_sim::grasp::State;
use vitac_sim::objects::Texture;
use vitac_sim::sensors::tactile::{TactileConfig, TactileScene};
use vitac_sim::sensors::NoiseTable;

fn mean_rgb(px: &[u8], w: usize, x0: usize, x1: usize, y0: usize, y1: usize) -> [f64; 3] {
    let mut s = [0.0; 3];
    let mut n = 0.0;
    for y in y0..y1 {
        for x in x0..x1 {
            for c in 0..3 {
                s[c] += px[(y * w + x) * 3 + c] as f64;
            }
            n += 1.0;
        }
    }
    s.map(|v| v / n)
}

fn render(cfg: &TactileConfig, radius: f64, load: f64) -> (Vec<u8>, State, (f64, f64)) {
    let mut rng = Rng::stream(1, &[]);
    // No markers: the reference frames have none.
    let cfg = TactileConfig {
        marker_spacing: 0.0,
        ..cfg.clone()
    };
    let scene = TactileScene::new(&cfg, &Texture::Smooth, (radius, radius), &mut rng);
    let noise = NoiseTable::new(&mut rng);
    let ball = Surface {
        radii: (radius, radius),
        modulus: 200e9,
        poisson: 0.3,
    };
    let s = State {
        load,
        contact: normal_contact(load, &ball, &cfg.pad),
        stick_ratio: 1.0,
        ..State::default()
    };
    let mut px = vec![0u8; cfg.width * cfg.height * 3];
    scene.render(&s, &mut noise.frame(0), &mut px);
    let (x, y) = scene.contact_centre();
    (
        px,
        s,
        (
            x / cfg.pixel() + cfg.width as f64 / 2.0,
            y / cfg.pixel() + cfg.height as f64 / 2.0,
        ),
    )
}

#[test]
fn background_matches_the_reference_photo() {
    let cfg = TactileConfig::gelsight();
    let (w, h) = (cfg.width, cfg.height);
    let (px, _, _) = render(&cfg, 0.003, 0.0);
    let mean = mean_rgb(&px, w, 0, w, 0, h);
    for (c, want) in [129.7, 133.5, 140.2].iter().enumerate() {
        assert!(
            (mean[c] - want).abs() < 12.0,
            "channel {c}: mean {} vs {want}",
            mean[c]
        );
    }
    let centre = mean_rgb(&px, w, w / 3, 2 * w / 3, h / 3, 2 * h / 3);
    // Reference corner squares are 80 px of 640: 25 px of 200.
    let k = w / 8;
    let corners: Vec<[f64; 3]> = [(0, 0), (w - k, 0), (0, h - k), (w - k, h - k)]
        .iter()
        .map(|&(x, y)| mean_rgb(&px, w, x, x + k, y, y + k))
        .collect();
    for (c, want) in [0.673, 0.849, 0.905].iter().enumerate() {
        let ratio = corners.iter().map(|m| m[c]).sum::<f64>() / 4.0 / centre[c];
        assert!(
            (ratio - want).abs() < 0.08,
            "channel {c}: corner/centre {ratio} vs {want}"
        );
    }
}

#[test]
fn a_pressed_ball_shades_like_the_reference_photo() {
    let cfg = TactileConfig::gelsight();
    let (w, h) = (cfg.width, cfg.height);
    let (bg, _, _) = render(&cfg, 0.006, 0.0);
    // A 6 mm ball, lightly pressed: flank slopes of about 0.5, like the reference's ball.
    let (img, s, (cx, cy)) = render(&cfg, 0.006, 0.05);
    let a_px = s.contact.radius() / cfg.pixel();
    assert!((15.0..35.0).contains(&a_px), "contact radius {a_px} px");
    let diff = |x: usize, y: usize, c: usize| {
        img[(y * w + x) * 3 + c] as f64 - bg[(y * w + x) * 3 + c] as f64
    };
    let ring = |dx: f64, dy: f64, c: usize| {
        let mut s = 0.0;
        for f in [0.6, 0.7, 0.8, 0.9] {
            s += diff(
                (cx + dx * f * a_px) as usize,
                (cy + dy * f * a_px) as usize,
                c,
            );
        }
        s / 4.0
    };
    eprintln!(
        "flanks: right R {:.1} left R {:.1} top G {:.1} bottom B {:.1}",
        ring(1.0, 0.0, 0),
        ring(-1.0, 0.0, 0),
        ring(0.0, -1.0, 1),
        ring(0.0, 1.0, 2)
    );
    assert!(
        ring(1.0, 0.0, 0) > 15.0,
        "red brightens on the right flank: {}",
        ring(1.0, 0.0, 0)
    );
    assert!(ring(-1.0, 0.0, 0) < -15.0, "and darkens on the left");
    assert!(
        ring(0.0, -1.0, 1) > 15.0,
        "green brightens on the top flank: {}",
        ring(0.0, -1.0, 1)
    );
    assert!(
        ring(0.0, 1.0, 2) > 15.0,
        "blue brightens on the bottom flank: {}",
        ring(0.0, 1.0, 2)
    );
    let centre: f64 = (0..3)
        .map(|c| diff(cx as usize, cy as usize, c).abs())
        .fold(0.0, f64::max);
    assert!(centre < 6.0, "the flat centre barely changes: {centre}");
    let max_abs = (0..w * h * 3)
        .map(|k| (img[k] as f64 - bg[k] as f64).abs())
        .fold(0.0, f64::max);
    assert!(
        (40.0..130.0).contains(&max_abs),
        "peak shift {max_abs} vs about 75 in the reference"
    );
}
