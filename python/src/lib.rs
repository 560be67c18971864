//! `matchpolicy._native`: the Rust half of the Python package.
//!
//! - [`register`]: the registration engine on numpy arrays.
//! - [`generate`]: synthetic sessions (`mp-datasets generate`).
//! - [`ingest`]: recordings into the demo library (`mp-ingest`'s batch).
//! - [`Library`]: the demo library, read as a pyarrow Table through the
//!   Arrow C data interface (no copy through Python objects).
//! - [`Policy`]: the Match Policy on logs, predictions as a pyarrow Table
//!   in `mp-infer --out`'s schema.
//!
//! Every call that works releases the GIL; every Rust error becomes a
//! `MatchPolicyError` carrying the Rust error's one-line message.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::ffi_stream::FFI_ArrowArrayStream;
use arrow::record_batch::RecordBatchIterator;
use mp_cli::infer_log;
use mp_infer::policy::{DemoBank, PolicyConfig};
use mp_infer::registration::{RegistrationConfig, register as register_clouds};
use mp_ingest::Profile;
use mp_ingest::batch::{Batch, Options, Outcome};
use mp_library::report::error_line;
use mp_library::store::Library as Store;
use mp_library::{PointCloud, pose::to_row_major};
use numpy::ndarray::Array2;
use numpy::{AllowTypeChange, PyArray2, PyArrayLike2, PyReadonlyArray2};
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyCapsule, PyDict};

pyo3::create_exception!(
    _native,
    MatchPolicyError,
    PyException,
    "An error from matchpolicy's Rust core; the message names the file, topic or argument and the cause."
);

fn fail(e: &(dyn std::error::Error + 'static)) -> PyErr {
    MatchPolicyError::new_err(error_line(e))
}

fn arrow_err(e: arrow::error::ArrowError) -> PyErr {
    fail(&e)
}

/// numpy's dtype kind of `a` ("u", "i", "f", ...), if it has one.
fn dtype_kind(a: &Bound<'_, PyAny>) -> Option<String> {
    a.getattr("dtype").ok()?.getattr("kind").ok()?.extract().ok()
}

/// An (N, 3) array of points, with optional (N, 3) colours: integers as
/// 0-255 (uint8 as they are), floats as Open3D's [0, 1].
fn cloud(
    what: &str,
    points: &PyArrayLike2<'_, f64, AllowTypeChange>,
    colors: Option<&Bound<'_, PyAny>>,
) -> PyResult<PointCloud> {
    let p = points.as_array();
    if p.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "{what}: expected an (N, 3) array of points, got shape {:?}",
            p.shape()
        )));
    }
    let points: Vec<[f32; 3]> = p
        .rows()
        .into_iter()
        .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
        .collect();
    let colors = match colors {
        None => None,
        Some(c) => {
            let rows: Vec<[u8; 3]> = if let Ok(c8) = c.extract::<PyReadonlyArray2<u8>>() {
                c8.as_array()
                    .rows()
                    .into_iter()
                    .filter(|r| r.len() == 3)
                    .map(|r| [r[0], r[1], r[2]])
                    .collect()
            } else if matches!(dtype_kind(c).as_deref(), Some("i" | "u")) {
                // Integers are 0-255 whatever their width (numpy's default
                // int64 included); read as floats they would all be white.
                let ci: PyArrayLike2<i64, AllowTypeChange> = c.extract()?;
                let a = ci.as_array();
                if let Some(v) = a.iter().find(|v| !(0..=255).contains(*v)) {
                    return Err(PyValueError::new_err(format!(
                        "{what}_colors: integer colours must be 0-255, found {v}"
                    )));
                }
                a.rows()
                    .into_iter()
                    .filter(|r| r.len() == 3)
                    .map(|r| [r[0] as u8, r[1] as u8, r[2] as u8])
                    .collect()
            } else {
                let cf: PyArrayLike2<f64, AllowTypeChange> = c.extract()?;
                let unit = |x: f64| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
                cf.as_array()
                    .rows()
                    .into_iter()
                    .filter(|r| r.len() == 3)
                    .map(|r| [unit(r[0]), unit(r[1]), unit(r[2])])
                    .collect()
            };
            if rows.len() != points.len() {
                return Err(PyValueError::new_err(format!(
                    "{what}_colors: expected ({}, 3) colours, one per point, got {} rows of 3",
                    points.len(),
                    rows.len()
                )));
            }
            Some(rows)
        }
    };
    Ok(PointCloud {
        points,
        colors,
        normals: None,
    })
}

fn matrix<'py>(py: Python<'py>, pose: &mp_library::Pose) -> Bound<'py, PyArray2<f64>> {
    let m = to_row_major(pose);
    let a = Array2::from_shape_fn((4, 4), |(r, c)| m[r * 4 + c]);
    PyArray2::from_owned_array(py, a)
}

/// What one registration found.
#[pyclass(frozen, module = "matchpolicy")]
struct RegistrationResult {
    transform: mp_library::Pose,
    #[pyo3(get)]
    fitness: f64,
    #[pyo3(get)]
    inlier_rmse: f64,
    #[pyo3(get)]
    score: f64,
    #[pyo3(get)]
    strategy: String,
    timings: BTreeMap<String, f64>,
}

#[pymethods]
impl RegistrationResult {
    /// The 4×4 transform mapping the source onto the target.
    #[getter]
    fn transform<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, &self.transform)
    }

    /// Milliseconds per stage.
    #[getter]
    fn timings_ms(&self) -> BTreeMap<String, f64> {
        self.timings.clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "RegistrationResult(fitness={:.4}, inlier_rmse={:.6}, strategy='{}')",
            self.fitness, self.inlier_rmse, self.strategy
        )
    }
}

/// Registers `source` onto `target` ((N, 3) arrays, metres).
#[pyfunction]
#[pyo3(signature = (source, target, voxel=0.004, seed=0, source_colors=None, target_colors=None))]
fn register(
    py: Python<'_>,
    source: PyArrayLike2<'_, f64, AllowTypeChange>,
    target: PyArrayLike2<'_, f64, AllowTypeChange>,
    voxel: f64,
    seed: u64,
    source_colors: Option<Bound<'_, PyAny>>,
    target_colors: Option<Bound<'_, PyAny>>,
) -> PyResult<RegistrationResult> {
    let s = cloud("source", &source, source_colors.as_ref())?;
    let t = cloud("target", &target, target_colors.as_ref())?;
    let config = RegistrationConfig::for_voxel(voxel);
    let r = py
        .detach(|| register_clouds(&s, &t, &config, seed))
        .map_err(|e| fail(&e))?;
    Ok(RegistrationResult {
        transform: r.transform,
        fitness: r.fitness,
        inlier_rmse: r.inlier_rmse,
        score: r.score,
        strategy: r.strategy.to_string(),
        timings: r.timings_ms.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
    })
}

fn load_profile(profile: Option<PathBuf>) -> PyResult<Option<Profile>> {
    profile
        .map(|p| Profile::load(&p).map_err(|e| fail(&e)))
        .transpose()
}

/// Ingests recordings (MCAP files, rosbag2 directories, glob patterns) into
/// the library; one dict per input. With `strict`, any failed input raises
/// after the others were ingested.
#[pyfunction]
#[pyo3(signature = (paths, library, profile=None, task=None, force=false, strict=true, segment=None))]
#[allow(clippy::too_many_arguments)]
fn ingest<'py>(
    py: Python<'py>,
    paths: Vec<PathBuf>,
    library: PathBuf,
    profile: Option<PathBuf>,
    task: Option<String>,
    force: bool,
    strict: bool,
    segment: Option<String>,
) -> PyResult<Vec<Bound<'py, PyDict>>> {
    let segment = segment
        .map(|s| s.parse::<mp_ingest::segment::Mode>())
        .transpose()
        .map_err(pyo3::exceptions::PyValueError::new_err)?;
    let options = Options {
        profile: load_profile(profile)?,
        task,
        force,
        dry_run: false,
        segment,
    };
    let inputs = mp_ingest::session::expand_inputs(&paths);
    let results = py.detach(|| -> Result<Vec<_>, mp_library::store::StoreError> {
        let mut batch = Batch::open(&library, options, std::time::Duration::from_secs(60))?;
        Ok(inputs
            .iter()
            .map(|input| {
                let mut said = Vec::new();
                let r = batch
                    .ingest(input, &mut |line| said.push(line))
                    .map_err(|e| error_line(&e));
                (input.clone(), r, said)
            })
            .collect())
    });
    let results = results.map_err(|e| fail(&e))?;
    let mut out = Vec::new();
    let mut failed = Vec::new();
    for (input, result, said) in results {
        let d = PyDict::new(py);
        d.set_item("input", input.display().to_string())?;
        d.set_item("messages", said)?;
        match result {
            Ok(Outcome::Known { hash }) => {
                d.set_item("status", "known")?;
                d.set_item("hash", hash)?;
            }
            Ok(Outcome::Ingested {
                hash,
                path,
                samples,
                steps,
                ..
            }) => {
                d.set_item("status", "ingested")?;
                d.set_item("hash", hash)?;
                d.set_item("path", path.map(|p| p.display().to_string()))?;
                d.set_item("samples", samples)?;
                d.set_item("steps", steps)?;
            }
            Err(e) => {
                failed.push(format!("{}: {e}", input.display()));
                d.set_item("status", "failed")?;
                d.set_item("error", e)?;
            }
        }
        out.push(d);
    }
    if strict && !failed.is_empty() {
        return Err(MatchPolicyError::new_err(format!(
            "{} of {} inputs failed (the rest were ingested): {}",
            failed.len(),
            out.len(),
            failed.join("; ")
        )));
    }
    Ok(out)
}

/// A batch with a first `task` column (the library keeps it in the path).
fn with_task(batch: RecordBatch, tasks: Vec<String>) -> Result<RecordBatch, arrow::error::ArrowError> {
    let mut fields: Vec<Arc<Field>> = vec![Arc::new(Field::new("task", DataType::Utf8, false))];
    fields.extend(batch.schema().fields().iter().cloned());
    let mut columns: Vec<ArrayRef> = vec![Arc::new(StringArray::from(tasks))];
    columns.extend(batch.columns().iter().cloned());
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
}

/// One batch offered through the Arrow PyCapsule interface
/// (`__arrow_c_stream__`): pyarrow (or polars, DuckDB) takes the buffers
/// as they are, with no copy through Python objects.
#[pyclass(module = "matchpolicy")]
struct ArrowStream {
    batch: std::sync::Mutex<Option<RecordBatch>>,
}

#[pymethods]
impl ArrowStream {
    #[pyo3(signature = (requested_schema=None))]
    fn __arrow_c_stream__<'py>(
        &self,
        py: Python<'py>,
        requested_schema: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyCapsule>> {
        // A requested schema may be ignored: the consumer casts.
        let _ = requested_schema;
        let batch = self
            .batch
            .lock()
            .map_err(|_| MatchPolicyError::new_err("the stream's lock was poisoned"))?
            .take()
            .ok_or_else(|| MatchPolicyError::new_err("this Arrow stream was consumed already"))?;
        let schema = batch.schema();
        let reader = RecordBatchIterator::new(vec![Ok(batch)], schema);
        let stream = FFI_ArrowArrayStream::new(Box::new(reader));
        // Dropped unconsumed, the stream releases itself; consumed, the
        // consumer has taken its release callback.
        PyCapsule::new(py, stream, Some(c"arrow_array_stream".to_owned()))
    }
}

fn table<'py>(py: Python<'py>, batch: RecordBatch) -> PyResult<Bound<'py, PyAny>> {
    let stream = Py::new(
        py,
        ArrowStream {
            batch: std::sync::Mutex::new(Some(batch)),
        },
    )?;
    py.import("pyarrow")?.getattr("table")?.call1((stream,))
}

/// The demo library: a directory of Parquet files, one per recording.
#[pyclass(frozen, module = "matchpolicy")]
struct Library {
    root: PathBuf,
}

#[pymethods]
impl Library {
    #[new]
    fn new(path: PathBuf) -> Self {
        Self { root: path }
    }

    #[getter]
    fn path(&self) -> String {
        self.root.display().to_string()
    }

    /// Every demo sample as a pyarrow Table, one row per sample (task,
    /// episode, step, phase, key, parts, poses as row-major 4×4). An
    /// unreadable file raises, naming it.
    fn samples<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let root = self.root.clone();
        let batch = py
            .detach(|| -> Result<RecordBatch, String> {
                let samples = Store::new(&root).all().map_err(|e| error_line(&e))?;
                let tasks = samples.iter().map(|s| s.task.clone()).collect();
                let b = mp_library::store::to_batch(&samples).map_err(|e| error_line(&e))?;
                with_task(b, tasks).map_err(|e| error_line(&e))
            })
            .map_err(MatchPolicyError::new_err)?;
        table(py, batch)
    }

    /// The library's Parquet files.
    fn files(&self) -> PyResult<Vec<String>> {
        let files = Store::new(&self.root).files().map_err(|e| fail(&e))?;
        Ok(files.iter().map(|f| f.display().to_string()).collect())
    }

    fn __repr__(&self) -> String {
        format!("Library('{}')", self.root.display())
    }
}

/// The Match Policy over a library: its demos prepared once, then any
/// number of logs.
#[pyclass(frozen, module = "matchpolicy")]
struct Policy {
    bank: DemoBank,
    config: PolicyConfig,
    pool: rayon::ThreadPool,
    library: PathBuf,
}

#[pymethods]
impl Policy {
    /// `seeds` RANSAC seeds per demo, the first `demos` demos per key,
    /// `threads` worker threads (default: all cores; a Ray task gives its
    /// own CPU count). Results are the same on any thread count.
    /// `all_demos=True` registers every demo instead of stopping once each
    /// key has a sure match (mp-infer's `--all-demos`).
    #[new]
    #[pyo3(signature = (library, seeds=5, demos=None, min_fitness=0.3, threads=None, all_demos=false))]
    fn new(
        py: Python<'_>,
        library: PathBuf,
        seeds: u64,
        demos: Option<usize>,
        min_fitness: f64,
        threads: Option<usize>,
        all_demos: bool,
    ) -> PyResult<Self> {
        let defaults = PolicyConfig::default();
        let config = PolicyConfig {
            seeds,
            demos,
            min_fitness,
            demos_per_round: if all_demos { None } else { defaults.demos_per_round },
            ..defaults
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.unwrap_or(0))
            .build()
            .map_err(|e| fail(&e))?;
        let bank = py
            .detach(|| -> Result<DemoBank, String> {
                let samples = Store::new(&library).all().map_err(|e| error_line(&e))?;
                if samples.is_empty() {
                    return Err(format!(
                        "{}: the library is empty (ingest adds demos)",
                        library.display()
                    ));
                }
                Ok(pool.install(|| DemoBank::new(samples, &config)))
            })
            .map_err(MatchPolicyError::new_err)?;
        Ok(Self {
            bank,
            config,
            pool,
            library,
        })
    }

    /// The tasks the library holds.
    fn tasks(&self) -> Vec<String> {
        self.bank.tasks()
    }

    /// Runs the policy on one log: a pyarrow Table in `mp-infer --out`'s
    /// schema (episode, task, step, phase, key, tcp as row-major 4×4 or
    /// null, fitness, demo, expert, message), with the log's warnings in
    /// the schema metadata (`warnings`, JSON). `episode` is the path as given.
    #[pyo3(signature = (log_path, profile=None, task=None))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        log_path: PathBuf,
        profile: Option<PathBuf>,
        task: Option<String>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let given = load_profile(profile)?;
        let episode = log_path.display().to_string();
        let (batch, warnings) = py
            .detach(|| -> Result<(RecordBatch, Vec<String>), String> {
                let (profile, _) =
                    Profile::for_recording(given.as_ref(), &log_path).map_err(|e| error_line(&e))?;
                let ep = self
                    .pool
                    .install(|| infer_log(&log_path, &profile, &self.bank, &self.config, task.as_deref()))
                    .map_err(|e| {
                        if e.contains(&episode) {
                            e
                        } else {
                            format!("{episode}: {e}")
                        }
                    })?;
                let rows: Vec<_> = ep
                    .predictions
                    .iter()
                    .map(|p| p.record(&episode, &ep.task))
                    .collect();
                let batch = mp_library::predictions::to_batch(&rows).map_err(|e| error_line(&e))?;
                Ok((batch, ep.warnings))
            })
            .map_err(MatchPolicyError::new_err)?;
        let mut meta = std::collections::HashMap::new();
        meta.insert(
            "warnings".to_owned(),
            serde_json::to_string(&warnings).map_err(|e| fail(&e))?,
        );
        let schema = Arc::new(batch.schema().as_ref().clone().with_metadata(meta));
        let batch = batch.with_schema(schema).map_err(arrow_err)?;
        table(py, batch)
    }

    fn __repr__(&self) -> String {
        format!(
            "Policy('{}', seeds={}, demos={:?}, keys={})",
            self.library.display(),
            self.config.seeds,
            self.config.demos,
            self.bank.by_key.len()
        )
    }
}

/// A recording's content hash: the library's `source_hash`, and what
/// `mp-infer --shard` and the Ray driver partition logs by.
#[pyfunction]
fn content_hash(path: PathBuf) -> PyResult<String> {
    mp_ingest::batch::source_hash(Path::new(&path)).map_err(|e| fail(&e))
}

/// Writes `episodes` synthetic sessions of `task` (episode k from seed
/// `seed + k`) as MCAP files under `out`, with ground-truth sidecars;
/// their paths.
#[pyfunction]
#[pyo3(signature = (task, out, episodes=1, seed=0))]
fn generate(py: Python<'_>, task: &str, out: PathBuf, episodes: u64, seed: u64) -> PyResult<Vec<String>> {
    let t = mp_datasets::tasks::task(task).ok_or_else(|| {
        PyValueError::new_err(format!("unknown task '{task}' (`mp-datasets list` names them)"))
    })?;
    let options = mp_datasets::session::Options::default();
    py.detach(|| {
        (0..episodes)
            .map(|k| {
                mp_datasets::session::generate(&t, seed.wrapping_add(k), &options, &out)
                    .map(|p| p.display().to_string())
                    .map_err(|e| fail(&e))
            })
            .collect()
    })
}

/// One row of a session's replay requests: step, object, placement, the
/// request's msgpack bytes, or why the step cannot be asked.
type ReplayRow = (
    u32,
    String,
    String,
    Option<Py<pyo3::types::PyBytes>>,
    Option<String>,
);

/// A recorded session's requests to an `mp-serve` whose metadata is
/// `metadata` (msgpack bytes), one per step, through `mp-infer`'s front
/// end (`mp-serve replay`'s, for `matchpolicy.serve.replay`); with
/// `cameras`, the camera form.
#[pyfunction]
#[pyo3(signature = (path, metadata, cameras=false))]
fn replay_requests(
    py: Python<'_>,
    path: PathBuf,
    metadata: &[u8],
    cameras: bool,
) -> PyResult<Vec<ReplayRow>> {
    let meta = mp_cli::serve::msgpack::decode(metadata).map_err(PyValueError::new_err)?;
    let voxel = PolicyConfig::default().registration.voxel;
    let reqs = py
        .detach(|| {
            let (profile, _) = Profile::for_recording(None, &path).map_err(|e| e.to_string())?;
            mp_cli::serve::replay::step_requests(&path, &profile, &meta, voxel, cameras)
        })
        .map_err(|e| MatchPolicyError::new_err(format!("{}: {e}", path.display())))?;
    Ok(reqs
        .steps
        .into_iter()
        .map(|(step, object, placement, req)| match req {
            Ok(r) => {
                let bytes = mp_cli::serve::msgpack::to_bytes(&r);
                (
                    step,
                    object,
                    placement,
                    Some(pyo3::types::PyBytes::new(py, &bytes).unbind()),
                    None,
                )
            }
            Err(e) => (step, object, placement, None, Some(e)),
        })
        .collect())
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("MatchPolicyError", m.py().get_type::<MatchPolicyError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<RegistrationResult>()?;
    m.add_class::<Library>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(register, m)?)?;
    m.add_function(wrap_pyfunction!(ingest, m)?)?;
    m.add_function(wrap_pyfunction!(content_hash, m)?)?;
    m.add_function(wrap_pyfunction!(generate, m)?)?;
    m.add_function(wrap_pyfunction!(replay_requests, m)?)?;
    Ok(())
}
