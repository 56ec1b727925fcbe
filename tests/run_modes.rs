//! `boxtrack run` in-process against the fake autopilot, end to end for what the unit tests
//! cover only in parts: body-rate mode (SET_ATTITUDE_TARGET per flavour), the camera's
//! CAMERA_TRACKING_IMAGE_STATUS as the detection source, and the lost actions `land` and
//! `return` (sent after `lost_s` while engaged; never when not engaged or after an override).

mod run_fake;

use std::time::{Duration, Instant};

use boxtrack::controller::body_rate::ThrustSemantics;
use boxtrack::detection::DetectionSource;
use boxtrack::link::dialect::{self as apm, MavMessage};
use boxtrack::runtime;
use boxtrack::runtime::config::{CommandMode, RunConfig};
use boxtrack::runtime::supervisor::{EngageMode, LostAction};
use run_fake::*;

const T: Duration = Duration::from_secs(10);

/// The fake whose operator switches to offboard/GUIDED as soon as boxtrack streams.
async fn engaged_fake(cfg: FakeConfig) -> FakeAutopilot {
    FakeAutopilot::start(FakeConfig { operator_engages: true, ..cfg }).await
}

fn heartbeats_after(s: &State, at: Instant) -> usize {
    s.received.iter().filter(|r| is_heartbeat(&r.msg) && r.at > at).count()
}

fn attitude_targets(s: &State) -> Vec<(Instant, apm::SET_ATTITUDE_TARGET_DATA)> {
    s.received
        .iter()
        .filter_map(|r| match &r.msg {
            MavMessage::SET_ATTITUDE_TARGET(a) => Some((r.at, a.clone())),
            _ => None,
        })
        .collect()
}

// ---- body-rate mode -------------------------------------------------------------------

async fn body_rate_case(fake_cfg: FakeConfig, thrust: Option<ThrustSemantics>, hold_thrust: f32) {
    let what = format!("{:?} thrust {thrust:?}", fake_cfg.flavour);
    let fake = engaged_fake(fake_cfg).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.runtime.mode = CommandMode::BodyRate;
    c.body_rate.hover_thrust = 0.62;
    c.body_rate.thrust = thrust;
    let run = runtime::start(c).await.unwrap();
    // The hold stream of a level, stationary vehicle: level, no rates, the hold thrust.
    fake.wait_until(T, "30 attitude targets", |s| attitude_targets(s).len() >= 30).await;
    fake.with(|s| {
        for (_, a) in attitude_targets(s).iter().skip(5) {
            assert_eq!(a.type_mask.bits(), 128, "{what}: attitude ignored, rates and thrust used");
            assert_eq!(a.q, [1.0, 0.0, 0.0, 0.0]);
            assert_eq!((a.target_system, a.target_component), (1, 1));
            assert!((a.thrust - hold_thrust).abs() < 1e-4, "{what}: hold thrust {}", a.thrust);
            for w in [a.body_roll_rate, a.body_pitch_rate, a.body_yaw_rate] {
                assert!(w.abs() < 1e-3, "{what}: {a:?}");
            }
        }
    });
    // A car right of the centre: the tracking setpoints yaw right (FRD: positive z rate).
    let _boxes = DetectionSender::start_offset(run.detection_addr.unwrap(), 50.0, 60.0).await;
    fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
    let tracking = Instant::now();
    fake.wait_until(T, "turning right", |s| {
        attitude_targets(s).iter().any(|(at, a)| *at > tracking && a.body_yaw_rate > 0.01)
    })
    .await;
    let summary = run.shutdown().await.unwrap();
    fake.with(|s| {
        assert_eq!(s.count(|m| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))), 0, "{what}");
        for (_, a) in attitude_targets(s) {
            assert_eq!(a.type_mask.bits(), 128);
            assert!((0.0..=1.0).contains(&a.thrust), "{what}: {a:?}");
            assert!([a.body_roll_rate, a.body_pitch_rate, a.body_yaw_rate].iter().all(|w| w.is_finite()));
        }
    });
    assert_eq!(summary.non_finite_setpoints, 0);
}

#[tokio::test]
async fn body_rate_px4_normalised_thrust() {
    body_rate_case(FakeConfig::px4(), None, 0.62).await;
}

#[tokio::test]
async fn body_rate_ardupilot_climb_rate_thrust_unless_configured_normalised() {
    // ArduPilot's default: thrust is a climb rate, 0.5 holds whatever the hover thrust is.
    body_rate_case(FakeConfig::ardupilot(), None, 0.5).await;
    // GUID_OPTIONS bit 3: real thrust, as PX4.
    body_rate_case(FakeConfig::ardupilot(), Some(ThrustSemantics::Normalised), 0.62).await;
}

// ---- the camera as the detection source -------------------------------------------------

fn tracking_status(dx_px: f64) -> MavMessage {
    let [x0, y0, x1, y1] = car_box(dx_px);
    let (w, h) = (640.0, 480.0);
    MavMessage::CAMERA_TRACKING_IMAGE_STATUS(apm::CAMERA_TRACKING_IMAGE_STATUS_DATA {
        point_x: ((x0 + x1) / 2.0 / w) as f32,
        point_y: ((y0 + y1) / 2.0 / h) as f32,
        radius: f32::NAN,
        rec_top_x: (x0 / w) as f32,
        rec_top_y: (y0 / h) as f32,
        rec_bottom_x: (x1 / w) as f32,
        rec_bottom_y: (y1 / h) as f32,
        tracking_status: apm::CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
        tracking_mode: apm::CameraTrackingMode::CAMERA_TRACKING_MODE_RECTANGLE,
        target_data: apm::CameraTrackingTargetData::CAMERA_TRACKING_TARGET_DATA_IN_STATUS,
    })
}

#[tokio::test]
async fn camera_tracking_status_drives_tracking_and_other_components_are_ignored() {
    let fake = engaged_fake(FakeConfig::px4()).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.detection.source = DetectionSource::Camera;
    c.detection.camera_component = 100;
    let run = runtime::start(c).await.unwrap();
    assert!(run.detection_addr.is_none(), "no UDP socket for the camera source");
    fake.wait_until(T, "ready", |s| said(s, "ready") && s.count(is_setpoint) >= 10).await;
    // Our camera (component 100) sees the car on the right; another component (99) reports
    // a box on the left, which must change nothing.
    let n = 150;
    let mut pace = tokio::time::interval(Duration::from_millis(20));
    for _ in 0..n {
        pace.tick().await;
        fake.send_from_component(100, &tracking_status(60.0)).await;
        fake.send_from_component(99, &tracking_status(-120.0)).await;
    }
    let done = Instant::now();
    fake.wait_until(T, "2 heartbeats", |s| heartbeats_after(s, done) >= 2).await;
    let summary = run.shutdown().await.unwrap();
    assert_eq!(summary.detection_datagrams, n, "{summary:?}");
    assert_eq!(summary.detection_dropped, 0, "{summary:?}");
    assert!(summary.boxes_fused >= n / 2, "{summary:?}");
    assert!(summary.rejected_foreign >= n, "component 99 ignored: {summary:?}");
    assert!(summary.latency.count() >= n / 2, "statuses trigger setpoints at once: {summary:?}");
    fake.with(|s| {
        assert!(said(s, "tracking"));
        let sps = velocity_setpoints_after(s, done - Duration::from_secs(2));
        assert!(sps.iter().any(|sp| sp[3] > 0.01), "turning right, towards our camera's box");
        assert!(!sps.iter().any(|sp| sp[3] < -0.01), "never left, towards component 99's box");
    });
}

// ---- lost actions -----------------------------------------------------------------------

/// Short timings: coast 0.3 s after the last box, then lost for 0.5 s before the action.
fn lost_config(fake: &FakeAutopilot, action: LostAction) -> RunConfig {
    let mut c = config_for(fake, EngageMode::Manual);
    c.runtime.lost_action = action;
    c.runtime.coast_s = 0.3;
    c.runtime.lost_s = 0.5;
    c
}

/// Boxes until tracking, then none.
async fn track_then_lose(fake: &FakeAutopilot, run: &runtime::RunHandle) {
    let boxes = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
    fake.wait_until(T, "20 setpoints", |s| s.count(is_setpoint) >= 20).await;
    drop(boxes);
}

fn first_text_index(s: &State, what: &str) -> Option<usize> {
    s.received.iter().position(|r| matches!(&r.msg, MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap_or("").contains(what)))
}

async fn lost_action_while_engaged(cfg: FakeConfig, action: LostAction, params: (f32, f32, f32), mode_after: u32) {
    let what = format!("{:?} {action:?}", cfg.flavour);
    let fake = engaged_fake(cfg).await;
    let run = runtime::start(lost_config(&fake, action)).await.unwrap();
    fake.wait_until(T, "engaged", |s| said(s, "engaged")).await;
    track_then_lose(&fake, &run).await;
    fake.wait_until(T, "the mode command", |s| s.count(is_mode_command) >= 1).await;
    fake.wait_until(T, "handed to the autopilot", |s| said(s, "handed to autopilot")).await;
    let handed = Instant::now();
    fake.wait_until(T, "2 heartbeats", |s| heartbeats_after(s, handed) >= 2).await;
    run.shutdown().await.unwrap();
    fake.with(|s| {
        assert_eq!(s.count(is_mode_command), 1, "{what}: one request, confirmed by the heartbeat");
        let i_cmd = s.received.iter().position(|r| is_mode_command(&r.msg)).unwrap();
        let MavMessage::COMMAND_LONG(c) = &s.received[i_cmd].msg else { panic!("{what}: not COMMAND_LONG") };
        assert_eq!(c.command, apm::MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!((c.param1, c.param2, c.param3), params, "{what}");
        assert_eq!((c.target_system, c.target_component), (1, 1));
        // After the target was lost and the lost time ran out, not before.
        let i_lost = first_text_index(s, "target lost").expect("lost statustext");
        let i_action = first_text_index(s, "lost action").expect("lost action statustext");
        assert!(i_lost < i_action && i_action < i_cmd, "{what}: lost {i_lost}, action {i_action}, command {i_cmd}");
        assert_eq!(s.custom_mode, mode_after, "{what}");
        // The operator's handover, then only boxtrack's own request.
        assert_eq!(s.mode_changes.iter().filter(|m| !m.by_request).count(), 1, "{what}");
        // Handed over: only the exact-zero proof of life, which LAND / RTL ignore.
        let after = velocity_setpoints_after(s, handed + Duration::from_millis(35));
        assert!(!after.is_empty() && after.iter().all(|sp| *sp == [0.0; 4]), "{what}: {after:?}");
    });
}

#[tokio::test]
async fn lost_action_land_px4() {
    lost_action_while_engaged(FakeConfig::px4(), LostAction::Land, (1.0, 4.0, 6.0), PX4_AUTO_LAND).await;
}

#[tokio::test]
async fn lost_action_return_px4() {
    lost_action_while_engaged(FakeConfig::px4(), LostAction::Return, (1.0, 4.0, 5.0), (4 << 16) | (5 << 24)).await;
}

#[tokio::test]
async fn lost_action_land_ardupilot() {
    lost_action_while_engaged(FakeConfig::ardupilot(), LostAction::Land, (1.0, 9.0, 0.0), APM_LAND).await;
}

#[tokio::test]
async fn lost_action_return_ardupilot() {
    lost_action_while_engaged(FakeConfig::ardupilot(), LostAction::Return, (1.0, 6.0, 0.0), 6).await;
}

/// After the target is lost, three heartbeats (≥ 2 s, four times `lost_s`) without any mode
/// command or lost action.
async fn assert_no_lost_action(fake: &FakeAutopilot, run: runtime::RunHandle, what: &str) {
    fake.wait_until(T, "target lost", |s| said(s, "target lost")).await;
    let lost = Instant::now();
    fake.wait_until(T, "3 heartbeats", |s| heartbeats_after(s, lost) >= 3).await;
    run.shutdown().await.unwrap();
    fake.with(|s| {
        assert_eq!(s.count(is_mode_command), 0, "{what}");
        assert!(!said(s, "lost action"), "{what}: {:?}", statustexts(s));
    });
}

#[tokio::test]
async fn lost_action_never_when_not_engaged() {
    for action in [LostAction::Land, LostAction::Return] {
        // The pilot flies POSCTL: boxtrack streams (ignored) but the vehicle is not its.
        let fake = FakeAutopilot::start(FakeConfig::px4()).await;
        let run = runtime::start(lost_config(&fake, action)).await.unwrap();
        track_then_lose(&fake, &run).await;
        assert_no_lost_action(&fake, run, &format!("{action:?}")).await;
        fake.with(|s| assert!(!said(s, "engaged")));
    }
}

#[tokio::test]
async fn lost_action_never_after_an_override() {
    for action in [LostAction::Land, LostAction::Return] {
        let cfg = FakeConfig::ardupilot();
        let manual = cfg.manual_mode();
        let fake = engaged_fake(cfg).await;
        let run = runtime::start(lost_config(&fake, action)).await.unwrap();
        fake.wait_until(T, "engaged", |s| said(s, "engaged")).await;
        let boxes = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
        fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
        // The pilot takes over while boxtrack is tracking; then the target goes.
        assert!(fake.pilot_sets_mode(manual).await);
        fake.wait_until(T, "override", |s| said(s, "override")).await;
        drop(boxes);
        assert_no_lost_action(&fake, run, &format!("{action:?}")).await;
    }
}
