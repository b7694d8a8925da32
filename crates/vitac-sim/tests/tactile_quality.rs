//! VTN grades tactile quality from the data (sample entropy of the force
//! sensors' series), not from an annotation: on the simulated `material`
//! set the grade must follow the noise the simulator injected, so that a
//! judger trained on it learns the data's quality.

use vitac_data::episode::{Episode, StreamKind};
use vitac_data::prep::{EntropyGrade, SampleEntropy};
use vitac_data::task::{LabelSource, StreamSel};
use vitac_sim::generate::episode;
use vitac_sim::Preset;

/// Mean column entropy of the episode's last 50 force samples (the tactile
/// image VTN reads), per injected tactile level (good, medium, poor).
fn mean_by_level(episodes: &[Episode], grade: &EntropyGrade) -> [f64; 3] {
    let (mut sum, mut n) = ([0.0; 3], [0usize; 3]);
    for ep in episodes {
        let level = ep.labels.quality["tactile"].index();
        let s = ep.stream_of(StreamKind::ForceArray).unwrap();
        let image: Vec<f32> = (s.len() - 50..s.len())
            .flat_map(|k| s.sample(k).unwrap().to_vec())
            .collect();
        sum[level] += grade.mean_entropy(&image, 50, s.sample_len());
        n[level] += 1;
    }
    assert!(n.iter().all(|&k| k > 10), "every level is drawn: {n:?}");
    [0, 1, 2].map(|q| sum[q] / n[q] as f64)
}

#[test]
fn the_entropy_grade_follows_the_injected_noise_on_material() {
    let preset = Preset::by_name("material").unwrap();
    let episodes: Vec<Episode> = (0..150).map(|i| episode(&preset, 7, i)).collect();
    let grade = EntropyGrade::default();

    // One absolute tolerance: more noise, more irregular series.
    let mean = mean_by_level(&episodes, &grade);
    assert!(mean[0] < mean[1] && mean[1] < mean[2], "{mean:?}");
    // The label the judger trains on agrees with the injected level.
    let label = LabelSource::EntropyQuality {
        streams: StreamSel::kind(StreamKind::ForceArray),
        rows: 50,
        grade,
    };
    let mut counts = [[0usize; 3]; 3]; // [injected][graded]
    for ep in &episodes {
        let graded = label.label(ep, (0.0, ep.duration())).unwrap();
        counts[ep.labels.quality["tactile"].index()][graded] += 1;
    }
    let agree: usize = (0..3).map(|q| counts[q][q]).sum();
    assert!(agree as f64 >= 0.9 * 150.0, "{counts:?}");

    // r relative to each column's own std (the filter's reading) ranks them
    // backwards here: a clean, nearly still hold is irregular at its own
    // scale, and spikes inflate the std until every template matches.
    let relative = EntropyGrade {
        entropy: SampleEntropy::default(),
        ..grade
    };
    let mean = mean_by_level(&episodes, &relative);
    assert!(mean[0] > mean[2], "{mean:?}");
}
