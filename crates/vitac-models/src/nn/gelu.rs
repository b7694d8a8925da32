//! GELU, `x Φ(x)` with the exact normal CDF (the erf form, as
//! `burn::tensor::activation::gelu` and PyTorch's default compute it), as one
//! vectorised, multi-threaded pass on the CPU backend.
//!
//! Why: Burn's CPU backend evaluates GELU and its gradient one element at a
//! time on one thread through libm's `erff`, which no compiler vectorises; in
//! the paper-size STR-CMFNet that was about a tenth of inference and of a
//! training step (profile in the README's performance section). Here `erf`
//! is the Abramowitz & Stegun 7.1.26 rational approximation (Handbook of
//! Mathematical Functions, 1964; absolute error below 1.5e-7; evaluated in
//! f32, Φ stays within 3e-7 of the exact value, GELU within 3e-7 |x|: below
//! the rounding of the matmuls around it), and
//! `exp(-x^2 / 2)`, which it needs and the gradient's density reuses, a
//! Cody-Waite range reduction with a degree-7 Taylor polynomial: both
//! branch-free, so the loops vectorise (AVX-512 or AVX2 chosen at run time).
//! Where they are compiled for AVX-512 or AVX2 the polynomials' steps are
//! fused multiply-adds (Rust never fuses `a * b + c` itself, and unfused
//! they were twice the instructions); without FMA, two roundings.
//!
//! Other backends, and dtypes other than f32, get Burn's own GELU.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::cpu::dense;

/// GELU of `x`, any shape.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if x.dtype() != DType::F32 {
        return burn::tensor::activation::gelu(x);
    }
    if let Ok(plain) = x.clone().try_into_primitive::<Flex>() {
        return Tensor::from_primitive::<Flex>(gelu_flex(&plain));
    }
    if let Ok(tracked) = x.clone().try_into_primitive::<Autodiff<Flex>>() {
        return Tensor::from_primitive::<Autodiff<Flex>>(gelu_tracked(tracked));
    }
    burn::tensor::activation::gelu(x)
}

/// The autodiff op: the input is kept for the backward pass, as Burn's GELU keeps it.
fn gelu_tracked(x: FloatTensor<Autodiff<Flex>>) -> FloatTensor<Autodiff<Flex>> {
    #[derive(Debug)]
    struct GeluBackward;

    impl Backward<Flex, 1> for GeluBackward {
        type State = FlexTensor;

        fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
            let input = ops.state;
            unary::<Flex, _>(ops.parents, ops.node, grads, |grad| {
                gelu_grad_flex(&input, &grad)
            });
        }
    }

    let input = x.primitive().clone();
    let y = gelu_flex(&input);
    match GeluBackward
        .prepare::<NoCheckpointing>([x.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(input, y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

fn gelu_flex(x: &FlexTensor) -> FlexTensor {
    let x = dense(x);
    let src = x.storage::<f32>();
    let mut out = vec![0.0f32; src.len()];
    for_chunks(&mut out, |span, out| kernels::gelu(&src[span], out));
    tensor_like(&x, out)
}

/// `grad * d gelu / dx` at `x`.
fn gelu_grad_flex(x: &FlexTensor, grad: &FlexTensor) -> FlexTensor {
    let (x, grad) = (dense(x), dense(grad));
    let (xs, gs) = (x.storage::<f32>(), grad.storage::<f32>());
    let mut out = vec![0.0f32; xs.len()];
    for_chunks(&mut out, |span, out| {
        kernels::gelu_grad(&xs[span.clone()], &gs[span], out)
    });
    tensor_like(&x, out)
}

/// `values = gelu(values + shift)` in place: a convolution's bias and
/// activation applied to its output rows while they are still in cache
/// (`nn::conv::conv2d_gelu`); the same arithmetic as [`gelu`].
pub(crate) fn shift_gelu_in_place(values: &mut [f32], shift: f32) {
    kernels::shift_gelu(values, shift)
}

fn tensor_like(x: &FlexTensor, values: Vec<f32>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, x.layout().shape().clone()))
}

/// Elements a task: big enough that a thread's start-up is paid for.
const CHUNK: usize = 1 << 14;

/// Runs `kernel(span, out[span])` over chunks of `out`, in parallel when
/// there is more than one chunk.
fn for_chunks(out: &mut [f32], kernel: impl Fn(std::ops::Range<usize>, &mut [f32]) + Sync) {
    if out.len() <= CHUNK {
        let n = out.len();
        kernel(0..n, out);
        return;
    }
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(i, out)| {
        kernel(i * CHUNK..i * CHUNK + out.len(), out);
    });
}

/// The element-wise functions, compiled once for each instruction set and
/// chosen at run time.
mod kernels {
    use crate::cpu::{exp_nonpositive_by, mul_add_by};

    /// `out = gelu(x)`.
    pub fn gelu(x: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has just been checked to support AVX-512F.
                return unsafe { gelu_avx512(x, out) };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU has just been checked to support AVX2 and FMA.
                return unsafe { gelu_avx2(x, out) };
            }
        }
        gelu_portable::<false>(x, out)
    }

    /// `x = gelu(x + shift)`.
    pub fn shift_gelu(x: &mut [f32], shift: f32) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has just been checked to support AVX-512F.
                return unsafe { shift_gelu_avx512(x, shift) };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU has just been checked to support AVX2 and FMA.
                return unsafe { shift_gelu_avx2(x, shift) };
            }
        }
        shift_gelu_portable::<false>(x, shift)
    }

    /// `out = grad * gelu'(x)`.
    pub fn gelu_grad(x: &[f32], grad: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has just been checked to support AVX-512F.
                return unsafe { gelu_grad_avx512(x, grad, out) };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU has just been checked to support AVX2 and FMA.
                return unsafe { gelu_grad_avx2(x, grad, out) };
            }
        }
        gelu_grad_portable::<false>(x, grad, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn gelu_avx512(x: &[f32], out: &mut [f32]) {
        gelu_portable::<true>(x, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn gelu_avx2(x: &[f32], out: &mut [f32]) {
        gelu_portable::<true>(x, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn shift_gelu_avx512(x: &mut [f32], shift: f32) {
        shift_gelu_portable::<true>(x, shift)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn shift_gelu_avx2(x: &mut [f32], shift: f32) {
        shift_gelu_portable::<true>(x, shift)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn gelu_grad_avx512(x: &[f32], grad: &[f32], out: &mut [f32]) {
        gelu_grad_portable::<true>(x, grad, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn gelu_grad_avx2(x: &[f32], grad: &[f32], out: &mut [f32]) {
        gelu_grad_portable::<true>(x, grad, out)
    }

    #[inline(always)]
    fn gelu_portable<const FUSED: bool>(x: &[f32], out: &mut [f32]) {
        for (o, &v) in out.iter_mut().zip(x) {
            let (cdf, _) = cdf_and_density_by::<FUSED>(v);
            *o = v * cdf;
        }
    }

    #[inline(always)]
    fn shift_gelu_portable<const FUSED: bool>(x: &mut [f32], shift: f32) {
        for v in x {
            let u = *v + shift;
            *v = u * cdf_and_density_by::<FUSED>(u).0;
        }
    }

    #[inline(always)]
    fn gelu_grad_portable<const FUSED: bool>(x: &[f32], grad: &[f32], out: &mut [f32]) {
        for ((o, &v), &g) in out.iter_mut().zip(x).zip(grad) {
            let (cdf, density) = cdf_and_density_by::<FUSED>(v);
            *o = g * mul_add_by::<FUSED>(v, density, cdf);
        }
    }

    const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

    /// (Φ(x), φ(x)) of the standard normal, with the polynomials' steps
    /// fused where `FUSED`.
    #[inline(always)]
    pub(super) fn cdf_and_density_by<const FUSED: bool>(x: f32) -> (f32, f32) {
        let fma = mul_add_by::<FUSED>;
        // erf(z) with z = |x| / sqrt 2 (A&S 7.1.26), and exp(-z^2) = exp(-x^2 / 2).
        let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
        let t = 1.0 / fma(0.327_591_1, z, 1.0);
        let mut poly = 1.061_405_4;
        for c in [-1.453_152, 1.421_413_8, -0.284_496_74, 0.254_829_6] {
            poly = fma(poly, t, c);
        }
        let poly = poly * t;
        let gauss = exp_nonpositive_by::<FUSED>(-0.5 * x * x);
        // 1 - erf(z) = poly * gauss: the lower tail without cancellation.
        let tail = 0.5 * poly * gauss;
        let cdf = if x < 0.0 { tail } else { 1.0 - tail };
        (cdf, FRAC_1_SQRT_2PI * gauss)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fit_test::values;
    use burn::tensor::{Device, Distribution};

    /// Φ, φ and exp against f64 references over the range GELU meets, with
    /// the tails where Φ reaches 0 and 1: unfused (the kernels without FMA)
    /// and fused (with it).
    #[test]
    fn cdf_and_exp_are_accurate() {
        check::<false>();
        check::<true>();
        fn check<const FUSED: bool>() {
            let cdf_and_density = kernels::cdf_and_density_by::<FUSED>;
            let mut worst_cdf = 0.0f64;
            let mut worst_exp = 0.0f64;
            for i in -20_000i32..=20_000 {
                let x = i as f32 * 1e-3; // -20 .. 20
                let (cdf, density) = cdf_and_density(x);
                let xd = x as f64;
                let exact = 0.5 * libm::erfc(-xd / std::f64::consts::SQRT_2);
                worst_cdf = worst_cdf.max((cdf as f64 - exact).abs());
                // The density's exponent as f32 computes it (its rounding is not
                // the kernel's error).
                let u = -0.5 * x * x;
                let dens = (u as f64).exp() / (2.0 * std::f64::consts::PI).sqrt();
                if u > -87.0 {
                    assert!((density as f64 - dens).abs() <= 5e-7 * dens, "φ({x})");
                }
                let u = -(i.abs() as f32) * 4.3e-3; // 0 .. -86
                let e = (u as f64).exp();
                let ours = crate::cpu::exp_nonpositive_by::<FUSED>(u) as f64;
                worst_exp = worst_exp.max((ours - e).abs() / e);
            }
            // A&S 7.1.26 bounds erf's error by 1.5e-7, Φ's by half of it; f32
            // arithmetic adds about as much again.
            assert!(worst_cdf < 3e-7, "Φ off by {worst_cdf} (fused: {FUSED})");
            assert!(
                worst_exp < 5e-7,
                "exp off by {worst_exp} (relative; fused: {FUSED})"
            );
            // exp is clamped at exp(-87): the far tail is a denormal, not 0.
            assert!(cdf_and_density(-30.0).0 < 1e-37);
            assert_eq!(cdf_and_density(30.0).0, 1.0);
        }
    }

    /// Equal to Burn's GELU in value on a tensor large enough to run in
    /// parallel, on a strided view, and in gradient under autodiff, to the
    /// two erf approximations' error and f32 rounding (4e-7 (1 + |x|)).
    #[test]
    fn equals_burns_gelu_in_value_and_gradient() {
        let device = Device::flex();
        device.seed(1);
        let close = |x: &[f32], a: Vec<f32>, b: Vec<f32>, what: &str| {
            assert_eq!(a.len(), b.len());
            for ((v, p), q) in x.iter().zip(&a).zip(&b) {
                assert!(
                    (p - q).abs() <= 4e-7 * (1.0 + v.abs()),
                    "{what} at {v}: {p} vs {q}"
                );
            }
        };
        let x = Tensor::<2>::random([300, 257], Distribution::Normal(0.0, 3.0), &device);
        let xs = values(x.clone());
        close(
            &xs,
            values(gelu(x.clone())),
            values(burn::tensor::activation::gelu(x.clone())),
            "value",
        );
        let view = x.swap_dims(0, 1);
        let vs = values(view.clone());
        close(
            &vs,
            values(gelu(view.clone())),
            values(burn::tensor::activation::gelu(view)),
            "transposed view",
        );
        let ad = device.autodiff();
        let x = Tensor::<2>::random([40, 600], Distribution::Normal(0.0, 3.0), &ad).require_grad();
        let xs = values(x.clone());
        let ours = gelu(x.clone()).sum().backward();
        let burns = burn::tensor::activation::gelu(x.clone()).sum().backward();
        close(
            &xs,
            values(x.grad(&ours).unwrap()),
            values(x.grad(&burns).unwrap()),
            "gradient",
        );
    }
}
