//! Columns of LeRobot's parquet files as plain vectors: numeric features (a scalar, a
//! fixed-size list or a list of floats or integers per row) as `f32` rows, integer columns as
//! `i64`, string columns as text.

use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::data::replay_buffer::dataset_err;
use crate::error::Result;

/// The record batches of the columns `columns` of one parquet file (every column when both
/// lists are empty), and of those of `optional` the file has; a missing column of `columns` is
/// an error naming it.
pub(super) fn read_columns(
    path: &Path,
    columns: &[&str],
    optional: &[&str],
) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| dataset_err(path, format!("cannot open: {e}")))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| dataset_err(path, format!("not a parquet file: {e}")))?;
    let schema = builder.schema().clone();
    let builder = if columns.is_empty() && optional.is_empty() {
        builder
    } else {
        let mut roots: Vec<usize> = optional
            .iter()
            .filter_map(|c| schema.index_of(c).ok())
            .collect();
        for c in columns {
            let i = schema.index_of(c).map_err(|_| {
                dataset_err(
                    path,
                    format!(
                        "has no column `{c}` (columns: {})",
                        schema
                            .fields()
                            .iter()
                            .map(|f| f.name().as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                )
            })?;
            roots.push(i);
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        builder.with_projection(mask)
    };
    let reader = builder
        .build()
        .map_err(|e| dataset_err(path, format!("cannot read: {e}")))?;
    reader
        .map(|b| b.map_err(|e| dataset_err(path, format!("cannot decode a row group: {e}"))))
        .collect()
}

/// The column `name` of `batches`.
fn column<'a>(batches: &'a [RecordBatch], name: &str) -> impl Iterator<Item = &'a ArrayRef> {
    let name = name.to_string();
    batches.iter().filter_map(move |b| b.column_by_name(&name))
}

/// Values of a numeric array as `f64` (floats and integers of the common widths, booleans).
fn numbers(a: &dyn Array) -> Option<Vec<f64>> {
    Some(match a.data_type() {
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Int64 => a
            .as_primitive::<Int64Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Int32 => a
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Boolean => a
            .as_boolean()
            .iter()
            .map(|v| v.map_or(0.0, |b| b as u8 as f64))
            .collect(),
        _ => return None,
    })
}

/// The values of a (nested) list array, flattened in row-major order: lists, large lists and
/// fixed-size lists of lists ... of numbers (LeRobot stores a `[256, 3]` feature as a list of
/// lists).
fn flatten(a: &dyn Array) -> std::result::Result<Vec<f64>, String> {
    match a.data_type() {
        DataType::FixedSizeList(_, n) => {
            let l = a.as_fixed_size_list();
            let n = *n as usize;
            flatten(l.values().slice(l.offset() * n, l.len() * n).as_ref())
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let o = l.value_offsets();
            let (s, e) = (o[0] as usize, o[o.len() - 1] as usize);
            flatten(l.values().slice(s, e - s).as_ref())
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let o = l.value_offsets();
            let (s, e) = (o[0] as usize, o[o.len() - 1] as usize);
            flatten(l.values().slice(s, e - s).as_ref())
        }
        t => numbers(a).ok_or_else(|| format!("unsupported type {t}")),
    }
}

/// The column `name` of `batches` as `f32` rows of `width` values (`[rows, width]` flat): a
/// scalar column (`width` 1), or a (nested, fixed-size or not) list of `width` values per row.
pub(super) fn f32_rows(
    batches: &[RecordBatch],
    name: &str,
    width: usize,
    file: &Path,
) -> Result<Vec<f32>> {
    let mut out = Vec::new();
    for a in column(batches, name) {
        let bad = |what: String| dataset_err(file, format!("column `{name}`: {what}"));
        if a.null_count() > 0 {
            return Err(bad(format!("{} rows are null", a.null_count())));
        }
        let values = flatten(a.as_ref()).map_err(&bad)?;
        if values.len() != a.len() * width {
            return Err(bad(format!(
                "{} values in {} rows, info.json's shape says {width} per row",
                values.len(),
                a.len()
            )));
        }
        out.extend(values.into_iter().map(|v| v as f32));
    }
    Ok(out)
}

/// The integer column `name` of `batches`.
pub(super) fn i64_column(batches: &[RecordBatch], name: &str, file: &Path) -> Result<Vec<i64>> {
    let mut out = Vec::new();
    for a in column(batches, name) {
        let v = numbers(a.as_ref()).ok_or_else(|| {
            dataset_err(
                file,
                format!(
                    "column `{name}` has type {}, expected integers",
                    a.data_type()
                ),
            )
        })?;
        out.extend(v.into_iter().map(|x| x as i64));
    }
    Ok(out)
}

/// The string column `name` of `batches` (utf8 or large utf8).
pub(super) fn string_column(
    batches: &[RecordBatch],
    name: &str,
    file: &Path,
) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for a in column(batches, name) {
        match a.data_type() {
            DataType::Utf8 => out.extend(
                a.as_string::<i32>()
                    .iter()
                    .map(|s| s.unwrap_or("").to_string()),
            ),
            DataType::LargeUtf8 => out.extend(
                a.as_string::<i64>()
                    .iter()
                    .map(|s| s.unwrap_or("").to_string()),
            ),
            t => {
                return Err(dataset_err(
                    file,
                    format!("column `{name}` has type {t}, expected strings"),
                ))
            }
        }
    }
    Ok(out)
}

/// Every column name of `batches`' schema.
pub(super) fn column_names(batches: &[RecordBatch]) -> Vec<String> {
    batches
        .first()
        .map(|b| {
            b.schema()
                .fields()
                .iter()
                .map(|f| f.name().clone())
                .collect()
        })
        .unwrap_or_default()
}
