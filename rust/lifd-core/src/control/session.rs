//! A TCP RTDE session with a controller (`docs/rtde.md` §1-5), plus the two side channels the
//! control loop needs: script upload (port 30003) and the dashboard (port 29999).
//!
//! [`Session::connect`] negotiates protocol 2 (falling back to 1 when the controller refuses)
//! and reads the controller version; [`Session::setup_outputs`] / [`Session::setup_inputs`]
//! agree on recipes (a `NOT_FOUND` or `IN_USE` answer is the typed [`RobotError::NotFound`] /
//! [`RobotError::InUse`] naming the field); [`Session::start`] / [`Session::pause`] switch the
//! output stream. Replies are matched by type: unsolicited text messages are kept in
//! [`Session::messages`], and data packages that arrive before a start or pause
//! acknowledgement are dropped (URCL does the same).
//!
//! The real-time path is [`Session::read_newest`] (drains the socket, keeps the newest output
//! package, counts the skipped ones; split and merged TCP segments are reassembled by the
//! [`Decoder`]) and [`Session::send_inputs`]; neither allocates once the session is set up.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use super::protocol::{
    ControllerVersion, Decoder, Frame, MessageLevel, PackageType, ProtocolVersion, Reply, Request,
    TextMessage,
};
use super::recipe::{join_names, Direction, Recipe, Value};
use crate::{Error, InputError, Result, RobotError};

/// The dashboard server's port.
pub const DASHBOARD_PORT: u16 = 29999;
/// The secondary-client script port (programs sent here replace the running one).
pub const SCRIPT_PORT: u16 = 30003;
/// Text messages kept by a session (older ones are dropped).
const MAX_MESSAGES: usize = 64;

/// Resolves `host:port` to the first socket address.
fn resolve(host: &str, port: u16) -> Result<SocketAddr> {
    let mut addrs = (host, port)
        .to_socket_addrs()
        .map_err(|e| io_error(host, port, "resolving the address", &e))?;
    addrs.next().ok_or_else(|| {
        Error::Robot(RobotError::Connection {
            addr: format!("{host}:{port}"),
            message: "the host name resolves to no address".into(),
        })
    })
}

fn io_error(host: &str, port: u16, doing: &str, e: &std::io::Error) -> Error {
    Error::Robot(RobotError::Connection {
        addr: format!("{host}:{port}"),
        message: format!("{doing}: {e}"),
    })
}

/// Opens a TCP connection with a timeout (also set as read and write timeout).
///
/// # Errors
/// [`RobotError::Connection`] naming the address when it cannot be resolved or reached.
pub fn connect_tcp(host: &str, port: u16, timeout: Duration) -> Result<TcpStream> {
    let addr = resolve(host, port)?;
    let stream = TcpStream::connect_timeout(&addr, timeout)
        .map_err(|e| io_error(host, port, "connecting", &e))?;
    stream
        .set_nodelay(true)
        .and_then(|()| stream.set_read_timeout(Some(timeout)))
        .and_then(|()| stream.set_write_timeout(Some(timeout)))
        .map_err(|e| io_error(host, port, "configuring the socket", &e))?;
    Ok(stream)
}

/// Sends a `URScript` program to the controller's script port ([`SCRIPT_PORT`]) and closes the
/// connection. The text must be a whole `def name(): ... end` block; a newline is added when
/// missing. A program sent this way replaces the one running.
///
/// # Errors
/// [`RobotError::Connection`] when the port cannot be reached or the write fails.
pub fn upload_script(host: &str, port: u16, script: &str, timeout: Duration) -> Result<()> {
    let mut stream = connect_tcp(host, port, timeout)?;
    let mut text = script.to_owned();
    if !text.ends_with('\n') {
        text.push('\n');
    }
    stream
        .write_all(text.as_bytes())
        .and_then(|()| stream.flush())
        .map_err(|e| io_error(host, port, "sending the script", &e))?;
    // Closing right away is what ur_rtde does; the controller reads the program to its end.
    Ok(())
}

/// Sends one dashboard command (e.g. `"play"`, `"stop"`, `"unlock protective stop"`) and
/// returns the reply line, without its newline.
///
/// # Errors
/// [`RobotError::Connection`] when the dashboard cannot be reached or does not answer within
/// `timeout`.
pub fn dashboard_command(
    host: &str,
    port: u16,
    command: &str,
    timeout: Duration,
) -> Result<String> {
    let mut stream = connect_tcp(host, port, timeout)?;
    let welcome =
        read_line(&mut stream).map_err(|e| io_error(host, port, "reading the welcome", &e))?;
    let _ = welcome;
    stream
        .write_all(format!("{command}\n").as_bytes())
        .map_err(|e| io_error(host, port, "sending the command", &e))?;
    read_line(&mut stream).map_err(|e| io_error(host, port, "reading the reply", &e))
}

fn read_line(stream: &mut TcpStream) -> std::io::Result<String> {
    let mut line = Vec::new();
    let mut byte = [0_u8; 1];
    loop {
        let n = stream.read(&mut byte)?;
        if n == 0 {
            return Err(std::io::Error::new(
                ErrorKind::UnexpectedEof,
                "connection closed",
            ));
        }
        if byte[0] == b'\n' {
            break;
        }
        line.push(byte[0]);
        if line.len() > 4096 {
            return Err(std::io::Error::new(
                ErrorKind::InvalidData,
                "reply line too long",
            ));
        }
    }
    Ok(String::from_utf8_lossy(&line)
        .trim_end_matches('\r')
        .to_owned())
}

/// What one [`Session::read_newest`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadOutcome {
    /// A fresh output package was decoded into the caller's values; `skipped` older ones that
    /// arrived in the same drain were dropped ("newest package wins").
    Data {
        /// Superseded output packages.
        skipped: usize,
    },
    /// Nothing arrived before the deadline.
    Timeout,
}

/// One RTDE connection: protocol version, controller version, recipes, start state.
#[derive(Debug)]
pub struct Session {
    stream: TcpStream,
    peer: String,
    decoder: Decoder,
    version: ProtocolVersion,
    controller: ControllerVersion,
    output: Option<Recipe>,
    inputs: Vec<Recipe>,
    started: bool,
    messages: Vec<String>,
    out_buf: Vec<u8>,
    scratch: Vec<u8>,
    timeout: Duration,
}

impl Session {
    /// Connects to `host:port`, asks for protocol 2 (keeping protocol 1 when refused) and reads
    /// the controller version. `timeout` bounds the connection and every reply.
    ///
    /// # Errors
    /// [`RobotError::Connection`] when the controller cannot be reached or stops answering;
    /// [`RobotError::Protocol`] when it answers out of protocol.
    pub fn connect(host: &str, port: u16, timeout: Duration) -> Result<Self> {
        let stream = connect_tcp(host, port, timeout)?;
        let mut session = Self {
            stream,
            peer: format!("{host}:{port}"),
            decoder: Decoder::new(),
            version: ProtocolVersion::V1,
            controller: ControllerVersion {
                major: 0,
                minor: 0,
                bugfix: 0,
                build: 0,
            },
            output: None,
            inputs: Vec::new(),
            started: false,
            messages: Vec::new(),
            out_buf: Vec::with_capacity(4096),
            scratch: Vec::with_capacity(4096),
            timeout,
        };
        let accepted = match session.request(&Request::RequestProtocolVersion { version: 2 })? {
            Reply::ProtocolVersion { accepted } => accepted,
            other => return Err(unexpected("protocol version", &other)),
        };
        if accepted {
            session.version = ProtocolVersion::V2;
        }
        session.controller = match session.request(&Request::GetUrControlVersion)? {
            Reply::UrControlVersion(v) => v,
            other => return Err(unexpected("controller version", &other)),
        };
        Ok(session)
    }

    /// The protocol version in force.
    #[must_use]
    pub fn protocol_version(&self) -> ProtocolVersion {
        self.version
    }

    /// The controller software version.
    #[must_use]
    pub fn controller_version(&self) -> ControllerVersion {
        self.controller
    }

    /// The agreed output recipe, once set up.
    #[must_use]
    pub fn output_recipe(&self) -> Option<&Recipe> {
        self.output.as_ref()
    }

    /// The agreed input recipes, in setup order.
    #[must_use]
    pub fn input_recipes(&self) -> &[Recipe] {
        &self.inputs
    }

    /// Whether the output stream is started.
    #[must_use]
    pub fn is_started(&self) -> bool {
        self.started
    }

    /// Text messages the controller sent (newest last; at most 64 kept), as `level: text`.
    #[must_use]
    pub fn messages(&self) -> &[String] {
        &self.messages
    }

    /// Sets up the output recipe at `frequency` Hz (protocol 1 ignores the rate: it streams at
    /// the controller's).
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for a rate the controller cannot serve or bad names;
    /// [`RobotError::NotFound`] naming the first unknown variable; [`RobotError::Connection`] /
    /// [`RobotError::Protocol`] for transport trouble.
    pub fn setup_outputs<S: AsRef<str>>(&mut self, names: &[S], frequency: f64) -> Result<&Recipe> {
        self.controller.check_output_frequency(frequency)?;
        let list = join_names(names)?;
        let frequency = match self.version {
            ProtocolVersion::V2 => Some(frequency),
            ProtocolVersion::V1 => None,
        };
        let reply = self.request(&Request::SetupOutputs {
            frequency,
            names: &list,
        })?;
        let Reply::SetupOutputs { recipe_id, types } = reply else {
            return Err(unexpected("output setup", &reply));
        };
        let types = types.to_owned();
        let recipe = Recipe::from_setup_reply(Direction::Output, names, recipe_id, &types)?;
        Ok(self.output.insert(recipe))
    }

    /// Sets up one more input recipe and returns its index in [`Session::input_recipes`].
    ///
    /// # Errors
    /// [`RobotError::NotFound`] / [`RobotError::InUse`] naming the first refused variable;
    /// otherwise as [`Session::setup_outputs`].
    pub fn setup_inputs<S: AsRef<str>>(&mut self, names: &[S]) -> Result<usize> {
        let list = join_names(names)?;
        let reply = self.request(&Request::SetupInputs { names: &list })?;
        let Reply::SetupInputs { recipe_id, types } = reply else {
            return Err(unexpected("input setup", &reply));
        };
        let types = types.to_owned();
        let recipe = Recipe::from_setup_reply(Direction::Input, names, Some(recipe_id), &types)?;
        self.inputs.push(recipe);
        Ok(self.inputs.len() - 1)
    }

    /// Starts the output stream.
    ///
    /// # Errors
    /// [`RobotError::State`] when the controller refuses; transport errors as above.
    pub fn start(&mut self) -> Result<()> {
        match self.request(&Request::Start)? {
            Reply::Start { accepted: true } => {
                self.started = true;
                Ok(())
            }
            Reply::Start { accepted: false } => Err(RobotError::State(format!(
                "the controller at {} refused to start the RTDE output stream",
                self.peer
            ))
            .into()),
            other => Err(unexpected("start", &other)),
        }
    }

    /// Pauses the output stream; data packages still in flight are dropped.
    ///
    /// # Errors
    /// [`RobotError::State`] when the controller refuses; transport errors as above.
    pub fn pause(&mut self) -> Result<()> {
        match self.request(&Request::Pause)? {
            Reply::Pause { accepted: true } => {
                self.started = false;
                Ok(())
            }
            Reply::Pause { accepted: false } => Err(RobotError::State(format!(
                "the controller at {} refused to pause the RTDE output stream",
                self.peer
            ))
            .into()),
            other => Err(unexpected("pause", &other)),
        }
    }

    /// Sends a text message to the controller's log (protocol 2 only; ignored on 1).
    ///
    /// # Errors
    /// Transport errors, or a message or source over 255 bytes.
    pub fn send_text(&mut self, message: &str, source: &str) -> Result<()> {
        if self.version == ProtocolVersion::V1 {
            return Ok(());
        }
        let text = TextMessage {
            level: MessageLevel::Info,
            message: message.as_bytes(),
            source: source.as_bytes(),
        };
        self.out_buf.clear();
        Request::TextMessage(text).encode_into(self.version, &mut self.out_buf)?;
        self.write_out()
    }

    /// Sends one input data package for recipe `index` (see [`Session::setup_inputs`]). No
    /// allocation once the output buffer has grown to the largest input package.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for an unknown index or values that do not fit the recipe;
    /// [`RobotError::Connection`] when the write fails.
    pub fn send_inputs(&mut self, index: usize, values: &[Value]) -> Result<()> {
        let recipe = self.inputs.get(index).ok_or_else(|| {
            InputError::InvalidArgument(format!("no input recipe with index {index}"))
        })?;
        let len = recipe.package_len();
        if self.out_buf.len() < len {
            self.out_buf.resize(len, 0);
        }
        let n = recipe.encode_into(values, &mut self.out_buf)?;
        let peer = &self.peer;
        let bytes = self.out_buf.get(..n).unwrap_or_default();
        self.stream.write_all(bytes).map_err(|e| {
            Error::Robot(RobotError::Connection {
                addr: peer.clone(),
                message: format!("sending an input package: {e}"),
            })
        })
    }

    /// Waits until at least one output package has arrived or `deadline` passes, then decodes
    /// the newest one into `out` (one slot per output field, [`Recipe::zero_values`]).
    /// Text messages that arrive meanwhile are kept. Does not allocate (except to keep a text
    /// message).
    ///
    /// # Errors
    /// [`RobotError::State`] before an output recipe exists; [`RobotError::Connection`] when the
    /// connection closes or fails; [`RobotError::Protocol`] for a framing error or a package that
    /// does not fit the recipe.
    pub fn read_newest(&mut self, deadline: Instant, out: &mut [Value]) -> Result<ReadOutcome> {
        if self.output.is_none() {
            return Err(RobotError::State("no RTDE output recipe set up".into()).into());
        }
        loop {
            let wait = deadline.saturating_duration_since(Instant::now());
            if wait.is_zero() {
                return Ok(ReadOutcome::Timeout);
            }
            if !self.fill(Some(wait))? {
                return Ok(ReadOutcome::Timeout);
            }
            // Whatever else is already in the kernel's buffer belongs to this burst.
            self.fill_nonblocking()?;
            let version = self.version;
            let messages = &mut self.messages;
            let burst = self.decoder.drain_newest_data(|frame| {
                keep_text(messages, frame, version);
                Ok(())
            })?;
            if let Some(frame) = burst.newest {
                let reply = Reply::decode(frame, version)?;
                if let (Reply::DataPackage { recipe_id, values }, Some(recipe)) =
                    (reply, self.output.as_ref())
                {
                    recipe.decode_into(recipe_id, values, out)?;
                }
                return Ok(ReadOutcome::Data {
                    skipped: burst.skipped,
                });
            }
        }
    }

    /// Reads once into the decoder. `Ok(false)` on timeout.
    fn fill(&mut self, wait: Option<Duration>) -> Result<bool> {
        let wait = wait.map(|w| w.max(Duration::from_micros(50)));
        let peer = &self.peer;
        self.stream
            .set_read_timeout(wait)
            .map_err(|e| RobotError::Connection {
                addr: peer.clone(),
                message: format!("setting the read timeout: {e}"),
            })?;
        let spare = self.decoder.spare_mut();
        match self.stream.read(spare) {
            Ok(0) => Err(RobotError::Connection {
                addr: self.peer.clone(),
                message: "the controller closed the RTDE connection".into(),
            }
            .into()),
            Ok(n) => {
                self.decoder.commit(n)?;
                Ok(true)
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Ok(false),
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(true),
            Err(e) => Err(RobotError::Connection {
                addr: self.peer.clone(),
                message: format!("reading from the RTDE connection: {e}"),
            }
            .into()),
        }
    }

    fn fill_nonblocking(&mut self) -> Result<()> {
        let set = |s: &TcpStream, on: bool| s.set_nonblocking(on);
        set(&self.stream, true).map_err(|e| self.io("switching to non-blocking", &e))?;
        let result = loop {
            let spare = self.decoder.spare_mut();
            if spare.is_empty() {
                break Ok(());
            }
            match self.stream.read(spare) {
                Ok(0) => break Ok(()), // EOF is reported by the next blocking read
                Ok(n) => {
                    if let Err(e) = self.decoder.commit(n) {
                        break Err(e);
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) if e.kind() == ErrorKind::WouldBlock => break Ok(()),
                Err(e) => break Err(self.io("reading from the RTDE connection", &e)),
            }
        };
        set(&self.stream, false).map_err(|e| self.io("switching to blocking", &e))?;
        result
    }

    fn io(&self, doing: &str, e: &std::io::Error) -> Error {
        Error::Robot(RobotError::Connection {
            addr: self.peer.clone(),
            message: format!("{doing}: {e}"),
        })
    }

    fn write_out(&mut self) -> Result<()> {
        let peer = &self.peer;
        self.stream.write_all(&self.out_buf).map_err(|e| {
            Error::Robot(RobotError::Connection {
                addr: peer.clone(),
                message: format!("sending to the controller: {e}"),
            })
        })
    }

    /// Sends one request and waits for the reply of the same type, keeping text messages and
    /// dropping data packages that come first (in flight before a start or pause reply).
    fn request(&mut self, request: &Request<'_>) -> Result<Reply<'_>> {
        let want = request.package_type();
        self.out_buf.clear();
        request.encode_into(self.version, &mut self.out_buf)?;
        self.write_out()?;
        let deadline = Instant::now() + self.timeout;
        let version = self.version;
        loop {
            let mut got = false;
            while let Some(frame) = self.decoder.next_frame()? {
                if frame.package_type == want {
                    self.scratch.clear();
                    self.scratch.extend_from_slice(frame.payload);
                    got = true;
                    break;
                }
                keep_text(&mut self.messages, frame, version);
            }
            if got {
                let frame = Frame {
                    package_type: want,
                    payload: &self.scratch,
                };
                return Reply::decode(frame, version);
            }
            let wait = deadline.saturating_duration_since(Instant::now());
            if wait.is_zero() || !self.fill(Some(wait))? {
                return Err(RobotError::Connection {
                    addr: self.peer.clone(),
                    message: format!("no {want} reply within {:?}", self.timeout),
                }
                .into());
            }
        }
    }
}

fn keep_text(messages: &mut Vec<String>, frame: Frame<'_>, version: ProtocolVersion) {
    if frame.package_type != PackageType::TextMessage {
        return;
    }
    if let Ok(Reply::TextMessage(text)) = Reply::decode(frame, version) {
        if messages.len() >= MAX_MESSAGES {
            messages.remove(0);
        }
        messages.push(format!("{:?}: {}", text.level, text.message_lossy()));
    }
}

fn unexpected(what: &str, reply: &Reply<'_>) -> Error {
    Error::Robot(RobotError::Protocol(format!(
        "expected the {what} reply, got a {} package",
        reply.package_type()
    )))
}

#[cfg(test)]
mod tests {
    use std::net::TcpListener;
    use std::thread;

    use super::*;

    /// A scripted controller (a test peer may pause between writes to split packages):
    /// answers each request with `reply(request, version)` (a list of
    /// writes, each a list of packages), on its own thread.
    #[allow(
        clippy::disallowed_methods,
        reason = "a test peer, not the control loop"
    )]
    fn peer<F>(mut reply: F) -> (u16, thread::JoinHandle<()>)
    where
        F: FnMut(&Request<'_>) -> Vec<Vec<u8>> + Send + 'static,
    {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let handle = thread::spawn(move || {
            let (mut conn, _) = listener.accept().expect("accept");
            let mut decoder = Decoder::new();
            let mut version = ProtocolVersion::V1;
            let mut buf = [0_u8; 4096];
            loop {
                let n = match conn.read(&mut buf) {
                    Ok(0) | Err(_) => return,
                    Ok(n) => n,
                };
                let mut requests = Vec::new();
                decoder
                    .push(&buf[..n], |frame| {
                        requests.push((frame.package_type, frame.payload.to_vec()));
                        Ok(())
                    })
                    .expect("framing");
                for (ty, payload) in requests {
                    let frame = Frame {
                        package_type: ty,
                        payload: &payload,
                    };
                    let request = Request::decode(frame, version).expect("request");
                    let chunks = reply(&request);
                    if chunks
                        .first()
                        .is_some_and(|c| c.as_slice() == [0, 4, 0x56, 1])
                    {
                        version = ProtocolVersion::V2;
                    }
                    for chunk in chunks {
                        if chunk.is_empty() {
                            thread::sleep(Duration::from_millis(30));
                            continue;
                        }
                        conn.write_all(&chunk).expect("write");
                    }
                }
            }
        });
        (port, handle)
    }

    fn enc(reply: &Reply<'_>, v: ProtocolVersion) -> Vec<u8> {
        reply.encode(v).expect("encode")
    }

    fn data(t: f64) -> Vec<u8> {
        let mut p = vec![0, 12, PackageType::DataPackage.code(), 1];
        p.extend_from_slice(&t.to_be_bytes());
        p
    }

    const V2: ProtocolVersion = ProtocolVersion::V2;

    #[test]
    fn handshake_text_and_split_and_merged_data() {
        let (port, handle) = peer(|request| match request {
            Request::RequestProtocolVersion { .. } => {
                vec![enc(
                    &Reply::ProtocolVersion { accepted: true },
                    ProtocolVersion::V1,
                )]
            }
            Request::GetUrControlVersion => {
                let text = TextMessage {
                    level: MessageLevel::Warning,
                    message: b"hello",
                    source: b"test",
                };
                let version = ControllerVersion {
                    major: 5,
                    minor: 11,
                    bugfix: 1,
                    build: 7,
                };
                let mut merged = enc(&Reply::TextMessage(text), V2);
                merged.extend(enc(&Reply::UrControlVersion(version), V2));
                vec![merged]
            }
            Request::SetupOutputs { .. } => {
                // The reply split across two writes.
                let whole = enc(
                    &Reply::SetupOutputs {
                        recipe_id: Some(1),
                        types: "DOUBLE",
                    },
                    V2,
                );
                let (a, b) = whole.split_at(4);
                vec![a.to_vec(), Vec::new(), b.to_vec()]
            }
            Request::Start => {
                // A data package before the acknowledgement, then three merged, then one
                // split in the middle of its value.
                let mut merged = data(1.0);
                merged.extend(enc(&Reply::Start { accepted: true }, V2));
                let mut burst = data(2.0);
                burst.extend(data(3.0));
                burst.extend(data(4.0));
                let last = data(5.0);
                vec![
                    merged,
                    Vec::new(),
                    burst,
                    Vec::new(),
                    last[..7].to_vec(),
                    Vec::new(),
                    last[7..].to_vec(),
                ]
            }
            _ => Vec::new(),
        });
        let timeout = Duration::from_secs(2);
        let mut s = Session::connect("127.0.0.1", port, timeout).expect("connect");
        assert_eq!(s.protocol_version(), ProtocolVersion::V2);
        assert_eq!(s.controller_version().minor, 11);
        assert_eq!(s.messages().len(), 1);
        assert!(s.messages()[0].contains("hello"));
        s.setup_outputs(&["timestamp"], 125.0).expect("outputs");
        s.start().expect("start");
        let mut out = s.output_recipe().expect("recipe").zero_values();
        let deadline = Instant::now() + timeout;
        let got = s.read_newest(deadline, &mut out).expect("read");
        assert_eq!(got, ReadOutcome::Data { skipped: 2 });
        assert_eq!(out[0].as_f64(), Some(4.0));
        let got = s.read_newest(deadline, &mut out).expect("read split");
        assert_eq!(got, ReadOutcome::Data { skipped: 0 });
        assert_eq!(out[0].as_f64(), Some(5.0));
        let soon = Instant::now() + Duration::from_millis(20);
        assert_eq!(s.read_newest(soon, &mut out), Ok(ReadOutcome::Timeout));
        drop(s);
        handle.join().expect("peer");
    }

    #[test]
    fn v1_fallback_and_typed_field_errors() {
        let (port, handle) = peer(|request| {
            let v1 = ProtocolVersion::V1;
            match request {
                Request::RequestProtocolVersion { .. } => {
                    vec![enc(&Reply::ProtocolVersion { accepted: false }, v1)]
                }
                Request::GetUrControlVersion => vec![enc(
                    &Reply::UrControlVersion(ControllerVersion {
                        major: 3,
                        minor: 15,
                        bugfix: 0,
                        build: 0,
                    }),
                    v1,
                )],
                Request::SetupOutputs { frequency, .. } => {
                    assert_eq!(*frequency, None, "protocol 1 sends no frequency");
                    vec![enc(
                        &Reply::SetupOutputs {
                            recipe_id: None,
                            types: "DOUBLE,NOT_FOUND",
                        },
                        v1,
                    )]
                }
                Request::SetupInputs { .. } => vec![enc(
                    &Reply::SetupInputs {
                        recipe_id: 1,
                        types: "INT32,IN_USE",
                    },
                    v1,
                )],
                _ => Vec::new(),
            }
        });
        let timeout = Duration::from_secs(2);
        let mut s = Session::connect("127.0.0.1", port, timeout).expect("connect");
        assert_eq!(s.protocol_version(), ProtocolVersion::V1);
        let e = s.setup_outputs(&["timestamp", "bogus"], 125.0).unwrap_err();
        assert!(
            matches!(&e, Error::Robot(RobotError::NotFound { field, .. }) if field == "bogus"),
            "{e}"
        );
        let e = s
            .setup_inputs(&["input_int_register_24", "input_int_register_25"])
            .unwrap_err();
        assert!(
            matches!(
                &e,
                Error::Robot(RobotError::InUse { field }) if field == "input_int_register_25"
            ),
            "{e}"
        );
        assert!(
            s.setup_outputs(&["timestamp"], 500.0).is_err(),
            "CB3 caps at 125 Hz"
        );
        drop(s);
        handle.join().expect("peer");
    }

    #[test]
    fn unreachable_controller_is_an_io_error() {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        drop(listener);
        let e = Session::connect("127.0.0.1", port, Duration::from_millis(200)).unwrap_err();
        assert!(
            matches!(e, Error::Robot(RobotError::Connection { .. })),
            "{e}"
        );
    }
}
