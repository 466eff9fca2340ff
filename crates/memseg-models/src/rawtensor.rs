//! A bare tensor saved with `torch.save(tensor)`, as the official code writes its memory items
//! (`memory_{epoch}.pt`). burn's PyTorch reader only reads files whose root is a dictionary,
//! so this reads the two containers `torch.save` writes for a root tensor itself: the zip
//! archive (PyTorch >= 1.6, stored entries `*/data.pkl` and `*/data/<key>`) and the legacy
//! stream (PyTorch <= 1.5: magic, protocol, system info, the object, the storage keys, then
//! each storage as an i64 element count and its bytes). Only the pickle opcodes that
//! `torch.save` emits for one tensor at protocol 2 are understood; anything else is an error
//! naming the opcode.

use anyhow::{Result, bail};
use std::path::Path;

#[derive(Clone, Debug)]
enum V {
    Mark,
    None,
    Bool,
    Int(i64),
    Str(String),
    Global(String),
    Tuple(Vec<V>),
    List(Vec<V>),
    Dict,
    Persistent(Box<V>),
    Reduce(Box<V>, Box<V>),
}

struct Pickle<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Pickle<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.pos + n > self.b.len() {
            bail!("truncated pickle");
        }
        let s = &self.b[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }

    fn line(&mut self) -> Result<String> {
        let start = self.pos;
        while self.pos < self.b.len() && self.b[self.pos] != b'\n' {
            self.pos += 1;
        }
        let s = String::from_utf8_lossy(&self.b[start..self.pos]).into_owned();
        self.take(1)?;
        Ok(s)
    }

    /// Runs one pickle to its STOP and returns the object.
    fn run(&mut self) -> Result<V> {
        let mut stack: Vec<V> = Vec::new();
        let mut memo: std::collections::HashMap<u32, V> = std::collections::HashMap::new();
        fn pop_mark(stack: &mut Vec<V>) -> Result<Vec<V>> {
            let at = stack
                .iter()
                .rposition(|v| matches!(v, V::Mark))
                .ok_or_else(|| anyhow::anyhow!("pickle: no mark"))?;
            let items = stack.split_off(at + 1);
            stack.pop();
            Ok(items)
        }
        fn pop(stack: &mut Vec<V>) -> Result<V> {
            stack.pop().ok_or_else(|| anyhow::anyhow!("pickle: stack underflow"))
        }
        loop {
            let op = self.take(1)?[0];
            match op {
                0x80 => {
                    self.take(1)?;
                }
                0x95 => {
                    self.take(8)?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    stack.push(V::Global(format!("{module}.{name}")));
                }
                b'q' => {
                    let k = self.take(1)?[0] as u32;
                    memo.insert(k, stack.last().cloned().unwrap_or(V::None));
                }
                b'r' => {
                    let k = self.u32()?;
                    memo.insert(k, stack.last().cloned().unwrap_or(V::None));
                }
                b'h' | b'j' => {
                    let k = if op == b'h' {
                        self.take(1)?[0] as u32
                    } else {
                        self.u32()?
                    };
                    stack.push(
                        memo.get(&k)
                            .cloned()
                            .ok_or_else(|| anyhow::anyhow!("pickle: bad memo {k}"))?,
                    );
                }
                b'(' => stack.push(V::Mark),
                b't' => {
                    let items = pop_mark(&mut stack)?;
                    stack.push(V::Tuple(items));
                }
                b')' => stack.push(V::Tuple(Vec::new())),
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if stack.len() < n {
                        bail!("pickle: stack underflow");
                    }
                    let items = stack.split_off(stack.len() - n);
                    stack.push(V::Tuple(items));
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    stack.push(V::Str(String::from_utf8_lossy(self.take(n)?).into_owned()));
                }
                0x8c => {
                    let n = self.take(1)?[0] as usize;
                    stack.push(V::Str(String::from_utf8_lossy(self.take(n)?).into_owned()));
                }
                b'K' => stack.push(V::Int(self.take(1)?[0] as i64)),
                b'M' => stack.push(V::Int(u16::from_le_bytes(self.take(2)?.try_into().unwrap()) as i64)),
                b'J' => stack.push(V::Int(i32::from_le_bytes(self.take(4)?.try_into().unwrap()) as i64)),
                0x8a => {
                    let n = self.take(1)?[0] as usize;
                    let bytes = self.take(n)?;
                    // Only the value's low 8 bytes matter here (sizes, the legacy magic).
                    let mut v: i64 = 0;
                    for (i, b) in bytes.iter().take(8).enumerate() {
                        v |= (*b as i64) << (8 * i);
                    }
                    stack.push(V::Int(v));
                }
                b'N' => stack.push(V::None),
                0x88 => stack.push(V::Bool),
                0x89 => stack.push(V::Bool),
                b'}' => stack.push(V::Dict),
                b']' => stack.push(V::List(Vec::new())),
                b's' => {
                    pop(&mut stack)?;
                    pop(&mut stack)?;
                }
                b'u' => {
                    pop_mark(&mut stack)?;
                }
                b'a' => {
                    let item = pop(&mut stack)?;
                    if let Some(V::List(l)) = stack.last_mut() {
                        l.push(item);
                    }
                }
                b'e' => {
                    let items = pop_mark(&mut stack)?;
                    if let Some(V::List(l)) = stack.last_mut() {
                        l.extend(items);
                    }
                }
                b'Q' => {
                    let pid = pop(&mut stack)?;
                    stack.push(V::Persistent(Box::new(pid)));
                }
                b'R' => {
                    let args = pop(&mut stack)?;
                    let f = pop(&mut stack)?;
                    stack.push(V::Reduce(Box::new(f), Box::new(args)));
                }
                b'.' => return pop(&mut stack),
                other => bail!("pickle opcode 0x{other:02x} is not one torch.save writes for a bare tensor"),
            }
        }
    }
}

/// What the tensor pickle describes.
struct TensorMeta {
    storage_key: String,
    dtype_size: usize,
    is_f64: bool,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

fn ints(v: &V) -> Option<Vec<usize>> {
    match v {
        V::Tuple(items) => items
            .iter()
            .map(|i| match i {
                V::Int(x) if *x >= 0 => Some(*x as usize),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

fn tensor_meta(root: &V) -> Result<TensorMeta> {
    let V::Reduce(f, args) = root else {
        bail!("the file's root object is not a tensor");
    };
    let (V::Global(name), V::Tuple(args)) = (f.as_ref(), args.as_ref()) else {
        bail!("the file's root object is not a tensor");
    };
    if name != "torch._utils._rebuild_tensor_v2" && name != "torch._utils._rebuild_tensor" {
        bail!("the file's root object is built by {name}, not a plain tensor");
    }
    let [V::Persistent(pid), V::Int(offset), size, stride, ..] = args.as_slice() else {
        bail!("unexpected tensor arguments");
    };
    let V::Tuple(pid) = pid.as_ref() else {
        bail!("unexpected storage id");
    };
    let (storage_type, key) = match pid.as_slice() {
        [V::Str(tag), V::Global(ty), V::Str(key), ..] if tag == "storage" => (ty.clone(), key.clone()),
        _ => bail!("unexpected storage id"),
    };
    let (dtype_size, is_f64) = match storage_type.as_str() {
        "torch.FloatStorage" => (4, false),
        "torch.DoubleStorage" => (8, true),
        other => bail!("memory items stored as {other}; expected FloatStorage or DoubleStorage"),
    };
    let (Some(size), Some(stride)) = (ints(size), ints(stride)) else {
        bail!("unexpected tensor size or stride");
    };
    Ok(TensorMeta {
        storage_key: key,
        dtype_size,
        is_f64,
        offset: *offset as usize,
        size,
        stride,
    })
}

/// Stored zip entries by name (torch writes them uncompressed).
fn zip_entries(b: &[u8]) -> Result<Vec<(String, &[u8])>> {
    let eocd = (0..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])
        .ok_or_else(|| anyhow::anyhow!("zip: no end of central directory"))?;
    let rd16 = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]) as usize;
    let rd32 = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
    let count = rd16(eocd + 10);
    let mut at = rd32(eocd + 16);
    let mut out = Vec::new();
    for _ in 0..count {
        if at + 46 > b.len() || b[at..at + 4] != [0x50, 0x4b, 0x01, 0x02] {
            bail!("zip: bad central directory");
        }
        let method = rd16(at + 10);
        let size = rd32(at + 20);
        let (n, m, k) = (rd16(at + 28), rd16(at + 30), rd16(at + 32));
        let local = rd32(at + 42);
        let name = String::from_utf8_lossy(&b[at + 46..at + 46 + n]).into_owned();
        at += 46 + n + m + k;
        if method != 0 {
            bail!("zip: entry {name} is compressed (method {method})");
        }
        if local + 30 > b.len() {
            bail!("zip: bad local header");
        }
        let start = local + 30 + rd16(local + 26) + rd16(local + 28);
        if start + size > b.len() {
            bail!("zip: entry {name} runs past the end");
        }
        out.push((name, &b[start..start + size]));
    }
    Ok(out)
}

fn gather(meta: &TensorMeta, storage: &[u8]) -> Result<Vec<f32>> {
    let n: usize = meta.size.iter().product();
    let value = |i: usize| -> Result<f32> {
        let at = i * meta.dtype_size;
        let bytes = storage
            .get(at..at + meta.dtype_size)
            .ok_or_else(|| anyhow::anyhow!("tensor runs past its storage"))?;
        Ok(if meta.is_f64 {
            f64::from_le_bytes(bytes.try_into().unwrap()) as f32
        } else {
            f32::from_le_bytes(bytes.try_into().unwrap())
        })
    };
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; meta.size.len()];
    for _ in 0..n {
        let flat = meta.offset + idx.iter().zip(&meta.stride).map(|(i, s)| i * s).sum::<usize>();
        out.push(value(flat)?);
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < meta.size[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(out)
}

fn read(bytes: &[u8]) -> Result<(TensorMeta, Vec<f32>)> {
    if bytes.starts_with(&[0x50, 0x4b, 0x03, 0x04]) {
        let entries = zip_entries(bytes)?;
        let pkl = entries
            .iter()
            .find(|(n, _)| n.ends_with("/data.pkl") || n == "data.pkl")
            .ok_or_else(|| anyhow::anyhow!("zip holds no data.pkl"))?;
        let meta = tensor_meta(&Pickle { b: pkl.1, pos: 0 }.run()?)?;
        let want = format!("data/{}", meta.storage_key);
        let storage = entries
            .iter()
            .find(|(n, _)| n.ends_with(&format!("/{want}")) || *n == want)
            .ok_or_else(|| anyhow::anyhow!("zip holds no storage {want}"))?;
        let values = gather(&meta, storage.1)?;
        return Ok((meta, values));
    }
    let mut p = Pickle { b: bytes, pos: 0 };
    match p.run()? {
        V::Int(m) if m == 0x1950a86a20f9469cfc6c_i128 as i64 => {}
        _ => bail!("neither a zip nor a legacy PyTorch file"),
    }
    p.run()?; // protocol version
    p.run()?; // system info
    let meta = tensor_meta(&p.run()?)?;
    let V::List(keys) = p.run()? else {
        bail!("legacy file: no storage key list");
    };
    for k in keys {
        let V::Str(k) = k else {
            bail!("legacy file: bad storage key");
        };
        let numel = i64::from_le_bytes(p.take(8)?.try_into().unwrap());
        if numel < 0 {
            bail!("legacy file: negative storage size");
        }
        let data = p.take(numel as usize * meta.dtype_size)?;
        if k == meta.storage_key {
            let values = gather(&meta, data)?;
            return Ok((meta, values));
        }
    }
    bail!("legacy file: storage {} not found", meta.storage_key)
}

/// A 2-D tensor saved bare with `torch.save` (zip or legacy), as f32 row-major values.
pub fn read_raw_tensor(path: &Path) -> Result<(Vec<f32>, [usize; 2])> {
    let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: cannot read ({e})", path.display()))?;
    let (meta, values) = read(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    match meta.size.as_slice() {
        [k, d] => Ok((values, [*k, *d])),
        other => bail!(
            "{}: memory items must be a 2-D tensor, found shape {other:?}",
            path.display()
        ),
    }
}
