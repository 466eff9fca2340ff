//! Writing memseg's own weight files: burnpack and safetensors keyed by canonical names.

use super::*;

/// Writes the tensors of `module` whose canonical names `keep` accepts to a burnpack file keyed by canonical names (what `weights import --out` writes and
/// [`apply_pretrained`] with `format = None` reads).
pub fn write_canonical_bpk<M: Module>(
    module: &M,
    keep: impl Fn(&str) -> bool,
    out: &Path,
    source: &str,
) -> Result<usize> {
    let tensors: Vec<PackTensor> = canonical_tensors(module)
        .into_iter()
        .filter(|(n, _)| keep(n))
        .map(|(n, d)| bridge::from_data(d, n, None))
        .collect();
    let count = tensors.len();
    let bytes = Writer::new(tensors)
        .with_metadata("memseg", "canonical-names")
        .with_metadata("source", source)
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("{}: cannot encode ({e:?})", out.display()))?;
    memseg_data::io::atomic_write(out, &bytes)?;
    Ok(count)
}

pub(super) struct Gather {
    path: Vec<String>,
    out: Vec<(String, TensorData)>,
}

impl burn::module::ModuleVisitor for Gather {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.push((
            crate::formula::canonical(&self.path),
            param.val().to_data().convert::<f32>(),
        ));
    }
}

/// Every float tensor of `module` (weights, BN statistics, memory items) as (canonical name,
/// f32 values), in visit order.
pub fn canonical_tensors<M: Module>(module: &M) -> Vec<(String, TensorData)> {
    let mut g = Gather {
        path: Vec::new(),
        out: Vec::new(),
    };
    module.visit(&mut g);
    g.out
}

/// Writes `module` as a safetensors file keyed by canonical (PyTorch-style) names, f32,
/// with `metadata` in the header's `__metadata__`.
pub fn write_safetensors<M: Module>(module: &M, out: &Path, metadata: &BTreeMap<String, String>) -> Result<usize> {
    write_safetensors_tensors(&canonical_tensors(module), out, metadata)
}

/// Writes named tensors (converted to f32) as a safetensors file.
pub fn write_safetensors_tensors(
    tensors: &[(String, TensorData)],
    out: &Path,
    metadata: &BTreeMap<String, String>,
) -> Result<usize> {
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::to_value(metadata)?);
    }
    let mut offset = 0usize;
    let mut blobs: Vec<Vec<u8>> = Vec::new();
    for (name, data) in tensors {
        let data = data.clone().convert::<f32>();
        let bytes = data.as_bytes().to_vec();
        let end = offset + bytes.len();
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": data.shape().to_vec(), "data_offsets": [offset, end]}),
        );
        offset = end;
        blobs.push(bytes);
    }
    let mut head = serde_json::to_vec(&serde_json::Value::Object(header))?;
    while head.len() % 8 != 0 {
        head.push(b' ');
    }
    let mut file = Vec::with_capacity(8 + head.len() + offset);
    file.extend_from_slice(&(head.len() as u64).to_le_bytes());
    file.extend_from_slice(&head);
    for b in blobs {
        file.extend_from_slice(&b);
    }
    memseg_data::io::atomic_write(out, &file)?;
    Ok(tensors.len())
}
