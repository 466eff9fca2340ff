//! Applying a file to a model: translating its keys, setting the tensors with ids and require_grad
//! kept, and the report.

use super::*;

/// The canonical-name tensors a file gives for `format`, and the report's file-side lists.
pub struct Translated {
    pub format: Format,
    /// canonical name -> (file key, tensor).
    pub tensors: BTreeMap<String, (String, PackTensor)>,
    pub unused: Vec<String>,
    pub unused_heads: Vec<String>,
    pub ignored: usize,
}

/// Reads `path` and maps its keys by `format` (None: detect). `decoder` is the decoder of the
/// model the file is for (only whole-checkpoint formats look at it).
pub fn translate(path: &Path, format: Option<Format>, decoder: DecoderKind) -> Result<Translated> {
    let tensors = state_dict(read_file(path)?);
    let keys: Vec<String> = tensors.keys().cloned().collect();
    let detected = detect(&keys);
    let format = match format.or(detected) {
        Some(f) => f,
        None => bail!(
            "{}: cannot tell which layout this file is (first keys: {}); name it with a format: {}",
            path.display(),
            sample(&keys),
            Format::ALL.map(Format::name).join(", ")
        ),
    };
    let mmseg_backbone = MmsegBackbone::detect(keys.iter());
    if format == Format::Mmseg && mmseg_backbone.is_none() {
        bail!(
            "{}: an mmseg checkpoint, but its backbone is none of ResNetV1c, ResNet, MobileNetV2, HRNet (first keys: {})",
            path.display(),
            sample(&keys)
        );
    }
    let mut out = Translated {
        format,
        tensors: BTreeMap::new(),
        unused: Vec::new(),
        unused_heads: Vec::new(),
        ignored: 0,
    };
    for (key, t) in tensors {
        match map_key(format, &key, decoder, mmseg_backbone) {
            Target::Tensor(name) => {
                if let Some((other, _)) = out.tensors.get(&name) {
                    bail!("{}: keys '{other}' and '{key}' both map to '{name}'", path.display());
                }
                out.tensors.insert(name, (key, t));
            }
            Target::Head => out.unused_heads.push(key),
            Target::Ignored => out.ignored += 1,
            Target::Unknown => out.unused.push(key),
        }
    }
    if out.tensors.is_empty() {
        let hint = match detected {
            Some(d) if d != format => format!("; its keys look like the '{d}' format"),
            _ => String::new(),
        };
        bail!(
            "{}: no tensor matches the '{format}' layout (first keys: {}){hint}",
            path.display(),
            sample(&keys)
        );
    }
    // A file of another layout can share a few keys (`features.0.0.weight`): refuse when most of
    // its tensors do not fit and its keys are recognisably another format.
    if let Some(d) = detected
        && d != format
        && out.unused.len() > out.tensors.len()
    {
        bail!(
            "{}: only {} of {} tensors fit the '{format}' layout; its keys look like the '{d}' format (first unused: {})",
            path.display(),
            out.tensors.len(),
            out.tensors.len() + out.unused.len(),
            sample(&out.unused)
        );
    }
    Ok(out)
}

/// (canonical name, shape in the file, shape in the model).
pub type Mismatch = (String, Vec<usize>, Vec<usize>);

pub(super) struct Setter {
    path: Vec<String>,
    values: HashMap<String, TensorData>,
    applied: Vec<String>,
    mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl ModuleMapper for Setter {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = crate::formula::canonical(&self.path);
        let Some(data) = self.values.remove(&name) else {
            return param;
        };
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.dims().to_vec();
        if data.shape().to_vec() != shape {
            self.mismatched.push((name, data.shape().to_vec(), shape));
            return Param::from_mapped_value(id, tensor, mapper);
        }
        let t =
            Tensor::<D>::from_data(data.convert::<f32>(), &tensor.device()).set_require_grad(tensor.is_require_grad());
        self.applied.push(name);
        Param::from_mapped_value(id, t, mapper)
    }
}

/// Sets the model's tensors named in `values` (canonical names), keeping ids and require_grad.
/// Returns the model, the applied names and the shape mismatches (left untouched).
pub fn set_tensors<M: Module>(module: M, values: HashMap<String, TensorData>) -> (M, Vec<String>, Vec<Mismatch>) {
    let mut s = Setter {
        path: Vec::new(),
        values,
        applied: Vec::new(),
        mismatched: Vec::new(),
    };
    let module = module.map(&mut s);
    (module, s.applied, s.mismatched)
}

/// Applies a pretrained file to `model`. `format` names one of [`Format::ALL`]; `None` means a
/// file memseg wrote (`weights import` / `weights export`) or a layout detected from its keys.
/// Parameter ids and require_grad flags are kept, so this works on an autodiff device and
/// before or after an optimiser is built.
pub fn apply_pretrained(model: Segmentor, path: &Path, format: Option<&str>) -> Result<(Segmentor, ImportReport)> {
    let format = format.map(Format::parse).transpose()?;
    if let Some(f) = format
        && !f.encoders().is_empty()
        && !f.encoders().contains(&model.spec.encoder)
    {
        let fits: Vec<_> = f.encoders().iter().map(|e| e.name()).collect();
        bail!(
            "{}: format '{f}' holds a {} encoder, but the model '{}' has a {} encoder",
            path.display(),
            fits.join(" or "),
            model.spec,
            model.spec.encoder.name()
        );
    }
    let tr = translate(path, format, model.spec.decoder)?;
    let model_names = tensor_ids(&model);
    let known: HashMap<&str, ()> = model_names.iter().map(|(n, _, _)| (n.as_str(), ())).collect();
    let mut values = HashMap::new();
    let mut unused = tr.unused;
    for (name, (key, t)) in tr.tensors.iter() {
        if !known.contains_key(name.as_str()) {
            unused.push(key.clone());
            continue;
        }
        let data = bridge::to_data(t)
            .map_err(|e| anyhow::anyhow!("{}: cannot read tensor '{key}' ({e:?})", path.display()))?;
        values.insert(name.clone(), data);
    }
    let (model, applied, mismatched) = set_tensors(model, values);
    // What the file should have filled: the encoder for ImageNet backbones; for memseg files the
    // model parts the file covers (top-level names present in it); for official checkpoints
    // everything.
    let scope: Vec<String> = match tr.format {
        f if f.encoder_only() => vec!["encoder.".into()],
        Format::Memseg => {
            let mut tops: Vec<String> = tr
                .tensors
                .keys()
                .filter_map(|k| k.split('.').next().map(|t| format!("{t}.")))
                .collect();
            tops.dedup();
            tops
        }
        _ => vec![String::new()],
    };
    let applied_set: HashMap<&str, ()> = applied.iter().map(|n| (n.as_str(), ())).collect();
    let mismatched_set: HashMap<&str, ()> = mismatched.iter().map(|(n, _, _)| (n.as_str(), ())).collect();
    let missing = model_names
        .iter()
        .map(|(n, _, _)| n)
        .filter(|n| scope.iter().any(|s| n.starts_with(s.as_str())))
        .filter(|n| !applied_set.contains_key(n.as_str()) && !mismatched_set.contains_key(n.as_str()))
        .cloned()
        .collect();
    unused.sort();
    let report = ImportReport {
        file: path.display().to_string(),
        format: tr.format.name().to_string(),
        applied,
        missing,
        unused,
        unused_heads: tr.unused_heads,
        mismatched,
        ignored: tr.ignored,
    };
    Ok((model, report))
}
