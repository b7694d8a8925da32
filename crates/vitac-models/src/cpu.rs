//! Helpers of the CPU backend's own kernels (`nn::gelu`, `nn::softmax`,
//! `optim`), which read and write Burn's CPU tensors directly.

use burn::backend::flex::FlexTensor;

/// `x` laid out densely in logical order from offset 0 (a copy only where
/// it is a strided, broadcast or offset view), so its f32 storage is the
/// tensor's elements in row-major order.
pub(crate) fn dense(x: &FlexTensor) -> FlexTensor {
    let n = x.layout().num_elements();
    if x.is_contiguous() && x.layout().start_offset() == 0 && x.storage::<f32>().len() == n {
        x.clone()
    } else {
        x.to_contiguous()
    }
}
