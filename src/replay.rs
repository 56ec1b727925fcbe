//! Replay: re-runs the target estimator from a tlog alone and compares it with what the live
//! run recorded.
//!
//! Owns: the replay of the live loop's estimator feeding (autopilot telemetry → a
//! `VehicleTracker` at each record's timestamp; each recorded detection → the flight core's
//! own `flight::TargetTrack` at its capture time with the pose interpolated there, with the
//! offered box or none; a `TGT_RESET` record → `TargetTrack::reset`) and the comparison with the recorded
//! `TGT_POS` / `TGT_VEL` / `TGT_FEAT`. Must never: do I/O (it takes an iterator of records),
//! or implement any of the decoder, tracker or estimator a second time (it drives the real
//! ones, and builds its comparison values with the real `tlog::records::Recorder`).
//!
//! Not replayed: signature checks (a signed link's badly signed frames, which the live loop
//! drops, would be fed here) and the box selection (the recorded selection is used as is).
//!
//! # Public API
//! - `replay(&RunConfig, records) -> Result<ReplayReport, ReplayError>`
//! - `ReplayReport` (counts, `max_abs_diff`, `identical()`), `StepDiff`

use mavlink::dialects::ardupilotmega::{MavAutopilot, MavMessage};

use crate::config::ConfigError;
use crate::detection::{Candidate, Frame};
use crate::estimator::TargetEstimator;
use crate::flight::TargetTrack;
use crate::link::connection::unix_us_to_s;
use crate::link::flavour::Autopilot;
use crate::link::messages::OUR_COMPONENT_ID;
use crate::link::vehicle::{VehicleConfig, VehicleTracker};
use crate::link::flavour::FlavourChoice;
use crate::runtime::config::RunConfig;
use crate::tlog::records::{
    FusionCode, RecordDecoder, Recorder, NAME_TGT_FEAT, NAME_TGT_POS, NAME_TGT_RESET, NAME_TGT_VEL,
};
use crate::tlog::{TlogError, TlogRecord};

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
    #[error("tlog: {0}")]
    Tlog(#[from] TlogError),
}

/// Position, velocity and features of one step, as the records carry them (f32).
pub type StepValues = [f32; 9];

/// One recorded step next to its replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepDiff {
    /// Step time (UNIX µs) as recorded.
    pub t_unix_us: u64,
    pub recorded: StepValues,
    pub replayed: StepValues,
}

impl StepDiff {
    /// Largest absolute difference over the nine values (NaN on both sides counts as equal).
    pub fn max_abs_diff(&self) -> f64 {
        self.recorded.iter().zip(&self.replayed).map(|(&a, &b)| value_diff(a, b)).fold(0.0, f64::max)
    }
}

fn value_diff(a: f32, b: f32) -> f64 {
    match (a.is_nan(), b.is_nan()) {
        (true, true) => 0.0,
        (false, false) => (a as f64 - b as f64).abs(),
        _ => f64::INFINITY,
    }
}

/// What a replay found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayReport {
    /// Tlog records read (decodable or not).
    pub records: u64,
    /// Records that failed to decode (skipped, as the live loop does).
    pub undecodable: u64,
    /// Detection frames recorded, and those with a selected box.
    pub detections: u64,
    pub selected: u64,
    /// Selected boxes for which the replayed tracker had no pose (the live run had one).
    pub no_pose: u64,
    /// Estimator resets recorded (`TGT_RESET`).
    pub resets: u64,
    /// Estimates produced by the replay, and recorded in the tlog.
    pub replayed_steps: u64,
    pub recorded_steps: u64,
    /// Recorded steps paired with a replayed one (same step time), with their values.
    pub matched: Vec<StepDiff>,
    /// Step times (UNIX µs) found on one side only.
    pub only_recorded: Vec<u64>,
    pub only_replayed: Vec<u64>,
}

impl ReplayReport {
    /// Largest absolute difference over all matched steps (0 if none).
    pub fn max_abs_diff(&self) -> f64 {
        self.matched.iter().map(StepDiff::max_abs_diff).fold(0.0, f64::max)
    }

    /// Every recorded estimate reproduced to the bit (as f32), and nothing extra.
    pub fn identical(&self) -> bool {
        self.recorded_steps > 0
            && self.only_recorded.is_empty()
            && self.only_replayed.is_empty()
            && self.matched.iter().all(|d| d.recorded.iter().zip(&d.replayed).all(|(a, b)| a.to_bits() == b.to_bits()))
    }
}

/// A recorded step being assembled from its three DEBUG_VECTs.
#[derive(Debug, Clone, Copy)]
struct Partial {
    t_unix_us: u64,
    values: StepValues,
    seen: u8,
}

/// The three compared DEBUG_VECTs of a step message set, keyed by their slot.
fn step_slot(msg: &MavMessage) -> Option<(usize, u64, [f32; 3])> {
    let MavMessage::DEBUG_VECT(d) = msg else { return None };
    let slot = match d.name.to_str().unwrap_or("") {
        NAME_TGT_POS => 0,
        NAME_TGT_VEL => 1,
        NAME_TGT_FEAT => 2,
        _ => return None,
    };
    Some((slot, d.time_usec, [d.x, d.y, d.z]))
}

fn is_reset(msg: &MavMessage) -> bool {
    matches!(msg, MavMessage::DEBUG_VECT(d) if d.name.to_str().unwrap_or("") == NAME_TGT_RESET)
}

/// Collects recorded or replayed steps (both built from step messages).
#[derive(Debug, Default)]
struct Steps {
    done: Vec<(u64, StepValues)>,
    partial: Option<Partial>,
}

impl Steps {
    fn push(&mut self, msg: &MavMessage) {
        let Some((slot, t, v)) = step_slot(msg) else { return };
        let p = match self.partial {
            Some(p) if p.t_unix_us == t => p,
            _ => Partial { t_unix_us: t, values: [f32::NAN; 9], seen: 0 },
        };
        let mut p = p;
        p.values[slot * 3..slot * 3 + 3].copy_from_slice(&v);
        p.seen |= 1 << slot;
        if p.seen == 0b111 {
            self.done.push((t, p.values));
            self.partial = None;
        } else {
            self.partial = Some(p);
        }
    }
}

/// The live loop's choice of autopilot: the first HEARTBEAT of an autopilot that matches
/// `[autopilot]` (see `runtime::live`).
fn adopts(cfg: &RunConfig, header: &mavlink::MavHeader, msg: &MavMessage) -> bool {
    let MavMessage::HEARTBEAT(h) = msg else { return false };
    let a = &cfg.autopilot;
    let flavour_known = match a.flavour {
        FlavourChoice::Auto => Autopilot::from_mav(h.autopilot).is_some(),
        _ => true,
    };
    h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
        && flavour_known
        && (a.system_id == 0 || u32::from(a.system_id) == header.system_id)
        && (a.component_id == 0 || a.component_id == header.component_id)
}

/// The live loop's estimator state, rebuilt from the records.
struct Replayer<'a> {
    cfg: &'a RunConfig,
    tracker: VehicleTracker,
    target: TargetTrack,
    decoder: RecordDecoder,
    encoder: Recorder,
    peer: Option<(u32, u8)>,
    recorded: Steps,
    replayed: Steps,
    report: ReplayReport,
}

impl<'a> Replayer<'a> {
    fn new(cfg: &'a RunConfig) -> Result<Self, ReplayError> {
        let estimator = TargetEstimator::new(cfg.estimator, cfg.camera.intrinsics, cfg.camera.mount.mount())?;
        let flavour = match cfg.autopilot.flavour {
            FlavourChoice::Auto => None,
            FlavourChoice::Px4 => Some(Autopilot::Px4),
            FlavourChoice::Ardupilot => Some(Autopilot::ArduPilot),
        };
        Ok(Self {
            cfg,
            tracker: VehicleTracker::new(VehicleConfig::default()).with_autopilot_override(flavour),
            target: TargetTrack::new(estimator, cfg.runtime.max_boxes_per_frame),
            decoder: RecordDecoder::new(),
            encoder: Recorder::new(0),
            peer: None,
            recorded: Steps::default(),
            replayed: Steps::default(),
            report: ReplayReport::default(),
        })
    }

    fn record(&mut self, rec: &TlogRecord) {
        self.report.records += 1;
        let Ok((header, msg)) = rec.decode() else {
            self.report.undecodable += 1;
            return;
        };
        if header.component_id == OUR_COMPONENT_ID {
            self.own(&msg);
            return;
        }
        if self.peer.is_none() && adopts(self.cfg, &header, &msg) {
            self.peer = Some((header.system_id, header.component_id));
        }
        if self.peer == Some((header.system_id, header.component_id)) {
            self.tracker.handle(unix_us_to_s(rec.t_unix_us), &msg);
            // As the flight core does: home is the ground the size estimate measures against.
            if let MavMessage::HOME_POSITION(h) = &msg {
                if [h.x, h.y, h.z].iter().all(|v| v.is_finite()) {
                    self.target.set_ground_d(Some(h.z as f64));
                }
            }
        }
    }

    /// boxtrack's own records: detections drive the estimator, steps are collected.
    fn own(&mut self, msg: &MavMessage) {
        self.recorded.push(msg);
        if is_reset(msg) {
            self.report.resets += 1;
            self.target.reset();
            return;
        }
        let Some(det) = self.decoder.push(msg) else { return };
        self.report.detections += 1;
        // The frame as the estimator saw it: the offered box, or none from an empty frame. A
        // frame with boxes but none offered never reached the estimator live (no pose, out of
        // order): it is skipped here too.
        let boxes = match det.bbox {
            Some(bbox) => vec![Candidate { bbox, score: det.score.unwrap_or(1.0), class: None, id: det.id }],
            None if det.n_boxes == 0 => Vec::new(),
            None => return,
        };
        self.report.selected += u64::from(!boxes.is_empty());
        let t_capture = det.t_capture_unix_s;
        let frame = Frame { t_capture_unix_s: t_capture, t_receipt_unix_s: t_capture, time_source: det.time_source, boxes };
        // The live core clamps to its clock and refuses frames before the last step: the
        // recorded capture time already is what it used.
        let Ok(t) = self.target.step_time(t_capture, t_capture) else { return };
        let pose = self.tracker.state_at(t);
        if pose.is_none() {
            self.report.no_pose += 1;
        }
        let Ok(outcome) = self.target.on_frame(t, pose.as_ref(), &frame) else { return };
        if outcome.step.is_none() {
            return;
        }
        if let Some(est) = self.target.estimate() {
            let t_us = (t * 1e6).round() as u64;
            for m in self.encoder.estimate(t_us, &est, None, FusionCode::Predicted) {
                self.replayed.push(&m);
            }
        }
    }

    fn finish(mut self) -> ReplayReport {
        let recorded = std::mem::take(&mut self.recorded.done);
        let replayed = std::mem::take(&mut self.replayed.done);
        self.report.recorded_steps = recorded.len() as u64;
        self.report.replayed_steps = replayed.len() as u64;
        pair(&mut self.report, &recorded, &replayed);
        self.report
    }
}

/// Pairs steps by time: the live loop stamps steps truncated to the µs, the replay rounded,
/// so the same step can differ by 1 µs (detections are milliseconds apart).
fn pair(report: &mut ReplayReport, recorded: &[(u64, StepValues)], replayed: &[(u64, StepValues)]) {
    let (mut i, mut j) = (0, 0);
    while i < recorded.len() && j < replayed.len() {
        let ((tr, vr), (tp, vp)) = (recorded[i], replayed[j]);
        if tr.abs_diff(tp) <= 1 {
            report.matched.push(StepDiff { t_unix_us: tr, recorded: vr, replayed: vp });
            i += 1;
            j += 1;
        } else if tr < tp {
            report.only_recorded.push(tr);
            i += 1;
        } else {
            report.only_replayed.push(tp);
            j += 1;
        }
    }
    report.only_recorded.extend(recorded[i..].iter().map(|r| r.0));
    report.only_replayed.extend(replayed[j..].iter().map(|r| r.0));
}

/// Re-runs the estimator over `records` (in file order) with `cfg` and compares.
pub fn replay<I>(cfg: &RunConfig, records: I) -> Result<ReplayReport, ReplayError>
where
    I: IntoIterator<Item = Result<TlogRecord, TlogError>>,
{
    let mut r = Replayer::new(cfg)?;
    for rec in records {
        r.record(&rec?);
    }
    Ok(r.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn diff(t: u64, a: f32, b: f32) -> StepDiff {
        let mut recorded = [0.0; 9];
        let mut replayed = [0.0; 9];
        recorded[4] = a;
        replayed[4] = b;
        StepDiff { t_unix_us: t, recorded, replayed }
    }

    #[test]
    fn pairing_tolerates_one_microsecond_and_reports_the_rest() {
        let v = [1.0f32; 9];
        let mut r = ReplayReport::default();
        pair(&mut r, &[(10, v), (2000, v), (5000, v)], &[(11, v), (5000, v), (7000, v)]);
        assert_eq!(r.matched.len(), 2);
        assert_eq!((r.only_recorded.clone(), r.only_replayed.clone()), (vec![2000], vec![7000]));
    }

    #[test]
    fn identical_means_every_bit() {
        let mut r = ReplayReport { recorded_steps: 1, matched: vec![diff(1, 0.5, 0.5)], ..Default::default() };
        assert!(r.identical());
        assert_eq!(r.max_abs_diff(), 0.0);
        r.matched[0] = diff(1, 0.5, f32::from_bits(0.5f32.to_bits() + 1));
        assert!(!r.identical());
        assert!(r.max_abs_diff() > 0.0);
        r.matched[0] = diff(1, f32::NAN, 0.5);
        assert_eq!(r.max_abs_diff(), f64::INFINITY);
    }

    #[test]
    fn an_empty_log_is_not_a_match() {
        let r = replay(&RunConfig::default(), std::iter::empty()).unwrap();
        assert_eq!(r.recorded_steps, 0);
        assert!(!r.identical());
    }
}
