//! Convolution for training on the CPU: memseg's own forward and backward kernels on Burn's
//! Flex backend (GEMM over a column matrix per image, and plane-by-plane depthwise loops),
//! registered as a backend operation with its backward pass.
//!
//! Burn 0.22 computes a convolution's weight gradient as another convolution with the batch
//! as channels, and a grouped one as one such convolution per group, each written back into
//! the whole gradient: a depthwise layer of 960 channels ran 960 convolutions and as many
//! copies of its gradient. [`conv2d`] takes the kernels here for f32 Flex tensors, ungrouped
//! or depthwise, with symmetric padding; anything else (another backend, f64, other groups)
//! runs Burn's convolution unchanged.

mod dense;
mod depthwise;
mod gemm;
mod geometry;
mod im2col;

pub use geometry::{ConvDims, ConvGeometry};

use crate::flex::{kernels_run_on, tensor, values};
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::module::Param;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, FloatDType, Tensor};

/// Which kernel family a convolution takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvKind {
    /// `groups == 1`.
    Dense,
    /// `groups == in_channels == out_channels`.
    Depthwise,
}

/// A convolution's geometry and kernel family, as the backend operation receives it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvPlan {
    pub geometry: ConvGeometry,
    pub kind: ConvKind,
}

/// The plan for `conv` on an input of `channels` channels, or `None` where Burn's own
/// convolution runs (asymmetric padding, grouped but not depthwise).
pub fn plan(conv: &Conv2d, channels: usize) -> Option<ConvPlan> {
    let padding = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => [top, left],
        PaddingConfig2d::Valid => [0, 0],
        _ => return None,
    };
    let [out_channels, per_group, _, _] = conv.weight.dims();
    let kind = match conv.groups {
        1 => ConvKind::Dense,
        g if g == channels && out_channels == channels && per_group == 1 => ConvKind::Depthwise,
        _ => return None,
    };
    Some(ConvPlan {
        geometry: ConvGeometry {
            kernel: conv.kernel_size,
            stride: conv.stride,
            padding,
            dilation: conv.dilation,
        },
        kind,
    })
}

/// `conv.forward(x)`, through memseg's kernels where they apply (training in f32 on Flex), else
/// through Burn's.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    if let Some(dtype) = crate::precision::compute_dtype()
        && x.dtype() == DType::F32
    {
        return conv2d_in(conv, x, dtype);
    }
    let plan = plan(conv, x.dims()[1]);
    // Training only: inference keeps Burn's forward (and the goldens measured against it).
    let Some(plan) =
        plan.filter(|_| x.dtype() == DType::F32 && x.device().is_autodiff() && kernels_run_on(&x.device()))
    else {
        return conv.forward(x);
    };
    let weight = conv.weight.val();
    let y = Tensor::from_dispatch(<Dispatch as CpuConv>::cpu_conv2d(
        x.into_dispatch(),
        weight.into_dispatch(),
        plan,
    ));
    match &conv.bias {
        Some(bias) => {
            let c = bias.dims()[0];
            y + bias.val().reshape([1, c, 1, 1])
        }
        None => y,
    }
}

/// `conv` computed in `dtype` (inside [`crate::precision::autocast`]): input, weight and bias
/// cast there, the output cast back to f32. Burn's convolution runs it (memseg's kernels are
/// f32 ones); the casts carry the gradients back to f32.
fn conv2d_in(conv: &Conv2d, x: Tensor<4>, dtype: FloatDType) -> Tensor<4> {
    let mut low = conv.clone();
    low.weight = Param::initialized(conv.weight.id, conv.weight.val().cast(dtype));
    low.bias = conv
        .bias
        .as_ref()
        .map(|b| Param::initialized(b.id, b.val().cast(dtype)));
    low.forward(x.cast(dtype)).cast(FloatDType::F32)
}

/// memseg's convolution as a backend operation (its gradients run inside the backward pass).
#[backend_extension(Flex, Autodiff)]
pub trait CpuConv: Backend {
    fn cpu_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, plan: ConvPlan) -> FloatTensor<Self>;
}

fn dims_of(x: &FloatTensor<Flex>, weight: &FloatTensor<Flex>, plan: &ConvPlan) -> ConvDims {
    let [batch, in_channels, h, w] = x.shape().dims();
    let out_channels = weight.shape().dims::<4>()[0];
    ConvDims {
        batch,
        in_channels,
        in_size: [h, w],
        out_channels,
        out_size: plan.geometry.output_size([h, w]),
    }
}

impl CpuConv for Flex {
    fn cpu_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, plan: ConvPlan) -> FloatTensor<Self> {
        let d = dims_of(&x, &weight, &plan);
        let (xs, ws) = (values(&x), values(&weight));
        let y = match plan.kind {
            ConvKind::Dense => dense::forward(&xs, &ws, &plan.geometry, &d),
            ConvKind::Depthwise => depthwise::forward(&xs, &ws, &plan.geometry, &d),
        };
        tensor(y, &[d.batch, d.out_channels, d.out_size[0], d.out_size[1]])
    }
}

fn input_grad(
    x: &FloatTensor<Flex>,
    weight: &FloatTensor<Flex>,
    grad: &FloatTensor<Flex>,
    plan: ConvPlan,
) -> FloatTensor<Flex> {
    let d = dims_of(x, weight, &plan);
    let (ws, gs) = (values(weight), values(grad));
    let dx = match plan.kind {
        ConvKind::Dense => dense::input_grad(&ws, &gs, &plan.geometry, &d),
        ConvKind::Depthwise => depthwise::input_grad(&ws, &gs, &plan.geometry, &d),
    };
    tensor(dx, &[d.batch, d.in_channels, d.in_size[0], d.in_size[1]])
}

fn weight_grad(
    x: &FloatTensor<Flex>,
    weight: &FloatTensor<Flex>,
    grad: &FloatTensor<Flex>,
    plan: ConvPlan,
) -> FloatTensor<Flex> {
    let d = dims_of(x, weight, &plan);
    let (xs, gs) = (values(x), values(grad));
    let dw = match plan.kind {
        ConvKind::Dense => dense::weight_grad(&xs, &gs, &plan.geometry, &d),
        ConvKind::Depthwise => depthwise::weight_grad(&xs, &gs, &plan.geometry, &d),
    };
    tensor(dw, &weight.shape().dims::<4>())
}

#[derive(Debug)]
struct CpuConvBackward;

impl Backward<Flex, 2> for CpuConvBackward {
    type State = (NodeId, NodeId, ConvPlan);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x_state, weight_state, plan) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<Flex>>(x_state);
        let weight = checkpointer.retrieve_node_output::<FloatTensor<Flex>>(weight_state);
        // Only the gradients asked for: the stem's input needs none.
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, input_grad(&x, &weight, &grad, plan));
        }
        if let Some(node) = node_weight {
            grads.register::<Flex>(node.id, weight_grad(&x, &weight, &grad, plan));
        }
    }
}

impl<C: CheckpointStrategy> CpuConv for Autodiff<Flex, C> {
    fn cpu_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, plan: ConvPlan) -> FloatTensor<Self> {
        match CpuConvBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let y = Flex::cpu_conv2d(x.into_primitive(), weight.into_primitive(), plan);
                prep.finish((x_state, weight_state, plan), y)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(Flex::cpu_conv2d(x.into_primitive(), weight.into_primitive(), plan))
            }
        }
    }
}
