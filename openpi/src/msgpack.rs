//! openpi's wire values: msgpack, with numpy arrays and scalars as maps.
//!
//! openpi packs every message with msgpack (`openpi_client.msgpack_numpy`): a map whose
//! keys are `str`, and whose numpy values become maps with **binary** keys:
//!
//! * an array: `{b"__ndarray__": true, b"data": <bin: the raw bytes>, b"dtype": <str:
//!   numpy's dtype string, e.g. "<f4", "|u1">, b"shape": [<int>...]}`, in that order;
//! * a scalar: `{b"__npgeneric__": true, b"data": <the value as a msgpack int, float or
//!   bool>, b"dtype": <str>}`.
//!
//! Everything decoded here comes from a socket: sizes are checked with checked arithmetic
//! against the bytes that are really there, and nothing panics on input.

use rmpv::Value;
use thiserror::Error;

/// Deepest nesting a decoded value may have (openpi's messages are two or three deep).
pub const MAX_DEPTH: usize = 32;

/// Why bytes or a value are not a well-formed openpi value.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum WireError {
    /// The bytes are not one complete msgpack value.
    #[error("not msgpack: {0}")]
    Msgpack(String),
    /// A complete value is followed by more bytes.
    #[error("{0} bytes after the msgpack value")]
    Trailing(usize),
    /// A numpy map lacks a field or has one of the wrong msgpack type.
    #[error("numpy value: field `{0}` missing or of the wrong type")]
    Field(&'static str),
    /// A numpy dtype string this side does not read.
    #[error("unsupported numpy dtype {0:?}")]
    Dtype(String),
    /// A shape entry is negative or too large.
    #[error("numpy shape entry {0} is not a size")]
    ShapeEntry(String),
    /// shape × itemsize overflows.
    #[error("numpy shape {shape:?} × itemsize {itemsize} overflows")]
    Overflow {
        /// The shape.
        shape: Vec<usize>,
        /// Bytes per element.
        itemsize: usize,
    },
    /// The data length is not shape × itemsize.
    #[error("numpy data is {got} bytes; shape {shape:?} of {dtype} needs {want}")]
    DataLength {
        /// The shape.
        shape: Vec<usize>,
        /// The dtype string.
        dtype: String,
        /// Bytes shape × itemsize asks for.
        want: usize,
        /// Bytes present.
        got: usize,
    },
}

/// Decodes one msgpack value that must fill `bytes` exactly, nested at most [`MAX_DEPTH`].
pub fn unpack(bytes: &[u8]) -> Result<Value, WireError> {
    let mut rest = bytes;
    let value = rmpv::decode::read_value_with_max_depth(&mut rest, MAX_DEPTH)
        .map_err(|e| WireError::Msgpack(e.to_string()))?;
    if !rest.is_empty() {
        return Err(WireError::Trailing(rest.len()));
    }
    Ok(value)
}

/// Encodes `value` (compact msgpack forms, as Python's `msgpack` writes them).
pub fn pack(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, value);
    out
}

/// Byte order of a dtype.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ByteOrder {
    /// Little-endian (`<`).
    Little,
    /// Big-endian (`>`).
    Big,
    /// Not applicable: one-byte types (`|`).
    NotApplicable,
}

/// The kind of a dtype's elements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// IEEE float (`f`), 2, 4 or 8 bytes.
    Float,
    /// Signed integer (`i`), 1, 2, 4 or 8 bytes.
    Int,
    /// Unsigned integer (`u`), 1, 2, 4 or 8 bytes.
    Uint,
    /// Boolean (`b`), 1 byte.
    Bool,
}

/// A numpy dtype this side reads: kind, size and byte order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    /// Element kind.
    pub kind: Kind,
    /// Bytes per element.
    pub itemsize: usize,
    /// Byte order.
    pub order: ByteOrder,
}

impl Dtype {
    /// `<f4`.
    pub const F32: Self = Self {
        kind: Kind::Float,
        itemsize: 4,
        order: ByteOrder::Little,
    };
    /// `|u1`.
    pub const U8: Self = Self {
        kind: Kind::Uint,
        itemsize: 1,
        order: ByteOrder::NotApplicable,
    };

    /// Parses numpy's dtype string (`obj.dtype.str`): `<f4`, `>f8`, `|u1`, `<i8`, `|b1`...
    pub fn parse(text: &str) -> Result<Self, WireError> {
        let bad = || WireError::Dtype(text.chars().take(16).collect());
        let mut chars = text.chars();
        let order = match chars.next() {
            Some('<') => ByteOrder::Little,
            Some('>') => ByteOrder::Big,
            Some('|') => ByteOrder::NotApplicable,
            _ => return Err(bad()),
        };
        let kind = match chars.next() {
            Some('f') => Kind::Float,
            Some('i') => Kind::Int,
            Some('u') => Kind::Uint,
            Some('b') => Kind::Bool,
            _ => return Err(bad()),
        };
        let itemsize: usize = chars.as_str().parse().map_err(|_| bad())?;
        let ok = match kind {
            Kind::Float => matches!(itemsize, 2 | 4 | 8),
            Kind::Int | Kind::Uint => matches!(itemsize, 1 | 2 | 4 | 8),
            Kind::Bool => itemsize == 1,
        };
        // One-byte types are `|`; wider ones name their order.
        let order_ok = (itemsize == 1) == (order == ByteOrder::NotApplicable);
        if !ok || !order_ok {
            return Err(bad());
        }
        Ok(Self {
            kind,
            itemsize,
            order,
        })
    }

    /// numpy's dtype string.
    pub fn as_numpy(&self) -> String {
        let order = match self.order {
            ByteOrder::Little => '<',
            ByteOrder::Big => '>',
            ByteOrder::NotApplicable => '|',
        };
        let kind = match self.kind {
            Kind::Float => 'f',
            Kind::Int => 'i',
            Kind::Uint => 'u',
            Kind::Bool => 'b',
        };
        format!("{order}{kind}{}", self.itemsize)
    }
}

/// A numpy array as it travels: dtype, shape and the raw bytes, length checked.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

/// Number of bytes `shape` of `itemsize` needs, or `None` on overflow.
fn byte_len(shape: &[usize], itemsize: usize) -> Option<usize> {
    shape
        .iter()
        .try_fold(itemsize, |acc, &n| acc.checked_mul(n))
}

impl NdArray {
    /// An array of `dtype` and `shape` over `data`, checked: `data` must be exactly
    /// shape × itemsize bytes.
    pub fn new(dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) -> Result<Self, WireError> {
        let want = byte_len(&shape, dtype.itemsize).ok_or_else(|| WireError::Overflow {
            shape: shape.clone(),
            itemsize: dtype.itemsize,
        })?;
        if want != data.len() {
            return Err(WireError::DataLength {
                shape,
                dtype: dtype.as_numpy(),
                want,
                got: data.len(),
            });
        }
        Ok(Self { dtype, shape, data })
    }

    /// A little-endian `float32` array of `shape` holding `values` (row-major).
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<Self, WireError> {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::new(Dtype::F32, shape, data)
    }

    /// A zero-filled array.
    pub fn zeros(dtype: Dtype, shape: Vec<usize>) -> Result<Self, WireError> {
        let len = byte_len(&shape, dtype.itemsize).ok_or_else(|| WireError::Overflow {
            shape: shape.clone(),
            itemsize: dtype.itemsize,
        })?;
        Self::new(dtype, shape, vec![0; len])
    }

    /// The dtype.
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The raw bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.itemsize.max(1)
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The elements as `f32`, row-major, for a float dtype (`None` for any other kind:
    /// integers and booleans are not actions).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        if self.dtype.kind != Kind::Float {
            return None;
        }
        let n = self.dtype.itemsize;
        let little = self.dtype.order != ByteOrder::Big;
        let out = self
            .data
            .chunks_exact(n)
            .map(|c| match n {
                2 => {
                    let b = [c[0], c[1]];
                    f16_to_f32(if little {
                        u16::from_le_bytes(b)
                    } else {
                        u16::from_be_bytes(b)
                    })
                }
                4 => {
                    let b = [c[0], c[1], c[2], c[3]];
                    if little {
                        f32::from_le_bytes(b)
                    } else {
                        f32::from_be_bytes(b)
                    }
                }
                _ => {
                    let b = [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
                    (if little {
                        f64::from_le_bytes(b)
                    } else {
                        f64::from_be_bytes(b)
                    }) as f32
                }
            })
            .collect();
        Some(out)
    }

    /// The array as openpi's msgpack map (binary keys, dtype as `str`, shape as an array).
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(self.data.clone()),
            ),
            (
                Value::Binary(b"dtype".to_vec()),
                Value::String(self.dtype.as_numpy().into()),
            ),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&n| Value::from(n as u64)).collect()),
            ),
        ])
    }

    /// The array `value` encodes, `Ok(None)` where `value` is not an array map at all, and
    /// an error where it claims to be one but is malformed.
    pub fn from_value(value: &Value) -> Result<Option<Self>, WireError> {
        let Value::Map(fields) = value else {
            return Ok(None);
        };
        if field(fields, "__ndarray__").is_none() {
            return Ok(None);
        }
        let data = match field(fields, "data") {
            Some(Value::Binary(b)) => b,
            _ => return Err(WireError::Field("data")),
        };
        let dtype = dtype_field(fields)?;
        let shape = match field(fields, "shape") {
            Some(Value::Array(entries)) => entries
                .iter()
                .map(|e| {
                    e.as_u64()
                        .and_then(|n| usize::try_from(n).ok())
                        .ok_or_else(|| WireError::ShapeEntry(e.to_string()))
                })
                .collect::<Result<Vec<_>, _>>()?,
            _ => return Err(WireError::Field("shape")),
        };
        Self::new(dtype, shape, data.clone()).map(Some)
    }
}

/// A numpy scalar (`__npgeneric__`): its dtype and value.
#[derive(Debug, Clone, PartialEq)]
pub struct NpScalar {
    /// The scalar's dtype.
    pub dtype: Dtype,
    /// The value as msgpack carried it (an int, a float or a bool).
    pub value: Value,
}

impl NpScalar {
    /// The scalar `value` encodes, `Ok(None)` where it is not a scalar map.
    pub fn from_value(value: &Value) -> Result<Option<Self>, WireError> {
        let Value::Map(fields) = value else {
            return Ok(None);
        };
        if field(fields, "__npgeneric__").is_none() {
            return Ok(None);
        }
        let dtype = dtype_field(fields)?;
        match field(fields, "data") {
            Some(v @ (Value::Integer(_) | Value::F32(_) | Value::F64(_) | Value::Boolean(_))) => {
                Ok(Some(Self {
                    dtype,
                    value: v.clone(),
                }))
            }
            _ => Err(WireError::Field("data")),
        }
    }

    /// The scalar as openpi's msgpack map.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (
                Value::Binary(b"__npgeneric__".to_vec()),
                Value::Boolean(true),
            ),
            (Value::Binary(b"data".to_vec()), self.value.clone()),
            (
                Value::Binary(b"dtype".to_vec()),
                Value::String(self.dtype.as_numpy().into()),
            ),
        ])
    }
}

fn dtype_field(fields: &[(Value, Value)]) -> Result<Dtype, WireError> {
    match field(fields, "dtype") {
        Some(Value::String(s)) => match s.as_str() {
            Some(text) => Dtype::parse(text),
            None => Err(WireError::Field("dtype")),
        },
        // numpy also accepts a bytes dtype; a peer may send one.
        Some(Value::Binary(b)) => Dtype::parse(&String::from_utf8_lossy(b)),
        _ => Err(WireError::Field("dtype")),
    }
}

/// The value under binary key `name` of a numpy map.
fn field<'v>(fields: &'v [(Value, Value)], name: &str) -> Option<&'v Value> {
    fields.iter().find_map(|(k, v)| match k {
        Value::Binary(b) if b == name.as_bytes() => Some(v),
        _ => None,
    })
}

/// The value under `str` key `name` of a top-level map.
pub fn get<'v>(map: &'v [(Value, Value)], name: &str) -> Option<&'v Value> {
    map.iter()
        .find_map(|(k, v)| (k.as_str() == Some(name)).then_some(v))
}

/// IEEE half to single precision.
fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let mant = u32::from(h & 0x3ff);
    let bits = match (exp, mant) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: value m × 2^-24.
            let v = m as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, 0) => sign | 0x7f80_0000,
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn dtype_strings_round_trip_and_bad_ones_are_refused() {
        for s in ["<f4", ">f8", "|u1", "<i8", "|b1", "<f2", "<u2", "|i1"] {
            assert_eq!(Dtype::parse(s).map(|d| d.as_numpy()).as_deref(), Ok(s));
        }
        for s in [
            "", "<", "f4", "<f3", "|f4", "<u1", "<b2", "<c8", "<V8", "<O8", "<f4x",
        ] {
            assert!(Dtype::parse(s).is_err(), "{s}");
        }
    }

    #[test]
    fn array_length_must_match_shape_and_overflow_is_caught() {
        assert!(NdArray::new(Dtype::F32, vec![2, 3], vec![0; 24]).is_ok());
        assert!(matches!(
            NdArray::new(Dtype::F32, vec![2, 3], vec![0; 23]),
            Err(WireError::DataLength {
                want: 24,
                got: 23,
                ..
            })
        ));
        assert!(matches!(
            NdArray::new(Dtype::F32, vec![usize::MAX, 2], vec![]),
            Err(WireError::Overflow { .. })
        ));
        // A zero-sized dimension is a valid empty array.
        assert!(NdArray::new(Dtype::F32, vec![0, 31], vec![]).is_ok());
    }

    #[test]
    fn malformed_numpy_maps_are_errors_not_panics() {
        let good = NdArray::from_f32(vec![2], &[1.0, 2.0]).unwrap().to_value();
        let Value::Map(fields) = good else { panic!() };
        for drop in ["data", "dtype", "shape"] {
            let v = Value::Map(
                fields
                    .iter()
                    .filter(|(k, _)| k.as_slice() != Some(drop.as_bytes()))
                    .cloned()
                    .collect(),
            );
            assert_eq!(
                NdArray::from_value(&v),
                Err(WireError::Field(match drop {
                    "data" => "data",
                    "dtype" => "dtype",
                    _ => "shape",
                }))
            );
        }
        let negative = Value::Map(
            fields
                .iter()
                .map(|(k, v)| {
                    if k.as_slice() == Some(b"shape") {
                        (k.clone(), Value::Array(vec![Value::from(-2i64)]))
                    } else {
                        (k.clone(), v.clone())
                    }
                })
                .collect(),
        );
        assert!(matches!(
            NdArray::from_value(&negative),
            Err(WireError::ShapeEntry(_))
        ));
        // A str-keyed map is not an array (openpi's arrays have binary keys).
        let str_keys = Value::Map(vec![(Value::from("__ndarray__"), Value::Boolean(true))]);
        assert_eq!(NdArray::from_value(&str_keys), Ok(None));
    }

    #[test]
    fn floats_convert_in_every_width_and_order() {
        let a = NdArray::new(
            Dtype::parse(">f8").unwrap(),
            vec![1],
            1.5f64.to_be_bytes().to_vec(),
        )
        .unwrap();
        assert_eq!(a.to_f32(), Some(vec![1.5]));
        // 0x3c00 is 1.0 and 0xc000 is -2.0 in half precision.
        let h = NdArray::new(
            Dtype::parse("<f2").unwrap(),
            vec![2],
            vec![0x00, 0x3c, 0x00, 0xc0],
        )
        .unwrap();
        assert_eq!(h.to_f32(), Some(vec![1.0, -2.0]));
        let ints = NdArray::zeros(Dtype::parse("<i4").unwrap(), vec![3]).unwrap();
        assert_eq!(ints.to_f32(), None);
    }

    #[test]
    fn unpack_refuses_truncation_trailing_bytes_and_deep_nesting() {
        let bytes = pack(&Value::Map(vec![(Value::from("a"), Value::from(1))]));
        assert!(unpack(&bytes).is_ok());
        assert!(matches!(
            unpack(&bytes[..bytes.len() - 1]),
            Err(WireError::Msgpack(_))
        ));
        let mut more = bytes.clone();
        more.push(0xc0);
        assert_eq!(unpack(&more), Err(WireError::Trailing(1)));
        // 100 nested one-element arrays.
        let deep: Vec<u8> = std::iter::repeat_n(0x91u8, 100).chain([0xc0]).collect();
        assert!(matches!(unpack(&deep), Err(WireError::Msgpack(_))));
        // A bin32 header claiming 4 GiB with 3 bytes behind it.
        assert!(matches!(
            unpack(&[0xc6, 0xff, 0xff, 0xff, 0xff, 1, 2, 3]),
            Err(WireError::Msgpack(_))
        ));
    }
}
