//! `boxtrack run` in-process: dry run, hostile input, signing.

mod run_fake;

use std::time::Duration;

use boxtrack::runtime;
use boxtrack::runtime::supervisor::EngageMode;
use boxtrack::tlog::TlogReader;
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use run_fake::*;

const T: Duration = Duration::from_secs(10);

fn temp_path(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("boxtrack-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn heartbeat_in(custom_mode: u32, autopilot: apm::MavAutopilot) -> MavMessage {
    MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

#[tokio::test]
async fn dry_run_sends_only_heartbeats_and_logs_what_it_would_send() {
    let fake = FakeAutopilot::start(FakeConfig::px4()).await;
    let tlog = temp_path("dry.tlog");
    let mut c = config_for(&fake, EngageMode::Auto);
    c.runtime.dry_run = true;
    c.tlog.path = Some(tlog.clone());
    let run = runtime::start(c).await.unwrap();
    let _sender = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    // Four heartbeats: > 3 s, past the 1 s stream and the first mode request's time.
    fake.wait_until(T, "4 heartbeats", |s| s.count(is_heartbeat) >= 4).await;
    let summary = run.shutdown().await.unwrap();
    fake.with(|s| {
        let others: Vec<_> = s.received.iter().filter(|r| !is_heartbeat(&r.msg)).map(|r| &r.msg).collect();
        assert!(others.is_empty(), "dry run sent {others:?}");
    });
    assert_eq!(summary.setpoints_sent, 0);
    assert!(summary.setpoints_dry_run >= 100, "{summary:?}");
    assert!(summary.mode_requests_dry_run >= 1, "{summary:?}");
    let mut setpoints = 0;
    let mut marker = false;
    let mut mode_cmds = 0;
    for rec in TlogReader::open(&tlog).unwrap() {
        let (_, msg) = rec.unwrap().decode().unwrap();
        match msg {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) => setpoints += 1,
            MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap_or("").contains("DRY RUN") => marker = true,
            MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_DO_SET_MODE => mode_cmds += 1,
            _ => {}
        }
    }
    assert!(marker, "the tlog says it is a dry run");
    assert_eq!(setpoints as u64, summary.setpoints_dry_run);
    assert_eq!(mode_cmds as u64, summary.mode_requests_dry_run);
}

#[tokio::test]
async fn hostile_input_changes_counters_and_nothing_else() {
    let cfg = FakeConfig::ardupilot();
    let fake = FakeAutopilot::start(cfg).await;
    let run = runtime::start(config_for(&fake, EngageMode::Manual)).await.unwrap();
    fake.wait_until(T, "ready", |s| statustexts(s).iter().any(|t| t.contains("ready"))).await;
    // Garbage and truncated frames on the link.
    fake.send_bytes(&[0xFD, 0x09, 0x00, 0x00, 0x01, 0x02, 0x03]).await;
    fake.send_bytes(&(0..=255u8).collect::<Vec<_>>()).await;
    // Another system claiming GUIDED: not ours, must not engage.
    let foreign = mavlink::MavHeader { system_id: 9, component_id: 1, sequence: 0 };
    fake.send_as(foreign, &heartbeat_in(APM_GUIDED, apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA), false).await;
    // A camera status from a stranger, and junk detection datagrams.
    let det = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let to = run.detection_addr.unwrap();
    for d in [&b"not json"[..], b"{\"detections\": [{\"x0\": NaN, \"y0\": 1, \"x1\": 2, \"y1\": 3}]}", b"{\"t\": 1.0, \"detections\": []}", &[0xFFu8; 3000][..]] {
        det.send_to(d, to).await.unwrap();
    }
    // Wait for two more of our heartbeats so everything has been processed.
    let n = fake.with(|s| s.count(is_heartbeat));
    fake.wait_until(T, "2 more heartbeats", |s| s.count(is_heartbeat) >= n + 2).await;
    let summary = run.shutdown().await.unwrap();
    assert!(summary.link_garbage_bytes > 0, "{summary:?}");
    assert!(summary.rejected_foreign >= 1, "{summary:?}");
    assert!(summary.detection_dropped >= 3, "{summary:?}");
    assert_eq!(summary.boxes_fused, 0);
    fake.with(|s| {
        let texts = statustexts(s);
        assert!(!texts.iter().any(|t| t.contains("engaged")), "{texts:?}");
        assert_eq!(s.count(is_mode_command), 0);
        assert!(s.count(is_setpoint) > 50, "the stream went on");
    });
}

#[tokio::test]
async fn signing_accepts_signed_and_rejects_unsigned_when_required() {
    let key = [0x5a_u8; 32];
    let key_file = temp_path("key.hex");
    std::fs::write(&key_file, key.iter().map(|b| format!("{b:02x}")).collect::<String>()).unwrap();
    let cfg = FakeConfig { signing_key: Some(key), ..FakeConfig::ardupilot() };
    let fake = FakeAutopilot::start(cfg).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.security.signing_key_file = Some(key_file);
    c.security.require_signed = true;
    let run = runtime::start(c).await.unwrap();
    fake.wait_until(T, "ready (signed heartbeats accepted)", |s| statustexts(s).iter().any(|t| t.contains("ready"))).await;
    // An unsigned heartbeat from the right system in GUIDED: dropped.
    fake.send_as(fake.header(), &heartbeat_in(APM_GUIDED, apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA), false).await;
    let n = fake.with(|s| s.count(is_heartbeat));
    fake.wait_until(T, "2 more heartbeats", |s| s.count(is_heartbeat) >= n + 2).await;
    fake.with(|s| assert!(!statustexts(s).iter().any(|t| t.contains("engaged"))));
    // The same, signed: engaged.
    fake.pilot_sets_mode(APM_GUIDED).await;
    fake.wait_until(T, "engaged", |s| statustexts(s).iter().any(|t| t.contains("engaged"))).await;
    let summary = run.shutdown().await.unwrap();
    assert!(summary.rejected_signing >= 1, "{summary:?}");
    fake.with(|s| {
        assert_eq!(s.rejected_signature, 0, "our frames verify");
        assert!(s.received.iter().all(|r| r.signed), "everything we send is signed");
    });
}

/// Telemetry stops while heartbeats go on (the critical finding): within
/// `pose_max_age_s` of the last sample every setpoint is the hold (velocity mode) or a level
/// attitude (body-rate mode), the GCS hears why, and tracking resumes when telemetry does.
async fn stale_pose_case(mode: boxtrack::runtime::config::CommandMode) {
    use boxtrack::runtime::config::CommandMode;
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..FakeConfig::px4() }).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.runtime.mode = mode;
    c.runtime.lost_s = 60.0;
    let run = runtime::start(c).await.unwrap();
    // A car right of the centre: tracking yaws right.
    let _boxes = DetectionSender::start_offset(run.detection_addr.unwrap(), 50.0, 60.0).await;
    fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
    let n = fake.with(|s| s.count(is_setpoint));
    fake.wait_until(T, "tracking setpoints", |s| s.count(is_setpoint) >= n + 25).await;
    fake.set_telemetry(false);
    let stopped = std::time::Instant::now();
    fake.wait_until(T, "pose stale said", |s| said(s, "pose stale")).await;
    // Judge from 0.5 s after the last sample (pose_max_age_s = 0.3 s, plus the slew).
    let judged_from = stopped + Duration::from_millis(800);
    let n = fake.with(|s| s.count(is_setpoint));
    fake.wait_until(T, "1.5 s more of the stream", |s| s.count(is_setpoint) >= n + 60).await;
    fake.with(|s| {
        let after: Vec<_> = s.received.iter().filter(|r| r.at > judged_from && is_setpoint(&r.msg)).collect();
        assert!(after.len() >= 30, "the stream goes on: {}", after.len());
        for r in after {
            match (&r.msg, mode) {
                (MavMessage::SET_POSITION_TARGET_LOCAL_NED(p), CommandMode::Velocity) => {
                    assert_eq!([p.vx, p.vy, p.vz, p.yaw_rate], [0.0; 4], "stale pose: only the hold");
                }
                (MavMessage::SET_ATTITUDE_TARGET(a), CommandMode::BodyRate) => {
                    assert_eq!(a.type_mask.bits(), 7, "attitude, not rates: {a:?}");
                    let (w, x, y, z) = (a.q[0] as f64, a.q[1] as f64, a.q[2] as f64, a.q[3] as f64);
                    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
                    let (roll, pitch, _) = q.euler_angles();
                    assert!(roll.abs() < 1e-6 && pitch.abs() < 1e-6, "level: {a:?}");
                }
                (m, _) => panic!("unexpected setpoint {m:?}"),
            }
        }
    });
    fake.set_telemetry(true);
    fake.wait_until(T, "resumed", |s| said(s, "resumed")).await;
    let summary = run.shutdown().await.unwrap();
    assert!(summary.stale_pose_setpoints >= 30, "{summary:?}");
    assert_eq!(summary.non_finite_setpoints, 0);
}

#[tokio::test]
async fn telemetry_stopped_with_heartbeats_on_holds_in_velocity_mode() {
    stale_pose_case(boxtrack::runtime::config::CommandMode::Velocity).await;
}

#[tokio::test]
async fn telemetry_stopped_with_heartbeats_on_levels_in_body_rate_mode() {
    stale_pose_case(boxtrack::runtime::config::CommandMode::BodyRate).await;
}
