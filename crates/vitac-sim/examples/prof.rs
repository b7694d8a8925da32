use std::time::Instant;
use vitac_sim::*;
fn main() {
    let p = Preset::by_name("fruit-grasp").unwrap();
    let t = Instant::now();
    for i in 0..40 {
        let _ = episode(&p, 1, i);
    }
    println!("episode {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 40.0);
    let mut q = p.clone();
    q.camera = None;
    let t = Instant::now();
    for i in 0..40 {
        let _ = episode(&q, 1, i);
    }
    println!("no camera {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 40.0);
    q.tactile = None;
    let t = Instant::now();
    for i in 0..40 {
        let _ = episode(&q, 1, i);
    }
    println!(
        "no camera no tactile {:.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / 40.0
    );
    let ep = episode(&p, 1, 0);
    for s in &ep.streams {
        if let vitac_data::StreamData::Frames(px) = &s.data {
            let n = s.sample_len();
            let f = &px[..n];
            let png = vitac_data::format::png_io::encode_rgb(
                s.info.sample_shape[1],
                s.info.sample_shape[0],
                f,
            );
            println!("{} png {} bytes", s.info.name, png.len());
        }
    }
}
