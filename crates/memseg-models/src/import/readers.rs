//! Reading checkpoint files: every tensor of a file by key, the state dict inside it, and memory
//! items for a warm start.

use super::*;

/// Every tensor of a checkpoint file, by key, lazily (values are read when asked for).
/// `.safetensors` and `.bpk` are read as they are; anything else as a PyTorch file (zip or
/// legacy), whose nested dictionaries give dotted keys (`state_dict.conv1.weight`).
pub fn read_file(path: &Path) -> Result<BTreeMap<String, PackTensor>> {
    if !path.is_file() {
        bail!("{}: no such file", path.display());
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let tensors = match ext.as_str() {
        "safetensors" => SafetensorsStore::from_file(path)
            .get_all_tensors()
            .cloned()
            .map_err(|e| anyhow::anyhow!("{}: not a readable safetensors file ({e})", path.display()))?,
        "bpk" => BurnpackStore::from_file(path)
            .get_all_tensors()
            .cloned()
            .map_err(|e| anyhow::anyhow!("{}: not a readable burnpack file ({e})", path.display()))?,
        _ => PytorchStore::from_file(path)
            .map_indices_contiguous(false)
            .get_all_tensors()
            .cloned()
            .map_err(|e| anyhow::anyhow!("{}: not a readable PyTorch file ({e})", path.display()))?,
    };
    if tensors.is_empty() {
        bail!("{}: the file holds no tensors", path.display());
    }
    Ok(tensors)
}

/// The state dict inside a checkpoint: the entries under `state_dict.`, `model.` or `net.`
/// when the file nests its weights there (and nothing at the root looks like a weight), with
/// DataParallel's `module.` prefix removed.
pub fn state_dict(mut tensors: BTreeMap<String, PackTensor>) -> BTreeMap<String, PackTensor> {
    for key in ["state_dict", "model", "net"] {
        let prefix = format!("{key}.");
        let nested = tensors.keys().filter(|k| k.starts_with(&prefix)).count();
        // A plain state dict of a model with a `model` submodule would also match; take the
        // nested dict only when the file's other tensors are not model weights (optimiser
        // state, or nothing).
        let others_are_weights = tensors
            .keys()
            .filter(|k| !k.starts_with(&prefix))
            .any(|k| k.ends_with(".weight") && !k.starts_with("optimizer."));
        if nested > 0 && !others_are_weights {
            tensors = tensors
                .into_iter()
                .filter_map(|(k, t)| k.strip_prefix(&prefix).map(|s| (s.to_string(), t)))
                .collect();
            break;
        }
    }
    if !tensors.is_empty() && tensors.keys().all(|k| k.starts_with("module.")) {
        tensors = tensors
            .into_iter()
            .map(|(k, t)| (k["module.".len()..].to_string(), t))
            .collect();
    }
    tensors
}

/// Memory items (K x D, row-major f32) from a file, for warm-starting the memory: a
/// `.safetensors` or `.bpk` holding one 2-D tensor (or `memory.items`), or a PyTorch file
/// holding a dict with one 2-D tensor, `items`, `memory.items` or `memory` (e.g. a memseg
/// export, or `torch.save({"items": t})`).
pub fn read_memory_items(path: &Path) -> Result<(Vec<f32>, [usize; 2])> {
    let tensors = match read_file(path) {
        Ok(t) => state_dict(t),
        // Not a dictionary: a bare `torch.save(tensor)` as the official `memory_{epoch}.pt`.
        Err(e) => {
            return crate::rawtensor::read_raw_tensor(path)
                .map_err(|raw| anyhow::anyhow!("{e}; read as a bare tensor: {raw}"));
        }
    };
    let two_d: Vec<(&String, &PackTensor)> = tensors.iter().filter(|(_, t)| t.shape.len() == 2).collect();
    let pick = ["memory.items", "items", "memory", "memory.memory"]
        .iter()
        .find_map(|k| tensors.get_key_value(*k).filter(|(_, t)| t.shape.len() == 2))
        .or(match two_d.as_slice() {
            [one] => Some(*one),
            _ => None,
        });
    let Some((key, t)) = pick else {
        bail!(
            "{}: expected one 2-D tensor of memory items (or one named 'memory.items' / 'items'), found {} 2-D tensors among {}",
            path.display(),
            two_d.len(),
            sample(&tensors.keys().cloned().collect::<Vec<_>>())
        );
    };
    let data = bridge::to_data(t)
        .map_err(|e| anyhow::anyhow!("{}: cannot read tensor '{key}' ({e:?})", path.display()))?
        .convert::<f32>();
    let shape = [t.shape[0], t.shape[1]];
    let values = data
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("{}: tensor '{key}' is not float ({e:?})", path.display()))?;
    Ok((values, shape))
}
