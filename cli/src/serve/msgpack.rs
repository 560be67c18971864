//! MessagePack values, read and written with `rmp`'s markers, and the
//! numpy arrays that openpi's `msgpack_numpy` puts in them.
//!
//! The reader is ours (over `rmp`'s marker table) for one reason: every
//! length in a message is a header a client wrote, so none may size an
//! allocation before the bytes behind it are known to be there. A count
//! of elements larger than the bytes left is refused before any is read,
//! and nesting stops at [`MAX_DEPTH`].

use rmp::Marker;

/// A decoded MessagePack value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    Int(i64),
    UInt(u64),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Value>),
    Map(Vec<(Value, Value)>),
}

/// Nesting deeper than this is refused (a request is a map of arrays).
pub const MAX_DEPTH: usize = 16;

impl Value {
    pub fn str(s: impl Into<String>) -> Value {
        Value::Str(s.into())
    }

    /// A map's entry under a string (or openpi's bytes) key.
    pub fn get(&self, key: &str) -> Option<&Value> {
        let Value::Map(m) = self else { return None };
        m.iter().find(|(k, _)| k.key() == Some(key)).map(|(_, v)| v)
    }

    /// A key as text: msgpack_numpy writes its own keys as bytes.
    fn key(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        self.key()
    }

    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::UInt(u) => Some(u),
            Value::Int(i) => u64::try_from(i).ok(),
            _ => None,
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::F64(f) => Some(f),
            Value::UInt(u) => Some(u as f64),
            Value::Int(i) => Some(i as f64),
            _ => None,
        }
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else {
            return Err(format!(
                "truncated message: {n} bytes wanted at byte {}, {} left",
                self.at,
                self.bytes.len() - self.at
            ));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn len(&mut self, bytes: usize) -> Result<usize, String> {
        let n = match bytes {
            1 => u8::from_be_bytes(self.be()?) as usize,
            2 => u16::from_be_bytes(self.be()?) as usize,
            _ => u32::from_be_bytes(self.be()?) as usize,
        };
        Ok(n)
    }

    /// `n` elements of at least `each` bytes must fit in what is left.
    fn count(&self, n: usize, each: usize) -> Result<usize, String> {
        let left = self.bytes.len() - self.at;
        if n.saturating_mul(each) > left {
            return Err(format!(
                "a header at byte {} declares {n} elements, but only {left} bytes are left",
                self.at
            ));
        }
        Ok(n)
    }

    fn text(&mut self, n: usize) -> Result<Value, String> {
        let s = self.take(n)?;
        std::str::from_utf8(s)
            .map(|s| Value::Str(s.to_owned()))
            .map_err(|_| format!("a string before byte {} is not UTF-8", self.at))
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value, String> {
        let n = self.count(n, 1)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            out.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(out))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, String> {
        let n = self.count(n, 2)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let v = self.value(depth + 1)?;
            out.push((k, v));
        }
        Ok(Value::Map(out))
    }

    fn value(&mut self, depth: usize) -> Result<Value, String> {
        if depth > MAX_DEPTH {
            return Err(format!("nested deeper than {MAX_DEPTH} levels"));
        }
        let m = Marker::from_u8(self.be::<1>()?[0]);
        Ok(match m {
            Marker::Null => Value::Nil,
            Marker::True => Value::Bool(true),
            Marker::False => Value::Bool(false),
            Marker::FixPos(v) => Value::UInt(v as u64),
            Marker::FixNeg(v) => Value::Int(v as i64),
            Marker::U8 => Value::UInt(u8::from_be_bytes(self.be()?) as u64),
            Marker::U16 => Value::UInt(u16::from_be_bytes(self.be()?) as u64),
            Marker::U32 => Value::UInt(u32::from_be_bytes(self.be()?) as u64),
            Marker::U64 => Value::UInt(u64::from_be_bytes(self.be()?)),
            Marker::I8 => Value::Int(i8::from_be_bytes(self.be()?) as i64),
            Marker::I16 => Value::Int(i16::from_be_bytes(self.be()?) as i64),
            Marker::I32 => Value::Int(i32::from_be_bytes(self.be()?) as i64),
            Marker::I64 => Value::Int(i64::from_be_bytes(self.be()?)),
            Marker::F32 => Value::F64(f32::from_be_bytes(self.be()?) as f64),
            Marker::F64 => Value::F64(f64::from_be_bytes(self.be()?)),
            Marker::FixStr(n) => self.text(n as usize)?,
            Marker::Str8 => {
                let n = self.len(1)?;
                self.text(n)?
            }
            Marker::Str16 => {
                let n = self.len(2)?;
                self.text(n)?
            }
            Marker::Str32 => {
                let n = self.len(4)?;
                self.text(n)?
            }
            Marker::Bin8 | Marker::Bin16 | Marker::Bin32 => {
                let n = self.len(match m {
                    Marker::Bin8 => 1,
                    Marker::Bin16 => 2,
                    _ => 4,
                })?;
                Value::Bin(self.take(n)?.to_vec())
            }
            Marker::FixArray(n) => self.array(n as usize, depth)?,
            Marker::Array16 => {
                let n = self.len(2)?;
                self.array(n, depth)?
            }
            Marker::Array32 => {
                let n = self.len(4)?;
                self.array(n, depth)?
            }
            Marker::FixMap(n) => self.map(n as usize, depth)?,
            Marker::Map16 => {
                let n = self.len(2)?;
                self.map(n, depth)?
            }
            Marker::Map32 => {
                let n = self.len(4)?;
                self.map(n, depth)?
            }
            other => {
                return Err(format!(
                    "unsupported msgpack type {other:?} before byte {}",
                    self.at
                ));
            }
        })
    }
}

/// Decodes one message; bytes after its value are an error.
pub fn decode(bytes: &[u8]) -> Result<Value, String> {
    let mut r = Reader { bytes, at: 0 };
    let v = r.value(0).map_err(|e| format!("malformed msgpack: {e}"))?;
    if r.at != bytes.len() {
        return Err(format!(
            "malformed msgpack: {} bytes after the message's end",
            bytes.len() - r.at
        ));
    }
    Ok(v)
}

/// Encodes a value (writes to a `Vec` cannot fail).
pub fn encode(v: &Value, out: &mut Vec<u8>) {
    use rmp::encode as e;
    // Writes to a Vec do not fail; the results only carry rmp's error types.
    match v {
        Value::Nil => drop(e::write_nil(out)),
        Value::Bool(b) => drop(e::write_bool(out, *b)),
        Value::Int(i) => drop(e::write_sint(out, *i)),
        Value::UInt(u) => drop(e::write_uint(out, *u)),
        Value::F64(f) => drop(e::write_f64(out, *f)),
        Value::Str(s) => drop(e::write_str(out, s)),
        Value::Bin(b) => drop(e::write_bin(out, b)),
        Value::Array(a) => {
            drop(e::write_array_len(out, a.len() as u32));
            for x in a {
                encode(x, out);
            }
        }
        Value::Map(m) => {
            drop(e::write_map_len(out, m.len() as u32));
            for (k, x) in m {
                encode(k, out);
                encode(x, out);
            }
        }
    }
}

pub fn to_bytes(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    encode(v, &mut out);
    out
}

/// A numpy array as openpi's `msgpack_numpy` sends it: a map with
/// `__ndarray__`, `data` (C order), `dtype` (numpy's `dtype.str`, as
/// `<f4`) and `shape`.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    /// The array under a map's `__ndarray__` marker; `None` if `v` is
    /// not one, an error if it is one and does not add up.
    pub fn from_value(v: &Value) -> Option<Result<NdArray, String>> {
        v.get("__ndarray__")?;
        Some((|| {
            let dtype = v
                .get("dtype")
                .and_then(Value::as_str)
                .ok_or("an array without a dtype")?;
            let data = match v.get("data") {
                Some(Value::Bin(b)) => b.clone(),
                _ => return Err("an array without its data bytes".to_owned()),
            };
            let shape: Vec<usize> = match v.get("shape") {
                Some(Value::Array(a)) => a
                    .iter()
                    .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
                    .collect::<Option<_>>()
                    .ok_or("an array's shape holds a negative or non-integer size")?,
                _ => return Err("an array without a shape".to_owned()),
            };
            let item = itemsize(dtype).ok_or_else(|| format!("unsupported dtype {dtype}"))?;
            let n = shape
                .iter()
                .try_fold(1usize, |a, &d| a.checked_mul(d))
                .and_then(|n| n.checked_mul(item));
            if n != Some(data.len()) {
                return Err(format!(
                    "an array of shape {shape:?} and dtype {dtype} holds {} bytes",
                    data.len()
                ));
            }
            Ok(NdArray {
                dtype: dtype.to_owned(),
                shape,
                data,
            })
        })())
    }

    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(self.data.clone())),
            (Value::Bin(b"dtype".to_vec()), Value::str(self.dtype.clone())),
            (
                Value::Bin(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&d| Value::UInt(d as u64)).collect()),
            ),
        ])
    }

    /// Every element as f64 (little-endian float or integer dtypes).
    pub fn to_f64(&self) -> Result<Vec<f64>, String> {
        let item = itemsize(&self.dtype).ok_or_else(|| format!("unsupported dtype {}", self.dtype))?;
        let conv: fn(&[u8]) -> f64 = match self.dtype.as_str() {
            "<f4" => |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "<f8" => |b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
            "|u1" | "<u1" => |b| b[0] as f64,
            "<u2" => |b| u16::from_le_bytes([b[0], b[1]]) as f64,
            "<u4" => |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "<i4" => |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "<i8" => |b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64,
            d => return Err(format!("unsupported dtype {d}")),
        };
        Ok(self.data.chunks_exact(item).map(conv).collect())
    }

    pub fn from_f32(shape: Vec<usize>, v: &[f32]) -> NdArray {
        NdArray {
            dtype: "<f4".into(),
            shape,
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    pub fn from_f64(shape: Vec<usize>, v: &[f64]) -> NdArray {
        NdArray {
            dtype: "<f8".into(),
            shape,
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

fn itemsize(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "|u1" | "<u1" => 1,
        "<u2" => 2,
        "<f4" | "<i4" | "<u4" => 4,
        "<f8" | "<i8" => 8,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_value_round_trips() {
        let v = Value::Map(vec![
            (Value::str("task"), Value::str("mug-on-plate")),
            (Value::str("step"), Value::UInt(1)),
            (Value::str("neg"), Value::Int(-70000)),
            (Value::str("x"), Value::F64(0.25)),
            (
                Value::str("pts"),
                NdArray::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).to_value(),
            ),
            (Value::str("none"), Value::Nil),
        ]);
        let back = decode(&to_bytes(&v)).unwrap();
        assert_eq!(back, v);
        let a = NdArray::from_value(back.get("pts").unwrap()).unwrap().unwrap();
        assert_eq!(a.to_f64().unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn a_header_larger_than_the_message_is_refused_before_allocating() {
        // array32 declaring 4 billion elements, then nothing.
        let e = decode(&[0xdd, 0xff, 0xff, 0xff, 0xff]).unwrap_err();
        assert!(e.contains("declares 4294967295 elements"), "{e}");
        // bin32 declaring 4 GB.
        assert!(
            decode(&[0xc6, 0xff, 0xff, 0xff, 0xff, 0])
                .unwrap_err()
                .contains("truncated")
        );
        // A message nested past the limit.
        let deep = vec![0x91u8; MAX_DEPTH + 2];
        assert!(decode(&deep).unwrap_err().contains("nested"));
        // Trailing bytes.
        assert!(decode(&[0xc0, 0xc0]).unwrap_err().contains("after the message"));
    }

    #[test]
    fn an_array_whose_bytes_do_not_match_its_shape_is_an_error() {
        let mut a = NdArray::from_f32(vec![2, 3], &[0.0; 6]).to_value();
        if let Value::Map(m) = &mut a {
            m[3].1 = Value::Array(vec![Value::UInt(3), Value::UInt(3)]);
        }
        let e = NdArray::from_value(&a).unwrap().unwrap_err();
        assert!(e.contains("shape [3, 3]"), "{e}");
    }
}
