//! Shared plumbing of memseg's Flex operations (conv, norm, resize, loss, memory): which device runs
//! them, the f32 values in and out of a Flex tensor, and NCHW buffers cut into tasks.

use burn::backend::Flex;
use burn::backend::tensor::FloatTensor;
use burn::tensor::{Device, TensorData};
use std::borrow::Cow;
use std::sync::atomic::{AtomicBool, Ordering};

static CPU_KERNELS: AtomicBool = AtomicBool::new(true);

/// Turns memseg's CPU training kernels (convolution, fused batch norm + activation, bilinear
/// resize, masked cross entropy, the memory's read and losses) on or off for the whole process.
/// They are on unless this is called: off, training on Flex runs Burn's own operations, which is
/// there to compare the two (the f32 step-parity test, `memseg bench-train --burn-ops`).
pub fn set_cpu_kernels(enabled: bool) {
    CPU_KERNELS.store(enabled, Ordering::Relaxed);
}

/// Whether memseg's CPU training kernels are on ([`set_cpu_kernels`]).
pub fn cpu_kernels() -> bool {
    CPU_KERNELS.load(Ordering::Relaxed)
}

/// Whether memseg's kernels may run on `device`: they are on and it is Flex.
pub(crate) fn kernels_run_on(device: &Device) -> bool {
    cpu_kernels() && is_flex(device)
}

/// Whether `device` is Burn's Flex CPU backend, with or without autodiff.
pub(crate) fn is_flex(device: &Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        burn::backend::DispatchDevice::Flex(_)
    )
}

/// The f32 values of a Flex tensor in row-major order (a copy only when it is a strided view).
pub(crate) fn values(t: &FloatTensor<Flex>) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("contiguous f32").to_vec()),
    }
}

/// A Flex tensor of `shape` holding `values`.
pub(crate) fn tensor(values: Vec<f32>, shape: &[usize]) -> FloatTensor<Flex> {
    FloatTensor::<Flex>::from_data(TensorData::new(values, shape.to_vec()))
}

/// An NCHW buffer of `b` images of `c` planes of `plane` values, cut for tasks of up to `chunk`
/// pixels of one image across all its planes: for each (image, chunk of pixels), in that order,
/// the chunk's run of every plane in channel order. The runs are disjoint, so the tasks write
/// them in parallel, and each task's pixels stay in cache across its planes.
pub(crate) fn pixel_chunks<T>(buf: &mut [T], (b, c, plane): (usize, usize, usize), chunk: usize) -> Vec<Vec<&mut [T]>> {
    let per_image = plane.div_ceil(chunk);
    let mut by_chunk: Vec<Vec<&mut [T]>> = (0..b * per_image).map(|_| Vec::with_capacity(c)).collect();
    for (ik, channel_plane) in buf[..b * c * plane].chunks_mut(plane.max(1)).enumerate() {
        for (q, run) in channel_plane.chunks_mut(chunk).enumerate() {
            by_chunk[(ik / c) * per_image + q].push(run);
        }
    }
    by_chunk
}
