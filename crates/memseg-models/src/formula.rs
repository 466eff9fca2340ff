//! Deterministic weights from a formula of each tensor's name, so that a PyTorch reference and
//! memseg can build the same network without shipping its weights (tools/reference/
//! networks_golden.py implements the same formula).
//!
//! A tensor's canonical name is its Burn module path with enum variant names dropped and batch
//! norm's `gamma` / `beta` renamed to PyTorch's `weight` / `bias`, which makes it the PyTorch
//! `state_dict` key of the reference model.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};

/// Enum variant names that appear in Burn paths but not in PyTorch keys.
const VARIANTS: [&str; 13] = [
    "ResNet",
    "MobileNetV2",
    "HrNet",
    "Upsampling",
    "DeepLabV3",
    "PspNet",
    "DaNet",
    "Pointwise",
    "Basic",
    "Bottleneck",
    "Identity",
    "Up",
    "Down",
];

/// The PyTorch-style name of a module path: enum variant names dropped, BN's gamma/beta as
/// weight/bias.
pub fn canonical(path: &[String]) -> String {
    let kept: Vec<&str> = path
        .iter()
        .map(String::as_str)
        .filter(|p| !VARIANTS.contains(p))
        .collect();
    let mut out: Vec<String> = kept.iter().map(|s| s.to_string()).collect();
    if let [.., parent, leaf] = kept.as_slice()
        && *parent == "bn"
    {
        let n = out.len();
        out[n - 1] = match *leaf {
            "gamma" => "weight".into(),
            "beta" => "bias".into(),
            other => other.into(),
        };
    }
    out.join(".")
}

/// FNV-1a, 32 bit.
fn fnv1a(s: &str) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    for b in s.bytes() {
        h ^= b as u32;
        h = h.wrapping_mul(0x0100_0193);
    }
    h
}

/// The formula: value i of tensor `name` with `shape`.
pub fn formula_values(name: &str, shape: &[usize]) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let fan_in = if shape.len() > 1 { n / shape[0] } else { 1 };
    let phase = (fnv1a(name) % 10_007) as f64 / 10_007.0 * std::f64::consts::TAU;
    let leaf = name.rsplit('.').next().unwrap_or("");
    let in_bn = name.contains(".bn.") || name.starts_with("bn.");
    (0..n)
        .map(|i| {
            let s = (0.37 * i as f64 + phase).sin();
            (match (in_bn, leaf) {
                (true, "weight") => 1.0 + 0.1 * s,
                (true, "bias") => 0.1 * s,
                (true, "running_mean") => 0.1 * s,
                (true, "running_var") => 1.0 + 0.25 * s,
                (_, "gamma") => 0.5 + 0.1 * s,
                (_, "bias") => 0.05 * s,
                _ => s * (3.0 / fan_in as f64).sqrt(),
            }) as f32
        })
        .collect()
}

struct FormulaMapper {
    path: Vec<String>,
}

impl ModuleMapper for FormulaMapper {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = canonical(&self.path);
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.dims();
        let values = formula_values(&name, &shape);
        let t = Tensor::<D>::from_data(TensorData::new(values, shape), &tensor.device())
            .set_require_grad(tensor.is_require_grad());
        Param::from_mapped_value(id, t, mapper)
    }
}

/// Every float tensor of `module` (weights, biases, BN statistics) set by [`formula_values`].
pub fn fill_by_formula<M: Module>(module: M) -> M {
    module.map(&mut FormulaMapper { path: Vec::new() })
}

/// Canonical names and shapes of every float tensor of `module`.
pub fn tensor_names<M: Module>(module: &M) -> Vec<(String, Vec<usize>)> {
    tensor_ids(module).into_iter().map(|(n, _, s)| (n, s)).collect()
}

#[derive(Default)]
struct IdCollector {
    path: Vec<String>,
    out: Vec<(String, burn::module::ParamId, Vec<usize>)>,
}

impl ModuleVisitor for IdCollector {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out
            .push((canonical(&self.path), param.id, param.lazy_shape().dims::<D>().to_vec()));
    }
}

/// Every float tensor of `module` as (canonical name, parameter id, shape), in visit order.
pub fn tensor_ids<M: Module>(module: &M) -> Vec<(String, burn::module::ParamId, Vec<usize>)> {
    let mut c = IdCollector::default();
    module.visit(&mut c);
    c.out
}
