//! Reading ROS 2 CDR payloads (XCDR1, little- or big-endian), the encoding
//! of every message in a `ros2 bag record` MCAP.

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CdrError {
    #[error("payload ends early: needed {need} bytes at offset {at}, have {have}")]
    Truncated { at: usize, need: usize, have: usize },
    #[error("unknown CDR representation 0x{0:04x} (expected CDR_LE 0x0001 or CDR_BE 0x0000)")]
    Representation(u16),
    #[error("string is not UTF-8 or not NUL-terminated")]
    BadString,
    #[error("sequence of {0} elements is longer than the payload")]
    BadLength(usize),
}

/// A cursor over one payload; alignment is relative to the byte after the
/// 4-byte encapsulation header.
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    pub fn new(payload: &'a [u8]) -> Result<Self, CdrError> {
        if payload.len() < 4 {
            return Err(CdrError::Truncated {
                at: 0,
                need: 4,
                have: payload.len(),
            });
        }
        let rep = u16::from_be_bytes([payload[0], payload[1]]);
        let little = match rep {
            0x0001 | 0x0003 => true,
            0x0000 | 0x0002 => false,
            r => return Err(CdrError::Representation(r)),
        };
        Ok(Self {
            buf: &payload[4..],
            pos: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, align: usize) -> Result<&'a [u8], CdrError> {
        let start = self.pos.div_ceil(align) * align;
        let end = start + n;
        if end > self.buf.len() {
            return Err(CdrError::Truncated {
                at: start + 4,
                need: n,
                have: self.buf.len().saturating_sub(start),
            });
        }
        self.pos = end;
        Ok(&self.buf[start..end])
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1, 1)?[0])
    }

    pub fn u16(&mut self) -> Result<u16, CdrError> {
        let b: [u8; 2] = self.take(2, 2)?.try_into().expect("2 bytes");
        Ok(if self.little {
            u16::from_le_bytes(b)
        } else {
            u16::from_be_bytes(b)
        })
    }

    pub fn u32(&mut self) -> Result<u32, CdrError> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().expect("4 bytes");
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(self.u32()? as i32)
    }

    pub fn f32(&mut self) -> Result<f32, CdrError> {
        Ok(f32::from_bits(self.u32()?))
    }

    pub fn f64(&mut self) -> Result<f64, CdrError> {
        let b: [u8; 8] = self.take(8, 8)?.try_into().expect("8 bytes");
        Ok(f64::from_bits(if self.little {
            u64::from_le_bytes(b)
        } else {
            u64::from_be_bytes(b)
        }))
    }

    fn len(&mut self, elem: usize) -> Result<usize, CdrError> {
        let n = self.u32()? as usize;
        if n.saturating_mul(elem) > self.buf.len().saturating_sub(self.pos) {
            return Err(CdrError::BadLength(n));
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Result<String, CdrError> {
        let n = self.len(1)?;
        if n == 0 {
            return Ok(String::new());
        }
        let b = self.take(n, 1)?;
        let (text, nul) = b.split_at(n - 1);
        if nul != [0] {
            return Err(CdrError::BadString);
        }
        String::from_utf8(text.to_vec()).map_err(|_| CdrError::BadString)
    }

    /// A `uint8[]`, borrowed from the payload (image data is never copied).
    pub fn bytes(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.len(1)?;
        self.take(n, 1)
    }

    pub fn f64_seq(&mut self) -> Result<Vec<f64>, CdrError> {
        let n = self.len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn f64_array<const N: usize>(&mut self) -> Result<[f64; N], CdrError> {
        let mut a = [0.0; N];
        for v in &mut a {
            *v = self.f64()?;
        }
        Ok(a)
    }

    pub fn strings(&mut self) -> Result<Vec<String>, CdrError> {
        let n = self.len(4)?;
        (0..n).map(|_| self.string()).collect()
    }

    /// Number of elements of a sequence of structs (each at least `min` bytes).
    pub fn count(&mut self, min: usize) -> Result<usize, CdrError> {
        self.len(min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_what_the_writer_wrote() {
        let mut w = mp_datasets_free_writer();
        w.extend_from_slice(&[1]); // u8 at 0
        w.extend_from_slice(&[0, 0, 0]); // pad to 4
        w.extend_from_slice(&7u32.to_le_bytes()); // u32 at 4
        w.extend_from_slice(&[0; 0]);
        w.extend_from_slice(&2.5f64.to_le_bytes()); // f64 at 8
        w.extend_from_slice(&3u32.to_le_bytes());
        w.extend_from_slice(b"ab\0");
        let mut r = CdrReader::new(&w).unwrap();
        assert_eq!(r.u8().unwrap(), 1);
        assert_eq!(r.u32().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 2.5);
        assert_eq!(r.string().unwrap(), "ab");
        assert!(matches!(r.u32(), Err(CdrError::Truncated { .. })));
    }

    fn mp_datasets_free_writer() -> Vec<u8> {
        vec![0, 1, 0, 0]
    }

    #[test]
    fn rejects_garbage_without_panicking() {
        assert!(CdrReader::new(&[0, 1]).is_err());
        assert_eq!(
            CdrReader::new(&[0x12, 0x34, 0, 0]).err(),
            Some(CdrError::Representation(0x1234))
        );
        // A sequence claiming 4 billion elements.
        let mut b = vec![0, 1, 0, 0];
        b.extend_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(
            CdrReader::new(&b).unwrap().bytes().err(),
            Some(CdrError::BadLength(u32::MAX as usize))
        );
    }
}
