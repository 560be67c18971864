//! The predictions file `mp-infer --out` writes and `mp-datasets score`
//! reads: one row per episode, step and phase, as Parquet, so that the
//! same tools that read the demo library read the policy's output.
//!
//! Columns: `episode` (the log's path as given), `task`, `step` (1-based),
//! `phase`, `key`, `tcp` (16 float64, row-major, null when there is no
//! confident action), `fitness`, `demo` (the chosen demo's episode id),
//! `expert` (the log's own keyframe pose, when it holds one), `message`
//! (why there is no pose, null otherwise), and for a scene without labels
//! `object_instance`, `placement_instance` (the instances taken for the
//! two parts) and `choice_margin` (how much better that pair matched the
//! demos than the runner-up); null otherwise, and absent from older files.
//! `candidates` lists every demo registered for the row's key (`demo`,
//! `fitness`, `score`; the lowest score is chosen), so that a wrong choice
//! of demo can be told from a wrong registration; empty in older files.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, Float64Array, Float64Builder, ListArray, RecordBatch, StringArray, StructArray,
    UInt32Builder,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Fields, Float64Type, Schema, UInt32Type};

use crate::columns::{Columns, poses, read_batches, strings, write_atomic};
use crate::store::StoreError;
use crate::{Phase, Pose};

#[derive(Clone, Debug, PartialEq)]
pub struct PredictionRecord {
    pub episode: String,
    pub task: String,
    pub step: u32,
    pub phase: Phase,
    pub key: String,
    pub tcp: Option<Pose>,
    pub fitness: f64,
    pub demo: String,
    pub expert: Option<Pose>,
    pub message: Option<String>,
    pub object_instance: Option<u32>,
    pub placement_instance: Option<u32>,
    pub choice_margin: Option<f64>,
    pub candidates: Vec<DemoCandidate>,
}

/// One demo registered for a prediction's key, as the policy ranked it.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoCandidate {
    pub demo: String,
    /// Mean fitness of its registered parts.
    pub fitness: f64,
    /// Mean ranking cost of its registered parts (lower is better).
    pub score: f64,
}

fn candidate_fields() -> Fields {
    Fields::from(vec![
        Field::new("demo", DataType::Utf8, false),
        Field::new("fitness", DataType::Float64, false),
        Field::new("score", DataType::Float64, false),
    ])
}

/// The `candidates` column: a list of (demo, fitness, score) per row.
fn candidates_column(rows: &[PredictionRecord]) -> Result<ArrayRef, arrow::error::ArrowError> {
    let all: Vec<&DemoCandidate> = rows.iter().flat_map(|r| &r.candidates).collect();
    let values: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(
            all.iter().map(|c| c.demo.as_str()).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            all.iter().map(|c| c.fitness).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            all.iter().map(|c| c.score).collect::<Vec<_>>(),
        )),
    ];
    let fields = candidate_fields();
    let entries = StructArray::try_new(fields.clone(), values, None)?;
    let item = Arc::new(Field::new("item", DataType::Struct(fields), false));
    let offsets = OffsetBuffer::from_lengths(rows.iter().map(|r| r.candidates.len()));
    Ok(Arc::new(ListArray::try_new(
        item,
        offsets,
        Arc::new(entries),
        None,
    )?))
}

/// Row `i`'s candidates, from a `candidates` column of the file's schema
/// (a column of another shape is an error, not an empty list: a file
/// rewritten by another tool would otherwise lose them silently). An
/// entry with a null field is left out.
fn candidates_at(column: &ListArray, i: usize, c: &Columns) -> Result<Vec<DemoCandidate>, StoreError> {
    if column.is_null(i) {
        return Ok(Vec::new());
    }
    let entries = column.value(i);
    let bad = || c.missing("candidates");
    let entries = entries.as_struct_opt().ok_or_else(bad)?;
    let floats = |name: &str| {
        entries
            .column_by_name(name)
            .and_then(|a| a.as_primitive_opt::<Float64Type>())
            .ok_or_else(bad)
    };
    let demo = entries
        .column_by_name("demo")
        .and_then(|a| a.as_string_opt::<i32>())
        .ok_or_else(bad)?;
    let (fitness, score) = (floats("fitness")?, floats("score")?);
    Ok((0..entries.len())
        .filter(|&k| entries.is_valid(k) && demo.is_valid(k) && fitness.is_valid(k) && score.is_valid(k))
        .map(|k| DemoCandidate {
            demo: demo.value(k).to_owned(),
            fitness: fitness.value(k),
            score: score.value(k),
        })
        .collect())
}

/// The predictions as one Arrow batch, in the file's schema.
pub fn to_batch(rows: &[PredictionRecord]) -> Result<RecordBatch, arrow::error::ArrowError> {
    let some = |f: fn(&PredictionRecord) -> String| strings(rows.iter().map(|r| Some(f(r))));
    let mut step = UInt32Builder::new();
    let mut fitness = Float64Builder::new();
    let (mut object, mut placement, mut margin) =
        (UInt32Builder::new(), UInt32Builder::new(), Float64Builder::new());
    for r in rows {
        step.append_value(r.step);
        fitness.append_value(r.fitness);
        object.append_option(r.object_instance);
        placement.append_option(r.placement_instance);
        // An unrivalled choice's margin is infinite: null, not a number
        // no reader can plot.
        margin.append_option(r.choice_margin.filter(|m| m.is_finite()));
    }
    let columns: Vec<(&str, ArrayRef, bool)> = vec![
        ("episode", some(|r| r.episode.clone()), false),
        ("task", some(|r| r.task.clone()), false),
        ("step", Arc::new(step.finish()), false),
        ("phase", some(|r| r.phase.name().to_owned()), false),
        ("key", some(|r| r.key.clone()), false),
        ("tcp", poses(rows.iter().map(|r| r.tcp))?, true),
        ("fitness", Arc::new(fitness.finish()), false),
        ("demo", some(|r| r.demo.clone()), false),
        ("expert", poses(rows.iter().map(|r| r.expert))?, true),
        ("message", strings(rows.iter().map(|r| r.message.clone())), true),
        ("object_instance", Arc::new(object.finish()), true),
        ("placement_instance", Arc::new(placement.finish()), true),
        ("choice_margin", Arc::new(margin.finish()), true),
        ("candidates", candidates_column(rows)?, false),
    ];
    let schema = Schema::new(
        columns
            .iter()
            .map(|(n, a, null)| Field::new(*n, a.data_type().clone(), *null))
            .collect::<Vec<_>>(),
    );
    RecordBatch::try_new(Arc::new(schema), columns.into_iter().map(|c| c.1).collect())
}

/// Writes `rows` to `path` atomically (a temporary file, then a rename).
pub fn write(path: &Path, rows: &[PredictionRecord]) -> Result<(), StoreError> {
    let batch = to_batch(rows).map_err(|e| StoreError::Parquet {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    write_atomic(path, &path.with_file_name(format!(".{name}.tmp")), &batch, None)
}

/// Reads a predictions file back.
pub fn read(path: &Path) -> Result<Vec<PredictionRecord>, StoreError> {
    let mut out = Vec::new();
    for batch in read_batches(path)? {
        let c = Columns { batch: &batch, path };
        let (episode, task, phase, key, demo, message) = (
            c.strings("episode")?,
            c.strings("task")?,
            c.strings("phase")?,
            c.strings("key")?,
            c.strings("demo")?,
            c.strings("message")?,
        );
        let (tcp, expert) = (c.poses("tcp")?, c.poses("expert")?);
        let step = c
            .get("step")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| c.missing("step"))?;
        let fitness = c
            .get("fitness")?
            .as_primitive_opt::<Float64Type>()
            .ok_or_else(|| c.missing("fitness"))?;
        // Files from before mask-free scenes have no choice columns.
        let id = |name: &str| {
            batch
                .column_by_name(name)
                .and_then(|a| a.as_primitive_opt::<UInt32Type>())
        };
        let (object, placement) = (id("object_instance"), id("placement_instance"));
        let margin = batch
            .column_by_name("choice_margin")
            .and_then(|a| a.as_primitive_opt::<Float64Type>());
        // Files from before the candidates have none.
        let candidates = match batch.column_by_name("candidates") {
            None => None,
            Some(a) => Some(a.as_list_opt::<i32>().ok_or_else(|| c.missing("candidates"))?),
        };
        let at_u32 =
            |a: Option<&arrow::array::UInt32Array>, i: usize| a.filter(|a| !a.is_null(i)).map(|a| a.value(i));
        for i in 0..batch.num_rows() {
            out.push(PredictionRecord {
                episode: episode[i].clone().unwrap_or_default(),
                task: task[i].clone().unwrap_or_default(),
                step: step.value(i),
                phase: phase[i]
                    .as_deref()
                    .and_then(Phase::parse)
                    .ok_or_else(|| StoreError::Parquet {
                        path: path.to_owned(),
                        message: format!("row {i}: phase {:?} is not pick, preplace or place", phase[i]),
                    })?,
                key: key[i].clone().unwrap_or_default(),
                tcp: tcp[i],
                fitness: fitness.value(i),
                demo: demo[i].clone().unwrap_or_default(),
                expert: expert[i],
                message: message[i].clone(),
                object_instance: at_u32(object, i),
                placement_instance: at_u32(placement, i),
                choice_margin: margin.filter(|a| !a.is_null(i)).map(|a| a.value(i)),
                candidates: match candidates {
                    Some(list) => candidates_at(list, i, &c)?,
                    None => Vec::new(),
                },
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A pick row with `tcp` and nothing else of note.
    fn pick(tcp: Option<Pose>) -> PredictionRecord {
        PredictionRecord {
            episode: "a.mcap".into(),
            task: "t".into(),
            step: 1,
            phase: Phase::Pick,
            key: "k".into(),
            tcp,
            fitness: 0.9,
            demo: "d".into(),
            expert: None,
            message: None,
            object_instance: None,
            placement_instance: None,
            choice_margin: None,
            candidates: Vec::new(),
        }
    }

    #[test]
    fn predictions_round_trip_with_nulls() {
        let p = Pose::from_parts(
            Translation3::new(0.1, -0.2, 0.3),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        );
        let rows = vec![
            PredictionRecord {
                episode: "a.mcap".into(),
                task: "t".into(),
                step: 1,
                phase: Phase::Pick,
                key: "pick up the x".into(),
                tcp: Some(p),
                fitness: 0.8,
                demo: "d-1".into(),
                expert: None,
                message: None,
                object_instance: Some(3),
                placement_instance: Some(1),
                choice_margin: Some(0.5),
                candidates: vec![
                    DemoCandidate {
                        demo: "d-1".into(),
                        fitness: 0.8,
                        score: 0.004,
                    },
                    DemoCandidate {
                        demo: "d-2".into(),
                        fitness: 0.9,
                        score: 0.005,
                    },
                ],
            },
            PredictionRecord {
                episode: "b.mcap".into(),
                task: "t".into(),
                step: 2,
                phase: Phase::Place,
                key: "place the x on the y".into(),
                tcp: None,
                fitness: 0.1,
                demo: String::new(),
                expert: Some(p),
                message: Some("no confident action".into()),
                object_instance: None,
                placement_instance: None,
                choice_margin: None,
                candidates: Vec::new(),
            },
        ];
        let dir = std::env::temp_dir().join(format!("mp-pred-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.parquet");
        write(&f, &rows).unwrap();
        let back = read(&f).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].tcp, None);
        assert_eq!(back[1].message.as_deref(), Some("no confident action"));
        let e = back[0].tcp.unwrap().inverse() * p;
        assert!(e.translation.vector.norm() < 1e-12 && e.rotation.angle() < 1e-9);
        assert!(back[1].expert.is_some() && back[0].expert.is_none());
        assert_eq!(
            (
                back[0].object_instance,
                back[0].placement_instance,
                back[0].choice_margin
            ),
            (Some(3), Some(1), Some(0.5))
        );
        assert_eq!((back[1].object_instance, back[1].choice_margin), (None, None));
        assert_eq!(back[0].candidates, rows[0].candidates);
        assert!(back[1].candidates.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_pose_that_is_not_finite_is_never_written() {
        let mut bad = Pose::identity();
        bad.translation.vector.x = f64::NAN;
        let row = pick(Some(bad));
        let dir = std::env::temp_dir().join(format!("mp-pred-nan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.parquet");
        let err = write(&f, &[row]).unwrap_err().to_string();
        assert!(err.contains("not finite") && err.contains("p.parquet"), "{err}");
        assert!(!f.exists(), "nothing written");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_candidates_column_of_another_shape_is_an_error_not_an_empty_list() {
        let row = pick(None);
        let batch = to_batch(&[row]).unwrap();
        // As another tool might rewrite it: the list flattened to text.
        let at = batch.schema().index_of("candidates").unwrap();
        let mut columns = batch.columns().to_vec();
        columns[at] = Arc::new(StringArray::from(vec!["d 0.9 0.004"]));
        let mut fields: Vec<Field> = batch
            .schema()
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        fields[at] = Field::new("candidates", DataType::Utf8, false);
        let rewritten = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap();
        let dir = std::env::temp_dir().join(format!("mp-pred-shape-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.parquet");
        crate::columns::write_atomic(&f, &dir.join(".p.tmp"), &rewritten, None).unwrap();
        let err = read(&f).unwrap_err().to_string();
        assert!(err.contains("candidates") && err.contains("p.parquet"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
