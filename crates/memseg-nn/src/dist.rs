//! Tensor reductions across the ranks of a [`Group`] (`memseg_dist`):
//! detached host sums and maxima for counts, softmax denominators and the memory write, a
//! differentiable sum (its gradient is the sum of the ranks' gradients) for synchronised batch
//! norm, and that batch norm.
//!
//! With one rank every function here returns its input unchanged, so single-process training
//! runs exactly the code it ran before.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, unary};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::BatchNorm;
use burn::tensor::{Tensor, TensorData};

pub use memseg_dist::{Collective, Group, Settings, Solo, ThreadGroup};

fn reduce_data(group: &Group, data: TensorData, max: bool) -> TensorData {
    let shape = data.shape().clone();
    let mut values: Vec<f64> = data.convert::<f64>().try_into_vec::<f64>().expect("float tensor data");
    if max {
        group.all_reduce_max(&mut values);
    } else {
        group.all_reduce_sum(&mut values);
    }
    TensorData::new(values.into_iter().map(|v| v as f32).collect::<Vec<f32>>(), shape)
}

/// The element-wise sum over all ranks, detached (no gradient flows through it).
pub fn sum_detached<const D: usize>(group: &Group, t: Tensor<D>) -> Tensor<D> {
    reduce_detached(group, t, false)
}

/// The element-wise maximum over all ranks, detached.
pub fn max_detached<const D: usize>(group: &Group, t: Tensor<D>) -> Tensor<D> {
    reduce_detached(group, t, true)
}

fn reduce_detached<const D: usize>(group: &Group, t: Tensor<D>, max: bool) -> Tensor<D> {
    if group.world() == 1 {
        return t;
    }
    let device = t.device();
    Tensor::from_data(reduce_data(group, t.detach().into_data(), max), &device)
}

/// The sum of one number over all ranks.
pub fn sum_scalar(group: &Group, v: f64) -> f64 {
    let mut buf = [v];
    group.all_reduce_sum(&mut buf);
    buf[0]
}

/// The element-wise sum over all ranks, differentiable: the gradient reaching each rank's input
/// is the sum of the gradients at every rank's output (each rank's loss uses the sum).
pub fn sum<const D: usize>(group: &Group, t: Tensor<D>) -> Tensor<D> {
    if group.world() == 1 {
        return t;
    }
    Tensor::from_dispatch(<Dispatch as HostAllReduce>::host_all_reduce_sum(
        t.into_dispatch(),
        group.clone(),
    ))
}

/// A sum all-reduce through the host, as a backend operation so that autodiff can record it:
/// on the CPU backend, and with the `cuda` feature on Burn's cubecl backend (CUDA ranks read
/// their tensor back, reduce on the host and upload the sum).
#[backend_extension(Flex, Cube: cfg(feature = "cuda"), Autodiff)]
pub trait HostAllReduce: Backend {
    fn host_all_reduce_sum(x: FloatTensor<Self>, group: Group) -> FloatTensor<Self>;
}

fn host_sum<B: Backend>(x: FloatTensor<B>, group: &Group) -> FloatTensor<B> {
    let device = x.device();
    let data = burn::tensor::try_read_sync(B::float_into_data(x))
        .expect("a blocking read on this platform")
        .expect("reading a tensor for the all-reduce");
    B::float_from_data(reduce_data(group, data, false), &device)
}

impl HostAllReduce for Flex {
    fn host_all_reduce_sum(x: FloatTensor<Self>, group: Group) -> FloatTensor<Self> {
        host_sum::<Flex>(x, &group)
    }
}

#[cfg(feature = "cuda")]
impl HostAllReduce for burn::backend::Cube {
    fn host_all_reduce_sum(x: FloatTensor<Self>, group: Group) -> FloatTensor<Self> {
        host_sum::<burn::backend::Cube>(x, &group)
    }
}

/// The backward of the sum: the same all-reduce of the gradient, in the forward's group.
#[derive(Debug)]
struct AllReduceSum(Group);

impl<B: Backend + HostAllReduce> Backward<B, 1> for AllReduceSum {
    type State = ();

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        // Every rank runs the same graph, so the ranks reach this reduction in the same order.
        let group = self.0;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| B::host_all_reduce_sum(grad, group));
    }
}

impl<B: Backend + HostAllReduce, C: CheckpointStrategy> HostAllReduce for Autodiff<B, C> {
    fn host_all_reduce_sum(x: FloatTensor<Self>, group: Group) -> FloatTensor<Self> {
        let (primitive, node) = x.into_parts();
        AllReduceSum(group.clone())
            .prepare::<C>([node])
            .compute_bound()
            .stateless(B::host_all_reduce_sum(primitive, group))
    }
}

/// Batch norm: with several ranks in `group`, training and [`Settings::sync_batch_norm`], the
/// statistics are those of the global batch (SyncBN) and the running statistics move with them;
/// otherwise Burn's per-rank batch norm.
pub fn batch_norm(bn: &BatchNorm, x: Tensor<4>, group: &Group) -> Tensor<4> {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    if !training || !group.syncs_batch_norm() {
        return bn.forward(x);
    }
    let [b, c, h, w] = x.dims();
    let count = sum_scalar(group, (b * h * w) as f64);
    let channel_sum = |t: Tensor<4>| t.sum_dim(3).sum_dim(2).sum_dim(0).reshape([c]);
    let mean = sum(group, channel_sum(x.clone())).div_scalar(count);
    let centered = x - mean.clone().reshape([1, c, 1, 1]);
    // Biased variance from the centred values, as Burn's batch_norm_train.
    let variance = sum(group, channel_sum(centered.clone().powi_scalar(2))).div_scalar(count);
    let scale = bn.gamma.val() / variance.clone().add_scalar(bn.epsilon).sqrt();
    let out = centered * scale.reshape([1, c, 1, 1]) + bn.beta.val().reshape([1, c, 1, 1]);

    update_running_stats(bn, mean, variance);
    out
}

/// Moves `bn`'s running statistics toward a batch's mean and biased variance by its momentum,
/// as Burn's training batch norm does.
pub(crate) fn update_running_stats(bn: &BatchNorm, mean: Tensor<1>, variance: Tensor<1>) {
    let device = mean.device();
    let momentum = bn.momentum;
    let moved = |running: Tensor<1>, batch: Tensor<1>| {
        running
            .to_device(&device)
            .mul_scalar(1.0 - momentum)
            .add(batch.detach().mul_scalar(momentum))
            .detach()
    };
    bn.running_mean.update(moved(bn.running_mean.value_sync(), mean));
    bn.running_var.update(moved(bn.running_var.value_sync(), variance));
}
