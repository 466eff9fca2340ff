//! Parameter counting as PyTorch's `sum(p.numel() for p in model.parameters())` does it: Burn's
//! `num_params` also counts BatchNorm running statistics (buffers in PyTorch) and our memory
//! items (state, not parameters), so both are left out here.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;

#[derive(Default)]
struct TrainableCounter {
    path: Vec<String>,
    count: usize,
}

/// Field names that hold state rather than learnable parameters.
const STATE_FIELDS: [&str; 3] = ["running_mean", "running_var", "items"];

impl ModuleVisitor for TrainableCounter {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let is_state = self.path.last().is_some_and(|n| STATE_FIELDS.contains(&n.as_str()));
        if !is_state {
            self.count += param.lazy_shape().num_elements();
        }
    }
}

/// Learnable parameters of `module`, excluding BN running statistics and memory items.
pub fn trainable_params<M: Module>(module: &M) -> usize {
    let mut c = TrainableCounter::default();
    module.visit(&mut c);
    c.count
}
