//! The schema of an episode store: named per-step fields with a dtype and a shape.

use serde::{Deserialize, Serialize};

use crate::{Error, InputError, Result, StoreError};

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
    /// [`InputError::InvalidArgument`] listing the valid names.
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
                return Err(InputError::InvalidArgument(format!(
                    "unknown dtype {name:?}; use one of u8, i32, i64, f16, f32, f64, bool"
                ))
                .into())
            }
        })
    }

    /// Whether the type can hold NaN.
    #[must_use]
    pub fn is_float(self) -> bool {
        matches!(self, Self::F16 | Self::F32 | Self::F64)
    }
}

/// How a field's steps are stored on disk.
///
/// Compressed steps are stored one chunk per step (see [`super::codec`]), so a window or a
/// single step is read and decoded without touching its neighbours. An in-memory store keeps
/// every field uncompressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// Raw little-endian bytes, memory-mappable (the default, and the only kind before format
    /// version 2).
    #[default]
    None,
    /// LZ4 block format, one block per step; a step that does not shrink is stored raw.
    Lz4,
}

impl Compression {
    /// The name used in schemas and error messages (`"lz4"`).
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Lz4 => "lz4",
        }
    }

    /// Parses a codec name (`"none"` or `"lz4"`).
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] listing the valid names.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "none" => Ok(Self::None),
            "lz4" => Ok(Self::Lz4),
            _ => Err(InputError::InvalidArgument(format!(
                "unknown compression {name:?}; use \"lz4\" or none"
            ))
            .into()),
        }
    }

    /// Whether this is [`Compression::None`].
    #[must_use]
    pub fn is_none(&self) -> bool {
        *self == Self::None
    }
}

/// The largest step of a compressed field: chunk sizes are stored as `u32`.
pub const MAX_COMPRESSED_STEP: usize = 1 << 31;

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
    /// How the field's steps are stored on disk; absent from the schema file when none, so a
    /// store without compression keeps the version-1 layout.
    #[serde(default, skip_serializing_if = "Compression::is_none")]
    pub compression: Compression,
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
    /// Format version of the store: 1 when every field is uncompressed (readable by every lifd),
    /// 2 when some field is compressed (so that a lifd that reads only version 1 refuses the
    /// store instead of handing out compressed bytes as data).
    pub version: u32,
    /// The fields, in order.
    pub fields: Vec<Field>,
}

impl Schema {
    /// Builds and checks a schema.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for no fields, an empty, duplicate or non-`[A-Za-z0-9_]`
    /// name, a zero-sized dimension, a step too large to address, or `allow_nan` on a non-float
    /// field.
    pub fn new(fields: Vec<Field>) -> Result<Self> {
        if fields.is_empty() {
            return Err(
                InputError::InvalidArgument("a schema needs at least one field".into()).into(),
            );
        }
        for (i, f) in fields.iter().enumerate() {
            let valid = !f.name.is_empty()
                && f.name.len() <= 64
                && f.name
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_');
            if !valid {
                return Err(InputError::InvalidArgument(format!(
                    "field name {:?} must be 1-64 characters of A-Z, a-z, 0-9 or _",
                    f.name
                ))
                .into());
            }
            if fields[..i].iter().any(|g| g.name == f.name) {
                return Err(InputError::InvalidArgument(format!(
                    "field {:?} appears twice",
                    f.name
                ))
                .into());
            }
            if f.shape.contains(&0) {
                return Err(InputError::InvalidArgument(format!(
                    "field {:?} has a zero-sized dimension in shape {:?}",
                    f.name, f.shape
                ))
                .into());
            }
            let bytes = f
                .shape
                .iter()
                .try_fold(f.dtype.size(), |acc, &d| acc.checked_mul(d))
                .filter(|&b| isize::try_from(b).is_ok());
            let Some(bytes) = bytes else {
                return Err(InputError::InvalidArgument(format!(
                    "field {:?}: one step of shape {:?} is too large to address",
                    f.name, f.shape
                ))
                .into());
            };
            if !f.compression.is_none() && bytes > MAX_COMPRESSED_STEP {
                return Err(InputError::InvalidArgument(format!(
                    "field {:?}: a compressed step may hold at most {MAX_COMPRESSED_STEP} bytes, \
                     this one holds {bytes}",
                    f.name
                ))
                .into());
            }
            if f.allow_nan && !f.dtype.is_float() {
                return Err(InputError::InvalidArgument(format!(
                    "field {:?} is {}; allow_nan only applies to float fields",
                    f.name,
                    f.dtype.name()
                ))
                .into());
            }
        }
        let version = if fields.iter().all(|f| f.compression.is_none()) {
            1
        } else {
            2
        };
        Ok(Self { version, fields })
    }

    /// Checks a schema read from a store's file: its fields must pass [`Schema::new`], and a
    /// version-1 schema may not compress (a version-2 one may, and need not).
    ///
    /// # Errors
    /// [`StoreError::SchemaMismatch`] for a version this code does not read,
    /// [`InputError::InvalidArgument`] for fields [`Schema::new`] rejects or compression in a
    /// version-1 schema.
    pub fn check_stored(self) -> Result<Self> {
        if !(1..=2).contains(&self.version) {
            return Err(StoreError::SchemaMismatch(format!(
                "format version {}; this lifd reads versions 1 and 2",
                self.version
            ))
            .into());
        }
        let checked = Self::new(self.fields)?;
        if checked.version > self.version {
            return Err(InputError::InvalidArgument(format!(
                "it says format version {} but compresses a field (version {})",
                self.version, checked.version
            ))
            .into());
        }
        Ok(Self {
            version: self.version,
            fields: checked.fields,
        })
    }

    /// Index of the field called `name`.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] naming the unknown field and listing the known ones.
    pub fn index_of(&self, name: &str) -> Result<usize> {
        self.fields
            .iter()
            .position(|f| f.name == name)
            .ok_or_else(|| {
                let known: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
                Error::Input(InputError::InvalidArgument(format!(
                    "no field {name:?} in this store; fields: {known:?}"
                )))
            })
    }
}

impl Schema {
    /// Checks `steps` steps given as one byte run per field: the field count, each run's
    /// length and NaN where a field forbids it. `first` is the episode step the first of them
    /// would become (None outside an episode), for the error message.
    ///
    /// NaN is refused unless the field declares `allow_nan` (then NaN is data, e.g. a missing
    /// value, and its bit pattern is kept). Infinities are always accepted: they are values
    /// (the depth of a ray that hits nothing, an open joint limit), not the absence of one.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] naming the field for a wrong count or length,
    /// [`InputError::NonFinite`] naming the field and step for a NaN the field forbids.
    pub fn check_steps(&self, fields: &[&[u8]], steps: u64, first: Option<u64>) -> Result<()> {
        if fields.len() != self.fields.len() {
            return Err(InputError::InvalidArgument(format!(
                "got {} fields, the schema has {}",
                fields.len(),
                self.fields.len()
            ))
            .into());
        }
        for (f, bytes) in self.fields.iter().zip(fields) {
            let want = steps * f.step_bytes() as u64;
            if bytes.len() as u64 != want {
                return Err(InputError::InvalidArgument(format!(
                    "field {:?}: {} bytes for {steps} steps, expected {want}",
                    f.name,
                    bytes.len()
                ))
                .into());
            }
            if f.allow_nan {
                continue;
            }
            let step = f.step_bytes().max(1);
            if let Some(k) = bytes.chunks_exact(step).position(|s| has_nan(f.dtype, s)) {
                let at = match first {
                    Some(first) => format!("episode step {}", first + k as u64),
                    None => format!("step {k} of the call"),
                };
                return Err(InputError::NonFinite {
                    name: format!("field {:?}", f.name),
                    location: format!(
                        "{at}: NaN, which its schema forbids (declare allow_nan=True to store \
                         NaN, e.g. as a missing value; infinities are always accepted)"
                    ),
                }
                .into());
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
            compression: Compression::None,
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
    fn compression_sets_version_2_and_stays_out_of_uncompressed_schemas() {
        let plain = Schema::new(vec![field("rgb", DType::U8, &[4, 4, 3])]).unwrap();
        assert_eq!(plain.version, 1);
        let text = serde_json::to_string(&plain).unwrap();
        assert!(!text.contains("compression"), "{text}");
        let mut f = field("rgb", DType::U8, &[4, 4, 3]);
        f.compression = Compression::parse("lz4").unwrap();
        let packed = Schema::new(vec![f, field("a", DType::F32, &[7])]).unwrap();
        assert_eq!(packed.version, 2);
        let text = serde_json::to_string(&packed).unwrap();
        assert!(text.contains(r#""compression":"lz4""#), "{text}");
        let back: Schema = serde_json::from_str(&text).unwrap();
        assert_eq!(back.check_stored().unwrap(), packed);
        let err = Compression::parse("zstd").unwrap_err().to_string();
        assert!(err.contains("\"zstd\"") && err.contains("lz4"), "{err}");
    }

    #[test]
    fn steps_too_large_to_address_are_rejected() {
        let huge = field("x", DType::F64, &[usize::MAX / 4, 3]);
        assert!(Schema::new(vec![huge]).is_err());
        let mut big = field("x", DType::U8, &[1 << 16, 1 << 16]);
        assert!(Schema::new(vec![big.clone()]).is_ok());
        big.compression = Compression::Lz4;
        let err = Schema::new(vec![big]).unwrap_err().to_string();
        assert!(err.contains("compressed step"), "{err}");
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
