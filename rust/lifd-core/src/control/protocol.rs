//! The RTDE wire protocol: package framing, the eight package types and their payloads, and a
//! streaming decoder for TCP byte streams.
//!
//! Everything here is pure code over byte slices (no sockets, no clocks), written from the
//! project's RTDE specification (`docs/rtde.md` §1-4). Every multi-byte number is big-endian; a
//! package is `u16 size` (the whole package, this 3-byte header included) + `u8 type` + payload.
//!
//! * [`Decoder`] turns arbitrary TCP reads (split or merged packages) into whole [`Frame`]s, with
//!   a buffer of fixed size allocated once; [`Decoder::drain_newest_data`] implements "newest
//!   package wins" for the real-time loop.
//! * [`Request`] (client to controller) and [`Reply`] (controller to client) are the typed
//!   packages of protocol version 2 and of the version 1 fallback, each with `decode` and
//!   `encode`. Data package values stay raw bytes here; [`super::recipe::Recipe`] types them.
//!
//! Nothing in this module panics on input, and no function allocates more than a bounded
//! amount: a package is at most [`MAX_PACKAGE_LEN`] bytes, so every buffer and string built
//! from peer bytes is bounded by that.

use std::fmt;

use crate::{Error, InputError, Result, RobotError};

/// The TCP port an RTDE controller listens on.
pub const DEFAULT_PORT: u16 = 30004;
/// Bytes of the package header: `u16 size` + `u8 type`.
pub const HEADER_LEN: usize = 3;
/// The largest package the `u16` size field can describe, header included.
pub const MAX_PACKAGE_LEN: usize = u16::MAX as usize;
/// The largest payload of one package.
pub const MAX_PAYLOAD_LEN: usize = MAX_PACKAGE_LEN - HEADER_LEN;
/// The longest message or source a protocol-2 text message can carry (`u8` length prefixes).
pub const MAX_TEXT_LEN: usize = u8::MAX as usize;

/// The RTDE protocol version in force on a connection.
///
/// A connection speaks version 1 until the controller accepts a
/// [`Request::RequestProtocolVersion`] for 2; a controller that rejects it keeps version 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ProtocolVersion {
    /// The original protocol: no output frequency, no output recipe id, short text messages.
    V1,
    /// Output frequency in the output setup, recipe ids on output data, text with a source.
    V2,
}

impl ProtocolVersion {
    /// The number sent in a [`Request::RequestProtocolVersion`].
    #[must_use]
    pub const fn number(self) -> u16 {
        match self {
            Self::V1 => 1,
            Self::V2 => 2,
        }
    }

    /// The version with this number, if the protocol defines one.
    #[must_use]
    pub const fn from_number(number: u16) -> Option<Self> {
        match number {
            1 => Some(Self::V1),
            2 => Some(Self::V2),
            _ => None,
        }
    }
}

/// The type byte of a package. Requests and their replies share the code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PackageType {
    /// `V` (86): ask for a protocol version; the reply says whether it was accepted.
    RequestProtocolVersion,
    /// `v` (118): ask for the controller software version.
    GetUrControlVersion,
    /// `M` (77): a log line, either way.
    TextMessage,
    /// `U` (85): recipe values; outputs from the controller, inputs from the client.
    DataPackage,
    /// `O` (79): set up the output recipe.
    ControlPackageSetupOutputs,
    /// `I` (73): set up an input recipe.
    ControlPackageSetupInputs,
    /// `S` (83): start output streaming.
    ControlPackageStart,
    /// `P` (80): pause output streaming.
    ControlPackagePause,
}

impl PackageType {
    /// All eight types, in the order of the specification's table.
    pub const ALL: [Self; 8] = [
        Self::RequestProtocolVersion,
        Self::GetUrControlVersion,
        Self::TextMessage,
        Self::DataPackage,
        Self::ControlPackageSetupOutputs,
        Self::ControlPackageSetupInputs,
        Self::ControlPackageStart,
        Self::ControlPackagePause,
    ];

    /// The type byte on the wire.
    #[must_use]
    pub const fn code(self) -> u8 {
        match self {
            Self::RequestProtocolVersion => b'V',
            Self::GetUrControlVersion => b'v',
            Self::TextMessage => b'M',
            Self::DataPackage => b'U',
            Self::ControlPackageSetupOutputs => b'O',
            Self::ControlPackageSetupInputs => b'I',
            Self::ControlPackageStart => b'S',
            Self::ControlPackagePause => b'P',
        }
    }

    /// The type with this byte, if RTDE defines one.
    #[must_use]
    pub const fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            b'V' => Self::RequestProtocolVersion,
            b'v' => Self::GetUrControlVersion,
            b'M' => Self::TextMessage,
            b'U' => Self::DataPackage,
            b'O' => Self::ControlPackageSetupOutputs,
            b'I' => Self::ControlPackageSetupInputs,
            b'S' => Self::ControlPackageStart,
            b'P' => Self::ControlPackagePause,
            _ => return None,
        })
    }

    /// The protocol's name for the type (`"DATA_PACKAGE"`), for messages and logs.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::RequestProtocolVersion => "REQUEST_PROTOCOL_VERSION",
            Self::GetUrControlVersion => "GET_URCONTROL_VERSION",
            Self::TextMessage => "TEXT_MESSAGE",
            Self::DataPackage => "DATA_PACKAGE",
            Self::ControlPackageSetupOutputs => "CONTROL_PACKAGE_SETUP_OUTPUTS",
            Self::ControlPackageSetupInputs => "CONTROL_PACKAGE_SETUP_INPUTS",
            Self::ControlPackageStart => "CONTROL_PACKAGE_START",
            Self::ControlPackagePause => "CONTROL_PACKAGE_PAUSE",
        }
    }
}

impl fmt::Display for PackageType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One whole package as framed on the wire, borrowing its payload from the bytes it came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// The type byte, known to be one RTDE defines.
    pub package_type: PackageType,
    /// The bytes after the 3-byte header.
    pub payload: &'a [u8],
}

impl Frame<'_> {
    /// Bytes of the whole package on the wire, header included.
    #[must_use]
    pub fn encoded_len(&self) -> usize {
        HEADER_LEN + self.payload.len()
    }
}

/// Checks the header at the start of `bytes` and says how long its package is.
///
/// Returns `Ok(None)` while the bytes cannot yet decide (fewer than a header, or a package not
/// wholly present), `Ok(Some(len))` when the first `len` bytes are one whole package. The size
/// field is checked as soon as its two bytes are present, the type byte as soon as it is.
///
/// # Errors
/// [`RobotError::Protocol`] for a size below [`HEADER_LEN`] or above `max_len`, or an unknown type
/// byte. Either means the stream has lost its framing and cannot be resynchronised.
pub fn peek_frame_len(bytes: &[u8], max_len: usize) -> Result<Option<usize>> {
    let (Some(&hi), Some(&lo)) = (bytes.first(), bytes.get(1)) else {
        return Ok(None);
    };
    let size = usize::from(u16::from_be_bytes([hi, lo]));
    if size < HEADER_LEN {
        return Err(RobotError::Protocol(format!(
            "package declares size {size}, smaller than the {HEADER_LEN}-byte header"
        ))
        .into());
    }
    if size > max_len {
        return Err(RobotError::Protocol(format!(
            "package declares size {size}, above the limit of {max_len} bytes"
        ))
        .into());
    }
    let Some(&code) = bytes.get(2) else {
        return Ok(None);
    };
    if PackageType::from_code(code).is_none() {
        return Err(unknown_type(code));
    }
    Ok((bytes.len() >= size).then_some(size))
}

fn unknown_type(code: u8) -> Error {
    let shown = if code.is_ascii_graphic() {
        format!(" ({:?})", char::from(code))
    } else {
        String::new()
    };
    Error::Robot(RobotError::Protocol(format!(
        "unknown package type 0x{code:02x}{shown}"
    )))
}

/// Splits the first whole package off `bytes`: the frame and the bytes it took.
///
/// # Errors
/// As [`peek_frame_len`].
pub fn parse_frame(bytes: &[u8], max_len: usize) -> Result<Option<(Frame<'_>, usize)>> {
    let Some(len) = peek_frame_len(bytes, max_len)? else {
        return Ok(None);
    };
    Ok(frame_at(bytes, 0, len).map(|frame| (frame, len)))
}

/// The frame of `len` bytes at `at` in `bytes`, whose header [`peek_frame_len`] has checked.
fn frame_at(bytes: &[u8], at: usize, len: usize) -> Option<Frame<'_>> {
    let package = bytes.get(at..at.checked_add(len)?)?;
    let package_type = PackageType::from_code(*package.get(2)?)?;
    Some(Frame {
        package_type,
        payload: package.get(HEADER_LEN..)?,
    })
}

/// Iterates over the whole packages at the start of a byte slice.
///
/// Stops at the first incomplete package ([`FrameIter::remainder`] is what is left) or at the
/// first framing error, which it yields once.
#[derive(Debug, Clone)]
pub struct FrameIter<'a> {
    bytes: &'a [u8],
    max_len: usize,
    failed: bool,
}

impl<'a> FrameIter<'a> {
    /// Frames in `bytes`, packages of up to [`MAX_PACKAGE_LEN`] bytes.
    #[must_use]
    pub fn new(bytes: &'a [u8]) -> Self {
        Self {
            bytes,
            max_len: MAX_PACKAGE_LEN,
            failed: false,
        }
    }

    /// The bytes not yet yielded as frames: an incomplete package, or where an error was.
    #[must_use]
    pub fn remainder(&self) -> &'a [u8] {
        self.bytes
    }
}

impl<'a> Iterator for FrameIter<'a> {
    type Item = Result<Frame<'a>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match parse_frame(self.bytes, self.max_len) {
            Ok(Some((frame, len))) => {
                self.bytes = self.bytes.get(len..).unwrap_or_default();
                Some(Ok(frame))
            }
            Ok(None) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// What one drain of a burst of packages found: the newest data package and how many older
/// ones it superseded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Burst<'a> {
    /// The last [`PackageType::DataPackage`] of the burst, if there was one.
    pub newest: Option<Frame<'a>>,
    /// Data packages of the burst that were dropped because a newer one followed.
    pub skipped: usize,
}

/// Keeps only the newest data package of a burst of frames ("newest package wins").
///
/// Frames of any other type are handed to `on_other` in arrival order (text messages to log, a
/// pause acknowledgement), so nothing but superseded data is lost.
///
/// # Errors
/// The first error of `frames` or of `on_other`.
pub fn keep_newest<'a, I, F>(frames: I, mut on_other: F) -> Result<Burst<'a>>
where
    I: IntoIterator<Item = Result<Frame<'a>>>,
    F: FnMut(Frame<'a>) -> Result<()>,
{
    let mut burst = Burst {
        newest: None,
        skipped: 0,
    };
    for frame in frames {
        let frame = frame?;
        if frame.package_type == PackageType::DataPackage {
            if burst.newest.replace(frame).is_some() {
                burst.skipped += 1;
            }
        } else {
            on_other(frame)?;
        }
    }
    Ok(burst)
}

/// A streaming decoder: bytes as TCP delivers them in, whole packages out.
///
/// The buffer is allocated once, at construction, and holds twice the largest package allowed,
/// so a partial package always fits and nothing a peer sends can make it grow. After that the
/// decoder never allocates: [`Decoder::spare_mut`] and [`Decoder::commit`] let a socket read
/// straight into it, and the frames it yields borrow from it.
///
/// A framing error (size below the header or above the limit, unknown type byte) is fatal for
/// the connection: RTDE has no resynchronisation marker. The decoder keeps returning the error
/// until [`Decoder::clear`].
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: Box<[u8]>,
    /// First byte not yet yielded.
    start: usize,
    /// One past the last byte received.
    end: usize,
    max_len: usize,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// A decoder for packages of any size the protocol allows ([`MAX_PACKAGE_LEN`]).
    #[must_use]
    pub fn new() -> Self {
        Self::with_buffer(MAX_PACKAGE_LEN)
    }

    /// A decoder that rejects packages longer than `max_len` bytes (header included), with a
    /// buffer of `2 * max_len` bytes. A session that knows its recipes can pass a tight limit
    /// so garbage is caught at the first header.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] unless `HEADER_LEN <= max_len <= MAX_PACKAGE_LEN`.
    pub fn with_max_package_len(max_len: usize) -> Result<Self> {
        if !(HEADER_LEN..=MAX_PACKAGE_LEN).contains(&max_len) {
            return Err(InputError::InvalidArgument(format!(
                "max_package_len must be in [{HEADER_LEN}, {MAX_PACKAGE_LEN}], got {max_len}"
            ))
            .into());
        }
        Ok(Self::with_buffer(max_len))
    }

    fn with_buffer(max_len: usize) -> Self {
        Self {
            buf: vec![0; 2 * max_len].into_boxed_slice(),
            start: 0,
            end: 0,
            max_len,
        }
    }

    /// The longest package accepted, header included.
    #[must_use]
    pub fn max_package_len(&self) -> usize {
        self.max_len
    }

    /// Size of the fixed buffer.
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.buf.len()
    }

    /// Bytes received but not yet yielded as frames.
    #[must_use]
    pub fn buffered(&self) -> usize {
        self.end - self.start
    }

    /// Drops everything buffered, e.g. after a reconnect.
    pub fn clear(&mut self) {
        self.start = 0;
        self.end = 0;
    }

    /// Moves the unread bytes to the front, so the free space is one slice.
    fn compact(&mut self) {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
    }

    /// The free space at the end of the buffer, to read from a socket into; follow with
    /// [`Decoder::commit`]. Frames yielded before this call are invalidated by it (the borrow
    /// checker enforces that).
    ///
    /// While the first buffered package is incomplete the slice is never empty, because the
    /// buffer holds twice the largest package.
    pub fn spare_mut(&mut self) -> &mut [u8] {
        self.compact();
        let end = self.end;
        self.buf.get_mut(end..).unwrap_or_default()
    }

    /// Marks `n` bytes written into [`Decoder::spare_mut`] as received.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] when `n` is larger than the spare space.
    pub fn commit(&mut self, n: usize) -> Result<()> {
        let spare = self.buf.len() - self.end;
        if n > spare {
            return Err(InputError::InvalidArgument(format!(
                "commit of {n} bytes, but only {spare} bytes were free"
            ))
            .into());
        }
        self.end += n;
        Ok(())
    }

    /// Copies as much of `bytes` as fits and returns how many bytes that was; feed the rest
    /// after taking frames out. [`Decoder::push`] does that loop.
    pub fn feed(&mut self, bytes: &[u8]) -> usize {
        let spare = self.spare_mut();
        let n = spare.len().min(bytes.len());
        if let (Some(dst), Some(src)) = (spare.get_mut(..n), bytes.get(..n)) {
            dst.copy_from_slice(src);
        }
        self.end += n;
        n
    }

    /// The next whole package, or `None` until more bytes arrive.
    ///
    /// # Errors
    /// [`RobotError::Protocol`] on a framing error (see [`peek_frame_len`]); it is not consumed, so
    /// every later call reports it again.
    pub fn next_frame(&mut self) -> Result<Option<Frame<'_>>> {
        let pending = self.buf.get(self.start..self.end).unwrap_or_default();
        let Some(len) = peek_frame_len(pending, self.max_len)? else {
            return Ok(None);
        };
        let at = self.start;
        self.start += len;
        Ok(frame_at(&self.buf, at, len))
    }

    /// Feeds all of `bytes`, however many packages or package pieces they hold, and hands each
    /// package completed by them to `on_frame` in order.
    ///
    /// # Errors
    /// A framing error, or the first error of `on_frame`; bytes after it are not fed.
    pub fn push<F>(&mut self, mut bytes: &[u8], mut on_frame: F) -> Result<()>
    where
        F: FnMut(Frame<'_>) -> Result<()>,
    {
        loop {
            let n = self.feed(bytes);
            bytes = bytes.get(n..).unwrap_or_default();
            while let Some(frame) = self.next_frame()? {
                on_frame(frame)?;
            }
            if bytes.is_empty() {
                return Ok(());
            }
        }
    }

    /// Takes every whole package buffered, keeping only the newest data package ("newest
    /// package wins"); every other package goes to `on_other` in arrival order.
    ///
    /// This is what the real-time loop calls after each socket read: when the controller or the
    /// network delivers several output packages at once, only the newest state matters, and
    /// [`Burst::skipped`] counts the rest. It does not allocate.
    ///
    /// # Errors
    /// A framing error, or the first error of `on_other`. Packages before the error are
    /// consumed.
    pub fn drain_newest_data<F>(&mut self, mut on_other: F) -> Result<Burst<'_>>
    where
        F: FnMut(Frame<'_>) -> Result<()>,
    {
        let mut newest: Option<(usize, usize)> = None;
        let mut skipped = 0;
        loop {
            let pending = self.buf.get(self.start..self.end).unwrap_or_default();
            let Some(len) = peek_frame_len(pending, self.max_len)? else {
                break;
            };
            let at = self.start;
            self.start += len;
            let Some(frame) = frame_at(&self.buf, at, len) else {
                break;
            };
            if frame.package_type == PackageType::DataPackage {
                if newest.replace((at, len)).is_some() {
                    skipped += 1;
                }
            } else {
                on_other(frame)?;
            }
        }
        // Consumed bytes stay in place until the next `feed`/`spare_mut`, which need `&mut self`
        // and so cannot run while the returned frame is alive.
        let newest = newest.and_then(|(at, len)| frame_at(&self.buf, at, len));
        Ok(Burst { newest, skipped })
    }
}

/// Reads big-endian numbers off the front of a payload, never past its end.
#[derive(Debug, Clone)]
pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    what: &'static str,
}

impl<'a> Reader<'a> {
    /// A reader over `bytes`; `what` names the package in error messages.
    pub(crate) fn new(bytes: &'a [u8], what: &'static str) -> Self {
        Self { bytes, what }
    }

    /// Bytes not read yet.
    pub(crate) fn rest(&self) -> &'a [u8] {
        self.bytes
    }

    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.bytes.len() < n {
            return Err(RobotError::Protocol(format!(
                "{} is truncated: needs {n} more bytes, {} left",
                self.what,
                self.bytes.len()
            ))
            .into());
        }
        let (head, tail) = self.bytes.split_at(n);
        self.bytes = tail;
        Ok(head)
    }

    pub(crate) fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let bytes = self.take(N)?;
        let mut out = [0; N];
        out.copy_from_slice(bytes);
        Ok(out)
    }

    pub(crate) fn u8(&mut self) -> Result<u8> {
        Ok(self.array::<1>()?[0])
    }

    pub(crate) fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_be_bytes(self.array()?))
    }

    pub(crate) fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_be_bytes(self.array()?))
    }

    pub(crate) fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_be_bytes(self.array()?))
    }

    /// A `u8` that must be 0 or 1.
    pub(crate) fn flag(&mut self) -> Result<bool> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            b => Err(RobotError::Protocol(format!(
                "{}: flag byte {b} is neither 0 nor 1",
                self.what
            ))
            .into()),
        }
    }

    /// Fails unless every byte was read.
    pub(crate) fn finish(&self) -> Result<()> {
        if self.bytes.is_empty() {
            Ok(())
        } else {
            Err(RobotError::Protocol(format!(
                "{} has {} unexpected trailing bytes",
                self.what,
                self.bytes.len()
            ))
            .into())
        }
    }

    /// The rest as ASCII text (names or types lists).
    pub(crate) fn ascii_rest(&mut self) -> Result<&'a str> {
        let rest = self.take(self.bytes.len())?;
        ascii(rest, self.what)
    }
}

fn ascii<'a>(bytes: &'a [u8], what: &str) -> Result<&'a str> {
    if let Some(pos) = bytes.iter().position(|b| !b.is_ascii()) {
        return Err(
            RobotError::Protocol(format!("{what}: byte {pos} of the text is not ASCII")).into(),
        );
    }
    std::str::from_utf8(bytes)
        .map_err(|e| Error::Robot(RobotError::Protocol(format!("{what}: {e}"))))
}

/// Writes one package (header + payload pieces) at the end of `out`.
///
/// # Errors
/// [`InputError::InvalidArgument`] when the payload is longer than [`MAX_PAYLOAD_LEN`]; `out` is
/// then unchanged.
pub fn write_package(out: &mut Vec<u8>, package_type: PackageType, parts: &[&[u8]]) -> Result<()> {
    let payload: usize = parts.iter().map(|p| p.len()).sum();
    let size = u16::try_from(HEADER_LEN + payload).map_err(|_| {
        Error::Input(InputError::InvalidArgument(format!(
            "{package_type} payload of {payload} bytes exceeds the {MAX_PAYLOAD_LEN}-byte limit"
        )))
    })?;
    out.reserve(usize::from(size));
    out.extend_from_slice(&size.to_be_bytes());
    out.push(package_type.code());
    for part in parts {
        out.extend_from_slice(part);
    }
    Ok(())
}

/// The controller software version (`GET_URCONTROL_VERSION` reply), e.g. `5.11.1.108318`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ControllerVersion {
    /// 3 = CB3, 5 = e-Series, 10 = `PolyScope` X.
    pub major: u32,
    /// Minor version.
    pub minor: u32,
    /// Bug-fix version.
    pub bugfix: u32,
    /// Build number.
    pub build: u32,
}

impl ControllerVersion {
    /// The highest output rate the controller streams at: 125 Hz up to CB3 (major <= 3), 500 Hz
    /// on e-Series and later. This is also the rate a client should default to.
    #[must_use]
    pub fn max_output_frequency(&self) -> f64 {
        if self.major <= 3 {
            125.0
        } else {
            500.0
        }
    }

    /// Checks an output rate for this controller: finite and in `(0, max_output_frequency]`.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] naming the valid range.
    pub fn check_output_frequency(&self, hz: f64) -> Result<()> {
        let max = self.max_output_frequency();
        if hz.is_finite() && hz > 0.0 && hz <= max {
            Ok(())
        } else {
            Err(InputError::InvalidArgument(format!(
                "RTDE output frequency {hz} Hz is outside (0, {max}] for controller {self}"
            ))
            .into())
        }
    }
}

impl fmt::Display for ControllerVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}.{}.{}.{}",
            self.major, self.minor, self.bugfix, self.build
        )
    }
}

/// Severity of a text message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MessageLevel {
    /// 0.
    Exception,
    /// 1.
    Error,
    /// 2.
    Warning,
    /// 3.
    Info,
    /// Any other byte, kept as sent.
    Other(u8),
}

impl MessageLevel {
    /// The level byte on the wire.
    #[must_use]
    pub const fn code(self) -> u8 {
        match self {
            Self::Exception => 0,
            Self::Error => 1,
            Self::Warning => 2,
            Self::Info => 3,
            Self::Other(b) => b,
        }
    }

    /// The level of a byte; bytes above 3 become [`MessageLevel::Other`].
    #[must_use]
    pub const fn from_code(code: u8) -> Self {
        match code {
            0 => Self::Exception,
            1 => Self::Error,
            2 => Self::Warning,
            3 => Self::Info,
            b => Self::Other(b),
        }
    }
}

/// A text message. The bytes are not NUL-terminated and need not be UTF-8.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TextMessage<'a> {
    /// Severity.
    pub level: MessageLevel,
    /// The text.
    pub message: &'a [u8],
    /// Who sent it (protocol 2 only; empty in version 1).
    pub source: &'a [u8],
}

impl TextMessage<'_> {
    /// The text, with invalid UTF-8 replaced.
    #[must_use]
    pub fn message_lossy(&self) -> std::borrow::Cow<'_, str> {
        String::from_utf8_lossy(self.message)
    }

    /// The source, with invalid UTF-8 replaced.
    #[must_use]
    pub fn source_lossy(&self) -> std::borrow::Cow<'_, str> {
        String::from_utf8_lossy(self.source)
    }

    /// Protocol 2 layout, the same both ways: `u8 n, n bytes, u8 m, m bytes, u8 level`.
    fn decode_v2(payload: &[u8]) -> Result<TextMessage<'_>> {
        let mut r = Reader::new(payload, "TEXT_MESSAGE");
        let n = r.u8()?;
        let message = r.take(usize::from(n))?;
        let m = r.u8()?;
        let source = r.take(usize::from(m))?;
        let level = MessageLevel::from_code(r.u8()?);
        r.finish()?;
        Ok(TextMessage {
            level,
            message,
            source,
        })
    }

    /// Protocol 1 layout of the controller's messages: `u8 level` + the rest as text.
    fn decode_v1(payload: &[u8]) -> Result<TextMessage<'_>> {
        let mut r = Reader::new(payload, "TEXT_MESSAGE");
        let level = MessageLevel::from_code(r.u8()?);
        Ok(TextMessage {
            level,
            message: r.rest(),
            source: &[],
        })
    }

    fn encode_v2(&self, out: &mut Vec<u8>) -> Result<()> {
        let n = text_len(self.message, "message")?;
        let m = text_len(self.source, "source")?;
        write_package(
            out,
            PackageType::TextMessage,
            &[&[n], self.message, &[m], self.source, &[self.level.code()]],
        )
    }

    fn encode_v1(&self, out: &mut Vec<u8>) -> Result<()> {
        if !self.source.is_empty() {
            return Err(InputError::InvalidArgument(
                "protocol 1 text messages carry no source; leave it empty".into(),
            )
            .into());
        }
        write_package(
            out,
            PackageType::TextMessage,
            &[&[self.level.code()], self.message],
        )
    }
}

fn text_len(text: &[u8], what: &str) -> Result<u8> {
    u8::try_from(text.len()).map_err(|_| {
        Error::Input(InputError::InvalidArgument(format!(
            "text message {what} of {} bytes exceeds the {MAX_TEXT_LEN}-byte limit of protocol 2",
            text.len()
        )))
    })
}

/// A package a client sends to the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request<'a> {
    /// `V`: ask to speak this protocol version (clients ask for 2).
    RequestProtocolVersion {
        /// The version number asked for.
        version: u16,
    },
    /// `v`: ask for the controller version.
    GetUrControlVersion,
    /// `M`: a line for the controller's log (protocol 2 only).
    TextMessage(TextMessage<'a>),
    /// `O`: set up the output recipe.
    SetupOutputs {
        /// Output rate in Hz: required in protocol 2, absent in 1 (which streams at the
        /// controller rate).
        frequency: Option<f64>,
        /// Variable names, comma separated (see [`super::recipe::join_names`]).
        names: &'a str,
    },
    /// `I`: set up an input recipe.
    SetupInputs {
        /// Variable names, comma separated.
        names: &'a str,
    },
    /// `S`: start streaming outputs.
    Start,
    /// `P`: pause streaming.
    Pause,
    /// `U`: new input values for one input recipe (see [`super::recipe::Recipe::encode_into`]
    /// for the typed, allocation-free path).
    DataPackage {
        /// The input recipe the values follow.
        recipe_id: u8,
        /// The values, in recipe order.
        values: &'a [u8],
    },
}

impl<'a> Request<'a> {
    /// The package type this request travels as.
    #[must_use]
    pub fn package_type(&self) -> PackageType {
        match self {
            Self::RequestProtocolVersion { .. } => PackageType::RequestProtocolVersion,
            Self::GetUrControlVersion => PackageType::GetUrControlVersion,
            Self::TextMessage(_) => PackageType::TextMessage,
            Self::SetupOutputs { .. } => PackageType::ControlPackageSetupOutputs,
            Self::SetupInputs { .. } => PackageType::ControlPackageSetupInputs,
            Self::Start => PackageType::ControlPackageStart,
            Self::Pause => PackageType::ControlPackagePause,
            Self::DataPackage { .. } => PackageType::DataPackage,
        }
    }

    /// Decodes a request as a controller (or simulator) receives it.
    ///
    /// # Errors
    /// [`RobotError::Protocol`] when the payload does not have the layout of its type in `version`
    /// (truncated, trailing bytes, non-ASCII names, a text message under protocol 1).
    pub fn decode(frame: Frame<'a>, version: ProtocolVersion) -> Result<Self> {
        let p = frame.payload;
        let mut r = Reader::new(p, frame.package_type.name());
        let request = match frame.package_type {
            PackageType::RequestProtocolVersion => {
                let version = r.u16()?;
                r.finish()?;
                Self::RequestProtocolVersion { version }
            }
            PackageType::GetUrControlVersion => {
                r.finish()?;
                Self::GetUrControlVersion
            }
            PackageType::TextMessage => match version {
                ProtocolVersion::V2 => Self::TextMessage(TextMessage::decode_v2(p)?),
                ProtocolVersion::V1 => {
                    return Err(RobotError::Protocol(
                        "protocol 1 defines no text message from the client".into(),
                    )
                    .into())
                }
            },
            PackageType::ControlPackageSetupOutputs => {
                let frequency = match version {
                    ProtocolVersion::V2 => Some(r.f64()?),
                    ProtocolVersion::V1 => None,
                };
                Self::SetupOutputs {
                    frequency,
                    names: r.ascii_rest()?,
                }
            }
            PackageType::ControlPackageSetupInputs => Self::SetupInputs {
                names: r.ascii_rest()?,
            },
            PackageType::ControlPackageStart => {
                r.finish()?;
                Self::Start
            }
            PackageType::ControlPackagePause => {
                r.finish()?;
                Self::Pause
            }
            PackageType::DataPackage => Self::DataPackage {
                recipe_id: r.u8()?,
                values: r.rest(),
            },
        };
        Ok(request)
    }

    /// Appends the encoded package to `out` (reuse one buffer to avoid allocating).
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for what the protocol cannot carry: an output frequency that
    /// is missing (protocol 2), present (protocol 1) or not a positive finite number, a text
    /// message under protocol 1 or longer than 255 bytes, names that are not ASCII, a payload
    /// over [`MAX_PAYLOAD_LEN`]. `out` is unchanged on error.
    pub fn encode_into(&self, version: ProtocolVersion, out: &mut Vec<u8>) -> Result<()> {
        let ty = self.package_type();
        match *self {
            Self::RequestProtocolVersion { version: v } => {
                write_package(out, ty, &[&v.to_be_bytes()])
            }
            Self::GetUrControlVersion | Self::Start | Self::Pause => write_package(out, ty, &[]),
            Self::TextMessage(ref text) => match version {
                ProtocolVersion::V2 => text.encode_v2(out),
                ProtocolVersion::V1 => Err(InputError::InvalidArgument(
                    "protocol 1 defines no text message from the client".into(),
                )
                .into()),
            },
            Self::SetupOutputs { frequency, names } => {
                check_ascii_arg(names)?;
                match (version, frequency) {
                    (ProtocolVersion::V2, Some(hz)) if hz.is_finite() && hz > 0.0 => {
                        write_package(out, ty, &[&hz.to_be_bytes(), names.as_bytes()])
                    }
                    (ProtocolVersion::V2, Some(hz)) => Err(InputError::InvalidArgument(format!(
                        "output frequency must be a positive finite number of Hz, got {hz}"
                    ))
                    .into()),
                    (ProtocolVersion::V2, None) => Err(InputError::InvalidArgument(
                        "protocol 2 output setup needs a frequency".into(),
                    )
                    .into()),
                    (ProtocolVersion::V1, None) => write_package(out, ty, &[names.as_bytes()]),
                    (ProtocolVersion::V1, Some(_)) => Err(InputError::InvalidArgument(
                        "protocol 1 output setup has no frequency (it streams at the \
                         controller rate)"
                            .into(),
                    )
                    .into()),
                }
            }
            Self::SetupInputs { names } => {
                check_ascii_arg(names)?;
                write_package(out, ty, &[names.as_bytes()])
            }
            Self::DataPackage { recipe_id, values } => {
                write_package(out, ty, &[&[recipe_id], values])
            }
        }
    }

    /// The encoded package in a new buffer.
    ///
    /// # Errors
    /// As [`Request::encode_into`].
    pub fn encode(&self, version: ProtocolVersion) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.encode_into(version, &mut out)?;
        Ok(out)
    }
}

fn check_ascii_arg(text: &str) -> Result<()> {
    if text.is_ascii() {
        Ok(())
    } else {
        Err(InputError::InvalidArgument(format!("RTDE names must be ASCII, got {text:?}")).into())
    }
}

/// A package the controller sends to a client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply<'a> {
    /// `V`: whether the requested protocol version was accepted.
    ProtocolVersion {
        /// Accepted (the connection now speaks it) or not (it keeps speaking version 1).
        accepted: bool,
    },
    /// `v`: the controller version.
    UrControlVersion(ControllerVersion),
    /// `M`: a log line or an error from the controller.
    TextMessage(TextMessage<'a>),
    /// `O`: the answer to an output setup.
    SetupOutputs {
        /// The output recipe id (protocol 2; `None` in 1), echoed in every output package.
        recipe_id: Option<u8>,
        /// One type name per requested variable, comma separated; `NOT_FOUND` for unknown
        /// names (see [`super::recipe::Recipe::from_setup_reply`]).
        types: &'a str,
    },
    /// `I`: the answer to an input setup.
    SetupInputs {
        /// The input recipe id (each successful setup gets the next one, from 1).
        recipe_id: u8,
        /// One type name per requested variable; `NOT_FOUND` or `IN_USE` for unusable ones.
        types: &'a str,
    },
    /// `S`: whether streaming started.
    Start {
        /// Accepted or refused.
        accepted: bool,
    },
    /// `P`: whether streaming paused.
    Pause {
        /// Accepted or refused.
        accepted: bool,
    },
    /// `U`: one output sample (see [`super::recipe::Recipe::decode_into`]).
    DataPackage {
        /// The output recipe id (protocol 2; `None` in 1).
        recipe_id: Option<u8>,
        /// The values, in recipe order.
        values: &'a [u8],
    },
}

impl<'a> Reply<'a> {
    /// The package type this reply travels as.
    #[must_use]
    pub fn package_type(&self) -> PackageType {
        match self {
            Self::ProtocolVersion { .. } => PackageType::RequestProtocolVersion,
            Self::UrControlVersion(_) => PackageType::GetUrControlVersion,
            Self::TextMessage(_) => PackageType::TextMessage,
            Self::SetupOutputs { .. } => PackageType::ControlPackageSetupOutputs,
            Self::SetupInputs { .. } => PackageType::ControlPackageSetupInputs,
            Self::Start { .. } => PackageType::ControlPackageStart,
            Self::Pause { .. } => PackageType::ControlPackagePause,
            Self::DataPackage { .. } => PackageType::DataPackage,
        }
    }

    /// Decodes a package from the controller. Does not allocate unless it fails.
    ///
    /// # Errors
    /// [`RobotError::Protocol`] when the payload does not have the layout of its type in `version`:
    /// truncated, trailing bytes, an accepted flag other than 0/1, non-ASCII type names.
    pub fn decode(frame: Frame<'a>, version: ProtocolVersion) -> Result<Self> {
        let p = frame.payload;
        let mut r = Reader::new(p, frame.package_type.name());
        let reply = match frame.package_type {
            PackageType::RequestProtocolVersion => {
                let accepted = r.flag()?;
                r.finish()?;
                Self::ProtocolVersion { accepted }
            }
            PackageType::GetUrControlVersion => {
                let v = ControllerVersion {
                    major: r.u32()?,
                    minor: r.u32()?,
                    bugfix: r.u32()?,
                    build: r.u32()?,
                };
                r.finish()?;
                Self::UrControlVersion(v)
            }
            PackageType::TextMessage => Self::TextMessage(match version {
                ProtocolVersion::V2 => TextMessage::decode_v2(p)?,
                ProtocolVersion::V1 => TextMessage::decode_v1(p)?,
            }),
            PackageType::ControlPackageSetupOutputs => {
                let recipe_id = match version {
                    ProtocolVersion::V2 => Some(r.u8()?),
                    ProtocolVersion::V1 => None,
                };
                Self::SetupOutputs {
                    recipe_id,
                    types: r.ascii_rest()?,
                }
            }
            PackageType::ControlPackageSetupInputs => Self::SetupInputs {
                recipe_id: r.u8()?,
                types: r.ascii_rest()?,
            },
            PackageType::ControlPackageStart => {
                let accepted = r.flag()?;
                r.finish()?;
                Self::Start { accepted }
            }
            PackageType::ControlPackagePause => {
                let accepted = r.flag()?;
                r.finish()?;
                Self::Pause { accepted }
            }
            PackageType::DataPackage => {
                let recipe_id = match version {
                    ProtocolVersion::V2 => Some(r.u8()?),
                    ProtocolVersion::V1 => None,
                };
                Self::DataPackage {
                    recipe_id,
                    values: r.rest(),
                }
            }
        };
        Ok(reply)
    }

    /// Appends the encoded package to `out` (what a controller or simulator sends).
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] when a recipe id is missing (protocol 2) or present
    /// (protocol 1) where that version has none, for text the version cannot carry, type
    /// names that are not ASCII, or a payload over [`MAX_PAYLOAD_LEN`]. `out` is unchanged on
    /// error.
    pub fn encode_into(&self, version: ProtocolVersion, out: &mut Vec<u8>) -> Result<()> {
        let ty = self.package_type();
        match *self {
            Self::ProtocolVersion { accepted }
            | Self::Start { accepted }
            | Self::Pause { accepted } => write_package(out, ty, &[&[u8::from(accepted)]]),
            Self::UrControlVersion(v) => write_package(
                out,
                ty,
                &[
                    &v.major.to_be_bytes(),
                    &v.minor.to_be_bytes(),
                    &v.bugfix.to_be_bytes(),
                    &v.build.to_be_bytes(),
                ],
            ),
            Self::TextMessage(ref text) => match version {
                ProtocolVersion::V2 => text.encode_v2(out),
                ProtocolVersion::V1 => text.encode_v1(out),
            },
            Self::SetupOutputs { recipe_id, types } => {
                check_ascii_arg(types)?;
                let id = versioned_id(recipe_id, version, "output setup reply")?;
                write_package(out, ty, &[id.as_slice(), types.as_bytes()])
            }
            Self::SetupInputs { recipe_id, types } => {
                check_ascii_arg(types)?;
                write_package(out, ty, &[&[recipe_id], types.as_bytes()])
            }
            Self::DataPackage { recipe_id, values } => {
                let id = versioned_id(recipe_id, version, "output data package")?;
                write_package(out, ty, &[id.as_slice(), values])
            }
        }
    }

    /// The encoded package in a new buffer.
    ///
    /// # Errors
    /// As [`Reply::encode_into`].
    pub fn encode(&self, version: ProtocolVersion) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.encode_into(version, &mut out)?;
        Ok(out)
    }
}

/// The output recipe id bytes of a package: one byte in protocol 2, none in 1.
fn versioned_id(id: Option<u8>, version: ProtocolVersion, what: &str) -> Result<Option<u8>> {
    match (version, id) {
        (ProtocolVersion::V2, Some(_)) | (ProtocolVersion::V1, None) => Ok(id),
        (ProtocolVersion::V2, None) => Err(InputError::InvalidArgument(format!(
            "a protocol 2 {what} needs a recipe id"
        ))
        .into()),
        (ProtocolVersion::V1, Some(_)) => {
            Err(InputError::InvalidArgument(format!("a protocol 1 {what} has no recipe id")).into())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Hex with optional spaces, as the spec writes golden bytes.
    fn hex(s: &str) -> Vec<u8> {
        let digits: Vec<u8> = s.bytes().filter(u8::is_ascii_hexdigit).collect();
        digits
            .chunks(2)
            .map(|pair| u8::from_str_radix(std::str::from_utf8(pair).unwrap(), 16).unwrap())
            .collect()
    }

    fn one_frame(bytes: &[u8]) -> Frame<'_> {
        let (frame, len) = parse_frame(bytes, MAX_PACKAGE_LEN).unwrap().unwrap();
        assert_eq!(len, bytes.len());
        frame
    }

    /// Decodes `bytes` as one reply, checks that encoding gives the same bytes back, and
    /// returns the reply. The bytes are leaked so tests can pass temporaries.
    fn reply_roundtrip(bytes: &[u8], version: ProtocolVersion) -> Reply<'static> {
        let bytes: &'static [u8] = Vec::leak(bytes.to_vec());
        let reply = Reply::decode(one_frame(bytes), version).unwrap();
        assert_eq!(reply.encode(version).unwrap(), bytes);
        reply
    }

    /// As [`reply_roundtrip`], for a request.
    fn request_roundtrip(bytes: &[u8], version: ProtocolVersion) -> Request<'static> {
        let bytes: &'static [u8] = Vec::leak(bytes.to_vec());
        let request = Request::decode(one_frame(bytes), version).unwrap();
        assert_eq!(request.encode(version).unwrap(), bytes);
        request
    }

    fn is_protocol(e: &Error, needle: &str) -> bool {
        matches!(e, Error::Robot(RobotError::Protocol(m)) if m.contains(needle))
    }

    #[test]
    fn control_type_codes_match_spec_table() {
        // docs/rtde.md §1 table: ASCII letter, decimal and hex columns.
        let expected = [
            (
                PackageType::RequestProtocolVersion,
                86,
                "REQUEST_PROTOCOL_VERSION",
            ),
            (
                PackageType::GetUrControlVersion,
                118,
                "GET_URCONTROL_VERSION",
            ),
            (PackageType::TextMessage, 77, "TEXT_MESSAGE"),
            (PackageType::DataPackage, 85, "DATA_PACKAGE"),
            (
                PackageType::ControlPackageSetupOutputs,
                79,
                "CONTROL_PACKAGE_SETUP_OUTPUTS",
            ),
            (
                PackageType::ControlPackageSetupInputs,
                73,
                "CONTROL_PACKAGE_SETUP_INPUTS",
            ),
            (
                PackageType::ControlPackageStart,
                83,
                "CONTROL_PACKAGE_START",
            ),
            (
                PackageType::ControlPackagePause,
                80,
                "CONTROL_PACKAGE_PAUSE",
            ),
        ];
        for (ty, code, name) in expected {
            assert_eq!(ty.code(), code);
            assert_eq!(ty.name(), name);
            assert_eq!(PackageType::from_code(code), Some(ty));
        }
        let known = (0..=255u8)
            .filter(|&c| PackageType::from_code(c).is_some())
            .count();
        assert_eq!(known, 8);
    }

    #[test]
    fn control_golden_protocol_version() {
        // docs/rtde.md §2 golden bytes: "V request 00 05 56 00 02; V accept 00 04 56 01".
        let req = request_roundtrip(&hex("00 05 56 00 02"), ProtocolVersion::V1);
        assert_eq!(req, Request::RequestProtocolVersion { version: 2 });
        for v in [ProtocolVersion::V1, ProtocolVersion::V2] {
            assert_eq!(
                reply_roundtrip(&hex("00 04 56 01"), v),
                Reply::ProtocolVersion { accepted: true }
            );
        }
        // A rejection is the same package with 0 (docs/rtde.md §2: "u8 accepted (1/0)").
        assert_eq!(
            reply_roundtrip(&hex("00 04 56 00"), ProtocolVersion::V1),
            Reply::ProtocolVersion { accepted: false }
        );
    }

    #[test]
    fn control_golden_controller_version() {
        // docs/rtde.md §2: "v request 00 03 76; v reply for 5.11.1.108318
        // 00 13 76 00000005 0000000b 00000001 0001a71e".
        let req = request_roundtrip(&hex("00 03 76"), ProtocolVersion::V2);
        assert_eq!(req, Request::GetUrControlVersion);
        let reply = reply_roundtrip(
            &hex("00 13 76 00000005 0000000b 00000001 0001a71e"),
            ProtocolVersion::V2,
        );
        let Reply::UrControlVersion(v) = reply else {
            panic!("{reply:?}")
        };
        assert_eq!(
            v,
            ControllerVersion {
                major: 5,
                minor: 11,
                bugfix: 1,
                build: 108_318
            }
        );
        assert_eq!(v.to_string(), "5.11.1.108318");
        assert!((v.max_output_frequency() - 500.0).abs() < f64::EPSILON);
        assert!(v.check_output_frequency(500.0).is_ok());
        assert!(v.check_output_frequency(500.5).is_err());
        assert!(v.check_output_frequency(0.0).is_err());
        assert!(v.check_output_frequency(f64::NAN).is_err());
        // docs/rtde.md §4: "major 3 = CB3 (max 125 Hz)".
        let cb3 = ControllerVersion {
            major: 3,
            minor: 15,
            bugfix: 7,
            build: 0,
        };
        assert!((cb3.max_output_frequency() - 125.0).abs() < f64::EPSILON);
        assert!(cb3.check_output_frequency(500.0).is_err());
    }

    #[test]
    fn control_golden_setup_outputs() {
        // docs/rtde.md §2: "O v2 request for timestamp,actual_q at 125 Hz: 00 1d 4f
        // 405f400000000000 + 18 ASCII bytes; reply 00 13 4f 01 + DOUBLE,VECTOR6D. (500.0 Hz =
        // 407f400000000000.)"
        let mut bytes = hex("00 1d 4f 405f400000000000");
        bytes.extend_from_slice(b"timestamp,actual_q");
        let req = request_roundtrip(&bytes, ProtocolVersion::V2);
        assert_eq!(
            req,
            Request::SetupOutputs {
                frequency: Some(125.0),
                names: "timestamp,actual_q"
            }
        );
        let at500 = Request::SetupOutputs {
            frequency: Some(500.0),
            names: "timestamp,actual_q",
        };
        assert_eq!(
            at500.encode(ProtocolVersion::V2).unwrap()[3..11],
            hex("407f400000000000")
        );

        let mut bytes = hex("00 13 4f 01");
        bytes.extend_from_slice(b"DOUBLE,VECTOR6D");
        let reply = reply_roundtrip(&bytes, ProtocolVersion::V2);
        assert_eq!(
            reply,
            Reply::SetupOutputs {
                recipe_id: Some(1),
                types: "DOUBLE,VECTOR6D"
            }
        );

        // Protocol 1 (docs/rtde.md §2 table "O (v1)"): names only, types only; sizes shrink by 8
        // and 1.
        let mut v1 = hex("00 15 4f");
        v1.extend_from_slice(b"timestamp,actual_q");
        let req = request_roundtrip(&v1, ProtocolVersion::V1);
        assert_eq!(
            req,
            Request::SetupOutputs {
                frequency: None,
                names: "timestamp,actual_q"
            }
        );
        let mut v1 = hex("00 12 4f");
        v1.extend_from_slice(b"DOUBLE,VECTOR6D");
        let reply = reply_roundtrip(&v1, ProtocolVersion::V1);
        assert_eq!(
            reply,
            Reply::SetupOutputs {
                recipe_id: None,
                types: "DOUBLE,VECTOR6D"
            }
        );
    }

    #[test]
    fn control_golden_setup_inputs_start_pause() {
        // docs/rtde.md §2: "I reply 00 10 49 01 + DOUBLE,INT32"; request = names only (table "I").
        let mut bytes = hex("00 10 49 01");
        bytes.extend_from_slice(b"DOUBLE,INT32");
        for v in [ProtocolVersion::V1, ProtocolVersion::V2] {
            let reply = reply_roundtrip(&bytes, v);
            assert_eq!(
                reply,
                Reply::SetupInputs {
                    recipe_id: 1,
                    types: "DOUBLE,INT32"
                }
            );
        }
        let names = "input_double_register_24,input_int_register_24";
        let req = Request::SetupInputs { names }
            .encode(ProtocolVersion::V2)
            .unwrap();
        assert_eq!(req[..3], [0, (3 + names.len()) as u8, b'I']);
        assert_eq!(
            request_roundtrip(&req, ProtocolVersion::V2),
            Request::SetupInputs { names }
        );

        // docs/rtde.md §2: "S 00 03 53 / 00 04 53 01; P 00 03 50 / 00 04 50 01".
        assert_eq!(
            request_roundtrip(&hex("00 03 53"), ProtocolVersion::V2),
            Request::Start
        );
        assert_eq!(
            request_roundtrip(&hex("00 03 50"), ProtocolVersion::V2),
            Request::Pause
        );
        let start = reply_roundtrip(&hex("00 04 53 01"), ProtocolVersion::V2);
        assert_eq!(start, Reply::Start { accepted: true });
        let pause = reply_roundtrip(&hex("00 04 50 01"), ProtocolVersion::V1);
        assert_eq!(pause, Reply::Pause { accepted: true });
    }

    #[test]
    fn control_golden_data_packages() {
        // docs/rtde.md §2: "U input 00 10 55 01 3ff8000000000000 00000007" (recipe 1: 1.5, 7).
        let bytes = hex("00 10 55 01 3ff8000000000000 00000007");
        let req = request_roundtrip(&bytes, ProtocolVersion::V2);
        assert_eq!(
            req,
            Request::DataPackage {
                recipe_id: 1,
                values: &bytes[4..]
            }
        );
        // docs/rtde.md §2: "U output v2 for that recipe: 00 3c 55 01 + 8 + 48 value bytes (60
        // total)".
        let mut out = hex("00 3c 55 01");
        out.extend((0..56).map(|i| i as u8));
        let reply = reply_roundtrip(&out, ProtocolVersion::V2);
        assert_eq!(
            reply,
            Reply::DataPackage {
                recipe_id: Some(1),
                values: &out[4..]
            }
        );
        // Protocol 1 output (docs/rtde.md §2 "U out (v1)"): no id byte, so 59 bytes.
        let mut v1 = hex("00 3b 55");
        v1.extend((0..56).map(|i| i as u8));
        let reply = reply_roundtrip(&v1, ProtocolVersion::V1);
        assert_eq!(
            reply,
            Reply::DataPackage {
                recipe_id: None,
                values: &v1[3..]
            }
        );
    }

    #[test]
    fn control_golden_text_messages() {
        // docs/rtde.md §2: "M v2 00 0b 4d 02 6869 03 737263 03" = "hi" from "src" at level 3
        // (info).
        let bytes = hex("00 0b 4d 02 6869 03 737263 03");
        let text = TextMessage {
            level: MessageLevel::Info,
            message: b"hi",
            source: b"src",
        };
        assert_eq!(
            reply_roundtrip(&bytes, ProtocolVersion::V2),
            Reply::TextMessage(text)
        );
        assert_eq!(
            request_roundtrip(&bytes, ProtocolVersion::V2),
            Request::TextMessage(text)
        );
        assert_eq!(text.message_lossy(), "hi");
        assert_eq!(text.source_lossy(), "src");
        // docs/rtde.md §2 "M (v1)": u8 level + message bytes (rest of package). Level 1 = error.
        let v1 = hex("00 07 4d 01 6f6f70");
        let reply = reply_roundtrip(&v1, ProtocolVersion::V1);
        let expected = TextMessage {
            level: MessageLevel::Error,
            message: b"oop",
            source: b"",
        };
        assert_eq!(reply, Reply::TextMessage(expected));
        // Clients send no text under protocol 1 (docs/rtde.md §2 "M (v1)" request column is empty).
        assert!(Request::decode(one_frame(&v1), ProtocolVersion::V1).is_err());
        assert!(Request::TextMessage(expected)
            .encode(ProtocolVersion::V1)
            .is_err());
        // Levels (docs/rtde.md §2: 0 exception, 1 error, 2 warning, 3 info).
        for code in 0..=255u8 {
            assert_eq!(MessageLevel::from_code(code).code(), code);
        }
        assert_eq!(MessageLevel::from_code(0), MessageLevel::Exception);
        assert_eq!(MessageLevel::from_code(2), MessageLevel::Warning);
    }

    #[test]
    fn control_encode_rejects_what_the_wire_cannot_carry() {
        let v2 = ProtocolVersion::V2;
        let v1 = ProtocolVersion::V1;
        let names = "timestamp";
        assert!(Request::SetupOutputs {
            frequency: None,
            names
        }
        .encode(v2)
        .is_err());
        assert!(Request::SetupOutputs {
            frequency: Some(125.0),
            names
        }
        .encode(v1)
        .is_err());
        for hz in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(Request::SetupOutputs {
                frequency: Some(hz),
                names
            }
            .encode(v2)
            .is_err());
        }
        assert!(Request::SetupInputs { names: "größe" }.encode(v2).is_err());
        let long = vec![b'x'; 256];
        let text = TextMessage {
            level: MessageLevel::Info,
            message: &long,
            source: b"",
        };
        assert!(Request::TextMessage(text).encode(v2).is_err());
        let text = TextMessage {
            level: MessageLevel::Info,
            message: b"x",
            source: b"s",
        };
        assert!(Reply::TextMessage(text).encode(v1).is_err());
        assert!(Reply::DataPackage {
            recipe_id: None,
            values: &[]
        }
        .encode(v2)
        .is_err());
        assert!(Reply::DataPackage {
            recipe_id: Some(1),
            values: &[]
        }
        .encode(v1)
        .is_err());
        let huge = vec![0u8; MAX_PAYLOAD_LEN];
        let mut out = vec![9];
        let err = Request::DataPackage {
            recipe_id: 1,
            values: &huge,
        }
        .encode_into(v2, &mut out);
        assert!(err.is_err());
        assert_eq!(out, [9], "out is unchanged on error");
        // One byte less fits exactly: 3 + 1 + 65531 = 65535.
        let fits = &huge[..MAX_PAYLOAD_LEN - 1];
        let bytes = Request::DataPackage {
            recipe_id: 1,
            values: fits,
        }
        .encode(v2)
        .unwrap();
        assert_eq!(bytes.len(), MAX_PACKAGE_LEN);
        assert_eq!(bytes[..3], [0xff, 0xff, b'U']);
    }

    #[test]
    fn control_hostile_headers_are_errors() {
        // Size below the header (docs/rtde.md §1: "size < 3 is a framing error").
        for size in 0..3u8 {
            let err = peek_frame_len(&[0, size], MAX_PACKAGE_LEN).unwrap_err();
            assert!(is_protocol(&err, "smaller than the 3-byte header"), "{err}");
        }
        // Unknown type byte.
        let err = peek_frame_len(&hex("00 03 41"), MAX_PACKAGE_LEN).unwrap_err();
        assert!(
            is_protocol(&err, "unknown package type 0x41 ('A')"),
            "{err}"
        );
        // Above a configured limit: rejected from the two size bytes alone.
        let err = peek_frame_len(&hex("ff ff"), 4096).unwrap_err();
        assert!(is_protocol(&err, "above the limit of 4096"), "{err}");
        // Incomplete is not an error.
        assert_eq!(peek_frame_len(&[], MAX_PACKAGE_LEN).unwrap(), None);
        assert_eq!(peek_frame_len(&[0], MAX_PACKAGE_LEN).unwrap(), None);
        assert_eq!(
            peek_frame_len(&hex("00 04"), MAX_PACKAGE_LEN).unwrap(),
            None
        );
        assert_eq!(
            peek_frame_len(&hex("00 04 53"), MAX_PACKAGE_LEN).unwrap(),
            None
        );
        assert_eq!(
            peek_frame_len(&hex("00 04 53 01 00"), MAX_PACKAGE_LEN).unwrap(),
            Some(4)
        );
        assert!(Decoder::with_max_package_len(2).is_err());
        assert!(Decoder::with_max_package_len(MAX_PACKAGE_LEN + 1).is_err());
    }

    #[test]
    fn control_hostile_payloads_are_errors() {
        let v2 = ProtocolVersion::V2;
        let cases: &[(&str, &str)] = &[
            ("00 03 56", "truncated"),          // V reply without the flag
            ("00 05 56 01 00", "trailing"),     // V reply too long
            ("00 04 56 02", "neither 0 nor 1"), // V reply flag 2
            ("00 12 76 00000005 0000000b 00000001 0001a7", "truncated"), // v reply short
            ("00 03 4f", "truncated"),          // O reply without id
            ("00 03 49", "truncated"),          // I reply without id
            ("00 05 4f 01 ff", "not ASCII"),    // O types not ASCII
            ("00 03 53", "truncated"),          // S reply without flag
            ("00 05 50 01 01", "trailing"),     // P reply too long
            ("00 03 55", "truncated"),          // v2 U without id
            ("00 04 4d 05", "truncated"),       // M v2: n = 5, nothing follows
            ("00 06 4d 01 41 00", "truncated"), // M v2: no level byte
            ("00 08 4d 01 41 00 03 00", "trailing"), // M v2: extra byte
        ];
        for (bytes, needle) in cases {
            let bytes = hex(bytes);
            let err = Reply::decode(one_frame(&bytes), v2).unwrap_err();
            assert!(is_protocol(&err, needle), "{bytes:02x?}: {err}");
        }
        let requests: &[(&str, &str)] = &[
            ("00 04 56 00", "truncated"),             // V request with one byte
            ("00 04 76 00", "trailing"),              // v request with payload
            ("00 0a 4f 405f4000000000", "truncated"), // O v2 without full frequency
            ("00 04 53 00", "trailing"),              // S request with payload
            ("00 03 55", "truncated"),                // U input without id
        ];
        for (bytes, needle) in requests {
            let bytes = hex(bytes);
            let err = Request::decode(one_frame(&bytes), v2).unwrap_err();
            assert!(is_protocol(&err, needle), "{bytes:02x?}: {err}");
        }
    }

    /// A stream with one package of every reply type, for the decoder tests.
    fn reply_stream() -> (Vec<u8>, Vec<Vec<u8>>) {
        let v2 = ProtocolVersion::V2;
        let replies = [
            Reply::ProtocolVersion { accepted: true },
            Reply::UrControlVersion(ControllerVersion {
                major: 5,
                minor: 11,
                bugfix: 1,
                build: 7,
            }),
            Reply::TextMessage(TextMessage {
                level: MessageLevel::Warning,
                message: b"w",
                source: b"",
            }),
            Reply::SetupOutputs {
                recipe_id: Some(1),
                types: "DOUBLE,VECTOR6D",
            },
            Reply::SetupInputs {
                recipe_id: 2,
                types: "INT32",
            },
            Reply::Start { accepted: true },
            Reply::DataPackage {
                recipe_id: Some(1),
                values: &[1; 56],
            },
            Reply::DataPackage {
                recipe_id: Some(1),
                values: &[2; 56],
            },
            Reply::Pause { accepted: true },
        ];
        let packages: Vec<Vec<u8>> = replies.iter().map(|r| r.encode(v2).unwrap()).collect();
        (packages.concat(), packages)
    }

    fn decode_in_chunks(stream: &[u8], cuts: &[usize]) -> Vec<Vec<u8>> {
        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        let mut prev = 0;
        for &cut in cuts.iter().chain(std::iter::once(&stream.len())) {
            let cut = cut.clamp(prev, stream.len());
            decoder
                .push(&stream[prev..cut], |f| {
                    let mut bytes = Vec::new();
                    write_package(&mut bytes, f.package_type, &[f.payload]).unwrap();
                    got.push(bytes);
                    Ok(())
                })
                .unwrap();
            prev = cut;
        }
        assert_eq!(decoder.buffered(), 0);
        got
    }

    #[test]
    fn control_decoder_byte_by_byte_and_all_at_once() {
        let (stream, packages) = reply_stream();
        let every_byte: Vec<usize> = (1..stream.len()).collect();
        assert_eq!(decode_in_chunks(&stream, &every_byte), packages);
        assert_eq!(decode_in_chunks(&stream, &[]), packages);
    }

    #[test]
    fn control_decoder_reads_into_spare_space() {
        let (stream, packages) = reply_stream();
        let mut decoder = Decoder::with_max_package_len(128).unwrap();
        assert_eq!(decoder.capacity(), 256);
        let mut rest = stream.as_slice();
        let mut count = 0;
        while !rest.is_empty() {
            let spare = decoder.spare_mut();
            let n = spare.len().min(rest.len()).min(7);
            spare[..n].copy_from_slice(&rest[..n]);
            decoder.commit(n).unwrap();
            rest = &rest[n..];
            while let Some(frame) = decoder.next_frame().unwrap() {
                assert_eq!(frame.encoded_len(), packages[count].len());
                count += 1;
            }
        }
        assert_eq!(count, packages.len());
        let spare = decoder.spare_mut().len();
        assert!(decoder.commit(spare + 1).is_err());
    }

    #[test]
    fn control_decoder_framing_errors_are_sticky() {
        let mut decoder = Decoder::new();
        let mut seen = 0;
        let err = decoder
            .push(&hex("00 03 53 00 02 53"), |_| {
                seen += 1;
                Ok(())
            })
            .unwrap_err();
        assert!(is_protocol(&err, "smaller than the 3-byte header"));
        assert_eq!(seen, 1, "the good package before the bad one is delivered");
        assert!(decoder.next_frame().is_err());
        decoder.clear();
        assert_eq!(decoder.buffered(), 0);
        assert!(decoder.next_frame().unwrap().is_none());
        // A hostile maximum size is buffered (bounded), never allocated for.
        let mut decoder = Decoder::new();
        let capacity = decoder.capacity();
        decoder.push(&hex("ff ff 55 00"), |_| Ok(())).unwrap();
        assert_eq!(decoder.buffered(), 4);
        assert_eq!(decoder.capacity(), capacity);
    }

    #[test]
    fn control_newest_data_wins() {
        let (stream, _) = reply_stream();
        let mut decoder = Decoder::new();
        assert_eq!(decoder.feed(&stream), stream.len());
        let mut others = Vec::new();
        let burst = decoder
            .drain_newest_data(|f| {
                others.push(f.package_type);
                Ok(())
            })
            .unwrap();
        assert_eq!(burst.skipped, 1);
        let newest = Reply::decode(burst.newest.unwrap(), ProtocolVersion::V2).unwrap();
        assert_eq!(
            newest,
            Reply::DataPackage {
                recipe_id: Some(1),
                values: &[2; 56]
            }
        );
        assert_eq!(
            others,
            [
                PackageType::RequestProtocolVersion,
                PackageType::GetUrControlVersion,
                PackageType::TextMessage,
                PackageType::ControlPackageSetupOutputs,
                PackageType::ControlPackageSetupInputs,
                PackageType::ControlPackageStart,
                PackageType::ControlPackagePause,
            ]
        );
        assert_eq!(decoder.buffered(), 0);
        // Nothing new: no data.
        let burst = decoder.drain_newest_data(|_| Ok(())).unwrap();
        assert_eq!(
            burst,
            Burst {
                newest: None,
                skipped: 0
            }
        );

        // The slice helper agrees, and leaves an incomplete tail alone.
        let mut with_tail = stream.clone();
        with_tail.extend_from_slice(&hex("00 3c 55 01 02"));
        let mut iter = FrameIter::new(&with_tail);
        let burst = keep_newest(iter.by_ref(), |_| Ok(())).unwrap();
        assert_eq!(burst.skipped, 1);
        assert_eq!(burst.newest.unwrap().payload[1..], [2; 56]);
        assert_eq!(iter.remainder(), hex("00 3c 55 01 02"));
    }

    proptest! {
        #[test]
        fn control_decoder_any_cuts_same_packages(
            cuts in proptest::collection::vec(0usize..200, 0..12),
        ) {
            let (stream, packages) = reply_stream();
            let mut cuts = cuts;
            cuts.sort_unstable();
            prop_assert_eq!(decode_in_chunks(&stream, &cuts), packages);
        }

        #[test]
        fn control_arbitrary_bytes_never_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..600),
            chunk in 1usize..64,
            max_len in 3usize..700,
        ) {
            let mut decoder = Decoder::with_max_package_len(max_len).unwrap();
            for piece in bytes.chunks(chunk) {
                // Plain asserts: the closure returns the crate's Result, and a panic fails the
                // case just the same.
                let result = decoder.push(piece, |frame| {
                    assert!(frame.encoded_len() <= max_len);
                    for v in [ProtocolVersion::V1, ProtocolVersion::V2] {
                        if let Ok(reply) = Reply::decode(frame, v) {
                            let again = reply.encode(v).unwrap();
                            assert_eq!(again.len(), frame.encoded_len());
                            assert_eq!(Reply::decode(one_frame(&again), v).unwrap(), reply);
                        }
                        if let Ok(request) = Request::decode(frame, v) {
                            // Decoding accepts a frequency that encoding refuses (NaN, <= 0):
                            // judging it is the server's business.
                            if let Ok(again) = request.encode(v) {
                                let back = Request::decode(one_frame(&again), v).unwrap();
                                assert_eq!(format!("{back:?}"), format!("{request:?}"));
                            }
                        }
                    }
                    Ok(())
                });
                prop_assert!(decoder.buffered() <= decoder.capacity());
                if result.is_err() {
                    break;
                }
            }
        }

        #[test]
        fn control_text_roundtrip(
            message in proptest::collection::vec(any::<u8>(), 0..=255),
            source in proptest::collection::vec(any::<u8>(), 0..=255),
            level in any::<u8>(),
        ) {
            let text = TextMessage { level: MessageLevel::from_code(level), message: &message, source: &source };
            let bytes = Reply::TextMessage(text).encode(ProtocolVersion::V2).unwrap();
            prop_assert_eq!(Reply::decode(one_frame(&bytes), ProtocolVersion::V2).unwrap(), Reply::TextMessage(text));
            let v1 = TextMessage { source: b"", ..text };
            let bytes = Reply::TextMessage(v1).encode(ProtocolVersion::V1).unwrap();
            prop_assert_eq!(Reply::decode(one_frame(&bytes), ProtocolVersion::V1).unwrap(), Reply::TextMessage(v1));
        }
    }
}
