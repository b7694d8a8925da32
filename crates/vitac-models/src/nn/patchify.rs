//! Cutting images into patch rows as one gather on the CPU backend, with
//! its backward pass (the scatter back).
//!
//! Why: as a reshape, a permutation and another reshape, the backend copies
//! the six-dimensional view one value at a time through its generic strided
//! copy; every clip entering a patch embedding, and every token map a patch
//! merge reads, went through it (3-5 % of a transformer's training step in
//! the README's profiles). Here each patch row is `C kh` runs of `kw`
//! adjacent pixels, copied as slices. Patches do not overlap, so the
//! backward pass writes each input gradient value once (zero where the
//! patches dropped pixels beyond the last whole patch).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::{dense, record};

/// `x` `[N, C, H, W]` -> `[N Gh Gw, C kh kw]` (see [`super::patch::patch_rows`])
/// on the CPU backend in f32; `None` elsewhere.
pub(crate) fn patch_rows_op(x: &Tensor<4>, kh: usize, kw: usize) -> Option<Tensor<2>> {
    if x.dtype() != DType::F32 || kh == 0 || kw == 0 {
        return None;
    }
    if let Ok(xp) = x.clone().try_into_primitive::<Autodiff<Flex>>() {
        let input = dense(xp.primitive());
        let geometry = Geometry::new(&input, [kh, kw]);
        let rows = gather(&input, geometry);
        let y = record(PatchRowsBackward, [xp.node()], geometry, rows);
        return Some(Tensor::from_primitive::<Autodiff<Flex>>(y));
    }
    let xp = x.clone().try_into_primitive::<Flex>().ok()?;
    let input = dense(&xp);
    let geometry = Geometry::new(&input, [kh, kw]);
    Some(Tensor::from_primitive::<Flex>(gather(&input, geometry)))
}

/// The input's and the patches' sizes.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    /// `[N, C, H, W]`.
    input: [usize; 4],
    kernel: [usize; 2],
    /// `[Gh, Gw]`.
    grid: [usize; 2],
}

impl Geometry {
    fn new(x: &FlexTensor, kernel: [usize; 2]) -> Self {
        let s = x.layout().shape();
        let input = [s[0], s[1], s[2], s[3]];
        Geometry {
            input,
            kernel,
            grid: [input[2] / kernel[0], input[3] / kernel[1]],
        }
    }

    /// Values of one patch row, `C kh kw`.
    fn row_len(&self) -> usize {
        self.input[1] * self.kernel[0] * self.kernel[1]
    }

    /// The `kw` input values patch `(gy, gx)` of image `n` reads for its
    /// channel `c`, kernel row `i`, as an offset into the dense input.
    fn run(&self, (n, c): (usize, usize), (gy, gx): (usize, usize), i: usize) -> usize {
        let [_, ch, h, w] = self.input;
        ((n * ch + c) * h + gy * self.kernel[0] + i) * w + gx * self.kernel[1]
    }

    /// Calls `f(patch row offset, input offset)` for every run of patch
    /// row `(gy, gx)` of image `n`.
    fn runs(&self, n: usize, (gy, gx): (usize, usize), mut f: impl FnMut(usize, usize)) {
        let [kh, kw] = self.kernel;
        for c in 0..self.input[1] {
            for i in 0..kh {
                f((c * kh + i) * kw, self.run((n, c), (gy, gx), i));
            }
        }
    }
}

/// The patch rows `[N Gh Gw, C kh kw]` of the dense input; one grid row
/// of one image a task.
fn gather(x: &FlexTensor, geo: Geometry) -> FlexTensor {
    let xs = x.storage::<f32>();
    let ([gh, gw], row_len, kw) = (geo.grid, geo.row_len(), geo.kernel[1]);
    let mut rows = vec![0.0f32; geo.input[0] * gh * gw * row_len];
    if !rows.is_empty() {
        rows.par_chunks_mut(gw * row_len)
            .enumerate()
            .for_each(|(ny, out)| {
                let (n, gy) = (ny / gh, ny % gh);
                for (gx, row) in out.chunks_exact_mut(row_len).enumerate() {
                    geo.runs(n, (gy, gx), |to, from| {
                        row[to..to + kw].copy_from_slice(&xs[from..from + kw]);
                    });
                }
            });
    }
    FlexTensor::from_data(TensorData::new(rows, [geo.input[0] * gh * gw, row_len]))
}

/// The input gradient `[N, C, H, W]` from the rows' gradient; one image a
/// task (an image's patches are the only writers of its values).
fn scatter(grad: &FlexTensor, geo: Geometry) -> FlexTensor {
    let gs = grad.storage::<f32>();
    let [n, c, h, w] = geo.input;
    let ([gh, gw], row_len, kw) = (geo.grid, geo.row_len(), geo.kernel[1]);
    let image_len = c * h * w;
    let mut dx = vec![0.0f32; n * image_len];
    if image_len > 0 {
        dx.par_chunks_mut(image_len)
            .enumerate()
            .for_each(|(image, dst)| {
                for gy in 0..gh {
                    for gx in 0..gw {
                        let row = &gs[((image * gh + gy) * gw + gx) * row_len..][..row_len];
                        geo.runs(image, (gy, gx), |from, to| {
                            let to = to - image * image_len;
                            dst[to..to + kw].copy_from_slice(&row[from..from + kw]);
                        });
                    }
                }
            });
    }
    FlexTensor::from_data(TensorData::new(dx, [n, c, h, w]))
}

#[derive(Debug)]
struct PatchRowsBackward;

impl Backward<Flex, 1> for PatchRowsBackward {
    type State = Geometry;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = dense(&grads.consume::<Flex>(&ops.node));
        if let Some(node) = ops.parents.into_iter().next().flatten() {
            grads.register::<Flex>(node.id, scatter(&grad, ops.state));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use crate::nn::patch::patch_rows_by_reshape;
    use burn::tensor::{Device, Distribution};

    /// The gather equals the reshape-and-permute rows in value, and its
    /// scatter their gradient, on whole patches, on a crop (pixels past the
    /// last whole patch dropped, their gradient zero), on a strided view,
    /// and without autodiff.
    #[test]
    fn equals_the_reshaped_rows_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        let normal = Distribution::Normal(0.0, 1.0);
        for (dims, kernel, view) in [
            ([2, 3, 8, 12], [4, 3], false),
            ([3, 2, 10, 9], [4, 4], false),
            ([2, 3, 12, 8], [3, 4], true),
        ] {
            let x = Tensor::<4>::random(dims, normal, &device).require_grad();
            let input = || {
                if view {
                    x.clone().swap_dims(2, 3)
                } else {
                    x.clone()
                }
            };
            let ours = patch_rows_op(&input(), kernel[0], kernel[1])
                .expect("the op runs on the CPU backend");
            let (reference, _) = patch_rows_by_reshape(input(), kernel[0], kernel[1]);
            assert_eq!(ours.dims(), reference.dims());
            assert_eq!(values(ours.clone()), values(reference.clone()));
            let probe = Tensor::<2>::random(ours.dims(), normal, &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (reference * probe).sum().backward();
            let (a, b) = (x.grad(&ga).expect("grad"), x.grad(&gb).expect("grad"));
            assert_eq!(values(a.clone()), values(b));
            // The crop's dropped pixels receive nothing.
            if dims == [3, 2, 10, 9] {
                let dropped = a.narrow(2, 8, 2).abs().sum().into_scalar::<f32>();
                assert_eq!(dropped, 0.0);
            }
            let plain = Tensor::<4>::random(dims, normal, &Device::flex());
            let ours = patch_rows_op(&plain, kernel[0], kernel[1]).expect("plain CPU tensors");
            let (reference, _) = patch_rows_by_reshape(plain, kernel[0], kernel[1]);
            assert_eq!(values(ours), values(reference));
        }
    }
}
