//! Helpers shared by memseg's tests: reading the golden fixtures the scripts of
//! `tools/reference/` write, and the values of tensors. Comparisons themselves are
//! `memseg_nn::compare` (relative norm of the difference and the largest absolute one).

use burn::tensor::Tensor;
use serde_json::Value;

/// A golden fixture's JSON text, parsed; `what` names it in the panic of a bad file.
pub fn parse_fixture(text: &str, what: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{what}: the fixture does not parse: {e}"))
}

/// A JSON array of numbers.
pub fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array of numbers, got {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap_or_else(|| panic!("expected a number, got {x}")))
        .collect()
}

/// The values of a tensor as f32, in row-major order.
pub fn f32_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("a float tensor")
}

/// The values of a tensor as f64, in row-major order.
pub fn f64_values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("a float tensor")
}
