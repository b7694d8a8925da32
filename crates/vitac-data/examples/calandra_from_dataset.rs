//! Writes a vitac dataset's grasps in the layout of the Calandra et al. 2017
//! grasp-outcome files (`/data/iK` groups of key-frame datasets, the labels
//! as attributes), so `vitac import --layout calandra` can be shown end to
//! end without the original files (scripts/example-calandra.sh):
//!
//!   cargo run -p vitac-data --example calandra_from_dataset -- DATASET OUT.h5
//!
//! Key frames: each stream's sample nearest the end of before_grasp
//! ("before"), of grasp ("during") and of lift ("after"). The first tactile
//! image stream becomes `gelsightA`, a second `gelsightB`, the camera
//! `kinectA_rgb`; frames go in deflate-compressed chunks, as deepdish writes
//! them by default.

use std::path::PathBuf;

use hdf5_pure::{AttrValue, FileBuilder};
use vitac_data::{Dataset, Episode, Outcome, Phase, StreamKind};

const MOMENTS: [(&str, Phase); 3] = [
    ("before", Phase::BeforeGrasp),
    ("during", Phase::Grasp),
    ("after", Phase::Lift),
];

/// (key prefix, stream name) of the streams that have a Calandra key.
fn keyed_streams(ep: &Episode) -> Vec<(&'static str, String)> {
    let tactile = ep
        .streams
        .iter()
        .filter(|s| s.info.kind == StreamKind::TactileImage)
        .map(|s| s.info.name.clone());
    let camera = ep
        .streams
        .iter()
        .find(|s| s.info.kind == StreamKind::Rgb)
        .map(|s| ("kinectA_rgb", s.info.name.clone()));
    ["gelsightA", "gelsightB"]
        .into_iter()
        .zip(tactile)
        .chain(camera)
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [data, out] = args.as_slice() else {
        return Err("usage: calandra_from_dataset DATASET OUT.h5".into());
    };
    let ds = Dataset::open(data)?;
    let mut file = FileBuilder::new();
    let mut list = file.create_group("data");
    for (k, id) in ds.info.episodes.iter().enumerate() {
        let ep = ds.load(id)?;
        let mut grasp = list.create_group(&format!("i{k}"));
        let outcome = ep.labels.outcome.ok_or(format!("{id}: no outcome label"))?;
        grasp.set_attr(
            "is_gripping",
            AttrValue::U8((outcome == Outcome::Success) as u8),
        );
        grasp.set_attr("object_name", AttrValue::String(ep.object.name.clone()));
        for (prefix, name) in keyed_streams(&ep) {
            let s = ep.stream(&name).ok_or(format!("{id}: no stream {name}"))?;
            let shape: Vec<u64> = s.info.sample_shape.iter().map(|&d| d as u64).collect();
            for (moment, phase) in MOMENTS {
                let end = ep
                    .phase(phase)
                    .ok_or(format!("{id}: no {} phase", phase.name()))?
                    .end;
                let i = s.nearest(end).ok_or(format!("{id}: {name} is empty"))?;
                let frame = s.frame(i).ok_or(format!("{id}: {name} has no frames"))?;
                grasp
                    .create_dataset(&format!("{prefix}_{moment}"))
                    .with_u8_data(frame)
                    .with_shape(&shape)
                    .with_chunks(&[shape[0].min(64), shape[1].min(64), 3])
                    .with_deflate(4);
            }
        }
        list.add_group(grasp.finish());
    }
    file.add_group(list.finish());
    file.write(out)?;
    println!(
        "wrote {} grasps to {}",
        ds.info.episodes.len(),
        out.display()
    );
    Ok(())
}
