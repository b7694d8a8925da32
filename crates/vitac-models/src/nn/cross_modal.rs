//! Visual <-> tactile multi-head cross-attention (STR-CMFNet eq. 8-14):
//! visual queries attend tactile keys / values and tactile queries attend
//! visual ones, per frame; the two attended streams are concatenated and
//! projected back into each stream with a residual.
//!
//! Eq. 9 writes one W_q, W_k, W_v for both directions while the text speaks
//! of "another linear layer": `shared` chooses (default shared, as the equation).

use super::linear::linear;
use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::attention::MultiHeadAttention;
use super::layer_norm::layer_norm;
use super::space_time::{frame_tokens, from_frame_tokens};

#[derive(Module, Debug)]
pub struct CrossModalFusion {
    pub norm_v: LayerNorm,
    pub norm_t: LayerNorm,
    /// Vision queries on tactile keys / values (and, when shared, the other direction too).
    pub v_from_t: MultiHeadAttention,
    pub t_from_v: Option<MultiHeadAttention>,
    pub proj_v: Linear,
    pub proj_t: Linear,
}

/// Both streams after fusion, and the attention weights where asked for.
pub struct Fused {
    pub vision: Tensor<5>,
    pub tactile: Tensor<5>,
    pub weights: Option<FusionWeights>,
}

/// The two directions' attention weights, `[B*T, heads, HW, HW]` each.
pub struct FusionWeights {
    pub vision_to_tactile: Tensor<4>,
    pub tactile_to_vision: Tensor<4>,
}

impl CrossModalFusion {
    pub fn new(dim: usize, heads: usize, shared: bool, device: &Device) -> Self {
        CrossModalFusion {
            norm_v: LayerNormConfig::new(dim).init(device),
            norm_t: LayerNormConfig::new(dim).init(device),
            v_from_t: MultiHeadAttention::new(dim, heads, device),
            t_from_v: if shared {
                None
            } else {
                Some(MultiHeadAttention::new(dim, heads, device))
            },
            proj_v: LinearConfig::new(2 * dim, dim).init(device),
            proj_t: LinearConfig::new(2 * dim, dim).init(device),
        }
    }

    /// v, t: `[B, T, C, H, W]` on the same grid; with `weights`, both
    /// directions' attention weights by the explicit path, else the context
    /// alone by the fused one (the same values to float precision).
    pub fn forward(&self, v: Tensor<5>, t: Tensor<5>, weights: bool) -> Fused {
        let [b, frames, _, h, w] = v.dims();
        let (tv, tt) = (frame_tokens(v), frame_tokens(t));
        let (nv, nt) = (
            layer_norm(&self.norm_v, tv.clone()),
            layer_norm(&self.norm_t, tt.clone()),
        );
        let t_from_v = self.t_from_v.as_ref().unwrap_or(&self.v_from_t);
        let (a_v, a_t, maps) = if weights {
            let a_v = self.v_from_t.forward(nv.clone(), nt.clone());
            let a_t = t_from_v.forward(nt, nv);
            let maps = FusionWeights {
                vision_to_tactile: a_v.weights,
                tactile_to_vision: a_t.weights,
            };
            (a_v.context, a_t.context, Some(maps))
        } else {
            let a_v = self.v_from_t.forward_context(nv.clone(), nt.clone());
            (a_v, t_from_v.forward_context(nt, nv), None)
        };
        let both = Tensor::cat(vec![a_v, a_t], 2);
        let tv = tv + linear(&self.proj_v, both.clone());
        let tt = tt + linear(&self.proj_t, both);
        Fused {
            vision: from_frame_tokens(tv, b, frames, h, w),
            tactile: from_frame_tokens(tt, b, frames, h, w),
            weights: maps,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn a_single_key_gets_all_the_attention() {
        let device = Device::flex();
        let ca = CrossModalFusion::new(8, 2, true, &device);
        // A 1 x 1 grid: every query has one key.
        let v = Tensor::<5>::random([2, 3, 8, 1, 1], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<5>::random([2, 3, 8, 1, 1], Distribution::Normal(0.0, 1.0), &device);
        let fused = ca.forward(v.clone(), t.clone(), true);
        let maps = fused.weights.expect("weights were asked for");
        assert_eq!(maps.vision_to_tactile.dims(), [6, 2, 1, 1]);
        let w: Vec<f32> = maps
            .vision_to_tactile
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(w.iter().all(|&x| (x - 1.0).abs() < 1e-6));
        // With weight 1 the attended value is W_o W_v LN(t): check the vision update by hand.
        let nt = ca.norm_t.forward(frame_tokens(t.clone()));
        let nv = ca.norm_v.forward(frame_tokens(v.clone()));
        let a_v = ca.v_from_t.output.forward(ca.v_from_t.value.forward(nt));
        let a_t = ca.v_from_t.output.forward(ca.v_from_t.value.forward(nv));
        let expect = frame_tokens(v) + ca.proj_v.forward(Tensor::cat(vec![a_v, a_t], 2));
        let got = frame_tokens(fused.vision);
        assert!((got - expect).abs().max().into_scalar::<f32>() < 1e-5);
    }

    #[test]
    fn attention_rows_sum_to_one() {
        let device = Device::flex();
        let ca = CrossModalFusion::new(8, 4, false, &device);
        let v = Tensor::<5>::random([1, 2, 8, 3, 3], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<5>::random([1, 2, 8, 3, 3], Distribution::Normal(0.0, 1.0), &device);
        let fused = ca.forward(v.clone(), t.clone(), true);
        let maps = fused.weights.expect("weights were asked for");
        assert_eq!(maps.tactile_to_vision.dims(), [2, 4, 9, 9]);
        let sums: Vec<f32> = maps
            .tactile_to_vision
            .sum_dim(3)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
        // Without weights, the fused path gives the same streams.
        let plain = ca.forward(v, t, false);
        assert!(plain.weights.is_none());
        for (a, b) in [(plain.vision, fused.vision), (plain.tactile, fused.tactile)] {
            assert!((a - b).abs().max().into_scalar::<f32>() < 1e-5);
        }
    }
}
