//! Direct convolution of strided kernels at inference, without im2col.
//!
//! Why: a stride-2 layer's im2col gathers every other input value into
//! 2.25 times the input's size (3x3 kernels), which the matmul then packs
//! again; on CNN+LSTM's frame CNNs at batch 1 the gather alone was a fifth
//! of the profile (README's performance section). Here each channel of an
//! image is split once into its `sh x sw` stride phases, zero padding
//! included: phase `(ry, rx)` holds the padded input's values at rows
//! `sh i + ry` and columns `sw j + rx`, as a `[Hh, Wh]` plane. Kernel tap
//! `(ky, kx)` of output `(y, x)` then reads phase `(ky mod sh, kx mod sw)` at
//! `(y + ky / sh, x + kx / sw)`, so over the flat index `q = y Wh + x` of
//! a virtual `[Ho, Wh]` output (`Wh` is `Wo` or a column more) every tap
//! is one contiguous run. A block of outputs is a register tile of `OT`
//! output channels by `NV` vectors of positions, accumulated over all
//! `C kh kw` taps with one load a vector and one broadcast weight a
//! channel; the epilogue (bias, GELU) runs on the virtual outputs in
//! cache, and their columns past `Wo` are dropped when the rows are copied
//! out. [`chain`] takes an image through several such layers on one
//! thread, each layer's virtual outputs the next one's input.
//!
//! The tile is 8 channels by 2 vectors of 16 where the CPU has AVX-512 (16
//! accumulators of its 32 registers; 8 by 3 and 16 by 1 were no faster),
//! 4 channels by 3 vectors of 8 with AVX2 (12 of 16); without either the
//! im2col path runs instead ([`applies`]).

use std::cell::RefCell;

use rayon::prelude::*;

use super::{Epilogue, Geometry};

/// Whether the direct path is the faster one for `geo` on this CPU: both
/// strides 2 or more (where im2col gathers), no dilation, and kernels of
/// at most 1024 taps a channel group (a block's runs stay in L1/L2); and
/// something to compute (an image larger than the kernel's reach).
pub(super) fn applies(geo: &Geometry) -> bool {
    geo.positions() * geo.out_channels * geo.patch_len() > 0
        && geo.dilation == [1, 1]
        && geo.stride.iter().all(|&s| s >= 2)
        && geo.patch_len() <= 1024
        && Isa::detect().is_some()
}

/// Output channels of a register tile with AVX-512 and with AVX2 (the
/// weight is packed in tiles of as many).
const AVX512_TILE_CHANNELS: usize = 8;
const AVX2_TILE_CHANNELS: usize = 4;

/// The instruction set the kernels are compiled for.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Isa {
    Avx512,
    Avx2,
}

impl Isa {
    fn detect() -> Option<Isa> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Some(Isa::Avx512);
            }
            if crate::cpu::avx2_fma() {
                return Some(Isa::Avx2);
            }
        }
        None
    }

    /// Output channels of a register tile.
    fn channels(self) -> usize {
        match self {
            Isa::Avx512 => AVX512_TILE_CHANNELS,
            Isa::Avx2 => AVX2_TILE_CHANNELS,
        }
    }

    /// Lanes of a vector: a channel's virtual outputs are whole vectors.
    fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
        }
    }
}

/// How one image's phase planes and virtual output are laid out.
#[derive(Clone, Copy, Debug)]
struct Layout {
    /// Rows and columns of a phase plane, `ceil((H + 2 ph) / sh)` and
    /// `ceil((W + 2 pw) / sw)`.
    hh: usize,
    wh: usize,
    /// Virtual outputs of a channel, `Ho Wh` rounded up to whole vectors.
    padded_len: usize,
    /// Values of the phase buffer, with room for the last block's reads.
    phases_len: usize,
}

impl Layout {
    fn new(geo: &Geometry, lanes: usize) -> Self {
        let [sh, sw] = geo.stride;
        let hh = (geo.height + 2 * geo.padding[0]).div_ceil(sh);
        let wh = (geo.width + 2 * geo.padding[1]).div_ceil(sw);
        let padded_len = (geo.out_hw[0] * wh).next_multiple_of(lanes);
        let reach = (geo.kernel[0] - 1) / sh * wh + (geo.kernel[1] - 1) / sw;
        Layout {
            hh,
            wh,
            padded_len,
            phases_len: geo.channels * sh * sw * hh * wh + reach + padded_len,
        }
    }

    /// Offset in the phase buffer of tap `k` (`c kh kw + ky kw + kx`, the
    /// weight's order) at virtual output 0.
    fn taps(&self, geo: &Geometry) -> Vec<usize> {
        let ([kh, kw], [sh, sw]) = (geo.kernel, geo.stride);
        let plane = self.hh * self.wh;
        (0..geo.patch_len())
            .map(|k| {
                let (c, ky, kx) = (k / (kh * kw), (k / kw) % kh, k % kw);
                let phase = (c * sh + ky % sh) * sw + kx % sw;
                phase * plane + ky / sh * self.wh + kx / sw
            })
            .collect()
    }

    /// Writes `image` into `phases`, zeroed, as its stride phases
    /// (compiled for `isa`, whose wider permutes deinterleave).
    fn split(&self, isa: Isa, geo: &Geometry, image: Planes, phases: &mut [f32]) {
        match isa {
            // SAFETY: `Isa::detect` found the instruction set on this CPU.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.split_avx512(geo, image, phases) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.split_avx2(geo, image, phases) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => self.split_any(geo, image, phases),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn split_avx512(&self, geo: &Geometry, image: Planes, phases: &mut [f32]) {
        self.split_any(geo, image, phases)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn split_avx2(&self, geo: &Geometry, image: Planes, phases: &mut [f32]) {
        self.split_any(geo, image, phases)
    }

    #[inline(always)]
    fn split_any(&self, geo: &Geometry, image: Planes, phases: &mut [f32]) {
        match geo.stride[1] {
            2 => self.split_by::<2>(geo, image, phases),
            3 => self.split_by::<3>(geo, image, phases),
            4 => self.split_by::<4>(geo, image, phases),
            _ => self.split_by::<0>(geo, image, phases),
        }
    }

    /// [`split`](Self::split) with column stride `SW` (0: `geo`'s, at run time).
    #[inline(always)]
    fn split_by<const SW: usize>(&self, geo: &Geometry, image: Planes, phases: &mut [f32]) {
        let sh = geo.stride[0];
        let sw = if SW == 0 { geo.stride[1] } else { SW };
        let [ph, pw] = geo.padding;
        let (h, w) = (geo.height, geo.width);
        let plane = self.hh * self.wh;
        // Of each column phase `rx`, the padded columns `sw j + rx` that
        // hold input: from `first_j`, input column `first_col`, `count` of them.
        let runs: Vec<(usize, usize, usize)> = (0..sw)
            .map(|rx| {
                let first_j = pw.saturating_sub(rx).div_ceil(sw);
                let first_col = first_j * sw + rx - pw;
                (first_j, first_col, w.saturating_sub(first_col).div_ceil(sw))
            })
            .collect();
        for c in 0..geo.channels {
            let channel = &image.values[c * image.channel_step..];
            // Padded row `r + ph` is row `i` of row phase `ry`.
            let (mut ry, mut i) = (ph % sh, ph / sh);
            for r in 0..h {
                let row = &channel[r * image.row_step..][..w];
                let row_at = (c * sh + ry) * sw * plane + i * self.wh;
                for (rx, &(first_j, first_col, count)) in runs.iter().enumerate() {
                    if count == 0 {
                        continue;
                    }
                    let dst = &mut phases[row_at + rx * plane + first_j..][..count];
                    let values = &row[first_col..];
                    if SW == 0 {
                        for (d, &v) in dst.iter_mut().zip(values.iter().step_by(sw)) {
                            *d = v;
                        }
                        continue;
                    }
                    every_nth::<SW>(values, dst);
                }
                ry += 1;
                if ry == sh {
                    (ry, i) = (0, i + 1);
                }
            }
        }
    }
}

/// Values a block of [`every_nth`].
const NTH_BLOCK: usize = 8;

/// `dst[j] = values[S j]` for the `ceil(len / S)` values of `dst`: in
/// blocks of 8, the last one ending at `dst`'s end and overlapping the one
/// before, so that a row of 10-50 values has no scalar remainder (that
/// remainder was most of a compiled loop's time here).
#[inline(always)]
fn every_nth<const S: usize>(values: &[f32], dst: &mut [f32]) {
    let n = dst.len();
    debug_assert_eq!(n, values.len().div_ceil(S));
    let block = |dst: &mut [f32], at: usize| {
        let out = &mut dst[at..].as_chunks_mut::<NTH_BLOCK>().0[0];
        let src = &values[at * S..][..(NTH_BLOCK - 1) * S + 1];
        for (l, o) in out.iter_mut().enumerate() {
            *o = src[l * S];
        }
    };
    if n < NTH_BLOCK {
        for (j, d) in dst.iter_mut().enumerate() {
            *d = values[j * S];
        }
        return;
    }
    for at in (0..n - NTH_BLOCK).step_by(NTH_BLOCK) {
        block(dst, at);
    }
    block(dst, n - NTH_BLOCK);
}

/// The weight `[O, K]` as tiles of `ot` channels, each `[K, ot]` (a tap's
/// weights of the tile side by side, read in order by the kernel); the
/// channels past the last whole tile one by one, each `[K]`.
fn pack_weight(w: &[f32], out_ch: usize, taps: usize, ot: usize) -> Vec<f32> {
    let whole = out_ch / ot * ot;
    let mut packed = Vec::with_capacity(out_ch * taps);
    for tile in (0..whole).step_by(ot) {
        for k in 0..taps {
            packed.extend((tile..tile + ot).map(|o| w[o * taps + k]));
        }
    }
    packed.extend_from_slice(&w[whole * taps..]);
    packed
}

/// One image's input to a layer: channel `c`'s row `r` starts at
/// `values[c channel_step + r row_step]`.
#[derive(Clone, Copy)]
struct Planes<'a> {
    values: &'a [f32],
    channel_step: usize,
    row_step: usize,
}

/// One convolution of a chain, its weight `[O, C kh kw]` and epilogue.
pub(super) struct Layer<'a> {
    pub geo: Geometry,
    pub weight: &'a [f32],
    pub epilogue: Epilogue<'a>,
}

/// A layer prepared for the kernels: its layouts, taps and packed weight.
struct Plan<'a> {
    geo: Geometry,
    layout: Layout,
    taps: Vec<usize>,
    packed: Vec<f32>,
    epilogue: Epilogue<'a>,
}

impl<'a> Plan<'a> {
    fn new(isa: Isa, layer: &Layer<'a>) -> Self {
        let layout = Layout::new(&layer.geo, isa.lanes());
        let taps = layout.taps(&layer.geo);
        let packed = pack_weight(
            layer.weight,
            layer.geo.out_channels,
            taps.len(),
            isa.channels(),
        );
        Plan {
            geo: layer.geo,
            layout,
            taps,
            packed,
            epilogue: layer.epilogue,
        }
    }

    /// This layer on one image: `input` into `phases`, the kernel's
    /// virtual outputs `[O, padded_len]` into `virt`, the epilogue on them.
    fn run(&self, isa: Isa, input: Planes, phases: &mut Vec<f32>, virt: &mut Vec<f32>) {
        phases.clear();
        phases.resize(self.layout.phases_len, 0.0);
        self.layout.split(isa, &self.geo, input, phases);
        // Every value is written by the kernel: no zeroing.
        let virt_len = self.geo.out_channels * self.layout.padded_len;
        if virt.len() < virt_len {
            virt.resize(virt_len, 0.0);
        }
        let virt = &mut virt[..virt_len];
        let image = Image {
            phases,
            taps: &self.taps,
            packed: &self.packed,
            padded_len: self.layout.padded_len,
        };
        image.run(isa, virt);
        // On whole channels (vectorised), the dropped columns too, rather
        // than on rows of 10-50 outputs.
        self.epilogue.apply(virt, self.layout.padded_len);
    }

    /// The layer's virtual outputs `virt` as the next layer's input.
    fn as_input<'v>(&self, virt: &'v [f32]) -> Planes<'v> {
        Planes {
            values: virt,
            channel_step: self.layout.padded_len,
            row_step: self.layout.wh,
        }
    }

    /// The valid columns of `virt` into `y` `[O, Ho, Wo]`.
    fn copy_out(&self, virt: &[f32], y: &mut [f32]) {
        let [ho, wo] = self.geo.out_hw;
        let (padded_len, wh) = (self.layout.padded_len, self.layout.wh);
        for (dst, src) in y
            .chunks_exact_mut(ho * wo)
            .zip(virt.chunks_exact(padded_len))
        {
            for (row, src) in dst.chunks_exact_mut(wo).zip(src.chunks(wh)) {
                row.copy_from_slice(&src[..wo]);
            }
        }
    }
}

thread_local! {
    /// A thread's phase planes and two virtual outputs (a layer's input
    /// and output) of one image.
    static SCRATCH: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// `Y [B, O, Ho, Wo]` of images `xs` `[B, C, H, W]` and weight `w`
/// `[O, C kh kw]`, then `epilogue`; one image a task. The caller checks
/// [`applies`].
pub(super) fn forward(geo: &Geometry, xs: &[f32], w: &[f32], out: &mut [f32], epilogue: Epilogue) {
    let layer = Layer {
        geo: *geo,
        weight: w,
        epilogue,
    };
    chain(std::slice::from_ref(&layer), xs, out)
}

/// `layers` one after the other on images `xs` `[B, C, H, W]` into `out`
/// (the last layer's `[B, O, Ho, Wo]`): one image a task through every
/// layer, so that its maps stay in one core's cache from layer to layer
/// (a frame CNN layer's maps of 8 frames are more than a core's L2). The
/// caller checks [`applies`] for each layer, and that each layer's input
/// is the previous one's output.
pub(super) fn chain(layers: &[Layer], xs: &[f32], out: &mut [f32]) {
    let Some(isa) = Isa::detect() else {
        unreachable!("the direct convolution needs AVX2 or AVX-512 (checked by `applies`)");
    };
    chain_on(isa, layers, xs, out)
}

fn chain_on(isa: Isa, layers: &[Layer], xs: &[f32], out: &mut [f32]) {
    let (Some(first), Some(last)) = (layers.first().map(|l| l.geo), layers.last().map(|l| l.geo))
    else {
        return;
    };
    let plans: Vec<Plan> = layers.iter().map(|l| Plan::new(isa, l)).collect();
    let (h, w) = (first.height, first.width);
    let image_len = first.channels * h * w;
    out.par_chunks_mut(last.out_channels * last.positions())
        .enumerate()
        .for_each(|(b, y)| {
            SCRATCH.with_borrow_mut(|[phases, here, next]| {
                let image = Planes {
                    values: &xs[b * image_len..][..image_len],
                    channel_step: h * w,
                    row_step: w,
                };
                plans[0].run(isa, image, phases, here);
                for pair in plans.windows(2) {
                    pair[1].run(isa, pair[0].as_input(here), phases, next);
                    std::mem::swap(here, next);
                }
                if let Some(plan) = plans.last() {
                    plan.copy_out(here, y);
                }
            });
        });
}

/// One image's operands for the kernel.
struct Image<'a> {
    phases: &'a [f32],
    /// `[K]` offsets of the taps in `phases`.
    taps: &'a [usize],
    packed: &'a [f32],
    padded_len: usize,
}

impl Image<'_> {
    /// Every output channel's virtual outputs into `virt` (`[O, padded_len]`).
    fn run(&self, isa: Isa, virt: &mut [f32]) {
        // Every block's reads lie inside `phases` (what the kernels' raw
        // loads rely on), and every channel's outputs inside `virt`.
        let reach = self.taps.iter().max().map_or(0, |&t| t + self.padded_len);
        assert!(reach <= self.phases.len() && virt.len().is_multiple_of(self.padded_len));
        match isa {
            // SAFETY: `Isa::detect` found the instruction set on this CPU;
            // the reads were bounded above.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.run_avx512(virt) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.run_avx2(virt) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("no direct kernels for this architecture"),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, virt: &mut [f32]) {
        // SAFETY: as `run`'s.
        unsafe { self.tiles::<std::arch::x86_64::__m512, AVX512_TILE_CHANNELS, 2>(virt) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2(&self, virt: &mut [f32]) {
        // SAFETY: as `run`'s.
        unsafe { self.tiles::<std::arch::x86_64::__m256, AVX2_TILE_CHANNELS, 3>(virt) }
    }

    /// Whole tiles of `OT` channels, then the rest one channel at a time.
    ///
    /// # Safety
    /// The CPU runs `V`'s instructions, and `run`'s bounds hold.
    #[inline(always)]
    unsafe fn tiles<V: Lanes, const OT: usize, const NV: usize>(&self, virt: &mut [f32]) {
        let k = self.taps.len();
        let whole = virt.len() / self.padded_len / OT;
        let (tiles, rest) = virt.split_at_mut(whole * OT * self.padded_len);
        for (t, tile) in tiles.chunks_exact_mut(OT * self.padded_len).enumerate() {
            let weights = &self.packed[t * OT * k..][..OT * k];
            // SAFETY: the caller's.
            unsafe { self.tile::<V, OT, NV>(weights, tile) };
        }
        let base = whole * OT * k;
        for (r, row) in rest.chunks_exact_mut(self.padded_len).enumerate() {
            // SAFETY: the caller's.
            unsafe { self.tile::<V, 1, NV>(&self.packed[base + r * k..][..k], row) };
        }
    }

    /// `OT` channels' virtual outputs `[OT, padded_len]` with weights
    /// `[K, OT]`: blocks of `NV` vectors, then the vectors left one by one
    /// (rather than a last block mostly past the outputs).
    ///
    /// # Safety
    /// As [`tiles`](Self::tiles); `padded_len` is whole vectors.
    #[inline(always)]
    unsafe fn tile<V: Lanes, const OT: usize, const NV: usize>(
        &self,
        weights: &[f32],
        out: &mut [f32],
    ) {
        debug_assert!(
            self.padded_len.is_multiple_of(V::WIDTH) && weights.len() == OT * self.taps.len()
        );
        debug_assert!(out.len() == OT * self.padded_len);
        let whole = self.padded_len / (V::WIDTH * NV) * (V::WIDTH * NV);
        for q in (0..whole).step_by(V::WIDTH * NV) {
            // SAFETY: the caller's.
            unsafe { self.block::<V, OT, NV>(weights, out, q) };
        }
        for q in (whole..self.padded_len).step_by(V::WIDTH) {
            // SAFETY: the caller's.
            unsafe { self.block::<V, OT, 1>(weights, out, q) };
        }
    }

    /// The `NV` vectors of outputs from `q` of `OT` channels: `OT x NV`
    /// accumulators in registers, each tap one load a vector and one
    /// broadcast a channel.
    ///
    /// # Safety
    /// As [`tile`](Self::tile); `q + NV WIDTH <= padded_len`.
    #[inline(always)]
    unsafe fn block<V: Lanes, const OT: usize, const NV: usize>(
        &self,
        weights: &[f32],
        out: &mut [f32],
        q: usize,
    ) {
        debug_assert!(q + NV * V::WIDTH <= self.padded_len);
        // SAFETY: every read is below a tap's offset plus `padded_len`
        // (checked in `run`), every write below `OT padded_len`; the
        // caller vouches for the CPU. Pointer offsets, not index sums, so
        // that no overflow check sits in the loop.
        unsafe {
            let (src, dst) = (self.phases.as_ptr().add(q), out.as_mut_ptr().add(q));
            let mut acc = [[V::zero(); NV]; OT];
            for (&tap, wk) in self.taps.iter().zip(weights.chunks_exact(OT)) {
                let at = src.add(tap);
                let mut v = [V::zero(); NV];
                for (n, v) in v.iter_mut().enumerate() {
                    *v = V::load(at.add(n * V::WIDTH));
                }
                for (acc_o, &w) in acc.iter_mut().zip(wk) {
                    let w = V::splat(w);
                    for (a, &v) in acc_o.iter_mut().zip(&v) {
                        *a = a.mul_add(w, v);
                    }
                }
            }
            for (o, acc_o) in acc.iter().enumerate() {
                let row = dst.add(o * self.padded_len);
                for (n, a) in acc_o.iter().enumerate() {
                    a.store(row.add(n * V::WIDTH));
                }
            }
        }
    }
}

/// A SIMD register of f32 lanes, for the kernel's few operations.
///
/// # Safety
/// Each method needs the CPU to run its instruction set; pointers are
/// valid for `WIDTH` values.
trait Lanes: Copy {
    const WIDTH: usize;
    unsafe fn zero() -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn splat(v: f32) -> Self;
    /// `self + a b`, fused.
    unsafe fn mul_add(self, a: Self, b: Self) -> Self;
    unsafe fn store(self, p: *mut f32);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    impl super::Lanes for __m512 {
        const WIDTH: usize = 16;
        #[inline(always)]
        unsafe fn zero() -> Self {
            unsafe { _mm512_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            unsafe { _mm512_set1_ps(v) }
        }
        #[inline(always)]
        unsafe fn mul_add(self, a: Self, b: Self) -> Self {
            unsafe { _mm512_fmadd_ps(a, b, self) }
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            unsafe { _mm512_storeu_ps(p, self) }
        }
    }

    impl super::Lanes for __m256 {
        const WIDTH: usize = 8;
        #[inline(always)]
        unsafe fn zero() -> Self {
            unsafe { _mm256_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            unsafe { _mm256_set1_ps(v) }
        }
        #[inline(always)]
        unsafe fn mul_add(self, a: Self, b: Self) -> Self {
            unsafe { _mm256_fmadd_ps(a, b, self) }
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            unsafe { _mm256_storeu_ps(p, self) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A direct reference: `Y[o, y, x] = sum W[o, c, ky, kx] X[c, sy + ky - p, sx + kx - p]`.
    fn reference(geo: &Geometry, xs: &[f32], w: &[f32]) -> Vec<f32> {
        let ([kh, kw], [ho, wo]) = (geo.kernel, geo.out_hw);
        let (c_in, h, wd) = (geo.channels, geo.height as isize, geo.width as isize);
        let mut out = vec![0.0f32; geo.batch * geo.out_channels * ho * wo];
        for b in 0..geo.batch {
            for o in 0..geo.out_channels {
                for y in 0..ho {
                    for x in 0..wo {
                        let mut sum = 0.0f64;
                        for c in 0..c_in {
                            for ky in 0..kh {
                                for kx in 0..kw {
                                    let iy =
                                        (y * geo.stride[0] + ky) as isize - geo.padding[0] as isize;
                                    let ix =
                                        (x * geo.stride[1] + kx) as isize - geo.padding[1] as isize;
                                    if iy < 0 || ix < 0 || iy >= h || ix >= wd {
                                        continue;
                                    }
                                    let xv = xs[((b * c_in + c) * h as usize + iy as usize)
                                        * wd as usize
                                        + ix as usize];
                                    let wv = w[((o * c_in + c) * kh + ky) * kw + kx];
                                    sum += xv as f64 * wv as f64;
                                }
                            }
                        }
                        out[((b * geo.out_channels + o) * ho + y) * wo + x] = sum as f32;
                    }
                }
            }
        }
        out
    }

    /// Every instruction set this CPU has gives the reference's outputs,
    /// for the frame CNNs' 3x3 stride 2, a 7x7 stride-2 stem, unequal
    /// strides (2, 3), stride 5, no padding and padding wider than the
    /// image, odd sizes, and output channels that are not whole tiles (the
    /// one-channel remainder). The thread's buffers start as NaN, so a
    /// padding value not written fails the test.
    #[test]
    fn equals_a_direct_reference() {
        let one_thread = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("a thread pool");
        let mut isas = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                isas.push(Isa::Avx512);
            }
            if crate::cpu::avx2_fma() {
                isas.push(Isa::Avx2);
            }
        }
        struct Case {
            channels: [usize; 2],
            kernel: [usize; 2],
            stride: [usize; 2],
            padding: [usize; 2],
            /// `[B, H, W]`.
            input: [usize; 3],
        }
        let case = |channels, kernel, stride, padding, input| Case {
            channels,
            kernel,
            stride,
            padding,
            input,
        };
        let cases = [
            case([3, 16], [3, 3], [2, 2], [1, 1], [2, 15, 20]),
            case([16, 8], [3, 3], [2, 2], [1, 1], [3, 8, 10]),
            case([3, 5], [7, 7], [2, 2], [3, 3], [2, 21, 17]),
            case([2, 11], [3, 5], [2, 3], [1, 2], [2, 13, 19]),
            case([4, 9], [3, 3], [2, 2], [0, 0], [2, 9, 7]),
            case([2, 3], [2, 2], [3, 3], [3, 3], [2, 5, 4]),
            // Rows of 70 (vectorised gathers before the remainder).
            case([3, 8], [3, 3], [2, 2], [1, 1], [1, 5, 70]),
            // Stride 5: the run-time stride's split.
            case([2, 4], [5, 5], [5, 5], [2, 2], [2, 17, 23]),
            // Padding beyond a phase's first input column (none of it lands in some phases).
            case([1, 2], [3, 3], [4, 4], [5, 5], [1, 3, 2]),
        ];
        for isa in isas {
            for &Case {
                channels: [channels, out_channels],
                kernel,
                stride,
                padding,
                input: [batch, height, width],
            } in &cases
            {
                let out = |size: usize, k: usize, p: usize, s: usize| (size + 2 * p - k) / s + 1;
                let geo = Geometry {
                    batch,
                    channels,
                    out_channels,
                    height,
                    width,
                    kernel,
                    out_hw: [
                        out(height, kernel[0], padding[0], stride[0]),
                        out(width, kernel[1], padding[1], stride[1]),
                    ],
                    stride,
                    padding,
                    dilation: [1, 1],
                };
                let value = |i: usize| ((i * 7919 % 1000) as f32 / 500.0) - 1.0;
                let xs: Vec<f32> = (0..batch * channels * height * width).map(value).collect();
                let w: Vec<f32> = (0..out_channels * geo.patch_len())
                    .map(|i| value(i * 31 + 3))
                    .collect();
                let mut ours = vec![f32::NAN; batch * out_channels * geo.positions()];
                // On one thread whose buffers hold NaN from a larger
                // image: every value the outputs read must be written anew.
                one_thread.install(|| {
                    SCRATCH.with_borrow_mut(|buffers| {
                        buffers.fill_with(|| vec![f32::NAN; 1 << 16]);
                    });
                    let layer = Layer {
                        geo,
                        weight: &w,
                        epilogue: Epilogue::NONE,
                    };
                    chain_on(isa, &[layer], &xs, &mut ours);
                });
                let expected = reference(&geo, &xs, &w);
                for (i, (p, q)) in ours.iter().zip(&expected).enumerate() {
                    assert!(
                        (p - q).abs() < 1e-4 * (1.0 + q.abs()),
                        "{isa:?} {geo:?} at {i}: {p} vs {q}"
                    );
                }
            }
        }
    }
}
