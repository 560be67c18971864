//! The demo library: Parquet files, one row per demo sample, partitioned
//! by task (`task=<name>/`), so DuckDB, pandas, polars and pyarrow read it
//! as it is. The schema is documented in `library/README.md`.
//!
//! Writes never touch existing files: each ingest adds new files, written
//! to a temporary name and renamed into place, under a lock file so that
//! two ingests at once cannot interleave. A crash leaves at most a stray
//! `.tmp` file, never a half-written or lost library.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListBuilder, Float32Builder, Float64Builder, ListBuilder, RecordBatch,
    TimestampMillisecondBuilder, UInt8Builder, UInt32Builder,
};
use arrow::datatypes::{
    Field, Float32Type, Float64Type, Schema, TimestampMillisecondType, UInt8Type, UInt32Type,
};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;

use crate::columns::{Columns, poses, read_batches, strings, write_atomic};
use crate::{DemoSample, Phase, PointCloud};

pub use crate::store_error::StoreError;

/// Holds the library's lock while alive: an OS lock on `.lock`, which the
/// kernel releases when the process ends however it ends (SIGKILL, a
/// crash), so a dead ingest never leaves the library locked. The file
/// itself stays; it is the lock's name, not the lock.
pub struct Lock {
    _file: std::fs::File,
}

pub struct Library {
    root: PathBuf,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| {
        StoreError::Io(crate::IoError {
            path: path.to_owned(),
            source,
        })
    }
}

impl Library {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Takes the lock, waiting up to `wait` for another ingest to finish.
    pub fn lock(&self, wait: Duration) -> Result<Lock, StoreError> {
        std::fs::create_dir_all(&self.root).map_err(io(&self.root))?;
        let path = self.root.join(".lock");
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        let started = Instant::now();
        loop {
            match file.try_lock() {
                Ok(()) => return Ok(Lock { _file: file }),
                Err(std::fs::TryLockError::WouldBlock) => {
                    if started.elapsed() >= wait {
                        return Err(StoreError::Locked { path });
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(StoreError::Io(crate::IoError { path, source: e }));
                }
            }
        }
    }

    /// Every Parquet file of the library.
    pub fn files(&self) -> Result<Vec<PathBuf>, StoreError> {
        let mut out = Vec::new();
        let Ok(rd) = std::fs::read_dir(&self.root) else {
            return Ok(out);
        };
        for part in rd.filter_map(|e| e.ok()) {
            let p = part.path();
            if !p.is_dir() || !part.file_name().to_string_lossy().starts_with("task=") {
                continue;
            }
            for f in std::fs::read_dir(&p).map_err(io(&p))?.filter_map(|e| e.ok()) {
                let fp = f.path();
                if fp.extension().is_some_and(|x| x == "parquet") {
                    out.push(fp);
                }
            }
        }
        out.sort();
        Ok(out)
    }

    /// Content hashes of every source in the library's readable files. A
    /// file that cannot be read does not count: its recording may be
    /// ingested again, into a file that can.
    pub fn source_hashes(&self) -> Result<BTreeSet<String>, StoreError> {
        let (samples, _) = self.readable()?;
        Ok(samples.into_iter().map(|s| s.source_hash).collect())
    }

    /// Adds `samples` (all of one task) as a new file; the caller holds the
    /// lock. Returns the file written.
    pub fn append(
        &self,
        task: &str,
        name: &str,
        samples: &[DemoSample],
        _lock: &Lock,
    ) -> Result<PathBuf, StoreError> {
        if task.is_empty() || task.contains(['/', '\\', '=']) || task.starts_with('.') {
            return Err(StoreError::BadTask(task.to_owned()));
        }
        let dir = self.root.join(format!("task={task}"));
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let path = dir.join(format!("{name}.parquet"));
        let tmp = dir.join(format!(".{name}.parquet.tmp"));
        let batch = to_batch(samples).map_err(|e| StoreError::Parquet {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::default()))
            .build();
        write_atomic(&path, &tmp, &batch, Some(props))?;
        Ok(path)
    }

    /// Every sample whose key is `key`, after one scan of the library.
    pub fn samples_for_key(&self, key: &str) -> Result<Vec<DemoSample>, StoreError> {
        Ok(self.all()?.into_iter().filter(|s| s.key == key).collect())
    }

    /// Every sample of the files that can be read, in file order, and why
    /// each other file could not be: one damaged file (a copy cut short, a
    /// file another tool wrote wrong) costs its own samples, not the
    /// library's.
    pub fn readable(&self) -> Result<(Vec<DemoSample>, Vec<StoreError>), StoreError> {
        let mut out = Vec::new();
        let mut bad = Vec::new();
        for f in self.files()? {
            match read_file(&f) {
                Ok(s) => out.extend(s),
                Err(e) => bad.push(e),
            }
        }
        Ok((out, bad))
    }

    /// Every sample, in file order; any unreadable file is an error.
    pub fn all(&self) -> Result<Vec<DemoSample>, StoreError> {
        let mut out = Vec::new();
        for f in self.files()? {
            out.extend(read_file(&f)?);
        }
        Ok(out)
    }
}

fn points_array(clouds: &[&PointCloud]) -> ArrayRef {
    let mut b = ListBuilder::new(FixedSizeListBuilder::new(Float32Builder::new(), 3));
    for c in clouds {
        for p in &c.points {
            b.values().values().append_slice(p);
            b.values().append(true);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

fn colors_array(clouds: &[&PointCloud]) -> ArrayRef {
    let mut b = ListBuilder::new(FixedSizeListBuilder::new(UInt8Builder::new(), 3));
    for c in clouds {
        match &c.colors {
            Some(cs) => {
                for col in cs {
                    b.values().values().append_slice(col);
                    b.values().append(true);
                }
                b.append(true);
            }
            None => b.append(false),
        }
    }
    Arc::new(b.finish())
}

/// The samples as one record batch (the task lives in the partition path).
pub fn to_batch(samples: &[DemoSample]) -> Result<RecordBatch, arrow::error::ArrowError> {
    let col = |f: fn(&DemoSample) -> String| strings(samples.iter().map(|s| Some(f(s))));
    let mut step = UInt32Builder::new();
    let mut voxel = Float64Builder::new();
    let mut created = TimestampMillisecondBuilder::new().with_timezone("UTC");
    for s in samples {
        step.append_value(s.step);
        voxel.append_value(s.voxel);
        created.append_value(s.created_at_ms);
    }
    let a: Vec<&PointCloud> = samples.iter().map(|s| &s.part_a).collect();
    let b: Vec<&PointCloud> = samples.iter().map(|s| &s.part_b).collect();
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode", col(|s| s.episode.clone())),
        ("source", col(|s| s.source.clone())),
        ("source_hash", col(|s| s.source_hash.clone())),
        ("step", Arc::new(step.finish())),
        ("phase", col(|s| s.phase.name().to_owned())),
        ("key", col(|s| s.key.clone())),
        ("object", col(|s| s.object.clone())),
        ("placement", col(|s| s.placement.clone())),
        ("a_points", points_array(&a)),
        ("a_colors", colors_array(&a)),
        ("b_points", points_array(&b)),
        ("b_colors", colors_array(&b)),
        ("t_a", poses(samples.iter().map(|s| Some(s.t_a)))?),
        ("t_b", poses(samples.iter().map(|s| Some(s.t_b)))?),
        ("voxel", Arc::new(voxel.finish())),
        ("created_at", Arc::new(created.finish())),
        ("tool_version", col(|s| s.tool_version.clone())),
    ];
    let schema = Schema::new(
        columns
            .iter()
            .map(|(n, a)| Field::new(*n, a.data_type().clone(), n.ends_with("colors")))
            .collect::<Vec<_>>(),
    );
    RecordBatch::try_new(Arc::new(schema), columns.into_iter().map(|c| c.1).collect())
}

fn task_of(path: &Path) -> String {
    path.parent()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().trim_start_matches("task=").to_owned())
        .unwrap_or_default()
}

/// Reads one library file back into samples.
pub fn read_file(path: &Path) -> Result<Vec<DemoSample>, StoreError> {
    let task = task_of(path);
    let mut out = Vec::new();
    for batch in read_batches(path)? {
        let c = Columns { batch: &batch, path };
        let missing = |col: &str| c.missing(col);
        let get = |col: &str| c.get(col);
        // Required text columns: a null is a schema error.
        let text = |col: &str| -> Result<Vec<String>, StoreError> {
            c.strings(col)?
                .into_iter()
                .map(|v| v.ok_or_else(|| missing(col)))
                .collect()
        };
        let poses_of = |col: &str| -> Result<Vec<crate::Pose>, StoreError> {
            c.poses(col)?
                .into_iter()
                .map(|v| v.ok_or_else(|| missing(col)))
                .collect()
        };
        let cloud = |pc: &str, cc: &str, i: usize| -> Result<PointCloud, StoreError> {
            let l = get(pc)?.as_list_opt::<i32>().ok_or_else(|| missing(pc))?;
            let v = l.value(i);
            let f = v.as_fixed_size_list_opt().ok_or_else(|| missing(pc))?;
            let xs = f
                .values()
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(|| missing(pc))?;
            let points = xs.values().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
            let cl = get(cc)?.as_list_opt::<i32>().ok_or_else(|| missing(cc))?;
            let colors = if cl.is_null(i) {
                None
            } else {
                let v = cl.value(i);
                let f = v.as_fixed_size_list_opt().ok_or_else(|| missing(cc))?;
                let xs = f
                    .values()
                    .as_primitive_opt::<UInt8Type>()
                    .ok_or_else(|| missing(cc))?;
                Some(xs.values().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
            };
            Ok(PointCloud {
                points,
                colors,
                normals: None,
            })
        };
        let (t_a, t_b) = (poses_of("t_a")?, poses_of("t_b")?);
        let (episode, source, hash) = (text("episode")?, text("source")?, text("source_hash")?);
        let (phase, key, object, placement, version) = (
            text("phase")?,
            text("key")?,
            text("object")?,
            text("placement")?,
            text("tool_version")?,
        );
        let step = get("step")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| missing("step"))?
            .clone();
        let voxel = get("voxel")?
            .as_primitive_opt::<Float64Type>()
            .ok_or_else(|| missing("voxel"))?
            .clone();
        let created = get("created_at")?
            .as_primitive_opt::<TimestampMillisecondType>()
            .ok_or_else(|| missing("created_at"))?
            .clone();
        for i in 0..batch.num_rows() {
            out.push(DemoSample {
                episode: episode[i].clone(),
                task: task.clone(),
                source: source[i].clone(),
                source_hash: hash[i].clone(),
                step: step.value(i),
                phase: Phase::parse(&phase[i]).ok_or_else(|| StoreError::Parquet {
                    path: path.to_owned(),
                    message: format!("row {i}: phase '{}' is not pick, preplace or place", phase[i]),
                })?,
                key: key[i].clone(),
                object: object[i].clone(),
                placement: placement[i].clone(),
                part_a: cloud("a_points", "a_colors", i)?,
                part_b: cloud("b_points", "b_colors", i)?,
                t_a: t_a[i],
                t_b: t_b[i],
                voxel: voxel.value(i),
                created_at_ms: created.value(i),
                tool_version: version[i].clone(),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn sample(key: &str, colors: bool) -> DemoSample {
        let mut a = PointCloud::from_points(vec![[0.0, 0.1, 0.2], [1.0, 2.0, 3.0]]);
        if colors {
            a.colors = Some(vec![[1, 2, 3], [4, 5, 6]]);
        }
        DemoSample {
            episode: "abc-0".into(),
            task: "mug-on-plate".into(),
            source: "x.mcap".into(),
            source_hash: "abc".into(),
            step: 1,
            phase: Phase::Pick,
            key: key.into(),
            object: "mug".into(),
            placement: "plate".into(),
            part_a: a.clone(),
            part_b: PointCloud::from_points(vec![[5.0, 5.0, 5.0]]),
            t_a: crate::Pose::new(Vector3::new(0.1, 0.2, 0.3), Vector3::new(0.0, 0.0, 1.0)),
            t_b: crate::Pose::identity(),
            voxel: 0.004,
            created_at_ms: 1_700_000_000_000,
            tool_version: "0.1.0".into(),
        }
    }

    /// Removes a test's library when the test ends, passed or not: each
    /// run names its own by process id, so none would be reused.
    struct Cleanup(PathBuf);

    impl Drop for Cleanup {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn appends_read_back_and_never_overwrite() {
        let root = std::env::temp_dir().join(format!("mp-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let _cleanup = Cleanup(root.clone());
        let lib = Library::new(&root);
        let lock = lib.lock(Duration::from_secs(1)).unwrap();
        // While locked, a second ingest waits and then gives up.
        assert!(matches!(
            lib.lock(Duration::from_millis(200)),
            Err(StoreError::Locked { .. })
        ));
        lib.append("mug-on-plate", "one", &[sample("pick up the mug", true)], &lock)
            .unwrap();
        lib.append(
            "mug-on-plate",
            "two",
            &[sample("place the mug on the plate", false)],
            &lock,
        )
        .unwrap();
        drop(lock);
        let all = lib.all().unwrap();
        assert_eq!(all.len(), 2);
        let back = &lib.samples_for_key("pick up the mug").unwrap()[0];
        let want = sample("pick up the mug", true);
        assert_eq!(back.part_a, want.part_a);
        assert_eq!(back.task, "mug-on-plate");
        assert!((back.t_a.translation.vector - want.t_a.translation.vector).norm() < 1e-12);
        assert!(
            lib.samples_for_key("place the mug on the plate").unwrap()[0]
                .part_a
                .colors
                .is_none()
        );
        assert_eq!(lib.source_hashes().unwrap().len(), 1);
        assert!(lib.lock(Duration::from_millis(10)).is_ok());
        // A lock file left behind (by a process that died holding it, or a
        // library from an older version) does not lock the library.
        std::fs::write(root.join(".lock"), b"").unwrap();
        assert!(lib.lock(Duration::from_millis(10)).is_ok());
        assert!(matches!(
            lib.append("../evil", "x", &[], &lib.lock(Duration::from_millis(10)).unwrap()),
            Err(StoreError::BadTask(_))
        ));
    }

    /// A fresh library holding one pick sample of mug-on-plate.
    fn library_with_one_sample(name: &str) -> (PathBuf, Library, Cleanup) {
        let root = std::env::temp_dir().join(format!("mp-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let cleanup = Cleanup(root.clone());
        let lib = Library::new(&root);
        let lock = lib.lock(Duration::from_secs(1)).unwrap();
        lib.append("mug-on-plate", "one", &[sample("pick up the mug", true)], &lock)
            .unwrap();
        (root, lib, cleanup)
    }

    #[test]
    fn files_written_by_other_tools_with_snappy_are_read() {
        // pyarrow and polars write snappy unless told otherwise.
        let (_, lib, _cleanup) = library_with_one_sample("snappy");
        let ours = lib.files().unwrap().remove(0);
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&ours).unwrap(),
        )
        .unwrap()
        .build()
        .unwrap();
        let batches: Vec<_> = reader.map(|b| b.unwrap()).collect();
        let theirs = ours.with_file_name("from-pyarrow.parquet");
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let mut w = parquet::arrow::ArrowWriter::try_new(
            std::fs::File::create(&theirs).unwrap(),
            batches[0].schema(),
            Some(props),
        )
        .unwrap();
        for b in &batches {
            w.write(b).unwrap();
        }
        w.close().unwrap();
        let back = read_file(&theirs).unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].part_a, sample("pick up the mug", true).part_a);
    }

    #[test]
    fn one_damaged_file_costs_its_samples_not_the_library() {
        let (root, lib, _cleanup) = library_with_one_sample("damaged");
        let cut = root.join("task=mug-on-plate").join("cut.parquet");
        std::fs::write(&cut, b"PAR1 cut short").unwrap();
        assert!(lib.all().is_err());
        let (samples, bad) = lib.readable().unwrap();
        assert_eq!(samples.len(), 1);
        assert_eq!(bad.len(), 1);
        assert!(bad[0].to_string().contains("cut.parquet"), "{}", bad[0]);
        assert_eq!(lib.source_hashes().unwrap().len(), 1);
    }
}
