//! 2-d convolution whose weight gradient is one im2col matmul on the CPU
//! backend.
//!
//! Why: Burn differentiates a convolution's weights by another convolution
//! (the input's channels as its batch, the images as its channels, the
//! output gradient as an output-sized kernel), which the CPU backend runs as
//! one small GEMM per input channel with as many rows as the kernel has
//! positions (9 for 3x3); for STR-CMFNet's per-pixel change stem (1x1
//! convolutions over whole frames) that was a third of an epoch (README's
//! performance section). Here the input's patches are laid out once,
//! transposed, as `[C kh kw, B Ho Wo]` (im2col; each kernel position of a
//! channel is runs of input rows) and the weight gradient is one matmul,
//! `dW^T = cols^T dY^T` with `dY^T` as `[B Ho Wo, O]`, in chunks of images
//! that keep the columns within a fixed budget. The forward pass and the
//! input's gradient are Burn's; a bias is added after the convolution, so
//! its gradient is Burn's sum.
//!
//! Other backends, dtypes, grouped convolutions and asymmetric padding get
//! Burn's convolution.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::{FloatTensorOps, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::dense;

/// im2col values a chunk holds at most (32 MiB of f32).
const COLS_BUDGET: usize = 8 << 20;

/// `conv.forward(x)`: `[B, C, H, W] -> [B, O, Ho, Wo]`.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let padding = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            Some([top, left])
        }
        PaddingConfig2d::Valid => Some([0, 0]),
        _ => None,
    };
    let (Some(padding), 1, DType::F32) = (padding, conv.groups, x.dtype()) else {
        return conv.forward(x);
    };
    let (Ok(input), Ok(weight)) = (
        x.clone().try_into_primitive::<Autodiff<Flex>>(),
        conv.weight.val().try_into_primitive::<Autodiff<Flex>>(),
    ) else {
        return conv.forward(x);
    };
    let options = ConvOptions::new(conv.stride, padding, conv.dilation, 1);
    let y = Tensor::from_primitive::<Autodiff<Flex>>(conv2d_tracked(input, weight, options));
    match &conv.bias {
        Some(bias) => {
            let out = bias.val().dims()[0];
            y + bias.val().reshape([1, out, 1, 1])
        }
        None => y,
    }
}

fn conv2d_tracked(
    x: FloatTensor<Autodiff<Flex>>,
    weight: FloatTensor<Autodiff<Flex>>,
    options: ConvOptions<2>,
) -> FloatTensor<Autodiff<Flex>> {
    #[derive(Debug)]
    struct Conv2dBackward;

    impl Backward<Flex, 2> for Conv2dBackward {
        /// The input, the weight, the options.
        type State = (FlexTensor, FlexTensor, ConvOptions<2>);

        fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
            let [node_x, node_weight] = ops.parents;
            let grad = grads.consume::<Flex>(&ops.node);
            let (x, weight, options) = ops.state;
            if let Some(node) = node_weight {
                let dims = weight.layout().shape().clone();
                let dw = weight_grad(&x, [dims[0], dims[1], dims[2], dims[3]], &grad, &options);
                grads.register::<Flex>(node.id, dw);
            }
            if let Some(node) = node_x {
                let dx = <Flex as ModuleOps<Flex>>::conv2d_x_backward(x, weight, grad, options);
                grads.register::<Flex>(node.id, dx);
            }
        }
    }

    let (xp, wp) = (x.primitive().clone(), weight.primitive().clone());
    let y = <Flex as ModuleOps<Flex>>::conv2d(xp.clone(), wp.clone(), None, options.clone());
    match Conv2dBackward
        .prepare::<NoCheckpointing>([x.node(), weight.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((xp, wp, options), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

/// Sizes of one convolution.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    height: usize,
    width: usize,
    out_hw: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
    dilation: [usize; 2],
}

impl Geometry {
    /// The output columns `x` whose input column `x sw + j dw - pw` lies
    /// inside the image, for kernel column `j`.
    fn columns_inside(&self, j: usize) -> std::ops::Range<usize> {
        let (sw, reach) = (self.stride[1], j * self.dilation[1]);
        // x sw + reach >= pw  and  x sw + reach < pw + width.
        let first = self.padding[1].saturating_sub(reach).div_ceil(sw);
        let past = (self.padding[1] + self.width)
            .saturating_sub(reach)
            .div_ceil(sw)
            .min(self.out_hw[1]);
        first..past.max(first)
    }

    /// One row of the transposed im2col, kernel position `(i, j)` of one
    /// channel `plane` (`[H, W]`) over one image's output positions `out`
    /// (`[Ho Wo]`, zeros where the kernel reads padding).
    fn im2col_plane(&self, plane: &[f32], (i, j): (usize, usize), out: &mut [f32]) {
        let (sw, wo) = (self.stride[1], self.out_hw[1]);
        let inside = self.columns_inside(j);
        // Inside, x sw + reach >= pw: the input column never underflows.
        let (reach, pw) = (j * self.dilation[1], self.padding[1]);
        for (y, dst) in out.chunks_exact_mut(wo).enumerate() {
            let row = (y * self.stride[0] + i * self.dilation[0]).checked_sub(self.padding[0]);
            let Some(src) = row.filter(|&r| r < self.height).map(|r| {
                let at = r * self.width;
                &plane[at..at + self.width]
            }) else {
                continue;
            };
            for x in inside.clone() {
                dst[x] = src[x * sw + reach - pw];
            }
        }
    }
}

/// `dW [O, C, kh, kw] = sum over images and output positions of dY x patch`,
/// as `dW^T = cols^T dY^T`: the transposed im2col `[C kh kw, B Ho Wo]` is
/// built one kernel position of one channel at a time (contiguous runs of
/// an input row), `dY^T` is `[B Ho Wo, O]`.
fn weight_grad(
    x: &FlexTensor,
    [out_ch, channels, kh, kw]: [usize; 4],
    grad: &FlexTensor,
    options: &ConvOptions<2>,
) -> FlexTensor {
    let (x, grad) = (dense(x), dense(grad));
    let xd = x.layout().shape().clone();
    let gd = grad.layout().shape().clone();
    let geo = Geometry {
        height: xd[2],
        width: xd[3],
        out_hw: [gd[2], gd[3]],
        stride: options.stride,
        padding: [options.padding[0].0, options.padding[1].0],
        dilation: options.dilation,
    };
    let (batch, positions, row_len) = (xd[0], gd[2] * gd[3], channels * kh * kw);
    if batch * positions * row_len * out_ch == 0 {
        let zeros = vec![0.0f32; out_ch * row_len];
        return FlexTensor::from_data(TensorData::new(zeros, [out_ch, channels, kh, kw]));
    }
    let (xs, gs) = (x.storage::<f32>(), grad.storage::<f32>());
    let plane_len = geo.height * geo.width;
    let per_chunk = (COLS_BUDGET / (positions * row_len)).clamp(1, batch);
    let mut total: Option<FlexTensor> = None;
    for first in (0..batch).step_by(per_chunk) {
        let images = per_chunk.min(batch - first);
        let rows = images * positions;
        // cols^T of the chunk: [C kh kw, images Ho Wo], one kernel position a task.
        let mut cols = vec![0.0f32; row_len * rows];
        cols.par_chunks_mut(rows).enumerate().for_each(|(k, out)| {
            let (c, i, j) = (k / (kh * kw), (k / kw) % kh, k % kw);
            for (b, dst) in out.chunks_exact_mut(positions).enumerate() {
                let at = ((first + b) * channels + c) * plane_len;
                geo.im2col_plane(&xs[at..at + plane_len], (i, j), dst);
            }
        });
        // dY^T of the chunk: [images Ho Wo, O].
        let mut dy = vec![0.0f32; rows * out_ch];
        dy.par_chunks_mut(positions * out_ch)
            .enumerate()
            .for_each(|(b, out)| {
                let image = &gs[(first + b) * out_ch * positions..][..out_ch * positions];
                for (o, plane) in image.chunks_exact(positions).enumerate() {
                    for (p, &v) in plane.iter().enumerate() {
                        out[p * out_ch + o] = v;
                    }
                }
            });
        let part = <Flex as FloatTensorOps<Flex>>::float_matmul(
            FlexTensor::from_data(TensorData::new(cols, [row_len, rows])),
            FlexTensor::from_data(TensorData::new(dy, [rows, out_ch])),
        );
        total = Some(match total {
            Some(t) => <Flex as FloatTensorOps<Flex>>::float_add(t, part),
            None => part,
        });
    }
    let total = total.expect("a batch of at least one image"); // [C kh kw, O]
    let dw = dense(&<Flex as FloatTensorOps<Flex>>::float_swap_dims(
        total, 0, 1,
    ));
    <Flex as FloatTensorOps<Flex>>::float_reshape(dw, [out_ch, channels, kh, kw].into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    /// Under autodiff the op gives Burn's convolution and Burn's gradients of
    /// the input, the weight and the bias, for the ResNet's kernels (7x7
    /// stride 2, 3x3 strides 1 and 2, 1x1 stride 2), a dilated one, an
    /// unpadded one, a non-square one, on a transposed view of the input, on
    /// an input that needs no gradient (a first layer), and for a batch
    /// of three images in chunks of two (the last one partial).
    #[test]
    fn equals_burns_convolution_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(4);
        struct Case {
            channels: [usize; 2],
            kernel: [usize; 2],
            stride: [usize; 2],
            padding: [usize; 2],
            dilation: usize,
            bias: bool,
            /// `[B, H, W]`.
            input: [usize; 3],
            view: bool,
            input_grad: bool,
        }
        let case = |channels, kernel, stride, padding, input| Case {
            channels,
            kernel,
            stride,
            padding,
            dilation: 1,
            bias: false,
            input,
            view: false,
            input_grad: true,
        };
        let cases = [
            case([3, 8], [7, 7], [2, 2], [3, 3], [2, 21, 17]),
            Case {
                bias: true,
                view: true,
                ..case([6, 5], [3, 3], [1, 1], [1, 1], [3, 9, 11])
            },
            Case {
                input_grad: false,
                ..case([4, 6], [3, 3], [2, 2], [1, 1], [2, 10, 7])
            },
            case([4, 6], [1, 1], [2, 2], [0, 0], [2, 8, 8]),
            Case {
                dilation: 2,
                bias: true,
                ..case([3, 4], [3, 3], [1, 1], [2, 2], [2, 9, 9])
            },
            case([2, 3], [3, 3], [1, 1], [0, 0], [2, 6, 5]),
            case([3, 4], [3, 5], [1, 2], [1, 2], [2, 9, 12]),
            // 200 x 210 positions x 72 columns: two images a chunk.
            case([8, 4], [3, 3], [1, 1], [1, 1], [3, 200, 210]),
        ];
        for c in cases {
            let [cin, cout] = c.channels;
            let [b, h, w] = c.input;
            let conv = Conv2dConfig::new(c.channels, c.kernel)
                .with_stride(c.stride)
                .with_dilation([c.dilation, c.dilation])
                .with_padding(PaddingConfig2d::Explicit(
                    c.padding[0],
                    c.padding[1],
                    c.padding[0],
                    c.padding[1],
                ))
                .with_bias(c.bias)
                .init(&device);
            let shape = if c.view {
                [b, cin, w, h]
            } else {
                [b, cin, h, w]
            };
            let mut x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
            if c.input_grad {
                x = x.require_grad();
            }
            let input = || {
                if c.view {
                    x.clone().swap_dims(2, 3)
                } else {
                    x.clone()
                }
            };
            // The op's own path is the one under test, not Burn's fallback.
            assert!(input().try_into_primitive::<Autodiff<Flex>>().is_ok());
            let ours = conv2d(&conv, input());
            let burns = conv.forward(input());
            assert_eq!(ours.dims(), burns.dims());
            assert_eq!(ours.dims()[1], cout);
            let probe = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let (a, bv) = (values(ours.clone()), values(burns.clone()));
            let scale = bv.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (p, q) in a.iter().zip(&bv) {
                assert!((p - q).abs() < 1e-5 * scale.max(1.0), "value {p} vs {q}");
            }
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (burns * probe).sum().backward();
            let what = format!(
                "kernel {:?} stride {:?} padding {:?}",
                c.kernel, c.stride, c.padding
            );
            let close = |name: &str, p: Tensor<4>, q: Tensor<4>| {
                let diff = (p.clone() - q).abs().max().into_scalar::<f32>();
                let scale = p.abs().max().into_scalar::<f32>();
                assert!(
                    scale > 1e-3 && diff < 2e-5 * scale.max(1.0),
                    "{name}, {what}: {diff} of {scale}"
                );
            };
            match (x.grad(&ga), x.grad(&gb)) {
                (Some(p), Some(q)) => close("input", p, q),
                (None, None) => assert!(!c.input_grad, "{what}: no input gradient"),
                _ => panic!("{what}: one input gradient only"),
            }
            let weight_grad = |g| conv.weight.val().grad(g).expect("weight gradient");
            close("weight", weight_grad(&ga), weight_grad(&gb));
            if let Some(bias) = &conv.bias {
                let (p, q) = (bias.val().grad(&ga).unwrap(), bias.val().grad(&gb).unwrap());
                let diff = (p - q).abs().max().into_scalar::<f32>();
                assert!(diff < 1e-3, "bias: {diff}");
            }
        }
    }

    /// Without autodiff (inference) the convolution is Burn's own.
    #[test]
    fn inference_is_burns_convolution() {
        let device = Device::flex();
        let conv = Conv2dConfig::new([3, 4], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let x = Tensor::<4>::random([2, 3, 8, 6], Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(values(conv2d(&conv, x.clone())), values(conv.forward(x)));
    }
}
