//! TensorBoard event files, written directly: a TFRecord stream (length, masked CRC-32C of the
//! length, payload, masked CRC-32C of the payload) of `Event` protocol buffers holding scalar
//! summaries. `tensorboard --logdir RUN_DIR` shows the loss components, LR and validation mIoU.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), bitwise with a 256-entry table.
pub fn crc32c(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 == 1 { (c >> 1) ^ 0x82F6_3B78 } else { c >> 1 };
            }
            *e = c;
        }
        t
    });
    !data
        .iter()
        .fold(!0u32, |c, &b| table[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8))
}

/// TFRecord's masked CRC.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn field_bytes(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(((field << 3) | 2) as u64, out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// `Event { wall_time = 1 (double), step = 2 (int64), file_version = 3 | summary = 5 }`.
fn event(wall_time: f64, step: i64, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(0x09); // field 1, 64-bit
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(0x10); // field 2, varint
    varint(step as u64, &mut e);
    body(&mut e);
    e
}

/// `Summary { value = 1: Value { tag = 1 (string), simple_value = 2 (float) } }`.
fn scalars_summary(values: &[(&str, f32)]) -> Vec<u8> {
    let mut s = Vec::new();
    for (tag, v) in values {
        let mut value = Vec::new();
        field_bytes(1, tag.as_bytes(), &mut value);
        value.push(0x15); // field 2, 32-bit
        value.extend_from_slice(&v.to_le_bytes());
        field_bytes(1, &value, &mut s);
    }
    s
}

pub struct EventWriter {
    file: std::fs::File,
    pub path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl EventWriter {
    /// A new event file in `dir` (one per training invocation, as TensorBoard expects).
    pub fn create(dir: &Path) -> Result<Self> {
        let t = now();
        // Two invocations in one process within one second (a stop and a resume) would share
        // a name, and truncating would lose the first one's scalars: never reuse a file.
        let stem = format!("events.out.tfevents.{}.memseg.{}", t as u64, std::process::id());
        let mut n = 0usize;
        let (file, path) = loop {
            let path = dir.join(if n == 0 { stem.clone() } else { format!("{stem}.{n}") });
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(f) => break (f, path),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                Err(e) => return Err(e).with_context(|| format!("{}: cannot create", path.display())),
            }
        };
        let mut w = Self { file, path };
        let header = event(t, 0, |e| field_bytes(3, b"brain.Event:2", e));
        w.record(&header)?;
        Ok(w)
    }

    fn record(&mut self, data: &[u8]) -> Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        let mut buf = Vec::with_capacity(data.len() + 16);
        buf.extend_from_slice(&len);
        buf.extend_from_slice(&masked_crc(&len).to_le_bytes());
        buf.extend_from_slice(data);
        buf.extend_from_slice(&masked_crc(data).to_le_bytes());
        self.file
            .write_all(&buf)
            .with_context(|| format!("{}: write failed", self.path.display()))
    }

    /// Scalars of one step, e.g. `[("loss/total", 1.2), ("lr", 0.01)]`.
    pub fn scalars(&mut self, step: usize, values: &[(&str, f32)]) -> Result<()> {
        let summary = scalars_summary(values);
        let e = event(now(), step as i64, |e| field_bytes(5, &summary, e));
        self.record(&e)
    }

    pub fn flush(&mut self) -> Result<()> {
        self.file.flush().context("flushing the event file")
    }
}

/// Reads back the scalars of an event file as (step, tag, value), checking every CRC.
pub fn read_scalars(path: &Path) -> Result<Vec<(i64, String, f32)>> {
    let data = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut out = Vec::new();
    let mut pos = 0;
    let bad = |what: &str| anyhow::anyhow!("{}: {what}", path.display());
    while pos < data.len() {
        let len_bytes = data.get(pos..pos + 8).ok_or_else(|| bad("truncated record"))?;
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let crc = u32::from_le_bytes(data[pos + 8..pos + 12].try_into().expect("4 bytes"));
        if crc != masked_crc(len_bytes) {
            return Err(bad("length CRC mismatch"));
        }
        let payload = data
            .get(pos + 12..pos + 12 + len)
            .ok_or_else(|| bad("truncated record"))?;
        let crc = u32::from_le_bytes(
            data.get(pos + 12 + len..pos + 16 + len)
                .ok_or_else(|| bad("truncated record"))?
                .try_into()
                .expect("4 bytes"),
        );
        if crc != masked_crc(payload) {
            return Err(bad("payload CRC mismatch"));
        }
        decode_event(payload, &mut out).map_err(|e| bad(&e))?;
        pos += 16 + len;
    }
    Ok(out)
}

fn read_varint(b: &[u8], pos: &mut usize) -> Result<u64, String> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*pos).ok_or("truncated varint")?;
        *pos += 1;
        v |= ((byte & 0x7f) as u64) << shift;
        if byte & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err("varint too long".into())
}

/// (field, wire type, payload) of each field of a message.
fn fields(b: &[u8]) -> Result<Vec<(u64, &[u8])>, String> {
    let mut out = Vec::new();
    let mut pos = 0;
    while pos < b.len() {
        let key = read_varint(b, &mut pos)?;
        let (field, wire) = (key >> 3, key & 7);
        let start = pos;
        match wire {
            0 => {
                read_varint(b, &mut pos)?;
            }
            1 => pos += 8,
            2 => {
                let n = read_varint(b, &mut pos)? as usize;
                out.push((field, b.get(pos..pos + n).ok_or("truncated field")?));
                pos += n;
                continue;
            }
            5 => pos += 4,
            w => return Err(format!("unsupported wire type {w}")),
        }
        out.push((field, b.get(start..pos).ok_or("truncated field")?));
    }
    Ok(out)
}

fn decode_event(b: &[u8], out: &mut Vec<(i64, String, f32)>) -> Result<(), String> {
    let fs = fields(b)?;
    let step = fs
        .iter()
        .find(|(f, _)| *f == 2)
        .map(|(_, v)| read_varint(v, &mut 0))
        .transpose()?
        .unwrap_or(0) as i64;
    for (_, summary) in fs.iter().filter(|(f, _)| *f == 5) {
        for (_, value) in fields(summary)?.iter().filter(|(f, _)| *f == 1) {
            let vf = fields(value)?;
            let tag = vf.iter().find(|(f, _)| *f == 1).ok_or("value without tag")?.1;
            let v = vf.iter().find(|(f, _)| *f == 2).ok_or("value without simple_value")?.1;
            out.push((
                step,
                String::from_utf8_lossy(tag).into_owned(),
                f32::from_le_bytes(v.try_into().map_err(|_| "bad float")?),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_value() {
        // The standard check value of CRC-32C.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn scalars_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(3, &[("loss/total", 1.5), ("lr", 0.01)]).unwrap();
        w.scalars(300, &[("val/miou", 0.25)]).unwrap();
        w.flush().unwrap();
        let got = read_scalars(&w.path).unwrap();
        assert_eq!(
            got,
            vec![
                (3, "loss/total".into(), 1.5),
                (3, "lr".into(), 0.01),
                (300, "val/miou".into(), 0.25)
            ]
        );
        // A flipped byte is caught.
        let mut bytes = std::fs::read(&w.path).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 1;
        std::fs::write(&w.path, bytes).unwrap();
        assert!(read_scalars(&w.path).is_err());
    }

    #[test]
    fn writers_opened_in_one_second_keep_separate_files() {
        // A stop and a resume in one process can open two writers within a second.
        let dir = tempfile::tempdir().unwrap();
        let writers: Vec<EventWriter> = (0..3)
            .map(|i| {
                let mut w = EventWriter::create(dir.path()).unwrap();
                w.scalars(i, &[("loss/total", i as f32)]).unwrap();
                w.flush().unwrap();
                w
            })
            .collect();
        let paths: std::collections::BTreeSet<_> = writers.iter().map(|w| w.path.clone()).collect();
        assert_eq!(paths.len(), 3);
        for (i, w) in writers.iter().enumerate() {
            assert_eq!(
                read_scalars(&w.path).unwrap(),
                vec![(i as i64, "loss/total".into(), i as f32)]
            );
        }
    }
}
