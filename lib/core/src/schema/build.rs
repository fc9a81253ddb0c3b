//! Building Arrow columns from Rust values, with exactly the types the table specs declare
//! (`list_of` / `fixed_of` children named `item`, nullable).

use std::sync::Arc;

use arrow_array::builder::{
    BooleanBuilder, FixedSizeListBuilder, Float32Builder, Float64Builder, ListBuilder,
    PrimitiveBuilder, UInt8Builder, UInt16Builder, UInt32Builder,
};
use arrow_array::types::ArrowPrimitiveType;
use arrow_array::{ArrayRef, Float64Array, StringArray, UInt16Array, UInt32Array};

pub fn strings<S: AsRef<str>>(v: &[S]) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v.iter().map(|s| s.as_ref())))
}
pub fn f64s(v: &[f64]) -> ArrayRef {
    Arc::new(Float64Array::from(v.to_vec()))
}
pub fn u32s(v: &[u32]) -> ArrayRef {
    Arc::new(UInt32Array::from(v.to_vec()))
}
pub fn u16s(v: &[u16]) -> ArrayRef {
    Arc::new(UInt16Array::from(v.to_vec()))
}

fn fixed_builder<T: ArrowPrimitiveType>(
    n: usize,
    cap: usize,
) -> FixedSizeListBuilder<PrimitiveBuilder<T>> {
    FixedSizeListBuilder::with_capacity(
        PrimitiveBuilder::<T>::with_capacity(cap * n),
        n as i32,
        cap,
    )
}

/// One `[f64; N]` per row → `FixedSizeList<Float64, N>`.
pub fn fixed_f64<const N: usize>(v: &[[f64; N]]) -> ArrayRef {
    let mut b = fixed_builder::<arrow_array::types::Float64Type>(N, v.len());
    for row in v {
        b.values().append_slice(row);
        b.append(true);
    }
    Arc::new(b.finish())
}

macro_rules! list_prim {
    ($name:ident, $t:ty, $builder:ty) => {
        /// One vector per row → `List<...>`.
        pub fn $name(v: &[Vec<$t>]) -> ArrayRef {
            let mut b = ListBuilder::new(<$builder>::new());
            for row in v {
                b.values().append_slice(row);
                b.append(true);
            }
            Arc::new(b.finish())
        }
    };
}
list_prim!(list_f32, f32, Float32Builder);
list_prim!(list_f64, f64, Float64Builder);
list_prim!(list_u32, u32, UInt32Builder);
list_prim!(list_u16, u16, UInt16Builder);
list_prim!(list_u8, u8, UInt8Builder);

pub fn list_bool(v: &[Vec<bool>]) -> ArrayRef {
    let mut b = ListBuilder::new(BooleanBuilder::new());
    for row in v {
        for &x in row {
            b.values().append_value(x);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

macro_rules! list_fixed {
    ($name:ident, $t:ty, $arrow:ty) => {
        /// One vector of `[T; N]` per row → `List<FixedSizeList<T, N>>`.
        pub fn $name<const N: usize>(v: &[Vec<[$t; N]>]) -> ArrayRef {
            let total: usize = v.iter().map(|r| r.len()).sum();
            let mut b = ListBuilder::new(fixed_builder::<$arrow>(N, total));
            for row in v {
                for item in row {
                    b.values().values().append_slice(item);
                    b.values().append(true);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        }
    };
}
list_fixed!(list_fixed_f64, f64, arrow_array::types::Float64Type);
list_fixed!(list_fixed_f32, f32, arrow_array::types::Float32Type);
list_fixed!(list_fixed_u32, u32, arrow_array::types::UInt32Type);

/// Per row, per substep, per vertex → `List<List<Float32>>`.
pub fn list_list_f32(v: &[Vec<Vec<f32>>]) -> ArrayRef {
    let mut b = ListBuilder::new(ListBuilder::new(Float32Builder::new()));
    for row in v {
        for inner in row {
            b.values().values().append_slice(inner);
            b.values().append(true);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// Per row, per substep, per vertex `[f32; N]` → `List<List<FixedSizeList<Float32, N>>>`.
pub fn list_list_fixed_f32<const N: usize>(v: &[Vec<Vec<[f32; N]>>]) -> ArrayRef {
    let mut b = ListBuilder::new(ListBuilder::new(fixed_builder::<
        arrow_array::types::Float32Type,
    >(N, 0)));
    for row in v {
        for inner in row {
            for item in inner {
                b.values().values().values().append_slice(item);
                b.values().values().append(true);
            }
            b.values().append(true);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}
