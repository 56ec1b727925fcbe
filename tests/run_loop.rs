//! `boxtrack run` in-process against the fake autopilot over loopback UDP: what goes on the
//! wire, engagement for both flavours, the override and link-loss rules, coast then hold.

mod run_fake;

use std::time::{Duration, Instant};

use boxtrack::runtime;
use boxtrack::runtime::supervisor::EngageMode;
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use run_fake::*;

const T: Duration = Duration::from_secs(10);

#[tokio::test]
async fn heartbeat_and_setpoints_carry_the_right_fields_at_the_control_rate() {
    let fake = FakeAutopilot::start(FakeConfig { system_id: 42, ..FakeConfig::px4() }).await;
    let run = runtime::start(config_for(&fake, EngageMode::Manual)).await.unwrap();
    fake.wait_until(T, "150 setpoints", |s| s.count(is_setpoint) >= 150).await;
    let summary = run.shutdown().await.unwrap();

    fake.with(|s| {
        let hb = s.received.iter().find(|r| is_heartbeat(&r.msg)).unwrap();
        assert_eq!(hb.header.component_id, 191);
        let MavMessage::HEARTBEAT(h) = &hb.msg else { unreachable!() };
        assert_eq!(h.mavtype, apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(h.autopilot, apm::MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert_eq!(h.base_mode, apm::MavModeFlag::empty());
        // Once the vehicle is known, our heartbeat carries its system id.
        let last_hb = s.received.iter().rev().find(|r| is_heartbeat(&r.msg)).unwrap();
        assert_eq!(last_hb.header.system_id, 42);

        let sps: Vec<_> = s.received.iter().filter(|r| is_setpoint(&r.msg)).collect();
        for r in &sps {
            assert_eq!(r.header.system_id, 42);
            assert_eq!(r.header.component_id, 191);
            let MavMessage::SET_POSITION_TARGET_LOCAL_NED(p) = &r.msg else { panic!("{:?}", r.msg) };
            assert_eq!(p.coordinate_frame, apm::MavFrame::MAV_FRAME_LOCAL_NED);
            assert_eq!(p.type_mask.bits(), 0x05C7);
            assert_eq!((p.target_system, p.target_component), (42, 1));
            assert!([p.vx, p.vy, p.vz, p.yaw_rate].iter().all(|v| v.is_finite()));
        }
        // Rate: count the setpoints in the middle second of the stream.
        let t0 = sps[25].at;
        let n = sps.iter().filter(|r| r.at >= t0 && r.at < t0 + Duration::from_secs(1)).count();
        assert!((40..=60).contains(&n), "{n} setpoints in one second");
        // Manual engagement: never a mode request.
        assert_eq!(s.count(is_mode_command), 0);
    });
    assert!(summary.setpoints_sent >= 150);
    assert_eq!(summary.non_finite_setpoints, 0);
}

async fn auto_engagement(cfg: FakeConfig) {
    let offboard = cfg.offboard_mode();
    let fake = FakeAutopilot::start(cfg).await;
    let run = runtime::start(config_for(&fake, EngageMode::Auto)).await.unwrap();
    fake.wait_until(T, "offboard/GUIDED", |s| s.custom_mode == offboard).await;
    fake.wait_until(T, "setpoints after engagement", |s| {
        let at = s.mode_changes.last().unwrap().at;
        s.received.iter().filter(|r| is_setpoint(&r.msg) && r.at > at).count() >= 20
    })
    .await;
    run.shutdown().await.unwrap();
    fake.with(|s| {
        let first_sp = s.first(is_setpoint).unwrap().at;
        let first_req = s.first(is_mode_command).unwrap().at;
        assert!(first_req.duration_since(first_sp) >= Duration::from_secs(1), "streamed only {:?}", first_req - first_sp);
        assert_eq!(s.count(is_mode_command), 1, "confirmed at the first request");
        assert!(s.mode_changes[0].by_request);
        let texts = statustexts(s);
        assert!(texts.iter().any(|t| t.contains("engaged")), "{texts:?}");
    });
}

#[tokio::test]
async fn auto_engagement_px4_streams_first_then_requests_offboard() {
    auto_engagement(FakeConfig::px4()).await;
}

#[tokio::test]
async fn auto_engagement_ardupilot_streams_first_then_requests_guided() {
    auto_engagement(FakeConfig::ardupilot()).await;
}

#[tokio::test]
async fn auto_engagement_gives_up_after_the_retries() {
    let fake = FakeAutopilot::start(FakeConfig { accept_mode_requests: false, ..FakeConfig::ardupilot() }).await;
    let run = runtime::start(config_for(&fake, EngageMode::Auto)).await.unwrap();
    fake.wait_until(T, "give-up STATUSTEXT", |s| statustexts(s).iter().any(|t| t.contains("gave up"))).await;
    run.shutdown().await.unwrap();
    fake.with(|s| assert_eq!(s.count(is_mode_command), 3));
}

/// Setpoints received more than one control period (plus loopback slack) after `at`.
fn setpoints_after(s: &State, at: Instant) -> usize {
    let grace = Duration::from_millis(20 + 15);
    s.received.iter().filter(|r| is_setpoint(&r.msg) && r.at > at + grace).count()
}

fn turning(sp: &[f32; 4]) -> bool {
    sp[3].abs() > 1e-3
}

#[tokio::test]
async fn pilot_override_stops_commanding_and_the_operator_can_switch_back() {
    for cfg in [FakeConfig::px4(), FakeConfig::ardupilot()] {
        let (offboard, manual, px4) = (cfg.offboard_mode(), cfg.manual_mode(), cfg.flavour == Flavour::Px4);
        let fake = FakeAutopilot::start(cfg).await;
        if px4 {
            assert!(!fake.pilot_sets_mode(offboard).await, "PX4 refuses offboard without a stream");
        }
        let run = runtime::start(config_for(&fake, EngageMode::Auto)).await.unwrap();
        // The car sits right of the image centre: tracking setpoints turn right.
        let _boxes = DetectionSender::start_offset(run.detection_addr.unwrap(), 50.0, 60.0).await;
        fake.wait_until(T, "engaged", |s| s.custom_mode == offboard && said(s, "engaged")).await;
        let engaged = Instant::now();
        fake.wait_until(T, "turning setpoints", |s| velocity_setpoints_after(s, engaged).iter().any(turning)).await;

        assert!(fake.pilot_sets_mode(manual).await);
        let at = Instant::now();
        fake.wait_until(T, "override statustext", |s| said(s, "override")).await;
        // Three heartbeats after the override (≥ 2 s to look at).
        fake.wait_until(T, "3 heartbeats after the override", |s| {
            s.received.iter().filter(|r| is_heartbeat(&r.msg) && r.at > at).count() >= 3
        })
        .await;
        fake.with(|s| {
            let grace = at + Duration::from_millis(35);
            let after = velocity_setpoints_after(s, grace);
            assert!(after.len() > 50, "the proof-of-life stream goes on ({} setpoints)", after.len());
            assert!(after.iter().all(|sp| *sp == [0.0; 4]), "only exact zeros after the override");
            assert_eq!(s.count(is_mode_command), 1, "no mode request after the override");
        });
        // The operator switches back (PX4 accepts it because the stream is live), and the
        // vehicle gets tracking setpoints again; boxtrack still requests nothing.
        assert!(fake.pilot_sets_mode(offboard).await, "the autopilot accepts the operator's switch");
        let back = Instant::now();
        fake.wait_until(T, "re-engaged", |s| said(s, "re-engaged")).await;
        fake.wait_until(T, "turning setpoints after re-engagement", |s| {
            velocity_setpoints_after(s, back).iter().any(turning)
        })
        .await;
        let summary = run.shutdown().await.unwrap();
        fake.with(|s| assert_eq!(s.count(is_mode_command), 1));
        assert!(summary.proof_of_life_sent > 50, "{summary:?}");
    }
}

#[tokio::test]
async fn latched_in_offboard_is_silent_and_the_zeros_resume_outside_it() {
    // Lost action `none`: boxtrack falls silent while the vehicle is still in offboard (a
    // setpoint there would fly; the autopilot's offboard-loss failsafe must act). Once the
    // vehicle has left offboard the zeros resume, and the operator's switch back works.
    let cfg = FakeConfig::px4();
    let (offboard, manual) = (cfg.offboard_mode(), cfg.manual_mode());
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..cfg }).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.runtime.lost_action = boxtrack::runtime::supervisor::LostAction::None;
    c.runtime.coast_s = 0.3;
    c.runtime.lost_s = 0.3;
    let run = runtime::start(c).await.unwrap();
    let boxes = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
    drop(boxes);
    fake.wait_until(T, "handed to the autopilot", |s| said(s, "handed to autopilot")).await;
    let silent = Instant::now();
    // Silent while in offboard (the autopilot's offboard-loss failsafe applies).
    fake.wait_until(T, "2 heartbeats", |s| s.received.iter().filter(|r| is_heartbeat(&r.msg) && r.at > silent).count() >= 2).await;
    fake.with(|s| assert_eq!(setpoints_after(s, silent), 0));
    // The failsafe (here: the pilot) leaves offboard; the zeros resume, the switch back works.
    assert!(fake.pilot_sets_mode(manual).await);
    let left = Instant::now();
    fake.wait_until(T, "proof of life", |s| setpoints_after(s, left) >= 10).await;
    fake.with(|s| assert!(velocity_setpoints_after(s, left).iter().all(|sp| *sp == [0.0; 4])));
    assert!(fake.pilot_sets_mode(offboard).await);
    fake.wait_until(T, "re-engaged", |s| said(s, "re-engaged")).await;
    run.shutdown().await.unwrap();
    fake.with(|s| assert_eq!(s.count(is_mode_command), 0));
}

#[tokio::test]
async fn link_loss_stops_and_the_return_stays_disengaged() {
    let cfg = FakeConfig::ardupilot();
    let (offboard, manual) = (cfg.offboard_mode(), cfg.manual_mode());
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..cfg }).await;
    let run = runtime::start(config_for(&fake, EngageMode::Manual)).await.unwrap();
    fake.wait_until(T, "engaged", |s| statustexts(s).iter().any(|t| t.contains("engaged"))).await;
    fake.set_heartbeats(false);
    fake.wait_until(T, "link-lost statustext", |s| statustexts(s).iter().any(|t| t.contains("link lost"))).await;
    let lost = Instant::now();
    fake.set_heartbeats(true);
    // The vehicle is back, still in GUIDED: three of our heartbeats later, still silent.
    fake.wait_until(T, "3 heartbeats after the return", |s| {
        s.received.iter().filter(|r| is_heartbeat(&r.msg) && r.at > lost).count() >= 3
    })
    .await;
    fake.with(|s| assert_eq!(setpoints_after(s, lost), 0));
    // The operator re-engages (away and back).
    fake.pilot_sets_mode(manual).await;
    fake.pilot_sets_mode(offboard).await;
    let back = Instant::now();
    fake.wait_until(T, "setpoints after re-engagement", |s| setpoints_after(s, back) >= 10).await;
    run.shutdown().await.unwrap();
    fake.with(|s| assert_eq!(s.count(is_mode_command), 0));
}

#[tokio::test]
async fn detections_track_then_coast_then_hold() {
    let cfg = FakeConfig::px4();
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..cfg }).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.runtime.lost_s = 30.0;
    let run = runtime::start(c).await.unwrap();
    fake.wait_until(T, "telemetry flowing", |s| s.count(is_setpoint) >= 10).await;
    let sender = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    fake.wait_until(T, "tracking", |s| statustexts(s).iter().any(|t| t.contains("tracking"))).await;
    let tracking = Instant::now();
    fake.wait_until(T, "50 setpoints while tracking", |s| {
        s.received.iter().filter(|r| is_setpoint(&r.msg) && r.at > tracking).count() >= 50
    })
    .await;
    drop(sender);
    fake.wait_until(T, "lost", |s| statustexts(s).iter().any(|t| t.contains("lost"))).await;
    let lost = Instant::now();
    // While lost: the zero-velocity hold, slewed down by the envelope from whatever the
    // vehicle was doing when the target was lost (through the coast it stands back as the
    // prediction's uncertainty grows, so it may be moving).
    let zero = |sp: &[f32; 4]| sp.iter().all(|v| v.abs() < 1e-3);
    fake.wait_until(T, "the zero-velocity hold", |s| velocity_setpoints_after(s, lost).last().is_some_and(zero)).await;
    let summary = run.shutdown().await.unwrap();
    fake.with(|s| {
        let texts = statustexts(s);
        let pos = |w: &str| texts.iter().position(|t| t.contains(w)).unwrap_or_else(|| panic!("no {w:?} in {texts:?}"));
        assert!(pos("tracking") < pos("coasting") && pos("coasting") < pos("lost"), "{texts:?}");
        // From the loss on, the speed only falls (a slew down, never a new command), and the
        // hold, once reached, is kept.
        let after = velocity_setpoints_after(s, lost + Duration::from_millis(35));
        let speed = |sp: &[f32; 4]| sp[..3].iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(after.windows(2).all(|w| speed(&w[1]) <= speed(&w[0]) + 1e-4), "{after:?}");
        let first_zero = after.iter().position(zero).expect("the hold");
        assert!(after[first_zero..].iter().all(zero), "{after:?}");
    });
    assert!(summary.boxes_fused >= 40, "{summary:?}");
    assert!(summary.latency.count() >= 20, "boxes act at once: {summary:?}");
    assert_eq!(summary.non_finite_setpoints, 0);
}
