//! The live loop: one tokio task that moves data between the autopilot link, the detection
//! source, the supervisor, the estimator/controller and the tlog.
//!
//! Owns: the select loop, the tick (control rate, `MissedTickBehavior::Skip`), the heartbeat
//! (1 Hz, which also flushes the tlog), the conversion of supervisor actions into MAVLink
//! frames, and the counters in `Summary`. The link is `link::connection` (transport, inbound
//! policy: only our autopilot, signing), the detections are `detection` (UDP source or the
//! camera's CAMERA_TRACKING_IMAGE_STATUS through the same `Validator`), the flight record is
//! `tlog::TlogWriter` with `tlog::records`. Must never: decide when to command (the
//! supervisor does), compute a setpoint other than through the controller and the envelope
//! (the latched proof of life is the exact zero), or send a non-finite number.
//!
//! Time: data (telemetry receipt, capture times, estimator steps, tlog) is on the companion
//! wall clock, `link::connection::unix_now_s()`, the clock of the detector's `t` and of io's
//! receipt stamps. The supervisor's timers run on a monotonic clock (seconds since start), so
//! a wall-clock step can neither freeze the link timeout nor fire it early.
//!
//! Estimation between boxes: the filter proper steps only at box capture times (in order);
//! a "shadow" copy of it is advanced to every setpoint's send time (prediction plus the
//! camera position), and re-cloned from the filter after each box. The controller always acts
//! on the shadow, i.e. on the estimate at the time the setpoint is sent.

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use tokio::time::MissedTickBehavior;

use super::config::{CommandMode, RunConfig};
use super::supervisor::{Action, Actions, Command, Engagement, Event, ModeGoal, Phase, Status, Supervisor, VehicleMode};
use crate::config::ConfigError;
use crate::controller::body_rate::{BodyRateLoop, ThrustSemantics};
use crate::controller::{Envelope, Ibvs, Setpoint};
use crate::detection::select::Selector;
use crate::detection::udp::UdpSource;
use crate::detection::{DetectionCounters, DetectionSource, Frame as DetFrame, Validator};
use crate::estimator::{Fusion, TargetEstimator};
use crate::geometry::VehicleState;
use crate::link::connection::{self, unix_now_s, unix_now_us, unix_us_to_s, LinkError, LinkRx, LinkTx, Verdict};
use crate::link::dialect::{self as apm, MavMessage, CAMERA_TRACKING_IMAGE_STATUS_DATA};
use crate::link::flavour::{Autopilot, ModeRequest};
use crate::link::messages::{self, Target};
use crate::link::vehicle::{StreamRates, VehicleConfig, VehicleTracker};
use crate::tlog::records::{FusionCode, Recorder};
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
    /// Setpoints replaced by the hold because tracking had no estimate or pose.
    pub track_fell_back_to_hold: u64,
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
    /// Frames in which a box was selected (each has a CAMERA_TRACKING_IMAGE_STATUS record).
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
    let link_addr = live.tx.local_addr();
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
    /// The next datagram: `Some(frame)` if it validated. Cancel-safe; never completes for
    /// the camera source.
    async fn recv(&mut self) -> std::io::Result<Option<DetFrame>> {
        match self {
            Detections::Udp(s) => s.recv_one().await,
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

struct Live {
    cfg: RunConfig,
    /// The supervisor's monotonic clock starts here.
    t0: Instant,
    rx: LinkRx,
    tx: LinkTx,
    detections: Detections,
    tlog: Option<TlogWriter>,
    records: Recorder,
    sup: Supervisor,
    tracker: VehicleTracker,
    estimator: TargetEstimator,
    shadow: Option<TargetEstimator>,
    ibvs: Ibvs,
    envelope: Envelope,
    /// Built once the flavour (hence the thrust semantics) is known.
    body_rate: Option<BodyRateLoop>,
    selector: Selector,
    autopilot: Option<Autopilot>,
    warned_unsupported: bool,
    stream_requests_left: u8,
    last_command_unix_s: Option<f64>,
    summary: Summary,
}

impl Live {
    async fn open(cfg: RunConfig) -> Result<Live, RunError> {
        let estimator = TargetEstimator::new(cfg.estimator, cfg.camera.intrinsics, cfg.camera.mount.mount())?;
        let ibvs = Ibvs::new(cfg.controller)?;
        let envelope = Envelope::new(cfg.envelope)?;
        let (rx, tx) = connection::open(&cfg.link, &cfg.autopilot, &cfg.security).await?;
        let detections = match cfg.detection.source {
            DetectionSource::Udp => Detections::Udp(
                UdpSource::bind(cfg.detection.clone(), &cfg.camera.intrinsics)
                    .await
                    .map_err(|source| RunError::Detection { addr: cfg.detection.bind.clone(), source })?,
            ),
            DetectionSource::Camera => Detections::Camera(Validator::new(cfg.detection.clone(), &cfg.camera.intrinsics)),
        };
        let start_us = unix_now_us();
        let tlog_path = cfg.tlog.resolve(start_us as f64 * 1e-6);
        let tlog = tlog_path.as_ref().map(create_tlog).transpose()?;
        let forced = cfg.autopilot.forced();
        let mut live = Live {
            sup: Supervisor::new(cfg.runtime),
            tracker: VehicleTracker::new(VehicleConfig::default()).with_autopilot_override(forced),
            t0: Instant::now(),
            rx,
            tx,
            detections,
            tlog,
            records: Recorder::new(start_us),
            estimator,
            shadow: None,
            ibvs,
            envelope,
            body_rate: None,
            selector: Selector::new(cfg.estimator.nis_gate_box),
            autopilot: None,
            warned_unsupported: false,
            stream_requests_left: 3,
            last_command_unix_s: None,
            summary: Summary { tlog_path, ..Summary::default() },
            cfg,
        };
        if let Some(a) = forced {
            live.set_autopilot(a)?;
        }
        Ok(live)
    }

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
        tracing::info!(link = %self.cfg.link.url, dry_run = self.cfg.runtime.dry_run,
            tlog = ?self.summary.tlog_path, "boxtrack run started");
        loop {
            tokio::select! {
                biased;
                _ = &mut shutdown => break,
                v = self.rx.recv_verdict() => self.on_verdict(v?).await?,
                f = self.detections.recv() => match f {
                    Ok(Some(frame)) => self.on_detection_frame(frame).await?,
                    Ok(None) => {}
                    Err(e) => tracing::warn!("detection socket: {e}"),
                },
                _ = tick.tick() => self.on_tick().await?,
                _ = heartbeat.tick() => {
                    self.send_heartbeat().await?;
                    self.tlog_tick();
                }
            }
        }
        let now = self.mono_s();
        let actions = self.sup.handle(now, Event::Shutdown);
        self.perform(actions, None).await?;
        self.finish()
    }

    fn mono_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn boot_ms(&self) -> u32 {
        self.t0.elapsed().as_millis() as u32
    }

    fn finish(mut self) -> Result<Summary, RunError> {
        if let Some(w) = self.tlog.take() {
            self.summary.records = w.finish()?.records;
        }
        let rx = self.rx.counters();
        let s = &mut self.summary;
        s.frames_in = rx.inbound.accepted
            + rx.inbound.unsigned_rejected
            + rx.inbound.bad_signature
            + rx.inbound.undecodable
            + rx.inbound.other_system
            + rx.inbound.before_autopilot;
        s.frames_out = self.tx.counters().frames;
        s.rejected_signing = rx.inbound.unsigned_rejected + rx.inbound.bad_signature;
        s.rejected_foreign += rx.inbound.other_system + rx.inbound.before_autopilot;
        s.undecodable = rx.inbound.undecodable;
        s.link_garbage_bytes = rx.parser.garbage_bytes;
        s.link_crc_errors = rx.parser.crc_errors;
        let d = self.detections.counters();
        s.detection_dropped = d.total_frames_dropped();
        s.detection_datagrams = d.frames_ok + s.detection_dropped;
        s.final_phase = Some(self.sup.phase());
        s.final_engagement = Some(self.sup.engagement());
        tracing::info!(summary = ?SummaryLine(s), "boxtrack run stopped");
        Ok(self.summary)
    }

    // ---- inbound ------------------------------------------------------------------------

    async fn on_verdict(&mut self, v: Verdict) -> Result<(), RunError> {
        self.record_frame(v.t_unix_us, v.frame.bytes());
        // Rejections are counted by the inbound filter (read in `finish`).
        let Ok(a) = v.outcome else { return Ok(()) };
        let t = unix_us_to_s(v.t_unix_us);
        match &a.msg {
            MavMessage::CAMERA_TRACKING_IMAGE_STATUS(s) if self.is_our_camera(a.header.component_id) => {
                self.on_camera_status(s, t).await
            }
            msg if a.from_autopilot => {
                self.tracker.handle(t, msg);
                match msg {
                    MavMessage::HEARTBEAT(h) => self.on_autopilot_heartbeat(h.custom_mode).await,
                    _ => Ok(()),
                }
            }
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

    async fn on_autopilot_heartbeat(&mut self, custom_mode: u32) -> Result<(), RunError> {
        let Some(autopilot) = self.tracker.heartbeat().and_then(|h| h.autopilot) else {
            if !self.warned_unsupported {
                self.warned_unsupported = true;
                tracing::warn!("the autopilot is neither PX4 nor ArduPilot: set [autopilot] flavour; not commanding");
            }
            return Ok(());
        };
        if self.autopilot != Some(autopilot) {
            self.set_autopilot(autopilot)?;
        }
        let armed = self.tracker.armed();
        let now = self.mono_s();
        let actions = self.sup.handle(now, Event::Heartbeat { mode: vehicle_mode(autopilot, custom_mode), armed });
        self.perform(actions, None).await
    }

    /// The flavour is known: it fixes the mode encoding and the body-rate thrust semantics.
    fn set_autopilot(&mut self, autopilot: Autopilot) -> Result<(), RunError> {
        tracing::info!(?autopilot, system = ?self.tx.target().map(|t| t.system), "autopilot");
        self.autopilot = Some(autopilot);
        self.body_rate = Some(BodyRateLoop::new(self.cfg.body_rate, self.thrust_semantics())?);
        Ok(())
    }

    /// The configured thrust semantics, else the flavour's (PX4 normalised, ArduPilot climb rate).
    fn thrust_semantics(&self) -> ThrustSemantics {
        self.cfg.body_rate.thrust.unwrap_or(match self.autopilot {
            Some(Autopilot::ArduPilot) => ThrustSemantics::ClimbRate,
            _ => ThrustSemantics::Normalised,
        })
    }

    async fn on_detection_frame(&mut self, frame: DetFrame) -> Result<(), RunError> {
        self.summary.detection_frames += 1;
        let t = frame.t_capture_unix_s;
        let pose = self.tracker.state_at(t);
        let selected = match (&pose, frame.boxes.is_empty()) {
            (Some(pose), false) => {
                let est = &self.estimator;
                if est.estimate().is_some() {
                    self.selector.select_gated(&frame, |b| est.box_nis(t, pose, b))
                } else {
                    self.selector.select_initial(&frame)
                }
            }
            _ => None,
        };
        let i = &self.cfg.camera.intrinsics;
        let (w, h) = (i.width_px as f64, i.height_px as f64);
        for m in self.records.detection(&frame, selected.map(|s| s.index), w, h) {
            self.record_only(&m);
        }
        let (Some(sel), Some(pose)) = (selected, pose) else {
            if pose.is_none() && !frame.boxes.is_empty() {
                self.summary.detection_no_pose += 1;
            }
            return Ok(());
        };
        self.summary.detection_selected += 1;
        let bbox = frame.boxes[sel.index].bbox;
        let (fused, code, nis) = match self.estimator.step(t, &pose, Some(&bbox)) {
            Ok(r) => match r.fusion {
                Fusion::Fused { nis } => (true, FusionCode::Fused, Some(nis)),
                Fusion::Initialised { .. } => (true, FusionCode::Initialised, None),
                Fusion::BoxRejected { nis } => (false, FusionCode::RejectedNis, Some(nis)),
                Fusion::Reset { .. } => (false, FusionCode::Reset, None),
                Fusion::Waiting | Fusion::CameraOnly => (false, FusionCode::Predicted, None),
            },
            Err(_) => (false, FusionCode::Error, None),
        };
        if let Some(est) = self.estimator.estimate() {
            self.summary.estimates_recorded += 1;
            for m in self.records.estimate((t * 1e6).round() as u64, &est, nis, code) {
                self.record_only(&m);
            }
        }
        if code == FusionCode::Reset {
            let actions = self.sup.handle(self.mono_s(), Event::EstimatorLost);
            self.perform(actions, None).await?;
        }
        if !fused {
            self.summary.boxes_rejected += 1;
            return Ok(());
        }
        self.summary.boxes_fused += 1;
        self.shadow = Some(self.estimator.clone());
        let actions = self.sup.handle(self.mono_s(), Event::Detection);
        self.perform(actions, Some(frame.t_receipt_unix_s)).await
    }

    // ---- the tick and actions -----------------------------------------------------------

    async fn on_tick(&mut self) -> Result<(), RunError> {
        let actions = self.sup.handle(self.mono_s(), Event::Tick);
        self.perform(actions, None).await
    }

    /// Carries out the supervisor's actions; `box_receipt_unix_s` is set when a box
    /// triggered them (for the latency).
    async fn perform(&mut self, actions: Actions, box_receipt_unix_s: Option<f64>) -> Result<(), RunError> {
        for a in actions.iter() {
            match a {
                Action::SendSetpoint(cmd) => {
                    let sent = self.send_setpoint(cmd).await?;
                    if let (true, Some(t_rx)) = (sent, box_receipt_unix_s) {
                        let us = ((unix_now_s() - t_rx) * 1e6).clamp(0.0, u32::MAX as f64) as u32;
                        self.summary.latency.record(us);
                    }
                }
                Action::RequestMode(goal) => self.request_mode(goal).await?,
                Action::Status(s) => self.status(s).await?,
                Action::ResetEstimator => {
                    // Recorded so a replay resets at the same point of the stream.
                    let marker = self.records.reset(unix_now_us());
                    self.record_only(&marker);
                    self.estimator.reset();
                    self.selector.reset();
                    self.shadow = None;
                }
            }
        }
        Ok(())
    }

    /// The vehicle now (interpolated or briefly extrapolated), else the newest.
    fn vehicle_now(&self, now: f64) -> Option<VehicleState> {
        self.tracker.state_at(now).or_else(|| self.tracker.latest().map(|(_, s)| s))
    }

    /// The tracking setpoint from the shadow estimate advanced to `now`.
    fn track_setpoint(&mut self, now: f64, vehicle: &VehicleState) -> Option<Setpoint> {
        let shadow = self.shadow.as_mut()?;
        shadow.step(now, vehicle, None).ok()?;
        let est = shadow.estimate()?;
        let out = self.ibvs.command(&est, vehicle);
        out.setpoint.is_finite().then_some(out.setpoint)
    }

    /// Computes and sends one setpoint; returns whether it went out on the link.
    async fn send_setpoint(&mut self, cmd: Command) -> Result<bool, RunError> {
        let Some(target) = self.tx.target() else { return Ok(false) };
        let now = unix_now_s();
        let dt = self.last_command_unix_s.map_or(1.0 / self.cfg.runtime.control_rate_hz, |t| (now - t).max(0.0));
        self.last_command_unix_s = Some(now);
        let vehicle = self.vehicle_now(now);
        let sp = match (cmd, &vehicle) {
            (Command::ProofOfLife, _) => Setpoint::HOLD,
            (_, None) => {
                // No pose yet: a plain zero-velocity hold is all that can be said.
                self.summary.track_fell_back_to_hold += u64::from(cmd == Command::Track);
                Setpoint::HOLD
            }
            (_, Some(v)) => self.limited_setpoint(cmd, now, v, dt),
        };
        let msg = self.setpoint_message(target, &sp, vehicle.as_ref(), dt);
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

    /// Track or hold through the envelope; a non-finite result becomes the hold (counted).
    fn limited_setpoint(&mut self, cmd: Command, now: f64, vehicle: &VehicleState, dt: f64) -> Setpoint {
        let home = Vector3::zeros();
        let wanted = match cmd {
            Command::Track => self.track_setpoint(now, vehicle),
            Command::Hold | Command::ProofOfLife => None,
        };
        if cmd == Command::Track && wanted.is_none() {
            self.summary.track_fell_back_to_hold += 1;
        }
        let limited = match wanted {
            Some(sp) => self.envelope.limit(sp, vehicle, home, dt),
            None => self.envelope.hold(vehicle, home, dt),
        };
        if limited.setpoint.is_finite() {
            limited.setpoint
        } else {
            self.summary.non_finite_setpoints += 1;
            Setpoint::HOLD
        }
    }

    fn setpoint_message(
        &mut self,
        target: Target,
        sp: &Setpoint,
        vehicle: Option<&VehicleState>,
        dt: f64,
    ) -> Result<MavMessage, messages::NonFinite> {
        let boot_ms = self.boot_ms();
        let hover_thrust = match self.thrust_semantics() {
            ThrustSemantics::ClimbRate => 0.5,
            ThrustSemantics::Normalised => self.cfg.body_rate.hover_thrust,
        };
        match (self.cfg.runtime.mode, vehicle, self.body_rate.as_mut()) {
            (CommandMode::BodyRate, Some(v), Some(loop_)) => {
                let out = loop_.command(sp, v, dt);
                messages::body_rate_setpoint(target, boot_ms, &out.w_b_radps, out.thrust)
            }
            // Without attitude there is no rate loop: ask for level, altitude-holding.
            (CommandMode::BodyRate, _, _) => messages::body_rate_setpoint(target, boot_ms, &Vector3::zeros(), hover_thrust),
            (CommandMode::Velocity, _, _) => messages::velocity_setpoint(target, boot_ms, sp),
        }
    }

    async fn request_mode(&mut self, goal: ModeGoal) -> Result<(), RunError> {
        let (Some(target), Some(autopilot)) = (self.tx.target(), self.autopilot) else { return Ok(()) };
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

    async fn status(&mut self, s: Status) -> Result<(), RunError> {
        if matches!(s, Status::Engaged | Status::Rearmed) {
            // A handover: the first setpoints slew from the vehicle's own velocity and yaw.
            self.envelope.reset();
            if let Some(b) = &mut self.body_rate {
                b.reset();
            }
        }
        let text = s.to_string();
        let severity = if s.is_warning() {
            tracing::warn!("{text}");
            apm::MavSeverity::MAV_SEVERITY_WARNING
        } else {
            tracing::info!("{text}");
            apm::MavSeverity::MAV_SEVERITY_INFO
        };
        let msg = messages::statustext(severity, &text);
        if self.cfg.runtime.dry_run {
            self.record_only(&msg);
            return Ok(());
        }
        self.send(&msg).await.map(|_| ())
    }

    async fn send_heartbeat(&mut self) -> Result<(), RunError> {
        if self.send(&messages::heartbeat()).await? {
            self.summary.heartbeats_sent += 1;
        }
        // Stream requests with the first heartbeats after the autopilot is known (a few
        // times: they are cheap and a lost COMMAND_LONG would leave us without telemetry).
        let hz = self.cfg.link.telemetry_rate_hz;
        if let Some(target) = self.tx.target() {
            if self.stream_requests_left > 0 && hz > 0.0 && !self.cfg.runtime.dry_run {
                self.stream_requests_left -= 1;
                let rates = StreamRates { attitude_hz: hz, position_hz: hz };
                for m in crate::link::vehicle::stream_request_messages(target, &rates) {
                    self.send(&m).await?;
                }
            }
        }
        Ok(())
    }

    // ---- outbound -----------------------------------------------------------------------

    /// Sends one frame and records it; `Ok(false)` if the link had nobody to send to yet
    /// (transient, counted). Other link errors end the run.
    async fn send(&mut self, msg: &MavMessage) -> Result<bool, RunError> {
        match self.tx.send(msg).await {
            Ok(sent) => {
                self.record_frame(sent.t_unix_us, sent.frame.bytes());
                Ok(true)
            }
            Err(e) if e.is_transient() => {
                self.summary.send_transient_errors += 1;
                Ok(false)
            }
            Err(e) => Err(e.into()),
        }
    }

    /// A frame that goes to the tlog only (our records; what a dry run would have sent).
    fn record_only(&mut self, msg: &MavMessage) {
        let system = self.tx.system_id();
        let Some(w) = &mut self.tlog else { return };
        let r = w.write_record(unix_now_us(), system, msg).map(|_| ());
        self.tlog_result(r);
    }

    fn record_frame(&mut self, t_unix_us: u64, bytes: &[u8]) {
        let Some(w) = &mut self.tlog else { return };
        let r = w.write_frame(t_unix_us, bytes);
        self.tlog_result(r);
    }

    fn tlog_tick(&mut self) {
        let Some(w) = &mut self.tlog else { return };
        let r = w.tick();
        self.tlog_result(r);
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
fn create_tlog(path: &PathBuf) -> Result<TlogWriter, RunError> {
    TlogWriter::create(path).map_err(|e| match e {
        TlogError::Io { path, source } if source.kind() == std::io::ErrorKind::AlreadyExists => RunError::TlogExists(path),
        e => RunError::Tlog(e),
    })
}

fn vehicle_mode(autopilot: Autopilot, custom_mode: u32) -> VehicleMode {
    if autopilot.is_commandable(custom_mode) {
        VehicleMode::Guided
    } else if custom_mode == autopilot.custom_mode_for(ModeRequest::Land) {
        VehicleMode::Land
    } else if custom_mode == autopilot.custom_mode_for(ModeRequest::Rtl) {
        VehicleMode::Return
    } else {
        VehicleMode::Other(custom_mode)
    }
}

/// A compact one-line rendering of the summary for the log.
struct SummaryLine<'a>(&'a Summary);

impl std::fmt::Debug for SummaryLine<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = self.0;
        write!(
            f,
            "in={} out={} setpoints={} proof_of_life={} dry={} modes={} hb={} rejected(sign={} foreign={} undecodable={}) \
             det(datagrams={} dropped={} fused={} rejected={}) tlog(records={} errors={}) latency(n={} p50={:?}us p99={:?}us max={:?}us)",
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
            s.detection_datagrams,
            s.detection_dropped,
            s.boxes_fused,
            s.boxes_rejected,
            s.records,
            s.tlog_errors,
            s.latency.count(),
            s.latency.quantile_us(0.5),
            s.latency.quantile_us(0.99),
            s.latency.max_us(),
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
