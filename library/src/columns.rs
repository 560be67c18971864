//! Parquet plumbing shared by the demo library and the predictions file:
//! atomic writes, reading batches back, and typed access to the columns
//! both use (strings, 4×4 poses), with errors naming file and column.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListBuilder, Float64Builder, RecordBatch, StringBuilder,
};
use arrow::datatypes::Float64Type;
use arrow::error::ArrowError;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::properties::WriterProperties;

use crate::Pose;
use crate::pose::{from_row_major, is_rigid, to_row_major};
use crate::store_error::StoreError;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| {
        StoreError::Io(crate::IoError {
            path: path.to_owned(),
            source,
        })
    }
}

fn parquet_error(path: &Path, e: impl std::fmt::Display) -> StoreError {
    StoreError::Parquet {
        path: path.to_owned(),
        message: e.to_string(),
    }
}

/// Writes `batch` to `tmp`, syncs it and renames it to `path`: readers see
/// the whole file or none of it.
pub(crate) fn write_atomic(
    path: &Path,
    tmp: &Path,
    batch: &RecordBatch,
    props: Option<WriterProperties>,
) -> Result<(), StoreError> {
    let written = (|| {
        let file = File::create(tmp).map_err(io(tmp))?;
        let mut w = ArrowWriter::try_new(file, batch.schema(), props).map_err(|e| parquet_error(tmp, e))?;
        w.write(batch).map_err(|e| parquet_error(tmp, e))?;
        let f = w.into_inner().map_err(|e| parquet_error(tmp, e))?;
        f.sync_all().map_err(io(tmp))?;
        std::fs::rename(tmp, path).map_err(io(path))
    })();
    // A failed write (a full disk) leaves nothing behind: the half-written
    // `.tmp` is removed, and the library is as it was.
    if written.is_err() {
        let _ = std::fs::remove_file(tmp);
    }
    written
}

/// Every record batch of a Parquet file.
/// Rows one Parquet file of the library, or one predictions file, may
/// hold: ten million (three million episodes of one step).
pub const MAX_ROWS: u64 = 10_000_000;

/// A Parquet file's bytes as the parquet crate reads them, except that a
/// read at the end is an error. Its page-header reader skips fields by
/// copying through `Read::take`, which stops quietly at the end of the
/// input: a damaged header listing billions of fields past the end spun
/// for minutes (fuzzing found a 13 KB file). With the end an error, such a
/// header is a damaged file at once. A well-formed file is never read past
/// its end.
struct Strict(bytes::Bytes);

impl parquet::file::reader::Length for Strict {
    fn len(&self) -> u64 {
        self.0.len() as u64
    }
}

impl parquet::file::reader::ChunkReader for Strict {
    type T = StrictRead;

    fn get_read(&self, start: u64) -> parquet::errors::Result<StrictRead> {
        self.0.get_read(start).map(StrictRead)
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<bytes::Bytes> {
        self.0.get_bytes(start, length)
    }
}

struct StrictRead(bytes::buf::Reader<bytes::Bytes>);

impl std::io::Read for StrictRead {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.0.read(buf)?;
        if n == 0 && !buf.is_empty() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "a page header runs past the end of the file",
            ));
        }
        Ok(n)
    }
}

pub(crate) fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, StoreError> {
    let file = Strict(bytes::Bytes::from(std::fs::read(path).map_err(io(path))?));
    let damaged = |crate::thrift_bounds::Damage(why)| StoreError::Parquet {
        path: path.to_owned(),
        message: why,
    };
    crate::thrift_bounds::check_footer(&file.0).map_err(damaged)?;
    // The parquet crate panics on some damaged pages (fuzzing found one in
    // its RLE decoder): contained here, a damaged file is that file's
    // error, and the rest of the library stays readable.
    let file_bytes = file.0.clone();
    let read = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| parquet_error(path, e))?;
        // Run-length encoding lets a few kilobytes claim a billion rows
        // (fuzzing found one that decoded for minutes): a file of ours
        // holds one recording's samples or one run's predictions.
        let meta = builder.metadata();
        let claimed = meta
            .row_groups()
            .iter()
            .map(|g| g.num_rows().max(0) as u64)
            .fold(meta.file_metadata().num_rows().max(0) as u64, u64::max);
        let in_groups: u64 = meta.row_groups().iter().map(|g| g.num_rows().max(0) as u64).sum();
        if claimed.max(in_groups) > MAX_ROWS {
            return Err(StoreError::Parquet {
                path: path.to_owned(),
                message: format!(
                    "claims {} rows, more than the {MAX_ROWS} a library or predictions file may hold (damaged?)",
                    claimed.max(in_groups)
                ),
            });
        }
        crate::thrift_bounds::check_pages(&file_bytes, meta).map_err(damaged)?;
        let reader = builder.build().map_err(|e| parquet_error(path, e))?;
        reader.map(|b| b.map_err(|e| parquet_error(path, e))).collect()
    }));
    read.unwrap_or_else(|_| {
        Err(StoreError::Parquet {
            path: path.to_owned(),
            message: "damaged data (the Parquet decoder gave up on it)".into(),
        })
    })
}

/// A string column (nulls allowed).
pub(crate) fn strings(v: impl Iterator<Item = Option<String>>) -> ArrayRef {
    let mut b = StringBuilder::new();
    for s in v {
        b.append_option(s);
    }
    Arc::new(b.finish())
}

/// A column of row-major 4×4 poses (16 float64; nulls allowed). Every pose written is finite: a NaN that reached a file
/// would reach a robot; the row's index names the culprit.
pub(crate) fn poses(v: impl Iterator<Item = Option<Pose>>) -> Result<ArrayRef, ArrowError> {
    let mut b = FixedSizeListBuilder::new(Float64Builder::new(), 16);
    for (row, p) in v.enumerate() {
        match p {
            Some(p) => {
                let m = to_row_major(&p);
                if !m.iter().all(|x| x.is_finite()) {
                    return Err(ArrowError::InvalidArgumentError(format!(
                        "row {row}: a pose that is not finite is never written"
                    )));
                }
                b.values().append_slice(&m);
                b.append(true);
            }
            None => {
                b.values().append_slice(&[0.0; 16]);
                b.append(false);
            }
        }
    }
    Ok(Arc::new(b.finish()))
}

/// Typed reads of one batch's columns.
pub(crate) struct Columns<'a> {
    pub batch: &'a RecordBatch,
    pub path: &'a Path,
}

impl<'a> Columns<'a> {
    pub fn missing(&self, column: &str) -> StoreError {
        StoreError::Schema {
            path: self.path.to_owned(),
            column: column.to_owned(),
        }
    }

    pub fn get(&self, column: &str) -> Result<&'a ArrayRef, StoreError> {
        self.batch
            .column_by_name(column)
            .ok_or_else(|| self.missing(column))
    }

    pub fn strings(&self, column: &str) -> Result<Vec<Option<String>>, StoreError> {
        let a = self
            .get(column)?
            .as_string_opt::<i32>()
            .ok_or_else(|| self.missing(column))?;
        Ok((0..a.len())
            .map(|i| (!a.is_null(i)).then(|| a.value(i).to_owned()))
            .collect())
    }

    pub fn poses(&self, column: &str) -> Result<Vec<Option<Pose>>, StoreError> {
        let f = self
            .get(column)?
            .as_fixed_size_list_opt()
            .ok_or_else(|| self.missing(column))?;
        (0..f.len())
            .map(|i| {
                if f.is_null(i) {
                    return Ok(None);
                }
                let v = f.value(i);
                let xs = v
                    .as_primitive_opt::<Float64Type>()
                    .ok_or_else(|| self.missing(column))?;
                let m: [f64; 16] = xs
                    .values()
                    .as_ref()
                    .try_into()
                    .map_err(|_| self.missing(column))?;
                if !is_rigid(&m) {
                    return Err(StoreError::Parquet {
                        path: self.path.to_owned(),
                        message: format!("row {i} of '{column}' is not a rigid pose"),
                    });
                }
                Ok(Some(from_row_major(&m)))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::record_batch::RecordBatch;

    #[test]
    fn a_failed_write_leaves_no_tmp_file() {
        let dir = std::env::temp_dir().join(format!("mp-columns-tmp-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // The destination is a directory with something in it: the final
        // rename fails after the whole file was written.
        let path = dir.join("x.parquet");
        std::fs::create_dir_all(path.join("occupied")).expect("dirs");
        let tmp = dir.join(".x.parquet.tmp");
        let batch =
            RecordBatch::try_from_iter([("v", strings(["a", "b"].iter().map(|s| Some(s.to_string()))))])
                .expect("batch");
        assert!(write_atomic(&path, &tmp, &batch, None).is_err());
        assert!(!tmp.exists(), "the half-done .tmp is left behind");
        let ok = dir.join("y.parquet");
        write_atomic(&ok, &dir.join(".y.parquet.tmp"), &batch, None).expect("write");
        assert_eq!(read_batches(&ok).expect("read")[0].num_rows(), 2);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
