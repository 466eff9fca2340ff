//! OMG CDR, the little-endian flavour ROS 2 puts on the wire (encapsulation `CDR_LE`,
//! header `00 01 00 00`), for the few types our messages use.
//!
//! Layout rules (OMG CDR 1.0 / XCDR1 as Fast-CDR writes it for ROS 2): every primitive is
//! aligned to its own size (up to 8) measured from the first byte after the 4-byte encapsulation
//! header; a string is a `u32` length that counts the terminating NUL, the bytes, then the NUL;
//! a `sequence<T>` is a `u32` element count followed by the elements.

use thiserror::Error;

/// The encapsulation header of little-endian plain CDR (`CDR_LE`).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// What can be wrong with a CDR buffer.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum CdrError {
    #[error("CDR buffer truncated: needed {needed} byte(s) at offset {offset}, the buffer has {len}")]
    Truncated { needed: usize, offset: usize, len: usize },
    #[error("CDR encapsulation header {0:02x?}: only little-endian plain CDR (00 01) is supported")]
    Encapsulation([u8; 2]),
    #[error("CDR string at offset {0} does not end with a NUL byte")]
    StringNotTerminated(usize),
    #[error("CDR string at offset {0} is not UTF-8")]
    StringNotUtf8(usize),
    #[error("{0} trailing byte(s) after the message")]
    Trailing(usize),
}

/// Writes one CDR_LE message, header included.
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::with_capacity(64)
    }
}

impl CdrWriter {
    pub fn with_capacity(bytes: usize) -> Self {
        let mut buf = Vec::with_capacity(bytes + 4);
        buf.extend_from_slice(&CDR_LE_HEADER);
        Self { buf }
    }

    /// Pads with zeros so that the next byte is at a multiple of `n` after the header.
    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// A `sequence<uint8>` (or `sequence<octet>`): count, then the bytes, no padding.
    pub fn bytes(&mut self, data: &[u8]) {
        self.u32(data.len() as u32);
        self.buf.extend_from_slice(data);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Reads one CDR_LE message; every read checks the length first, so a short or corrupt buffer
/// gives an error, never a panic.
pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and positions after it.
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        if data.len() < 4 {
            return Err(CdrError::Truncated {
                needed: 4,
                offset: 0,
                len: data.len(),
            });
        }
        // Bytes 2-3 are options (padding at the end of the message); only the kind matters.
        if data[0..2] != CDR_LE_HEADER[0..2] {
            return Err(CdrError::Encapsulation([data[0], data[1]]));
        }
        Ok(Self { data, pos: 4 })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(end) => {
                let s = &self.data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(CdrError::Truncated {
                needed: n,
                offset: self.pos,
                len: self.data.len(),
            }),
        }
    }

    fn align(&mut self, n: usize) -> Result<(), CdrError> {
        let pad = (n - (self.pos - 4) % n) % n;
        self.take(pad).map(|_| ())
    }

    fn array4(&mut self) -> Result<[u8; 4], CdrError> {
        self.align(4)?;
        let s = self.take(4)?;
        Ok([s[0], s[1], s[2], s[3]])
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1)?[0])
    }

    pub fn u32(&mut self) -> Result<u32, CdrError> {
        self.array4().map(u32::from_le_bytes)
    }

    pub fn i32(&mut self) -> Result<i32, CdrError> {
        self.array4().map(i32::from_le_bytes)
    }

    pub fn f32(&mut self) -> Result<f32, CdrError> {
        self.array4().map(f32::from_le_bytes)
    }

    pub fn string(&mut self) -> Result<String, CdrError> {
        let len = self.u32()? as usize;
        let at = self.pos;
        // A length of 0 is not valid CDR, but some writers use it for "": accept it.
        if len == 0 {
            return Ok(String::new());
        }
        let raw = self.take(len)?;
        let (nul, text) = raw.split_last().expect("len > 0");
        if *nul != 0 {
            return Err(CdrError::StringNotTerminated(at));
        }
        String::from_utf8(text.to_vec()).map_err(|_| CdrError::StringNotUtf8(at))
    }

    /// A `sequence<uint8>` as a borrowed slice of the buffer.
    pub fn bytes(&mut self) -> Result<&'a [u8], CdrError> {
        let len = self.u32()? as usize;
        self.take(len)
    }

    /// Ends reading: at most 3 bytes may follow (the padding to a multiple of 4 that some
    /// writers add and announce in the header's option byte).
    pub fn finish(self) -> Result<(), CdrError> {
        match self.data.len() - self.pos {
            0..=3 => Ok(()),
            n => Err(CdrError::Trailing(n)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_is_relative_to_the_end_of_the_header() {
        let mut w = CdrWriter::default();
        w.u8(7);
        w.u32(0x0102_0304);
        let b = w.finish();
        // header | u8 at payload offset 0 | 3 padding bytes | u32 at payload offset 4
        assert_eq!(b, [0, 1, 0, 0, 7, 0, 0, 0, 4, 3, 2, 1]);
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.u32().unwrap(), 0x0102_0304);
        r.finish().unwrap();
    }

    #[test]
    fn strings_count_their_nul_and_bad_strings_are_errors() {
        let mut w = CdrWriter::default();
        w.string("ab");
        let b = w.finish();
        assert_eq!(b, [0, 1, 0, 0, 3, 0, 0, 0, b'a', b'b', 0]);
        assert_eq!(CdrReader::new(&b).unwrap().string().unwrap(), "ab");
        let mut bad = b.clone();
        bad[10] = b'c';
        assert_eq!(
            CdrReader::new(&bad).unwrap().string(),
            Err(CdrError::StringNotTerminated(8))
        );
        let mut bad = b.clone();
        bad[8] = 0xff;
        assert_eq!(CdrReader::new(&bad).unwrap().string(), Err(CdrError::StringNotUtf8(8)));
    }

    #[test]
    fn a_huge_length_is_a_truncation_error_not_an_allocation() {
        let b = [0, 1, 0, 0, 0xff, 0xff, 0xff, 0xff];
        assert!(matches!(
            CdrReader::new(&b).unwrap().bytes(),
            Err(CdrError::Truncated {
                needed: 0xffff_ffff,
                ..
            })
        ));
        assert!(matches!(
            CdrReader::new(&b).unwrap().string(),
            Err(CdrError::Truncated { .. })
        ));
    }

    #[test]
    fn big_endian_and_short_headers_are_refused() {
        assert_eq!(
            CdrReader::new(&[0, 0, 0, 0]).err(),
            Some(CdrError::Encapsulation([0, 0]))
        );
        assert!(matches!(CdrReader::new(&[0, 1]), Err(CdrError::Truncated { .. })));
    }
}
