//! Parquet tables as LeRobot writes them (pyarrow through `datasets` or pandas), read with the
//! `parquet`/`arrow` crates: whole numeric and string columns, and chosen rows of a column.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection,
    RowSelector,
};
use parquet::arrow::ProjectionMask;

use crate::error::{DataError, Result};

/// An opened parquet file: its path and footer, read once.
#[derive(Clone)]
pub struct Table {
    /// The file.
    pub path: PathBuf,
    meta: ArrowReaderMetadata,
}

impl std::fmt::Debug for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Table({})", self.path.display())
    }
}

fn pq_err(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::field(path, "<parquet>", e.to_string())
}

/// Runs `f`, turning a panic inside the parquet or arrow crates (a malformed file can reach
/// one) into an error that names the file.
fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let what = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        Err(pq_err(path, format!("malformed parquet file ({what})")))
    })
}

/// Values of one column, flattened: `width` values per row.
#[derive(Debug, Clone, PartialEq)]
pub struct Numbers {
    /// Row-major values.
    pub values: Vec<f64>,
    /// Values per row.
    pub width: usize,
}

/// Every column chunk's pages must lie inside the file: the parquet crate asserts this
/// rather than returning an error.
fn check_chunks(
    path: &Path,
    meta: &parquet::file::metadata::ParquetMetaData,
    size: u64,
) -> Result<()> {
    for (g, rg) in meta.row_groups().iter().enumerate() {
        for c in rg.columns() {
            let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset());
            let (start, len) = (start.min(c.data_page_offset()), c.compressed_size());
            let inside = start >= 0
                && c.data_page_offset() >= 0
                && len >= 0
                && (start as u64)
                    .checked_add(len as u64)
                    .is_some_and(|end| end <= size);
            if !inside {
                return Err(DataError::field(
                    path,
                    c.column_path().string(),
                    format!(
                        "row group {g}: the column chunk claims bytes {start}..+{len} of a file \
                         of {size}"
                    ),
                ));
            }
        }
    }
    Ok(())
}

impl Table {
    /// Opens `path` and reads its footer.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        let size = file.metadata().map_err(|e| DataError::io(path, e))?.len();
        // The column types come from the parquet schema, not from the IPC-encoded
        // `ARROW:schema` copy in the footer, whose decoder panics on a damaged one.
        let options = ArrowReaderOptions::new().with_skip_arrow_metadata(true);
        let meta = guarded(path, || {
            ArrowReaderMetadata::load(&file, options).map_err(|e| pq_err(path, e))
        })?;
        check_chunks(path, meta.metadata(), size)?;
        Ok(Self {
            path: path.to_path_buf(),
            meta,
        })
    }

    /// Rows in the file.
    pub fn rows(&self) -> usize {
        self.meta.metadata().file_metadata().num_rows().max(0) as usize
    }

    /// The top-level column names.
    pub fn columns(&self) -> Vec<String> {
        self.meta
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect()
    }

    /// Whether a top-level column is named `name`.
    pub fn has(&self, name: &str) -> bool {
        self.meta.schema().index_of(name).is_ok()
    }

    /// Reads the top-level columns `names` of rows `rows` (all rows when None) as one array per
    /// name.
    pub fn read(
        &self,
        names: &[&str],
        rows: Option<std::ops::Range<usize>>,
    ) -> Result<Vec<ArrayRef>> {
        let path = &self.path;
        let schema = self.meta.schema().clone();
        let mut roots = Vec::new();
        for n in names {
            let i = schema.index_of(n).map_err(|_| {
                DataError::field(
                    path,
                    *n,
                    format!(
                        "no such column (the file has: {})",
                        self.columns().join(", ")
                    ),
                )
            })?;
            roots.push(i);
        }
        guarded(path, || {
            let file = File::open(path).map_err(|e| DataError::io(path, e))?;
            let builder =
                ParquetRecordBatchReaderBuilder::new_with_metadata(file, self.meta.clone());
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots.iter().copied());
            let mut builder = builder.with_projection(mask).with_batch_size(8192);
            if let Some(r) = &rows {
                let total = self.rows();
                if r.end > total || r.start > r.end {
                    return Err(pq_err(
                        path,
                        format!("rows {}..{} of a file of {total}", r.start, r.end),
                    ));
                }
                builder = builder.with_row_selection(RowSelection::from(vec![
                    RowSelector::skip(r.start),
                    RowSelector::select(r.end - r.start),
                ]));
            }
            let reader = builder.build().map_err(|e| pq_err(path, e))?;
            let batches: Vec<RecordBatch> = reader
                .collect::<std::result::Result<_, _>>()
                .map_err(|e| pq_err(path, e))?;
            // Projection keeps the file's column order; answer in the order asked.
            let mut out = Vec::new();
            for n in names {
                let parts: Vec<ArrayRef> = batches
                    .iter()
                    .map(|b| {
                        b.column_by_name(n)
                            .cloned()
                            .ok_or_else(|| DataError::field(path, *n, "missing from a batch"))
                    })
                    .collect::<Result<_>>()?;
                let refs: Vec<&dyn Array> = parts.iter().map(|a| a.as_ref()).collect();
                out.push(if refs.is_empty() {
                    arrow_array::new_empty_array(
                        schema.field_with_name(n).expect("checked").data_type(),
                    )
                } else {
                    arrow_select::concat::concat(&refs).map_err(|e| pq_err(path, e))?
                });
            }
            Ok(out)
        })
    }

    /// Column `name` as numbers: a scalar column has width 1, a list column the lists' common
    /// length.
    pub fn numbers(&self, name: &str) -> Result<Numbers> {
        let col = self.read(&[name], None)?.remove(0);
        numbers(&col, &self.path, name)
    }

    /// Column `name` as integers (exactly: any integer type).
    pub fn integers(&self, name: &str) -> Result<Vec<i64>> {
        let col = self.read(&[name], None)?.remove(0);
        integers(&col, &self.path, name)
    }

    /// Column `name` as strings.
    pub fn strings(&self, name: &str) -> Result<Vec<String>> {
        let col = self.read(&[name], None)?.remove(0);
        strings(&col, &self.path, name)
    }
}

fn wrong(path: &Path, name: &str, what: &str, t: &DataType) -> DataError {
    DataError::field(path, name, format!("expected {what}, found {t}"))
}

/// The values of a numeric column (scalars, lists or fixed-size lists of any number type).
pub fn numbers(col: &ArrayRef, path: &Path, name: &str) -> Result<Numbers> {
    let rows = col.len();
    let (values, width): (ArrayRef, Option<usize>) = match col.data_type() {
        DataType::FixedSizeList(_, n) => {
            (col.as_fixed_size_list().values().clone(), Some(*n as usize))
        }
        DataType::List(_) => flat_list(col.as_list::<i32>(), path, name)?,
        DataType::LargeList(_) => flat_list(col.as_list::<i64>(), path, name)?,
        t if t.is_numeric() || *t == DataType::Boolean => (col.clone(), Some(1)),
        t => return Err(wrong(path, name, "a number or a list of numbers", t)),
    };
    if col.null_count() > 0 || values.null_count() > 0 {
        return Err(DataError::field(path, name, "holds null values"));
    }
    let width = width.unwrap_or(0);
    let cast = arrow_cast::cast(&values, &DataType::Float64)
        .map_err(|_| wrong(path, name, "numbers", values.data_type()))?;
    let v = cast
        .as_primitive::<arrow_array::types::Float64Type>()
        .values()
        .to_vec();
    if v.len() != rows * width {
        return Err(DataError::field(
            path,
            name,
            format!("{} values for {rows} rows of {width}", v.len()),
        ));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(DataError::field(
            path,
            name,
            format!("row {} holds {} (not finite)", i / width.max(1), v[i]),
        ));
    }
    Ok(Numbers { values: v, width })
}

/// The values of a list column as one flat array, and the lists' common length.
fn flat_list<O: arrow_array::OffsetSizeTrait>(
    l: &arrow_array::GenericListArray<O>,
    path: &Path,
    name: &str,
) -> Result<(ArrayRef, Option<usize>)> {
    let offsets: Vec<usize> = l.value_offsets().iter().map(|o| o.as_usize()).collect();
    let w = list_width(offsets.windows(2).map(|w| w[1] - w[0]), path, name)?;
    let (start, end) = (offsets[0], *offsets.last().expect("offsets"));
    Ok((l.values().slice(start, end - start), w))
}

fn list_width(
    mut lens: impl Iterator<Item = usize>,
    path: &Path,
    name: &str,
) -> Result<Option<usize>> {
    let Some(first) = lens.next() else {
        return Ok(Some(0));
    };
    for (i, l) in lens.enumerate() {
        if l != first {
            return Err(DataError::field(
                path,
                name,
                format!("row {} has {l} values, row 0 has {first}", i + 1),
            ));
        }
    }
    Ok(Some(first))
}

/// The values of an integer column.
pub fn integers(col: &ArrayRef, path: &Path, name: &str) -> Result<Vec<i64>> {
    if !col.data_type().is_integer() {
        return Err(wrong(path, name, "integers", col.data_type()));
    }
    if col.null_count() > 0 {
        return Err(DataError::field(path, name, "holds null values"));
    }
    let cast = arrow_cast::cast(col, &DataType::Int64)
        .map_err(|e| DataError::field(path, name, e.to_string()))?;
    Ok(cast
        .as_primitive::<arrow_array::types::Int64Type>()
        .values()
        .to_vec())
}

/// The values of a string column.
pub fn strings(col: &ArrayRef, path: &Path, name: &str) -> Result<Vec<String>> {
    let get = |i: usize| -> Option<String> {
        match col.data_type() {
            DataType::Utf8 => Some(col.as_string::<i32>().value(i).to_string()),
            DataType::LargeUtf8 => Some(col.as_string::<i64>().value(i).to_string()),
            DataType::Utf8View => Some(col.as_string_view().value(i).to_string()),
            _ => None,
        }
    };
    if col.null_count() > 0 {
        return Err(DataError::field(path, name, "holds null values"));
    }
    (0..col.len())
        .map(|i| get(i).ok_or_else(|| wrong(path, name, "strings", col.data_type())))
        .collect()
}

/// The values of a list-of-strings column (an episode's `tasks`).
pub fn string_lists(col: &ArrayRef, path: &Path, name: &str) -> Result<Vec<Vec<String>>> {
    let (offsets, values): (Vec<usize>, ArrayRef) = match col.data_type() {
        DataType::List(_) => {
            let l = col.as_list::<i32>();
            (
                l.value_offsets().iter().map(|&o| o as usize).collect(),
                l.values().clone(),
            )
        }
        DataType::LargeList(_) => {
            let l = col.as_list::<i64>();
            (
                l.value_offsets().iter().map(|&o| o as usize).collect(),
                l.values().clone(),
            )
        }
        t => return Err(wrong(path, name, "a list of strings", t)),
    };
    let all = strings(&values, path, name)?;
    Ok(offsets
        .windows(2)
        .map(|w| {
            all.get(w[0]..w[1])
                .map(<[String]>::to_vec)
                .unwrap_or_default()
        })
        .collect())
}

/// The encoded image bytes of an `image` feature column (`struct<bytes: binary, path: string>`,
/// as `datasets` stores images), one per row.
pub fn image_bytes(col: &ArrayRef, path: &Path, name: &str) -> Result<Vec<Vec<u8>>> {
    let DataType::Struct(_) = col.data_type() else {
        return Err(wrong(
            path,
            name,
            "an image struct<bytes, path>",
            col.data_type(),
        ));
    };
    let s = col.as_struct();
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| DataError::field(path, name, "the image struct has no `bytes` field"))?;
    let get = |i: usize| -> Option<Vec<u8>> {
        if bytes.is_null(i) {
            return None;
        }
        match bytes.data_type() {
            DataType::Binary => Some(bytes.as_binary::<i32>().value(i).to_vec()),
            DataType::LargeBinary => Some(bytes.as_binary::<i64>().value(i).to_vec()),
            DataType::BinaryView => Some(bytes.as_binary_view().value(i).to_vec()),
            _ => None,
        }
    };
    (0..s.len())
        .map(|i| {
            get(i).ok_or_else(|| {
                DataError::field(
                    path,
                    name,
                    format!(
                        "row {i}: no image bytes (a {} field, or an image stored by path only)",
                        bytes.data_type()
                    ),
                )
            })
        })
        .collect()
}
