//! boxtrack's own records in a tlog: detections and estimator state as standard messages,
//! so MAVLink tools show them and a replay can re-run the estimator from the file alone.
//!
//! Owns: the record names, their layout, and their decoding. Must never: do I/O (the runtime
//! passes the messages to `TlogWriter::write_record`, which stamps them system = vehicle,
//! component 191).
//!
//! # Records (names ≤ 10 characters; also in `docs/tlog.md`)
//! Per detection frame the runtime processes:
//! - `DEBUG_VECT "DET_TIME"`: `time_usec` = capture time (UNIX µs, exact), `x` = boxes in the
//!   frame after validation, `y` = time source (0 capture, 1 receipt), `z` = index of the
//!   selected box (−1: no target in this frame).
//!
//! If a box was selected, then:
//! - `CAMERA_TRACKING_IMAGE_STATUS`: the selected box normalised to 0..1 (`rec_*`), its centre
//!   in `point_x/y`, `radius` NaN, status ACTIVE, mode RECTANGLE, target data IN_STATUS.
//! - `DEBUG_VECT "DET_BOX0"`: `x0, y0` (px), score; `DEBUG_VECT "DET_BOX1"`: `x1, y1` (px),
//!   track id (−1: none). Pixels are exact (detection rounds them to f32 on input); ids
//!   above 2^24 lose precision.
//!
//! Per estimator step (`time_usec` = the step's time, UNIX µs):
//! - `DEBUG_VECT "TGT_POS"`: target position NED (m); `"TGT_VEL"`: velocity NED (m/s);
//!   `"TGT_FEAT"`: `x1, x2, x3` (estimator frame); `"TGT_PSD"` / `"TGT_VSD"`: standard
//!   deviations of position / velocity (NED, from the diagonal of P).
//! - `NAMED_VALUE_FLOAT "TGT_NIS"`: NIS of the update (NaN: no update this step);
//!   `"TGT_RANGE"`: camera–target distance (m); `"TGT_PMAN"`: the manoeuvre model's
//!   probability (`estimator::imm`; NaN without it).
//! - `NAMED_VALUE_INT "TGT_FUSE"`: fusion status code (`FusionCode`); `"TGT_VCONF"`: 1 if the
//!   velocity is confident enough to act on.
//!
//! When the runtime drops the filter (target lost, link lost):
//! - `DEBUG_VECT "TGT_RESET"`: `time_usec` = when (UNIX µs), `x, y, z` = 0. A replay resets its
//!   estimator at this record (in file order), as the live loop did.
//!
//! Counters (`NAMED_VALUE_INT`, the names in `COUNTERS`): the running totals of what the
//! runtime dropped and why (detection frames per `DropReason`, link garbage bytes, CRC
//! failures), all of them at the first 1 Hz tick, then each when it changed (at the tick and at a normal stop), so
//! `boxtrack report` finds them in a log cut short too (the last value is the total).
//!
//! `NAMED_VALUE_*.time_boot_ms` is ms since the recorder started (wraps after 49 days).
//! Telemetry (ATTITUDE, LOCAL_POSITION_NED, HEARTBEAT…) is in the tlog as received, so with
//! these records the estimator's inputs are all in the file.
//!
//! # Public API
//! - `Recorder::new(start_unix_us)`, `detection(frame, selected, w_px, h_px) -> Vec<MavMessage>`,
//!   `estimate(t_unix_us, &Estimate, nis, FusionCode) -> [MavMessage; 10]`, `reset(t_unix_us)`
//! - `RecordDecoder::push(&MavMessage) -> Option<DetectionRecord>` (for replay)
//! - `FusionCode`, the `NAME_*` constants

use mavlink::dialects::ardupilotmega::{
    CameraTrackingMode, CameraTrackingStatusFlags, CameraTrackingTargetData, MavMessage,
    CAMERA_TRACKING_IMAGE_STATUS_DATA, DEBUG_VECT_DATA, NAMED_VALUE_FLOAT_DATA, NAMED_VALUE_INT_DATA,
};

use crate::camera::BoxPx;
use crate::detection::{DropReason, Frame, TimeSource};
use crate::estimator::{idx, Estimate};

pub const NAME_DET_TIME: &str = "DET_TIME";
pub const NAME_DET_BOX0: &str = "DET_BOX0";
pub const NAME_DET_BOX1: &str = "DET_BOX1";
pub const NAME_TGT_POS: &str = "TGT_POS";
pub const NAME_TGT_VEL: &str = "TGT_VEL";
pub const NAME_TGT_FEAT: &str = "TGT_FEAT";
pub const NAME_TGT_PSD: &str = "TGT_PSD";
pub const NAME_TGT_VSD: &str = "TGT_VSD";
pub const NAME_TGT_NIS: &str = "TGT_NIS";
pub const NAME_TGT_RANGE: &str = "TGT_RANGE";
pub const NAME_TGT_PMAN: &str = "TGT_PMAN";
pub const NAME_TGT_FUSE: &str = "TGT_FUSE";
pub const NAME_TGT_VCONF: &str = "TGT_VCONF";
pub const NAME_TGT_RESET: &str = "TGT_RESET";

/// The counter records: (record name, what it counts). The first `DropReason::COUNT` are the
/// detection frames dropped per reason, in `DropReason::ALL` order.
pub const COUNTERS: [(&str, &str); DropReason::COUNT + 2] = [
    ("DRP_MALF", "malformed"),
    ("DRP_TYPE", "wrong_type"),
    ("DRP_NONFIN", "non_finite"),
    ("DRP_BADBOX", "bad_box"),
    ("DRP_OUTIMG", "out_of_image"),
    ("DRP_SIZE", "size_mismatch"),
    ("DRP_STALE", "stale"),
    ("DRP_FUTURE", "future"),
    ("DRP_DUP", "duplicate"),
    ("DRP_ORDER", "out_of_order"),
    ("DRP_NOTALW", "not_allowed"),
    ("LNK_GARB", "link garbage bytes"),
    ("LNK_CRC", "link CRC failures"),
];

/// The counters' values in `COUNTERS` order.
pub fn counter_values(frames_dropped: &[u64; DropReason::COUNT], garbage_bytes: u64, crc_errors: u64) -> [u64; DropReason::COUNT + 2] {
    let mut v = [0; DropReason::COUNT + 2];
    v[..DropReason::COUNT].copy_from_slice(frames_dropped);
    v[DropReason::COUNT] = garbage_bytes;
    v[DropReason::COUNT + 1] = crc_errors;
    v
}

/// What the estimator did this step, as recorded in `TGT_FUSE`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum FusionCode {
    /// Prediction only (no box).
    Predicted = 0,
    /// A box was fused.
    Fused = 1,
    /// A box was rejected by the NIS gate.
    RejectedNis = 2,
    /// The filter was (re)initialised from a box.
    Initialised = 3,
    /// The filter was reset (numerical failure or unusable state).
    Reset = 4,
    /// The step failed; the estimate is the previous one.
    Error = 5,
}

/// Builds record messages; times are relative to `start_unix_us` in `time_boot_ms`.
#[derive(Debug, Clone, Copy)]
pub struct Recorder {
    start_unix_us: u64,
}

fn debug_vect(name: &str, time_usec: u64, x: f64, y: f64, z: f64) -> MavMessage {
    MavMessage::DEBUG_VECT(DEBUG_VECT_DATA { time_usec, x: x as f32, y: y as f32, z: z as f32, name: name.into() })
}

fn us_of(t_s: f64) -> u64 {
    (t_s * 1e6).round().max(0.0) as u64
}

impl Recorder {
    pub fn new(start_unix_us: u64) -> Self {
        Self { start_unix_us }
    }

    fn boot_ms(&self, t_unix_us: u64) -> u32 {
        (t_unix_us.saturating_sub(self.start_unix_us) / 1000) as u32
    }

    fn named_float(&self, t_unix_us: u64, name: &str, value: f64) -> MavMessage {
        MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
            time_boot_ms: self.boot_ms(t_unix_us),
            value: value as f32,
            name: name.into(),
        })
    }

    fn named_int(&self, t_unix_us: u64, name: &str, value: i32) -> MavMessage {
        MavMessage::NAMED_VALUE_INT(NAMED_VALUE_INT_DATA { time_boot_ms: self.boot_ms(t_unix_us), value, name: name.into() })
    }

    /// The records of one detection frame; `selected` indexes `frame.boxes`.
    pub fn detection(&self, frame: &Frame, selected: Option<usize>, w_px: f64, h_px: f64) -> Vec<MavMessage> {
        let t_us = us_of(frame.t_capture_unix_s);
        let source = match frame.time_source {
            TimeSource::Capture => 0.0,
            TimeSource::Receipt => 1.0,
        };
        let chosen = selected.and_then(|i| frame.boxes.get(i).map(|c| (i, c)));
        let index = chosen.map_or(-1.0, |(i, _)| i as f64);
        let mut out = Vec::with_capacity(4);
        out.push(debug_vect(NAME_DET_TIME, t_us, frame.boxes.len() as f64, source, index));
        if let Some((_, c)) = chosen {
            let b = &c.bbox;
            out.push(MavMessage::CAMERA_TRACKING_IMAGE_STATUS(CAMERA_TRACKING_IMAGE_STATUS_DATA {
                point_x: (b.centre_u() / w_px) as f32,
                point_y: (b.centre_v() / h_px) as f32,
                radius: f32::NAN,
                rec_top_x: (b.x0 / w_px) as f32,
                rec_top_y: (b.y0 / h_px) as f32,
                rec_bottom_x: (b.x1 / w_px) as f32,
                rec_bottom_y: (b.y1 / h_px) as f32,
                tracking_status: CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
                tracking_mode: CameraTrackingMode::CAMERA_TRACKING_MODE_RECTANGLE,
                target_data: CameraTrackingTargetData::CAMERA_TRACKING_TARGET_DATA_IN_STATUS,
            }));
            out.push(debug_vect(NAME_DET_BOX0, t_us, b.x0, b.y0, c.score));
            out.push(debug_vect(NAME_DET_BOX1, t_us, b.x1, b.y1, c.id.map_or(-1.0, |i| i as f64)));
        }
        out
    }

    /// A counter record (`COUNTERS[index]`), saturated to `i32`.
    pub fn counter(&self, t_unix_us: u64, index: usize, value: u64) -> MavMessage {
        self.named_int(t_unix_us, COUNTERS[index].0, value.min(i32::MAX as u64) as i32)
    }

    /// The record of the runtime dropping the filter at `t_unix_us`.
    pub fn reset(&self, t_unix_us: u64) -> MavMessage {
        debug_vect(NAME_TGT_RESET, t_unix_us, 0.0, 0.0, 0.0)
    }

    /// The records of one estimator step at `t_unix_us`.
    pub fn estimate(&self, t_unix_us: u64, est: &Estimate, nis: Option<f64>, code: FusionCode) -> [MavMessage; 10] {
        let sd = |i: usize| est.P[(i, i)].max(0.0).sqrt();
        // The position's σ is the whole one, the size's share included (`Estimate::P_size_pos_m2`).
        let P_pos = est.position_covariance();
        let sd_pos = |i: usize| P_pos[(i, i)].max(0.0).sqrt();
        let v = idx::VEL;
        [
            debug_vect(NAME_TGT_POS, t_unix_us, est.r_q_ned_m.x, est.r_q_ned_m.y, est.r_q_ned_m.z),
            debug_vect(NAME_TGT_VEL, t_unix_us, est.v_q_ned_mps.x, est.v_q_ned_mps.y, est.v_q_ned_mps.z),
            debug_vect(NAME_TGT_FEAT, t_unix_us, est.x[idx::X1], est.x[idx::X2], est.x[idx::X3]),
            debug_vect(NAME_TGT_PSD, t_unix_us, sd_pos(0), sd_pos(1), sd_pos(2)),
            debug_vect(NAME_TGT_VSD, t_unix_us, sd(v), sd(v + 1), sd(v + 2)),
            self.named_float(t_unix_us, NAME_TGT_NIS, nis.unwrap_or(f64::NAN)),
            self.named_float(t_unix_us, NAME_TGT_RANGE, est.range_m),
            self.named_float(t_unix_us, NAME_TGT_PMAN, est.p_manoeuvre.unwrap_or(f64::NAN)),
            self.named_int(t_unix_us, NAME_TGT_FUSE, code as i32),
            self.named_int(t_unix_us, NAME_TGT_VCONF, est.velocity_confident as i32),
        ]
    }
}

/// A detection as recorded: what the estimator was given for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectionRecord {
    /// Capture time (UNIX s), exactly as the live run used it.
    pub t_capture_unix_s: f64,
    pub time_source: TimeSource,
    /// Boxes the frame had after validation.
    pub n_boxes: usize,
    /// The selected box, if any.
    pub bbox: Option<BoxPx>,
    pub score: Option<f64>,
    pub id: Option<i64>,
}

/// Reassembles `DetectionRecord`s from the record messages in file order (feed it every
/// message from component 191; others are ignored).
#[derive(Debug, Default)]
pub struct RecordDecoder {
    pending: Option<DetectionRecord>,
    box0: Option<(f64, f64, f64)>,
}

fn name_of(n: &mavlink::types::CharArray<10>) -> &str {
    n.to_str().unwrap_or("")
}

impl RecordDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Returns a detection when its last record has been seen.
    pub fn push(&mut self, msg: &MavMessage) -> Option<DetectionRecord> {
        let MavMessage::DEBUG_VECT(d) = msg else { return None };
        let (x, y, z) = (d.x as f64, d.y as f64, d.z as f64);
        match name_of(&d.name) {
            NAME_DET_TIME => {
                let rec = DetectionRecord {
                    t_capture_unix_s: d.time_usec as f64 / 1e6,
                    time_source: if y == 0.0 { TimeSource::Capture } else { TimeSource::Receipt },
                    n_boxes: x.max(0.0) as usize,
                    bbox: None,
                    score: None,
                    id: None,
                };
                self.box0 = None;
                if z < 0.0 {
                    self.pending = None;
                    Some(rec)
                } else {
                    self.pending = Some(rec);
                    None
                }
            }
            NAME_DET_BOX0 => {
                self.box0 = self.pending.map(|_| (x, y, z));
                None
            }
            NAME_DET_BOX1 => {
                let (x0, y0, score) = self.box0.take()?;
                let mut rec = self.pending.take()?;
                rec.bbox = Some(BoxPx { x0, y0, x1: x, y1: y });
                rec.score = Some(score);
                rec.id = (z >= 0.0).then_some(z as i64);
                Some(rec)
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn counter_names_follow_drop_reasons_and_fit() {
        for (i, r) in DropReason::ALL.iter().enumerate() {
            assert_eq!(super::COUNTERS[i].1, r.name());
            assert_eq!(r.index(), i);
        }
        assert!(super::COUNTERS.iter().all(|(n, _)| n.len() <= 10));
    }

    use super::*;
    use crate::detection::Candidate;
    use crate::geometry::Frame as EstFrame;
    use nalgebra::{Rotation3, Vector3};

    fn frame(t: f64, boxes: Vec<Candidate>) -> Frame {
        Frame { t_capture_unix_s: t, t_receipt_unix_s: t + 0.01, time_source: TimeSource::Capture, boxes }
    }

    #[test]
    fn detection_records_round_trip_exactly() {
        let rec = Recorder::new(1_765_584_000_000_000);
        let c = Candidate {
            bbox: BoxPx { x0: 100.25, y0: 120.5, x1: 420.0, y1: 230.75 },
            score: 0.91f32 as f64,
            class: Some("car".into()),
            id: Some(3),
        };
        let f = frame(1_765_584_000.123_456, vec![c.clone()]);
        let msgs = rec.detection(&f, Some(0), 640.0, 480.0);
        assert_eq!(msgs.len(), 4);
        let MavMessage::CAMERA_TRACKING_IMAGE_STATUS(s) = &msgs[1] else { panic!() };
        assert_eq!(s.rec_top_x, (100.25 / 640.0) as f32);
        assert_eq!(s.tracking_status.bits(), 1);
        assert_eq!(s.tracking_mode, CameraTrackingMode::CAMERA_TRACKING_MODE_RECTANGLE);
        // Through the wire format and back.
        let mut dec = RecordDecoder::new();
        let out: Vec<_> = msgs.iter().map(crate::link::messages::tests::roundtrip).filter_map(|m| dec.push(&m)).collect();
        assert_eq!(out.len(), 1);
        let d = out[0];
        assert_eq!(d.t_capture_unix_s, f.t_capture_unix_s);
        assert_eq!(d.bbox, Some(c.bbox));
        assert_eq!((d.score, d.id, d.n_boxes), (Some(c.score), Some(3), 1));
    }

    #[test]
    fn a_frame_without_target_is_one_record() {
        let rec = Recorder::new(0);
        let msgs = rec.detection(&frame(12.5, vec![]), None, 640.0, 480.0);
        assert_eq!(msgs.len(), 1);
        let d = RecordDecoder::new().push(&msgs[0]).unwrap();
        assert_eq!((d.t_capture_unix_s, d.bbox, d.n_boxes), (12.5, None, 0));
    }

    #[test]
    fn estimate_records_carry_the_state() {
        let mut x = crate::estimator::StateVector::zeros();
        x[idx::X1] = 0.1;
        x[idx::X3] = 0.05;
        let mut P = crate::estimator::StateCovariance::identity();
        P[(idx::POS, idx::POS)] = 4.0;
        let est = Estimate {
            t_s: 1.0,
            frame: EstFrame::Level,
            x,
            P,
            R_ne: Rotation3::identity(),
            r_q_ned_m: Vector3::new(10.0, -5.0, 0.0),
            v_q_ned_mps: Vector3::new(1.0, 2.0, 0.0),
            v_q_e_mps: Vector3::zeros(),
            velocity_confident: true,
            range_m: 20.0,
            q_diag: crate::estimator::StateVector::zeros(),
            p_manoeuvre: Some(0.25),
            // The size's share: 5 m² along north.
            P_size_pos_m2: nalgebra::Matrix3::from_diagonal(&Vector3::new(5.0, 0.0, 0.0)),
        };
        let rec = Recorder::new(1_000_000);
        let m = rec.estimate(3_500_000, &est, Some(2.5), FusionCode::Fused);
        let names: Vec<String> = m
            .iter()
            .map(|m| match m {
                MavMessage::DEBUG_VECT(d) => d.name.to_str().unwrap().to_owned(),
                MavMessage::NAMED_VALUE_FLOAT(d) => d.name.to_str().unwrap().to_owned(),
                MavMessage::NAMED_VALUE_INT(d) => d.name.to_str().unwrap().to_owned(),
                _ => panic!(),
            })
            .collect();
        assert_eq!(names, ["TGT_POS", "TGT_VEL", "TGT_FEAT", "TGT_PSD", "TGT_VSD", "TGT_NIS", "TGT_RANGE", "TGT_PMAN", "TGT_FUSE", "TGT_VCONF"]);
        assert!(names.iter().all(|n| n.len() <= 10));
        let MavMessage::DEBUG_VECT(p) = &m[0] else { panic!() };
        assert_eq!((p.time_usec, p.x, p.y, p.z), (3_500_000, 10.0, -5.0, 0.0));
        let MavMessage::DEBUG_VECT(sd) = &m[3] else { panic!() };
        assert_eq!((sd.x, sd.y), (3.0, 1.0), "the filter's 4 m² and the size's 5 m² along north");
        let MavMessage::NAMED_VALUE_FLOAT(n) = &m[5] else { panic!() };
        assert_eq!((n.value, n.time_boot_ms), (2.5, 2500));
        let MavMessage::NAMED_VALUE_FLOAT(pm) = &m[7] else { panic!() };
        assert_eq!(pm.value, 0.25);
        let MavMessage::NAMED_VALUE_INT(fu) = &m[8] else { panic!() };
        assert_eq!(fu.value, 1);
    }
}
