//! The schema of an episode store: named per-step fields with a dtype and a shape.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Element type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    /// `uint8`.
    U8,
    /// `int32`.
    I32,
    /// `int64`.
    I64,
    /// `float16` (IEEE half).
    F16,
    /// `float32`.
    F32,
    /// `float64`.
    F64,
    /// `bool`, one byte per element (0 or 1).
    Bool,
}

impl DType {
    /// Bytes per element.
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::Bool => 1,
            Self::F16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    /// The short name used in schemas and error messages (`"f32"`).
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::U8 => "u8",
            Self::I32 => "i32",
            Self::I64 => "i64",
            Self::F16 => "f16",
            Self::F32 => "f32",
            Self::F64 => "f64",
            Self::Bool => "bool",
        }
    }

    /// Parses a short name (`"u8"`, `"f32"`, ...).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] listing the valid names.
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "u8" => Self::U8,
            "i32" => Self::I32,
            "i64" => Self::I64,
            "f16" => Self::F16,
            "f32" => Self::F32,
            "f64" => Self::F64,
            "bool" => Self::Bool,
            _ => {
                return Err(Error::InvalidArgument(format!(
                    "unknown dtype {name:?}; use one of u8, i32, i64, f16, f32, f64, bool"
                )))
            }
        })
    }

    /// Whether the type can hold NaN.
    #[must_use]
    pub fn is_float(self) -> bool {
        matches!(self, Self::F16 | Self::F32 | Self::F64)
    }
}

/// One per-step field.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Field {
    /// Name, `[A-Za-z0-9_]+`; also the stem of the field's segment file.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Per-step shape (empty for a scalar).
    pub shape: Vec<usize>,
    /// Whether NaN is allowed (floats only); a step holding NaN in a field that forbids it is
    /// rejected.
    #[serde(default)]
    pub allow_nan: bool,
}

impl Field {
    /// Bytes of one step of this field.
    #[must_use]
    pub fn step_bytes(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size()
    }
}

/// The fields of a store, fixed at creation.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Schema {
    /// Format version of the store (this code writes 1).
    pub version: u32,
    /// The fields, in order.
    pub fields: Vec<Field>,
}

impl Schema {
    /// Builds and checks a schema.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for no fields, an empty, duplicate or non-`[A-Za-z0-9_]` name,
    /// a zero-sized dimension, or `allow_nan` on a non-float field.
    pub fn new(fields: Vec<Field>) -> Result<Self> {
        if fields.is_empty() {
            return Err(Error::InvalidArgument(
                "a schema needs at least one field".into(),
            ));
        }
        for (i, f) in fields.iter().enumerate() {
            let valid = !f.name.is_empty()
                && f.name.len() <= 64
                && f.name
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_');
            if !valid {
                return Err(Error::InvalidArgument(format!(
                    "field name {:?} must be 1-64 characters of A-Z, a-z, 0-9 or _",
                    f.name
                )));
            }
            if fields[..i].iter().any(|g| g.name == f.name) {
                return Err(Error::InvalidArgument(format!(
                    "field {:?} appears twice",
                    f.name
                )));
            }
            if f.shape.contains(&0) {
                return Err(Error::InvalidArgument(format!(
                    "field {:?} has a zero-sized dimension in shape {:?}",
                    f.name, f.shape
                )));
            }
            if f.allow_nan && !f.dtype.is_float() {
                return Err(Error::InvalidArgument(format!(
                    "field {:?} is {}; allow_nan only applies to float fields",
                    f.name,
                    f.dtype.name()
                )));
            }
        }
        Ok(Self { version: 1, fields })
    }

    /// Index of the field called `name`.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] naming the unknown field and listing the known ones.
    pub fn index_of(&self, name: &str) -> Result<usize> {
        self.fields
            .iter()
            .position(|f| f.name == name)
            .ok_or_else(|| {
                let known: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
                Error::InvalidArgument(format!(
                    "no field {name:?} in this store; fields: {known:?}"
                ))
            })
    }
}

impl Schema {
    /// Checks `steps` steps given as one byte run per field: the field count, each run's
    /// length and NaN where a field forbids it.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] naming the field.
    pub fn check_steps(&self, fields: &[&[u8]], steps: u64) -> Result<()> {
        if fields.len() != self.fields.len() {
            return Err(Error::InvalidArgument(format!(
                "got {} fields, the schema has {}",
                fields.len(),
                self.fields.len()
            )));
        }
        for (f, bytes) in self.fields.iter().zip(fields) {
            let want = steps * f.step_bytes() as u64;
            if bytes.len() as u64 != want {
                return Err(Error::InvalidArgument(format!(
                    "field {:?}: {} bytes for {steps} steps, expected {want}",
                    f.name,
                    bytes.len()
                )));
            }
            if !f.allow_nan && has_nan(f.dtype, bytes) {
                return Err(Error::InvalidArgument(format!(
                    "field {:?} holds NaN, which its schema forbids",
                    f.name
                )));
            }
        }
        Ok(())
    }
}

/// Whether `bytes`, holding elements of `dtype`, contain a NaN.
#[must_use]
pub fn has_nan(dtype: DType, bytes: &[u8]) -> bool {
    match dtype {
        DType::F16 => bytes.chunks_exact(2).any(|c| {
            let h = u16::from_le_bytes([c[0], c[1]]);
            h & 0x7c00 == 0x7c00 && h & 0x03ff != 0
        }),
        DType::F32 => bytes
            .chunks_exact(4)
            .any(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_nan()),
        DType::F64 => bytes.chunks_exact(8).any(|c| {
            let mut b = [0_u8; 8];
            b.copy_from_slice(c);
            f64::from_le_bytes(b).is_nan()
        }),
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(name: &str, dtype: DType, shape: &[usize]) -> Field {
        Field {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            allow_nan: false,
        }
    }

    #[test]
    fn step_bytes_follow_shape_and_dtype() {
        assert_eq!(
            field("rgb", DType::U8, &[224, 224, 3]).step_bytes(),
            150_528
        );
        assert_eq!(field("x", DType::F64, &[]).step_bytes(), 8);
    }

    #[test]
    fn bad_schemas_are_rejected_by_name() {
        assert!(Schema::new(vec![]).is_err());
        let dup = Schema::new(vec![
            field("a", DType::U8, &[1]),
            field("a", DType::U8, &[1]),
        ]);
        assert!(dup.unwrap_err().to_string().contains("twice"));
        assert!(Schema::new(vec![field("../x", DType::U8, &[1])]).is_err());
        assert!(Schema::new(vec![field("z", DType::U8, &[0, 3])]).is_err());
        let mut f = field("i", DType::I32, &[2]);
        f.allow_nan = true;
        assert!(Schema::new(vec![f]).is_err());
    }

    #[test]
    fn schema_round_trips_through_json() {
        let s = Schema::new(vec![
            field("rgb", DType::U8, &[4, 4, 3]),
            field("a", DType::F16, &[7]),
        ])
        .unwrap();
        let text = serde_json::to_string(&s).unwrap();
        assert!(text.contains("\"f16\""));
        assert_eq!(serde_json::from_str::<Schema>(&text).unwrap(), s);
    }

    #[test]
    fn nan_is_found_in_every_float_width() {
        assert!(has_nan(DType::F32, &f32::NAN.to_le_bytes()));
        assert!(!has_nan(DType::F32, &f32::INFINITY.to_le_bytes()));
        assert!(has_nan(DType::F64, &f64::NAN.to_le_bytes()));
        assert!(has_nan(DType::F16, &0x7e00_u16.to_le_bytes()));
        assert!(!has_nan(DType::F16, &0x7c00_u16.to_le_bytes())); // +inf
        assert!(!has_nan(DType::U8, &[0xff; 4]));
    }
}
