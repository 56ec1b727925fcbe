//! The MAVLink connection: sockets and serial ports, nothing else.
//!
//! Owns: opening the transport named by a URL, moving bytes, our MAVLink 2 header (system id
//! = the vehicle's, component 191, our own sequence counter) and signing outgoing frames.
//! Must never: decide what to send or when (the runtime does), or hide bad input (framing
//! and policy are counted by `frame::FrameParser` and `inbound::InboundFilter`).
//!
//! # URLs (as rust-mavlink spells them)
//! - `udpin:HOST:PORT`: bind `HOST:PORT`, reply to the autopilot's address (PX4 SITL
//!   offboard: `udpin:0.0.0.0:14540`). Until the autopilot is heard there is no peer: `send`
//!   returns `LinkError::NoPeerYet` (transient, `is_transient()`). See "The udpin address
//!   lock".
//! - `udpout:HOST:PORT`: send to `HOST:PORT` from an ephemeral port (bound on 127.0.0.1 for a
//!   loopback destination, else on the unspecified address); receive on that port.
//! - `tcpout:HOST:PORT`: connect to a TCP server (ArduPilot SITL: `tcpout:127.0.0.1:5760`).
//! - `serial:PORT:BAUD`: a serial port, 8N1, no flow control (`serial:/dev/ttyAMA0:921600`).
//!
//! # Write timeout
//! Every send is bounded by `write_timeout_s` (default 0.05 s), so a TCP peer that stops
//! reading (or a stalled serial port) cannot hang the control loop, SIGTERM handling included.
//! A send that runs out of time returns `LinkError::WriteTimeout` (transient: counted, the
//! frame is dropped, the loop goes on). If the frame was torn (some but not all of its bytes
//! written on a byte stream), the stream would carry half a frame in front of the next one,
//! so the write side is closed there and then (for TCP, a FIN after the torn bytes); every
//! later send returns `LinkError::WriteClosed`, which is not transient: the driver closes the
//! whole link and reconnects (`Link`, below). Datagrams are never torn.
//!
//! # Reopening (`Link`)
//! `Link` owns both halves and knows how to open the transport again. `close()` puts both
//! halves *down*: `LinkRx::recv*` then never completes and `LinkTx::send` fails at once with
//! `LinkError::Down` (transient). `connector()` gives an owned, `'static` future factory
//! (`Connector::connect`) that opens a fresh transport without borrowing the link, so the
//! driver can poll it in its select loop; `resume(transport)` installs it. What survives a
//! reopen: the identified autopilot (the inbound filter), the udpin address lock, the
//! signing state, the sequence counter and every counter. A partial frame left in the
//! parser is thrown away (counted as garbage), since the new stream does not continue it.
//!
//! # The udpin address lock
//! On `udpin` anyone on the network can send to our port. The first frame from the
//! autopilot component of the autopilot's system fixes the peer (address and port); from
//! then on frames from any other address are dropped (`RxCounters::other_address`,
//! `Rejection::OtherAddress`), whatever system they claim, and replies keep going to the
//! locked peer. The peer moves to a new address only on a frame from the autopilot
//! component that is signed and verified with our key, or after `peer_silence` (the
//! runtime's `link_timeout_s`) without an accepted frame from the locked peer
//! (`RxCounters::peer_moves`). Every lock, move and first rejection of an address is a
//! `LinkNotice` (`LinkRx::take_notice`) the driver says to the GCS. A camera of the vehicle
//! sending from its own address is dropped too: on udpin everything must come through the
//! autopilot's address (a router does that).
//!
//! # Socket buffers
//! UDP sockets ask for a 1 MiB receive buffer (`UDP_RCVBUF_BYTES`; Linux caps it at
//! `net.core.rmem_max`): a burst of foreign traffic then overflows later, and the
//! autopilot's own frames are not lost from a full queue while the loop handles others.
//!
//! # Why not `mavlink::connect_async`
//! The crate's connections retry every parse error inside `recv` (UDP, serial), so garbage
//! and CRC failures are invisible, and `recv_raw` drops frames outside the dialect silently.
//! We open the sockets with tokio (serial with tokio-serial, which the crate uses too), feed
//! the bytes to our sans-IO `FrameParser` (datagram boundaries respected for UDP), and use
//! the crate for CRC, message encoding/decoding and signing only.
//!
//! # Public API
//! - `LinkConfig` (the `[link]` section: URL, telemetry rate, write timeout; serde, `Validate`),
//!   `LinkAddress::parse(url)`
//! - `open(&LinkConfig, &AutopilotConfig, &SecurityConfig) -> Result<(LinkRx, LinkTx), LinkError>`
//! - `Link::open(.., peer_silence_s)`, `Link::{close, is_down, connector, resume}`,
//!   `Connector::connect() -> Result<Transport, LinkError>` (module doc, "Reopening")
//! - `LinkRx::recv(&mut self) -> Result<Received, LinkError>`: the next accepted frame,
//!   decoded, with its exact bytes and receipt time. **Cancel-safe** (its only await is the
//!   transport read; use it in `tokio::select!`). `counters() -> RxCounters`,
//!   `autopilot_system_id()`, `take_notice()`. `recv_verdict()`: every CRC-valid frame with the policy's
//!   verdict (`Verdict { t_unix_us, frame, outcome: Result<Accepted, Rejection> }`), to
//!   record rejected frames too.
//! - `LinkTx::send(&mut self, &MavMessage) -> Result<SentFrame, LinkError>`: the exact bytes
//!   sent and the send time (for the tlog). `system_id()`, `target() -> Option<Target>`
//!   (the autopilot, once known), `counters() -> TxCounters`.
//! - `unix_now_us()`, `unix_now_s()`: the companion wall clock used for every timestamp.

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::sync::atomic::{AtomicU16, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, SigningConfig, SigningData};
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpStream, UdpSocket};

use super::frame::{FrameParser, ParserStats, RawFrame};
use super::inbound::{Accepted, InboundCounters, InboundFilter, InboundPolicy, Rejection};
use super::messages::{Target, OUR_COMPONENT_ID};
use super::flavour::AutopilotConfig;
use super::signing::{SecurityConfig, SigningKeyError};
use crate::config::{ConfigError, ConfigErrors, Validate};

/// Companion wall clock: microseconds since the UNIX epoch (0 if the clock is before 1970).
pub fn unix_now_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

/// Companion wall clock: seconds since the UNIX epoch.
pub fn unix_now_s() -> f64 {
    unix_us_to_s(unix_now_us())
}

/// Whole microseconds (a tlog timestamp) as seconds. The live loop and the replay both
/// convert receipt times with this one function, so the pose tracker sees the same numbers.
pub fn unix_us_to_s(t_unix_us: u64) -> f64 {
    t_unix_us as f64 * 1e-6
}

/// The `[link]` section: how to reach the autopilot. Who the autopilot is and the signing
/// policy are the `[autopilot]` (`flavour::AutopilotConfig`) and `[security]`
/// (`signing::SecurityConfig`) sections, which `open` takes too.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Connection URL (module doc). Default `udpin:0.0.0.0:14540` (PX4 SITL offboard port).
    pub url: String,
    /// Rate asked of ATTITUDE and LOCAL_POSITION_NED with MAV_CMD_SET_MESSAGE_INTERVAL (Hz);
    /// 0 sends no request (the autopilot's own stream settings apply). Default 50.
    pub telemetry_rate_hz: f64,
    /// Longest a send may take (s) before it fails with `LinkError::WriteTimeout` (module doc,
    /// "Write timeout"). In [0.001, 10]. Default 0.05.
    pub write_timeout_s: f64,
    /// After the transport fails (a serial hangup, a TCP close or torn write), the first
    /// reopen is tried this long after (s); each failure doubles the wait up to
    /// `reconnect_max_s`. In [0.01, 10]. Default 0.1.
    pub reconnect_min_s: f64,
    /// The longest wait between reopen attempts (s); attempts go on at this interval for as
    /// long as the link stays down. In [`reconnect_min_s`, 60]. Default 2.
    pub reconnect_max_s: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            url: "udpin:0.0.0.0:14540".into(),
            telemetry_rate_hz: 50.0,
            write_timeout_s: 0.05,
            reconnect_min_s: 0.1,
            reconnect_max_s: 2.0,
        }
    }
}

impl Validate for LinkConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(LinkAddress::parse(&self.url).map(|_| ()).map_err(|reason| ConfigError::new(ConfigError::key(key, "url"), reason)));
        errors.check(ConfigError::in_range(key, "telemetry_rate_hz", self.telemetry_rate_hz, 0.0, 1000.0));
        errors.check(ConfigError::in_range(key, "write_timeout_s", self.write_timeout_s, 0.001, 10.0));
        // The longest wait is judged against the shortest only when that one is sane.
        if errors.check(ConfigError::in_range(key, "reconnect_min_s", self.reconnect_min_s, 0.01, 10.0)) {
            errors.check(ConfigError::in_range(key, "reconnect_max_s", self.reconnect_max_s, self.reconnect_min_s, 60.0));
        }
    }
}

impl LinkConfig {
    /// The wait before reopen attempt `attempt` (0 = the first): `reconnect_min_s` doubled
    /// per failed attempt, at most `reconnect_max_s`.
    pub fn reconnect_delay(&self, attempt: u32) -> Duration {
        let s = self.reconnect_min_s * 2f64.powi(attempt.min(30) as i32);
        Duration::from_secs_f64(s.min(self.reconnect_max_s).max(0.0))
    }
}

/// A parsed connection URL.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkAddress {
    UdpIn { host: String, port: u16 },
    UdpOut { host: String, port: u16 },
    TcpOut { host: String, port: u16 },
    Serial { port: String, baud: u32 },
}

fn host_port(rest: &str, url: &str) -> Result<(String, u16), String> {
    let (host, port) = rest.rsplit_once(':').ok_or_else(|| format!("{url:?}: expected HOST:PORT after the scheme"))?;
    let port: u16 = port.parse().map_err(|_| format!("{url:?}: port {port:?} is not a number 0..65535"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        return Err(format!("{url:?}: empty host"));
    }
    Ok((host.to_owned(), port))
}

impl LinkAddress {
    pub fn parse(url: &str) -> Result<LinkAddress, String> {
        let (scheme, rest) = url.split_once(':').ok_or_else(|| format!("{url:?}: expected SCHEME:…"))?;
        match scheme {
            "udpin" => {
                let (host, port) = host_port(rest, url)?;
                host.parse::<IpAddr>().map_err(|_| format!("{url:?}: udpin needs an IP address to bind, got {host:?}"))?;
                Ok(LinkAddress::UdpIn { host, port })
            }
            "udpout" => host_port(rest, url).map(|(host, port)| LinkAddress::UdpOut { host, port }),
            "tcpout" => host_port(rest, url).map(|(host, port)| LinkAddress::TcpOut { host, port }),
            "serial" => {
                let (port, baud) = rest.rsplit_once(':').ok_or_else(|| format!("{url:?}: expected serial:PORT:BAUD"))?;
                let baud: u32 = baud.parse().map_err(|_| format!("{url:?}: baud rate {baud:?} is not a number"))?;
                if port.is_empty() || baud == 0 {
                    return Err(format!("{url:?}: expected serial:PORT:BAUD"));
                }
                Ok(LinkAddress::Serial { port: port.to_owned(), baud })
            }
            other => Err(format!("{url:?}: unknown scheme {other:?} (udpin, udpout, tcpout, serial)")),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("bad link URL: {0}")]
    Url(String),
    #[error("cannot open {url}: {source}")]
    Open { url: String, source: std::io::Error },
    #[error(transparent)]
    Key(#[from] SigningKeyError),
    #[error("link I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("the link was closed by the other end")]
    Closed,
    #[error("no peer yet: nothing sent until the autopilot has been heard on this udpin link")]
    NoPeerYet,
    /// A send ran out of `write_timeout_s`; the frame was dropped. `written` bytes of `len`
    /// went out; if `0 < written < len` the write side has been closed (module doc).
    #[error("link write timed out after {timeout_s} s ({written} of {len} bytes written)")]
    WriteTimeout { timeout_s: f64, written: usize, len: usize },
    #[error("the link's write side was closed after a write timed out mid-frame (the stream would carry a torn frame); reconnect")]
    WriteClosed,
    /// The link is closed and being reopened (`Link::close`); nothing is sent meanwhile.
    #[error("the link is down (reopening)")]
    Down,
}

impl LinkError {
    /// Errors after which the link is still usable (retry later).
    pub fn is_transient(&self) -> bool {
        match self {
            LinkError::NoPeerYet | LinkError::WriteTimeout { .. } | LinkError::Down => true,
            LinkError::Io(e) => matches!(
                e.kind(),
                std::io::ErrorKind::ConnectionRefused | std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::WouldBlock
            ),
            _ => false,
        }
    }
}

/// A frame accepted from the link.
#[derive(Debug, Clone)]
pub struct Received {
    /// Receipt time, UNIX µs (companion clock).
    pub t_unix_us: u64,
    /// The exact bytes received.
    pub frame: RawFrame,
    pub header: MavHeader,
    pub msg: MavMessage,
    /// From the autopilot component (not a camera or another component of its system).
    pub from_autopilot: bool,
}

/// A CRC-valid frame and what the inbound policy made of it.
#[derive(Debug, Clone)]
pub struct Verdict {
    /// Receipt time, UNIX µs.
    pub t_unix_us: u64,
    pub frame: RawFrame,
    pub outcome: Result<Accepted, Rejection>,
}

/// A frame we sent.
#[derive(Debug, Clone, Copy)]
pub struct SentFrame {
    /// Send time, UNIX µs.
    pub t_unix_us: u64,
    /// The exact bytes sent.
    pub frame: RawFrame,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxCounters {
    pub bytes: u64,
    pub datagrams: u64,
    pub parser: ParserStats,
    /// The inbound filter's verdicts (`accepted` includes the frames the udpin address lock
    /// then dropped, `other_address`).
    pub inbound: InboundCounters,
    /// udpin: frames the filter accepted but that came from another address than the locked
    /// autopilot's (dropped).
    pub other_address: u64,
    /// udpin: times the locked peer moved to a new address (signed, or after silence).
    pub peer_moves: u64,
    /// Times the link was closed for reopening (`Link::close`).
    pub closes: u64,
    /// Successful reopens (`Link::resume`).
    pub reopens: u64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TxCounters {
    pub frames: u64,
    pub bytes: u64,
    pub no_peer: u64,
    /// Every failed send, timeouts included.
    pub errors: u64,
    /// Sends that ran out of `write_timeout_s`.
    pub timeouts: u64,
    /// Sends refused because the link was down (`LinkError::Down`; not in `errors`).
    pub down: u64,
}

/// State both halves see: the autopilot's id and, for udpin, where to reply.
struct Shared {
    /// Autopilot system id, or `NO_AUTOPILOT`.
    autopilot: AtomicU16,
    /// udpin: the locked peer (module doc, "The udpin address lock"). Only `LinkRx` writes it.
    peer: Mutex<Option<SocketAddr>>,
}

/// Something about the link the GCS should hear (`LinkRx::take_notice`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkNotice {
    /// udpin: replies go to this address from now on.
    PeerLocked(SocketAddr),
    /// udpin: the autopilot moved; `signed`: on a verified signed frame, else after the old
    /// address was silent for `silent_ms`.
    PeerMoved { from: SocketAddr, to: SocketAddr, signed: bool, silent_ms: u64 },
    /// udpin: frames from this address are dropped (said for the first one of an address,
    /// and again at most every `OTHER_ADDRESS_NOTICE_S`).
    OtherAddress { from: SocketAddr, dropped: u64 },
}

/// As said to the GCS: at most 50 characters (one STATUSTEXT) with any IPv4 address; the
/// details (the old address, the silence, the count) are in the `Debug` form, which the
/// driver logs.
impl std::fmt::Display for LinkNotice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkNotice::PeerLocked(a) => write!(f, "boxtrack: link locked to {a}"),
            LinkNotice::PeerMoved { to, signed: true, .. } => write!(f, "boxtrack: peer now {to} (signed)"),
            LinkNotice::PeerMoved { to, .. } => write!(f, "boxtrack: peer now {to} (silent)"),
            LinkNotice::OtherAddress { from, .. } => write!(f, "boxtrack: not the autopilot: {from}"),
        }
    }
}

impl LinkNotice {
    pub fn is_warning(&self) -> bool {
        !matches!(self, LinkNotice::PeerLocked(_))
    }
}

/// The "frames from another address" notice is repeated at most this often (s).
pub const OTHER_ADDRESS_NOTICE_S: f64 = 10.0;
#[cfg(test)]
#[test]
fn link_notices_fit_one_statustext() {
    let a: SocketAddr = "255.255.255.255:65535".parse().unwrap();
    for n in [
        LinkNotice::PeerLocked(a),
        LinkNotice::PeerMoved { from: a, to: a, signed: true, silent_ms: 0 },
        LinkNotice::PeerMoved { from: a, to: a, signed: false, silent_ms: 3_100 },
        LinkNotice::OtherAddress { from: a, dropped: u64::MAX },
    ] {
        assert!(n.to_string().len() <= 50, "{n}");
    }
}

/// Notices kept until the driver takes them (older ones are dropped).
const NOTICE_QUEUE: usize = 8;
/// The receive buffer asked for UDP link sockets (module doc, "Socket buffers").
pub const UDP_RCVBUF_BYTES: usize = 1 << 20;

const NO_AUTOPILOT: u16 = u16::MAX;

impl Shared {
    fn autopilot(&self) -> Option<u8> {
        u8::try_from(self.autopilot.load(Ordering::Relaxed)).ok()
    }
    fn peer(&self) -> Option<SocketAddr> {
        *self.peer.lock().unwrap_or_else(|e| e.into_inner())
    }
    fn set_peer(&self, p: SocketAddr) {
        *self.peer.lock().unwrap_or_else(|e| e.into_inner()) = Some(p);
    }
}

type BoxRead = Box<dyn AsyncRead + Send + Unpin>;
type BoxWrite = Box<dyn AsyncWrite + Send + Unpin>;

enum RxTransport {
    Udp { socket: Arc<UdpSocket>, track_peer: bool },
    Stream(BoxRead),
    /// `Link::close`d: `recv*` never completes.
    Down,
}

enum TxTransport {
    UdpIn(Arc<UdpSocket>),
    UdpOut { socket: Arc<UdpSocket>, dest: SocketAddr },
    Stream(BoxWrite),
    /// Closed after a torn write; every send fails with `LinkError::WriteClosed`.
    Closed,
    /// `Link::close`d: every send fails with `LinkError::Down`.
    Down,
}

/// Both halves of a freshly opened transport (`Connector::connect`), for `Link::resume`.
pub struct Transport {
    rx: RxTransport,
    tx: TxTransport,
}

/// How to open the link's transport again: owned, so the future it returns borrows nothing.
#[derive(Debug, Clone)]
pub struct Connector {
    addr: LinkAddress,
    url: String,
}

impl Connector {
    /// Opens a fresh transport (not bounded in time here: the caller bounds it).
    pub async fn connect(self) -> Result<Transport, LinkError> {
        let (rx, tx) = open_transport(&self.addr, &self.url).await?;
        Ok(Transport { rx, tx })
    }
}

/// udpin: the peer lock's receive side.
struct PeerLock {
    /// When the locked peer last sent an accepted frame.
    heard: Option<Instant>,
    silence: Duration,
    /// The address last announced as dropped, and when.
    announced: Option<(SocketAddr, Instant)>,
}

pub struct LinkRx {
    transport: RxTransport,
    parser: FrameParser,
    filter: InboundFilter,
    shared: Arc<Shared>,
    buf: Vec<u8>,
    last_src: Option<SocketAddr>,
    counters: RxCounters,
    lock: PeerLock,
    /// Verified signatures are possible (a key is loaded).
    can_verify: bool,
    notices: std::collections::VecDeque<LinkNotice>,
}

pub struct LinkTx {
    transport: TxTransport,
    shared: Arc<Shared>,
    signing: Option<Arc<SigningData>>,
    configured_system: Option<u8>,
    autopilot_component: u8,
    seq: u8,
    write_timeout: std::time::Duration,
    counters: TxCounters,
}

/// Writes `buf` from `*written` on, counting what went out (so a timeout knows whether the
/// frame was torn).
async fn write_counted(w: &mut BoxWrite, buf: &[u8], written: &mut usize) -> std::io::Result<()> {
    while *written < buf.len() {
        match w.write(&buf[*written..]).await? {
            0 => return Err(std::io::ErrorKind::WriteZero.into()),
            n => *written += n,
        }
    }
    Ok(())
}

async fn resolve(host: &str, port: u16, url: &str) -> Result<SocketAddr, LinkError> {
    let open_err = |source| LinkError::Open { url: url.to_owned(), source };
    let mut addrs = tokio::net::lookup_host((host, port)).await.map_err(open_err)?;
    addrs.next().ok_or_else(|| {
        open_err(std::io::Error::new(std::io::ErrorKind::NotFound, format!("{host} resolves to nothing")))
    })
}

/// The local address to send from towards `dest`.
fn send_from(dest: &SocketAddr) -> SocketAddr {
    let ip = match dest.ip() {
        IpAddr::V4(a) if a.is_loopback() => IpAddr::V4(Ipv4Addr::LOCALHOST),
        IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::UNSPECIFIED),
        IpAddr::V6(a) if a.is_loopback() => IpAddr::V6(Ipv6Addr::LOCALHOST),
        IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::UNSPECIFIED),
    };
    SocketAddr::new(ip, 0)
}

/// A UDP socket bound to `at`, non-blocking, with a `UDP_RCVBUF_BYTES` receive buffer
/// (best effort: the kernel may cap it).
fn bind_udp(at: SocketAddr) -> std::io::Result<UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let socket = Socket::new(Domain::for_address(at), Type::DGRAM, Some(Protocol::UDP))?;
    if let Err(e) = socket.set_recv_buffer_size(UDP_RCVBUF_BYTES) {
        tracing::debug!("SO_RCVBUF {UDP_RCVBUF_BYTES}: {e}");
    }
    socket.set_nonblocking(true)?;
    socket.bind(&at.into())?;
    UdpSocket::from_std(socket.into())
}

async fn open_transport(addr: &LinkAddress, url: &str) -> Result<(RxTransport, TxTransport), LinkError> {
    let open_err = |source| LinkError::Open { url: url.to_owned(), source };
    Ok(match addr {
        LinkAddress::UdpIn { host, port } => {
            let ip: IpAddr = host.parse().map_err(|_| LinkError::Url(format!("{url:?}: udpin needs an IP address")))?;
            let socket = Arc::new(bind_udp(SocketAddr::new(ip, *port)).map_err(open_err)?);
            (RxTransport::Udp { socket: socket.clone(), track_peer: true }, TxTransport::UdpIn(socket))
        }
        LinkAddress::UdpOut { host, port } => {
            let dest = resolve(host, *port, url).await?;
            let socket = Arc::new(bind_udp(send_from(&dest)).map_err(open_err)?);
            (RxTransport::Udp { socket: socket.clone(), track_peer: false }, TxTransport::UdpOut { socket, dest })
        }
        LinkAddress::TcpOut { host, port } => {
            let stream = TcpStream::connect((host.as_str(), *port)).await.map_err(open_err)?;
            stream.set_nodelay(true).map_err(open_err)?;
            let (r, w) = stream.into_split();
            (RxTransport::Stream(Box::new(r)), TxTransport::Stream(Box::new(w)))
        }
        LinkAddress::Serial { port, baud } => {
            use tokio_serial::SerialPortBuilderExt;
            let stream = tokio_serial::new(port, *baud)
                .data_bits(tokio_serial::DataBits::Eight)
                .parity(tokio_serial::Parity::None)
                .stop_bits(tokio_serial::StopBits::One)
                .flow_control(tokio_serial::FlowControl::None)
                .open_native_async()
                .map_err(|e| open_err(std::io::Error::other(e)))?;
            let (r, w) = tokio::io::split(stream);
            (RxTransport::Stream(Box::new(r)), TxTransport::Stream(Box::new(w)))
        }
    })
}

/// Opens the link: the transport of `link`, the inbound policy of `autopilot` and
/// `security` (loads the signing key). The udpin peer moves after 3 s of silence (the
/// runtime's default `link_timeout_s`); `Link::open` takes it.
pub async fn open(
    link: &LinkConfig,
    autopilot: &AutopilotConfig,
    security: &SecurityConfig,
) -> Result<(LinkRx, LinkTx), LinkError> {
    Ok(Link::open(link, autopilot, security, 3.0).await?.split())
}

/// Both halves of the link and the means to reopen it (module doc, "Reopening").
pub struct Link {
    pub rx: LinkRx,
    pub tx: LinkTx,
    connector: Connector,
}

impl Link {
    /// Opens the link (see `open`); on udpin the locked peer may move after `peer_silence_s`
    /// without a frame from it.
    pub async fn open(
        link: &LinkConfig,
        autopilot: &AutopilotConfig,
        security: &SecurityConfig,
        peer_silence_s: f64,
    ) -> Result<Link, LinkError> {
        let addr = LinkAddress::parse(&link.url).map_err(LinkError::Url)?;
        let signing = security.load_key()?.map(|key| {
            let config = SigningConfig::new(key, security.link_id, true, !security.require_signed);
            Arc::new(SigningData::from_config(config))
        });
        let connector = Connector { addr, url: link.url.clone() };
        let Transport { rx: rx_t, tx: tx_t } = connector.clone().connect().await?;
        let shared = Arc::new(Shared {
            autopilot: AtomicU16::new(autopilot.system().map_or(NO_AUTOPILOT, u16::from)),
            peer: Mutex::new(None),
        });
        let policy = InboundPolicy {
            autopilot_system_id: autopilot.system(),
            autopilot_component_id: autopilot.component_id,
            require_signed: security.require_signed,
        };
        let rx = LinkRx {
            transport: rx_t,
            parser: FrameParser::new(),
            filter: InboundFilter::new(policy, signing.clone()),
            shared: shared.clone(),
            buf: vec![0u8; 65_536],
            last_src: None,
            counters: RxCounters::default(),
            lock: PeerLock {
                heard: None,
                silence: Duration::from_secs_f64(peer_silence_s.clamp(0.0, 3600.0)),
                announced: None,
            },
            can_verify: signing.is_some(),
            notices: Default::default(),
        };
        let tx = LinkTx {
            transport: tx_t,
            shared,
            signing,
            configured_system: autopilot.system(),
            autopilot_component: autopilot.component_id,
            seq: 0,
            write_timeout: Duration::from_secs_f64(link.write_timeout_s.clamp(0.001, 10.0)),
            counters: TxCounters::default(),
        };
        Ok(Link { rx, tx, connector })
    }

    pub fn split(self) -> (LinkRx, LinkTx) {
        (self.rx, self.tx)
    }

    /// Whether the link is closed for reopening.
    pub fn is_down(&self) -> bool {
        matches!(self.rx.transport, RxTransport::Down)
    }

    /// Closes both halves (the sockets or the device are dropped here); until `resume`,
    /// receives never complete and sends fail with `LinkError::Down`.
    pub fn close(&mut self) {
        if self.is_down() {
            return;
        }
        self.rx.transport = RxTransport::Down;
        self.rx.parser.reset();
        self.rx.last_src = None;
        self.rx.counters.closes += 1;
        self.tx.transport = TxTransport::Down;
    }

    /// Opens the transport again: `connector().connect()` (owned, so it can be polled
    /// while the link is borrowed elsewhere), then `resume`.
    pub fn connector(&self) -> Connector {
        self.connector.clone()
    }

    /// Installs a freshly opened transport.
    pub fn resume(&mut self, t: Transport) {
        self.rx.transport = t.rx;
        self.rx.parser.reset();
        self.rx.counters.reopens += 1;
        self.tx.transport = t.tx;
    }

    pub fn url(&self) -> &str {
        &self.connector.url
    }
}

impl LinkRx {
    pub fn counters(&self) -> RxCounters {
        RxCounters { parser: self.parser.stats(), inbound: self.filter.counters(), ..self.counters }
    }

    pub fn autopilot_system_id(&self) -> Option<u8> {
        self.filter.autopilot_system_id()
    }

    /// The oldest notice not yet taken (module doc, "The udpin address lock").
    pub fn take_notice(&mut self) -> Option<LinkNotice> {
        self.notices.pop_front()
    }

    fn notice(&mut self, n: LinkNotice) {
        if self.notices.len() >= NOTICE_QUEUE {
            self.notices.pop_front();
        }
        self.notices.push_back(n);
    }

    /// The local address (UDP transports).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            RxTransport::Udp { socket, .. } => socket.local_addr().ok(),
            RxTransport::Stream(_) | RxTransport::Down => None,
        }
    }

    /// udpin: judges an accepted frame's source against the locked peer; `Err` drops it.
    fn judge_source(&mut self, src: SocketAddr, frame: &RawFrame, a: &Accepted) -> Result<(), Rejection> {
        let now = Instant::now();
        let Some(peer) = self.shared.peer() else {
            if a.from_autopilot {
                self.shared.set_peer(src);
                self.lock.heard = Some(now);
                self.notice(LinkNotice::PeerLocked(src));
                return Ok(());
            }
            // The system is known but its autopilot not yet heard from this link: a
            // component of it cannot fix the address.
            self.counters.other_address += 1;
            return Err(Rejection::OtherAddress(src));
        };
        if peer == src {
            self.lock.heard = Some(now);
            return Ok(());
        }
        let signed = self.can_verify && frame.is_signed();
        let silent = self.lock.heard.map_or(Duration::MAX, |t| now.duration_since(t));
        if a.from_autopilot && (signed || silent > self.lock.silence) {
            self.shared.set_peer(src);
            self.lock.heard = Some(now);
            self.lock.announced = None;
            self.counters.peer_moves += 1;
            let silent_ms = silent.as_millis().min(u64::MAX as u128) as u64;
            self.notice(LinkNotice::PeerMoved { from: peer, to: src, signed, silent_ms });
            return Ok(());
        }
        self.counters.other_address += 1;
        let due = match self.lock.announced {
            Some((a, t)) => a != src || now.duration_since(t).as_secs_f64() >= OTHER_ADDRESS_NOTICE_S,
            None => true,
        };
        if due {
            self.lock.announced = Some((src, now));
            let dropped = self.counters.other_address;
            self.notice(LinkNotice::OtherAddress { from: src, dropped });
        }
        Err(Rejection::OtherAddress(src))
    }

    /// The next frame that passes the inbound policy. Cancel-safe.
    pub async fn recv(&mut self) -> Result<Received, LinkError> {
        loop {
            if let Verdict { t_unix_us, frame, outcome: Ok(a) } = self.recv_verdict().await? {
                return Ok(Received { t_unix_us, frame, header: a.header, msg: a.msg, from_autopilot: a.from_autopilot });
            }
        }
    }

    /// The next CRC-valid frame with the policy's verdict on it, accepted or not (to record
    /// every frame received, rejected ones included). Cancel-safe.
    pub async fn recv_verdict(&mut self) -> Result<Verdict, LinkError> {
        loop {
            let datagrams = matches!(self.transport, RxTransport::Udp { .. });
            if let Some(frame) = self.parser.next_frame(datagrams) {
                let mut outcome = self.filter.accept(&frame);
                if let Ok(a) = &outcome {
                    if a.locked_now {
                        self.shared.autopilot.store(u16::from(frame.system_id()), Ordering::Relaxed);
                    }
                    if let (RxTransport::Udp { track_peer: true, .. }, Some(src)) = (&self.transport, self.last_src) {
                        if let Err(r) = self.judge_source(src, &frame, a) {
                            outcome = Err(r);
                        }
                    }
                }
                return Ok(Verdict { t_unix_us: unix_now_us(), frame, outcome });
            }
            self.read_more().await?;
        }
    }

    async fn read_more(&mut self) -> Result<(), LinkError> {
        let n = match &mut self.transport {
            RxTransport::Udp { socket, .. } => match socket.recv_from(&mut self.buf).await {
                Ok((n, src)) => {
                    self.last_src = Some(src);
                    self.counters.datagrams += 1;
                    n
                }
                // An ICMP port-unreachable from an earlier send: the socket stays usable.
                Err(e) if matches!(e.kind(), std::io::ErrorKind::ConnectionRefused | std::io::ErrorKind::ConnectionReset) => 0,
                Err(e) => return Err(e.into()),
            },
            RxTransport::Stream(r) => match r.read(&mut self.buf).await? {
                0 => return Err(LinkError::Closed),
                n => n,
            },
            RxTransport::Down => std::future::pending().await,
        };
        self.counters.bytes += n as u64;
        self.parser.push(&self.buf[..n]);
        Ok(())
    }
}

impl LinkTx {
    pub fn counters(&self) -> TxCounters {
        self.counters
    }

    /// The system id in our header: the autopilot's once known (configured or heard), else 1
    /// (the PX4 and ArduPilot default).
    pub fn system_id(&self) -> u8 {
        self.shared.autopilot().or(self.configured_system).unwrap_or(1)
    }

    /// The autopilot to address commands to, once known.
    pub fn target(&self) -> Option<Target> {
        self.shared.autopilot().map(|system| Target { system, component: self.autopilot_component })
    }

    /// The local address (UDP transports).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            TxTransport::UdpIn(s) | TxTransport::UdpOut { socket: s, .. } => s.local_addr().ok(),
            TxTransport::Stream(_) | TxTransport::Closed | TxTransport::Down => None,
        }
    }

    fn encode(&mut self, msg: &MavMessage) -> RawFrame {
        let header = MavHeader { system_id: self.system_id() as u32, component_id: OUR_COMPONENT_ID, sequence: self.seq };
        self.seq = self.seq.wrapping_add(1);
        let mut raw = MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(s) => {
                raw.serialize_message_for_signing(header, msg);
                s.sign_message(&mut raw);
            }
            None => raw.serialize_message(header, msg),
        }
        RawFrame::from_v2_raw(&raw)
    }

    /// Sends `msg` as one MAVLink 2 frame within `write_timeout_s`; returns the exact bytes
    /// sent. A timeout is `LinkError::WriteTimeout`; after a torn one, `WriteClosed`.
    pub async fn send(&mut self, msg: &MavMessage) -> Result<SentFrame, LinkError> {
        match self.transport {
            TxTransport::Closed => {
                self.counters.errors += 1;
                return Err(LinkError::WriteClosed);
            }
            TxTransport::Down => {
                self.counters.down += 1;
                return Err(LinkError::Down);
            }
            _ => {}
        }
        let peer = match &self.transport {
            TxTransport::UdpIn(_) => match self.shared.peer() {
                Some(p) => Some(p),
                None => {
                    self.counters.no_peer += 1;
                    return Err(LinkError::NoPeerYet);
                }
            },
            _ => None,
        };
        let frame = self.encode(msg);
        let bytes = frame.bytes();
        let limit = self.write_timeout;
        let mut written = 0;
        let result = match (&mut self.transport, peer) {
            (TxTransport::UdpIn(s), Some(p)) => tokio::time::timeout(limit, s.send_to(bytes, p)).await.map(|r| r.map(|_| ())),
            (TxTransport::UdpOut { socket, dest }, _) => {
                tokio::time::timeout(limit, socket.send_to(bytes, *dest)).await.map(|r| r.map(|_| ()))
            }
            (TxTransport::Stream(w), _) => tokio::time::timeout(limit, write_counted(w, bytes, &mut written)).await,
            (TxTransport::UdpIn(_), None) | (TxTransport::Closed | TxTransport::Down, _) => unreachable!("checked above"),
        };
        match result {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                self.counters.errors += 1;
                return Err(e.into());
            }
            Err(_elapsed) => {
                self.counters.errors += 1;
                self.counters.timeouts += 1;
                if written > 0 {
                    // Torn frame: close rather than let the next frame follow half of this one.
                    // Dropping a TCP write half shuts it down.
                    self.transport = TxTransport::Closed;
                }
                return Err(LinkError::WriteTimeout { timeout_s: limit.as_secs_f64(), written, len: bytes.len() });
            }
        }
        self.counters.frames += 1;
        self.counters.bytes += frame.bytes().len() as u64;
        Ok(SentFrame { t_unix_us: unix_now_us(), frame })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_parse_with_clear_errors() {
        assert_eq!(LinkAddress::parse("udpin:0.0.0.0:14540"), Ok(LinkAddress::UdpIn { host: "0.0.0.0".into(), port: 14540 }));
        assert_eq!(LinkAddress::parse("udpout:localhost:14550"), Ok(LinkAddress::UdpOut { host: "localhost".into(), port: 14550 }));
        assert_eq!(LinkAddress::parse("tcpout:127.0.0.1:5760"), Ok(LinkAddress::TcpOut { host: "127.0.0.1".into(), port: 5760 }));
        assert_eq!(LinkAddress::parse("udpin:[::1]:5"), Ok(LinkAddress::UdpIn { host: "::1".into(), port: 5 }));
        assert_eq!(
            LinkAddress::parse("serial:/dev/ttyAMA0:921600"),
            Ok(LinkAddress::Serial { port: "/dev/ttyAMA0".into(), baud: 921_600 })
        );
        assert!(LinkAddress::parse("udpin:localhost:1").unwrap_err().contains("IP address"));
        assert!(LinkAddress::parse("udp:1.2.3.4:5").unwrap_err().contains("unknown scheme"));
        assert!(LinkAddress::parse("tcpout:1.2.3.4:99999").unwrap_err().contains("port"));
        assert!(LinkAddress::parse("serial:/dev/tty").unwrap_err().contains("PORT:BAUD"));
        assert!(LinkAddress::parse("serial:/dev/tty:fast").unwrap_err().contains("baud"));
    }

    #[test]
    fn config_validation() {
        assert!(LinkConfig::default().validate("link").is_ok());
        let e = SecurityConfig { require_signed: true, ..Default::default() }.validate("security").unwrap_err();
        assert_eq!(e.key, "security.require_signed");
        let e = LinkConfig { url: "nope".into(), ..Default::default() }.validate("link").unwrap_err();
        assert_eq!(e.key, "link.url");
        let e = LinkConfig { telemetry_rate_hz: -1.0, ..Default::default() }.validate("link").unwrap_err();
        assert_eq!(e.key, "link.telemetry_rate_hz");
        let e = LinkConfig { write_timeout_s: 0.0, ..Default::default() }.validate("link").unwrap_err();
        assert_eq!(e.key, "link.write_timeout_s");
        let e = AutopilotConfig { component_id: 0, ..Default::default() }.validate("autopilot").unwrap_err();
        assert_eq!(e.key, "autopilot.component_id");
    }
}
