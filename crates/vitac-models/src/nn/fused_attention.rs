//! Scaled dot-product attention, `softmax(Q K^T / sqrt(d)) V`, as one
//! differentiable op on the CPU backend.
//!
//! Why: under autodiff the explicit path records two batched matmuls and a
//! softmax per attention, and their backward passes four more batched
//! matmuls. The divided space-time attention of TimeSformer and of
//! STR-CMFNet's blocks has hundreds of heads of a few tokens each (8 frames
//! of time attention per patch), and the backend runs a batched matmul as
//! one GEMM call per head, whose setup and packing outweigh products of
//! 8 x 24 x 8: batched GEMMs, these and the linear layers' (`nn::linear`),
//! were 40 % of a TimeSformer training step (README's performance section).
//! Here each head is one task: scores, softmax and the weighted values
//! forward; `dV = P^T dO`, `dS = P (dO V^T - rowsum(P dO V^T))`,
//! `dQ = dS K / sqrt(d)`, `dK = dS^T Q / sqrt(d)` backward, with the weights
//! `P` kept from the forward pass (what the explicit path keeps too). A head
//! of many keys runs these products as GEMM calls on its strided rows; a
//! head of a few keys as plain loops, where a GEMM call's setup would
//! outweigh the product. Heads run in parallel.
//!
//! Heads are read where they lie: the `[N, L, h, d]` projections split by
//! `swap_dims` are strided views, read row by row without a copy, and the
//! output and the gradients are written as `[N, L, h, d]` and returned as
//! their `[N, h, L, d]` views, so merging the heads back is a reshape, not a
//! copy.
//!
//! Without autodiff the same forward pass runs, keeping no weights; on other
//! backends and dtypes, the backend's attention or the explicit path.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use super::softmax::softmax;
use crate::cpu::{exp_nonpositive, record, span, Mat};

/// `softmax(Q K^T / sqrt(d)) V` per head: query `[N, h, Lq, d]`, key
/// `[N, h, Lk, d]`, value `[N, h, Lk, dv]` -> `[N, h, Lq, dv]`.
pub fn attention(query: Tensor<4>, key: Tensor<4>, value: Tensor<4>) -> Tensor<4> {
    attention_masked(query, key, value, None)
}

/// [`attention`] with `key_mask` `[N, Lk]` (1: a real key, 0: padding):
/// masked keys get a score of -1e9, as [`explicit`] gives them, so their
/// weight is exactly 0 in f32 and a query without one real key spreads
/// evenly instead of dividing 0 by 0.
pub fn attention_masked(
    query: Tensor<4>,
    key: Tensor<4>,
    value: Tensor<4>,
    key_mask: Option<Tensor<2>>,
) -> Tensor<4> {
    let tracked = query.is_require_grad() || key.is_require_grad() || value.is_require_grad();
    // The mask on the host, read only once a CPU path is taken.
    let host_mask = || {
        key_mask
            .clone()
            .map(|m| m.into_data().convert::<f32>().try_into_vec::<f32>())
            .transpose()
    };
    if [query.dtype(), key.dtype(), value.dtype()] == [DType::F32; 3] {
        if let (Ok(q), Ok(k), Ok(v)) = (
            query.clone().try_into_primitive::<Autodiff<Flex>>(),
            key.clone().try_into_primitive::<Autodiff<Flex>>(),
            value.clone().try_into_primitive::<Autodiff<Flex>>(),
        ) {
            if let Ok(mask) = host_mask() {
                return Tensor::from_primitive::<Autodiff<Flex>>(attention_tracked(q, k, v, mask));
            }
        } else if let (Ok(q), Ok(k), Ok(v)) = (
            query.clone().try_into_primitive::<Flex>(),
            key.clone().try_into_primitive::<Flex>(),
            value.clone().try_into_primitive::<Flex>(),
        ) {
            if let Ok(mask) = host_mask() {
                let (q, k, v) = (readable(&q), readable(&k), readable(&v));
                let x = Operands::of(&q, &k, &v, mask.as_deref());
                return Tensor::from_primitive::<Flex>(forward(x, false).0);
            }
        }
    }
    match key_mask {
        None if !tracked => burn::tensor::module::attention(
            // Scale 1 / sqrt(d), no mask: the same function.
            query,
            key,
            value,
            None,
            None,
            burn::tensor::ops::AttentionModuleOptions::default(),
        ),
        mask => explicit(query, key, value, mask),
    }
}

/// The explicit path: what the op computes, in Burn's recorded ops.
pub fn explicit(
    query: Tensor<4>,
    key: Tensor<4>,
    value: Tensor<4>,
    key_mask: Option<Tensor<2>>,
) -> Tensor<4> {
    let [n, _, _, d] = query.dims();
    let lk = key.dims()[2];
    let mut scores = query
        .matmul(key.swap_dims(2, 3))
        .div_scalar((d as f32).sqrt());
    if let Some(mask) = key_mask {
        scores = scores + mask.sub_scalar(1.0).mul_scalar(1e9).reshape([n, 1, 1, lk]);
    }
    softmax(scores, 3).matmul(value)
}

fn attention_tracked(
    q: FloatTensor<Autodiff<Flex>>,
    k: FloatTensor<Autodiff<Flex>>,
    v: FloatTensor<Autodiff<Flex>>,
    mask: Option<Vec<f32>>,
) -> FloatTensor<Autodiff<Flex>> {
    #[derive(Debug)]
    struct AttentionBackward;

    impl Backward<Flex, 3> for AttentionBackward {
        /// The query, key and value as read ([`readable`]) and the weights
        /// `[N h, Lq, Lk]`.
        type State = (FlexTensor, FlexTensor, FlexTensor, Vec<f32>);

        fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
            let [node_q, node_k, node_v] = ops.parents;
            let grad = readable(&grads.consume::<Flex>(&ops.node));
            let (q, k, v, weights) = ops.state;
            // Masked keys have weight 0, so the backward pass needs no mask.
            let x = Operands::of(&q, &k, &v, None);
            let [dq, dk, dv] = backward(x, &weights, Heads::of(&grad));
            for (node, values) in [(node_q, dq), (node_k, dk), (node_v, dv)] {
                if let Some(node) = node {
                    grads.register::<Flex>(node.id, values);
                }
            }
        }
    }

    let (qr, kr, vr) = (
        readable(q.primitive()),
        readable(k.primitive()),
        readable(v.primitive()),
    );
    let (out, weights) = forward(Operands::of(&qr, &kr, &vr, mask.as_deref()), true);
    let nodes = [q.node(), k.node(), v.node()];
    record(AttentionBackward, nodes, (qr, kr, vr, weights), out)
}

/// `x` itself where [`Heads`] reads it in place (non-negative strides, rows
/// of unit stride), else a dense copy.
fn readable(x: &FlexTensor) -> FlexTensor {
    if Heads::layout(x).is_some() {
        x.clone()
    } else {
        x.to_contiguous()
    }
}

/// A `[N, h, L, w]` f32 tensor read head by head in place: row `i` of head
/// `g = n h + j` starts at `start + n sn + j sh + i sl`, its `w` values
/// adjacent.
#[derive(Clone, Copy)]
struct Heads<'a> {
    data: &'a [f32],
    start: usize,
    /// `[sn, sh, sl]`.
    strides: [usize; 3],
    samples: usize,
    heads: usize,
    rows: usize,
    width: usize,
}

impl<'a> Heads<'a> {
    /// `(start, strides)` where the layout is readable in place.
    fn layout(x: &FlexTensor) -> Option<(usize, [usize; 3])> {
        let layout = x.layout();
        let (shape, strides) = (layout.shape(), layout.strides());
        if strides.len() != 4 || strides.iter().any(|&s| s < 0) {
            return None;
        }
        if strides[3] != 1 && shape[3] > 1 {
            return None;
        }
        let s = |i: usize| strides[i] as usize;
        Some((layout.start_offset(), [s(0), s(1), s(2)]))
    }

    /// `x` as read by [`readable`].
    fn of(x: &'a FlexTensor) -> Self {
        let (start, strides) = Self::layout(x).expect("a tensor made readable");
        let shape = x.layout().shape();
        Heads {
            data: x.storage::<f32>(),
            start,
            strides,
            samples: shape[0],
            heads: shape[1],
            rows: shape[2],
            width: shape[3],
        }
    }

    /// Head `g` as a `[L, w]` matrix.
    fn head(&self, g: usize) -> Mat<'a> {
        let (n, j) = (g / self.heads, g % self.heads);
        Mat::new(
            self.data,
            self.start + n * self.strides[0] + j * self.strides[1],
            [self.rows, self.width],
            [self.strides[2], 1],
        )
    }
}

/// The `[N, L, h, w]` values that parallel head tasks write, head `g`'s rows
/// by one task each, returned as the `[N, h, L, w]` tensor.
struct HeadsOut {
    values: Vec<f32>,
    /// `[N, L, h, w]`.
    dims: [usize; 4],
}

impl HeadsOut {
    fn zeros(groups: usize, heads: usize, rows: usize, width: usize) -> Self {
        let dims = [groups / heads.max(1), rows, heads, width];
        HeadsOut {
            values: vec![0.0; dims.iter().product()],
            dims,
        }
    }

    fn writer(&mut self) -> HeadsWriter<'_> {
        HeadsWriter {
            ptr: self.values.as_mut_ptr(),
            len: self.values.len(),
            dims: self.dims,
            buffer: std::marker::PhantomData,
        }
    }

    fn into_tensor(self) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(self.values, self.dims)).transpose(1, 2)
    }
}

/// Writes the rows of [`HeadsOut`] from parallel tasks (it borrows the
/// buffer mutably, so nothing else reads it meanwhile).
struct HeadsWriter<'a> {
    ptr: *mut f32,
    len: usize,
    dims: [usize; 4],
    buffer: std::marker::PhantomData<&'a mut [f32]>,
}

// SAFETY: a head's rows are handed out only by `head`, whose contract keeps
// two tasks off the same head.
unsafe impl Sync for HeadsWriter<'_> {}
unsafe impl Send for HeadsWriter<'_> {}

impl HeadsWriter<'_> {
    /// Head `g`'s `[L, w]` rows (row stride `h w`).
    ///
    /// # Safety
    /// No other task holds head `g` meanwhile.
    unsafe fn head(&self, g: usize) -> MatMut<'_> {
        let [_, rows, heads, width] = self.dims;
        let (n, j) = (g / heads, g % heads);
        let offset = (n * rows * heads + j) * width;
        let strides = [heads * width, 1];
        assert!(offset + span([rows, width], strides) <= self.len);
        MatMut {
            // SAFETY: in bounds (asserted above).
            ptr: unsafe { self.ptr.add(offset) },
            dims: [rows, width],
            rs: heads * width,
            values: std::marker::PhantomData,
        }
    }
}

/// A row-major f32 matrix to write: element `(r, c)` at `ptr + r rs + c`.
struct MatMut<'a> {
    ptr: *mut f32,
    dims: [usize; 2],
    rs: usize,
    values: std::marker::PhantomData<&'a mut [f32]>,
}

impl<'a> MatMut<'a> {
    fn dense(values: &'a mut [f32], dims: [usize; 2]) -> Self {
        assert!(dims[0] * dims[1] <= values.len());
        MatMut {
            ptr: values.as_mut_ptr(),
            dims,
            rs: dims[1],
            values: std::marker::PhantomData,
        }
    }

    fn row(&mut self, r: usize) -> &mut [f32] {
        assert!(r < self.dims[0]);
        // SAFETY: in bounds by construction; `&mut self` keeps it unique.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(r * self.rs), self.dims[1]) }
    }
}

/// `dst = scale a b` by one single-threaded GEMM call (heads are the tasks).
fn matmul(dst: &mut MatMut, a: Mat, b: Mat, scale: f32) {
    let [m, k] = a.dims;
    let n = b.dims[1];
    assert!(
        b.dims[0] == k && dst.dims == [m, n],
        "matmul of mismatched shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: every element of a, b (checked by `Mat`'s constructors) and dst (by its
    // constructors) lies in its buffer; dst is not aliased by a or b (a
    // `MatMut` is made from a mutable borrow or from a head no one reads).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.ptr,
            1,
            dst.rs as isize,
            false,
            a.data.as_ptr().add(a.offset),
            a.strides[1] as isize,
            a.strides[0] as isize,
            b.data.as_ptr().add(b.offset),
            b.strides[1] as isize,
            b.strides[0] as isize,
            0.0,
            scale,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Sizes of one attention: `groups` = N h heads.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    /// `N h`.
    groups: usize,
    heads: usize,
    lq: usize,
    lk: usize,
    d: usize,
    dv: usize,
}

impl Sizes {
    fn scale(&self) -> f32 {
        1.0 / (self.d as f32).sqrt()
    }

    /// Whether a head's products run as GEMM calls: where a row of scores
    /// fills several vectors (measured: ViViT's 100-token frames gain,
    /// TimeSformer's 8-frame time attention loses).
    fn by_gemm(&self) -> bool {
        self.lk >= 32
    }
}

/// Query, key and value read in place ([`readable`] tensors) and the key
/// mask `[N, Lk]`.
#[derive(Clone, Copy)]
struct Operands<'a> {
    q: Heads<'a>,
    k: Heads<'a>,
    v: Heads<'a>,
    mask: Option<&'a [f32]>,
}

impl<'a> Operands<'a> {
    fn of(
        q: &'a FlexTensor,
        k: &'a FlexTensor,
        v: &'a FlexTensor,
        mask: Option<&'a [f32]>,
    ) -> Self {
        Operands {
            q: Heads::of(q),
            k: Heads::of(k),
            v: Heads::of(v),
            mask,
        }
    }

    fn sizes(&self) -> Sizes {
        Sizes {
            groups: self.q.samples * self.q.heads,
            heads: self.q.heads,
            lq: self.q.rows,
            lk: self.k.rows,
            d: self.q.width,
            dv: self.v.width,
        }
    }
}

/// The output `[N, h, Lq, dv]` (laid out `[N, Lq, h, dv]`) and, with
/// `keep`, the weights `[N h, Lq, Lk]`; one head a task.
fn forward(x: Operands, keep: bool) -> (FlexTensor, Vec<f32>) {
    let s = x.sizes();
    let mut out = HeadsOut::zeros(s.groups, s.heads, s.lq, s.dv);
    let mut weights = Vec::new();
    if s.lq * s.lk > 0 {
        let rows = out.writer();
        let head = |g: usize, p: &mut [f32], packs: &mut Packs| {
            // SAFETY: head g is this task's alone.
            let mut o = unsafe { rows.head(g) };
            forward_head(x, s, g, (p, packs), &mut o)
        };
        if keep {
            weights = vec![0.0f32; s.groups * s.lq * s.lk];
            weights
                .par_chunks_mut(s.lq * s.lk)
                .enumerate()
                .for_each_init(Packs::default, |packs, (g, p)| head(g, p, packs));
        } else {
            (0..s.groups).into_par_iter().for_each_init(
                || (vec![0.0f32; s.lq * s.lk], Packs::default()),
                |(p, packs), g| head(g, p, packs),
            );
        }
    }
    (out.into_tensor(), weights)
}

/// Head `g` forward: its weights into `p` `[Lq, Lk]`, its output into `o`
/// (`gathered`: scratch for a small head's keys), compiled for AVX2 and FMA
/// where the CPU has them.
fn forward_head(x: Operands, s: Sizes, g: usize, scratch: Scratch, o: &mut MatMut) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2_fma() {
        // SAFETY: the CPU runs AVX2 and FMA (just checked).
        return unsafe { forward_head_avx2(x, s, g, scratch, o) };
    }
    forward_head_with::<false>(x, s, g, scratch, o)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn forward_head_avx2(x: Operands, s: Sizes, g: usize, scratch: Scratch, o: &mut MatMut) {
    forward_head_with::<true>(x, s, g, scratch, o)
}

/// A head's `[Lq, Lk]` weights (or their gradients) and buffers to pack a
/// small head's operands into.
type Scratch<'a> = (&'a mut [f32], &'a mut Packs);

/// Two operands of a small head's product, packed ([`pack`]).
#[derive(Default)]
struct Packs {
    a: Vec<f32>,
    b: Vec<f32>,
}

#[inline(always)]
fn forward_head_with<const FMA: bool>(
    x: Operands,
    s: Sizes,
    g: usize,
    (p, packs): Scratch,
    o: &mut MatMut,
) {
    let (q, k, v) = (x.q.head(g), x.k.head(g), x.v.head(g));
    let scale = s.scale();
    let mut scores = MatMut::dense(p, [s.lq, s.lk]);
    if s.by_gemm() {
        matmul(&mut scores, q, k.t(), scale);
    } else {
        let kt = pack(k.t(), &mut packs.b);
        small_matmul::<FMA>(&mut scores, q, kt, scale);
    }
    if let Some(mask) = x.mask.map(|m| &m[(g / s.heads) * s.lk..][..s.lk]) {
        for pi in p.chunks_exact_mut(s.lk) {
            for (p, m) in pi.iter_mut().zip(mask) {
                *p += (m - 1.0) * 1e9;
            }
        }
    }
    softmax_rows(p, s.lk);
    let weights = Mat::dense(p, [s.lq, s.lk]);
    if s.by_gemm() {
        matmul(o, weights, v, 1.0);
    } else {
        small_matmul::<FMA>(o, weights, pack(v, &mut packs.b), 1.0);
    }
}

/// `[dQ, dK, dV]` (each laid out `[N, L, h, w]`) from the output gradient
/// `grad` and the forward pass's weights, one head a task.
fn backward(x: Operands, weights: &[f32], grad: Heads) -> [FlexTensor; 3] {
    let s = x.sizes();
    let mut dq = HeadsOut::zeros(s.groups, s.heads, s.lq, s.d);
    let mut dk = HeadsOut::zeros(s.groups, s.heads, s.lk, s.d);
    let mut dv = HeadsOut::zeros(s.groups, s.heads, s.lk, s.dv);
    if s.lq * s.lk > 0 {
        let (wq, wk, wv) = (dq.writer(), dk.writer(), dv.writer());
        (0..s.groups).into_par_iter().for_each_init(
            || (vec![0.0f32; s.lq * s.lk], Packs::default()),
            |(ds, packs), g| {
                let p = &weights[g * s.lq * s.lk..][..s.lq * s.lk];
                // SAFETY: head g is this task's alone.
                let mut out = unsafe { [wq.head(g), wk.head(g), wv.head(g)] };
                let from = (p, grad.head(g));
                backward_head(x, s, g, from, (ds, packs), &mut out);
            },
        );
    }
    [dq.into_tensor(), dk.into_tensor(), dv.into_tensor()]
}

/// Head `g` backward from its weights `p` and output gradient `dout`, the
/// score gradients in the scratch: `[dQ, dK, dV]` into `out`; compiled for
/// AVX2 and FMA where the CPU has them.
fn backward_head(
    x: Operands,
    s: Sizes,
    g: usize,
    from: (&[f32], Mat),
    scratch: Scratch,
    out: &mut [MatMut; 3],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2_fma() {
        // SAFETY: the CPU runs AVX2 and FMA (just checked).
        return unsafe { backward_head_avx2(x, s, g, from, scratch, out) };
    }
    backward_head_with::<false>(x, s, g, from, scratch, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn backward_head_avx2(
    x: Operands,
    s: Sizes,
    g: usize,
    from: (&[f32], Mat),
    scratch: Scratch,
    out: &mut [MatMut; 3],
) {
    backward_head_with::<true>(x, s, g, from, scratch, out)
}

#[inline(always)]
fn backward_head_with<const FMA: bool>(
    x: Operands,
    s: Sizes,
    g: usize,
    (p, dout): (&[f32], Mat),
    (ds, packs): Scratch,
    [dq, dk, dv]: &mut [MatMut; 3],
) {
    let (q, k, v) = (x.q.head(g), x.k.head(g), x.v.head(g));
    let weights = Mat::dense(p, [s.lq, s.lk]);
    // dV = P^T dO; dP = dO V^T (into ds).
    if s.by_gemm() {
        matmul(dv, weights.t(), dout, 1.0);
        matmul(&mut MatMut::dense(ds, [s.lq, s.lk]), dout, v.t(), 1.0);
    } else {
        let pt = pack(weights.t(), &mut packs.a);
        small_matmul::<FMA>(dv, pt, pack(dout, &mut packs.b), 1.0);
        let vt = pack(v.t(), &mut packs.b);
        small_matmul::<FMA>(&mut MatMut::dense(ds, [s.lq, s.lk]), dout, vt, 1.0);
    }
    // Softmax's backward, with the scale: dS_ij = P_ij (dP_ij - sum_j P_ij dP_ij) / sqrt(d).
    let scale = s.scale();
    for (dsi, pi) in ds.chunks_exact_mut(s.lk).zip(p.chunks_exact(s.lk)) {
        let row = dot::<FMA>(pi, dsi);
        for (d, &pij) in dsi.iter_mut().zip(pi) {
            *d = pij * (*d - row) * scale;
        }
    }
    let scores = Mat::dense(ds, [s.lq, s.lk]);
    // dQ = dS K; dK = dS^T Q.
    if s.by_gemm() {
        matmul(dq, scores, k, 1.0);
        matmul(dk, scores.t(), q, 1.0);
    } else {
        small_matmul::<FMA>(dq, scores, pack(k, &mut packs.b), 1.0);
        let st = pack(scores.t(), &mut packs.a);
        small_matmul::<FMA>(dk, st, pack(q, &mut packs.b), 1.0);
    }
}

/// `src` copied into `buffer` as a dense row-major matrix whose rows are
/// padded with zeros to a multiple of 8 values: [`small_matmul`]'s right
/// operand (and, transposed, a left one).
fn pack<'b>(src: Mat, buffer: &'b mut Vec<f32>) -> Mat<'b> {
    let [rows, cols] = src.dims;
    let width = cols.next_multiple_of(8);
    buffer.clear();
    buffer.resize(rows * width, 0.0);
    if src.strides[1] == 1 {
        for (r, row) in buffer.chunks_exact_mut(width.max(1)).enumerate().take(rows) {
            row[..cols].copy_from_slice(src.row(r));
        }
    } else if src.strides[0] == 1 {
        // A transposed view: its columns are adjacent.
        for c in 0..cols {
            let column = &src.data[src.offset + c * src.strides[1]..][..rows];
            for (r, &v) in column.iter().enumerate() {
                buffer[r * width + c] = v;
            }
        }
    } else {
        for r in 0..rows {
            for c in 0..cols {
                let at = src.offset + r * src.strides[0] + c * src.strides[1];
                buffer[r * width + c] = src.data[at];
            }
        }
    }
    Mat::new(buffer, 0, [rows, cols], [width, 1])
}

/// `c = scale a b` for a small head's product, in register tiles of 4 rows
/// by 8 or 16 columns (where a GEMM call's setup would outweigh it): `a`
/// with rows of unit stride, `b` [`pack`]ed.
#[inline(always)]
fn small_matmul<const FMA: bool>(c: &mut MatMut, a: Mat, b: Mat, scale: f32) {
    let ([m, k], n) = (a.dims, b.dims[1]);
    assert!(b.dims[0] == k && c.dims == [m, n] && b.strides == [n.next_multiple_of(8), 1]);
    let mut i = 0;
    while i + 4 <= m {
        row_tiles::<FMA, 4>(c, a, b, scale, i);
        i += 4;
    }
    while i < m {
        row_tiles::<FMA, 1>(c, a, b, scale, i);
        i += 1;
    }
}

/// Rows `i0..i0 + R` of [`small_matmul`].
#[inline(always)]
fn row_tiles<const FMA: bool, const R: usize>(
    c: &mut MatMut,
    a: Mat,
    b: Mat,
    scale: f32,
    i0: usize,
) {
    let ([_, k], n) = (a.dims, b.dims[1]);
    let rows: [&[f32]; R] = std::array::from_fn(|r| &a.row(i0 + r)[..k]);
    let packed = &b.data[..k * b.strides[0]];
    let mut j = 0;
    while j < n {
        if n - j > 8 {
            let tile = tile::<FMA, R, 16>(rows, packed, b.strides[0], j);
            store(c, i0, j, &tile, scale);
            j += 16;
        } else {
            let tile = tile::<FMA, R, 8>(rows, packed, b.strides[0], j);
            store(c, i0, j, &tile, scale);
            j += 8;
        }
    }
}

/// `sum_p a_r[p] b[p, j..j + W]` for the R rows `a_r`, in registers.
#[inline(always)]
fn tile<const FMA: bool, const R: usize, const W: usize>(
    rows: [&[f32]; R],
    packed: &[f32],
    width: usize,
    j: usize,
) -> [[f32; W]; R] {
    let mut acc = [[0.0f32; W]; R];
    for (p, bp) in packed.chunks_exact(width).enumerate() {
        let Some(bp) = bp[j..].first_chunk::<W>() else {
            // A 16-wide tile only runs where 16 columns are packed.
            unreachable!("a tile past the packed columns")
        };
        for r in 0..R {
            let ar = rows[r][p];
            for l in 0..W {
                acc[r][l] = madd::<FMA>(ar, bp[l], acc[r][l]);
            }
        }
    }
    acc
}

/// A tile into rows `i0..` and columns `j..` of `c`, scaled, as many of
/// its columns as `c` has.
#[inline(always)]
fn store<const R: usize, const W: usize>(
    c: &mut MatMut,
    i0: usize,
    j: usize,
    tile: &[[f32; W]; R],
    scale: f32,
) {
    for (r, values) in tile.iter().enumerate() {
        let row = c.row(i0 + r);
        let end = (j + W).min(row.len());
        for (o, &v) in row[j..end].iter_mut().zip(values) {
            *o = v * scale;
        }
    }
}

/// `a b + c`, as one fused instruction where `FMA` (in code compiled for it).
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `sum a b` in eight independent lanes, so it vectorises.
#[inline(always)]
fn dot<const FMA: bool>(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (a8, a_rest) = a.as_chunks::<8>();
    let (b8, b_rest) = b.as_chunks::<8>();
    for (x, y) in a8.iter().zip(b8) {
        for l in 0..8 {
            lanes[l] = madd::<FMA>(x[l], y[l], lanes[l]);
        }
    }
    let tail: f32 = a_rest.iter().zip(b_rest).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + tail
}

/// `sum x` in eight independent lanes, so it vectorises.
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (x8, rest) = x.as_chunks::<8>();
    for v in x8 {
        for l in 0..8 {
            lanes[l] += v[l];
        }
    }
    lanes.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

/// Softmax of each `lk` row of a head's scores, in place. The exp runs
/// over the whole block, so it vectorises however short the rows; a masked
/// key's score (-1e9 below the row's maximum) gives exactly 0, as f32's exp
/// does.
#[inline(always)]
fn softmax_rows(scores: &mut [f32], lk: usize) {
    for row in scores.chunks_exact_mut(lk) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for s in row.iter_mut() {
            *s -= max;
        }
    }
    for s in scores.iter_mut() {
        *s = if *s < -87.0 { 0.0 } else { exp_nonpositive(*s) };
    }
    for row in scores.chunks_exact_mut(lk) {
        let inv = 1.0 / sum(row);
        for s in row.iter_mut() {
            *s *= inv;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::tensor::{Device, Distribution};

    /// Under autodiff the op gives the explicit path's output and its
    /// gradients of the query, key and value: self-attention of a few
    /// tokens (time attention), cross-attention with more keys than queries
    /// and a value width other than the key's, head sizes that are not a
    /// multiple of the dot product's 8 lanes, inputs that are strided views
    /// (heads split by `swap_dims`), a key that needs no gradient, and key
    /// masks (padding at the end; one sample without a real key), heads of
    /// many keys (their GEMM calls) with and without a mask, and dense
    /// inputs. Without autodiff, the forward pass is the explicit path's as
    /// well.
    #[test]
    fn equals_the_explicit_path_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(11);
        /// `real`: real keys per sample (empty: no mask).
        struct Case {
            n: usize,
            heads: usize,
            lq: usize,
            lk: usize,
            d: usize,
            dv: usize,
            key_grad: bool,
            real: &'static [usize],
            /// Inputs made `[N, L, h, d]` and split by `swap_dims` (else dense `[N, h, L, d]`).
            split: bool,
        }
        let case = |n, heads, lq, lk, d, dv| Case {
            n,
            heads,
            lq,
            lk,
            d,
            dv,
            key_grad: true,
            real: &[],
            split: true,
        };
        let cases = [
            case(3, 4, 8, 8, 24, 24),
            case(2, 2, 5, 13, 16, 7),
            Case {
                key_grad: false,
                ..case(1, 3, 21, 21, 11, 11)
            },
            Case {
                real: &[6, 4, 1],
                ..case(3, 2, 6, 6, 8, 8)
            },
            Case {
                real: &[3, 0],
                ..case(2, 2, 4, 5, 9, 9)
            },
            // Enough keys for GEMM calls.
            Case {
                real: &[40, 33],
                ..case(2, 2, 7, 40, 16, 12)
            },
            case(2, 3, 45, 50, 16, 12),
            Case {
                split: false,
                ..case(2, 2, 33, 33, 8, 8)
            },
            Case {
                split: false,
                ..case(3, 2, 6, 5, 8, 4)
            },
        ];
        for c in cases {
            let Case {
                n,
                heads: h,
                lq,
                lk,
                d,
                dv,
                key_grad,
                real,
                split,
            } = c;
            // Made as [N, L, h, d] and split as the model splits heads, or dense.
            let make = |l: usize, width: usize, grad: bool| {
                let dims = if split {
                    [n, l, h, width]
                } else {
                    [n, h, l, width]
                };
                let x = Tensor::<4>::random(dims, Distribution::Normal(0.0, 1.5), &device);
                if grad {
                    x.require_grad()
                } else {
                    x
                }
            };
            let mask = (!real.is_empty()).then(|| {
                let m: Vec<f32> = real
                    .iter()
                    .flat_map(|&r| (0..lk).map(move |j| (j < r) as u8 as f32))
                    .collect();
                Tensor::<2>::from_data(TensorData::new(m, [n, lk]), &device)
            });
            let (q, k, v) = (make(lq, d, true), make(lk, d, key_grad), make(lk, dv, true));
            let heads = |x: &Tensor<4>| {
                if split {
                    x.clone().swap_dims(1, 2)
                } else {
                    x.clone()
                }
            };
            let ours = attention_masked(heads(&q), heads(&k), heads(&v), mask.clone());
            let reference = explicit(heads(&q), heads(&k), heads(&v), mask.clone());
            assert_eq!(ours.dims(), [n, h, lq, dv]);
            let close = |a: Vec<f32>, b: Vec<f32>| {
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-5, "value {x} vs {y}");
                }
            };
            close(values(ours.clone()), values(reference.clone()));
            let inner = |x: &Tensor<4>| heads(x).inner();
            let plain = attention_masked(
                inner(&q),
                inner(&k),
                inner(&v),
                mask.clone().map(|m| m.inner()),
            );
            close(values(plain), values(reference.clone().inner()));
            let probe = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (reference * probe).sum().backward();
            for (name, x, wanted) in [
                ("query", &q, true),
                ("key", &k, key_grad),
                ("value", &v, true),
            ] {
                match (x.grad(&ga), x.grad(&gb)) {
                    (Some(p), Some(r)) => {
                        let scale = r.clone().abs().max().into_scalar::<f32>();
                        let diff = (p - r).abs().max().into_scalar::<f32>();
                        assert!(
                            scale > 1e-3 && diff < 1e-5 * scale.max(1.0),
                            "{name}: {diff} of {scale}"
                        );
                    }
                    (None, None) => assert!(!wanted, "{name}: no gradient"),
                    _ => panic!("{name}: a gradient on one path only"),
                }
            }
        }
    }

    /// The weights the backward pass reads are each row's softmax: a row of
    /// equal scores (identical keys) spreads evenly, so the output is the
    /// values' mean, computed here by hand.
    #[test]
    fn identical_keys_give_the_mean_of_the_values() {
        let device = Device::flex().autodiff();
        let q = Tensor::<4>::random([1, 1, 2, 4], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let k = Tensor::<4>::ones([1, 1, 3, 4], &device);
        let v = Tensor::<4>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], [1, 1, 3, 2]),
            &device,
        );
        // Scores q . 1 are equal along each row whatever q is.
        let out = values(attention(q, k, v));
        for (got, want) in out.iter().zip([3.0f32, 4.0, 3.0, 4.0]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
    }
}
