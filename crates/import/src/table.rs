//! Parquet tables as the devkit's pandas sees them: whole files (or zip members) read into
//! named columns. Numeric columns are cast to the type the importer computes in (int64
//! timestamps, float64 values); a missing column or a non-numeric one is an error naming the file.

use crate::ImportError;
use arrow_array::{Array, ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::DataType;
use bytes::Bytes;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// A parquet file held in memory, decoded into record batches.
pub struct Table {
    /// What the error messages call it: `path` or `zip!member`.
    pub name: String,
    batches: Vec<RecordBatch>,
}

impl Table {
    pub fn from_bytes(name: &str, bytes: Bytes) -> Result<Self, ImportError> {
        let err = |e: &dyn std::fmt::Display| ImportError::file(name, format!("not a readable parquet file: {e}"));
        let reader =
            ParquetRecordBatchReaderBuilder::try_new(bytes).map_err(|e| err(&e))?.build().map_err(|e| err(&e))?;
        let batches = reader.collect::<Result<Vec<_>, _>>().map_err(|e| err(&e))?;
        Ok(Self { name: name.to_string(), batches })
    }

    pub fn from_path(path: &std::path::Path) -> Result<Self, ImportError> {
        let bytes = std::fs::read(path).map_err(|e| ImportError::file(&path.display().to_string(), e))?;
        Self::from_bytes(&path.display().to_string(), Bytes::from(bytes))
    }

    pub fn rows(&self) -> usize {
        self.batches.iter().map(|b| b.num_rows()).sum()
    }

    pub fn has_column(&self, name: &str) -> bool {
        self.batches.first().is_some_and(|b| b.schema().column_with_name(name).is_some())
    }

    fn arrays(&self, column: &str) -> Result<Vec<ArrayRef>, ImportError> {
        let have = || {
            self.batches
                .first()
                .map(|b| b.schema().fields().iter().map(|f| f.name().clone()).collect::<Vec<_>>().join(", "))
                .unwrap_or_default()
        };
        self.batches
            .iter()
            .map(|b| {
                b.column_by_name(column).cloned().ok_or_else(|| {
                    ImportError::file(&self.name, format!("missing column {column:?} (has: {})", have()))
                })
            })
            .collect()
    }

    fn cast(&self, column: &str, to: &DataType) -> Result<Vec<ArrayRef>, ImportError> {
        let mut out = Vec::new();
        for a in self.arrays(column)? {
            let from = a.data_type().clone();
            let numeric = from.is_numeric() || matches!(from, DataType::Timestamp(..) | DataType::Duration(_));
            if matches!(to, DataType::Int64 | DataType::Float64) && !numeric {
                return Err(ImportError::file(&self.name, format!("column {column:?} is {from}, expected a number")));
            }
            out.push(arrow_cast::cast(&a, to).map_err(|e| {
                ImportError::file(&self.name, format!("column {column:?} ({from}) does not convert to {to}: {e}"))
            })?);
        }
        Ok(out)
    }

    /// A numeric column as int64; nulls are an error.
    pub fn i64s(&self, column: &str) -> Result<Vec<i64>, ImportError> {
        let mut v = Vec::with_capacity(self.rows());
        for a in self.cast(column, &DataType::Int64)? {
            let a = a.as_any().downcast_ref::<Int64Array>().expect("cast to int64");
            if a.null_count() > 0 {
                return Err(ImportError::file(&self.name, format!("column {column:?} has {} nulls", a.null_count())));
            }
            v.extend_from_slice(a.values());
        }
        Ok(v)
    }

    /// A numeric column as float64; nulls are an error.
    pub fn f64s(&self, column: &str) -> Result<Vec<f64>, ImportError> {
        let mut v = Vec::with_capacity(self.rows());
        for a in self.cast(column, &DataType::Float64)? {
            let a = a.as_any().downcast_ref::<Float64Array>().expect("cast to float64");
            if a.null_count() > 0 {
                return Err(ImportError::file(&self.name, format!("column {column:?} has {} nulls", a.null_count())));
            }
            v.extend_from_slice(a.values());
        }
        Ok(v)
    }

    /// A string-like column (utf8, large utf8, dictionary/categorical) as strings; nulls read as
    /// `None`.
    pub fn strings(&self, column: &str) -> Result<Vec<Option<String>>, ImportError> {
        let mut v = Vec::with_capacity(self.rows());
        for a in self.cast(column, &DataType::Utf8)? {
            let a = a.as_any().downcast_ref::<StringArray>().expect("cast to utf8");
            v.extend((0..a.len()).map(|i| a.is_valid(i).then(|| a.value(i).to_string())));
        }
        Ok(v)
    }

    /// The clip-id column of a table pandas wrote with `clip_id` as its index (a named index is
    /// stored as a column of that name; an unnamed one as `__index_level_0__`).
    pub fn clip_ids(&self) -> Result<Vec<String>, ImportError> {
        let column = if self.has_column("clip_id") { "clip_id" } else { "__index_level_0__" };
        self.strings(column)?
            .into_iter()
            .enumerate()
            .map(|(i, s)| s.ok_or_else(|| ImportError::file(&self.name, format!("row {i}: clip id is null"))))
            .collect()
    }
}
