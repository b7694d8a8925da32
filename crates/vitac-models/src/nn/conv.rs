//! 2-d convolution as im2col matmuls on the CPU backend, forward and
//! backward.
//!
//! Why: Burn's CPU backend runs a convolution of few channels (the first
//! layers of the frame CNNs) on a direct per-channel path,
//! differentiates the input by a transposed convolution and the weights by
//! another convolution (the input's channels as its batch, the output
//! gradient as an output-sized kernel), which it runs as one small GEMM per
//! input channel with as many rows as the kernel has positions (9 for 3x3).
//! Together they were about a third of CNN+LSTM's profile (README's
//! performance section). Here every pass is a matmul per image over its
//! patches, laid out once, transposed, as `cols_b = [C kh kw, Ho Wo]`
//! (im2col; each kernel position of a channel is runs of input rows), with
//! the weight `W` as `[O, C kh kw]` and the image's output gradient as it
//! lies in NCHW, `dY_b = [O, Ho Wo]`:
//!
//! - forward `Y_b = W cols_b`, written in place in the `[B, O, Ho, Wo]` output,
//! - weight gradient `dW^T = sum_b cols_b dY_b^T`, transposed once at the end,
//! - input gradient `dX_b = col2im(W^T dY_b)` (each patch value added back
//!   where it was read),
//!
//! by `cpu::gemm` on the operands' strides (no transposed copies, no
//! gather of `dY` or scatter of `Y` between layouts), one image a thread
//! where a chunk has as many images as threads, each product's rows split
//! among them where it has fewer; in chunks of images that keep the columns
//! within a fixed budget. A bias is added after the convolution, so its
//! gradient is Burn's sum.
//! Pointwise unstrided unpadded kernels keep Burn's forward, which is
//! already one GEMM on the NCHW data. Other backends, dtypes, grouped
//! convolutions and asymmetric padding get Burn's convolution.
//!
//! At inference (nothing recorded for a backward pass), with an image for
//! each thread, one image is a task from its columns to its output, so the
//! columns are multiplied while in that core's cache; strided kernels skip
//! im2col altogether ([`direct`]); the bias and a following GELU
//! ([`conv2d_gelu`]) are applied to each image's output there, and a chain
//! of strided layers ([`conv2d_gelu_chain`]) takes each image through all
//! of them on one thread.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

mod direct;

use super::gelu::{gelu, shift_gelu_in_place};
use crate::cpu::{dense, gemm, gemm_block, Mat};

/// im2col values a chunk holds at most (32 MiB of f32).
const COLS_BUDGET: usize = 8 << 20;

/// `conv.forward(x)`: `[B, C, H, W] -> [B, O, Ho, Wo]`.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    conv2d_then(conv, x, false)
}

/// `gelu(conv.forward(x))`; at inference the bias and the GELU are applied
/// to each image's output rows right after its matmul, while they are in
/// cache, instead of as two more passes over the whole output. In training
/// it is exactly the two ops (the gradients are theirs).
pub fn conv2d_gelu(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    conv2d_then(conv, x, true)
}

/// `gelu(conv_n(... gelu(conv_1(x))))`. At inference, where every layer
/// takes the direct path ([`direct::applies`]) and the batch has an image
/// for each thread, each image goes through all the layers on one thread,
/// its maps staying in that core's cache between them; otherwise layer by
/// layer, by [`conv2d_gelu`].
pub fn conv2d_gelu_chain(convs: &[Conv2d], x: Tensor<4>) -> Tensor<4> {
    if let Some(y) = chain_at_inference(convs, &x) {
        return y;
    }
    convs.iter().fold(x, |x, conv| conv2d_gelu(conv, x))
}

fn chain_at_inference(convs: &[Conv2d], x: &Tensor<4>) -> Option<Tensor<4>> {
    if x.dtype() != DType::F32 || convs.is_empty() {
        return None;
    }
    let input = dense(&x.clone().try_into_primitive::<Flex>().ok()?);
    let mut dims: [usize; 4] = input.layout().shape().dims();
    if !by_image(dims[0]) {
        return None;
    }
    // Each layer's geometry on the previous one's output, its weight and bias.
    let mut operands = Vec::new();
    for conv in convs {
        let options = options_of(conv)?;
        let weight = dense(&conv.weight.val().try_into_primitive::<Flex>().ok()?);
        let bias = match &conv.bias {
            Some(b) => Some(dense(&b.val().try_into_primitive::<Flex>().ok()?)),
            None => None,
        };
        let geo = Geometry::of(dims, weight.layout().shape().dims(), &options);
        if !direct::applies(&geo) {
            return None;
        }
        dims = [dims[0], geo.out_channels, geo.out_hw[0], geo.out_hw[1]];
        operands.push((geo, weight, bias));
    }
    let layers: Vec<direct::Layer> = operands
        .iter()
        .map(|(geo, weight, bias)| direct::Layer {
            geo: *geo,
            weight: weight.storage::<f32>(),
            epilogue: Epilogue {
                bias: bias.as_ref().map(|b| b.storage::<f32>()),
                gelu: true,
            },
        })
        .collect();
    let mut out = vec![0.0f32; dims.iter().product()];
    direct::chain(&layers, input.storage::<f32>(), &mut out);
    let y = FlexTensor::from_data(TensorData::new(out, dims));
    Some(Tensor::from_primitive::<Flex>(y))
}

/// The options of `conv` where this module computes it (symmetric
/// padding, no groups); `None` sends it to Burn's convolution.
fn options_of(conv: &Conv2d) -> Option<ConvOptions<2>> {
    let padding = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            [top, left]
        }
        PaddingConfig2d::Valid => [0, 0],
        _ => return None,
    };
    (conv.groups == 1).then(|| ConvOptions::new(conv.stride, padding, conv.dilation, 1))
}

fn conv2d_then(conv: &Conv2d, x: Tensor<4>, then_gelu: bool) -> Tensor<4> {
    let unfused = |y: Tensor<4>| if then_gelu { gelu(y) } else { y };
    let (Some(options), DType::F32) = (options_of(conv), x.dtype()) else {
        return unfused(conv.forward(x));
    };
    if let (Ok(input), Ok(weight)) = (
        x.clone().try_into_primitive::<Flex>(),
        conv.weight.val().try_into_primitive::<Flex>(),
    ) {
        let bias = conv
            .bias
            .as_ref()
            .and_then(|b| b.val().try_into_primitive::<Flex>().ok())
            .map(|b| dense(&b));
        let epilogue = Epilogue {
            bias: bias.as_ref().map(|b| b.storage::<f32>()),
            gelu: then_gelu,
        };
        return Tensor::from_primitive::<Flex>(forward(input, weight, options, false, epilogue).0);
    }
    let (Ok(input), Ok(weight)) = (
        x.clone().try_into_primitive::<Autodiff<Flex>>(),
        conv.weight.val().try_into_primitive::<Autodiff<Flex>>(),
    ) else {
        return unfused(conv.forward(x));
    };
    let y = Tensor::from_primitive::<Autodiff<Flex>>(conv2d_tracked(input, weight, options));
    unfused(match &conv.bias {
        Some(bias) => {
            let out = bias.val().dims()[0];
            y + bias.val().reshape([1, out, 1, 1])
        }
        None => y,
    })
}

/// What the inference forward applies to each image's `[O, Ho Wo]` output
/// before it leaves the thread that computed it.
#[derive(Clone, Copy, Default)]
struct Epilogue<'a> {
    /// `[O]`, added to each output channel.
    bias: Option<&'a [f32]>,
    gelu: bool,
}

impl Epilogue<'_> {
    const NONE: Epilogue<'static> = Epilogue {
        bias: None,
        gelu: false,
    };

    /// On `y`, `[O, positions]`.
    fn apply(&self, y: &mut [f32], positions: usize) {
        if self.bias.is_some() || self.gelu {
            for (o, row) in y.chunks_exact_mut(positions).enumerate() {
                self.apply_channel(row, o);
            }
        }
    }

    /// On `row`, output channel `o`'s values.
    fn apply_channel(&self, row: &mut [f32], o: usize) {
        let shift = self.bias.map_or(0.0, |b| b[o]);
        if self.gelu {
            shift_gelu_in_place(row, shift);
        } else if self.bias.is_some() {
            row.iter_mut().for_each(|v| *v += shift);
        }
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
        /// The input, the weight, the options, the forward pass's columns
        /// where it kept them.
        type State = (FlexTensor, FlexTensor, ConvOptions<2>, Option<FlexTensor>);

        fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
            let [node_x, node_weight] = ops.parents;
            let grad = grads.consume::<Flex>(&ops.node);
            let (x, weight, options, cols) = ops.state;
            let wanted = Wanted {
                input: node_x.is_some(),
                weight: node_weight.is_some(),
            };
            let (dx, dw) = backward(&x, &weight, &grad, &options, wanted, cols);
            if let (Some(node), Some(dw)) = (node_weight, dw) {
                grads.register::<Flex>(node.id, dw);
            }
            if let (Some(node), Some(dx)) = (node_x, dx) {
                grads.register::<Flex>(node.id, dx);
            }
        }
    }

    let (xp, wp) = (x.primitive().clone(), weight.primitive().clone());
    match Conv2dBackward
        .prepare::<NoCheckpointing>([x.node(), weight.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            // Kept for the weight's gradient, which training always wants.
            let (y, cols) = forward(
                xp.clone(),
                wp.clone(),
                options.clone(),
                true,
                Epilogue::NONE,
            );
            prep.finish((xp, wp, options, cols), y)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(xp, wp, options, false, Epilogue::NONE).0),
    }
}

/// Sizes of one convolution.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    batch: usize,
    channels: usize,
    out_channels: usize,
    height: usize,
    width: usize,
    kernel: [usize; 2],
    out_hw: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
    dilation: [usize; 2],
}

impl Geometry {
    /// `x` `[B, C, H, W]`, `weight` `[O, C, kh, kw]`.
    fn new(x: &FlexTensor, weight: &FlexTensor, options: &ConvOptions<2>) -> Self {
        let dims = |t: &FlexTensor| t.layout().shape().dims();
        Self::of(dims(x), dims(weight), options)
    }

    /// Of input dims `[B, C, H, W]` and weight dims `[O, C, kh, kw]`.
    fn of(xd: [usize; 4], wd: [usize; 4], options: &ConvOptions<2>) -> Self {
        let [ph, pw] = [options.padding[0].0, options.padding[1].0];
        let out = |size: usize, k: usize, axis: usize| {
            let reach = options.dilation[axis] * k.saturating_sub(1) + 1;
            (size + 2 * [ph, pw][axis])
                .checked_sub(reach)
                .map_or(0, |room| room / options.stride[axis] + 1)
        };
        Geometry {
            batch: xd[0],
            channels: xd[1],
            out_channels: wd[0],
            height: xd[2],
            width: xd[3],
            kernel: [wd[2], wd[3]],
            out_hw: [out(xd[2], wd[2], 0), out(xd[3], wd[3], 1)],
            stride: options.stride,
            padding: [ph, pw],
            dilation: options.dilation,
        }
    }

    /// Output positions of one image, `Ho Wo`.
    fn positions(&self) -> usize {
        self.out_hw[0] * self.out_hw[1]
    }

    /// Rows of `cols`: `C kh kw`.
    fn patch_len(&self) -> usize {
        self.channels * self.kernel[0] * self.kernel[1]
    }

    /// Images a chunk of columns holds.
    fn images_per_chunk(&self) -> usize {
        (COLS_BUDGET / (self.positions() * self.patch_len()).max(1)).clamp(1, self.batch.max(1))
    }

    /// The outputs `o` along `axis` (0 rows, 1 columns) whose input
    /// index `o s + k d - p` lies inside the image, for kernel index `k`.
    fn outputs_inside(&self, axis: usize, k: usize) -> std::ops::Range<usize> {
        let (s, reach, p) = (
            self.stride[axis],
            k * self.dilation[axis],
            self.padding[axis],
        );
        let size = [self.height, self.width][axis];
        // o s + reach >= p  and  o s + reach < p + size.
        let limit = |bound: usize| {
            bound
                .saturating_sub(reach)
                .div_ceil(s)
                .min(self.out_hw[axis])
        };
        let (first, past) = (limit(p), limit(p + size));
        first..past.max(first)
    }

    /// Where kernel position `(i, j)` reads: its runs over an image's
    /// output rows, the plane offset of its first input value and the
    /// columns' offset of its first output inside; `None` where it reads
    /// only padding.
    fn lines(&self, (i, j): (usize, usize)) -> Option<(Lines, usize, usize)> {
        let (rows, columns) = (self.outputs_inside(0, i), self.outputs_inside(1, j));
        if columns.is_empty() || rows.is_empty() {
            return None;
        }
        // The input value of the first output inside; from there each
        // output row steps `sh W` input values and each column `sw`.
        let first_row = rows.start * self.stride[0] + i * self.dilation[0] - self.padding[0];
        let first_column = columns.start * self.stride[1] + j * self.dilation[1] - self.padding[1];
        let lines = Lines {
            count: rows.len(),
            len: columns.len(),
            dst_step: self.out_hw[1],
            src_step: self.stride[0] * self.width,
        };
        let cols_at = rows.start * self.out_hw[1] + columns.start;
        Some((lines, first_row * self.width + first_column, cols_at))
    }

    /// One row of the transposed im2col, kernel position `(i, j)` of one
    /// channel `plane` (`[H, W]`) over one image's output positions `out`
    /// (`[Ho Wo]`), which arrives zeroed: where the kernel reads padding it
    /// is left so (a fill of one or two values a row is a `memset` call,
    /// which cost more than the row's gather on the per-frame CNNs' maps).
    fn im2col_plane(&self, plane: &[f32], tap: (usize, usize), out: &mut [f32]) {
        let Some((lines, plane_at, cols_at)) = self.lines(tap) else {
            return;
        };
        let (dst, src) = (&mut out[cols_at..], &plane[plane_at..]);
        match self.stride[1] {
            1 => lines.gather::<1>(dst, src),
            2 => lines.gather::<2>(dst, src),
            3 => lines.gather::<3>(dst, src),
            4 => lines.gather::<4>(dst, src),
            sw => lines.gather_by(dst, src, sw),
        }
    }

    /// The transpose of [`im2col_plane`](Self::im2col_plane): adds one row
    /// of patch gradients `cols` (`[Ho Wo]`) where kernel position `(i, j)`
    /// read the channel's `plane`.
    fn col2im_plane(&self, cols: &[f32], tap: (usize, usize), plane: &mut [f32]) {
        let Some((lines, plane_at, cols_at)) = self.lines(tap) else {
            return;
        };
        let (dst, src) = (&mut plane[plane_at..], &cols[cols_at..]);
        match self.stride[1] {
            1 => lines.scatter_add::<1>(dst, src),
            2 => lines.scatter_add::<2>(dst, src),
            3 => lines.scatter_add::<3>(dst, src),
            4 => lines.scatter_add::<4>(dst, src),
            sw => lines.scatter_add_by(dst, src, sw),
        }
    }

    /// [`im2col`](Self::im2col) into new columns, in parallel.
    fn columns(&self, xs: &[f32], first: usize, images: usize) -> Vec<f32> {
        let mut cols = vec![0.0f32; self.patch_len() * images * self.positions()];
        self.im2col(xs, first, images, &mut cols, true);
        cols
    }

    /// Writes `cols` `[C kh kw, images Ho Wo]`, zeroed, for the images
    /// from `first`; one kernel position of one channel a task where
    /// `parallel`.
    fn im2col(&self, xs: &[f32], first: usize, images: usize, cols: &mut [f32], parallel: bool) {
        let [kh, kw] = self.kernel;
        let (positions, plane_len) = (self.positions(), self.height * self.width);
        let rows = images * positions;
        debug_assert_eq!(cols.len(), self.patch_len() * rows);
        let row = |(k, out): (usize, &mut [f32])| {
            let (c, i, j) = (k / (kh * kw), (k / kw) % kh, k % kw);
            for (b, dst) in out.chunks_exact_mut(positions).enumerate() {
                let at = ((first + b) * self.channels + c) * plane_len;
                self.im2col_plane(&xs[at..at + plane_len], (i, j), dst);
            }
        };
        if parallel {
            cols.par_chunks_mut(rows).enumerate().for_each(row);
        } else {
            cols.chunks_mut(rows).enumerate().for_each(row);
        }
    }

    /// Adds `dcols` `[C kh kw, Ho Wo]`, one image's patch gradients, into
    /// `dx`, its `[C, H, W]` gradient; one channel a task where `parallel`.
    fn col2im(&self, dcols: &[f32], dx: &mut [f32], parallel: bool) {
        let [kh, kw] = self.kernel;
        let (positions, plane_len) = (self.positions(), self.height * self.width);
        let channel = |(c, plane): (usize, &mut [f32])| {
            for (i, j) in (0..kh).flat_map(|i| (0..kw).map(move |j| (i, j))) {
                let k = (c * kh + i) * kw + j;
                self.col2im_plane(&dcols[k * positions..][..positions], (i, j), plane);
            }
        };
        if parallel {
            dx.par_chunks_mut(plane_len).enumerate().for_each(channel);
        } else {
            dx.chunks_mut(plane_len).enumerate().for_each(channel);
        }
    }
}

/// Whether a chunk's images are shared among the pool's threads, one image's
/// products a task on one thread; with fewer images than threads, the images
/// go in turn and each product's rows are split among the threads instead.
fn by_image(images: usize) -> bool {
    images >= rayon::current_num_threads()
}

fn matrix(values: Vec<f32>, rows: usize, columns: usize) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, [rows, columns]))
}

/// `Y [B, O, Ho, Wo]`, image b's `[O, Ho Wo]` being `W cols_b`, then
/// `epilogue`; with `keep`, also the columns `[C kh kw, B Ho Wo]` where
/// the whole batch is one chunk, for the weight gradient to reuse.
fn forward(
    x: FlexTensor,
    weight: FlexTensor,
    options: ConvOptions<2>,
    keep: bool,
    epilogue: Epilogue,
) -> (FlexTensor, Option<FlexTensor>) {
    let geo = Geometry::new(&x, &weight, &options);
    let pointwise = geo.kernel == [1, 1] && geo.stride == [1, 1] && geo.padding == [0, 0];
    let [ho, wo] = geo.out_hw;
    let (out_ch, positions, patch_len) = (geo.out_channels, geo.positions(), geo.patch_len());
    let as_output = |out| FlexTensor::from_data(TensorData::new(out, [geo.batch, out_ch, ho, wo]));
    if pointwise || geo.batch * positions * out_ch * patch_len == 0 {
        let y = <Flex as ModuleOps<Flex>>::conv2d(x, weight, None, options);
        if epilogue.bias.is_none() && !epilogue.gelu {
            return (y, None);
        }
        let mut out = dense(&y).storage::<f32>().to_vec();
        out.par_chunks_mut((out_ch * positions).max(1))
            .for_each(|y| epilogue.apply(y, positions));
        return (as_output(out), None);
    }
    let (x, w) = (dense(&x), dense(&weight));
    let (xs, w) = (x.storage::<f32>(), w.storage::<f32>());
    let mut out = vec![0.0f32; geo.batch * out_ch * positions];
    if !keep && by_image(geo.batch) && direct::applies(&geo) {
        direct::forward(&geo, xs, w, &mut out, epilogue);
        return (as_output(out), None);
    }
    let w = Mat::dense(w, [out_ch, patch_len]);
    if !keep && by_image(geo.batch) && patch_len * positions <= IMAGE_COLS_BUDGET {
        forward_by_image(&geo, xs, w, &mut out, epilogue);
        return (as_output(out), None);
    }
    let per_chunk = geo.images_per_chunk();
    let mut kept = None;
    for first in (0..geo.batch).step_by(per_chunk) {
        let images = per_chunk.min(geo.batch - first);
        let rows = images * positions;
        let cols = geo.columns(xs, first, images);
        let image_cols =
            |b: usize| Mat::dense(&cols, [patch_len, rows]).cols(b * positions, positions);
        let ys = out[first * out_ch * positions..][..images * out_ch * positions]
            .chunks_mut(out_ch * positions);
        if by_image(images) {
            ys.collect::<Vec<_>>()
                .into_par_iter()
                .enumerate()
                .for_each(|(b, y)| {
                    gemm_block(y, w, image_cols(b), 0.0);
                    epilogue.apply(y, positions);
                });
        } else {
            ys.enumerate().for_each(|(b, y)| {
                gemm(y, w, image_cols(b), 0.0);
                y.par_chunks_mut(positions)
                    .enumerate()
                    .for_each(|(o, row)| epilogue.apply_channel(row, o));
            });
        }
        if keep && images == geo.batch {
            kept = Some(matrix(cols, patch_len, rows));
        }
    }
    (as_output(out), kept)
}

/// Values of one image's columns that [`forward_by_image`] keeps in a
/// thread's buffer (4 MiB of f32; the frame CNNs' layers need 0.1-0.3 MiB).
const IMAGE_COLS_BUDGET: usize = 1 << 20;

thread_local! {
    /// A thread's columns of one image, reused from image to image so they
    /// stay in its cache.
    static IMAGE_COLS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The inference forward, one image a task from im2col to epilogue on one
/// thread: its columns are written, multiplied and dropped while they are
/// in that core's cache, instead of all images' columns being laid out
/// first (in CNN+LSTM's frame CNNs at batch 1, 8 frames of 0.2-0.6 MiB
/// each, more than a core's L2).
fn forward_by_image(geo: &Geometry, xs: &[f32], w: Mat, out: &mut [f32], epilogue: Epilogue) {
    let (positions, patch_len) = (geo.positions(), geo.patch_len());
    out.par_chunks_mut(geo.out_channels * positions)
        .enumerate()
        .for_each(|(b, y)| {
            IMAGE_COLS.with_borrow_mut(|cols| {
                cols.clear();
                cols.resize(patch_len * positions, 0.0);
                geo.im2col(xs, b, 1, cols, false);
                gemm_block(y, w, Mat::dense(cols, [patch_len, positions]), 0.0);
            });
            epilogue.apply(y, positions);
        });
}

/// Which gradients the backward pass computes.
#[derive(Debug, Clone, Copy)]
struct Wanted {
    input: bool,
    weight: bool,
}

/// `(dX [B, C, H, W], dW [O, C, kh, kw])` from the output gradient `grad`
/// `[B, O, Ho, Wo]`, image b's `dY_b` being `[O, Ho Wo]` as it lies: per
/// chunk, `dW += sum_b dY_b cols_b^T` and `dX_b = col2im(W^T dY_b)`;
/// `kept_cols` are the forward pass's columns of the whole batch, if it
/// kept them.
fn backward(
    x: &FlexTensor,
    weight: &FlexTensor,
    grad: &FlexTensor,
    options: &ConvOptions<2>,
    wanted: Wanted,
    kept_cols: Option<FlexTensor>,
) -> (Option<FlexTensor>, Option<FlexTensor>) {
    let geo = Geometry::new(x, weight, options);
    let (out_ch, positions, patch_len) = (geo.out_channels, geo.positions(), geo.patch_len());
    let (x, grad, weight) = (dense(x), dense(grad), dense(weight));
    // `W^T` as a view: the gemm crate packs its panels, a small matrix
    // (a dense copy cost more than that packing in VTFSA's profile).
    let w_t = Mat::dense(weight.storage::<f32>(), [out_ch, patch_len]).t();
    let (xs, gs) = (x.storage::<f32>(), grad.storage::<f32>());
    let image_len = geo.channels * geo.height * geo.width;
    let mut dx = wanted.input.then(|| vec![0.0f32; geo.batch * image_len]);
    // `dW^T [C kh kw, O] = sum_b cols_b dY_b^T`: laid out so, the long
    // operand (the columns) is read row by row, and what the gemm crate
    // gathers into its panels is only `dY_b`, `O / (C kh kw)` as much
    // (1/9 to 1/4.5 in the ResNets) as `dW = dY_b cols_b^T` would gather.
    let mut dw_t = wanted.weight.then(|| vec![0.0f32; patch_len * out_ch]);
    let per_chunk = geo.images_per_chunk();
    for first in (0..geo.batch).step_by(per_chunk) {
        let images = per_chunk.min(geo.batch - first);
        let dy = |b: usize| {
            Mat::dense(
                &gs[(first + b) * out_ch * positions..][..out_ch * positions],
                [out_ch, positions],
            )
        };
        if let Some(dw_t) = dw_t.as_mut() {
            let cols = match (&kept_cols, first) {
                (Some(cols), 0) => cols.clone(),
                _ => matrix(
                    geo.columns(xs, first, images),
                    patch_len,
                    images * positions,
                ),
            };
            let cols = Mat::of(&cols);
            let image_cols = |b: usize| cols.cols(b * positions, positions);
            add_weight_gradient(dw_t, images, |acc, b, parallel| {
                if parallel {
                    gemm(acc, image_cols(b), dy(b).t(), 1.0)
                } else {
                    gemm_block(acc, image_cols(b), dy(b).t(), 1.0)
                }
            });
        }
        if let Some(dx) = dx.as_mut() {
            let chunk = &mut dx[first * image_len..][..images * image_len];
            let image = |(b, dx): (usize, &mut [f32]), parallel: bool| {
                let mut dcols = vec![0.0f32; patch_len * positions];
                if parallel {
                    gemm(&mut dcols, w_t, dy(b), 0.0);
                } else {
                    gemm_block(&mut dcols, w_t, dy(b), 0.0);
                }
                geo.col2im(&dcols, dx, parallel);
            };
            if by_image(images) {
                chunk
                    .par_chunks_mut(image_len)
                    .enumerate()
                    .for_each(|item| image(item, false));
            } else {
                chunk
                    .chunks_mut(image_len)
                    .enumerate()
                    .for_each(|item| image(item, true));
            }
        }
    }
    let [kh, kw] = geo.kernel;
    let dw = dw_t.map(|dw_t| {
        let dw = transposed(&dw_t, [patch_len, out_ch]);
        FlexTensor::from_data(TensorData::new(dw, [out_ch, geo.channels, kh, kw]))
    });
    let dx = dx.map(|v| {
        FlexTensor::from_data(TensorData::new(
            v,
            [geo.batch, geo.channels, geo.height, geo.width],
        ))
    });
    (dx, dw)
}

/// The dense row-major `[columns, rows]` transpose of the dense row-major
/// `[rows, columns]` matrix `m`.
fn transposed(m: &[f32], [rows, columns]: [usize; 2]) -> Vec<f32> {
    debug_assert_eq!(m.len(), rows * columns);
    // In 16 x 16 tiles, so the writes of a tile stay in 16 cache lines.
    const TILE: usize = 16;
    let mut t = vec![0.0f32; m.len()];
    for r0 in (0..rows).step_by(TILE) {
        for c0 in (0..columns).step_by(TILE) {
            for r in r0..(r0 + TILE).min(rows) {
                let row = &m[r * columns..][c0..(c0 + TILE).min(columns)];
                for (c, &v) in (c0..).zip(row) {
                    t[c * rows + r] = v;
                }
            }
        }
    }
    t
}

/// Adds the weight gradients of `images` images into `dw_t` by
/// `product(acc, b, parallel)` (`acc += cols_b dY_b^T`). Shared among the
/// threads, the images go in fixed contiguous groups, one accumulator a
/// group, summed in group order: the result does not depend on which
/// thread ran what.
fn add_weight_gradient(
    dw_t: &mut [f32],
    images: usize,
    product: impl Fn(&mut [f32], usize, bool) + Sync,
) {
    if !by_image(images) {
        (0..images).for_each(|b| product(dw_t, b, true));
        return;
    }
    let per_group = images.div_ceil(rayon::current_num_threads());
    let groups: Vec<Vec<f32>> = (0..images.div_ceil(per_group))
        .into_par_iter()
        .map(|g| {
            let mut acc = vec![0.0f32; dw_t.len()];
            (g * per_group..((g + 1) * per_group).min(images))
                .for_each(|b| product(&mut acc, b, false));
            acc
        })
        .collect();
    for acc in groups {
        dw_t.iter_mut().zip(&acc).for_each(|(d, a)| *d += a);
    }
}

/// `count` runs of `len` values, run `r` read from `src[r src_step ..]`
/// every `S`-th value and written to `dst[r dst_step ..]`: one kernel
/// position's im2col over an image's rows, with no per-row bookkeeping
/// beyond the two offsets (on the frame CNNs' maps, rows of 8 to 50
/// outputs, that bookkeeping had cost more than the values' copying).
#[derive(Clone, Copy)]
struct Lines {
    count: usize,
    len: usize,
    dst_step: usize,
    src_step: usize,
}

impl Lines {
    #[inline(always)]
    fn gather<const S: usize>(self, dst: &mut [f32], src: &[f32]) {
        // Every run reads `(len - 1) S + 1` values; in whole strides of S
        // where they lie inside `src`, the last value alone otherwise.
        let reach = (self.len - 1) * S + 1;
        for r in 0..self.count {
            let (d, s) = (
                &mut dst[r * self.dst_step..][..self.len],
                &src[r * self.src_step..][..reach],
            );
            if S == 1 {
                d.copy_from_slice(s);
                continue;
            }
            let (steps, last) = s.as_chunks::<S>();
            for (v, step) in d.iter_mut().zip(steps) {
                *v = step[0];
            }
            if let Some(&l) = last.first() {
                d[self.len - 1] = l;
            }
        }
    }

    /// The transpose of [`gather`](Self::gather): run `r` of `cols`
    /// (`cols[r dst_step ..]`) added into `plane[r src_step ..]` every
    /// `S`-th value.
    #[inline(always)]
    fn scatter_add<const S: usize>(self, plane: &mut [f32], cols: &[f32]) {
        let reach = (self.len - 1) * S + 1;
        for r in 0..self.count {
            let c = &cols[r * self.dst_step..][..self.len];
            let p = &mut plane[r * self.src_step..][..reach];
            if S == 1 {
                p.iter_mut().zip(c).for_each(|(p, c)| *p += c);
                continue;
            }
            let (steps, last) = p.as_chunks_mut::<S>();
            for (step, v) in steps.iter_mut().zip(c) {
                step[0] += v;
            }
            if let Some(l) = last.first_mut() {
                *l += c[self.len - 1];
            }
        }
    }

    fn scatter_add_by(self, plane: &mut [f32], cols: &[f32], stride: usize) {
        for r in 0..self.count {
            let c = &cols[r * self.dst_step..][..self.len];
            let p = &mut plane[r * self.src_step..];
            for (k, v) in c.iter().enumerate() {
                p[k * stride] += v;
            }
        }
    }

    fn gather_by(self, dst: &mut [f32], src: &[f32], stride: usize) {
        for r in 0..self.count {
            let d = &mut dst[r * self.dst_step..][..self.len];
            let s = &src[r * self.src_step..];
            for (k, v) in d.iter_mut().enumerate() {
                *v = s[k * stride];
            }
        }
    }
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
    /// unpadded one, a non-square one, a pointwise one, one image, padding
    /// wider than the kernel, on a transposed view of the input, on an input
    /// that needs no gradient (a first layer), and for a batch of three
    /// images in chunks of two (the last one partial).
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
            // Pointwise: Burn's forward, this op's gradients.
            case([5, 3], [1, 1], [1, 1], [0, 0], [2, 6, 7]),
            // One image: the output is the matmul's own layout.
            case([3, 8], [3, 3], [2, 2], [1, 1], [1, 12, 10]),
            // Padding wider than the kernel's reach on the left.
            case([2, 3], [2, 2], [3, 3], [3, 3], [2, 5, 4]),
            // Stride 4 (the gathers are compiled for strides 1 to 4), and
            // stride 5 (the general gather).
            case([2, 3], [5, 5], [4, 4], [2, 2], [2, 13, 11]),
            case([2, 3], [3, 3], [5, 5], [1, 1], [2, 17, 16]),
            // 200 x 210 positions x 72 columns: two images a chunk.
            case([8, 4], [3, 3], [1, 1], [1, 1], [3, 200, 210]),
        ];
        // On one thread every chunk goes one image a task; on two, chunks of
        // two images too, their weight gradients in two groups; on four, more
        // than a chunk's images, each product's rows are split: every path on
        // any machine.
        let pools = [1, 2, 4].map(|threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a thread pool")
        });
        for (pool, c) in pools.iter().flat_map(|p| cases.iter().map(move |c| (p, c))) {
            pool.install(|| check(c, &device));
        }
        fn check(c: &Case, device: &Device) {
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
                .init(device);
            let shape = if c.view {
                [b, cin, w, h]
            } else {
                [b, cin, h, w]
            };
            let mut x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), device);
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
            let probe = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), device);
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

    /// Without autodiff (inference) the op gives Burn's convolution too,
    /// and `conv2d_gelu` Burn's GELU of it, on every inference path: the
    /// direct kernels (strides 2 and 3, a batch of at least a thread's
    /// images), im2col one image a task (stride (2, 1)) and the chunked
    /// products (one image, or fewer images than threads).
    #[test]
    fn inference_equals_burns_convolution() {
        let device = Device::flex();
        device.seed(2);
        let pools = [1, 4].map(|threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a thread pool")
        });
        for (in_ch, out_ch, stride) in [(3, 4, [2, 1]), (3, 16, [2, 2]), (5, 9, [3, 3])] {
            let conv = Conv2dConfig::new([in_ch, out_ch], [3, 3])
                .with_stride(stride)
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(&device);
            for (pool, batch) in pools.iter().flat_map(|p| [1, 3].map(|b| (p, b))) {
                let shape = [batch, in_ch, 19, 14];
                let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
                assert!(x.clone().try_into_primitive::<Flex>().is_ok());
                let burns = conv.forward(x.clone());
                let (plain, activated) =
                    pool.install(|| (conv2d(&conv, x.clone()), conv2d_gelu(&conv, x)));
                assert_eq!(plain.dims(), burns.dims());
                assert_eq!(activated.dims(), burns.dims());
                let reference = values(burn::tensor::activation::gelu(burns.clone()));
                let what = format!("stride {stride:?}, batch {batch}");
                for (p, q) in values(plain).iter().zip(&values(burns)) {
                    assert!((p - q).abs() < 1e-5, "{what}: {p} vs {q}");
                }
                for (p, q) in values(activated).iter().zip(&reference) {
                    assert!((p - q).abs() < 2e-5, "{what}, GELU: {p} vs {q}");
                }
            }
        }
    }

    /// A chain of convolutions with GELU equals Burn's layer by layer: the
    /// frame CNN's three stride-2 layers (one image a task through all of
    /// them), and a chain with a stride-1 layer (layer by layer).
    #[test]
    fn chain_equals_burns_layers() {
        let device = Device::flex();
        device.seed(5);
        let conv = |i: usize, o: usize, s: usize| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_stride([s, s])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(&device)
        };
        let frame_cnn = vec![conv(3, 8, 2), conv(8, 16, 2), conv(16, 32, 2)];
        let mixed = vec![conv(3, 8, 2), conv(8, 8, 1)];
        let pools = [1, 2].map(|threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a thread pool")
        });
        for (convs, pool) in [&frame_cnn, &mixed]
            .into_iter()
            .flat_map(|c| pools.iter().map(move |p| (c, p)))
        {
            let x = Tensor::<4>::random([3, 3, 30, 41], Distribution::Normal(0.0, 1.0), &device);
            let ours = pool.install(|| conv2d_gelu_chain(convs, x.clone()));
            let burns = convs
                .iter()
                .fold(x, |x, c| burn::tensor::activation::gelu(c.forward(x)));
            assert_eq!(ours.dims(), burns.dims());
            for (p, q) in values(ours).iter().zip(&values(burns)) {
                assert!((p - q).abs() < 3e-5, "{p} vs {q}");
            }
        }
    }
}
