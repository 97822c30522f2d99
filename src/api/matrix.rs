//! Batches of equal-length rows, stored flat: what the engine computes on, and what both wires
//! carry (JSON as an array of arrays, the binary encoding as one tensor). A request's rows are
//! read straight into one buffer and an answer's are written from one, with no vector per row.

use crate::error::{Error, Result};
use serde::de::{self, DeserializeSeed, SeqAccess, Visitor};
use serde::ser::SerializeSeq;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::marker::PhantomData;

/// The words of the error a batch whose rows differ in length gets while it is parsed ("has 6
/// values, the rows before it have 7"): it parses as JSON and fits the schema, but breaks the
/// rule that a batch's rows are of one length, so the service answers it 422, not 400.
pub const RAGGED: &str = "the rows before it have ";

/// Whether `e` is a parse error for rows that differ in length ([`RAGGED`]).
pub fn is_ragged(e: &Error) -> bool {
    matches!(e, Error::InvalidInput { message, .. } if message.contains(RAGGED))
}

/// `rows` rows of `width` values each, row-major in one buffer.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Matrix<T> {
    rows: usize,
    width: usize,
    values: Vec<T>,
}

impl<T: Copy> Matrix<T> {
    /// `values` as rows of `width`; `None` when they do not divide evenly (a zero width needs no
    /// values and holds `rows` empty rows).
    pub fn new(rows: usize, width: usize, values: Vec<T>) -> Option<Self> {
        (rows.checked_mul(width) == Some(values.len())).then_some(Matrix { rows, width, values })
    }

    /// The rows of an iterator of slices; `None` when their lengths differ.
    pub fn from_rows<R: AsRef<[T]>>(rows: impl IntoIterator<Item = R>) -> Option<Self> {
        let mut m = Matrix { rows: 0, width: 0, values: Vec::new() };
        for row in rows {
            let row = row.as_ref();
            if m.rows == 0 {
                m.width = row.len();
            } else if row.len() != m.width {
                return None;
            }
            m.values.extend_from_slice(row);
            m.rows += 1;
        }
        Some(m)
    }

    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn width(&self) -> usize {
        self.width
    }
    /// Every value, row after row.
    pub fn values(&self) -> &[T] {
        &self.values
    }
    pub fn into_values(self) -> Vec<T> {
        self.values
    }
    pub fn row(&self, r: usize) -> &[T] {
        &self.values[r * self.width..(r + 1) * self.width]
    }
    pub fn iter(&self) -> RowIter<'_, T> {
        RowIter { matrix: self, next: 0 }
    }
    /// The number of rows (as a `Vec` of rows has).
    pub fn len(&self) -> usize {
        self.rows
    }
    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }
    pub fn to_vecs(&self) -> Vec<Vec<T>> {
        self.iter().map(<[T]>::to_vec).collect()
    }
}

impl<T: Copy> std::ops::Index<usize> for Matrix<T> {
    type Output = [T];
    fn index(&self, r: usize) -> &[T] {
        self.row(r)
    }
}

/// The rows of a [`Matrix`], as slices.
pub struct RowIter<'a, T> {
    matrix: &'a Matrix<T>,
    next: usize,
}

impl<'a, T: Copy> Iterator for RowIter<'a, T> {
    type Item = &'a [T];
    fn next(&mut self) -> Option<&'a [T]> {
        (self.next < self.matrix.rows).then(|| {
            self.next += 1;
            self.matrix.row(self.next - 1)
        })
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.matrix.rows - self.next;
        (left, Some(left))
    }
}

impl<T: Copy> ExactSizeIterator for RowIter<'_, T> {}

impl<'a, T: Copy> IntoIterator for &'a Matrix<T> {
    type Item = &'a [T];
    type IntoIter = RowIter<'a, T>;
    fn into_iter(self) -> RowIter<'a, T> {
        self.iter()
    }
}

impl<T: Copy + PartialEq> PartialEq<Vec<Vec<T>>> for Matrix<T> {
    fn eq(&self, other: &Vec<Vec<T>>) -> bool {
        self.rows == other.len() && self.iter().zip(other).all(|(a, b)| a == b.as_slice())
    }
}

impl<T: Copy + Serialize> Serialize for Matrix<T> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(self.rows))?;
        for row in self.iter() {
            seq.serialize_element(row)?;
        }
        seq.end()
    }
}

/// A number a matrix can hold as read from JSON: finite (JSON cannot carry anything else) and,
/// for f32, within its range; the error is raised at the value, so it is named `[r][i]`.
pub trait Element: Copy + Serialize {
    fn read<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error>;
}

impl Element for f64 {
    fn read<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        f64::deserialize(d)
    }
}

impl Element for f32 {
    /// Parsed straight to the nearest f32 (serde_json's `float_roundtrip`), not through an f64
    /// and a second rounding: an answer's f32 reads back bit for bit.
    fn read<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let v = f32::deserialize(d)?;
        if !v.is_finite() {
            return Err(de::Error::custom("the number is outside the f32 range the policy computes in"));
        }
        Ok(v)
    }
}

struct Value<T>(PhantomData<T>);

impl<'de, T: Element> DeserializeSeed<'de> for Value<T> {
    type Value = T;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> std::result::Result<T, D::Error> {
        T::read(d)
    }
}

/// One row, appended to the matrix's buffer; its length is checked against the first row's.
struct Row<'a, T> {
    values: &'a mut Vec<T>,
    /// The first row's length, once known.
    width: Option<usize>,
}

impl<'de, T: Element> DeserializeSeed<'de> for Row<'_, T> {
    type Value = usize;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> std::result::Result<usize, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de, T: Element> Visitor<'de> for Row<'_, T> {
    type Value = usize;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of numbers")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<usize, A::Error> {
        let mut n = 0;
        while let Some(v) = seq.next_element_seed(Value::<T>(PhantomData))? {
            self.values.push(v);
            n += 1;
        }
        match self.width {
            Some(w) if w != n => Err(de::Error::custom(format!("has {n} values, {RAGGED}{w}"))),
            _ => Ok(n),
        }
    }
}

struct Rows<T>(PhantomData<T>);

impl<'de, T: Element> Visitor<'de> for Rows<T> {
    type Value = Matrix<T>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of rows, each an array of numbers")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<Matrix<T>, A::Error> {
        let mut m = Matrix { rows: 0, width: 0, values: Vec::new() };
        loop {
            let row = Row { values: &mut m.values, width: (m.rows > 0).then_some(m.width) };
            match seq.next_element_seed(row)? {
                Some(n) => {
                    m.width = n;
                    m.rows += 1;
                }
                None => return Ok(m),
            }
        }
    }
}

impl<'de, T: Element> Deserialize<'de> for Matrix<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        d.deserialize_seq(Rows(PhantomData))
    }
}

/// A request's observations as they came: JSON numbers as f64, a binary tensor in its own dtype.
/// [`Batch::to_f32`] checks and converts them once, into the buffer the engine computes on.
#[derive(Clone, Debug, PartialEq)]
pub enum Batch {
    F32(Matrix<f32>),
    F64(Matrix<f64>),
}

impl Default for Batch {
    fn default() -> Self {
        Batch::F64(Matrix::default())
    }
}

impl Batch {
    /// The rows of f64 slices (what a client holds); `None` when their lengths differ.
    pub fn from_rows<R: AsRef<[f64]>>(rows: impl IntoIterator<Item = R>) -> Option<Self> {
        Matrix::from_rows(rows).map(Batch::F64)
    }
    pub fn rows(&self) -> usize {
        match self {
            Batch::F32(m) => m.rows(),
            Batch::F64(m) => m.rows(),
        }
    }
    pub fn width(&self) -> usize {
        match self {
            Batch::F32(m) => m.width(),
            Batch::F64(m) => m.width(),
        }
    }
    /// The number of rows.
    pub fn len(&self) -> usize {
        self.rows()
    }
    /// Value `i` of row `r`, as f64.
    pub fn value(&self, r: usize, i: usize) -> f64 {
        match self {
            Batch::F32(m) => m.row(r)[i] as f64,
            Batch::F64(m) => m.row(r)[i],
        }
    }
    pub fn is_empty(&self) -> bool {
        self.rows() == 0
    }

    /// The values as f32, each finite and in f32's range; an error names `field[r][i]`.
    pub fn to_f32(&self, field: &str) -> Result<Vec<f32>> {
        let width = self.width().max(1);
        let at = |k: usize| format!("{field}[{}][{}]", k / width, k % width);
        match self {
            Batch::F32(m) => match m.values().iter().position(|v| !v.is_finite()) {
                Some(k) => Err(Error::invalid(at(k), "must be a finite number")),
                None => Ok(m.values().to_vec()),
            },
            Batch::F64(m) => m
                .values()
                .iter()
                .enumerate()
                .map(|(k, v)| {
                    if !v.is_finite() {
                        Err(Error::invalid(at(k), "must be a finite number"))
                    } else if !(*v as f32).is_finite() {
                        Err(Error::invalid(at(k), format!("{v} is outside the f32 range the policy computes in")))
                    } else {
                        Ok(*v as f32)
                    }
                })
                .collect(),
        }
    }
}

/// An f32 row written as the f64 numbers it holds exactly: a reader that parses f64 and rounds to
/// f32 (as the service does) gets the same f32 back, which the shortest f32 decimal does not
/// guarantee after the double rounding.
struct WideRow<'a>(&'a [f32]);

impl Serialize for WideRow<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(self.0.len()))?;
        for v in self.0 {
            seq.serialize_element(&(*v as f64))?;
        }
        seq.end()
    }
}

impl Serialize for Batch {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Batch::F32(m) => {
                let mut seq = s.serialize_seq(Some(m.rows()))?;
                for row in m.iter() {
                    seq.serialize_element(&WideRow(row))?;
                }
                seq.end()
            }
            Batch::F64(m) => m.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for Batch {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        Matrix::deserialize(d).map(Batch::F64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::request::parse_json;

    #[test]
    fn rows_read_into_one_buffer_and_write_back_as_arrays() {
        let m: Matrix<f32> = parse_json(b"[[1, 2.5], [-3, 4e-3]]").unwrap();
        assert_eq!((m.rows(), m.width()), (2, 2));
        assert_eq!(m.values(), &[1.0, 2.5, -3.0, 4e-3]);
        assert_eq!(&m[1], &[-3.0, 4e-3]);
        assert_eq!(serde_json::to_string(&m).unwrap(), "[[1.0,2.5],[-3.0,0.004]]");
        let empty: Matrix<f64> = parse_json(b"[]").unwrap();
        assert!(empty.is_empty());
        let widthless: Matrix<f64> = parse_json(b"[[], []]").unwrap();
        assert_eq!((widthless.rows(), widthless.width(), widthless.iter().count()), (2, 0, 2));
    }

    #[test]
    fn a_ragged_batch_and_a_value_beyond_f32_are_named_where_they_are() {
        let e = parse_json::<Matrix<f64>>(b"[[1, 2], [3, 4], [5]]").unwrap_err();
        assert_eq!(e.field(), Some("[2]"), "{e}");
        assert!(e.to_string().contains("has 1 values, the rows before it have 2"), "{e}");
        let e = parse_json::<Matrix<f32>>(b"[[1, 2], [3, 1e39]]").unwrap_err();
        assert_eq!(e.field(), Some("[1][1]"), "{e}");
        assert!(e.to_string().contains("out of range"), "{e}");
        // f32::MAX as its shortest decimal is just above f32::MAX as an f64, and is f32::MAX.
        let m: Matrix<f32> = parse_json(serde_json::to_string(&[[-f32::MAX]]).unwrap().as_bytes()).unwrap();
        assert_eq!(m.values(), &[-f32::MAX]);
        let b = Batch::F64(Matrix::new(1, 2, vec![1.0, 3.5e38]).unwrap());
        let e = b.to_f32("observations").unwrap_err();
        assert_eq!(e.field(), Some("observations[0][1]"), "{e}");
        let b = Batch::F32(Matrix::new(2, 1, vec![0.0, f32::NAN]).unwrap());
        assert_eq!(b.to_f32("observations").unwrap_err().field(), Some("observations[1][0]"));
    }

    /// An f32 batch is written as the f64 numbers it holds, so that parsing f64 and rounding to
    /// f32 gives every bit back, for values across the whole range.
    #[test]
    fn an_f32_batch_survives_json_bit_for_bit() {
        let mut values = vec![f32::MAX, -f32::MAX, f32::MIN_POSITIVE, 1e-45, -0.0, 0.1, 1.0 / 3.0];
        let mut x = 0x9e37_79b9_u32;
        for _ in 0..10_000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let v = f32::from_bits(x);
            if v.is_finite() {
                values.push(v);
            }
        }
        let n = values.len();
        let batch = Batch::F32(Matrix::new(n, 1, values.clone()).unwrap());
        let back: Batch = parse_json(serde_json::to_string(&batch).unwrap().as_bytes()).unwrap();
        let got = back.to_f32("observations").unwrap();
        assert!(got.iter().zip(&values).all(|(a, b)| a.to_bits() == b.to_bits()));
        // An answer's f32 rows, written as the shortest f32 decimals, read back bit for bit too.
        let answer = Matrix::new(n, 1, values.clone()).unwrap();
        let back: Matrix<f32> = parse_json(serde_json::to_string(&answer).unwrap().as_bytes()).unwrap();
        assert!(back.values().iter().zip(&values).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!(Batch::from_rows([[1.0, 2.0], [3.0, 4.0]]).unwrap().value(1, 0), 3.0);
        assert!(Batch::from_rows(vec![vec![1.0], vec![]]).is_none());
    }
}
