//! The properties the three input parsers must keep on any input, as checkers that the
//! property tests (`tests/fuzz_parsers.rs`, proptest) and the long run (`examples/fuzz.rs`)
//! share, plus the mutator of valid inputs the long run uses.
//!
//! Owns: what "the parser survived this input" means. Must never: be used on a flight path
//! (it builds parsers from scratch per input).
//!
//! - Frame parser (`link::frame::FrameParser`) then the inbound filter: every byte pushed
//!   is accounted for (in a frame, counted as garbage, or still pending); every frame found
//!   re-validates from its own bytes; every frame gets a verdict and every verdict is
//!   counted; what is accepted and reaches `link::vehicle::VehicleTracker` leaves its pose
//!   finite.
//! - Detection validator (`detection::Validator`): a frame that passes has only finite
//!   times, scores and boxes, every box non-empty and inside the image; every datagram is
//!   either `frames_ok` or a counted drop.
//! - Configuration (`runtime::config::RunConfig::from_toml`): an accepted file validates
//!   and prints (`to_toml`) to a file that loads back to the same configuration; a rejected
//!   one names a key or a parse error (the error is the count: one per input).
//!
//! Each checker panics never; it returns `Err(what broke)`.

use crate::detection::{DetectionConfig, Validator};
use crate::link::frame::{FrameParser, RawFrame};
use crate::link::inbound::{InboundFilter, InboundPolicy};
use crate::link::vehicle::{VehicleConfig, VehicleTracker};
use crate::runtime::config::RunConfig;
use crate::sim::rng::Rng;

/// What one frame-parser input produced.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameOutcome {
    pub frames: u64,
    pub accepted: u64,
    pub rejected: u64,
}

/// Feeds `bytes` to a fresh parser in chunks of the given sizes (cycled; a stream), then to
/// the inbound filter and a vehicle tracker; checks the module's properties.
pub fn check_frames(bytes: &[u8], chunks: &[usize], datagrams: bool) -> Result<FrameOutcome, String> {
    let mut parser = FrameParser::new();
    let mut filter = InboundFilter::new(InboundPolicy::default(), None);
    let mut vehicle = VehicleTracker::new(VehicleConfig::default());
    let mut out = FrameOutcome::default();
    let mut frame_bytes = 0u64;
    let mut t = 1.0e9;
    let mut handle = |f: RawFrame, out: &mut FrameOutcome| -> Result<(), String> {
        frame_bytes += f.bytes().len() as u64;
        out.frames += 1;
        match RawFrame::from_bytes(f.bytes()) {
            Ok(again) if again.bytes() == f.bytes() => {}
            other => return Err(format!("a frame found does not re-validate: {other:?}")),
        }
        match filter.accept(&f) {
            Ok(a) => {
                out.accepted += 1;
                t += 0.01;
                vehicle.handle(t, &a.msg);
                if let Some((_, s)) = vehicle.latest() {
                    if !s.is_finite() {
                        return Err(format!("a non-finite pose got past the parser: {s:?}"));
                    }
                }
            }
            Err(_) => out.rejected += 1,
        }
        Ok(())
    };
    let mut at = 0;
    let mut i = 0;
    while at < bytes.len() {
        let n = chunks.get(i % chunks.len().max(1)).copied().unwrap_or(bytes.len()).clamp(1, bytes.len() - at);
        i += 1;
        parser.push(&bytes[at..at + n]);
        at += n;
        while let Some(f) = parser.next_frame(datagrams) {
            handle(f, &mut out)?;
        }
    }
    while let Some(f) = parser.next_frame(true) {
        handle(f, &mut out)?;
    }
    let s = parser.stats();
    let accounted = frame_bytes + s.garbage_bytes + parser.pending() as u64;
    if accounted != bytes.len() as u64 {
        return Err(format!("{} bytes in, {accounted} accounted for ({s:?}, {} pending)", bytes.len(), parser.pending()));
    }
    if s.frames != out.frames {
        return Err(format!("parser counted {} frames, {} returned", s.frames, out.frames));
    }
    let c = filter.counters();
    let verdicts = c.accepted + c.unsigned_rejected + c.bad_signature + c.undecodable + c.other_system + c.before_autopilot;
    if verdicts != out.frames || c.accepted != out.accepted {
        return Err(format!("{} frames, {verdicts} verdicts counted ({c:?})", out.frames));
    }
    Ok(out)
}

/// A validator for the default camera (640 × 480) and detection section.
pub fn validator() -> Validator {
    let cfg = RunConfig::default();
    Validator::new(DetectionConfig { max_age_s: 1.0e12, ..cfg.detection }, &cfg.camera.intrinsics)
}

/// One datagram through `v` at `now_s`; `Ok(true)` if it passed. Checks the module's
/// properties, the counters included.
pub fn check_detection(v: &mut Validator, bytes: &[u8], now_s: f64) -> Result<bool, String> {
    let before = v.counters();
    let result = v.datagram(bytes, now_s);
    let after = v.counters();
    let (w, h) = v.image_size();
    let ok = match &result {
        Ok(f) => {
            if !(f.t_capture_unix_s.is_finite() && f.t_receipt_unix_s.is_finite()) {
                return Err(format!("non-finite time past the validator: {f:?}"));
            }
            for b in &f.boxes {
                let bb = &b.bbox;
                let finite = [bb.x0, bb.y0, bb.x1, bb.y1, b.score].iter().all(|x| x.is_finite());
                if !finite || bb.x1 <= bb.x0 || bb.y1 <= bb.y0 || bb.x0 < 0.0 || bb.y0 < 0.0 || bb.x1 > w || bb.y1 > h {
                    return Err(format!("a bad box got past the validator: {b:?} in {w} x {h}"));
                }
            }
            true
        }
        Err(_) => false,
    };
    let seen = |c: crate::detection::DetectionCounters| c.frames_ok + c.total_frames_dropped();
    if seen(after) != seen(before) + 1 {
        return Err(format!("datagram not counted exactly once ({result:?}): {before:?} -> {after:?}"));
    }
    if ok != (after.frames_ok == before.frames_ok + 1) {
        return Err(format!("verdict {ok} but frames_ok {} -> {}", before.frames_ok, after.frames_ok));
    }
    Ok(ok)
}

/// One configuration text; `Ok(true)` if it loaded. Checks the module's properties.
pub fn check_config(text: &str) -> Result<bool, String> {
    let Ok(c) = RunConfig::from_toml(text, "fuzz") else { return Ok(false) };
    let printed = c.to_toml();
    let again = RunConfig::from_toml(&printed, "printed").map_err(|e| format!("the printed config does not load: {e}\n{printed}"))?;
    if again != c {
        return Err(format!("the printed config loads differently:\n{printed}"));
    }
    let value: toml::Value = toml::from_str(&printed).map_err(|e| format!("the printed config is not TOML: {e}"))?;
    if !all_finite(&value) {
        return Err(format!("a non-finite value got past the loader:\n{printed}"));
    }
    Ok(true)
}

fn all_finite(v: &toml::Value) -> bool {
    match v {
        toml::Value::Float(x) => x.is_finite(),
        toml::Value::Array(a) => a.iter().all(all_finite),
        toml::Value::Table(t) => t.values().all(all_finite),
        _ => true,
    }
}

/// Valid inputs to start mutating from.
pub mod seeds {
    use crate::link::dialect::{self as apm, MavMessage};
    use crate::link::frame::RawFrame;
    use mavlink::MavHeader;

    /// A stream of valid frames: an autopilot heartbeat, attitude, position, a statustext.
    pub fn frames() -> Vec<u8> {
        let h = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
        let msgs = [
            MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: 6 << 16,
                mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
                autopilot: apm::MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                system_status: apm::MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
            MavMessage::ATTITUDE(apm::ATTITUDE_DATA { time_boot_ms: 1000, roll: 0.1, pitch: -0.1, yaw: 1.0, ..Default::default() }),
            MavMessage::LOCAL_POSITION_NED(apm::LOCAL_POSITION_NED_DATA {
                time_boot_ms: 1010,
                x: 1.0,
                y: 2.0,
                z: -10.0,
                vx: 0.5,
                ..Default::default()
            }),
            crate::link::messages::statustext(apm::MavSeverity::MAV_SEVERITY_INFO, "seed"),
        ];
        let mut out = Vec::new();
        for (i, m) in msgs.iter().cycle().take(12).enumerate() {
            out.extend_from_slice(RawFrame::encode_v2(MavHeader { sequence: i as u8, ..h }, m).bytes());
        }
        out
    }

    /// A valid detection datagram (the default camera, a car ahead), captured at `t_s`.
    pub fn detection(t_s: f64) -> Vec<u8> {
        format!(
            r#"{{"t": {t_s:.6}, "w": 640, "h": 480, "detections": [{{"x0": 161, "y0": 188.5, "x1": 480, "y1": 292.5, "score": 0.9, "class": "car", "id": 1}}, {{"x0": 10, "y0": 20, "x1": 40, "y1": 60}}]}}"#
        )
        .into_bytes()
    }

    /// The shipped SITL configuration (every section).
    pub const CONFIG: &str = include_str!("../configs/sitl.toml");
}

/// Mutates `input` in place: 1–8 edits (one edit half the time, so most mutants stay close
/// to valid), each a byte flip, a random byte, an insertion, a
/// deletion, a duplicated slice or (for text) a token from `dictionary` spliced in.
/// With a dictionary (text inputs) the random bytes are printable ASCII, so most mutants
/// get past UTF-8 and the tokenizer into the parser's own checks.
pub fn mutate(rng: &mut Rng, input: &mut Vec<u8>, dictionary: &[&[u8]]) {
    let text = !dictionary.is_empty();
    let byte = |rng: &mut Rng| {
        let b = rng.next_u64() as u8;
        if text { 0x20 + b % 95 } else { b }
    };
    let edits = if rng.next_u64() % 2 == 0 { 1 } else { 1 + (rng.next_u64() % 8) as usize };
    for _ in 0..edits {
        let len = input.len();
        let pos = if len == 0 { 0 } else { (rng.next_u64() % len as u64) as usize };
        match rng.next_u64() % 6 {
            0 if len > 0 => input[pos] ^= 1 << (rng.next_u64() % if text { 7 } else { 8 }),
            1 if len > 0 => input[pos] = byte(rng),
            2 => input.insert(pos, byte(rng)),
            3 if len > 0 => {
                let n = (1 + rng.next_u64() % 8).min((len - pos) as u64) as usize;
                input.drain(pos..pos + n);
            }
            4 if len > 0 => {
                let n = (1 + rng.next_u64() % 16).min((len - pos) as u64) as usize;
                let slice = input[pos..pos + n].to_vec();
                let at = (rng.next_u64() % (input.len() as u64 + 1)) as usize;
                input.splice(at..at, slice);
            }
            _ if !dictionary.is_empty() => {
                let tok = dictionary[(rng.next_u64() % dictionary.len() as u64) as usize];
                input.splice(pos..pos, tok.iter().copied());
            }
            _ => {}
        }
    }
}

/// Tokens that reach deeper into the JSON and TOML parsers than random bytes do.
pub const DICTIONARY: &[&[u8]] = &[
    b"NaN", b"nan", b"inf", b"-inf", b"1e309", b"-1e309", b"1e-400", b"null", b"true", b"[]", b"{}", b"\"", b",", b":",
    b"=", b"\n", b"[link]", b"[runtime]", b"[camera.intrinsics]", b"9007199254740993", b"-0", b"0x10", b"\"t\": ",
    b"\"x0\": ", b"\"w\": ", b"\"detections\": ", b"\xff\xfe", b"\xfd", b"\xfe",
];
