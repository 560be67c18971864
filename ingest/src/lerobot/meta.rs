//! The dataset's metadata files: `info.json` and `stats.json` beside the
//! two tables LeRobot indexes the data with, `tasks.parquet` (read with
//! pandas) and the episodes table (read with Hugging Face `datasets`).

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Builder, Int64Builder, ListBuilder, RecordBatch, StringBuilder};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use serde_json::{Value, json};

use super::stats::{QUANTILES, Summary};
use super::{CHUNKS_SIZE, Camera, EpisodeRow, ExportError, io, parquet_error};

pub(super) fn write_json(path: &Path, v: &Value) -> Result<(), ExportError> {
    let text = serde_json::to_string_pretty(v).unwrap_or_default();
    std::fs::write(path, text + "\n").map_err(io(path))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), ExportError> {
    let file = File::create(path).map_err(io(path))?;
    let mut w = ArrowWriter::try_new(file, batch.schema(), None).map_err(parquet_error(path))?;
    w.write(batch).map_err(parquet_error(path))?;
    w.into_inner().map_err(parquet_error(path))?;
    Ok(())
}

fn batch(path: &Path, schema: Schema, columns: Vec<ArrayRef>) -> Result<RecordBatch, ExportError> {
    RecordBatch::try_new(Arc::new(schema), columns).map_err(|e| ExportError::Parquet {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// `meta/tasks.parquet` as pandas writes a frame indexed by the task
/// string: without the pandas metadata LeRobot reads the task as a number.
pub(super) fn write_tasks(path: &Path, tasks: &[String]) -> Result<(), ExportError> {
    let mut index = Int64Builder::new();
    let mut names = StringBuilder::new();
    for (i, t) in tasks.iter().enumerate() {
        index.append_value(i as i64);
        names.append_value(t);
    }
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ]
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ])
    .with_metadata([("pandas".to_owned(), pandas.to_string())].into());
    let b = batch(
        path,
        schema,
        vec![Arc::new(index.finish()), Arc::new(names.finish())],
    )?;
    write_parquet(path, &b)
}

/// `meta/episodes`: where each episode's rows are, and its statistics.
pub(super) fn write_episodes(
    path: &Path,
    episodes: &[EpisodeRow],
    cameras: &[Camera],
) -> Result<(), ExportError> {
    let int = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
        let mut b = Int64Builder::new();
        for e in episodes {
            b.append_value(f(e));
        }
        Arc::new(b.finish())
    };
    let mut fields = vec![Field::new("episode_index", DataType::Int64, true)];
    let mut columns = vec![int(&|e| e.index as i64)];
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for e in episodes {
        tasks.values().append_value(&e.task);
        tasks.append(true);
    }
    let tasks = tasks.finish();
    fields.push(Field::new("tasks", tasks.data_type().clone(), true));
    columns.push(Arc::new(tasks));
    for (name, f) in [
        (
            "length",
            &(|e: &EpisodeRow| e.length as i64) as &dyn Fn(&EpisodeRow) -> i64,
        ),
        ("data/chunk_index", &|e: &EpisodeRow| {
            (e.file / CHUNKS_SIZE) as i64
        }),
        ("data/file_index", &|e: &EpisodeRow| (e.file % CHUNKS_SIZE) as i64),
        ("dataset_from_index", &|e: &EpisodeRow| e.from as i64),
        ("dataset_to_index", &|e: &EpisodeRow| (e.from + e.length) as i64),
    ] {
        fields.push(Field::new(name, DataType::Int64, true));
        columns.push(int(f));
    }
    let summaries: Vec<Vec<(String, Summary, bool, bool)>> =
        episodes.iter().map(|e| e.stats.summaries(cameras)).collect();
    let keys = summaries.first().map_or(0, Vec::len);
    for f in 0..keys {
        let (key, _, integer, image) = &summaries[0][f];
        let mut stat_columns: Vec<(&str, Vec<&[f64]>, bool)> = vec![
            (
                "min",
                summaries.iter().map(|s| &s[f].1.min[..]).collect(),
                *integer,
            ),
            (
                "max",
                summaries.iter().map(|s| &s[f].1.max[..]).collect(),
                *integer,
            ),
            (
                "mean",
                summaries.iter().map(|s| &s[f].1.mean[..]).collect(),
                false,
            ),
            ("std", summaries.iter().map(|s| &s[f].1.std[..]).collect(), false),
        ];
        for (q, (name, _)) in QUANTILES.iter().enumerate() {
            stat_columns.push((
                name,
                summaries.iter().map(|s| &s[f].1.quantiles[q][..]).collect(),
                false,
            ));
        }
        for (stat, values, as_int) in stat_columns {
            let col = stat_column(&values, as_int, *image);
            fields.push(Field::new(
                format!("stats/{key}/{stat}"),
                col.data_type().clone(),
                true,
            ));
            columns.push(col);
            if stat == "std" {
                let mut b = ListBuilder::new(Int64Builder::new());
                for s in &summaries {
                    b.values().append_value(s[f].1.count as i64);
                    b.append(true);
                }
                let col: ArrayRef = Arc::new(b.finish());
                fields.push(Field::new(
                    format!("stats/{key}/count"),
                    col.data_type().clone(),
                    true,
                ));
                columns.push(col);
            }
        }
    }
    fields.push(Field::new("meta/episodes/chunk_index", DataType::Int64, true));
    columns.push(int(&|_| 0));
    fields.push(Field::new("meta/episodes/file_index", DataType::Int64, true));
    columns.push(int(&|_| 0));
    let b = batch(path, Schema::new(fields), columns)?;
    write_parquet(path, &b)
}

/// One statistic over episodes: `list<double>` (`list<int64>` for an
/// integer feature's min and max), `list<list<list<double>>>` (C, 1, 1)
/// for an image.
fn stat_column(values: &[&[f64]], integer: bool, image: bool) -> ArrayRef {
    if image {
        let mut b = ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
        for v in values {
            for x in v.iter() {
                b.values().values().values().append_value(*x);
                b.values().values().append(true);
                b.values().append(true);
            }
            b.append(true);
        }
        return Arc::new(b.finish());
    }
    if integer {
        let mut b = ListBuilder::new(Int64Builder::new());
        for v in values {
            for x in v.iter() {
                b.values().append_value(*x as i64);
            }
            b.append(true);
        }
        return Arc::new(b.finish());
    }
    let mut b = ListBuilder::new(Float64Builder::new());
    for v in values {
        for x in v.iter() {
            b.values().append_value(*x);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

pub(super) fn dir_size(dir: &Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    rd.flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_size(&e.path()),
            _ => e.metadata().map_or(0, |m| m.len()),
        })
        .sum()
}
