//! `--init-weights PART=FILE`: a torchvision-named ResNet checkpoint lands
//! in exactly the named part, tensor for tensor, and a part the file does
//! not fit is refused.

use std::collections::{BTreeMap, HashMap};

use safetensors::tensor::TensorView;
use safetensors::SafeTensors;
use vitac::models::burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, SafetensorsStore};
use vitac::models::burn::tensor::Device;
use vitac::models::{Model, ModelConfig};
use vitac::weights::{load_part, PartWeights};

/// Every tensor of `model` in PyTorch's layout, by path, as little-endian bytes.
fn pytorch_tensors(
    model: &Model,
    dir: &std::path::Path,
) -> BTreeMap<String, (Vec<usize>, Vec<u8>)> {
    let path = dir.join(format!("snapshot-{}.safetensors", rand_name()));
    let mut store = SafetensorsStore::from_file(&path)
        .with_to_adapter(BurnToPyTorchAdapter)
        .skip_enum_variants(true)
        .overwrite(true);
    model.save_into(&mut store).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(k, v)| (k, (v.shape().to_vec(), v.data().to_vec())))
        .collect()
}

fn rand_name() -> String {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    N.fetch_add(1, Ordering::Relaxed).to_string()
}

/// vitac's ResNet names -> torchvision's (the inverse of `vitac::weights`).
fn torchvision_name(vitac: &str) -> String {
    let mut s = vitac.to_string();
    for k in 0..4 {
        s = s.replace(&format!("stages.{k}.blocks."), &format!("layer{}.", k + 1));
    }
    s.replace(".downsample.conv.", ".downsample.0.")
        .replace(".downsample.bn.", ".downsample.1.")
}

#[test]
fn a_torchvision_resnet_checkpoint_loads_into_the_named_part_only() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let cfg = ModelConfig::preset("vtfsa", "micro").unwrap();
    let source = vitac::train::init_model(&cfg, &device, 1).unwrap();
    let target = vitac::train::init_model(&cfg, &device, 2).unwrap();
    let src = pytorch_tensors(&source, dir.path());
    let before = pytorch_tensors(&target, dir.path());

    // The source's visual encoder as torchvision would name it, with its
    // classifier and a BatchNorm counter, which nothing takes.
    let mut file: Vec<(String, Vec<usize>, Vec<u8>)> = src
        .iter()
        .filter_map(|(k, (shape, data))| {
            let rest = k.strip_prefix("vision_encoder.")?;
            Some((torchvision_name(rest), shape.clone(), data.clone()))
        })
        .collect();
    assert!(file
        .iter()
        .any(|(k, _, _)| k.starts_with("layer2.0.downsample.1.")));
    file.push(("fc.weight".into(), vec![2, 16], vec![0u8; 2 * 16 * 4]));
    file.push(("bn1.num_batches_tracked".into(), vec![1], vec![0u8; 4]));
    let views: Vec<(String, TensorView<'_>)> = file
        .iter()
        .map(|(k, shape, data)| {
            (
                k.clone(),
                TensorView::new(safetensors::Dtype::F32, shape.clone(), data).unwrap(),
            )
        })
        .collect();
    let path = dir.path().join("resnet.safetensors");
    safetensors::serialize_to_file(views, None::<HashMap<String, String>>, &path).unwrap();

    let w: PartWeights = format!("tactile_encoder={}", path.display())
        .parse()
        .unwrap();
    let (loaded, report) = load_part(target, &w).unwrap();
    let after = pytorch_tensors(&loaded, dir.path());
    let part: Vec<&String> = after
        .keys()
        .filter(|k| k.starts_with("tactile_encoder."))
        .collect();
    assert_eq!(report.loaded, part.len(), "{report:?}");
    assert!(report.missing.is_empty(), "{report:?}");
    let mut unused = report.unused.clone();
    unused.sort();
    assert_eq!(unused, ["bn1.num_batches_tracked", "fc.weight"]);
    for k in part {
        let from = k.replacen("tactile_encoder.", "vision_encoder.", 1);
        assert_eq!(after[k], src[&from], "{k} is not the file's {from}");
    }
    // Everything outside the part is as it was (and differs from the source).
    for (k, v) in &after {
        if !k.starts_with("tactile_encoder.") {
            assert_eq!(v, &before[k], "{k} changed outside the part");
        }
    }
    assert_ne!(
        after["vision_encoder.conv1.weight"],
        src["vision_encoder.conv1.weight"]
    );

    let wrong: PartWeights = format!("fc1={}", path.display()).parse().unwrap();
    let e = load_part(loaded, &wrong).unwrap_err().to_string();
    assert!(e.contains("no tensor of the file fits"), "{e}");
    assert!("vision encoder=x".parse::<PartWeights>().is_err());
    assert!("vision_encoder".parse::<PartWeights>().is_err());
}

/// A stage's `copy`: VTN's judger CNN weights land in its recognition
/// branch tensor for tensor (copied, not shared: the judger keeps its own);
/// parts of different layouts are refused.
#[test]
fn copying_a_part_duplicates_its_weights_and_refuses_other_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let mut cfg = ModelConfig::preset("vtn", "micro").unwrap();
    cfg.fit_to_data(&vitac::models::DataFacts {
        shapes: Default::default(),
        head_classes: vec![4, 3, 3, 3],
    });
    let model = vitac::train::init_model(&cfg, &device, 3).unwrap();
    let before = pytorch_tensors(&model, dir.path());
    let copied = vitac::weights::copy_part(model, "vision_judger.cnn", "vision_branch").unwrap();
    let after = pytorch_tensors(&copied, dir.path());
    let branch: Vec<&String> = after
        .keys()
        .filter(|k| k.starts_with("vision_branch."))
        .collect();
    assert!(branch.len() >= 6, "{branch:?}");
    for k in branch {
        let from = k.replacen("vision_branch.", "vision_judger.cnn.", 1);
        assert_eq!(after[k], before[&from], "{k}");
        assert_ne!(before[k], before[&from], "{k} was equal before the copy");
    }
    for (k, v) in &after {
        if !k.starts_with("vision_branch.") {
            assert_eq!(v, &before[k], "{k} changed");
        }
    }
    let e = vitac::weights::copy_part(copied, "vision_judger.cnn", "tactile_branch")
        .unwrap_err()
        .to_string();
    assert!(e.contains("copy vision_judger.cnn > tactile_branch"), "{e}");
}
