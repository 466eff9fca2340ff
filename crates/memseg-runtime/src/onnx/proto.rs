//! The protobuf wire format, as much of it as an ONNX file needs: varints, length-delimited
//! fields (strings, bytes, nested messages) and packed repeated int64. Field numbers are ONNX's
//! (onnx/onnx.proto3); writing them by hand keeps the exporter free of a protobuf toolchain.

#[derive(Default, Clone, Debug)]
pub struct Message(pub Vec<u8>);

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

impl Message {
    pub fn new() -> Self {
        Self::default()
    }

    fn key(&mut self, field: u32, wire_type: u8) {
        varint(((field as u64) << 3) | wire_type as u64, &mut self.0);
    }

    /// An int32/int64/enum field (negative values take ten bytes, as protobuf specifies).
    pub fn int(mut self, field: u32, v: i64) -> Self {
        self.key(field, 0);
        varint(v as u64, &mut self.0);
        self
    }

    pub fn bytes(mut self, field: u32, b: &[u8]) -> Self {
        self.key(field, 2);
        varint(b.len() as u64, &mut self.0);
        self.0.extend_from_slice(b);
        self
    }

    pub fn string(self, field: u32, s: &str) -> Self {
        self.bytes(field, s.as_bytes())
    }

    pub fn message(self, field: u32, m: &Message) -> Self {
        self.bytes(field, &m.0)
    }

    pub fn packed_ints(self, field: u32, vs: &[i64]) -> Self {
        let mut body = Vec::with_capacity(vs.len() * 2);
        for &v in vs {
            varint(v as u64, &mut body);
        }
        self.bytes(field, &body)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encodings_match_the_protobuf_spec() {
        // The spec's own examples: field 1 = 150 is 08 96 01; field 2 = "testing" is 12 07 ...
        assert_eq!(Message::new().int(1, 150).0, [0x08, 0x96, 0x01]);
        assert_eq!(
            Message::new().string(2, "testing").0,
            [0x12, 0x07, b't', b'e', b's', b't', b'i', b'n', b'g']
        );
        // Packed repeated: field 4 = [3, 270, 86942] is 22 06 03 8E 02 9E A7 05.
        assert_eq!(
            Message::new().packed_ints(4, &[3, 270, 86942]).0,
            [0x22, 0x06, 0x03, 0x8E, 0x02, 0x9E, 0xA7, 0x05]
        );
        // -1 as int64 is ten bytes.
        assert_eq!(Message::new().int(1, -1).0.len(), 11);
    }
}
