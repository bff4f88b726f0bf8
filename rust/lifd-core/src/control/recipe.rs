//! RTDE recipes: the typed variables of one output or input data package.
//!
//! A recipe is what one `CONTROL_PACKAGE_SETUP_OUTPUTS` / `_INPUTS` exchange agrees on: the
//! variable names the client sent, in order, the type the controller answered for each, and the
//! recipe id it assigned (`docs/rtde.md` §2-4). A data package then carries the values back to back
//! in recipe order, big-endian, with no padding, so a [`Recipe`] knows the byte offset of every
//! field and the exact size of every package.
//!
//! The real-time loop uses [`Recipe::decode_into`] on each output package and
//! [`Recipe::encode_into`] for each input package; both work on caller-owned memory and do not
//! allocate when they succeed.

use std::fmt;

use super::protocol::{PackageType, Reader, HEADER_LEN, MAX_PACKAGE_LEN};
use crate::{Error, InputError, Result, RobotError};

/// The longest comma-separated name list a setup request may carry (UR manual; `docs/rtde.md` §4).
pub const MAX_NAME_LIST_LEN: usize = 2048;

/// The type answered for a variable that does not exist in that direction or version.
pub const NOT_FOUND: &str = "NOT_FOUND";
/// The type answered for an input variable owned by another session or a fieldbus adapter.
pub const IN_USE: &str = "IN_USE";

/// The type of one RTDE variable (`docs/rtde.md` §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FieldType {
    /// One byte, 0 or 1.
    Bool,
    /// One unsigned byte.
    Uint8,
    /// Unsigned 32-bit (bitfields: status bits, `runtime_state`).
    Uint32,
    /// Unsigned 64-bit (digital I/O bit sets).
    Uint64,
    /// Signed 32-bit (modes, integer registers).
    Int32,
    /// IEEE-754 binary64.
    Double,
    /// Three doubles.
    Vector3d,
    /// Six doubles: joints base to wrist 3, or a pose (x, y, z in m; rotation vector in rad).
    Vector6d,
    /// Six signed 32-bit integers (`joint_mode`).
    Vector6Int32,
    /// Six unsigned 32-bit integers.
    Vector6Uint32,
}

impl FieldType {
    /// Every type, in the order of the specification's table.
    pub const ALL: [Self; 10] = [
        Self::Bool,
        Self::Uint8,
        Self::Uint32,
        Self::Uint64,
        Self::Int32,
        Self::Double,
        Self::Vector3d,
        Self::Vector6d,
        Self::Vector6Int32,
        Self::Vector6Uint32,
    ];

    /// Bytes of one value on the wire.
    #[must_use]
    pub const fn size(self) -> usize {
        match self {
            Self::Bool | Self::Uint8 => 1,
            Self::Uint32 | Self::Int32 => 4,
            Self::Uint64 | Self::Double => 8,
            Self::Vector3d | Self::Vector6Int32 | Self::Vector6Uint32 => 24,
            Self::Vector6d => 48,
        }
    }

    /// The protocol's name (`"VECTOR6D"`), as the controller answers it.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Bool => "BOOL",
            Self::Uint8 => "UINT8",
            Self::Uint32 => "UINT32",
            Self::Uint64 => "UINT64",
            Self::Int32 => "INT32",
            Self::Double => "DOUBLE",
            Self::Vector3d => "VECTOR3D",
            Self::Vector6d => "VECTOR6D",
            Self::Vector6Int32 => "VECTOR6INT32",
            Self::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// The type with this protocol name, if there is one.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }
}

impl fmt::Display for FieldType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The controller's answer for one variable of a setup request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TypeAnswer {
    /// The variable exists and has this type.
    Type(FieldType),
    /// `NOT_FOUND`: unknown name, or not valid in this direction or controller version.
    NotFound,
    /// `IN_USE`: an input already owned by another session or a fieldbus adapter.
    InUse,
}

impl TypeAnswer {
    /// Parses one entry of a setup reply's type list.
    ///
    /// # Errors
    /// [`RobotError::Protocol`] for a name that is neither a type nor `NOT_FOUND`/`IN_USE`.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            NOT_FOUND => Ok(Self::NotFound),
            IN_USE => Ok(Self::InUse),
            _ => FieldType::from_name(name).map(Self::Type).ok_or_else(|| {
                Error::Robot(RobotError::Protocol(format!(
                    "unknown RTDE type name {:?}",
                    excerpt(name)
                )))
            }),
        }
    }

    /// The name as it appears in a reply.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Type(t) => t.name(),
            Self::NotFound => NOT_FOUND,
            Self::InUse => IN_USE,
        }
    }
}

/// At most 64 bytes of peer text for an error message (bounded, on a char boundary).
fn excerpt(text: &str) -> &str {
    let mut end = text.len().min(64);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    text.get(..end).unwrap_or_default()
}

/// One value of an RTDE variable. `Copy` and at most 48 bytes of data, so a recipe's values fit
/// in a caller-owned slice that is reused every tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    /// `BOOL`.
    Bool(bool),
    /// `UINT8`.
    Uint8(u8),
    /// `UINT32`.
    Uint32(u32),
    /// `UINT64`.
    Uint64(u64),
    /// `INT32`.
    Int32(i32),
    /// `DOUBLE`.
    Double(f64),
    /// `VECTOR3D`.
    Vector3d([f64; 3]),
    /// `VECTOR6D`.
    Vector6d([f64; 6]),
    /// `VECTOR6INT32`.
    Vector6Int32([i32; 6]),
    /// `VECTOR6UINT32`.
    Vector6Uint32([u32; 6]),
}

impl Value {
    /// The type of this value.
    #[must_use]
    pub const fn field_type(&self) -> FieldType {
        match self {
            Self::Bool(_) => FieldType::Bool,
            Self::Uint8(_) => FieldType::Uint8,
            Self::Uint32(_) => FieldType::Uint32,
            Self::Uint64(_) => FieldType::Uint64,
            Self::Int32(_) => FieldType::Int32,
            Self::Double(_) => FieldType::Double,
            Self::Vector3d(_) => FieldType::Vector3d,
            Self::Vector6d(_) => FieldType::Vector6d,
            Self::Vector6Int32(_) => FieldType::Vector6Int32,
            Self::Vector6Uint32(_) => FieldType::Vector6Uint32,
        }
    }

    /// The zero (or `false`) value of a type, to initialise value slices.
    #[must_use]
    pub const fn zero(ty: FieldType) -> Self {
        match ty {
            FieldType::Bool => Self::Bool(false),
            FieldType::Uint8 => Self::Uint8(0),
            FieldType::Uint32 => Self::Uint32(0),
            FieldType::Uint64 => Self::Uint64(0),
            FieldType::Int32 => Self::Int32(0),
            FieldType::Double => Self::Double(0.0),
            FieldType::Vector3d => Self::Vector3d([0.0; 3]),
            FieldType::Vector6d => Self::Vector6d([0.0; 6]),
            FieldType::Vector6Int32 => Self::Vector6Int32([0; 6]),
            FieldType::Vector6Uint32 => Self::Vector6Uint32([0; 6]),
        }
    }

    /// The value of a `BOOL`.
    #[must_use]
    pub const fn as_bool(&self) -> Option<bool> {
        if let Self::Bool(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `UINT8`.
    #[must_use]
    pub const fn as_u8(&self) -> Option<u8> {
        if let Self::Uint8(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `UINT32`.
    #[must_use]
    pub const fn as_u32(&self) -> Option<u32> {
        if let Self::Uint32(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `UINT64`.
    #[must_use]
    pub const fn as_u64(&self) -> Option<u64> {
        if let Self::Uint64(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of an `INT32`.
    #[must_use]
    pub const fn as_i32(&self) -> Option<i32> {
        if let Self::Int32(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `DOUBLE`.
    #[must_use]
    pub const fn as_f64(&self) -> Option<f64> {
        if let Self::Double(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `VECTOR3D`.
    #[must_use]
    pub const fn as_vector3d(&self) -> Option<[f64; 3]> {
        if let Self::Vector3d(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `VECTOR6D`.
    #[must_use]
    pub const fn as_vector6d(&self) -> Option<[f64; 6]> {
        if let Self::Vector6d(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `VECTOR6INT32`.
    #[must_use]
    pub const fn as_vector6_i32(&self) -> Option<[i32; 6]> {
        if let Self::Vector6Int32(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// The value of a `VECTOR6UINT32`.
    #[must_use]
    pub const fn as_vector6_u32(&self) -> Option<[u32; 6]> {
        if let Self::Vector6Uint32(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// Reads one value of type `ty` off the reader.
    fn read(ty: FieldType, r: &mut Reader<'_>) -> Result<Self> {
        Ok(match ty {
            FieldType::Bool => Self::Bool(r.flag()?),
            FieldType::Uint8 => Self::Uint8(r.u8()?),
            FieldType::Uint32 => Self::Uint32(r.u32()?),
            FieldType::Uint64 => Self::Uint64(u64::from_be_bytes(r.array()?)),
            FieldType::Int32 => Self::Int32(i32::from_be_bytes(r.array()?)),
            FieldType::Double => Self::Double(r.f64()?),
            FieldType::Vector3d => {
                let mut v = [0.0; 3];
                for x in &mut v {
                    *x = r.f64()?;
                }
                Self::Vector3d(v)
            }
            FieldType::Vector6d => {
                let mut v = [0.0; 6];
                for x in &mut v {
                    *x = r.f64()?;
                }
                Self::Vector6d(v)
            }
            FieldType::Vector6Int32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = i32::from_be_bytes(r.array()?);
                }
                Self::Vector6Int32(v)
            }
            FieldType::Vector6Uint32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = r.u32()?;
                }
                Self::Vector6Uint32(v)
            }
        })
    }

    /// Writes the value's bytes at the front of `out`; `out` holds at least
    /// `self.ty().size()` bytes (the caller checked the whole package length).
    fn write(&self, out: &mut Writer<'_>) {
        match *self {
            Self::Bool(v) => out.put(&[u8::from(v)]),
            Self::Uint8(v) => out.put(&[v]),
            Self::Uint32(v) => out.put(&v.to_be_bytes()),
            Self::Uint64(v) => out.put(&v.to_be_bytes()),
            Self::Int32(v) => out.put(&v.to_be_bytes()),
            Self::Double(v) => out.put(&v.to_be_bytes()),
            Self::Vector3d(v) => v.iter().for_each(|x| out.put(&x.to_be_bytes())),
            Self::Vector6d(v) => v.iter().for_each(|x| out.put(&x.to_be_bytes())),
            Self::Vector6Int32(v) => v.iter().for_each(|x| out.put(&x.to_be_bytes())),
            Self::Vector6Uint32(v) => v.iter().for_each(|x| out.put(&x.to_be_bytes())),
        }
    }
}

/// Writes into a fixed slice; bytes past its end are dropped (callers size the slice first, so
/// that never happens, but it cannot panic either).
struct Writer<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn put(&mut self, bytes: &[u8]) {
        let end = self.pos + bytes.len();
        if let Some(dst) = self.buf.get_mut(self.pos..end) {
            dst.copy_from_slice(bytes);
        }
        self.pos = end;
    }
}

/// Which way a recipe's data flows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Controller to client (`CONTROL_PACKAGE_SETUP_OUTPUTS`).
    Output,
    /// Client to controller (`CONTROL_PACKAGE_SETUP_INPUTS`).
    Input,
}

impl Direction {
    /// `"output"` or `"input"`.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Output => "output",
            Self::Input => "input",
        }
    }
}

/// Checks one variable name: non-empty, ASCII letters, digits and `_` only (so it cannot break
/// the comma-separated list).
///
/// # Errors
/// [`InputError::InvalidArgument`] saying what is wrong with the name.
pub fn check_name(name: &str) -> Result<()> {
    if name.is_empty() {
        return Err(InputError::InvalidArgument("an RTDE variable name is empty".into()).into());
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_'))
    {
        return Err(InputError::InvalidArgument(format!(
            "RTDE variable name {name:?} contains {c:?}; only ASCII letters, digits and '_' are \
             allowed"
        ))
        .into());
    }
    Ok(())
}

/// Joins variable names into the comma-separated list of a setup request, checking each name
/// and the [`MAX_NAME_LIST_LEN`] limit. No trailing comma.
///
/// # Errors
/// [`InputError::InvalidArgument`] for an empty list, a bad name or a list over the limit.
pub fn join_names<S: AsRef<str>>(names: &[S]) -> Result<String> {
    if names.is_empty() {
        return Err(InputError::InvalidArgument(
            "an RTDE recipe needs at least one variable".into(),
        )
        .into());
    }
    let mut list = String::new();
    for (i, name) in names.iter().enumerate() {
        let name = name.as_ref();
        check_name(name)?;
        if i > 0 {
            list.push(',');
        }
        list.push_str(name);
        if list.len() > MAX_NAME_LIST_LEN {
            return Err(InputError::InvalidArgument(format!(
                "RTDE name list exceeds {MAX_NAME_LIST_LEN} bytes at variable {i} ({name:?})"
            ))
            .into());
        }
    }
    Ok(list)
}

/// Splits a name (or type) list received in a setup package, skipping empty entries: `ur_rtde`
/// sends a trailing comma after the last name (`docs/rtde.md` §4).
pub fn split_names(list: &str) -> impl Iterator<Item = &str> {
    list.split(',').filter(|name| !name.is_empty())
}

/// One variable of a recipe.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    name: String,
    ty: FieldType,
    offset: usize,
}

impl Field {
    /// The variable name.
    #[must_use]
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Its type.
    #[must_use]
    pub fn field_type(&self) -> FieldType {
        self.ty
    }

    /// Byte offset of its value among the recipe's values (after the recipe id byte).
    #[must_use]
    pub fn offset(&self) -> usize {
        self.offset
    }
}

/// An agreed recipe: direction, id and typed fields in package order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recipe {
    direction: Direction,
    id: Option<u8>,
    fields: Vec<Field>,
    values_len: usize,
}

impl Recipe {
    /// A recipe from known names and types, e.g. on the controller (simulator) side, or for a
    /// layout fixed in advance.
    ///
    /// `id` is the recipe id carried by every data package: `None` only for a protocol-1 output
    /// recipe, whose packages carry none.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for no fields, a bad name, a name list over
    /// [`MAX_NAME_LIST_LEN`], an input recipe without id, or values too long for one package.
    pub fn new<S, I>(direction: Direction, id: Option<u8>, fields: I) -> Result<Self>
    where
        S: Into<String>,
        I: IntoIterator<Item = (S, FieldType)>,
    {
        if direction == Direction::Input && id.is_none() {
            return Err(
                InputError::InvalidArgument("an RTDE input recipe needs an id".into()).into(),
            );
        }
        let mut out = Vec::new();
        let mut offset = 0;
        let mut list_len = 0;
        for (name, field_type) in fields {
            let name = name.into();
            check_name(&name)?;
            list_len += name.len() + usize::from(!out.is_empty());
            if list_len > MAX_NAME_LIST_LEN {
                return Err(InputError::InvalidArgument(format!(
                    "RTDE name list exceeds {MAX_NAME_LIST_LEN} bytes at variable {name:?}"
                ))
                .into());
            }
            out.push(Field {
                name,
                ty: field_type,
                offset,
            });
            offset += field_type.size();
        }
        if out.is_empty() {
            return Err(InputError::InvalidArgument(
                "an RTDE recipe needs at least one variable".into(),
            )
            .into());
        }
        let recipe = Self {
            direction,
            id,
            fields: out,
            values_len: offset,
        };
        if recipe.package_len() > MAX_PACKAGE_LEN {
            return Err(InputError::InvalidArgument(format!(
                "RTDE recipe values take {offset} bytes, more than one package holds"
            ))
            .into());
        }
        Ok(recipe)
    }

    /// The recipe a setup reply agrees on: `names` as sent, `types` as answered.
    ///
    /// Pass the reply's `recipe_id` ([`super::protocol::Reply::SetupOutputs`] /
    /// [`super::protocol::Reply::SetupInputs`]); `None` for a protocol-1 output setup.
    ///
    /// # Errors
    /// [`RobotError::NotFound`] or [`RobotError::InUse`] naming the first variable the controller
    /// refused (a recipe with any refused variable is unusable); [`RobotError::Protocol`] when the
    /// reply has another number of types than names were sent, or an unknown type name;
    /// [`InputError::InvalidArgument`] as [`Recipe::new`].
    pub fn from_setup_reply<S: AsRef<str>>(
        direction: Direction,
        names: &[S],
        recipe_id: Option<u8>,
        types: &str,
    ) -> Result<Self> {
        let mut answers = Vec::with_capacity(names.len());
        for ty in types.split(',') {
            if answers.len() == names.len() {
                return Err(count_mismatch(direction, names.len(), types));
            }
            answers.push(TypeAnswer::parse(ty)?);
        }
        if answers.len() != names.len() {
            return Err(count_mismatch(direction, names.len(), types));
        }
        for (name, answer) in names.iter().zip(&answers) {
            let field = name.as_ref().to_owned();
            match answer {
                TypeAnswer::NotFound => {
                    return Err(Error::Robot(RobotError::NotFound {
                        field,
                        direction: direction.name(),
                    }))
                }
                TypeAnswer::InUse => return Err(Error::Robot(RobotError::InUse { field })),
                TypeAnswer::Type(_) => {}
            }
        }
        let fields = names
            .iter()
            .zip(answers)
            .filter_map(|(name, answer)| match answer {
                TypeAnswer::Type(t) => Some((name.as_ref().to_owned(), t)),
                TypeAnswer::NotFound | TypeAnswer::InUse => None,
            });
        Self::new(direction, recipe_id, fields)
    }

    /// Output or input.
    #[must_use]
    pub fn direction(&self) -> Direction {
        self.direction
    }

    /// The recipe id carried by its data packages (`None`: protocol-1 output).
    #[must_use]
    pub fn id(&self) -> Option<u8> {
        self.id
    }

    /// The fields in package order.
    #[must_use]
    pub fn fields(&self) -> &[Field] {
        &self.fields
    }

    /// Number of fields (never zero).
    #[must_use]
    pub fn len(&self) -> usize {
        self.fields.len()
    }

    /// Always `false`: a recipe has at least one field.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.fields.is_empty()
    }

    /// Bytes of the values of one data package (without header and id byte).
    #[must_use]
    pub fn values_len(&self) -> usize {
        self.values_len
    }

    /// Bytes of one whole data package on the wire: header, id byte (if any), values.
    #[must_use]
    pub fn package_len(&self) -> usize {
        HEADER_LEN + usize::from(self.id.is_some()) + self.values_len
    }

    /// The comma-separated names for the setup request.
    #[must_use]
    pub fn names_list(&self) -> String {
        let names: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
        names.join(",")
    }

    /// The comma-separated types, as a controller answers the setup.
    #[must_use]
    pub fn types_list(&self) -> String {
        let types: Vec<&str> = self.fields.iter().map(|f| f.ty.name()).collect();
        types.join(",")
    }

    /// Index of the first field with this name.
    #[must_use]
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.fields.iter().position(|f| f.name == name)
    }

    /// Index of a field that must exist with a given type; look fields up once at setup and
    /// index the value slice in the loop.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] when the recipe lacks the field or it has another type.
    pub fn require(&self, name: &str, field_type: FieldType) -> Result<usize> {
        let i = self.index_of(name).ok_or_else(|| {
            Error::Input(InputError::InvalidArgument(format!(
                "RTDE {} recipe has no variable {name:?}",
                self.direction.name()
            )))
        })?;
        let found = self.fields.get(i).map_or(field_type, |f| f.ty);
        if found != field_type {
            return Err(InputError::InvalidArgument(format!(
                "RTDE variable {name:?} is {found}, expected {field_type}"
            ))
            .into());
        }
        Ok(i)
    }

    /// Zero values for every field, a buffer for [`Recipe::decode_into`].
    #[must_use]
    pub fn zero_values(&self) -> Vec<Value> {
        self.fields.iter().map(|f| Value::zero(f.ty)).collect()
    }

    /// Checks a data package's recipe id against this recipe.
    fn check_id(&self, recipe_id: Option<u8>) -> Result<()> {
        if recipe_id == self.id {
            return Ok(());
        }
        let show = |id: Option<u8>| id.map_or_else(|| "none".to_owned(), |i| i.to_string());
        Err(RobotError::Protocol(format!(
            "data package for recipe id {}, but the {} recipe has id {}",
            show(recipe_id),
            self.direction.name(),
            show(self.id)
        ))
        .into())
    }

    /// Decodes the values of one data package into `out`, one value per field.
    ///
    /// `recipe_id` and `values` are what [`super::protocol::Reply::DataPackage`] (or
    /// [`super::protocol::Request::DataPackage`], with `Some(id)`) holds. On success it neither
    /// allocates nor panics; only building an error allocates (its message). On error `out`
    /// may be partly overwritten.
    ///
    /// # Errors
    /// [`RobotError::Protocol`] for another recipe id, a payload of the wrong size for the recipe
    /// or a `BOOL` byte other than 0/1; [`InputError::InvalidArgument`] when `out` does not have
    /// one slot per field.
    pub fn decode_into(
        &self,
        recipe_id: Option<u8>,
        values: &[u8],
        out: &mut [Value],
    ) -> Result<()> {
        self.check_id(recipe_id)?;
        if values.len() != self.values_len {
            return Err(RobotError::Protocol(format!(
                "data package for {} recipe {:?} has {} value bytes, the recipe needs {}",
                self.direction.name(),
                self.id,
                values.len(),
                self.values_len
            ))
            .into());
        }
        if out.len() != self.fields.len() {
            return Err(InputError::InvalidArgument(format!(
                "{} value slots for a recipe of {} fields",
                out.len(),
                self.fields.len()
            ))
            .into());
        }
        let mut r = Reader::new(values, "DATA_PACKAGE");
        for (slot, field) in out.iter_mut().zip(&self.fields) {
            *slot = Value::read(field.ty, &mut r)?;
        }
        r.finish()
    }

    /// Decodes one data package into a new vector of values.
    ///
    /// # Errors
    /// As [`Recipe::decode_into`].
    pub fn decode(&self, recipe_id: Option<u8>, values: &[u8]) -> Result<Vec<Value>> {
        let mut out = self.zero_values();
        self.decode_into(recipe_id, values, &mut out)?;
        Ok(out)
    }

    /// Encodes one whole data package for this recipe (header, id byte, values) at the front
    /// of `buf` and returns its length, [`Recipe::package_len`].
    ///
    /// This is the real-time path: size `buf` once (a stack array or a buffer made at setup)
    /// and call it every tick. On success it neither allocates nor panics; only building an
    /// error allocates (its message). On error `buf` is unchanged.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] when `values` does not have one value of the right type per
    /// field, or `buf` is shorter than [`Recipe::package_len`].
    pub fn encode_into(&self, values: &[Value], buf: &mut [u8]) -> Result<usize> {
        let len = self.package_len();
        if buf.len() < len {
            return Err(InputError::InvalidArgument(format!(
                "buffer of {} bytes for a {len}-byte data package",
                buf.len()
            ))
            .into());
        }
        if values.len() != self.fields.len() {
            return Err(InputError::InvalidArgument(format!(
                "{} values for a recipe of {} fields",
                values.len(),
                self.fields.len()
            ))
            .into());
        }
        for (value, field) in values.iter().zip(&self.fields) {
            if value.field_type() != field.ty {
                return Err(InputError::InvalidArgument(format!(
                    "RTDE variable {:?} is {}, got a {} value",
                    field.name,
                    field.ty,
                    value.field_type()
                ))
                .into());
            }
        }
        // `package_len` <= MAX_PACKAGE_LEN was checked when the recipe was built.
        let size = u16::try_from(len).unwrap_or(u16::MAX);
        let mut w = Writer { buf, pos: 0 };
        w.put(&size.to_be_bytes());
        w.put(&[PackageType::DataPackage.code()]);
        if let Some(id) = self.id {
            w.put(&[id]);
        }
        for value in values {
            value.write(&mut w);
        }
        Ok(len)
    }

    /// Encodes one whole data package into a new vector.
    ///
    /// # Errors
    /// As [`Recipe::encode_into`].
    pub fn encode(&self, values: &[Value]) -> Result<Vec<u8>> {
        let mut buf = vec![0; self.package_len()];
        self.encode_into(values, &mut buf)?;
        Ok(buf)
    }
}

fn count_mismatch(direction: Direction, names: usize, types: &str) -> Error {
    let answered = types.split(',').count();
    Error::Robot(RobotError::Protocol(format!(
        "{} setup reply lists {answered} types for {names} requested variables ({:?})",
        direction.name(),
        excerpt(types)
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::protocol::{
        parse_frame, Decoder, ProtocolVersion, Reply, Request, MAX_PACKAGE_LEN,
    };
    use proptest::prelude::*;

    fn hex(s: &str) -> Vec<u8> {
        let digits: Vec<u8> = s.bytes().filter(u8::is_ascii_hexdigit).collect();
        digits
            .chunks(2)
            .map(|pair| u8::from_str_radix(std::str::from_utf8(pair).unwrap(), 16).unwrap())
            .collect()
    }

    #[test]
    fn control_field_types_match_spec_table() {
        // docs/rtde.md §3 table: type name and bytes.
        let expected = [
            ("BOOL", 1),
            ("UINT8", 1),
            ("UINT32", 4),
            ("UINT64", 8),
            ("INT32", 4),
            ("DOUBLE", 8),
            ("VECTOR3D", 24),
            ("VECTOR6D", 48),
            ("VECTOR6INT32", 24),
            ("VECTOR6UINT32", 24),
        ];
        for (ty, (name, size)) in FieldType::ALL.into_iter().zip(expected) {
            assert_eq!(ty.name(), name);
            assert_eq!(ty.size(), size);
            assert_eq!(FieldType::from_name(name), Some(ty));
            assert_eq!(TypeAnswer::parse(name).unwrap(), TypeAnswer::Type(ty));
            assert_eq!(Value::zero(ty).field_type(), ty);
        }
        assert_eq!(
            TypeAnswer::parse("NOT_FOUND").unwrap(),
            TypeAnswer::NotFound
        );
        assert_eq!(TypeAnswer::parse("IN_USE").unwrap(), TypeAnswer::InUse);
        assert!(TypeAnswer::parse("double").is_err());
        assert!(TypeAnswer::parse("").is_err());
    }

    #[test]
    fn control_golden_output_recipe() {
        // docs/rtde.md §2: O v2 reply `00 13 4f 01` + "DOUBLE,VECTOR6D" for names
        // timestamp,actual_q; then "U output v2 for that recipe: 00 3c 55 01 + 8 + 48 value bytes
        // (60 total)".
        let mut reply = hex("00 13 4f 01");
        reply.extend_from_slice(b"DOUBLE,VECTOR6D");
        let (frame, _) = parse_frame(&reply, MAX_PACKAGE_LEN).unwrap().unwrap();
        let Reply::SetupOutputs { recipe_id, types } =
            Reply::decode(frame, ProtocolVersion::V2).unwrap()
        else {
            panic!()
        };
        let names = ["timestamp", "actual_q"];
        let recipe = Recipe::from_setup_reply(Direction::Output, &names, recipe_id, types).unwrap();
        assert_eq!(recipe.package_len(), 60);
        assert_eq!(recipe.fields()[1].offset(), 8);
        assert_eq!(recipe.names_list(), "timestamp,actual_q");
        assert_eq!(recipe.types_list(), "DOUBLE,VECTOR6D");

        // Values: timestamp 100.0 (0x4059000000000000), actual_q = 0.5, -1.0, 0, 0, 2.0, 1.5.
        let package = hex(
            "00 3c 55 01 4059000000000000 3fe0000000000000 bff0000000000000 \
             0000000000000000 0000000000000000 4000000000000000 3ff8000000000000",
        );
        let (frame, _) = parse_frame(&package, MAX_PACKAGE_LEN).unwrap().unwrap();
        let Reply::DataPackage { recipe_id, values } =
            Reply::decode(frame, ProtocolVersion::V2).unwrap()
        else {
            panic!()
        };
        let decoded = recipe.decode(recipe_id, values).unwrap();
        assert_eq!(decoded[0], Value::Double(100.0));
        assert_eq!(
            decoded[1].as_vector6d(),
            Some([0.5, -1.0, 0.0, 0.0, 2.0, 1.5])
        );
        assert_eq!(recipe.encode(&decoded).unwrap(), package);
        let ts = recipe.require("timestamp", FieldType::Double).unwrap();
        assert_eq!(decoded[ts].as_f64(), Some(100.0));
        assert!(recipe.require("actual_q", FieldType::Double).is_err());
        assert!(recipe.require("actual_qd", FieldType::Vector6d).is_err());
    }

    #[test]
    fn control_golden_input_recipe() {
        // docs/rtde.md §2: "I reply 00 10 49 01 + DOUBLE,INT32; U input 00 10 55 01
        // 3ff8000000000000 00000007" (names as UR's client sends them, docs/rtde.md §14.11).
        let names = ["input_double_register_24", "input_int_register_24"];
        let recipe =
            Recipe::from_setup_reply(Direction::Input, &names, Some(1), "DOUBLE,INT32").unwrap();
        let mut buf = [0xaa; 32];
        let n = recipe
            .encode_into(&[Value::Double(1.5), Value::Int32(7)], &mut buf)
            .unwrap();
        assert_eq!(buf[..n], hex("00 10 55 01 3ff8000000000000 00000007"));
        assert_eq!(buf[n..], [0xaa; 16], "nothing written past the package");
        // The controller side decodes it as a request.
        let (frame, _) = parse_frame(&buf[..n], MAX_PACKAGE_LEN).unwrap().unwrap();
        let Request::DataPackage { recipe_id, values } =
            Request::decode(frame, ProtocolVersion::V2).unwrap()
        else {
            panic!()
        };
        let decoded = recipe.decode(Some(recipe_id), values).unwrap();
        assert_eq!(decoded, [Value::Double(1.5), Value::Int32(7)]);
    }

    #[test]
    fn control_every_type_has_golden_bytes() {
        // Big-endian layouts of docs/rtde.md §3 ("struct" column: ? B I Q i d 3d 6d 6i 6I), one
        // field of each type in one input recipe, id 3.
        let fields: Vec<(String, FieldType)> = FieldType::ALL
            .iter()
            .enumerate()
            .map(|(i, &t)| (format!("f{i}"), t))
            .collect();
        let recipe = Recipe::new(Direction::Input, Some(3), fields).unwrap();
        let values = [
            Value::Bool(true),
            Value::Uint8(0xfe),
            Value::Uint32(0x0102_0304),
            Value::Uint64(0x0102_0304_0506_0708),
            Value::Int32(-2),
            Value::Double(-0.0),
            Value::Vector3d([1.0, 2.0, -2.0]),
            Value::Vector6d([1.0, 0.0, 0.0, 0.0, 0.0, 0.25]),
            Value::Vector6Int32([253, -1, 0, 0, 0, 1]),
            Value::Vector6Uint32([0, 1, 2, 3, 4, 0xffff_ffff]),
        ];
        let expected = hex(&[
            "00 96 55 03",
            "01",
            "fe",
            "01020304",
            "0102030405060708",
            "fffffffe",
            "8000000000000000",
            "3ff0000000000000 4000000000000000 c000000000000000",
            "3ff0000000000000 0000000000000000 0000000000000000 0000000000000000 \
             0000000000000000 3fd0000000000000",
            "000000fd ffffffff 00000000 00000000 00000000 00000001",
            "00000000 00000001 00000002 00000003 00000004 ffffffff",
        ]
        .concat());
        assert_eq!(expected.len(), recipe.package_len());
        assert_eq!(recipe.package_len(), 0x96);
        let bytes = recipe.encode(&values).unwrap();
        assert_eq!(bytes, expected);
        let back = recipe.decode(Some(3), &bytes[4..]).unwrap();
        assert_eq!(back.len(), values.len());
        for (a, b) in back.iter().zip(&values) {
            assert_eq!(format!("{a:?}"), format!("{b:?}"), "-0.0 keeps its sign");
        }
    }

    #[test]
    fn control_not_found_and_in_use_name_the_field() {
        // docs/rtde.md §2/§4: NOT_FOUND for an unknown name, IN_USE for an owned input; docs/rtde.md
        // §14.4-5 (what ur_rtde does on each).
        let names = ["timestamp", "actual_TCP_forc", "actual_q"];
        let err = Recipe::from_setup_reply(
            Direction::Output,
            &names,
            Some(0),
            "DOUBLE,NOT_FOUND,VECTOR6D",
        )
        .unwrap_err();
        assert_eq!(
            err,
            Error::Robot(RobotError::NotFound {
                field: "actual_TCP_forc".into(),
                direction: "output"
            })
        );
        assert!(err.to_string().contains("\"actual_TCP_forc\""), "{err}");

        let names = ["input_int_register_0", "input_double_register_0"];
        let err = Recipe::from_setup_reply(Direction::Input, &names, Some(0), "IN_USE,DOUBLE")
            .unwrap_err();
        assert_eq!(
            err,
            Error::Robot(RobotError::InUse {
                field: "input_int_register_0".into()
            })
        );
        assert!(err.to_string().contains("input_int_register_0"));

        // The first refused field is named, whichever kind it is.
        let err = Recipe::from_setup_reply(Direction::Input, &names, Some(0), "INT32,NOT_FOUND")
            .unwrap_err();
        assert_eq!(
            err,
            Error::Robot(RobotError::NotFound {
                field: "input_double_register_0".into(),
                direction: "input"
            })
        );
    }

    #[test]
    fn control_setup_reply_mismatches_are_protocol_errors() {
        let names = ["a", "b"];
        for types in [
            "DOUBLE",
            "DOUBLE,DOUBLE,DOUBLE",
            "",
            "DOUBLE,",
            "DOUBLE,FLOAT",
        ] {
            let err =
                Recipe::from_setup_reply(Direction::Output, &names, Some(1), types).unwrap_err();
            assert!(
                matches!(err, Error::Robot(RobotError::Protocol(_))),
                "{types:?}: {err}"
            );
        }
        // A hostile, very long type list: error after names.len() + 1 entries, message bounded.
        let long = "DOUBLE,".repeat(5000);
        let err = Recipe::from_setup_reply(Direction::Output, &names, Some(1), &long).unwrap_err();
        assert!(err.to_string().len() < 300, "{err}");
    }

    #[test]
    fn control_data_package_mismatches_are_errors() {
        let recipe = Recipe::new(
            Direction::Output,
            Some(1),
            [("timestamp", FieldType::Double)],
        )
        .unwrap();
        let mut out = recipe.zero_values();
        let value = 1.0f64.to_be_bytes();
        assert!(recipe.decode_into(Some(1), &value, &mut out).is_ok());
        for bad in [&value[..7], &[0; 9][..], &[][..]] {
            let err = recipe.decode_into(Some(1), bad, &mut out).unwrap_err();
            assert!(
                matches!(&err, Error::Robot(RobotError::Protocol(m)) if m.contains("value bytes")),
                "{err}"
            );
        }
        assert!(matches!(
            recipe.decode_into(Some(2), &value, &mut out),
            Err(Error::Robot(RobotError::Protocol(_)))
        ));
        assert!(matches!(
            recipe.decode_into(None, &value, &mut out),
            Err(Error::Robot(RobotError::Protocol(_)))
        ));
        assert!(recipe.decode_into(Some(1), &value, &mut []).is_err());
        // BOOL bytes other than 0/1 are rejected (misaligned or hostile data).
        let flags = Recipe::new(Direction::Output, None, [("b", FieldType::Bool)]).unwrap();
        assert_eq!(flags.decode(None, &[1]).unwrap(), [Value::Bool(true)]);
        assert!(flags.decode(None, &[2]).is_err());
        // Encoding checks counts, types and buffer size, and leaves the buffer alone on error.
        let mut buf = [7u8; 12];
        assert!(recipe.encode_into(&[Value::Int32(1)], &mut buf).is_err());
        assert!(recipe.encode_into(&[], &mut buf).is_err());
        assert!(recipe
            .encode_into(&[Value::Double(1.0)], &mut buf[..11])
            .is_err());
        assert_eq!(buf, [7; 12]);
        assert_eq!(
            recipe.encode_into(&[Value::Double(1.0)], &mut buf).unwrap(),
            12
        );
    }

    #[test]
    fn control_recipe_construction_limits() {
        assert!(Recipe::new::<&str, _>(Direction::Output, Some(1), []).is_err());
        assert!(Recipe::new(Direction::Input, None, [("a", FieldType::Bool)]).is_err());
        for bad in ["", "a,b", "a b", "größe", "x\0"] {
            assert!(
                Recipe::new(Direction::Output, Some(1), [(bad, FieldType::Bool)]).is_err(),
                "{bad:?}"
            );
            assert!(check_name(bad).is_err());
        }
        // The name-list limit of docs/rtde.md §4 (2048 bytes): 1024 one-letter names are 2047
        // bytes.
        let fits: Vec<(String, FieldType)> = (0..1024)
            .map(|_| ("a".into(), FieldType::Vector6d))
            .collect();
        let recipe = Recipe::new(Direction::Output, Some(1), fits).unwrap();
        assert_eq!(recipe.names_list().len(), 2047);
        assert!(recipe.package_len() <= MAX_PACKAGE_LEN);
        let over: Vec<(String, FieldType)> =
            (0..1025).map(|_| ("a".into(), FieldType::Bool)).collect();
        assert!(Recipe::new(Direction::Output, Some(1), over).is_err());
        let names: Vec<&str> = vec!["a"; 1025];
        assert!(join_names(&names).is_err());
        assert_eq!(join_names(&names[..1024]).unwrap().len(), 2047);
        assert!(join_names::<&str>(&[]).is_err());
        assert_eq!(
            join_names(&["timestamp", "actual_q"]).unwrap(),
            "timestamp,actual_q"
        );
        // ur_rtde's trailing comma (docs/rtde.md §4).
        assert_eq!(
            split_names("timestamp,actual_q,").collect::<Vec<_>>(),
            ["timestamp", "actual_q"]
        );
        assert!(recipe.index_of("a") == Some(0) && !recipe.is_empty());
    }

    fn any_value() -> impl Strategy<Value = Value> {
        prop_oneof![
            any::<bool>().prop_map(Value::Bool),
            any::<u8>().prop_map(Value::Uint8),
            any::<u32>().prop_map(Value::Uint32),
            any::<u64>().prop_map(Value::Uint64),
            any::<i32>().prop_map(Value::Int32),
            any::<u64>().prop_map(|b| Value::Double(f64::from_bits(b))),
            any::<[u64; 3]>().prop_map(|b| Value::Vector3d(b.map(f64::from_bits))),
            any::<[u64; 6]>().prop_map(|b| Value::Vector6d(b.map(f64::from_bits))),
            any::<[i32; 6]>().prop_map(Value::Vector6Int32),
            any::<[u32; 6]>().prop_map(Value::Vector6Uint32),
        ]
    }

    proptest! {
        #[test]
        fn control_random_recipes_roundtrip(
            values in proptest::collection::vec(any_value(), 1..40),
            id in any::<u8>(),
            output_v1 in any::<bool>(),
        ) {
            let (direction, id) = if output_v1 { (Direction::Output, None) } else { (Direction::Input, Some(id)) };
            let fields: Vec<(String, FieldType)> =
                values.iter().enumerate().map(|(i, v)| (format!("v_{i}"), v.field_type())).collect();
            let recipe = Recipe::new(direction, id, fields).unwrap();
            // The controller's reply for these names rebuilds the same recipe.
            let names: Vec<&str> = recipe.fields().iter().map(Field::name).collect();
            let again = Recipe::from_setup_reply(direction, &names, id, &recipe.types_list()).unwrap();
            prop_assert_eq!(&again, &recipe);

            let mut buf = vec![0; recipe.package_len() + 5];
            let n = recipe.encode_into(&values, &mut buf).unwrap();
            prop_assert_eq!(n, recipe.package_len());
            // Through the streaming decoder and the package parser, as the session sees it.
            let mut decoder = Decoder::new();
            decoder.feed(&buf[..n]);
            let frame = decoder.next_frame().unwrap().unwrap();
            let version = if output_v1 { ProtocolVersion::V1 } else { ProtocolVersion::V2 };
            let (rid, payload) = match Reply::decode(frame, version).unwrap() {
                Reply::DataPackage { recipe_id, values } => (recipe_id, values),
                other => panic!("{other:?}"),
            };
            let mut out = recipe.zero_values();
            recipe.decode_into(rid, payload, &mut out).unwrap();
            // Bitwise equality (NaN payloads and -0.0 included): re-encode and compare bytes.
            let mut again = vec![0; n];
            recipe.encode_into(&out, &mut again).unwrap();
            prop_assert_eq!(&again[..], &buf[..n]);
        }

        #[test]
        fn control_arbitrary_values_bytes_never_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..300),
            types in proptest::collection::vec(0usize..10, 1..8),
        ) {
            let fields: Vec<(String, FieldType)> =
                types.iter().enumerate().map(|(i, &t)| (format!("f{i}"), FieldType::ALL[t])).collect();
            let recipe = Recipe::new(Direction::Output, Some(1), fields).unwrap();
            let mut out = recipe.zero_values();
            let ok = recipe.decode_into(Some(1), &bytes, &mut out).is_ok();
            if ok {
                prop_assert_eq!(bytes.len(), recipe.values_len());
            }
            let text = String::from_utf8_lossy(&bytes);
            let _ = Recipe::from_setup_reply(Direction::Output, &["a", "b"], Some(1), &text);
        }
    }
}
