//! The live driver: sockets, signals and the tlog around the flight core.
//!
//! Owns: the tokio select loop (tick-first: the control tick and the heartbeat are polled
//! before the sockets), the core's clock (`CoreClock`: monotonic, offset to read as UNIX time
//! at start), turning link frames and detection datagrams into `flight::Event`s and the
//! core's `flight::Action`s into MAVLink frames and tlog records, TIMESYNC requests, and the
//! counters in `Summary`. The link is `link::connection` (transport, inbound policy: only our
//! autopilot, signing), the detections are `detection` (UDP source or the camera's
//! CAMERA_TRACKING_IMAGE_STATUS through the same `Validator`), the flight record is
//! `tlog::TlogWriter` with `tlog::records`. Must never: decide anything the core decides
//! (when to command, what, from which pose or estimate), read the wall clock for anything
//! but the origin of the core's clock, or send a non-finite number.
//!
//! Every time handed to the core, and every tlog timestamp, is the core's clock; a step of
//! the wall clock after start changes nothing here.
//!
//! # When the transport fails
//! A read error or end of stream (a serial hangup, a TCP close or reset), or a send that
//! leaves the link unusable (`LinkError::WriteClosed` after a torn TCP write, an I/O error
//! other than the transient ones), does not end the run. The driver closes the link
//! (`connection::Link::close`), feeds `Event::LinkDown` to the core (link loss latched at
//! once, as for a silent link), and goes on: ticks, heartbeat attempts (counted as
//! `sends_while_down`), the detection socket and the tlog all continue. The transport is
//! reopened in the select loop itself (`Reopen`, never blocking a tick): the first attempt
//! `[link] reconnect_min_s` (0.1 s) after the failure, each failure doubling the wait up to
//! `reconnect_max_s` (2 s), each attempt bounded by `REOPEN_TIMEOUT`, for as long as it takes.
//! STATUSTEXTs said while the link is down (the link-loss latch among them) are held, the
//! last `HELD_NOTICES`, and sent once it is back, followed by `link reopened after …`.
//! After that the core's rules apply unchanged: the supervisor waits for the autopilot's
//! heartbeat, the streams are asked for again, and only the operator's edge into
//! offboard/GUIDED re-engages.

use std::collections::VecDeque;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::time::{Duration, Instant};

use tokio::time::MissedTickBehavior;

use mavlink::MessageData;

use super::config::RunConfig;
use super::supervisor::{Command, Engagement, ModeGoal, Phase};
use crate::config::ConfigError;
use crate::detection::udp::UdpSource;
use crate::detection::{DetectionCounters, DetectionSource, Frame as DetFrame, Receipt, Validator};
use crate::flight::{Action, CoreConfig, Event, FlightCore, SetpointOut};
use crate::link::connection::{unix_now_s, unix_now_us, unix_us_to_s, Connector, Link, LinkError, LinkRx, Transport, Verdict};
use crate::link::dialect::{self as apm, MavMessage, CAMERA_TRACKING_IMAGE_STATUS_DATA, HOME_POSITION_DATA};
use crate::link::flavour::ModeRequest;
use crate::link::messages;
use crate::link::vehicle::StreamRates;
use crate::tlog::records::{counter_values, Recorder, COUNTERS};
use crate::tlog::{TlogError, TlogWriter};

/// Why `run` could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
    #[error("link: {0}")]
    Link(#[from] LinkError),
    #[error("detection socket {addr}: {source}")]
    Detection { addr: String, source: std::io::Error },
    #[error(
        "tlog {} already exists: boxtrack never overwrites a flight record (move it away, \
         choose another --tlog, or put {{utc}} in [tlog] path)",
        .0.display()
    )]
    TlogExists(PathBuf),
    #[error(transparent)]
    Tlog(#[from] TlogError),
}

/// Detection received → setpoint sent, as a histogram of 1 µs bins up to `MAX_US` (fixed
/// memory however long the flight; nothing allocated per box).
#[derive(Clone, Default, PartialEq)]
pub struct Latency {
    bins: Vec<u32>,
    count: u64,
    max_us: u32,
}

impl Latency {
    /// Latencies at or above this land in the last bin (quantiles there read as `MAX_US`).
    pub const MAX_US: u32 = 20_000;

    pub fn record(&mut self, us: u32) {
        if self.bins.is_empty() {
            self.bins = vec![0; Self::MAX_US as usize + 1];
        }
        self.bins[us.min(Self::MAX_US) as usize] += 1;
        self.count += 1;
        self.max_us = self.max_us.max(us);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_us(&self) -> Option<u32> {
        (self.count > 0).then_some(self.max_us)
    }

    /// The `q`-quantile (nearest rank), µs.
    pub fn quantile_us(&self, q: f64) -> Option<u32> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (us, n) in self.bins.iter().enumerate() {
            seen += u64::from(*n);
            if seen >= rank {
                return Some(us as u32);
            }
        }
        Some(Self::MAX_US)
    }
}

impl std::fmt::Debug for Latency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Latency {{ n: {}, p50_us: {:?}, p99_us: {:?}, max_us: {:?} }}",
            self.count,
            self.quantile_us(0.5),
            self.quantile_us(0.99),
            self.max_us()
        )
    }
}

/// Counters of a run, returned when it ends (and logged).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// CRC-valid frames received (accepted or not; all are in the tlog).
    pub frames_in: u64,
    pub frames_out: u64,
    pub heartbeats_sent: u64,
    /// Velocity or body-rate setpoints sent (the latched proof of life not included).
    pub setpoints_sent: u64,
    /// Exact-zero setpoints sent while latched outside offboard/GUIDED.
    pub proof_of_life_sent: u64,
    /// Setpoints computed but not sent (`--dry-run`); they are in the tlog.
    pub setpoints_dry_run: u64,
    pub mode_requests_sent: u64,
    pub mode_requests_dry_run: u64,
    /// Sends that found no peer yet or a transiently refused socket (counted, not fatal).
    pub send_transient_errors: u64,
    /// Tracking setpoints replaced by the hold (no pose, no home, no estimate, a fault).
    pub track_fell_back_to_hold: u64,
    /// Setpoints sent while the pose was stale (holds, or levels in body-rate mode).
    pub stale_pose_setpoints: u64,
    /// Controller faults (each one a hold, said to the GCS).
    pub controller_faults: u64,
    /// Telemetry stream requests made (at identification, after a link loss or a reboot,
    /// and whenever the measured rate fell short).
    pub stream_requests: u64,
    /// Candidate boxes beyond `[runtime] max_boxes_per_frame` (not considered).
    pub boxes_capped: u64,
    /// Setpoints that came out non-finite (replaced by the hold; should stay 0).
    pub non_finite_setpoints: u64,
    /// Frames dropped for signing (unsigned when required, or a bad signature).
    pub rejected_signing: u64,
    /// Frames from other systems, before the autopilot was known, or from components of
    /// the vehicle we do not listen to.
    pub rejected_foreign: u64,
    /// Frames that failed to decode.
    pub undecodable: u64,
    /// Link bytes thrown away by the frame parser (garbage, CRC, unknown ids).
    pub link_garbage_bytes: u64,
    pub link_crc_errors: u64,
    /// Detector datagrams or camera statuses received.
    pub detection_datagrams: u64,
    /// Of those, frames that passed validation (each has a `DET_TIME` record).
    pub detection_frames: u64,
    /// Frames in which a box was offered to the estimator (each has a
    /// CAMERA_TRACKING_IMAGE_STATUS record).
    pub detection_selected: u64,
    pub detection_dropped: u64,
    /// Frames with boxes but no pose at their capture time.
    pub detection_no_pose: u64,
    pub boxes_fused: u64,
    pub boxes_rejected: u64,
    /// Estimator steps recorded (each is `TGT_POS` … `TGT_VCONF`).
    pub estimates_recorded: u64,
    pub records: u64,
    /// Tlog writes that failed (the first is logged; control goes on).
    pub tlog_errors: u64,
    /// Records the tlog could not keep: the disk stalled (queue full) or refused them.
    pub tlog_lost: u64,
    /// Rejected frames not recorded (over `[tlog] foreign_per_s` for their source).
    pub tlog_foreign_skipped: u64,
    /// udpin: frames from another address than the locked autopilot's (dropped; module doc
    /// of `link::connection`, "The udpin address lock").
    pub rejected_other_address: u64,
    /// udpin: times the autopilot's address moved (signed, or after `link_timeout_s`).
    pub link_peer_moves: u64,
    /// Times the transport failed and was closed for reopening.
    pub link_failures: u64,
    /// Successful reopens.
    pub link_reopens: u64,
    /// Reopen attempts that failed (the device absent, the connection refused, a timeout).
    pub link_reopen_failures: u64,
    /// Sends refused while the link was down (heartbeats, mostly).
    pub sends_while_down: u64,
    /// The file written, if any.
    pub tlog_path: Option<PathBuf>,
    /// Detection received → setpoint sent, for the setpoints a box triggered.
    pub latency: Latency,
    pub final_phase: Option<Phase>,
    pub final_engagement: Option<Engagement>,
}

impl Summary {
    /// The `q`-quantile of the detection → setpoint latency (µs).
    pub fn latency_quantile_us(&self, q: f64) -> Option<u32> {
        self.latency.quantile_us(q)
    }
}

/// A started runtime (for tests and embedding): its addresses and how to stop it.
pub struct RunHandle {
    /// Where the detection source listens (UDP source only).
    pub detection_addr: Option<SocketAddr>,
    /// The link's local address (UDP).
    pub link_addr: Option<SocketAddr>,
    /// The tlog being written, if any.
    pub tlog_path: Option<PathBuf>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<Result<Summary, RunError>>,
}

impl RunHandle {
    /// Asks the loop to shut down (as SIGINT would) and waits for its summary.
    pub async fn shutdown(mut self) -> Result<Summary, RunError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.join.await {
            Ok(r) => r,
            Err(e) => std::panic::resume_unwind(e.into_panic()),
        }
    }
}

/// Opens everything and runs until `shutdown` completes.
pub async fn run(cfg: RunConfig, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<Summary, RunError> {
    let live = Live::open(cfg).await?;
    live.run(shutdown).await
}

/// Opens everything, runs in a task, and returns at once.
pub async fn start(cfg: RunConfig) -> Result<RunHandle, RunError> {
    let live = Live::open(cfg).await?;
    let detection_addr = live.detections.local_addr();
    let link_addr = live.link.tx.local_addr();
    let tlog_path = live.summary.tlog_path.clone();
    let (tx, rx) = tokio::sync::oneshot::channel();
    let join = tokio::spawn(live.run(async move {
        let _ = rx.await;
    }));
    Ok(RunHandle { detection_addr, link_addr, tlog_path, stop: Some(tx), join })
}

/// The detection input: io's UDP source, or the validator for the camera's statuses (which
/// arrive on the link).
enum Detections {
    Udp(UdpSource),
    Camera(Validator),
}

impl Detections {
    /// The next datagram, validated at the core's time `now()`: `Some(frame)` if it passed.
    /// Cancel-safe; never completes for the camera source.
    async fn recv(&mut self, now: impl Fn() -> Receipt) -> std::io::Result<Option<DetFrame>> {
        match self {
            Detections::Udp(s) => s.recv_one_with(now).await,
            Detections::Camera(_) => std::future::pending().await,
        }
    }

    fn counters(&self) -> DetectionCounters {
        match self {
            Detections::Udp(s) => s.counters(),
            Detections::Camera(v) => v.counters(),
        }
    }

    fn local_addr(&self) -> Option<SocketAddr> {
        match self {
            Detections::Udp(s) => s.local_addr().ok(),
            Detections::Camera(_) => None,
        }
    }
}

/// One input from either socket.
enum Input {
    Link(Result<Verdict, LinkError>),
    Detection(std::io::Result<Option<DetFrame>>),
}

/// The next input from the link or the detection socket, chosen fairly (tokio's random
/// order) when both are ready, so a flood on one cannot starve the other. Cancel-safe:
/// both receives are.
async fn next_input(rx: &mut LinkRx, detections: &mut Detections, clock: CoreClock) -> Input {
    tokio::select! {
        v = rx.recv_verdict() => Input::Link(v),
        f = detections.recv(|| clock.receipt()) => Input::Detection(f),
    }
}

/// The core's clock: monotonic (`Instant`), offset to read as UNIX time at start.
#[derive(Debug, Clone, Copy)]
struct CoreClock {
    t0: Instant,
    start_unix_us: u64,
}

impl CoreClock {
    fn start() -> Self {
        Self { t0: Instant::now(), start_unix_us: unix_now_us() }
    }

    fn now_us(&self) -> u64 {
        self.start_unix_us + self.t0.elapsed().as_micros() as u64
    }

    fn now_s(&self) -> f64 {
        unix_us_to_s(self.now_us())
    }

    /// Now, with the wall clock's offset from the core's clock (it changes when the wall
    /// clock is stepped; detection capture times are mapped with it).
    fn receipt(&self) -> Receipt {
        let t_s = self.now_s();
        Receipt { t_s, wall_minus_runtime_s: unix_now_s() - t_s }
    }

    fn boot_ms(&self) -> u32 {
        self.t0.elapsed().as_millis() as u32
    }
}

/// One reopen attempt is given this long (a TCP connect to a host that does not answer).
pub const REOPEN_TIMEOUT: Duration = Duration::from_secs(2);
/// STATUSTEXTs held while the link is down (the oldest are dropped beyond this).
pub const HELD_NOTICES: usize = 8;

type Connecting = Pin<Box<dyn Future<Output = Result<Transport, LinkError>> + Send>>;

/// The link is down and being reopened (module doc, "When the transport fails").
struct Reopen {
    connector: Connector,
    since: Instant,
    /// Failed attempts so far.
    failures: u32,
    next_at: tokio::time::Instant,
    /// The attempt in flight, kept across select turns (cancel-safe `reopen`).
    connecting: Option<Connecting>,
}

/// Waits for the next attempt's time, then for the attempt. Cancel-safe: the attempt in
/// flight is kept in `r`. Never completes while the link is up (`None`).
async fn reopen(r: &mut Option<Reopen>) -> Result<Transport, LinkError> {
    let Some(r) = r else { return std::future::pending().await };
    if r.connecting.is_none() {
        tokio::time::sleep_until(r.next_at).await;
        let connect = r.connector.clone().connect();
        r.connecting = Some(Box::pin(async move {
            match tokio::time::timeout(REOPEN_TIMEOUT, connect).await {
                Ok(result) => result,
                Err(_) => Err(LinkError::Io(std::io::Error::new(std::io::ErrorKind::TimedOut, "reopen timed out"))),
            }
        }));
    }
    let result = r.connecting.as_mut().expect("set above").await;
    r.connecting = None;
    result
}

struct Live {
    cfg: RunConfig,
    clock: CoreClock,
    link: Link,
    /// Some while the link is down.
    reopen: Option<Reopen>,
    /// The transport failed since the last turn: the core hears `LinkDown` at the next one.
    link_failed: bool,
    /// STATUSTEXTs said while the link was down: (text, warning).
    held: VecDeque<(String, bool)>,
    detections: Detections,
    tlog: Option<TlogWriter>,
    records: Recorder,
    core: FlightCore,
    summary: Summary,
    /// The counter records' last written values (`tlog::records::COUNTERS`).
    counters_written: [u64; COUNTERS.len()],
    /// Since when no autopilot is heard, and when that was last logged (core clock, s).
    waiting_since: Option<f64>,
    waiting_logged: Option<f64>,
}

/// "waiting for a HEARTBEAT" is logged this often (s).
const WAITING_LOG_S: f64 = 5.0;

impl Live {
    async fn open(cfg: RunConfig) -> Result<Live, RunError> {
        let core = FlightCore::new(CoreConfig::from_run(&cfg))?;
        let link = Link::open(&cfg.link, &cfg.autopilot, &cfg.security, cfg.runtime.link_timeout_s).await?;
        let detections = match cfg.detection.source {
            DetectionSource::Udp => Detections::Udp(
                UdpSource::bind(cfg.detection.clone(), &cfg.camera.intrinsics)
                    .await
                    .map_err(|source| RunError::Detection { addr: cfg.detection.bind.clone(), source })?
                    .with_max_boxes(cfg.runtime.max_boxes_per_frame),
            ),
            DetectionSource::Camera => Detections::Camera(
                Validator::new(cfg.detection.clone(), &cfg.camera.intrinsics).with_max_boxes(cfg.runtime.max_boxes_per_frame),
            ),
        };
        let clock = CoreClock::start();
        let tlog_path = cfg.tlog.resolve(clock.start_unix_us as f64 * 1e-6);
        let tlog = tlog_path.as_ref().map(|p| create_tlog(p, &cfg.tlog)).transpose()?;
        Ok(Live {
            clock,
            link,
            reopen: None,
            link_failed: false,
            held: VecDeque::new(),
            detections,
            tlog,
            records: Recorder::new(clock.start_unix_us),
            core,
            summary: Summary { tlog_path, ..Summary::default() },
            // Never a real value: the first tick records every counter, zeros included.
            counters_written: [u64::MAX; COUNTERS.len()],
            waiting_since: None,
            waiting_logged: None,
            cfg,
        })
    }

    /// The loop. Tick-first: the control tick and the heartbeat are polled before the
    /// sockets on every turn; the two sockets are served fairly (`next_input`), one datagram
    /// a turn (whose work the core bounds), so no input rate can starve the setpoint stream
    /// or one socket the other.
    async fn run(mut self, shutdown: impl Future<Output = ()> + Send) -> Result<Summary, RunError> {
        let period = Duration::from_secs_f64(1.0 / self.cfg.runtime.control_rate_hz);
        let mut tick = tokio::time::interval(period);
        tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
        heartbeat.set_missed_tick_behavior(MissedTickBehavior::Skip);
        tokio::pin!(shutdown);
        if self.cfg.runtime.dry_run {
            self.record_only(&messages::statustext(
                apm::MavSeverity::MAV_SEVERITY_NOTICE,
                "boxtrack DRY RUN: setpoints/modes NOT sent",
            ));
        }
        let tlog = self.summary.tlog_path.as_ref().map_or("none".to_owned(), |p| p.display().to_string());
        tracing::info!(link = %self.cfg.link.url, dry_run = self.cfg.runtime.dry_run, %tlog, "boxtrack run started");
        let clock = self.clock;
        loop {
            if std::mem::take(&mut self.link_failed) {
                self.feed(Event::LinkDown, None).await?;
            }
            tokio::select! {
                biased;
                _ = &mut shutdown => break,
                _ = tick.tick() => self.feed(Event::Tick, None).await?,
                _ = heartbeat.tick() => {
                    self.say_waiting();
                    self.send_heartbeat().await?;
                    self.tlog_tick().await?;
                }
                r = reopen(&mut self.reopen), if self.reopen.is_some() => self.on_reopen(r).await?,
                input = next_input(&mut self.link.rx, &mut self.detections, clock) => match input {
                    Input::Link(Ok(v)) => self.on_verdict(v).await?,
                    Input::Link(Err(e)) => self.fail_link(e),
                    Input::Detection(Ok(Some(frame))) => self.on_detection_frame(frame).await?,
                    Input::Detection(Ok(None)) => {}
                    Input::Detection(Err(e)) => tracing::warn!("detection socket: {e}"),
                },
            }
        }
        // Bounded: every send below has the link's write timeout.
        self.feed(Event::Shutdown, None).await?;
        self.finish()
    }

    fn finish(&mut self) -> Result<Summary, RunError> {
        self.record_counters();
        if let Some(mut w) = self.tlog.take() {
            if let Some(n) = w.poll_health() {
                tracing::warn!("{n}");
            }
            let t = w.finish()?;
            self.summary.records = t.written;
            self.summary.tlog_lost = t.dropped + t.lost;
            self.summary.tlog_errors += t.write_errors;
            self.summary.tlog_foreign_skipped = t.foreign_skipped;
        }
        let rx = self.link.rx.counters();
        let tx = self.link.tx.counters();
        let c = self.core.counters();
        let t = self.core.target().counters();
        let s = &mut self.summary;
        s.frames_in = rx.inbound.accepted
            + rx.inbound.unsigned_rejected
            + rx.inbound.bad_signature
            + rx.inbound.undecodable
            + rx.inbound.other_system
            + rx.inbound.before_autopilot;
        s.frames_out = tx.frames;
        s.sends_while_down = tx.down;
        s.rejected_other_address = rx.other_address;
        s.link_peer_moves = rx.peer_moves;
        s.link_failures = rx.closes;
        s.link_reopens = rx.reopens;
        s.rejected_signing = rx.inbound.unsigned_rejected + rx.inbound.bad_signature;
        s.rejected_foreign += rx.inbound.other_system + rx.inbound.before_autopilot + rx.other_address;
        s.undecodable = rx.inbound.undecodable;
        s.link_garbage_bytes = rx.parser.garbage_bytes;
        s.link_crc_errors = rx.parser.crc_errors;
        let d = self.detections.counters();
        s.detection_dropped = d.total_frames_dropped();
        s.detection_datagrams = d.frames_ok + s.detection_dropped;
        s.detection_no_pose = c.detection_no_pose;
        s.detection_selected = t.offered;
        s.boxes_fused = t.fused;
        s.boxes_rejected = t.rejected;
        s.boxes_capped = t.boxes_capped + d.boxes_capped;
        s.estimates_recorded = c.estimates_recorded;
        s.track_fell_back_to_hold = c.track_fell_back_to_hold;
        s.non_finite_setpoints += c.non_finite_setpoints;
        s.stale_pose_setpoints = c.stale_pose_setpoints;
        s.controller_faults = c.controller_faults;
        s.stream_requests = c.stream_requests;
        s.final_phase = Some(self.core.phase());
        s.final_engagement = Some(self.core.engagement());
        tracing::info!(summary = ?SummaryLine(s), "boxtrack run stopped");
        Ok(s.clone())
    }

    // ---- the transport failing and coming back -------------------------------------------

    /// The transport failed: close it, start reopening, and have the core hear `LinkDown`
    /// at the top of the next turn (not from inside the action being carried out).
    fn fail_link(&mut self, e: LinkError) {
        if self.link.is_down() {
            return;
        }
        tracing::warn!(link = %self.link.url(), "link failed, reopening: {e}");
        self.link.close();
        self.link_failed = true;
        self.reopen = Some(Reopen {
            connector: self.link.connector(),
            since: Instant::now(),
            failures: 0,
            next_at: tokio::time::Instant::now() + self.cfg.link.reconnect_delay(0),
            connecting: None,
        });
    }

    async fn on_reopen(&mut self, result: Result<Transport, LinkError>) -> Result<(), RunError> {
        let Some(r) = &mut self.reopen else { return Ok(()) };
        match result {
            Err(e) => {
                if r.failures == 0 {
                    tracing::warn!(link = %self.link.url(), "reopen failed (retrying with backoff): {e}");
                } else {
                    tracing::debug!(link = %self.link.url(), attempt = r.failures + 1, "reopen failed: {e}");
                }
                r.failures += 1;
                r.next_at = tokio::time::Instant::now() + self.cfg.link.reconnect_delay(r.failures);
                self.summary.link_reopen_failures += 1;
                Ok(())
            }
            Ok(t) => {
                let (down_s, attempts) = (r.since.elapsed().as_secs_f64(), r.failures + 1);
                self.reopen = None;
                self.link.resume(t);
                tracing::info!(link = %self.link.url(), down_s, attempts, "link reopened");
                while let Some((text, warning)) = self.held.pop_front() {
                    self.say(&text, warning).await?;
                }
                let text = format!("boxtrack: link reopened after {down_s:.1} s ({attempts} attempts)");
                self.say(&text, false).await
            }
        }
    }

    // ---- inbound ------------------------------------------------------------------------

    async fn on_verdict(&mut self, v: Verdict) -> Result<(), RunError> {
        while let Some(n) = self.link.rx.take_notice() {
            tracing::info!(notice = ?n, "link");
            self.say(&n.to_string(), n.is_warning()).await?;
        }
        let now_us = self.clock.now_us();
        match &v.outcome {
            Ok(_) => self.record_frame(now_us, v.frame.bytes()),
            Err(_) => self.record_foreign(now_us, v.frame.bytes()),
        }
        // Rejections are counted by the inbound filter (read in `finish`).
        let Ok(a) = v.outcome else { return Ok(()) };
        match &a.msg {
            MavMessage::CAMERA_TRACKING_IMAGE_STATUS(s) if self.is_our_camera(a.header.component_id) => {
                self.on_camera_status(s, unix_us_to_s(now_us)).await
            }
            msg if a.from_autopilot => self.feed_at(now_us, Event::Autopilot(msg), None).await,
            _ => {
                self.summary.rejected_foreign += 1;
                Ok(())
            }
        }
    }

    fn is_our_camera(&self, component: u8) -> bool {
        let want = self.cfg.detection.camera_component;
        matches!(self.detections, Detections::Camera(_)) && (want == 0 || want == component)
    }

    async fn on_camera_status(&mut self, s: &CAMERA_TRACKING_IMAGE_STATUS_DATA, t: f64) -> Result<(), RunError> {
        let Detections::Camera(v) = &mut self.detections else { return Ok(()) };
        match v.tracking_status(s, t) {
            Ok(frame) => self.on_detection_frame(frame).await,
            Err(_) => Ok(()), // counted by the validator
        }
    }

    async fn on_detection_frame(&mut self, frame: DetFrame) -> Result<(), RunError> {
        self.summary.detection_frames += 1;
        let receipt = frame.t_receipt_unix_s;
        self.feed(Event::Detections(&frame), Some((&frame, receipt))).await
    }

    // ---- the core -----------------------------------------------------------------------

    async fn feed(&mut self, event: Event<'_>, frame: Option<(&DetFrame, f64)>) -> Result<(), RunError> {
        let now_us = self.clock.now_us();
        self.feed_at(now_us, event, frame).await
    }

    /// Hands one event to the core and carries out its actions; `frame` is the detection
    /// frame the event carries (for its record and the latency).
    async fn feed_at(&mut self, now_us: u64, event: Event<'_>, frame: Option<(&DetFrame, f64)>) -> Result<(), RunError> {
        let actions = self.core.handle(now_us, event);
        for a in actions.iter() {
            match a {
                Action::Setpoint { out, cmd, box_triggered } => {
                    let sent = self.send_setpoint(out, cmd).await?;
                    if let (true, true, Some((_, t_rx))) = (sent, box_triggered, frame) {
                        let us = ((self.clock.now_s() - t_rx) * 1e6).clamp(0.0, u32::MAX as f64) as u32;
                        self.summary.latency.record(us);
                    }
                }
                Action::RequestMode(goal) => self.request_mode(goal).await?,
                Action::RequestStreams => self.request_streams().await?,
                Action::RequestHome => self.request_home().await?,
                Action::Status(s) => self.say(&s.to_string(), s.is_warning()).await?,
                Action::Notice(n) => self.say(&n.to_string(), n.is_warning()).await?,
                Action::RecordDetection { offered } => {
                    if let Some((f, _)) = frame {
                        let i = &self.cfg.camera.intrinsics;
                        for m in self.records.detection(f, offered, i.width_px as f64, i.height_px as f64) {
                            self.record_only(&m);
                        }
                    }
                }
                Action::RecordEstimate { t_us, est, nis, code } => {
                    for m in self.records.estimate(t_us, &est, nis, code) {
                        self.record_only(&m);
                    }
                }
                Action::RecordReset => {
                    let marker = self.records.reset(self.clock.now_us());
                    self.record_only(&marker);
                }
            }
        }
        Ok(())
    }

    // ---- outbound -----------------------------------------------------------------------

    /// Encodes and sends one setpoint; returns whether it went out on the link.
    async fn send_setpoint(&mut self, out: SetpointOut, cmd: Command) -> Result<bool, RunError> {
        let Some(target) = self.link.tx.target() else { return Ok(false) };
        let boot_ms = self.clock.boot_ms();
        let msg = match out {
            SetpointOut::Velocity(sp) => messages::velocity_setpoint(target, boot_ms, &sp),
            SetpointOut::BodyRate { w_b_radps, thrust } => messages::body_rate_setpoint(target, boot_ms, &w_b_radps, thrust),
            SetpointOut::Level { yaw_rad, thrust } => {
                messages::attitude_setpoint(target, boot_ms, &crate::flight::level_attitude(yaw_rad), thrust)
            }
        };
        let Ok(msg) = msg else {
            self.summary.non_finite_setpoints += 1;
            return Ok(false);
        };
        if self.cfg.runtime.dry_run {
            self.summary.setpoints_dry_run += 1;
            self.record_only(&msg);
            return Ok(false);
        }
        let sent = self.send(&msg).await?;
        match (sent, cmd) {
            (true, Command::ProofOfLife) => self.summary.proof_of_life_sent += 1,
            (true, _) => self.summary.setpoints_sent += 1,
            _ => {}
        }
        Ok(sent)
    }

    async fn request_mode(&mut self, goal: ModeGoal) -> Result<(), RunError> {
        let (Some(target), Some(autopilot)) = (self.link.tx.target(), self.core.autopilot()) else { return Ok(()) };
        let req = match goal {
            ModeGoal::Guided => ModeRequest::Commandable,
            ModeGoal::Land => ModeRequest::Land,
            ModeGoal::Return => ModeRequest::Rtl,
        };
        let msg = messages::set_mode(target, autopilot, req);
        tracing::info!(?goal, dry_run = self.cfg.runtime.dry_run, "mode request");
        if self.cfg.runtime.dry_run {
            self.summary.mode_requests_dry_run += 1;
            self.record_only(&msg);
            return Ok(());
        }
        if self.send(&msg).await? {
            self.summary.mode_requests_sent += 1;
        }
        Ok(())
    }

    async fn request_streams(&mut self) -> Result<(), RunError> {
        let Some(target) = self.link.tx.target() else { return Ok(()) };
        let hz = self.cfg.link.telemetry_rate_hz;
        let rates = StreamRates { attitude_hz: hz, position_hz: hz };
        for m in crate::link::vehicle::stream_request_messages(target, &rates) {
            self.send_or_record(&m).await?;
        }
        Ok(())
    }

    async fn request_home(&mut self) -> Result<(), RunError> {
        let Some(target) = self.link.tx.target() else { return Ok(()) };
        self.send_or_record(&messages::request_message(target, HOME_POSITION_DATA::ID)).await
    }

    /// A request to the autopilot: sent and recorded, or in a dry run (which sends nothing
    /// but heartbeats) only recorded.
    async fn send_or_record(&mut self, msg: &MavMessage) -> Result<(), RunError> {
        if self.cfg.runtime.dry_run {
            self.record_only(msg);
            return Ok(());
        }
        self.send(msg).await.map(|_| ())
    }

    async fn say(&mut self, text: &str, warning: bool) -> Result<(), RunError> {
        let severity = if warning {
            tracing::warn!("{text}");
            apm::MavSeverity::MAV_SEVERITY_WARNING
        } else {
            tracing::info!("{text}");
            apm::MavSeverity::MAV_SEVERITY_INFO
        };
        let msg = messages::statustext(severity, text);
        if self.cfg.runtime.dry_run {
            self.record_only(&msg);
            return Ok(());
        }
        if self.link.is_down() {
            if self.held.len() >= HELD_NOTICES {
                self.held.pop_front();
            }
            self.held.push_back((text.to_owned(), warning));
            return Ok(());
        }
        self.send(&msg).await.map(|_| ())
    }

    /// The heartbeat, and a TIMESYNC request with it (its reply maps the autopilot's boot
    /// clock onto ours; `link::vehicle::BootClock`).
    async fn send_heartbeat(&mut self) -> Result<(), RunError> {
        if self.send(&messages::heartbeat()).await? {
            self.summary.heartbeats_sent += 1;
        }
        if self.link.tx.target().is_some() {
            self.send_or_record(&messages::timesync_request(self.clock.now_us())).await?;
        }
        Ok(())
    }

    /// Sends one frame and records it; `Ok(false)` if it did not go out: nobody to send to
    /// yet, a write timeout (transient, counted), the link down (counted by the link), or a
    /// failure that leaves the link unusable (then it is reopened: `fail_link`).
    async fn send(&mut self, msg: &MavMessage) -> Result<bool, RunError> {
        match self.link.tx.send(msg).await {
            Ok(sent) => {
                self.record_frame(self.clock.now_us(), sent.frame.bytes());
                Ok(true)
            }
            Err(LinkError::Down) => Ok(false),
            Err(e) if e.is_transient() => {
                self.summary.send_transient_errors += 1;
                Ok(false)
            }
            Err(e) => {
                self.fail_link(e);
                Ok(false)
            }
        }
    }

    /// A frame that goes to the tlog only (our records; what a dry run would have sent).
    fn record_only(&mut self, msg: &MavMessage) {
        let system = self.link.tx.system_id();
        let now_us = self.clock.now_us();
        let Some(w) = &mut self.tlog else { return };
        let r = w.write_record(now_us, system, msg).map(|_| ());
        self.tlog_result(r);
    }

    fn record_frame(&mut self, t_us: u64, bytes: &[u8]) {
        let Some(w) = &mut self.tlog else { return };
        let r = w.write_frame(t_us, bytes);
        self.tlog_result(r);
    }

    /// A rejected frame: recorded at `[tlog] foreign_per_s` per source.
    fn record_foreign(&mut self, t_us: u64, bytes: &[u8]) {
        let Some(w) = &mut self.tlog else { return };
        let r = w.write_foreign(t_us, bytes).map(|_| ());
        self.tlog_result(r);
    }

    /// While no autopilot is heard, says so every `WAITING_LOG_S` (the log only: there is
    /// nobody to send a STATUSTEXT to).
    fn say_waiting(&mut self) {
        if self.core.phase() != Phase::WaitingForLink {
            self.waiting_since = None;
            return;
        }
        let now = self.clock.now_s();
        let since = *self.waiting_since.get_or_insert(now);
        let due = self.waiting_logged.is_none_or(|t| now - t >= WAITING_LOG_S);
        if due && now - since >= 1.0 {
            self.waiting_logged = Some(now);
            tracing::info!("waiting for a HEARTBEAT on {} ({:.0} s)", self.cfg.link.url, now - since);
        }
    }

    /// The counters that changed since they were last recorded (drops per reason, link
    /// garbage and CRC failures), as `NAMED_VALUE_INT` records.
    fn record_counters(&mut self) {
        if self.tlog.is_none() {
            return;
        }
        let parser = self.link.rx.counters().parser;
        let now = counter_values(&self.detections.counters().frames_dropped, parser.garbage_bytes, parser.crc_errors);
        for i in 0..now.len() {
            if now[i] != self.counters_written[i] {
                self.counters_written[i] = now[i];
                let m = self.records.counter(self.clock.now_us(), i, now[i]);
                self.record_only(&m);
            }
        }
    }

    /// The 1 Hz flush, and a STATUSTEXT when logging degrades, stops or resumes.
    async fn tlog_tick(&mut self) -> Result<(), RunError> {
        self.record_counters();
        let Some(w) = &mut self.tlog else { return Ok(()) };
        let r = w.tick();
        let notice = w.poll_health();
        self.tlog_result(r);
        match notice {
            Some(n) => self.say(&n.to_string(), n.is_warning()).await,
            None => Ok(()),
        }
    }

    fn tlog_result(&mut self, r: Result<(), TlogError>) {
        if let Err(e) = r {
            if self.summary.tlog_errors == 0 {
                tracing::warn!("tlog write failed (control goes on; further failures are only counted): {e}");
            }
            self.summary.tlog_errors += 1;
        }
    }
}

/// Creates the tlog, refusing an existing file with an error that says so.
fn create_tlog(path: &PathBuf, cfg: &crate::runtime::config::TlogConfig) -> Result<TlogWriter, RunError> {
    TlogWriter::create_with(path, cfg.writer_options()).map_err(|e| match e {
        TlogError::Io { path, source } if source.kind() == std::io::ErrorKind::AlreadyExists => RunError::TlogExists(path),
        e => RunError::Tlog(e),
    })
}

/// `123us`, or `-` when there is no value.
fn us(v: Option<u32>) -> String {
    v.map_or("-".to_owned(), |v| format!("{v}us"))
}

/// A compact one-line rendering of the summary for the log.
struct SummaryLine<'a>(&'a Summary);

impl std::fmt::Debug for SummaryLine<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = self.0;
        write!(
            f,
            "in={} out={} setpoints={} proof_of_life={} dry={} modes={} hb={} rejected(sign={} foreign={} undecodable={}) \
             link(garbage_bytes={} crc={}) det(datagrams={} dropped={} fused={} rejected={}) \
             link(failures={} reopens={} other_address={} peer_moves={}) tlog(records={} errors={} lost={} foreign_skipped={}) \
             latency(n={} p50={} p99={} max={})",
            s.frames_in,
            s.frames_out,
            s.setpoints_sent,
            s.proof_of_life_sent,
            s.setpoints_dry_run,
            s.mode_requests_sent,
            s.heartbeats_sent,
            s.rejected_signing,
            s.rejected_foreign,
            s.undecodable,
            s.link_garbage_bytes,
            s.link_crc_errors,
            s.detection_datagrams,
            s.detection_dropped,
            s.boxes_fused,
            s.boxes_rejected,
            s.link_failures,
            s.link_reopens,
            s.rejected_other_address,
            s.link_peer_moves,
            s.records,
            s.tlog_errors,
            s.tlog_lost,
            s.tlog_foreign_skipped,
            s.latency.count(),
            us(s.latency.quantile_us(0.5)),
            us(s.latency.quantile_us(0.99)),
            us(s.latency.max_us()),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_quantiles_are_nearest_rank() {
        let mut l = Latency::default();
        assert_eq!(l.quantile_us(0.5), None);
        for us in 1..=100 {
            l.record(us);
        }
        assert_eq!((l.quantile_us(0.5), l.quantile_us(0.99), l.quantile_us(1.0)), (Some(50), Some(99), Some(100)));
        l.record(1_000_000);
        assert_eq!((l.count(), l.max_us(), l.quantile_us(1.0)), (101, Some(1_000_000), Some(Latency::MAX_US)));
    }
}
