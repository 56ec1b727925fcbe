//! The runtime's state machine, sans-IO: `Supervisor::handle(now, Event) -> Actions`.
//!
//! Owns: the link state (waiting / up), the target phase (ready → tracking → coasting →
//! lost), engagement (standby, mode request, engaged, latched off) and the rules that keep
//! boxtrack from fighting the pilot. Must never: do I/O, read a clock, know MAVLink
//! encodings, or compute a setpoint — it says *what kind* of command to send and the driver
//! (`runtime::live`) computes, limits and sends it.
//!
//! # Rules (docs/run.md has the operator's view)
//! - Setpoints flow while the link is up and engagement is not latched off: before the
//!   vehicle is in offboard/GUIDED this is the proof-of-life stream PX4 needs before it
//!   accepts offboard (autopilots ignore setpoints outside that mode); once it is, they fly.
//! - A mode change away from offboard/GUIDED while engaged (or while boxtrack's own mode
//!   request is pending) is a pilot override: commanding stops at that event and latches off.
//! - Link loss (no autopilot heartbeat for `link_timeout_s`, or `Event::LinkDown` from a
//!   failed transport) latches off as well.
//! - A vehicle already in offboard/GUIDED at the first heartbeat (boxtrack restarted in
//!   flight) latches off too (`Latch::StartedInGuided`): control is handed over only by an
//!   operator's edge into that mode, exactly as after a link loss.
//! - A latch is released only by the operator: a heartbeat in offboard/GUIDED that follows a
//!   heartbeat in another mode (an edge boxtrack did not request). Then boxtrack commands
//!   again. It never sends a mode request after a latch.
//! - While latched (except at shutdown), and only while the heartbeat shows a mode *other*
//!   than offboard/GUIDED, the tick sends `Command::ProofOfLife`: exactly zero velocity and
//!   yaw rate. Autopilots ignore setpoints outside offboard/GUIDED, so this moves nothing,
//!   but PX4 refuses a switch into offboard without a live stream: with it the operator can
//!   re-engage deliberately. While the vehicle is in offboard/GUIDED and latched (lost
//!   action `none`, or the link came back with the vehicle still in GUIDED) nothing is
//!   sent, since there a setpoint would fly and the autopilot's own timeout must apply.
//!   Boxes never trigger a setpoint while latched. On `Status::Engaged` / `Status::Rearmed`
//!   the driver forgets its slew state, so the first tracking setpoint starts from the
//!   vehicle's own velocity.
//! - `engage = auto` requests offboard/GUIDED once, after streaming for `engage_stream_s`
//!   with the vehicle armed, retrying `mode_attempts` times (confirmation from the heartbeat
//!   only), then gives up (still streaming, so the operator can engage by hand).

use serde::{Deserialize, Serialize};

use super::config::RuntimeConfig;
use crate::small_list::SmallList;

/// How boxtrack gets control of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EngageMode {
    /// Stream, then request offboard/GUIDED and confirm it from the heartbeat.
    Auto,
    /// Stream and wait for the operator to switch the mode.
    Manual,
}

/// What to do when the target has been lost for `lost_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LostAction {
    /// Keep streaming the zero-velocity hold.
    Hold,
    /// Request the autopilot's land mode, then stop commanding.
    Land,
    /// Request the autopilot's return mode, then stop commanding.
    Return,
    /// Stop commanding; the autopilot's own offboard-loss / guided-timeout behaviour applies.
    None,
}

/// The vehicle's flight mode as far as boxtrack cares (the driver decodes `custom_mode` with
/// the autopilot flavour).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VehicleMode {
    /// PX4 offboard / ArduPilot GUIDED: the mode in which setpoints fly the vehicle.
    Guided,
    Land,
    Return,
    /// Anything else, with its raw `custom_mode` so that changes between other modes show.
    Other(u32),
}

/// A mode boxtrack may ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeGoal {
    Guided,
    Land,
    Return,
}

impl ModeGoal {
    fn reached_by(self, mode: VehicleMode) -> bool {
        matches!(
            (self, mode),
            (ModeGoal::Guided, VehicleMode::Guided)
                | (ModeGoal::Land, VehicleMode::Land)
                | (ModeGoal::Return, VehicleMode::Return)
        )
    }
}

/// Which setpoint the driver should compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// From the estimate predicted to now, through the controller and the envelope.
    Track,
    /// Zero velocity and zero yaw rate (through the envelope).
    Hold,
    /// Exactly zero velocity and yaw rate, not slewed: the latched stream outside
    /// offboard/GUIDED that only keeps PX4 willing to accept the operator's switch.
    ProofOfLife,
}

/// Link and target phase: the states reported to the GCS.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No autopilot heartbeat yet, or it timed out.
    WaitingForLink,
    /// Link up, no target.
    Ready,
    /// A box within `track_timeout_s`.
    Tracking,
    /// No box for longer than `track_timeout_s`, at most `coast_s`: commanding on prediction.
    Coasting,
    /// No box for longer than `coast_s`: zero-velocity hold; after `lost_s` the lost action.
    Lost,
}

/// Why commanding is latched off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Latch {
    /// The pilot changed the mode away from offboard/GUIDED.
    Override,
    /// The autopilot heartbeat timed out.
    LinkLost,
    /// The lost action handed the vehicle to the autopilot (land, return or none).
    LostAction,
    /// boxtrack is stopping.
    Shutdown,
    /// The vehicle was already in offboard/GUIDED when boxtrack first heard it (a restart
    /// mid-flight): only the operator's switch out and back hands control over.
    StartedInGuided,
}

/// Engagement: whether setpoints flow and whether they fly the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Engagement {
    /// Streaming, not in offboard/GUIDED; `auto` may still request it.
    Standby,
    /// Streaming, auto engagement gave up; only the operator can engage.
    GaveUp,
    /// A mode request for offboard/GUIDED is out (attempt `attempt`, sent at `sent_s`),
    /// the vehicle was in `from` when it was sent.
    Requesting { attempt: u32, sent_s: f64, from: Option<VehicleMode> },
    /// In offboard/GUIDED and commanding.
    Engaged,
    /// Not commanding at all until the operator re-engages.
    Latched(Latch),
}

/// The lost action's progress within one lost episode.
#[derive(Debug, Clone, Copy, PartialEq)]
enum LostProgress {
    Pending,
    Requesting { goal: ModeGoal, attempt: u32, sent_s: f64 },
    Done,
}

/// What happened (the driver's inputs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// A heartbeat from the autopilot (already filtered to the configured system).
    Heartbeat { mode: VehicleMode, armed: bool },
    /// A box was accepted and fused by the estimator.
    Detection,
    /// A frame reached the estimator but no box of it was fused (none seen, or rejected):
    /// the estimate moved on, so while tracking the frame drives a setpoint as a box would.
    FrameWithoutBox,
    /// The control tick.
    Tick,
    /// The estimator could not produce a usable estimate from the boxes (reset by the driver).
    EstimatorLost,
    /// The transport failed (a serial hangup): the link is lost now, not at the timeout.
    LinkDown,
    /// SIGINT / SIGTERM.
    Shutdown,
}

/// A status change worth telling the GCS (rendered by `Display`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Status {
    Phase(Phase),
    Engaged,
    Latched(Latch),
    Rearmed,
    EngageRequest { attempt: u32, of: u32 },
    EngageGaveUp,
    LostActionStarted(LostAction),
    LostActionFailed(ModeGoal),
    ShuttingDown,
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Status::Phase(Phase::WaitingForLink) => write!(f, "boxtrack: waiting for link"),
            Status::Phase(Phase::Ready) => write!(f, "boxtrack: ready"),
            Status::Phase(Phase::Tracking) => write!(f, "boxtrack: tracking"),
            Status::Phase(Phase::Coasting) => write!(f, "boxtrack: coasting (no box)"),
            Status::Phase(Phase::Lost) => write!(f, "boxtrack: target lost, holding"),
            Status::Engaged => write!(f, "boxtrack: engaged"),
            Status::Latched(Latch::Override) => write!(f, "boxtrack: pilot override, stopped"),
            Status::Latched(Latch::LinkLost) => write!(f, "boxtrack: link lost, stopped"),
            Status::Latched(Latch::LostAction) => write!(f, "boxtrack: handed to autopilot, stopped"),
            Status::Latched(Latch::Shutdown) => write!(f, "boxtrack: stopped"),
            Status::Latched(Latch::StartedInGuided) => write!(f, "boxtrack: found in offboard/GUIDED; re-select it"),
            Status::Rearmed => write!(f, "boxtrack: re-engaged by operator"),
            Status::EngageRequest { attempt, of } => write!(f, "boxtrack: requesting mode {attempt}/{of}"),
            Status::EngageGaveUp => write!(f, "boxtrack: mode request failed, gave up"),
            Status::LostActionStarted(a) => write!(f, "boxtrack: lost action {}", lost_action_name(*a)),
            Status::LostActionFailed(_) => write!(f, "boxtrack: lost action failed, holding"),
            Status::ShuttingDown => write!(f, "boxtrack: shutting down"),
        }
    }
}

fn lost_action_name(a: LostAction) -> &'static str {
    match a {
        LostAction::Hold => "hold",
        LostAction::Land => "land",
        LostAction::Return => "return",
        LostAction::None => "none",
    }
}

impl Status {
    /// Whether the GCS should see it as a warning rather than information.
    pub fn is_warning(&self) -> bool {
        matches!(
            self,
            Status::Phase(Phase::Lost | Phase::WaitingForLink)
                | Status::Latched(Latch::Override | Latch::LinkLost | Latch::LostAction | Latch::StartedInGuided)
                | Status::EngageGaveUp
                | Status::LostActionStarted(_)
                | Status::LostActionFailed(_)
        )
    }
}

/// What the driver must do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    SendSetpoint(Command),
    RequestMode(ModeGoal),
    Status(Status),
    /// Forget the target (after a loss), so the next box initialises the filter afresh.
    ResetEstimator,
}

/// The actions of one event, inline (no heap on the control path).
pub type Actions = SmallList<Action, 12>;

/// The state machine. Times are seconds on the driver's monotonic clock.
#[derive(Debug, Clone)]
pub struct Supervisor {
    cfg: RuntimeConfig,
    /// `1 / cfg.control_rate_hz`.
    control_period_s: f64,
    phase: Phase,
    engagement: Engagement,
    mode: Option<VehicleMode>,
    armed: bool,
    last_heartbeat_s: Option<f64>,
    stream_since_s: Option<f64>,
    last_box_s: Option<f64>,
    lost_since_s: Option<f64>,
    lost_progress: LostProgress,
    last_setpoint_s: Option<f64>,
    last_box_setpoint_s: Option<f64>,
}

impl Supervisor {
    /// Timing and policy from the `[runtime]` section (validated).
    pub fn new(cfg: RuntimeConfig) -> Self {
        Self {
            control_period_s: 1.0 / cfg.control_rate_hz,
            cfg,
            phase: Phase::WaitingForLink,
            engagement: Engagement::Standby,
            mode: None,
            armed: false,
            last_heartbeat_s: None,
            stream_since_s: None,
            last_box_s: None,
            lost_since_s: None,
            lost_progress: LostProgress::Pending,
            last_setpoint_s: None,
            last_box_setpoint_s: None,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn engagement(&self) -> Engagement {
        self.engagement
    }

    /// Whether setpoints flow now (the stream before engagement included).
    pub fn commanding(&self) -> bool {
        self.phase != Phase::WaitingForLink && !matches!(self.engagement, Engagement::Latched(_))
    }

    /// Whether the latched proof-of-life stream flows now: latched (not for shutdown), link
    /// up, and the vehicle in a mode that ignores setpoints.
    pub fn proof_of_life(&self) -> bool {
        let latched = matches!(self.engagement, Engagement::Latched(l) if l != Latch::Shutdown);
        let ignored = self.mode.is_some_and(|m| m != VehicleMode::Guided);
        latched && ignored && self.phase != Phase::WaitingForLink
    }

    /// Whether the vehicle is flown by boxtrack's setpoints.
    pub fn engaged(&self) -> bool {
        self.engagement == Engagement::Engaged && self.phase != Phase::WaitingForLink
    }

    pub fn handle(&mut self, now_s: f64, event: Event) -> Actions {
        let mut out = Actions::default();
        match event {
            Event::Heartbeat { mode, armed } => self.on_heartbeat(now_s, mode, armed, &mut out),
            Event::Detection => self.on_detection(now_s, &mut out),
            Event::FrameWithoutBox => self.on_frame_without_box(now_s, &mut out),
            Event::Tick => self.on_tick(now_s, &mut out),
            Event::EstimatorLost => {
                self.last_box_s = None;
                if matches!(self.phase, Phase::Tracking | Phase::Coasting) {
                    self.enter_lost(now_s, &mut out);
                }
            }
            Event::LinkDown => {
                if self.phase != Phase::WaitingForLink {
                    self.on_link_lost(&mut out);
                }
            }
            Event::Shutdown => self.on_shutdown(&mut out),
        }
        out
    }

    fn set_phase(&mut self, phase: Phase, out: &mut Actions) {
        if self.phase != phase {
            self.phase = phase;
            out.push(Action::Status(Status::Phase(phase)));
        }
    }

    fn latch(&mut self, why: Latch, out: &mut Actions) {
        if self.engagement != Engagement::Latched(why) {
            self.engagement = Engagement::Latched(why);
            out.push(Action::Status(Status::Latched(why)));
        }
    }

    fn on_heartbeat(&mut self, now_s: f64, mode: VehicleMode, armed: bool, out: &mut Actions) {
        let previous = self.mode;
        self.mode = Some(mode);
        self.armed = armed;
        self.last_heartbeat_s = Some(now_s);
        if self.phase == Phase::WaitingForLink {
            self.set_phase(Phase::Ready, out);
            self.stream_since_s = None;
            self.last_box_s = None;
        }
        let changed = previous != Some(mode);
        match self.engagement {
            Engagement::Engaged => {
                if mode != VehicleMode::Guided {
                    let ours = matches!(self.lost_progress, LostProgress::Requesting { goal, .. } if goal.reached_by(mode));
                    self.latch(if ours { Latch::LostAction } else { Latch::Override }, out);
                    if ours {
                        self.lost_progress = LostProgress::Done;
                    }
                }
            }
            Engagement::Requesting { from, .. } => {
                if mode == VehicleMode::Guided {
                    self.engage(now_s, Status::Engaged, out);
                } else if changed && from.is_some() && Some(mode) != from {
                    // Someone else changed the mode while our request was out: their call.
                    self.latch(Latch::Override, out);
                }
            }
            Engagement::Standby | Engagement::GaveUp => {
                if mode == VehicleMode::Guided {
                    if previous.is_some() {
                        self.engage(now_s, Status::Engaged, out);
                    } else {
                        // The first heartbeat already shows offboard/GUIDED: someone else's
                        // handover (or ours, before a crash). Not ours to take.
                        self.latch(Latch::StartedInGuided, out);
                    }
                }
            }
            Engagement::Latched(Latch::Shutdown) => {}
            Engagement::Latched(_) => {
                // Re-arm only on the operator's edge into offboard/GUIDED.
                if mode == VehicleMode::Guided && previous.is_some_and(|p| p != VehicleMode::Guided) {
                    self.engage(now_s, Status::Rearmed, out);
                }
            }
        }
    }

    /// Engaged from now on; a lost episode restarts, so the lost action never fires the
    /// moment the operator hands over.
    fn engage(&mut self, now_s: f64, status: Status, out: &mut Actions) {
        self.engagement = Engagement::Engaged;
        out.push(Action::Status(status));
        if self.phase == Phase::Lost {
            self.restart_lost_episode(now_s);
        }
    }

    /// Declares the link lost when the heartbeat is overdue; true if the link is up.
    fn link_up(&mut self, now_s: f64, out: &mut Actions) -> bool {
        if self.phase == Phase::WaitingForLink {
            return false;
        }
        if self.last_heartbeat_s.is_some_and(|t| now_s - t > self.cfg.link_timeout_s) {
            self.on_link_lost(out);
            return false;
        }
        true
    }

    fn on_detection(&mut self, now_s: f64, out: &mut Actions) {
        if !self.link_up(now_s, out) {
            return;
        }
        self.last_box_s = Some(now_s);
        self.set_phase(Phase::Tracking, out);
        self.lost_since_s = None;
        self.lost_progress = LostProgress::Pending;
        self.frame_setpoint(now_s, out);
    }

    fn on_frame_without_box(&mut self, now_s: f64, out: &mut Actions) {
        if !self.link_up(now_s, out) {
            return;
        }
        self.update_target_phase(now_s, out);
        if matches!(self.phase, Phase::Tracking | Phase::Coasting) {
            self.frame_setpoint(now_s, out);
        }
    }

    /// A setpoint driven by a frame, unless a frame already drove one within half a period
    /// (a detector faster than the control rate is thinned to at most twice that rate).
    fn frame_setpoint(&mut self, now_s: f64, out: &mut Actions) {
        let recent = self.last_box_setpoint_s.is_some_and(|t| now_s - t < 0.5 * self.control_period_s);
        if self.commanding() && !recent {
            self.last_box_setpoint_s = Some(now_s);
            self.send(now_s, Command::Track, out);
        }
    }

    fn on_tick(&mut self, now_s: f64, out: &mut Actions) {
        if !self.link_up(now_s, out) {
            return;
        }
        self.update_target_phase(now_s, out);
        self.progress_engagement(now_s, out);
        self.progress_lost_action(now_s, out);
        // While frames drive the stream (one within the last 1.25 periods) the tick only
        // keeps house; it sends when they pause, and never right after another setpoint.
        let period = self.control_period_s;
        let boxes_driving = self.last_box_setpoint_s.is_some_and(|t| now_s - t < 1.25 * period);
        let recent = self.last_setpoint_s.is_some_and(|t| now_s - t < 0.5 * period);
        if recent || boxes_driving {
            return;
        }
        if self.commanding() {
            let cmd = match self.phase {
                Phase::Tracking | Phase::Coasting => Command::Track,
                _ => Command::Hold,
            };
            self.send(now_s, cmd, out);
        } else if self.proof_of_life() {
            self.send(now_s, Command::ProofOfLife, out);
        }
    }

    fn send(&mut self, now_s: f64, cmd: Command, out: &mut Actions) {
        self.last_setpoint_s = Some(now_s);
        out.push(Action::SendSetpoint(cmd));
    }

    fn on_link_lost(&mut self, out: &mut Actions) {
        self.set_phase(Phase::WaitingForLink, out);
        self.mode = None;
        self.last_heartbeat_s = None;
        self.last_box_s = None;
        self.lost_since_s = None;
        self.lost_progress = LostProgress::Pending;
        if self.engagement != Engagement::Latched(Latch::Shutdown) {
            self.latch(Latch::LinkLost, out);
        }
        out.push(Action::ResetEstimator);
    }

    fn update_target_phase(&mut self, now_s: f64, out: &mut Actions) {
        let Some(last_box) = self.last_box_s else { return };
        let age = now_s - last_box;
        match self.phase {
            Phase::Tracking if age > self.cfg.track_timeout_s => self.set_phase(Phase::Coasting, out),
            Phase::Coasting if age > self.cfg.coast_s => self.enter_lost(now_s, out),
            _ => {}
        }
    }

    fn enter_lost(&mut self, now_s: f64, out: &mut Actions) {
        // The boxes no longer drive the stream: the tick's hold takes over at once.
        self.last_box_setpoint_s = None;
        self.set_phase(Phase::Lost, out);
        self.restart_lost_episode(now_s);
        out.push(Action::ResetEstimator);
    }

    fn restart_lost_episode(&mut self, now_s: f64) {
        self.lost_since_s = Some(now_s);
        self.lost_progress = LostProgress::Pending;
    }

    fn progress_engagement(&mut self, now_s: f64, out: &mut Actions) {
        match self.engagement {
            Engagement::Standby if self.cfg.engage == EngageMode::Auto => {
                let since = *self.stream_since_s.get_or_insert(now_s);
                let armed_ok = self.armed || !self.cfg.engage_requires_armed;
                if now_s - since >= self.cfg.engage_stream_s && armed_ok {
                    self.request_engage(now_s, 1, out);
                }
            }
            Engagement::Requesting { attempt, sent_s, .. } if now_s - sent_s >= self.cfg.mode_confirm_s => {
                if attempt < self.cfg.mode_attempts {
                    self.request_engage(now_s, attempt + 1, out);
                } else {
                    self.engagement = Engagement::GaveUp;
                    out.push(Action::Status(Status::EngageGaveUp));
                }
            }
            _ => {}
        }
    }

    fn request_engage(&mut self, now_s: f64, attempt: u32, out: &mut Actions) {
        self.engagement = Engagement::Requesting { attempt, sent_s: now_s, from: self.mode };
        out.push(Action::Status(Status::EngageRequest { attempt, of: self.cfg.mode_attempts }));
        out.push(Action::RequestMode(ModeGoal::Guided));
    }

    fn progress_lost_action(&mut self, now_s: f64, out: &mut Actions) {
        let (Phase::Lost, Some(since)) = (self.phase, self.lost_since_s) else { return };
        if !self.engaged() {
            return;
        }
        match self.lost_progress {
            LostProgress::Pending if now_s - since >= self.cfg.lost_s => {
                out.push(Action::Status(Status::LostActionStarted(self.cfg.lost_action)));
                match self.cfg.lost_action {
                    LostAction::Hold => self.lost_progress = LostProgress::Done,
                    LostAction::None => {
                        self.lost_progress = LostProgress::Done;
                        self.latch(Latch::LostAction, out);
                    }
                    LostAction::Land => self.request_lost_mode(now_s, ModeGoal::Land, 1, out),
                    LostAction::Return => self.request_lost_mode(now_s, ModeGoal::Return, 1, out),
                }
            }
            LostProgress::Requesting { goal, attempt, sent_s } if now_s - sent_s >= self.cfg.mode_confirm_s => {
                if attempt < self.cfg.mode_attempts {
                    self.request_lost_mode(now_s, goal, attempt + 1, out);
                } else {
                    self.lost_progress = LostProgress::Done;
                    out.push(Action::Status(Status::LostActionFailed(goal)));
                }
            }
            _ => {}
        }
    }

    fn request_lost_mode(&mut self, now_s: f64, goal: ModeGoal, attempt: u32, out: &mut Actions) {
        self.lost_progress = LostProgress::Requesting { goal, attempt, sent_s: now_s };
        out.push(Action::RequestMode(goal));
    }

    fn on_shutdown(&mut self, out: &mut Actions) {
        out.push(Action::Status(Status::ShuttingDown));
        let flying = matches!(self.engagement, Engagement::Engaged | Engagement::Requesting { .. });
        if self.commanding() && flying {
            out.push(Action::SendSetpoint(Command::Hold));
        }
        self.latch(Latch::Shutdown, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.02;
    const OTHER: VehicleMode = VehicleMode::Other(3);

    fn cfg(engage: EngageMode, lost_action: LostAction) -> RuntimeConfig {
        RuntimeConfig {
            control_rate_hz: 1.0 / DT,
            track_timeout_s: 0.2,
            coast_s: 1.0,
            lost_s: 2.0,
            lost_action,
            link_timeout_s: 3.0,
            engage,
            engage_stream_s: 1.0,
            engage_requires_armed: true,
            mode_confirm_s: 2.0,
            mode_attempts: 3,
            ..RuntimeConfig::default()
        }
    }

    /// A supervisor driven on a 50 Hz clock, keeping every action with its time.
    struct Run {
        sup: Supervisor,
        t: f64,
        log: Vec<(f64, Action)>,
    }

    impl Run {
        fn new(c: RuntimeConfig) -> Self {
            Self { sup: Supervisor::new(c), t: 0.0, log: Vec::new() }
        }
        fn ev(&mut self, e: Event) -> Actions {
            let a = self.sup.handle(self.t, e);
            self.log.extend(a.iter().map(|x| (self.t, x)));
            a
        }
        fn hb(&mut self, mode: VehicleMode) -> Actions {
            self.ev(Event::Heartbeat { mode, armed: true })
        }
        /// Ticks for `secs`, with a heartbeat every second in `mode` and a box every tick
        /// if `boxes`.
        fn run(&mut self, secs: f64, mode: Option<VehicleMode>, boxes: bool) {
            let n = (secs / DT).round() as usize;
            for i in 0..n {
                self.t += DT;
                if let Some(m) = mode {
                    if i % 50 == 0 {
                        self.hb(m);
                    }
                }
                if boxes {
                    self.ev(Event::Detection);
                }
                self.ev(Event::Tick);
            }
        }
        fn since(&self, t0: f64) -> impl Iterator<Item = Action> + '_ {
            self.log.iter().filter(move |(t, _)| *t > t0).map(|(_, a)| *a)
        }
        fn setpoints_since(&self, t0: f64) -> usize {
            self.since(t0).filter(|a| matches!(a, Action::SendSetpoint(_))).count()
        }
        /// Setpoints other than the latched proof of life.
        fn commands_since(&self, t0: f64) -> usize {
            self.since(t0).filter(|a| matches!(a, Action::SendSetpoint(Command::Track | Command::Hold))).count()
        }
        fn proof_of_life_since(&self, t0: f64) -> usize {
            self.since(t0).filter(|a| *a == Action::SendSetpoint(Command::ProofOfLife)).count()
        }
        fn requests_since(&self, t0: f64) -> Vec<ModeGoal> {
            self.since(t0).filter_map(|a| if let Action::RequestMode(g) = a { Some(g) } else { None }).collect()
        }
        fn first_time(&self, pred: impl Fn(&Action) -> bool) -> Option<f64> {
            self.log.iter().find(|(_, a)| pred(a)).map(|(t, _)| *t)
        }
    }

    fn engaged_manual(lost_action: LostAction) -> Run {
        let mut r = Run::new(cfg(EngageMode::Manual, lost_action));
        r.hb(OTHER);
        r.run(0.5, Some(OTHER), false);
        r.hb(VehicleMode::Guided);
        assert!(r.sup.engaged());
        r
    }

    #[test]
    fn nothing_is_sent_before_the_autopilot_is_heard() {
        let mut r = Run::new(cfg(EngageMode::Auto, LostAction::Hold));
        for _ in 0..100 {
            r.t += DT;
            assert!(r.ev(Event::Tick).is_empty());
            assert!(r.ev(Event::Detection).is_empty());
        }
        assert_eq!(r.sup.phase(), Phase::WaitingForLink);
    }

    #[test]
    fn first_heartbeat_makes_ready_and_starts_the_hold_stream() {
        let mut r = Run::new(cfg(EngageMode::Manual, LostAction::Hold));
        let a = r.hb(OTHER);
        assert!(a.contains(&Action::Status(Status::Phase(Phase::Ready))));
        r.t += DT;
        let a = r.ev(Event::Tick);
        assert!(a.contains(&Action::SendSetpoint(Command::Hold)));
        assert!(r.sup.commanding() && !r.sup.engaged());
    }

    #[test]
    fn one_setpoint_per_tick() {
        let mut r = engaged_manual(LostAction::Hold);
        let t0 = r.t;
        r.run(2.0, Some(VehicleMode::Guided), false);
        assert_eq!(r.setpoints_since(t0), 100);
    }

    #[test]
    fn boxes_send_at_once_and_ticks_right_after_them_are_silent() {
        let mut r = engaged_manual(LostAction::Hold);
        // A tick 1 ms before every box: the box still sends (it is new information)...
        for _ in 0..10 {
            r.t += DT;
            r.ev(Event::Tick);
            r.t += 0.001;
            assert!(r.ev(Event::Detection).contains(&Action::SendSetpoint(Command::Track)));
            // ...and a tick 1 ms after a box's setpoint sends nothing.
            r.t += 0.001;
            assert!(!r.ev(Event::Tick).iter().any(|a| matches!(a, Action::SendSetpoint(_))));
            r.t -= 0.002;
        }
        // When the boxes pause, the tick streams again.
        r.t += 1.3 * DT;
        assert!(r.ev(Event::Tick).contains(&Action::SendSetpoint(Command::Track)));
        // A detector at 4× the control rate is thinned to 2×.
        let t0 = r.t;
        for _ in 0..40 {
            r.t += DT / 4.0;
            r.ev(Event::Detection);
        }
        assert_eq!(r.setpoints_since(t0), 20);
        assert_eq!(r.sup.phase(), Phase::Tracking);
    }

    #[test]
    fn a_box_is_acted_on_at_once() {
        let mut r = engaged_manual(LostAction::Hold);
        r.t += 0.6 * DT;
        let a = r.ev(Event::Detection);
        assert!(a.contains(&Action::SendSetpoint(Command::Track)));
        assert!(a.contains(&Action::Status(Status::Phase(Phase::Tracking))));
    }

    #[test]
    fn tracking_coasting_lost_then_hold_with_the_configured_times() {
        let mut r = engaged_manual(LostAction::Hold);
        r.run(1.0, Some(VehicleMode::Guided), true);
        assert_eq!(r.sup.phase(), Phase::Tracking);
        let t_last_box = r.t;
        r.run(4.0, Some(VehicleMode::Guided), false);
        let coast = r.first_time(|a| *a == Action::Status(Status::Phase(Phase::Coasting))).unwrap();
        let lost = r.first_time(|a| *a == Action::Status(Status::Phase(Phase::Lost))).unwrap();
        assert!(coast - t_last_box > 0.2 && coast - t_last_box <= 0.2 + DT + 1e-9, "{coast}");
        assert!(lost - t_last_box > 1.0 && lost - t_last_box <= 1.0 + DT + 1e-9, "{lost}");
        // While coasting: Track from the prediction; once lost: Hold.
        let cmds: Vec<(f64, Command)> = r
            .log
            .iter()
            .filter_map(|(t, a)| if let Action::SendSetpoint(c) = a { Some((*t, *c)) } else { None })
            .filter(|(t, _)| *t > t_last_box)
            .collect();
        assert!(cmds.iter().filter(|(t, _)| *t < lost).all(|(_, c)| *c == Command::Track));
        assert!(cmds.iter().filter(|(t, _)| *t >= lost).all(|(_, c)| *c == Command::Hold));
        assert!(r.since(lost - 1e-9).any(|a| a == Action::ResetEstimator));
        // Lost action hold: still streaming hold, no request.
        let lost_action = r.first_time(|a| matches!(a, Action::Status(Status::LostActionStarted(LostAction::Hold))));
        assert!(lost_action.is_some_and(|t| (t - lost - 2.0).abs() <= DT + 1e-9));
        assert!(r.requests_since(0.0).is_empty());
        assert!(r.sup.commanding());
    }

    #[test]
    fn a_box_while_lost_resumes_tracking() {
        let mut r = engaged_manual(LostAction::Land);
        r.run(0.5, Some(VehicleMode::Guided), true);
        r.run(1.5, Some(VehicleMode::Guided), false);
        assert_eq!(r.sup.phase(), Phase::Lost);
        let a = r.ev(Event::Detection);
        assert!(a.contains(&Action::Status(Status::Phase(Phase::Tracking))));
        r.run(3.0, Some(VehicleMode::Guided), true);
        assert!(r.requests_since(0.0).is_empty(), "no lost action once the target is back");
    }

    #[test]
    fn lost_action_land_requests_land_and_then_stops() {
        let mut r = engaged_manual(LostAction::Land);
        r.run(0.5, Some(VehicleMode::Guided), true);
        r.run(3.5, Some(VehicleMode::Guided), false);
        assert_eq!(r.requests_since(0.0), vec![ModeGoal::Land]);
        assert!(r.sup.commanding(), "holds until the autopilot confirms");
        let a = r.hb(VehicleMode::Land);
        assert!(a.contains(&Action::Status(Status::Latched(Latch::LostAction))));
        let t0 = r.t;
        r.run(5.0, Some(VehicleMode::Land), false);
        assert_eq!(r.commands_since(t0), 0, "landing is the autopilot's");
        assert!(r.proof_of_life_since(t0) > 200, "zeros that LAND ignores, so the operator can take over");
        assert!(r.requests_since(t0).is_empty());
    }

    #[test]
    fn lost_action_return_retries_then_keeps_holding() {
        let mut r = engaged_manual(LostAction::Return);
        r.run(0.5, Some(VehicleMode::Guided), true);
        r.run(12.0, Some(VehicleMode::Guided), false);
        assert_eq!(r.requests_since(0.0), vec![ModeGoal::Return; 3]);
        assert!(r.log.iter().any(|(_, a)| *a == Action::Status(Status::LostActionFailed(ModeGoal::Return))));
        assert!(r.sup.engaged() && r.sup.commanding());
    }

    #[test]
    fn lost_action_none_stops_commanding() {
        let mut r = engaged_manual(LostAction::None);
        r.run(0.5, Some(VehicleMode::Guided), true);
        r.run(3.5, Some(VehicleMode::Guided), false);
        assert_eq!(r.sup.engagement(), Engagement::Latched(Latch::LostAction));
        let t0 = r.t;
        r.run(1.0, Some(VehicleMode::Guided), false);
        assert_eq!(r.setpoints_since(t0), 0);
    }

    #[test]
    fn lost_action_needs_engagement_and_restarts_on_engage() {
        let mut r = Run::new(cfg(EngageMode::Manual, LostAction::Land));
        r.hb(OTHER);
        r.run(0.5, Some(OTHER), true);
        r.run(6.0, Some(OTHER), false);
        assert_eq!(r.sup.phase(), Phase::Lost);
        assert!(r.requests_since(0.0).is_empty(), "not engaged: the vehicle is not ours to land");
        r.hb(VehicleMode::Guided);
        let t_engage = r.t;
        r.run(1.5, Some(VehicleMode::Guided), false);
        assert!(r.requests_since(0.0).is_empty(), "the lost timer restarts at engagement");
        r.run(1.0, Some(VehicleMode::Guided), false);
        assert_eq!(r.requests_since(t_engage), vec![ModeGoal::Land]);
    }

    #[test]
    fn manual_never_requests_a_mode() {
        let mut r = Run::new(cfg(EngageMode::Manual, LostAction::Hold));
        r.hb(OTHER);
        r.run(20.0, Some(OTHER), true);
        assert!(r.requests_since(0.0).is_empty());
        assert!(r.setpoints_since(0.0) > 900);
        r.hb(VehicleMode::Guided);
        assert!(r.sup.engaged());
    }

    #[test]
    fn auto_streams_for_a_second_then_requests_and_confirms_from_the_heartbeat() {
        let mut r = Run::new(cfg(EngageMode::Auto, LostAction::Hold));
        r.hb(OTHER);
        r.run(1.5, Some(OTHER), false);
        let t_req = r.first_time(|a| *a == Action::RequestMode(ModeGoal::Guided)).unwrap();
        let t_first_sp = r.first_time(|a| matches!(a, Action::SendSetpoint(_))).unwrap();
        assert!(t_req - t_first_sp >= 1.0 - 1e-9, "streamed {}", t_req - t_first_sp);
        assert!(matches!(r.sup.engagement(), Engagement::Requesting { attempt: 1, .. }));
        r.hb(VehicleMode::Guided);
        assert!(r.sup.engaged());
        r.run(10.0, Some(VehicleMode::Guided), false);
        assert_eq!(r.requests_since(0.0).len(), 1);
    }

    #[test]
    fn auto_waits_for_arming() {
        let mut r = Run::new(cfg(EngageMode::Auto, LostAction::Hold));
        for i in 0..200 {
            if i % 50 == 0 {
                r.ev(Event::Heartbeat { mode: OTHER, armed: false });
            }
            r.t += DT;
            r.ev(Event::Tick);
        }
        assert!(r.requests_since(0.0).is_empty());
        r.hb(OTHER);
        r.t += DT;
        assert!(r.ev(Event::Tick).contains(&Action::RequestMode(ModeGoal::Guided)));
    }

    #[test]
    fn auto_retries_then_gives_up_but_the_operator_can_still_engage() {
        let mut r = Run::new(cfg(EngageMode::Auto, LostAction::Hold));
        r.hb(OTHER);
        r.run(20.0, Some(OTHER), false);
        assert_eq!(r.requests_since(0.0), vec![ModeGoal::Guided; 3]);
        assert_eq!(r.sup.engagement(), Engagement::GaveUp);
        assert!(r.log.iter().any(|(_, a)| *a == Action::Status(Status::EngageGaveUp)));
        assert!(r.sup.commanding(), "keeps the proof-of-life stream");
        r.hb(VehicleMode::Guided);
        assert!(r.sup.engaged());
    }

    #[test]
    fn a_mode_change_during_the_request_is_the_pilots_and_latches() {
        let mut r = Run::new(cfg(EngageMode::Auto, LostAction::Hold));
        r.hb(OTHER);
        r.run(1.1, Some(OTHER), false);
        assert!(matches!(r.sup.engagement(), Engagement::Requesting { .. }));
        let a = r.hb(VehicleMode::Other(7));
        assert!(a.contains(&Action::Status(Status::Latched(Latch::Override))));
        let t0 = r.t;
        r.run(10.0, Some(VehicleMode::Other(7)), true);
        assert_eq!(r.commands_since(t0), 0);
        assert!(r.requests_since(t0).is_empty());
    }

    #[test]
    fn override_stops_everything_at_once_and_is_never_undone_by_boxtrack() {
        for engage in [EngageMode::Auto, EngageMode::Manual] {
            let mut r = Run::new(cfg(engage, LostAction::Land));
            r.hb(OTHER);
            r.run(1.5, Some(OTHER), false);
            r.hb(VehicleMode::Guided);
            assert!(r.sup.engaged());
            r.run(1.0, Some(VehicleMode::Guided), true);
            let a = r.hb(VehicleMode::Other(2));
            assert!(a.contains(&Action::Status(Status::Latched(Latch::Override))));
            assert!(!a.iter().any(|x| matches!(x, Action::SendSetpoint(_) | Action::RequestMode(_))));
            let t0 = r.t;
            // Boxes, loss, the lost timer, many heartbeats: nothing but the proof of life,
            // one per tick (boxes do not add any).
            r.run(5.0, Some(VehicleMode::Other(2)), true);
            r.run(10.0, Some(VehicleMode::Other(2)), false);
            assert_eq!(r.commands_since(t0), 0, "{engage:?}");
            assert!(r.requests_since(t0).is_empty(), "{engage:?}");
            // 750 ticks: at most one each (boxes add none), and none missing but the tick
            // right after the last box's setpoint.
            let n = r.proof_of_life_since(t0);
            assert!((749..=750).contains(&n), "{engage:?}: {n}");
        }
    }

    #[test]
    fn the_operator_re_engages_by_switching_back() {
        let mut r = engaged_manual(LostAction::Hold);
        r.hb(OTHER);
        assert_eq!(r.sup.engagement(), Engagement::Latched(Latch::Override));
        r.t += DT;
        assert!(r.ev(Event::Tick).contains(&Action::SendSetpoint(Command::ProofOfLife)));
        let a = r.hb(VehicleMode::Guided);
        assert!(a.contains(&Action::Status(Status::Rearmed)));
        r.t += DT;
        assert!(r.ev(Event::Tick).contains(&Action::SendSetpoint(Command::Hold)));
        // Tracking resumes on the next box.
        assert!(r.ev(Event::Detection).contains(&Action::SendSetpoint(Command::Track)));
    }

    #[test]
    fn latched_in_offboard_is_silent_until_the_autopilot_leaves_it() {
        let mut r = engaged_manual(LostAction::None);
        r.run(0.5, Some(VehicleMode::Guided), true);
        r.run(3.5, Some(VehicleMode::Guided), false);
        assert_eq!(r.sup.engagement(), Engagement::Latched(Latch::LostAction));
        let t0 = r.t;
        // Still in offboard: a setpoint would fly, so nothing (the offboard-loss failsafe).
        r.run(2.0, Some(VehicleMode::Guided), true);
        assert_eq!(r.setpoints_since(t0), 0);
        // The failsafe switches to another mode: the proof of life starts, boxes or not.
        r.hb(OTHER);
        let t1 = r.t;
        r.run(1.0, Some(OTHER), true);
        assert_eq!(r.commands_since(t1), 0);
        assert_eq!(r.proof_of_life_since(t1), 50);
        assert!(r.requests_since(0.0).is_empty());
        // The operator switches back: engaged, commanding again.
        assert!(r.hb(VehicleMode::Guided).contains(&Action::Status(Status::Rearmed)));
        let t2 = r.t;
        r.run(0.2, Some(VehicleMode::Guided), true);
        assert_eq!(r.proof_of_life_since(t2), 0);
        assert!(r.commands_since(t2) >= 10);
    }

    #[test]
    fn link_loss_stops_and_the_return_does_not_re_engage() {
        let mut r = engaged_manual(LostAction::Hold);
        r.run(1.0, Some(VehicleMode::Guided), true);
        r.hb(VehicleMode::Guided);
        let t_hb = r.t;
        r.run(3.5, None, true);
        let lost = r.first_time(|a| *a == Action::Status(Status::Latched(Latch::LinkLost))).unwrap();
        assert!(lost - t_hb > 3.0 && lost - t_hb <= 3.0 + DT + 1e-9);
        assert_eq!(r.sup.phase(), Phase::WaitingForLink);
        assert_eq!(r.setpoints_since(lost - 1e-9), 0);
        // The vehicle comes back still in GUIDED: no edge, so still latched.
        r.hb(VehicleMode::Guided);
        let t0 = r.t;
        r.run(5.0, Some(VehicleMode::Guided), true);
        assert_eq!(r.setpoints_since(t0), 0);
        assert_eq!(r.sup.engagement(), Engagement::Latched(Latch::LinkLost));
        // The operator switches away (the proof of life starts) and back: engaged again.
        r.hb(OTHER);
        r.t += DT;
        assert!(r.ev(Event::Tick).contains(&Action::SendSetpoint(Command::ProofOfLife)));
        r.hb(VehicleMode::Guided);
        assert!(r.sup.engaged());
    }

    #[test]
    fn link_loss_before_engagement_cancels_auto_engagement() {
        let mut r = Run::new(cfg(EngageMode::Auto, LostAction::Hold));
        r.ev(Event::Heartbeat { mode: OTHER, armed: false });
        r.run(3.5, None, false);
        assert_eq!(r.sup.engagement(), Engagement::Latched(Latch::LinkLost));
        r.hb(OTHER);
        r.run(10.0, Some(OTHER), false);
        assert!(r.requests_since(0.0).is_empty());
        assert_eq!(r.commands_since(4.1), 0);
    }

    #[test]
    fn shutdown_while_engaged_sends_one_hold_then_nothing() {
        let mut r = engaged_manual(LostAction::Hold);
        r.run(0.5, Some(VehicleMode::Guided), true);
        let a = r.ev(Event::Shutdown);
        assert_eq!(a.iter().filter(|x| *x == Action::SendSetpoint(Command::Hold)).count(), 1);
        let t0 = r.t;
        r.run(1.0, Some(OTHER), true);
        r.hb(VehicleMode::Guided);
        r.run(1.0, Some(VehicleMode::Guided), true);
        assert_eq!(r.setpoints_since(t0), 0);
    }

    #[test]
    fn shutdown_while_not_engaged_sends_nothing() {
        let mut r = Run::new(cfg(EngageMode::Manual, LostAction::Hold));
        r.hb(OTHER);
        r.run(0.5, Some(OTHER), true);
        let a = r.ev(Event::Shutdown);
        assert!(!a.iter().any(|x| matches!(x, Action::SendSetpoint(_))));
    }

    #[test]
    fn every_state_change_is_reported() {
        let mut r = engaged_manual(LostAction::Hold);
        r.run(0.5, Some(VehicleMode::Guided), true);
        r.run(2.0, Some(VehicleMode::Guided), false);
        r.hb(OTHER);
        let phases: Vec<Phase> = r
            .log
            .iter()
            .filter_map(|(_, a)| if let Action::Status(Status::Phase(p)) = a { Some(*p) } else { None })
            .collect();
        assert_eq!(phases, vec![Phase::Ready, Phase::Tracking, Phase::Coasting, Phase::Lost]);
        assert!(r.log.iter().any(|(_, a)| *a == Action::Status(Status::Engaged)));
        assert!(r.log.iter().any(|(_, a)| *a == Action::Status(Status::Latched(Latch::Override))));
        // STATUSTEXT carries at most 50 characters.
        for (_, a) in &r.log {
            if let Action::Status(s) = a {
                assert!(s.to_string().len() <= 50, "{s}");
            }
        }
    }

    #[test]
    fn estimator_loss_goes_straight_to_lost() {
        let mut r = engaged_manual(LostAction::Hold);
        r.run(0.5, Some(VehicleMode::Guided), true);
        let a = r.ev(Event::EstimatorLost);
        assert!(a.contains(&Action::Status(Status::Phase(Phase::Lost))));
        assert!(a.contains(&Action::ResetEstimator));
        r.t += DT;
        assert!(r.ev(Event::Tick).contains(&Action::SendSetpoint(Command::Hold)));
    }
}
