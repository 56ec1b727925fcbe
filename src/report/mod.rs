//! `boxtrack report`: what a flight's tlog says, for a person after the flight.
//!
//! Owns: reading a boxtrack tlog into `Flight` (time series and events, all times in seconds
//! from the first record) and the summary figures computed from it; `html` turns it into one
//! self-contained page. Must never: fail on a log that is short, cut off (SIGKILL, power
//! loss), from a dry run, or missing whole kinds of records — whatever is not found is listed
//! in `Flight::missing` and its plot says so; only a file that cannot be opened is an error.
//!
//! What comes from where (docs/tlog.md): the autopilot's HEARTBEAT (firmware, modes, armed)
//! and LOCAL_POSITION_NED (the vehicle track); boxtrack's own frames (component 191): the
//! STATUSTEXTs it sends (the state machine, docs/run.md), its setpoints, and its records
//! `DET_TIME`, CAMERA_TRACKING_IMAGE_STATUS, `TGT_*` and the drop counters
//! (`tlog::records::COUNTERS`).

pub mod html;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::link::dialect::{MavMessage, MavModeFlag};
use crate::link::flavour::{Autopilot, Vehicle};
use crate::link::messages::OUR_COMPONENT_ID;
use crate::tlog::records::{self, COUNTERS};
use crate::tlog::{TlogError, TlogReader};

/// The two-sided 95 % band of χ²(3), for the box rows' NIS (m = 3).
pub const NIS_BAND_95: (f64, f64) = (0.216, 9.348);

/// The phases of the state machine as they appear on the timeline (y value, name), and the
/// engagement lane above them.
pub const PHASES: [(f64, &str); 5] = [(0.0, "waiting for link"), (1.0, "ready"), (2.0, "tracking"), (3.0, "coasting"), (4.0, "lost")];
pub const ENGAGEMENT: [(f64, &str); 3] = [(6.0, "latched off"), (7.0, "standby"), (8.0, "engaged")];

/// One STATUSTEXT.
#[derive(Debug, Clone, PartialEq)]
pub struct Text {
    pub t_s: f64,
    pub severity: u8,
    pub text: String,
}

/// A span of one autopilot mode.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeSpan {
    pub t0_s: f64,
    pub t1_s: f64,
    pub name: String,
    /// PX4 offboard / ArduPilot GUIDED.
    pub guided: bool,
    pub armed: bool,
}

/// A reset of the filter, and why (inferred from what boxtrack said just before, or the
/// estimator's own code).
#[derive(Debug, Clone, PartialEq)]
pub struct Reset {
    pub t_s: f64,
    pub reason: String,
}

/// A detection frame as recorded (`DET_TIME`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetFrame {
    /// When boxtrack recorded it (s from the first record).
    pub t_s: f64,
    pub n_boxes: u32,
    pub selected: bool,
}

/// Everything the report shows, from one tlog.
#[derive(Debug, Clone, Default)]
pub struct Flight {
    pub path: PathBuf,
    /// UNIX µs of the first and last record.
    pub t0_unix_us: u64,
    pub t_end_unix_us: u64,
    pub records: u64,
    pub bytes: u64,
    /// Records whose CRC or payload did not decode.
    pub undecodable: u64,
    /// The file ends inside a record (SIGKILL during a write, power loss).
    pub truncated_tail: bool,
    /// The file stops being a tlog here (reading stopped; what came before is shown).
    pub corrupt: Option<String>,
    pub autopilot: Option<Autopilot>,
    pub vehicle: Option<Vehicle>,
    pub system_id: Option<u8>,
    pub dry_run: bool,
    pub modes: Vec<ModeSpan>,
    /// (t, N, E, D) of the vehicle (LOCAL_POSITION_NED).
    pub vehicle_ned: Vec<(f64, f64, f64, f64)>,
    /// (t, N, E, D) estimated target position and (t, vN, vE, vD) velocity.
    pub target_ned: Vec<(f64, f64, f64, f64)>,
    pub target_vel: Vec<(f64, f64, f64, f64)>,
    pub nis: Vec<(f64, f64)>,
    pub range: Vec<(f64, f64)>,
    /// (t, TGT_FUSE code).
    pub fuse: Vec<(f64, i32)>,
    pub resets: Vec<Reset>,
    pub detections: Vec<DetFrame>,
    /// (t, u, v) of the selected box's centre, normalised 0..1 (CAMERA_TRACKING_IMAGE_STATUS).
    pub box_centre: Vec<(f64, f64, f64)>,
    /// boxtrack's STATUSTEXTs and the autopilot's.
    pub ours: Vec<Text>,
    pub theirs: Vec<Text>,
    /// Times of the setpoints boxtrack sent (velocity or attitude/body rate).
    pub setpoints: Vec<f64>,
    /// Capture → setpoint and record → setpoint latency (µs) of each frame with a selected
    /// box that was followed by a setpoint before the next frame.
    pub latency_capture_us: Vec<f64>,
    pub latency_record_us: Vec<f64>,
    /// The last value of each counter record (`tlog::records::COUNTERS`) found.
    pub counters: BTreeMap<&'static str, i64>,
    /// Kinds of records not found (each a plot or figure that says so).
    pub missing: Vec<&'static str>,
}

fn name10(n: &mavlink::types::CharArray<10>) -> String {
    n.to_str().unwrap_or("").to_owned()
}

fn us_to_s(us: u64, t0: u64) -> f64 {
    (us as f64 - t0 as f64) * 1e-6
}

/// Reads a tlog. Only a file that cannot be opened is an error.
pub fn read(path: &Path) -> Result<Flight, TlogError> {
    let mut reader = TlogReader::open(path)?;
    let mut f = Flight { path: path.to_path_buf(), ..Flight::default() };
    let mut mode: Option<(u32, bool, f64)> = None; // (custom_mode, armed, since)
    let mut pending_det: Option<(u64, f64)> = None; // (capture µs, record t s)
    let mut first = true;
    for r in reader.by_ref() {
        let rec = match r {
            Ok(rec) => rec,
            Err(e) => {
                f.corrupt = Some(e.to_string());
                break;
            }
        };
        if first {
            f.t0_unix_us = rec.t_unix_us;
            first = false;
        }
        f.t_end_unix_us = f.t_end_unix_us.max(rec.t_unix_us);
        f.records += 1;
        f.bytes += 8 + rec.frame.len() as u64;
        let t = us_to_s(rec.t_unix_us, f.t0_unix_us);
        let Ok((h, msg)) = rec.decode() else {
            f.undecodable += 1;
            continue;
        };
        let ours = h.component_id == OUR_COMPONENT_ID;
        match (&msg, ours) {
            (MavMessage::HEARTBEAT(hb), false) => {
                let Some(ap) = Autopilot::from_mav(hb.autopilot) else { continue };
                if f.system_id.is_some_and(|s| s != h.system_id as u8) {
                    continue;
                }
                f.system_id = Some(h.system_id as u8);
                f.autopilot = Some(ap);
                if f.vehicle.is_none() {
                    f.vehicle = Vehicle::classify(ap, hb.mavtype);
                }
                let armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                let changed = mode.is_none_or(|(m, a, _)| m != hb.custom_mode || a != armed);
                if changed {
                    close_mode(&mut f, mode, t);
                    mode = Some((hb.custom_mode, armed, t));
                }
            }
            (MavMessage::LOCAL_POSITION_NED(p), false) if Some(h.system_id as u8) == f.system_id || f.system_id.is_none() => {
                f.vehicle_ned.push((t, p.x as f64, p.y as f64, p.z as f64));
            }
            (MavMessage::STATUSTEXT(s), o) => {
                let text = s.text.to_str().unwrap_or("").trim_end_matches('\0').to_owned();
                let item = Text { t_s: t, severity: s.severity as u8, text };
                if o {
                    if item.text.starts_with("boxtrack DRY RUN") {
                        f.dry_run = true;
                    }
                    f.ours.push(item);
                } else {
                    f.theirs.push(item);
                }
            }
            (MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) | MavMessage::SET_ATTITUDE_TARGET(_), true) => {
                f.setpoints.push(t);
                if let Some((cap_us, t_rec)) = pending_det.take() {
                    f.latency_capture_us.push(rec.t_unix_us as f64 - cap_us as f64);
                    f.latency_record_us.push((t - t_rec) * 1e6);
                }
            }
            (MavMessage::CAMERA_TRACKING_IMAGE_STATUS(c), true) => {
                f.box_centre.push((t, c.point_x as f64, c.point_y as f64));
            }
            (MavMessage::DEBUG_VECT(d), true) => {
                let (x, y, z) = (d.x as f64, d.y as f64, d.z as f64);
                match name10(&d.name).as_str() {
                    records::NAME_DET_TIME => {
                        let selected = z >= 0.0;
                        f.detections.push(DetFrame { t_s: t, n_boxes: x.max(0.0) as u32, selected });
                        pending_det = selected.then_some((d.time_usec, t));
                    }
                    records::NAME_TGT_POS => f.target_ned.push((t, x, y, z)),
                    records::NAME_TGT_VEL => f.target_vel.push((t, x, y, z)),
                    records::NAME_TGT_RESET => {
                        let reason = reset_reason(&f.ours, t);
                        f.resets.push(Reset { t_s: t, reason });
                    }
                    _ => {}
                }
            }
            (MavMessage::NAMED_VALUE_FLOAT(v), true) => match name10(&v.name).as_str() {
                records::NAME_TGT_NIS => f.nis.push((t, v.value as f64)),
                records::NAME_TGT_RANGE => f.range.push((t, v.value as f64)),
                _ => {}
            },
            (MavMessage::NAMED_VALUE_INT(v), true) => {
                let name = name10(&v.name);
                if name == records::NAME_TGT_FUSE {
                    f.fuse.push((t, v.value));
                    if v.value == records::FusionCode::Reset as i32 {
                        f.resets.push(Reset { t_s: t, reason: "estimator reset (numerical failure or unusable state)".into() });
                    }
                } else if let Some((n, _)) = COUNTERS.iter().find(|(n, _)| *n == name) {
                    f.counters.insert(n, v.value as i64);
                }
            }
            _ => {}
        }
    }
    f.truncated_tail = reader.truncated_tail();
    let t_end = f.duration_s();
    close_mode(&mut f, mode, t_end);
    f.missing = missing(&f);
    Ok(f)
}

fn close_mode(f: &mut Flight, mode: Option<(u32, bool, f64)>, t: f64) {
    let (Some((m, armed, since)), Some(v)) = (mode, f.vehicle.or(f.autopilot.map(Vehicle::copter))) else { return };
    let decoded = v.mode_of(m);
    f.modes.push(ModeSpan { t0_s: since, t1_s: t, name: decoded.name().into_owned(), guided: decoded.is_guided(), armed });
}

/// Why the runtime dropped the filter at `t`: what boxtrack said in the second before.
fn reset_reason(ours: &[Text], t: f64) -> String {
    let recent = ours.iter().rev().take_while(|x| x.t_s >= t - 1.0).find(|x| x.text.contains("lost") || x.text.contains("link"));
    match recent {
        Some(x) if x.text.contains("link lost") => "link lost".into(),
        Some(x) if x.text.contains("target lost") => "target lost".into(),
        Some(x) => x.text.trim_start_matches("boxtrack: ").to_owned(),
        None => "not said (no STATUSTEXT in the second before)".into(),
    }
}

fn missing(f: &Flight) -> Vec<&'static str> {
    let mut m = Vec::new();
    let checks: [(bool, &'static str); 11] = [
        (f.autopilot.is_some(), "the autopilot's HEARTBEAT"),
        (!f.vehicle_ned.is_empty(), "LOCAL_POSITION_NED"),
        (!f.ours.is_empty(), "boxtrack's STATUSTEXTs"),
        (!f.setpoints.is_empty(), "setpoints (SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET)"),
        (!f.detections.is_empty(), "DET_TIME"),
        (!f.box_centre.is_empty(), "CAMERA_TRACKING_IMAGE_STATUS (selected boxes)"),
        (!f.target_ned.is_empty(), "TGT_POS"),
        (!f.target_vel.is_empty(), "TGT_VEL"),
        (f.nis.iter().any(|x| x.1.is_finite()), "TGT_NIS (a finite one)"),
        (!f.range.is_empty(), "TGT_RANGE"),
        (!f.counters.is_empty(), "the drop counters (DRP_*, LNK_*; written by boxtrack since the report existed)"),
    ];
    for (found, what) in checks {
        if !found {
            m.push(what);
        }
    }
    m
}

/// A state timeline: `(t, y)` steps, from boxtrack's STATUSTEXTs.
#[derive(Debug, Clone, Default)]
pub struct Timeline {
    pub phase: Vec<(f64, f64)>,
    pub engagement: Vec<(f64, f64)>,
    /// Engaged seconds, by boxtrack's word.
    pub engaged_s: f64,
}

fn phase_of(text: &str) -> Option<f64> {
    let t = text.strip_prefix("boxtrack: ")?;
    Some(match t {
        "waiting for link" => 0.0,
        "ready" => 1.0,
        "tracking" => 2.0,
        _ if t.starts_with("coasting") => 3.0,
        _ if t.starts_with("target lost") => 4.0,
        _ => return None,
    })
}

fn engagement_of(text: &str) -> Option<f64> {
    let t = text.strip_prefix("boxtrack: ")?;
    Some(match t {
        "engaged" | "re-engaged by operator" => 8.0,
        _ if t.ends_with("stopped") || t.starts_with("found in offboard") || t == "shutting down" => 6.0,
        _ => return None,
    })
}

impl Flight {
    pub fn duration_s(&self) -> f64 {
        us_to_s(self.t_end_unix_us, self.t0_unix_us).max(0.0)
    }

    /// The state machine over time (steps: each value held until the next).
    pub fn timeline(&self) -> Timeline {
        let end = self.duration_s();
        let mut tl = Timeline::default();
        let (mut phase, mut eng) = (0.0, 7.0);
        let mut engaged_since: Option<f64> = None;
        tl.phase.push((0.0, phase));
        tl.engagement.push((0.0, eng));
        for x in &self.ours {
            if let Some(p) = phase_of(&x.text) {
                tl.phase.push((x.t_s, phase));
                tl.phase.push((x.t_s, p));
                phase = p;
            }
            if let Some(e) = engagement_of(&x.text) {
                tl.engagement.push((x.t_s, eng));
                tl.engagement.push((x.t_s, e));
                if e == 8.0 && engaged_since.is_none() {
                    engaged_since = Some(x.t_s);
                }
                if e != 8.0 {
                    if let Some(s) = engaged_since.take() {
                        tl.engaged_s += x.t_s - s;
                    }
                }
                eng = e;
            }
        }
        if let Some(s) = engaged_since {
            tl.engaged_s += end - s;
        }
        tl.phase.push((end, phase));
        tl.engagement.push((end, eng));
        tl
    }

    /// Seconds the autopilot spent in offboard/GUIDED.
    pub fn guided_s(&self) -> f64 {
        self.modes.iter().filter(|m| m.guided).map(|m| m.t1_s - m.t0_s).sum()
    }

    /// Mean setpoint rate while streaming (first to last setpoint), Hz.
    pub fn setpoint_rate_hz(&self) -> Option<f64> {
        let (a, b) = (self.setpoints.first()?, self.setpoints.last()?);
        (b > a).then(|| (self.setpoints.len() - 1) as f64 / (b - a))
    }

    /// Frames and fused boxes per second: (t, frames, fused) per whole second.
    pub fn per_second(&self) -> Vec<(f64, f64, f64)> {
        let n = self.duration_s().ceil() as usize + 1;
        let (mut frames, mut fused) = (vec![0u32; n], vec![0u32; n]);
        for d in &self.detections {
            frames[(d.t_s.max(0.0) as usize).min(n - 1)] += 1;
        }
        for (t, c) in &self.fuse {
            if *c == records::FusionCode::Fused as i32 || *c == records::FusionCode::Initialised as i32 {
                fused[(t.max(0.0) as usize).min(n - 1)] += 1;
            }
        }
        (0..n).map(|i| (i as f64 + 0.5, frames[i] as f64, fused[i] as f64)).collect()
    }

    pub fn fuse_count(&self, code: records::FusionCode) -> usize {
        self.fuse.iter().filter(|(_, c)| *c == code as i32).count()
    }

    /// Horizontal distance vehicle → estimated target at each estimate (the vehicle's last
    /// position before it).
    pub fn horizontal_distance(&self) -> Vec<(f64, f64)> {
        let mut out = Vec::with_capacity(self.target_ned.len());
        let mut j = 0;
        for &(t, n, e, _) in &self.target_ned {
            while j + 1 < self.vehicle_ned.len() && self.vehicle_ned[j + 1].0 <= t {
                j += 1;
            }
            match self.vehicle_ned.get(j) {
                Some(v) if v.0 <= t + 0.1 => out.push((t, (n - v.1).hypot(e - v.2))),
                _ => {}
            }
        }
        out
    }
}

/// The `q`-quantile (nearest rank) of `v`.
pub fn quantile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    Some(s[rank - 1])
}
