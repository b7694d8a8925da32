//! STR-CMFNet's Feature Rectification Module (Fig. 2, eq. 2-7), on clip
//! features of both modalities, `[B, T, C, H, W]` each on the same grid.
//!
//! - Temporal: GAP and GMP of each frame over C x H x W, for both streams,
//!   give a 4T descriptor; an MLP and a sigmoid give 2T weights, split into
//!   W_vision^T and W_tactile^T. Vision_rec^T = W_tactile^T (.) Tactile_in and
//!   Tactile_rec^T = W_vision^T (.) Vision_in (eq. 2-3): each stream is
//!   rectified by the other modality's frames.
//! - Spatial: the channels of both, concatenated, go through 1x1 conv, ReLU,
//!   1x1 conv, sigmoid to two H x W maps; Vision_rec^S = W_tactile^S * Tactile_in,
//!   Tactile_rec^S = W_vision^S * Vision_in (eq. 4-6).
//! - Out = In + L_T rec^T + L_S rec^S (eq. 7), L_T = L_S = 0.5 by default;
//!   the time-only / space-only ablations set (1, 0) / (0, 1).

use super::conv::conv2d;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, Relu};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct FeatureRectification {
    pub temporal_fc1: Linear,
    pub temporal_fc2: Linear,
    pub spatial_conv1: Conv2d,
    pub spatial_conv2: Conv2d,
    pub relu: Relu,
    pub lambda_t: f32,
    pub lambda_s: f32,
}

impl FeatureRectification {
    /// `frames` T and `channels` C fix the parameter shapes (the temporal MLP maps 4T to 2T).
    /// `gate_bias`: start both gates' last biases at this value (e.g. -4: the
    /// sigmoid gates start near 0, so the module starts near the identity
    /// and learns when to mix); None keeps the default initialisation.
    pub fn new(
        frames: usize,
        channels: usize,
        lambda_t: f32,
        lambda_s: f32,
        gate_bias: Option<f32>,
        device: &Device,
    ) -> Self {
        let hidden_t = (4 * frames).max(8);
        let hidden_s = (channels / 4).max(4);
        let mut temporal_fc2 = LinearConfig::new(hidden_t, 2 * frames).init(device);
        let mut spatial_conv2 = Conv2dConfig::new([hidden_s, 2], [1, 1]).init(device);
        if let Some(b) = gate_bias {
            temporal_fc2.bias = Some(Param::from_tensor(Tensor::full([2 * frames], b, device)));
            spatial_conv2.bias = Some(Param::from_tensor(Tensor::full([2], b, device)));
        }
        FeatureRectification {
            temporal_fc1: LinearConfig::new(4 * frames, hidden_t).init(device),
            temporal_fc2,
            spatial_conv1: Conv2dConfig::new([2 * channels, hidden_s], [1, 1]).init(device),
            spatial_conv2,
            relu: Relu::new(),
            lambda_t,
            lambda_s,
        }
    }

    /// Temporal weights (W_vision^T, W_tactile^T), each `[B, T]`.
    pub fn temporal_weights(&self, v: &Tensor<5>, t: &Tensor<5>) -> (Tensor<2>, Tensor<2>) {
        let [b, frames, c, h, w] = v.dims();
        let flat = |x: &Tensor<5>| x.clone().reshape([b, frames, c * h * w]);
        let (fv, ft) = (flat(v), flat(t));
        let gap = |x: &Tensor<3>| x.clone().mean_dim(2).reshape([b, frames]);
        let gmp = |x: &Tensor<3>| x.clone().max_dim(2).reshape([b, frames]);
        let desc = Tensor::cat(vec![gap(&fv), gmp(&fv), gap(&ft), gmp(&ft)], 1);
        let wts = sigmoid(
            self.temporal_fc2
                .forward(self.relu.forward(self.temporal_fc1.forward(desc))),
        );
        (
            wts.clone().narrow(1, 0, frames),
            wts.narrow(1, frames, frames),
        )
    }

    /// Spatial maps (W_vision^S, W_tactile^S), each `[B, T, 1, H, W]`.
    pub fn spatial_weights(&self, v: &Tensor<5>, t: &Tensor<5>) -> (Tensor<5>, Tensor<5>) {
        let [b, frames, c, h, w] = v.dims();
        let both = Tensor::cat(
            vec![
                v.clone().reshape([b * frames, c, h, w]),
                t.clone().reshape([b * frames, c, h, w]),
            ],
            1,
        );
        let hidden = self.relu.forward(conv2d(&self.spatial_conv1, both));
        let maps = sigmoid(conv2d(&self.spatial_conv2, hidden));
        let maps = maps.reshape([b, frames, 2, h, w]);
        (maps.clone().narrow(2, 0, 1), maps.narrow(2, 1, 1))
    }

    /// The gates on the other stream at each frame and grid position,
    /// `[B, T, H, W]` each: (into vision, into tactile) = lambda_T W^T +
    /// lambda_S W^S of the other modality (eq. 7 with eq. 2-6), the weight
    /// of the other stream's feature added to this one's.
    pub fn gates(&self, v: &Tensor<5>, t: &Tensor<5>) -> (Tensor<4>, Tensor<4>) {
        let [b, frames, _, h, w] = v.dims();
        let device = v.device();
        let mut into_v = Tensor::<4>::zeros([b, frames, h, w], &device);
        let mut into_t = into_v.clone();
        if self.lambda_t != 0.0 {
            let (wv, wt) = self.temporal_weights(v, t);
            let spread = |g: Tensor<2>| g.reshape([b, frames, 1, 1]).expand([b, frames, h, w]);
            into_v = into_v + spread(wt).mul_scalar(self.lambda_t);
            into_t = into_t + spread(wv).mul_scalar(self.lambda_t);
        }
        if self.lambda_s != 0.0 {
            let (wv, wt) = self.spatial_weights(v, t);
            into_v = into_v + wt.reshape([b, frames, h, w]).mul_scalar(self.lambda_s);
            into_t = into_t + wv.reshape([b, frames, h, w]).mul_scalar(self.lambda_s);
        }
        (into_v, into_t)
    }

    /// v, t: `[B, T, C, H, W]` -> rectified (v, t), same shapes.
    pub fn forward(&self, v: Tensor<5>, t: Tensor<5>) -> (Tensor<5>, Tensor<5>) {
        let [b, frames, _, _, _] = v.dims();
        let mut v_out = v.clone();
        let mut t_out = t.clone();
        if self.lambda_t != 0.0 {
            let (wv, wt) = self.temporal_weights(&v, &t);
            let gate = |w: Tensor<2>| w.reshape([b, frames, 1, 1, 1]);
            v_out = v_out + (t.clone() * gate(wt)).mul_scalar(self.lambda_t);
            t_out = t_out + (v.clone() * gate(wv)).mul_scalar(self.lambda_t);
        }
        if self.lambda_s != 0.0 {
            let (wv, wt) = self.spatial_weights(&v, &t);
            v_out = v_out + (t * wt).mul_scalar(self.lambda_s);
            t_out = t_out + (v * wv).mul_scalar(self.lambda_s);
        }
        (v_out, t_out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Tensor};

    fn zero_linear(l: &mut Linear, bias: Vec<f32>, device: &Device) {
        let [i, o] = l.weight.val().dims();
        l.weight = Param::from_tensor(Tensor::zeros([i, o], device));
        l.bias = Some(Param::from_tensor(Tensor::<1>::from_floats(
            bias.as_slice(),
            device,
        )));
    }

    fn close(a: Tensor<5>, b: Tensor<5>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn zero_weights_give_half_gates() {
        let device = Device::flex();
        let (frames, c) = (3, 4);
        let mut frm = FeatureRectification::new(frames, c, 0.5, 0.5, None, &device);
        zero_linear(&mut frm.temporal_fc2, vec![0.0; 2 * frames], &device);
        let w2 = frm.spatial_conv2.weight.val().dims();
        frm.spatial_conv2.weight = Param::from_tensor(Tensor::zeros(w2, &device));
        frm.spatial_conv2.bias = Some(Param::from_tensor(Tensor::zeros([2], &device)));
        let v = Tensor::<5>::random(
            [2, frames, c, 2, 3],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let t = Tensor::<5>::random(
            [2, frames, c, 2, 3],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let (wv, wt) = frm.temporal_weights(&v, &t);
        assert!(
            (wv.mean().into_scalar::<f32>() - 0.5).abs() < 1e-6
                && (wt.max().into_scalar::<f32>() - 0.5).abs() < 1e-6
        );
        // sigmoid(0) = 0.5 everywhere: Out_v = v + 0.5 * 0.5 t + 0.5 * 0.5 t = v + 0.5 t (eq. 7).
        let (ov, ot) = frm.forward(v.clone(), t.clone());
        assert!(close(ov, v.clone() + t.clone().mul_scalar(0.5)) < 1e-5);
        assert!(close(ot, t.clone() + v.clone().mul_scalar(0.5)) < 1e-5);
        // The gates the rollout reads are those weights: 0.5 at every place.
        let (gv, gt) = frm.gates(&v, &t);
        assert_eq!(gv.dims(), [2, frames, 2, 3]);
        for g in [gv, gt] {
            assert!((g.clone().min().into_scalar::<f32>() - 0.5).abs() < 1e-6);
            assert!((g.max().into_scalar::<f32>() - 0.5).abs() < 1e-6);
        }
    }

    #[test]
    fn each_stream_is_rectified_by_the_other_modality() {
        let device = Device::flex();
        let (frames, c) = (2, 4);
        // Time only (L_T = 1, L_S = 0); biases saturate W_vision^T -> 1, W_tactile^T -> 0.
        let mut frm = FeatureRectification::new(frames, c, 1.0, 0.0, None, &device);
        zero_linear(
            &mut frm.temporal_fc2,
            vec![30.0, 30.0, -30.0, -30.0],
            &device,
        );
        let v = Tensor::<5>::random(
            [1, frames, c, 2, 2],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let t = Tensor::<5>::random(
            [1, frames, c, 2, 2],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let (ov, ot) = frm.forward(v.clone(), t.clone());
        // Vision_rec^T = W_tactile^T (.) Tactile_in = 0; Tactile_rec^T = W_vision^T (.) Vision_in = v.
        assert!(close(ov, v.clone()) < 1e-5);
        assert!(close(ot, t + v) < 1e-5);
    }

    #[test]
    fn descriptor_uses_gap_and_gmp_per_frame() {
        let device = Device::flex();
        let frames = 2;
        let mut frm = FeatureRectification::new(frames, 1, 1.0, 0.0, None, &device);
        // fc1 picks the descriptor through (identity weights, no bias), fc2 reads entry k to output k.
        let d = 4 * frames;
        let h = frm.temporal_fc1.weight.val().dims()[1];
        let mut eye = vec![0f32; d * h];
        for k in 0..d.min(h) {
            eye[k * h + k] = 1.0;
        }
        frm.temporal_fc1.weight =
            Param::from_tensor(Tensor::<1>::from_floats(eye.as_slice(), &device).reshape([d, h]));
        frm.temporal_fc1.bias = Some(Param::from_tensor(Tensor::zeros([h], &device)));
        let mut pick = vec![0f32; h * 2 * frames];
        // Output 0 (W_vision, frame 0) <- GAP_v(frame 0); output 2 (W_tactile, frame 0) <- GMP_t(frame 0).
        pick[0] = 1.0; // row 0 (GAP_v f0) -> col 0
        pick[(3 * frames) * 2 * frames + 2] = 1.0; // row 3T (GMP_t f0) -> col 2
        frm.temporal_fc2.weight = Param::from_tensor(
            Tensor::<1>::from_floats(pick.as_slice(), &device).reshape([h, 2 * frames]),
        );
        frm.temporal_fc2.bias = Some(Param::from_tensor(Tensor::zeros([2 * frames], &device)));
        // v frame 0 = [1, 3] (GAP 2); t frame 0 = [0.5, 4] (GMP 4).
        let v = Tensor::<1>::from_floats([1.0f32, 3.0, 0.0, 0.0].as_slice(), &device)
            .reshape([1, frames, 1, 1, 2]);
        let t = Tensor::<1>::from_floats([0.5f32, 4.0, 0.0, 0.0].as_slice(), &device)
            .reshape([1, frames, 1, 1, 2]);
        let (wv, wt) = frm.temporal_weights(&v, &t);
        let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
        let wv: Vec<f32> = wv.into_data().try_to_vec::<f32>().unwrap();
        let wt: Vec<f32> = wt.into_data().try_to_vec::<f32>().unwrap();
        assert!((wv[0] - sig(2.0)).abs() < 1e-5, "{wv:?}");
        assert!((wt[0] - sig(4.0)).abs() < 1e-5, "{wt:?}");
    }

    #[test]
    fn a_negative_gate_bias_starts_the_module_near_the_identity() {
        let device = Device::flex();
        let (frames, c) = (4, 8);
        let v = Tensor::<5>::random(
            [2, frames, c, 3, 3],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let t = Tensor::<5>::random(
            [2, frames, c, 3, 3],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let frm = FeatureRectification::new(frames, c, 0.5, 0.5, Some(-4.0), &device);
        let (wv, wt) = frm.temporal_weights(&v, &t);
        let (sv, st) = frm.spatial_weights(&v, &t);
        // sigmoid(-4) = 0.018; the random first layers move it only a little.
        let mean = |x: Tensor<2>| x.mean().into_scalar::<f32>();
        for m in [mean(wv), mean(wt)] {
            assert!(m < 0.08, "temporal gate mean {m}");
        }
        for m in [
            sv.mean().into_scalar::<f32>(),
            st.mean().into_scalar::<f32>(),
        ] {
            assert!(m < 0.08, "spatial gate mean {m}");
        }
        let default = FeatureRectification::new(frames, c, 0.5, 0.5, None, &device);
        let (wv, _) = default.temporal_weights(&v, &t);
        assert!(mean(wv) > 0.2, "default gates start near one half");
    }
}
