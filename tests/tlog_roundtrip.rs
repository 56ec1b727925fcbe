//! The tlog: what is written is read back exactly (by us and by pymavlink), a torn tail is
//! tolerated, and records of detections and estimates survive the trip.

use std::path::PathBuf;
use std::process::Command;

use boxtrack::camera::BoxPx;
use boxtrack::controller::Setpoint;
use boxtrack::detection::{Candidate, Frame, TimeSource};
use boxtrack::estimator::{Estimate, StateCovariance, StateVector};
use boxtrack::geometry::Frame as EstFrame;
use boxtrack::link::dialect::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA,
};
use boxtrack::link::frame::RawFrame;
use boxtrack::link::messages::{self, Target};
use boxtrack::tlog::records::{FusionCode, RecordDecoder, Recorder};
use boxtrack::tlog::{TlogReader, TlogWriter};
use mavlink::{MAVLinkV2MessageRaw, MavHeader, SigningConfig, SigningData};
use nalgebra::{Rotation3, Vector3};

const T0_US: u64 = 1_765_584_000_000_000;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("boxtrack-tlog-it-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    let _ = std::fs::remove_file(&p);
    p
}

fn from_autopilot(seq: u8, msg: &MavMessage) -> Vec<u8> {
    RawFrame::encode_v2(MavHeader { system_id: 1, component_id: 1, sequence: seq }, msg).bytes().to_vec()
}

fn autopilot_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 393_216,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn estimate() -> Estimate {
    Estimate {
        t_s: 0.0,
        frame: EstFrame::Level,
        x: StateVector::from_element(0.1),
        P: StateCovariance::identity(),
        R_ne: Rotation3::identity(),
        r_q_ned_m: Vector3::new(10.0, 2.0, 0.0),
        v_q_ned_mps: Vector3::new(1.0, 0.0, 0.0),
        v_q_e_mps: Vector3::zeros(),
        velocity_confident: false,
        range_m: 10.2,
        q_diag: StateVector::zeros(),
        p_manoeuvre: None,
        P_size_pos_m2: nalgebra::Matrix3::zeros(),
    }
}

/// Writes a mixed log; returns the (timestamp, bytes) of every record in order.
fn write_mixed_log(path: &PathBuf) -> Vec<(u64, Vec<u8>)> {
    let mut w = TlogWriter::create(path).unwrap();
    let mut expect = Vec::new();
    let mut t = T0_US;
    let put_frame = |w: &mut TlogWriter, bytes: Vec<u8>, expect: &mut Vec<(u64, Vec<u8>)>, t: &mut u64| {
        w.write_frame(*t, &bytes).unwrap();
        expect.push((*t, bytes));
        *t += 20_000;
    };
    // Telemetry in, as received.
    for k in 0..10u8 {
        put_frame(&mut w, from_autopilot(3 * k, &autopilot_heartbeat()), &mut expect, &mut t);
        let att = MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: 1000 + 20 * k as u32, roll: 0.01, pitch: -0.02, yaw: 1.0, rollspeed: 0.0, pitchspeed: 0.0, yawspeed: 0.1 });
        put_frame(&mut w, from_autopilot(3 * k + 1, &att), &mut expect, &mut t);
        let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { time_boot_ms: 1000 + 20 * k as u32, x: k as f32, y: 0.0, z: -10.0, vx: 1.0, vy: 0.0, vz: 0.0 });
        put_frame(&mut w, from_autopilot(3 * k + 2, &pos), &mut expect, &mut t);
    }
    // A MAVLink 1 frame and a signed frame, as a link may carry them.
    let mut v1 = Vec::new();
    mavlink::write_v1_msg(&mut v1, MavHeader { system_id: 1, component_id: 1, sequence: 99 }, &autopilot_heartbeat()).unwrap();
    put_frame(&mut w, v1, &mut expect, &mut t);
    let signer = SigningData::from_config(SigningConfig::new([9; 32], 0, true, false));
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(MavHeader { system_id: 1, component_id: 1, sequence: 100 }, &autopilot_heartbeat());
    signer.sign_message(&mut raw);
    put_frame(&mut w, raw.raw_bytes().to_vec(), &mut expect, &mut t);
    // Our own traffic out.
    let sp = Setpoint { v_ned_mps: Vector3::new(0.5, 0.0, 0.0), yaw_rate_radps: 0.0 };
    let ours = |seq: u8, m: &MavMessage| {
        RawFrame::encode_v2(MavHeader { system_id: 1, component_id: 191, sequence: seq }, m).bytes().to_vec()
    };
    put_frame(&mut w, ours(0, &messages::heartbeat()), &mut expect, &mut t);
    put_frame(&mut w, ours(1, &messages::velocity_setpoint(Target::autopilot(1), 5, &sp).unwrap()), &mut expect, &mut t);
    // Records: a frame with a target, one without, and an estimate.
    let rec = Recorder::new(T0_US);
    let cand = Candidate { bbox: BoxPx { x0: 100.0, y0: 120.0, x1: 420.0, y1: 230.0 }, score: 0.5, class: None, id: Some(4) };
    let with = Frame { t_capture_unix_s: (t as f64) * 1e-6 - 0.05, t_receipt_unix_s: t as f64 * 1e-6, time_source: TimeSource::Capture, boxes: vec![cand] };
    let without = Frame { boxes: vec![], t_capture_unix_s: with.t_capture_unix_s + 0.02, ..with.clone() };
    let mut msgs = rec.detection(&with, Some(0), 640.0, 480.0);
    msgs.extend(rec.detection(&without, None, 640.0, 480.0));
    msgs.extend(rec.estimate(t, &estimate(), Some(1.5), FusionCode::Fused));
    for m in &msgs {
        let f = w.write_record(t, 1, m).unwrap();
        expect.push((t, f.bytes().to_vec()));
        t += 1_000;
    }
    w.finish().unwrap();
    expect
}

#[test]
fn every_record_reads_back_exactly() {
    let path = tmp("mixed.tlog");
    let expect = write_mixed_log(&path);
    let mut reader = TlogReader::open(&path).unwrap();
    let got: Vec<(u64, Vec<u8>)> = reader.by_ref().map(|r| r.map(|r| (r.t_unix_us, r.frame)).unwrap()).collect();
    assert!(!reader.truncated_tail());
    assert_eq!(got.len(), expect.len());
    assert_eq!(got, expect);
    // Every record decodes (CRC checked), and the detections come back.
    let mut dec = RecordDecoder::new();
    let mut detections = Vec::new();
    for r in TlogReader::open(&path).unwrap() {
        let (header, msg) = r.unwrap().decode().unwrap();
        if header.component_id == 191 {
            detections.extend(dec.push(&msg));
        }
    }
    assert_eq!(detections.len(), 2);
    assert_eq!(detections[0].bbox, Some(BoxPx { x0: 100.0, y0: 120.0, x1: 420.0, y1: 230.0 }));
    assert_eq!(detections[0].id, Some(4));
    assert_eq!(detections[1].bbox, None);
}

#[test]
fn a_truncated_tail_is_tolerated_at_every_cut() {
    let path = tmp("full.tlog");
    let expect = write_mixed_log(&path);
    let bytes = std::fs::read(&path).unwrap();
    // Record boundaries.
    let mut ends = Vec::new();
    let mut at = 0;
    for (_, f) in &expect {
        at += 8 + f.len();
        ends.push(at);
    }
    assert_eq!(at, bytes.len(), "no padding, no header");
    for cut in (0..bytes.len()).step_by(7) {
        let complete = ends.iter().filter(|&&e| e <= cut).count();
        let mut r = TlogReader::new(&bytes[..cut]);
        let n = r.by_ref().collect::<Result<Vec<_>, _>>().unwrap().len();
        assert_eq!(n, complete, "cut at {cut}");
        assert_eq!(r.truncated_tail(), !ends.contains(&cut) && cut > 0, "cut at {cut}");
    }
}

#[test]
fn flushed_records_survive_a_writer_that_never_finishes() {
    // GIVEN a writer killed after a flush (no Drop, no finish: as after SIGKILL)
    let path = tmp("killed.tlog");
    let mut w = TlogWriter::create(&path).unwrap();
    for k in 0..50u8 {
        w.write_frame(T0_US + k as u64, &from_autopilot(k, &autopilot_heartbeat())).unwrap();
    }
    w.flush().unwrap();
    w.write_frame(T0_US + 99, &from_autopilot(99, &autopilot_heartbeat())).unwrap();
    std::mem::forget(w);
    // THEN every flushed record is there and whole, and nothing else
    let records: Vec<_> = TlogReader::open(&path).unwrap().map(|r| r.unwrap()).collect();
    assert_eq!(records.len(), 50);
    assert!(records.iter().all(|r| r.decode().is_ok()));
}

fn python() -> String {
    std::env::var("BOXTRACK_PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn pymavlink_reads_what_we_write() {
    let path = tmp("pymavlink.tlog");
    let expect = write_mixed_log(&path);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/read_tlog.py");
    let out = Command::new(python())
        .arg(script)
        .arg(&path)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (set BOXTRACK_PYTHON to a Python with pymavlink): {e}", python()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{} tests/py/read_tlog.py failed ({}); pymavlink is required (pip install -r sitl/requirements.txt, \
         then set BOXTRACK_PYTHON):\n{stderr}",
        python(),
        out.status
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("read_tlog.py prints JSON");
    let count = |k: &str| report["types"][k].as_u64().unwrap_or(0);
    let named = |k: &str| report["named"][k].as_u64().unwrap_or(0);
    assert_eq!(report["total"].as_u64(), Some(expect.len() as u64), "{report}");
    assert_eq!(report["bad_data"].as_u64(), Some(0), "{report}");
    assert_eq!(count("HEARTBEAT"), 10 + 2 + 1, "{report}"); // autopilot ×10, v1, signed, ours
    assert_eq!(count("ATTITUDE"), 10);
    assert_eq!(count("LOCAL_POSITION_NED"), 10);
    assert_eq!(count("SET_POSITION_TARGET_LOCAL_NED"), 1);
    assert_eq!(count("CAMERA_TRACKING_IMAGE_STATUS"), 1);
    assert_eq!(named("DEBUG_VECT:DET_TIME"), 2);
    assert_eq!(named("DEBUG_VECT:DET_BOX0"), 1);
    assert_eq!(named("DEBUG_VECT:TGT_POS"), 1);
    assert_eq!(named("NAMED_VALUE_FLOAT:TGT_NIS"), 1);
    assert_eq!(named("NAMED_VALUE_INT:TGT_FUSE"), 1);
    let first = report["first_time_s"].as_f64().unwrap();
    assert!((first - T0_US as f64 * 1e-6).abs() < 1e-3, "pymavlink sees our big-endian µs timestamps: {first}");
    if report["mavlogdump"]["available"].as_bool() == Some(true) {
        assert_eq!(report["mavlogdump"]["messages"].as_u64(), Some(expect.len() as u64), "{report}");
    }
}
