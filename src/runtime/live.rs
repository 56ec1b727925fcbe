//! The live loop: one tokio task that moves data between the autopilot link, the detection
//! source, the supervisor, the estimator/controller and the tlog.
//!
//! Owns: the sockets, the clock, the tick (control rate, `MissedTickBehavior::Skip`), the
//! heartbeat (1 Hz), the conversion of supervisor actions into MAVLink frames, the inbound
//! policy (signing, which system is ours) and the counters in `Summary`. Must never: decide
//! when to command (the supervisor does), compute a setpoint other than through the
//! controller and the envelope, or send a non-finite number.
//!
//! Time: one clock, monotonic, expressed as UNIX seconds (`Clock`), so that capture times
//! from the detector, the pose history and the supervisor agree.
//!
//! Estimation between boxes: the filter proper steps only at box capture times (in order);
//! a "shadow" copy of it is advanced to every control tick (prediction plus the camera
//! position), and re-cloned from the filter after each box. The controller always acts on
//! the shadow, i.e. on the estimate at the time the setpoint is sent.

use std::future::Future;
use std::net::SocketAddr;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message, SigningConfig, SigningData};
use nalgebra::Vector3;
use tokio::net::UdpSocket;
use tokio::time::MissedTickBehavior;

use super::config::{CommandMode, DetectionSource, RunConfig};
use super::record::Recorder;
use super::supervisor::{Action, Command, Engagement, Event, ModeGoal, Phase, Status, Supervisor, VehicleMode};
use super::transport::{Transport, TransportError};
use crate::detection::select::{Selector, SelectorConfig};
use crate::detection::{DetectionConfig as IoDetectionConfig, Frame as DetFrame, Validator};
use crate::tlog::records::{FusionCode, Recorder as RecordEncoder};
use crate::config::ConfigError;
use crate::controller::body_rate::{BodyRateLoop, ThrustSemantics};
use crate::controller::{Envelope, Ibvs, Setpoint};
use crate::estimator::{EstimatorConfig, Fusion, TargetEstimator};
use crate::geometry::{CameraMount, VehicleState};
use crate::link::dialect::{self as apm, MavMessage};
use crate::link::flavour::{Autopilot, ModeRequest};
use crate::link::frame::RawFrame;
use crate::link::messages::{self, Target, OUR_COMPONENT_ID};
use crate::link::vehicle::{StreamRates, VehicleConfig, VehicleTracker};

use super::config::FlavourChoice;

/// Why `run` could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Link(#[from] TransportError),
    #[error("detection socket {addr}: {source}")]
    Detection { addr: String, source: std::io::Error },
    #[error("tlog {path}: {source}")]
    Tlog { path: String, source: std::io::Error },
    #[error("link I/O: {0}")]
    LinkIo(std::io::Error),
}

/// Counters of a run, returned when it ends (and logged).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    pub frames_in: u64,
    pub frames_out: u64,
    pub heartbeats_sent: u64,
    pub setpoints_sent: u64,
    /// Setpoints computed but not sent (`--dry-run`); they are in the tlog.
    pub setpoints_dry_run: u64,
    pub mode_requests_sent: u64,
    pub mode_requests_dry_run: u64,
    /// Setpoints replaced by the hold because tracking had no estimate or pose.
    pub track_fell_back_to_hold: u64,
    /// Setpoints that came out non-finite (replaced by the hold; should stay 0).
    pub non_finite_setpoints: u64,
    /// Frames dropped for signing (unsigned when required, or a bad signature).
    pub rejected_signing: u64,
    /// Frames from systems/components that are not our autopilot (or camera).
    pub rejected_foreign: u64,
    /// Frames that failed to decode.
    pub undecodable: u64,
    /// Link bytes thrown away by the frame parser (garbage, CRC, unknown ids).
    pub link_garbage_bytes: u64,
    pub link_crc_errors: u64,
    pub detection_datagrams: u64,
    pub detection_dropped: u64,
    /// Frames with boxes but no pose at their capture time.
    pub detection_no_pose: u64,
    pub boxes_fused: u64,
    pub boxes_rejected: u64,
    pub records: u64,
    /// Detection received → setpoint sent (µs), for the setpoints a box triggered.
    pub latency_us: Vec<u32>,
    pub final_phase: Option<Phase>,
    pub final_engagement: Option<Engagement>,
}

impl Summary {
    /// The `q`-quantile of the detection → setpoint latency (µs).
    pub fn latency_quantile_us(&self, q: f64) -> Option<u32> {
        if self.latency_us.is_empty() {
            return None;
        }
        let mut v = self.latency_us.clone();
        v.sort_unstable();
        let i = ((v.len() as f64 - 1.0) * q).round() as usize;
        Some(v[i.min(v.len() - 1)])
    }
}

/// A started runtime (for tests and embedding): its addresses and how to stop it.
pub struct RunHandle {
    /// Where the detection source listens (UDP source only).
    pub detection_addr: Option<SocketAddr>,
    /// The link's local address (UDP/TCP).
    pub link_addr: Option<SocketAddr>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<Result<Summary, RunError>>,
}

impl RunHandle {
    /// Asks the loop to shut down (as SIGINT would) and waits for its summary.
    pub async fn shutdown(mut self) -> Result<Summary, RunError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.join.await.unwrap_or_else(|e| Err(RunError::LinkIo(std::io::Error::other(e))))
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
    let detection_addr = live.detection.as_ref().and_then(|s| s.local_addr().ok());
    let link_addr = live.link.local_addr();
    let (tx, rx) = tokio::sync::oneshot::channel();
    let join = tokio::spawn(live.run(async move {
        let _ = rx.await;
    }));
    Ok(RunHandle { detection_addr, link_addr, stop: Some(tx), join })
}

/// Monotonic time as UNIX seconds.
#[derive(Debug, Clone, Copy)]
struct Clock {
    t0: Instant,
    unix0_s: f64,
}

impl Clock {
    fn new() -> Self {
        let unix0_s = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
        Self { t0: Instant::now(), unix0_s }
    }
    fn unix_s(&self, at: Instant) -> f64 {
        self.unix0_s + at.duration_since(self.t0).as_secs_f64()
    }
    fn now_s(&self) -> f64 {
        self.unix_s(Instant::now())
    }
    fn boot_ms(&self) -> u32 {
        self.t0.elapsed().as_millis() as u32
    }
}

/// The autopilot we serve, once heard.
#[derive(Debug, Clone, Copy)]
struct Peer {
    system: u8,
    component: u8,
    autopilot: Autopilot,
}

struct Live {
    cfg: RunConfig,
    clock: Clock,
    link: Transport,
    detection: Option<UdpSocket>,
    signing: Option<SigningData>,
    sign_outgoing: bool,
    recorder: Recorder,
    sup: Supervisor,
    tracker: VehicleTracker,
    estimator: TargetEstimator,
    shadow: Option<TargetEstimator>,
    ibvs: Ibvs,
    envelope: Envelope,
    body_rate: BodyRateLoop,
    validator: Validator,
    selector: Selector,
    encoder: RecordEncoder,
    peer: Option<Peer>,
    sequence: u8,
    last_command_s: Option<f64>,
    summary: Summary,
    frames: Vec<RawFrame>,
}

impl Live {
    async fn open(cfg: RunConfig) -> Result<Live, RunError> {
        let estimator_cfg: EstimatorConfig = cfg.estimator;
        let mount: CameraMount = cfg.camera.mount.mount();
        let estimator = TargetEstimator::new(estimator_cfg, cfg.camera.intrinsics, mount)?;
        let ibvs = Ibvs::new(cfg.controller)?;
        let envelope = Envelope::new(cfg.envelope)?;
        let thrust = cfg.body_rate.thrust.unwrap_or(match cfg.autopilot.flavour {
            FlavourChoice::Ardupilot => ThrustSemantics::ClimbRate,
            _ => ThrustSemantics::Normalised,
        });
        let body_rate = BodyRateLoop::new(cfg.body_rate, thrust)?;
        let key = cfg.security.read_key()?;
        let signing = key.map(|k| {
            SigningData::from_config(SigningConfig::new(k, cfg.security.link_id, true, !cfg.security.require_signed))
        });
        let link = Transport::open(&cfg.link.url).await?;
        let detection = match cfg.detection.source {
            DetectionSource::Udp => Some(
                UdpSocket::bind(&cfg.detection.bind)
                    .await
                    .map_err(|source| RunError::Detection { addr: cfg.detection.bind.clone(), source })?,
            ),
            DetectionSource::Camera => None,
        };
        let recorder = match &cfg.tlog.path {
            Some(p) => Recorder::create(p).map_err(|source| RunError::Tlog { path: p.display().to_string(), source })?,
            None => Recorder::none(),
        };
        let override_flavour = match cfg.autopilot.flavour {
            FlavourChoice::Auto => None,
            FlavourChoice::Px4 => Some(Autopilot::Px4),
            FlavourChoice::Ardupilot => Some(Autopilot::ArduPilot),
        };
        let validator = Validator::new(io_detection_config(&cfg), &cfg.camera.intrinsics);
        let selector = Selector::new(SelectorConfig { classes: cfg.detection.classes.clone(), ..Default::default() });
        Ok(Live {
            sup: Supervisor::new(cfg.runtime.supervisor()),
            tracker: VehicleTracker::new(VehicleConfig::default()).with_autopilot_override(override_flavour),
            sign_outgoing: signing.is_some(),
            clock: Clock::new(),
            link,
            detection,
            signing,
            recorder,
            estimator,
            shadow: None,
            ibvs,
            envelope,
            body_rate,
            validator,
            selector,
            encoder: RecordEncoder::new(crate::tlog::unix_now_us()),
            peer: None,
            sequence: 0,
            last_command_s: None,
            summary: Summary::default(),
            frames: Vec::with_capacity(16),
            cfg,
        })
    }

    async fn run(mut self, shutdown: impl Future<Output = ()> + Send) -> Result<Summary, RunError> {
        let period = Duration::from_secs_f64(1.0 / self.cfg.runtime.control_rate_hz);
        let mut tick = tokio::time::interval(period);
        tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
        heartbeat.set_missed_tick_behavior(MissedTickBehavior::Skip);
        let mut det_buf = vec![0u8; 65536];
        tokio::pin!(shutdown);
        if self.cfg.runtime.dry_run {
            self.record_only(&messages::statustext(
                apm::MavSeverity::MAV_SEVERITY_NOTICE,
                "boxtrack DRY RUN: setpoints/modes NOT sent",
            ));
        }
        tracing::info!(link = %self.cfg.link.url, dry_run = self.cfg.runtime.dry_run, "boxtrack run started");
        loop {
            tokio::select! {
                biased;
                _ = &mut shutdown => break,
                r = self.link.recv_frames(&mut self.frames) => {
                    let at = Instant::now();
                    r.map_err(RunError::LinkIo)?;
                    let frames = std::mem::take(&mut self.frames);
                    for f in &frames {
                        self.on_link_frame(at, f).await?;
                    }
                    self.frames = frames;
                    self.frames.clear();
                }
                r = recv_detection(&self.detection, &mut det_buf) => {
                    let at = Instant::now();
                    if let Ok(n) = r {
                        let bytes = det_buf[..n].to_vec();
                        self.on_detection_datagram(at, &bytes).await?;
                    }
                }
                _ = tick.tick() => {
                    self.on_tick().await?;
                }
                _ = heartbeat.tick() => {
                    self.send_heartbeat().await?;
                    self.recorder.maybe_flush(self.clock.now_s()).ok();
                }
            }
        }
        let now = self.clock.now_s();
        let actions = self.sup.handle(now, Event::Shutdown);
        self.perform(now, actions, None).await?;
        self.recorder.flush(now).map_err(|source| RunError::Tlog { path: self.tlog_name(), source })?;
        self.summary.records = self.recorder.records();
        let ps = self.link.parser_stats();
        self.summary.link_garbage_bytes = ps.garbage_bytes;
        self.summary.link_crc_errors = ps.crc_errors;
        self.summary.detection_dropped = self.validator.counters().total_frames_dropped();
        self.summary.final_phase = Some(self.sup.phase());
        self.summary.final_engagement = Some(self.sup.engagement());
        tracing::info!(summary = ?SummaryLine(&self.summary), "boxtrack run stopped");
        Ok(self.summary)
    }

    fn tlog_name(&self) -> String {
        self.cfg.tlog.path.as_ref().map(|p| p.display().to_string()).unwrap_or_default()
    }

    // ---- inbound ------------------------------------------------------------------------

    async fn on_link_frame(&mut self, at: Instant, f: &RawFrame) -> Result<(), RunError> {
        let t = self.clock.unix_s(at);
        self.summary.frames_in += 1;
        self.record(t, f.bytes());
        if !self.signature_ok(f) {
            self.summary.rejected_signing += 1;
            return Ok(());
        }
        let Ok(msg) = f.decode() else {
            self.summary.undecodable += 1;
            return Ok(());
        };
        if self.peer.is_none() {
            self.adopt_autopilot(f, &msg);
        }
        let Some(peer) = self.peer else {
            self.summary.rejected_foreign += 1;
            return Ok(());
        };
        let from_autopilot = f.system_id() == peer.system && f.component_id() == peer.component;
        if from_autopilot {
            self.tracker.handle(t, &msg);
            if let MavMessage::HEARTBEAT(h) = &msg {
                let mode = vehicle_mode(peer.autopilot, h.custom_mode);
                let armed = h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                let now = self.clock.now_s();
                let actions = self.sup.handle(now, Event::Heartbeat { mode, armed });
                self.perform(now, actions, None).await?;
            }
            return Ok(());
        }
        let camera_ok = self.cfg.detection.source == DetectionSource::Camera
            && f.system_id() == peer.system
            && (self.cfg.detection.camera_component == 0 || f.component_id() == self.cfg.detection.camera_component);
        match &msg {
            MavMessage::CAMERA_TRACKING_IMAGE_STATUS(s) if camera_ok => {
                let frame = self.validator.tracking_status(s, t).ok();
                self.on_detection_frame(at, frame).await?;
            }
            _ => self.summary.rejected_foreign += 1,
        }
        Ok(())
    }

    fn signature_ok(&self, f: &RawFrame) -> bool {
        match &self.signing {
            None => true,
            // v2: signed frames must verify; unsigned ones pass unless signing is required.
            Some(s) => match f.to_v2_raw() {
                Some(raw) => s.verify_signature(&raw),
                None => !self.cfg.security.require_signed,
            },
        }
    }

    /// The first autopilot heartbeat that matches the configuration picks our peer.
    fn adopt_autopilot(&mut self, f: &RawFrame, msg: &MavMessage) {
        let MavMessage::HEARTBEAT(h) = msg else { return };
        let a = &self.cfg.autopilot;
        let flavour = match a.flavour {
            FlavourChoice::Px4 => Some(Autopilot::Px4),
            FlavourChoice::Ardupilot => Some(Autopilot::ArduPilot),
            FlavourChoice::Auto => Autopilot::from_mav(h.autopilot),
        };
        let is_autopilot = h.autopilot != apm::MavAutopilot::MAV_AUTOPILOT_INVALID;
        let sys_ok = a.system_id == 0 || a.system_id == f.system_id();
        let comp_ok = a.component_id == 0 || a.component_id == f.component_id();
        if let (true, true, true, Some(autopilot)) = (is_autopilot, sys_ok, comp_ok, flavour) {
            self.peer = Some(Peer { system: f.system_id(), component: f.component_id(), autopilot });
            tracing::info!(system = f.system_id(), component = f.component_id(), ?autopilot, "autopilot found");
        }
    }

    /// Returns whether a setpoint went out for this datagram.
    async fn on_detection_datagram(&mut self, at: Instant, bytes: &[u8]) -> Result<bool, RunError> {
        self.summary.detection_datagrams += 1;
        let t = self.clock.unix_s(at);
        let frame = self.validator.datagram(bytes, t).ok();
        self.on_detection_frame(at, frame).await
    }

    async fn on_detection_frame(&mut self, at: Instant, frame: Option<DetFrame>) -> Result<bool, RunError> {
        let Some(frame) = frame else {
            self.summary.detection_dropped += 1;
            return Ok(false);
        };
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
        let (w, h) = self.validator.image_size();
        for m in self.encoder.detection(&frame, selected.map(|s| s.index), w, h) {
            self.record_only(&m);
        }
        let Some(sel) = selected else {
            if pose.is_none() && !frame.boxes.is_empty() {
                self.summary.detection_no_pose += 1;
            }
            return Ok(false);
        };
        let pose = pose.expect("selected implies a pose");
        let bbox = frame.boxes[sel.index].bbox;
        let (fused, code, nis) = match self.estimator.step(t, &pose, Some(&bbox)) {
            Ok(r) => match r.fusion {
                Fusion::Fused { nis } => (true, FusionCode::Fused, Some(nis)),
                Fusion::Initialised { .. } => (true, FusionCode::Initialised, None),
                Fusion::BoxRejected { nis } => (false, FusionCode::RejectedNis, Some(nis)),
                Fusion::Reset { .. } => {
                    let now = self.clock.now_s();
                    let actions = self.sup.handle(now, Event::EstimatorLost);
                    self.perform(now, actions, None).await?;
                    (false, FusionCode::Reset, None)
                }
                _ => (false, FusionCode::Predicted, None),
            },
            Err(_) => (false, FusionCode::Predicted, None),
        };
        if let Some(est) = self.estimator.estimate() {
            for m in self.encoder.estimate((t * 1e6) as u64, &est, nis, code) {
                self.record_only(&m);
            }
        }
        if !fused {
            self.summary.boxes_rejected += 1;
            return Ok(false);
        }
        self.summary.boxes_fused += 1;
        self.shadow = Some(self.estimator.clone());
        let now = self.clock.now_s();
        let actions = self.sup.handle(now, Event::Detection);
        let sent = actions.iter().any(|a| matches!(a, Action::SendSetpoint(_)));
        self.perform(now, actions, Some(at)).await?;
        Ok(sent)
    }

    // ---- the tick and actions -----------------------------------------------------------

    async fn on_tick(&mut self) -> Result<(), RunError> {
        let now = self.clock.now_s();
        let actions = self.sup.handle(now, Event::Tick);
        self.perform(now, actions, None).await
    }

    async fn perform(&mut self, now: f64, actions: super::supervisor::Actions, box_at: Option<Instant>) -> Result<(), RunError> {
        for a in actions.iter() {
            match a {
                Action::SendSetpoint(cmd) => {
                    self.send_setpoint(now, cmd).await?;
                    if let Some(at) = box_at {
                        if !self.cfg.runtime.dry_run {
                            let us = at.elapsed().as_micros().min(u32::MAX as u128) as u32;
                            self.summary.latency_us.push(us);
                        }
                    }
                }
                Action::RequestMode(goal) => self.request_mode(goal).await?,
                Action::Status(s) => self.status(s).await?,
                Action::ResetEstimator => {
                    self.estimator.reset();
                    self.selector.reset();
                    self.shadow = None;
                    self.body_rate.reset();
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

    async fn send_setpoint(&mut self, now: f64, cmd: Command) -> Result<(), RunError> {
        let Some(peer) = self.peer else { return Ok(()) };
        let dt = self.last_command_s.map_or(1.0 / self.cfg.runtime.control_rate_hz, |t| (now - t).max(0.0));
        self.last_command_s = Some(now);
        let home = Vector3::zeros();
        let target = Target { system: peer.system, component: peer.component };
        let Some(vehicle) = self.vehicle_now(now) else {
            // No pose yet: a plain zero-velocity hold is all that can be said.
            self.summary.track_fell_back_to_hold += (cmd == Command::Track) as u64;
            return self.emit_setpoint(target, &Setpoint::HOLD, None, dt).await;
        };
        let wanted = match cmd {
            Command::Track => self.track_setpoint(now, &vehicle),
            Command::Hold => None,
        };
        if cmd == Command::Track && wanted.is_none() {
            self.summary.track_fell_back_to_hold += 1;
        }
        let limited = match wanted {
            Some(sp) => self.envelope.limit(sp, &vehicle, home, dt),
            None => self.envelope.hold(&vehicle, home, dt),
        };
        let mut sp = limited.setpoint;
        if !sp.is_finite() {
            self.summary.non_finite_setpoints += 1;
            sp = Setpoint::HOLD;
        }
        self.emit_setpoint(target, &sp, Some(vehicle), dt).await
    }

    async fn emit_setpoint(&mut self, target: Target, sp: &Setpoint, vehicle: Option<VehicleState>, dt: f64) -> Result<(), RunError> {
        let boot_ms = self.clock.boot_ms();
        let msg = match (self.cfg.runtime.mode, vehicle) {
            (CommandMode::BodyRate, Some(v)) => {
                let out = self.body_rate.command(sp, &v, dt);
                messages::body_rate_setpoint(target, boot_ms, &out.w_b_radps, out.thrust)
            }
            (CommandMode::BodyRate, None) => {
                // Without attitude there is no rate loop: ask for level, altitude-holding.
                let hold_thrust = match self.body_rate_semantics() {
                    ThrustSemantics::ClimbRate => 0.5,
                    ThrustSemantics::Normalised => self.cfg.body_rate.hover_thrust,
                };
                messages::body_rate_setpoint(target, boot_ms, &Vector3::zeros(), hold_thrust)
            }
            (CommandMode::Velocity, _) => messages::velocity_setpoint(target, boot_ms, sp),
        };
        let Ok(msg) = msg else {
            self.summary.non_finite_setpoints += 1;
            return Ok(());
        };
        if self.cfg.runtime.dry_run {
            self.summary.setpoints_dry_run += 1;
            self.record_only(&msg);
            return Ok(());
        }
        self.summary.setpoints_sent += 1;
        self.send(&msg).await
    }

    fn body_rate_semantics(&self) -> ThrustSemantics {
        self.cfg.body_rate.thrust.unwrap_or(match self.peer.map(|p| p.autopilot) {
            Some(Autopilot::ArduPilot) => ThrustSemantics::ClimbRate,
            _ => ThrustSemantics::Normalised,
        })
    }

    async fn request_mode(&mut self, goal: ModeGoal) -> Result<(), RunError> {
        let Some(peer) = self.peer else { return Ok(()) };
        let req = match goal {
            ModeGoal::Guided => ModeRequest::Commandable,
            ModeGoal::Land => ModeRequest::Land,
            ModeGoal::Return => ModeRequest::Rtl,
        };
        let msg = messages::set_mode(Target { system: peer.system, component: peer.component }, peer.autopilot, req);
        tracing::info!(?goal, dry_run = self.cfg.runtime.dry_run, "mode request");
        if self.cfg.runtime.dry_run {
            self.summary.mode_requests_dry_run += 1;
            self.record_only(&msg);
            return Ok(());
        }
        self.summary.mode_requests_sent += 1;
        self.send(&msg).await
    }

    async fn status(&mut self, s: Status) -> Result<(), RunError> {
        let text = s.to_string();
        let severity = if s.is_warning() {
            apm::MavSeverity::MAV_SEVERITY_WARNING
        } else {
            apm::MavSeverity::MAV_SEVERITY_INFO
        };
        if s.is_warning() {
            tracing::warn!("{text}");
        } else {
            tracing::info!("{text}");
        }
        let msg = messages::statustext(severity, &text);
        if self.cfg.runtime.dry_run {
            self.record_only(&msg);
            return Ok(());
        }
        self.send(&msg).await
    }

    async fn send_heartbeat(&mut self) -> Result<(), RunError> {
        self.summary.heartbeats_sent += 1;
        self.send(&messages::heartbeat()).await?;
        // Stream requests with the first heartbeats after the autopilot is known (a few
        // times: they are cheap and a lost COMMAND_LONG would leave us without telemetry).
        if let Some(peer) = self.peer {
            if self.summary.heartbeats_sent <= 3 && self.cfg.link.telemetry_rate_hz > 0.0 && !self.cfg.runtime.dry_run {
                let hz = self.cfg.link.telemetry_rate_hz;
                let rates = StreamRates { attitude_hz: hz, position_hz: hz };
                let target = Target { system: peer.system, component: peer.component };
                for m in crate::link::vehicle::stream_request_messages(target, &rates) {
                    self.send(&m).await?;
                }
            }
        }
        Ok(())
    }

    // ---- outbound -----------------------------------------------------------------------

    fn our_header(&mut self) -> MavHeader {
        let system = self.peer.map(|p| p.system).unwrap_or(match self.cfg.autopilot.system_id {
            0 => 1,
            s => s,
        });
        self.sequence = self.sequence.wrapping_add(1);
        MavHeader { system_id: system as u32, component_id: OUR_COMPONENT_ID, sequence: self.sequence }
    }

    fn encode(&mut self, msg: &MavMessage) -> MAVLinkV2MessageRaw {
        let header = self.our_header();
        let mut raw = MAVLinkV2MessageRaw::new();
        match (&self.signing, self.sign_outgoing) {
            (Some(s), true) => {
                raw.serialize_message_for_signing(header, msg);
                s.sign_message(&mut raw);
            }
            _ => raw.serialize_message(header, msg),
        }
        raw
    }

    async fn send(&mut self, msg: &MavMessage) -> Result<(), RunError> {
        let raw = self.encode(msg);
        let t = self.clock.now_s();
        if self.link.send(raw.raw_bytes()).await.map_err(RunError::LinkIo)? {
            self.summary.frames_out += 1;
        }
        self.record(t, raw.raw_bytes());
        Ok(())
    }

    /// A frame that goes to the tlog only (dry run).
    fn record_only(&mut self, msg: &MavMessage) {
        let raw = self.encode(msg);
        let t = self.clock.now_s();
        self.record(t, raw.raw_bytes());
    }

    fn record(&mut self, t: f64, bytes: &[u8]) {
        if let Err(e) = self.recorder.frame(t, bytes) {
            tracing::warn!("tlog write failed: {e}");
        }
    }
}

/// io's detection settings from the `[detection]` section.
fn io_detection_config(cfg: &RunConfig) -> IoDetectionConfig {
    let addr: Option<SocketAddr> = cfg.detection.bind.parse().ok();
    IoDetectionConfig {
        host: addr.map_or_else(|| "127.0.0.1".into(), |a| a.ip().to_string()),
        port: addr.map_or(0, |a| a.port()),
        max_age_s: cfg.detection.stale_s,
        classes: cfg.detection.classes.clone(),
        ..Default::default()
    }
}

async fn recv_detection(socket: &Option<UdpSocket>, buf: &mut [u8]) -> std::io::Result<usize> {
    match socket {
        Some(s) => s.recv(buf).await,
        None => std::future::pending().await,
    }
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
            "in={} out={} setpoints={} dry={} modes={} hb={} rejected(sign={} foreign={} undecodable={}) det(datagrams={} dropped={} fused={} rejected={}) p99={:?}us",
            s.frames_in,
            s.frames_out,
            s.setpoints_sent,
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
            s.latency_quantile_us(0.99)
        )
    }
}

// Keep the trait in scope for `MavMessage::parse` users of this module.
#[allow(unused_imports)]
use Message as _;
