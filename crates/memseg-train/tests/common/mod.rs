//! Helpers shared by the training-step comparisons (tests/cpu_kernels_step.rs, tests/cuda_parity.rs).

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use memseg_data::loader::Batch;
use memseg_models::Segmentor;
use std::collections::BTreeMap;

pub use memseg_test_support::f64_values as values;

/// Every float parameter (memory items included) by its module path.
pub fn snapshot(m: &Segmentor) -> BTreeMap<String, Vec<f64>> {
    struct C(Vec<String>, BTreeMap<String, Vec<f64>>);
    impl ModuleVisitor for C {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.0.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.0.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.1.insert(self.0.join("."), values(p.val()));
        }
    }
    let mut c = C(Vec::new(), BTreeMap::new());
    m.valid().visit(&mut c);
    c.1
}

pub fn batch() -> Batch {
    let (b, h, w) = (2, 64, 64);
    Batch {
        batch: b,
        height: h,
        width: w,
        images: (0..b * 3 * h * w).map(|i| ((i as f32) * 0.37).sin()).collect(),
        labels: (0..b * h * w)
            .map(|i| if i % 17 == 0 { 255 } else { ((i / 40) % 5) as u8 })
            .collect(),
        indices: vec![0, 1],
    }
}
