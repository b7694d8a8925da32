//! 2-d convolution whose weight gradient is one im2col matmul on the CPU
//! backend.
//!
//! Why: Burn differentiates a convolution's weights by another convolution
//! (the input's channels as its batch, the images as its channels, the
//! output gradient as an output-sized kernel), which the CPU backend runs as
//! one small GEMM per input channel with as many rows as the kernel has
//! positions (9 for 3x3): most of a ResNet training step went there
//! (profile in the README's performance section). Here the input's patches
//! are laid out once as rows `[B Ho Wo, C kh kw]` (im2col) and the weight
//! gradient is one matmul, `dW = dY^T cols` with `dY` as `[O, B Ho Wo]`,
//! in chunks of images that keep the rows within a fixed budget. The
//! forward pass and the input's gradient are Burn's; a bias is added after
//! the convolution, so its gradient is Burn's sum.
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
    channels: usize,
    height: usize,
    width: usize,
    kernel: [usize; 2],
    out_hw: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
    dilation: [usize; 2],
}

impl Geometry {
    /// Columns of one im2col row: `C kh kw`, in the weight's order.
    fn row_len(&self) -> usize {
        self.channels * self.kernel[0] * self.kernel[1]
    }

    /// Row of output position `(y, x)` of `image` (`[C, H, W]`) into `out`.
    fn im2col_row(&self, image: &[f32], (y, x): (usize, usize), out: &mut [f32]) {
        let [kh, kw] = self.kernel;
        let mut k = 0;
        for c in 0..self.channels {
            let plane = &image[c * self.height * self.width..(c + 1) * self.height * self.width];
            for i in 0..kh {
                let row = (y * self.stride[0] + i * self.dilation[0]).checked_sub(self.padding[0]);
                for j in 0..kw {
                    let col =
                        (x * self.stride[1] + j * self.dilation[1]).checked_sub(self.padding[1]);
                    out[k] = match (row, col) {
                        (Some(r), Some(col)) if r < self.height && col < self.width => {
                            plane[r * self.width + col]
                        }
                        _ => 0.0,
                    };
                    k += 1;
                }
            }
        }
    }
}

/// `dW [O, C, kh, kw] = sum over images and output positions of dY x patch`.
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
        channels,
        height: xd[2],
        width: xd[3],
        kernel: [kh, kw],
        out_hw: [gd[2], gd[3]],
        stride: options.stride,
        padding: [options.padding[0].0, options.padding[1].0],
        dilation: options.dilation,
    };
    let (batch, positions, row_len) = (xd[0], gd[2] * gd[3], geo.row_len());
    if batch * positions * row_len * out_ch == 0 {
        let zeros = vec![0.0f32; out_ch * row_len];
        return FlexTensor::from_data(TensorData::new(zeros, [out_ch, channels, kh, kw]));
    }
    let (xs, gs) = (x.storage::<f32>(), grad.storage::<f32>());
    let image_len = channels * geo.height * geo.width;
    let per_chunk = (COLS_BUDGET / (positions * row_len).max(1)).clamp(1, batch.max(1));
    let mut total: Option<FlexTensor> = None;
    for first in (0..batch).step_by(per_chunk) {
        let images = per_chunk.min(batch - first);
        let rows = images * positions;
        // im2col of the chunk: [images Ho Wo, C kh kw], one output row a task.
        let mut cols = vec![0.0f32; rows * row_len];
        let wo = geo.out_hw[1];
        cols.par_chunks_mut(wo * row_len)
            .enumerate()
            .for_each(|(line, out)| {
                let (b, y) = (first + line / geo.out_hw[0], line % geo.out_hw[0]);
                let image = &xs[b * image_len..(b + 1) * image_len];
                for (x, row) in out.chunks_mut(row_len).enumerate() {
                    geo.im2col_row(image, (y, x), row);
                }
            });
        // dY of the chunk as [O, images Ho Wo].
        let mut dy = vec![0.0f32; out_ch * rows];
        dy.par_chunks_mut(rows).enumerate().for_each(|(o, out)| {
            for (k, dst) in out.chunks_mut(positions).enumerate() {
                let at = ((first + k) * out_ch + o) * positions;
                dst.copy_from_slice(&gs[at..at + positions]);
            }
        });
        let part = <Flex as FloatTensorOps<Flex>>::float_matmul(
            FlexTensor::from_data(TensorData::new(dy, [out_ch, rows])),
            FlexTensor::from_data(TensorData::new(cols, [rows, row_len])),
        );
        total = Some(match total {
            Some(t) => <Flex as FloatTensorOps<Flex>>::float_add(t, part),
            None => part,
        });
    }
    let total = total.expect("a batch of at least one image");
    <Flex as FloatTensorOps<Flex>>::float_reshape(total, [out_ch, channels, kh, kw].into())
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
