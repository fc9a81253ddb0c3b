//! Reading typed values out of checked record batches.
//!
//! Every accessor names the column (and the row, for nulls) in its error, and accepts both
//! `List` and `LargeList`, and every string flavour, so files from other tools read the same.

use arrow_array::cast::AsArray;
use arrow_array::types::{
    ArrowPrimitiveType, Float32Type, Float64Type, UInt8Type, UInt16Type, UInt32Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};

/// A value that could not be read: the column and, where it applies, the row (0-based in the batch).
#[derive(Debug, Clone, thiserror::Error)]
#[error("column '{column}'{}: {what}", row.map(|r| format!(" row {r}")).unwrap_or_default())]
pub struct AccessError {
    pub column: String,
    pub row: Option<usize>,
    pub what: String,
}

fn err(column: &str, row: Option<usize>, what: impl Into<String>) -> AccessError {
    AccessError {
        column: column.to_string(),
        row,
        what: what.into(),
    }
}

/// The column `name` of `batch`.
pub fn column<'a>(batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef, AccessError> {
    batch
        .column_by_name(name)
        .ok_or_else(|| err(name, None, "missing"))
}

/// Fails naming the first null row of `a`, the column `name`.
pub fn no_nulls(name: &str, a: &dyn Array) -> Result<(), AccessError> {
    if a.null_count() > 0 {
        let row = (0..a.len()).find(|&i| a.is_null(i));
        return Err(err(name, row, "is null"));
    }
    Ok(())
}

/// Strings of a Utf8 / LargeUtf8 / Utf8View column.
pub fn strings(batch: &RecordBatch, name: &str) -> Result<Vec<String>, AccessError> {
    let a = column(batch, name)?;
    no_nulls(name, a.as_ref())?;
    if let Some(s) = a.as_string_opt::<i32>() {
        return Ok(s
            .iter()
            .map(|v| v.unwrap_or_default().to_string())
            .collect());
    }
    if let Some(s) = a.as_string_opt::<i64>() {
        return Ok(s
            .iter()
            .map(|v| v.unwrap_or_default().to_string())
            .collect());
    }
    if let Some(s) = a.as_string_view_opt() {
        return Ok(s
            .iter()
            .map(|v| v.unwrap_or_default().to_string())
            .collect());
    }
    Err(err(
        name,
        None,
        format!("is {}, expected Utf8", super::TypeName(a.data_type())),
    ))
}

fn prim<T: ArrowPrimitiveType>(name: &str, a: &dyn Array) -> Result<Vec<T::Native>, AccessError> {
    no_nulls(name, a)?;
    let p = a.as_primitive_opt::<T>().ok_or_else(|| {
        err(
            name,
            None,
            format!(
                "is {}, expected {:?}",
                super::TypeName(a.data_type()),
                T::DATA_TYPE
            ),
        )
    })?;
    Ok(p.values().to_vec())
}

pub fn f64s(batch: &RecordBatch, name: &str) -> Result<Vec<f64>, AccessError> {
    prim::<Float64Type>(name, column(batch, name)?.as_ref())
}
pub fn u32s(batch: &RecordBatch, name: &str) -> Result<Vec<u32>, AccessError> {
    prim::<UInt32Type>(name, column(batch, name)?.as_ref())
}
pub fn u16s(batch: &RecordBatch, name: &str) -> Result<Vec<u16>, AccessError> {
    prim::<UInt16Type>(name, column(batch, name)?.as_ref())
}

/// `FixedSizeList<T, N>` column → one `[T; N]` per row.
fn fixed<T: ArrowPrimitiveType, const N: usize>(
    name: &str,
    a: &dyn Array,
) -> Result<Vec<[T::Native; N]>, AccessError> {
    no_nulls(name, a)?;
    let fl = a
        .as_fixed_size_list_opt()
        .filter(|f| f.value_length() as usize == N)
        .ok_or_else(|| {
            err(
                name,
                None,
                format!(
                    "is {}, expected FixedSizeList of {N}",
                    super::TypeName(a.data_type())
                ),
            )
        })?;
    let vals = prim::<T>(name, fl.values().as_ref())?;
    // A sliced FixedSizeList starts at offset * N in its values.
    let start = fl.offset() * N;
    Ok((0..fl.len())
        .map(|i| std::array::from_fn(|k| vals[start + i * N + k]))
        .collect())
}

pub fn fixed_f64<const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<[f64; N]>, AccessError> {
    fixed::<Float64Type, N>(name, column(batch, name)?.as_ref())
}

/// Splits a `List`/`LargeList` column into (per-row value ranges, child values).
pub fn list_parts<'a>(
    name: &str,
    a: &'a dyn Array,
) -> Result<(Vec<std::ops::Range<usize>>, &'a ArrayRef), AccessError> {
    no_nulls(name, a)?;
    if let Some(l) = a.as_list_opt::<i32>() {
        let o = l.value_offsets();
        return Ok((
            (0..l.len())
                .map(|i| o[i] as usize..o[i + 1] as usize)
                .collect(),
            l.values(),
        ));
    }
    if let Some(l) = a.as_list_opt::<i64>() {
        let o = l.value_offsets();
        return Ok((
            (0..l.len())
                .map(|i| o[i] as usize..o[i + 1] as usize)
                .collect(),
            l.values(),
        ));
    }
    Err(err(
        name,
        None,
        format!("is {}, expected a List", super::TypeName(a.data_type())),
    ))
}

fn list_prim<T: ArrowPrimitiveType>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<Vec<T::Native>>, AccessError> {
    let (ranges, values) = list_parts(name, column(batch, name)?.as_ref())?;
    let vals = prim::<T>(name, values.as_ref())?;
    Ok(ranges.into_iter().map(|r| vals[r].to_vec()).collect())
}

fn list_fixed<T: ArrowPrimitiveType, const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<Vec<[T::Native; N]>>, AccessError> {
    let (ranges, values) = list_parts(name, column(batch, name)?.as_ref())?;
    let items = fixed::<T, N>(name, values.as_ref())?;
    Ok(ranges.into_iter().map(|r| items[r].to_vec()).collect())
}

pub fn list_f32(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<f32>>, AccessError> {
    list_prim::<Float32Type>(batch, name)
}
pub fn list_f64(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<f64>>, AccessError> {
    list_prim::<Float64Type>(batch, name)
}
pub fn list_u32(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<u32>>, AccessError> {
    list_prim::<UInt32Type>(batch, name)
}
pub fn list_u16(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<u16>>, AccessError> {
    list_prim::<UInt16Type>(batch, name)
}
pub fn list_u8(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<u8>>, AccessError> {
    list_prim::<UInt8Type>(batch, name)
}
pub fn list_fixed_f64<const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<Vec<[f64; N]>>, AccessError> {
    list_fixed::<Float64Type, N>(batch, name)
}
pub fn list_fixed_f32<const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<Vec<[f32; N]>>, AccessError> {
    list_fixed::<Float32Type, N>(batch, name)
}
pub fn list_fixed_u32<const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<Vec<[u32; N]>>, AccessError> {
    list_fixed::<UInt32Type, N>(batch, name)
}

pub fn list_bool(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<bool>>, AccessError> {
    let (ranges, values) = list_parts(name, column(batch, name)?.as_ref())?;
    no_nulls(name, values.as_ref())?;
    let b = values.as_boolean_opt().ok_or_else(|| {
        err(
            name,
            None,
            format!(
                "is {}, expected List<Boolean>",
                super::TypeName(values.data_type())
            ),
        )
    })?;
    Ok(ranges
        .into_iter()
        .map(|r| r.map(|i| b.value(i)).collect())
        .collect())
}

/// `List<List<T>>` column (e.g. per-substep per-vertex values) → nested vectors.
pub fn list_list_f32(batch: &RecordBatch, name: &str) -> Result<Vec<Vec<Vec<f32>>>, AccessError> {
    let (outer, inner_arr) = list_parts(name, column(batch, name)?.as_ref())?;
    let (inner, values) = list_parts(name, inner_arr.as_ref())?;
    let vals = prim::<Float32Type>(name, values.as_ref())?;
    Ok(outer
        .into_iter()
        .map(|o| inner[o].iter().map(|r| vals[r.clone()].to_vec()).collect())
        .collect())
}

/// `List<List<FixedSizeList<f32, N>>>` column → nested vectors.
pub fn list_list_fixed_f32<const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Vec<Vec<Vec<[f32; N]>>>, AccessError> {
    let (outer, inner_arr) = list_parts(name, column(batch, name)?.as_ref())?;
    let (inner, values) = list_parts(name, inner_arr.as_ref())?;
    let items = fixed::<Float32Type, N>(name, values.as_ref())?;
    Ok(outer
        .into_iter()
        .map(|o| inner[o].iter().map(|r| items[r.clone()].to_vec()).collect())
        .collect())
}
