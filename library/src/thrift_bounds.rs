//! The sizes a Parquet file states, checked against the bytes it has,
//! before the parquet crate reads it.
//!
//! A Parquet file's footer and page headers are Thrift (compact protocol).
//! The parquet crate sizes a `Vec` from a list's stated count before
//! reading its elements: fuzzing found a 5.6 KB footer whose schema list
//! claims 1.7 billion elements, a 175 GB allocation that aborts the
//! process (an abort, which no `catch_unwind` contains). Its skip of
//! unknown fields also walks a list of booleans element by element without
//! consuming bytes, so a few kilobytes claiming billions of them take
//! seconds. So the structures are walked here first: every count and length
//! checked against the bytes left, nesting bounded, nothing allocated, in
//! time linear in the bytes. A file that passes is one whose every stated
//! size is backed by bytes; whatever else is wrong with it is left to the
//! crate, which reports it as an error.

use parquet::file::metadata::ParquetMetaData;

/// Nesting depth of Thrift structures and lists accepted. Parquet's own
/// footer nests about eight deep; the crate skips unknown fields to 64.
const MAX_DEPTH: u32 = 64;

/// The largest page a library or predictions file may hold once
/// decompressed: the decoder allocates a page's stated size up front.
pub(crate) const MAX_PAGE: i64 = 1 << 30;

/// Why a file's stated sizes cannot be right.
#[derive(Debug, PartialEq)]
pub(crate) struct Damage(pub String);

fn damage<T>(what: impl Into<String>) -> Result<T, Damage> {
    Err(Damage(what.into()))
}

// The compact protocol's type codes.
const BOOL_TRUE: u8 = 1;
const BOOL_FALSE: u8 = 2;
const BYTE: u8 = 3;
const I16: u8 = 4;
const I32: u8 = 5;
const I64: u8 = 6;
const DOUBLE: u8 = 7;
const BINARY: u8 = 8;
const LIST: u8 = 9;
const SET: u8 = 10;
const MAP: u8 = 11;
const STRUCT: u8 = 12;

/// Fewest bytes one element of a list of `ty` takes (a boolean in a list
/// is a byte; everything else at least a byte, a double eight).
fn min_size(ty: u8) -> Result<u64, Damage> {
    match ty {
        BOOL_TRUE | BOOL_FALSE | BYTE | I16 | I32 | I64 | BINARY | LIST | SET | MAP | STRUCT => Ok(1),
        DOUBLE => Ok(8),
        _ => damage(format!("unknown Thrift type {ty}")),
    }
}

/// A cursor over Thrift bytes that reads nothing it does not have.
struct Walk<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Walk<'_> {
    fn left(&self) -> u64 {
        (self.bytes.len() - self.pos) as u64
    }

    fn byte(&mut self) -> Result<u8, Damage> {
        let b = *self
            .bytes
            .get(self.pos)
            .ok_or_else(|| Damage("a Thrift structure runs past its end".into()))?;
        self.pos += 1;
        Ok(b)
    }

    fn take(&mut self, n: u64) -> Result<(), Damage> {
        if n > self.left() {
            return damage(format!(
                "a Thrift value states {n} bytes where {} are left",
                self.left()
            ));
        }
        self.pos += n as usize;
        Ok(())
    }

    fn varint(&mut self) -> Result<u64, Damage> {
        let mut value = 0u64;
        for shift in (0..64).step_by(7) {
            let b = self.byte()?;
            value |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(value);
            }
        }
        damage("a Thrift varint longer than ten bytes")
    }

    fn zigzag(&mut self) -> Result<i64, Damage> {
        let v = self.varint()?;
        Ok((v >> 1) as i64 ^ -((v & 1) as i64))
    }

    /// A count of elements of `min` bytes each, checked against the bytes left.
    fn count(&mut self, n: u64, min: u64) -> Result<u64, Damage> {
        if n.saturating_mul(min) > self.left() {
            return damage(format!(
                "a Thrift list claims {n} elements in {} bytes",
                self.left()
            ));
        }
        Ok(n)
    }

    /// Skips one value of type `ty` as a struct field.
    fn skip(&mut self, ty: u8, depth: u32) -> Result<(), Damage> {
        if depth > MAX_DEPTH {
            return damage(format!("Thrift structures nested more than {MAX_DEPTH} deep"));
        }
        match ty {
            BOOL_TRUE | BOOL_FALSE => Ok(()),
            BYTE => self.take(1),
            I16 | I32 | I64 => self.varint().map(drop),
            DOUBLE => self.take(8),
            BINARY => {
                let n = self.varint()?;
                self.take(n)
            }
            LIST | SET => {
                let header = self.byte()?;
                let element = header & 0x0f;
                let n = match header >> 4 {
                    15 => self.varint()?,
                    n => u64::from(n),
                };
                let n = self.count(n, min_size(element)?)?;
                for _ in 0..n {
                    self.element(element, depth + 1)?;
                }
                Ok(())
            }
            MAP => {
                let n = self.varint()?;
                if n == 0 {
                    return Ok(());
                }
                let types = self.byte()?;
                let (key, value) = (types >> 4, types & 0x0f);
                let n = self.count(n, min_size(key)? + min_size(value)?)?;
                for _ in 0..n {
                    self.element(key, depth + 1)?;
                    self.element(value, depth + 1)?;
                }
                Ok(())
            }
            STRUCT => self.fields(depth + 1, |_, _, _| Ok(false)),
            _ => damage(format!("unknown Thrift type {ty}")),
        }
    }

    /// Skips one element of a list, set or map, where a boolean is a byte.
    fn element(&mut self, ty: u8, depth: u32) -> Result<(), Damage> {
        match ty {
            BOOL_TRUE | BOOL_FALSE => self.take(1),
            _ => self.skip(ty, depth),
        }
    }

    /// Walks a struct's fields to its stop byte. `visit(id, type, walk)`
    /// may read a field itself (returning true); other fields are skipped.
    fn fields(
        &mut self,
        depth: u32,
        mut visit: impl FnMut(i16, u8, &mut Self) -> Result<bool, Damage>,
    ) -> Result<(), Damage> {
        let mut last = 0i16;
        loop {
            let header = self.byte()?;
            if header == 0 {
                return Ok(());
            }
            let ty = header & 0x0f;
            let id = match header >> 4 {
                0 => self.zigzag()? as i16,
                delta => last.wrapping_add(i16::from(delta)),
            };
            if !visit(id, ty, self)? {
                self.skip(ty, depth)?;
            }
            last = id;
        }
    }
}

/// Checks the footer of the Parquet file `bytes`: every list count and
/// byte length backed by bytes. A file too short to have a footer, or one
/// whose footer length does not fit, is left to the crate to refuse.
pub(crate) fn check_footer(bytes: &[u8]) -> Result<(), Damage> {
    let Some(tail) = bytes.len().checked_sub(8).map(|at| &bytes[at..]) else {
        return Ok(());
    };
    if &tail[4..] != b"PAR1" {
        return Ok(());
    }
    let stated = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]) as usize;
    let Some(start) = (bytes.len() - 8).checked_sub(stated) else {
        return Ok(());
    };
    let mut walk = Walk {
        bytes: &bytes[start..bytes.len() - 8],
        pos: 0,
    };
    walk.skip(STRUCT, 0)
        .map_err(|Damage(why)| Damage(format!("damaged footer: {why}")))
}

/// Checks every page header of every column chunk `meta` lists: each
/// header's counts backed by bytes, each page inside its chunk, and no
/// page claiming more than [`MAX_PAGE`] decompressed.
pub(crate) fn check_pages(bytes: &[u8], meta: &ParquetMetaData) -> Result<(), Damage> {
    for (g, group) in meta.row_groups().iter().enumerate() {
        for (c, column) in group.columns().iter().enumerate() {
            // `byte_range()`'s reading, without its assertion (a panic) on
            // negative values.
            let start = column
                .dictionary_page_offset()
                .unwrap_or(column.data_page_offset());
            let len = column.compressed_size();
            let (Ok(start), Ok(len)) = (u64::try_from(start), u64::try_from(len)) else {
                return damage(format!(
                    "column {c} of row group {g} states a negative offset ({start}) or size ({len})"
                ));
            };
            let end = start
                .checked_add(len)
                .filter(|&end| end <= bytes.len() as u64)
                .ok_or_else(|| {
                    Damage(format!(
                        "column {c} of row group {g} states bytes {start}..+{len}, past the end of the file"
                    ))
                })?;
            check_chunk(&bytes[start as usize..end as usize])
                .map_err(|Damage(why)| Damage(format!("column {c} of row group {g}: {why}")))?;
        }
    }
    Ok(())
}

/// Walks the pages of one column chunk, header by header.
fn check_chunk(chunk: &[u8]) -> Result<(), Damage> {
    let mut walk = Walk { bytes: chunk, pos: 0 };
    while walk.left() > 0 {
        let (mut uncompressed, mut compressed) = (None, None);
        walk.fields(1, |id, ty, w| {
            Ok(match (id, ty) {
                (2, I32) => {
                    uncompressed = Some(w.zigzag()?);
                    true
                }
                (3, I32) => {
                    compressed = Some(w.zigzag()?);
                    true
                }
                _ => false,
            })
        })
        .map_err(|Damage(why)| Damage(format!("damaged page header: {why}")))?;
        let (Some(uncompressed), Some(compressed)) = (uncompressed, compressed) else {
            return damage("a page header without its sizes");
        };
        if !(0..=MAX_PAGE).contains(&uncompressed) || compressed < 0 {
            return damage(format!(
                "a page claims {uncompressed} bytes ({compressed} compressed)"
            ));
        }
        walk.take(compressed as u64)
            .map_err(|_| Damage(format!("a page of {compressed} bytes runs past its column chunk")))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walk(bytes: &[u8]) -> Result<(), Damage> {
        let mut w = Walk { bytes, pos: 0 };
        w.skip(STRUCT, 0)?;
        if w.left() != 0 {
            return damage("bytes left over");
        }
        Ok(())
    }

    #[test]
    fn a_list_claiming_more_elements_than_bytes_is_damage() {
        // Field 1, a list of structs with the count in a varint: 1.7e9.
        let mut bytes = vec![0x19, 0xfc];
        let mut n = 1_700_000_000u64;
        while n >= 0x80 {
            bytes.push((n as u8) | 0x80);
            n >>= 7;
        }
        bytes.push(n as u8);
        bytes.extend([0u8; 64]);
        let err = walk(&bytes).unwrap_err();
        assert!(err.0.contains("1700000000 elements"), "{err:?}");
    }

    #[test]
    fn booleans_in_a_list_take_a_byte_each() {
        // Field 1: a list of 3 booleans with 3 bytes, then the stop byte.
        assert_eq!(walk(&[0x19, 0x31, 1, 2, 1, 0]), Ok(()));
        // The same list claiming 14 booleans in the 4 bytes left.
        assert!(walk(&[0x19, 0xe1, 1, 2, 1, 0]).is_err());
    }

    #[test]
    fn well_formed_values_of_every_type_walk_to_their_end() {
        let bytes = [
            0x11, // field 1, bool true
            0x13, 7, // field 2, byte
            0x14, 0x80, 0x01, // field 3, i16 (two-byte varint)
            0x17, 0, 0, 0, 0, 0, 0, 0xf0, 0x3f, // field 4, double 1.0
            0x18, 3, b'a', b'b', b'c', // field 5, binary "abc"
            0x1b, 2, 0x55, 1, 2, 3, 4, // field 6, map i32→i32 of 2
            0x1c, 0x15, 6, 0, // field 7, struct { 1: i32 } then its stop
            0x09, 0x20, 0x2c, 0x15, 2, 0, 0, // field 16 (long form), list of 2 structs
            0, // the stop byte
        ];
        assert_eq!(walk(&bytes), Ok(()));
        // Every prefix is damage: each value states bytes it does not have.
        for cut in 0..bytes.len() {
            assert!(walk(&bytes[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn nesting_is_bounded() {
        // Field 1 a struct, nested 100 deep.
        let mut bytes = vec![0x1c; 100];
        bytes.extend(vec![0u8; 101]);
        let err = walk(&bytes).unwrap_err();
        assert!(err.0.contains("nested"), "{err:?}");
        let mut ok = vec![0x1c; 10];
        ok.extend(vec![0u8; 11]);
        assert_eq!(walk(&ok), Ok(()));
    }

    #[test]
    fn a_page_running_past_its_chunk_is_damage() {
        // PageHeader { 1: type 0, 2: uncompressed 4, 3: compressed 4 } then 4 bytes.
        let page = [0x15, 0, 0x15, 8, 0x15, 8, 0, 1, 2, 3, 4];
        assert_eq!(check_chunk(&page), Ok(()));
        assert_eq!(check_chunk(&[page, page].concat()), Ok(()));
        assert!(check_chunk(&page[..page.len() - 1]).is_err());
        // A page claiming 2^31 - 1 bytes decompressed.
        let huge = [
            0x15, 0, 0x15, 0xfe, 0xff, 0xff, 0xff, 0x0f, 0x15, 8, 0, 1, 2, 3, 4,
        ];
        let err = check_chunk(&huge).unwrap_err();
        assert!(err.0.contains("2147483647"), "{err:?}");
    }
}
