//! Test helpers shared by the models' tests: random grasp-state inputs, and
//! training a model on one batch with Adam, counting the samples whose label
//! it then predicts.

use burn::module::Module;
use burn::nn::loss::CrossEntropyLossConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};

use burn::tensor::Distribution;

use crate::io::{Inputs, Values};
use crate::models::str_cmfnet::StrCmfNetConfig;
use crate::zoo::Network;

/// `n` random samples of STR-CMFNet's grasp-state task at `s`'s sizes:
/// camera and GelSight clips uniform in [0, 1], standard-normal force.
pub fn grasp_state_inputs(s: &StrCmfNetConfig, n: usize, device: &Device) -> Inputs {
    let clip = |(w, h): (usize, usize)| {
        Values::R5(Tensor::random(
            [n, s.frames, 3, h, w],
            Distribution::Uniform(0.0, 1.0),
            device,
        ))
    };
    let force = Tensor::random([n, s.force_params], Distribution::Normal(0.0, 1.0), device);
    Inputs::new()
        .with("vision", clip(s.vision_size), None)
        .with("tactile", clip(s.tactile_size), None)
        .with("force", Values::R2(force), None)
}

/// A tensor's values, in row-major order.
pub fn values<const D: usize>(x: Tensor<D>) -> Vec<f32> {
    x.into_data().try_to_vec::<f32>().unwrap()
}

static AUTODIFF: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `f` while no other test of this crate that takes the lock runs its
/// backward passes: the overfit tests and the tests that build tracked
/// leaves from intermediate tensors (Grad-CAM) do not interleave their
/// autodiff graphs.
pub fn autodiff_exclusive<T>(f: impl FnOnce() -> T) -> T {
    let _guard = autodiff_lock();
    f()
}

/// The lock of [`autodiff_exclusive`] (a test that panicked while holding
/// it leaves nothing to protect).
fn autodiff_lock() -> std::sync::MutexGuard<'static, ()> {
    AUTODIFF.lock().unwrap_or_else(|p| p.into_inner())
}

/// Trains `model` for `steps` Adam steps at `lr` on `x` with `labels` for
/// its first head, and returns how many of `labels` the trained model gets.
/// `device` is the autodiff device `model` and `x` live on.
pub fn fit_first_head<M>(
    mut model: M,
    x: &Inputs,
    labels: &[i64],
    (steps, lr): (usize, f64),
    device: &Device,
) -> usize
where
    M: Network + Module,
{
    let _guard = autodiff_lock();
    let n = labels.len();
    let y = Tensor::<1, Int>::from_data(TensorData::new(labels.to_vec(), [n]), device);
    let ce = CrossEntropyLossConfig::new().init(device);
    let mut optim = AdamConfig::new().init();
    for _ in 0..steps {
        let loss = ce.forward(model.forward(x).logits[0].clone(), y.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(lr, model, grads);
    }
    let logits = model.forward(x).logits[0].clone();
    let k = logits.dims()[1];
    let values: Vec<f32> = logits
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .unwrap_or_default();
    values
        .chunks(k)
        .zip(labels)
        .filter(|(l, &y)| {
            let best = (0..k).fold(0, |b, i| if l[i] > l[b] { i } else { b });
            best as i64 == y
        })
        .count()
}
