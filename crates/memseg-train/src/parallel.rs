//! Data-parallel pieces of training that work on whole models: the gradient all-reduce of
//! every step and the broadcast of rank 0's starting state. The per-tensor reductions (losses,
//! memory write, batch norm) live in `memseg_nn::dist`.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use memseg_models::Segmentor;
use memseg_nn::dist::{self, Group};

/// Sums every gradient over the data-parallel ranks, in one reduction of one flat buffer
/// (parameters in module order, which is the same on every rank). A no-op with one rank.
pub fn all_reduce_gradients(model: &Segmentor, groups: &mut [&mut GradientsParams], ranks: &Group) {
    if ranks.world() == 1 {
        return;
    }
    struct Gather<'a, 'b> {
        groups: &'a [&'b mut GradientsParams],
        flat: Vec<Tensor<1>>,
    }
    impl ModuleVisitor for Gather<'_, '_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.groups.iter().find_map(|g| g.get::<D>(param.id)) {
                let n = g.shape().num_elements();
                self.flat.push(g.reshape([n]));
            }
        }
    }
    let mut gather = Gather {
        groups,
        flat: Vec::new(),
    };
    model.visit(&mut gather);
    if gather.flat.is_empty() {
        return;
    }
    let summed = dist::sum_detached(ranks, Tensor::cat(gather.flat, 0));
    // The same visit order again: each gradient takes the next slice of its own size.
    struct Scatter<'a, 'b> {
        groups: &'a mut [&'b mut GradientsParams],
        summed: Tensor<1>,
        offset: usize,
    }
    impl ModuleVisitor for Scatter<'_, '_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            for group in self.groups.iter_mut() {
                if let Some(old) = group.remove::<D>(param.id) {
                    let dims = old.dims();
                    let n = dims.iter().product();
                    group.register::<D>(param.id, self.summed.clone().narrow(0, self.offset, n).reshape(dims));
                    self.offset += n;
                    return;
                }
            }
        }
    }
    model.visit(&mut Scatter {
        groups,
        summed,
        offset: 0,
    });
}

/// Every rank's model becomes rank 0's: weights, BN statistics, gamma and items, in one sum
/// all-reduce (rank 0 contributes its values, the others zeros). Ranks that built their
/// models from the same seed in separate processes already agree; ranks that are threads of
/// one process draw from one shared generator and do not.
pub fn broadcast_from_rank0(model: Segmentor, group: &Group) -> Segmentor {
    if group.world() == 1 {
        return model;
    }
    struct Gather {
        values: Vec<f64>,
        zero: bool,
    }
    impl ModuleVisitor for Gather {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            if self.zero {
                let n = t.shape().num_elements();
                self.values.extend(std::iter::repeat_n(0.0, n));
            } else {
                let v = t
                    .into_data()
                    .convert::<f64>()
                    .try_to_vec::<f64>()
                    .expect("float tensor");
                self.values.extend(v);
            }
        }
    }
    let mut gather = Gather {
        values: Vec::new(),
        zero: group.rank() != 0,
    };
    model.visit(&mut gather);
    let mut values = gather.values;
    group.all_reduce_sum(&mut values);
    struct Scatter {
        values: Vec<f64>,
        offset: usize,
    }
    impl ModuleMapper for Scatter {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, tensor, mapper) = param.consume();
            let dims = tensor.dims();
            let n: usize = dims.iter().product();
            let part: Vec<f32> = self.values[self.offset..self.offset + n]
                .iter()
                .map(|&v| v as f32)
                .collect();
            self.offset += n;
            let t = Tensor::<D>::from_data(TensorData::new(part, dims), &tensor.device())
                .set_require_grad(tensor.is_require_grad());
            Param::from_mapped_value(id, t, mapper)
        }
    }
    model.map(&mut Scatter { values, offset: 0 })
}
