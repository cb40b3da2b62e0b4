//! Plain little-endian CDR (XCDR1, the encoding ROS 2 uses for `cdr` channels).
//!
//! Alignment is relative to the byte after the 4-byte encapsulation header, as in
//! every ROS 2 middleware.

use thiserror::Error;

/// CDR_LE encapsulation: representation id 0x0001, options 0.
const ENCAPSULATION_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

#[derive(Debug, Error, PartialEq)]
pub enum CdrError {
    #[error("message is shorter than its CDR encapsulation header")]
    NoHeader,
    #[error("unsupported CDR encapsulation {0:02x?} (only little-endian plain CDR is written here)")]
    Encapsulation([u8; 4]),
    #[error("message ends early: needed {needed} bytes at offset {offset}, {left} left")]
    Truncated { offset: usize, needed: usize, left: usize },
    #[error("string at offset {0} is not NUL-terminated UTF-8")]
    BadString(usize),
    #[error("{0} trailing bytes after the last field")]
    Trailing(usize),
}

/// Serialises one message.
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    pub fn with_capacity(n: usize) -> CdrWriter {
        let mut buf = Vec::with_capacity(n + 4);
        buf.extend_from_slice(&ENCAPSULATION_LE);
        CdrWriter { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn u16(&mut self, v: u16) {
        self.align(2);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub fn string_seq(&mut self, items: &[&str]) {
        self.u32(items.len() as u32);
        for s in items {
            self.string(s);
        }
    }

    pub fn u32_seq(&mut self, items: &[u32]) {
        self.u32(items.len() as u32);
        for &v in items {
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
    }

    /// A sequence of `count` primitives of `elem_size` bytes, given as little-endian bytes.
    pub fn primitive_seq(&mut self, elem_size: usize, bytes: &[u8]) {
        debug_assert_eq!(bytes.len() % elem_size, 0);
        self.u32((bytes.len() / elem_size) as u32);
        if !bytes.is_empty() {
            self.align(elem_size);
        }
        self.buf.extend_from_slice(bytes);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Deserialises one message, borrowing from it.
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    pub fn new(msg: &'a [u8]) -> Result<CdrReader<'a>, CdrError> {
        let head: [u8; 4] = msg.get(..4).ok_or(CdrError::NoHeader)?.try_into().map_err(|_| CdrError::NoHeader)?;
        if head[..2] != ENCAPSULATION_LE[..2] {
            return Err(CdrError::Encapsulation(head));
        }
        Ok(CdrReader { buf: &msg[4..], pos: 0 })
    }

    fn align(&mut self, n: usize) {
        self.pos += (n - self.pos % n) % n;
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let left = self.buf.len().saturating_sub(self.pos);
        if n > left {
            return Err(CdrError::Truncated { offset: self.pos + 4, needed: n, left });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1)?[0])
    }

    pub fn u16(&mut self) -> Result<u16, CdrError> {
        self.align(2);
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    pub fn u32(&mut self) -> Result<u32, CdrError> {
        self.align(4);
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(self.u32()? as i32)
    }

    pub fn string(&mut self) -> Result<&'a str, CdrError> {
        let n = self.u32()? as usize;
        let at = self.pos + 4;
        let b = self.take(n)?;
        match b.split_last() {
            Some((0, s)) => std::str::from_utf8(s).map_err(|_| CdrError::BadString(at)),
            _ => Err(CdrError::BadString(at)),
        }
    }

    pub fn string_seq(&mut self) -> Result<Vec<&'a str>, CdrError> {
        let n = self.u32()? as usize;
        (0..n).map(|_| self.string()).collect()
    }

    pub fn u32_seq(&mut self) -> Result<Vec<u32>, CdrError> {
        let n = self.u32()? as usize;
        let b = self.take(n.saturating_mul(4))?;
        Ok(b.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    /// A sequence of primitives of `elem_size` bytes, returned as its raw bytes.
    pub fn primitive_seq(&mut self, elem_size: usize) -> Result<&'a [u8], CdrError> {
        let n = self.u32()? as usize;
        if n > 0 {
            self.align(elem_size);
        }
        self.take(n.saturating_mul(elem_size))
    }

    /// Fails unless every byte was consumed (up to CDR's final padding to 4).
    pub fn finish(self) -> Result<(), CdrError> {
        let left = self.buf.len().saturating_sub(self.pos);
        if left >= 4 {
            return Err(CdrError::Trailing(left));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_alignment() {
        let mut w = CdrWriter::with_capacity(64);
        w.u8(7);
        w.string("abc");
        let f: Vec<u8> = [1.5f64, -2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        w.primitive_seq(8, &f);
        w.u32_seq(&[128, 3]);
        let msg = w.finish();
        // u8 at 0, pad to 4, len 4 at 4, "abc\0" at 8, count at 12, pad to 16, data at 16
        assert_eq!(&msg[4 + 16..4 + 24], &1.5f64.to_le_bytes());
        let mut r = CdrReader::new(&msg).expect("header");
        assert_eq!(r.u8(), Ok(7));
        assert_eq!(r.string(), Ok("abc"));
        assert_eq!(r.primitive_seq(8), Ok(&f[..]));
        assert_eq!(r.u32_seq(), Ok(vec![128, 3]));
        assert_eq!(r.finish(), Ok(()));
    }

    #[test]
    fn u16_is_aligned_to_2() {
        let mut w = CdrWriter::with_capacity(8);
        w.u8(1);
        w.u16(0xbeef);
        w.u32(7);
        let msg = w.finish();
        assert_eq!(&msg[4..12], &[1, 0, 0xef, 0xbe, 7, 0, 0, 0]);
        let mut r = CdrReader::new(&msg).expect("header");
        assert_eq!((r.u8(), r.u16(), r.u32()), (Ok(1), Ok(0xbeef), Ok(7)));
    }

    #[test]
    fn truncated_message_is_an_error() {
        let mut w = CdrWriter::with_capacity(8);
        w.string("hello");
        let msg = w.finish();
        let mut r = CdrReader::new(&msg[..msg.len() - 2]).expect("header");
        assert!(matches!(r.string(), Err(CdrError::Truncated { .. })));
        assert_eq!(CdrReader::new(&[0, 0]).err(), Some(CdrError::NoHeader));
    }
}
