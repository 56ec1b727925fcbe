//! `boxtrack run` on `udpin` with a spoofer on loopback: another port, the autopilot's own
//! system and component ids, valid unsigned frames, HOLD heartbeats at 20 Hz. Before the
//! address lock the last sender won the link (issue 11: 12 of 2365 setpoints reached the
//! real autopilot, 130 override / re-engage cycles). Now the spoofer gets nothing, the
//! supervisor never sees its HOLD, and the real autopilot keeps its setpoint stream.

mod run_fake;

use std::time::{Duration, Instant};

use boxtrack::runtime;
use boxtrack::runtime::supervisor::EngageMode;
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::MavHeader;
use run_fake::*;
use tokio::net::UdpSocket;

const T: Duration = Duration::from_secs(10);
const SPOOF_S: f64 = 3.0;
const PX4_AUTO_LOITER: u32 = (4 << 16) | (3 << 24);

fn hold_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: PX4_AUTO_LOITER,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

#[tokio::test]
async fn a_spoofer_at_another_port_cannot_take_the_udpin_link() {
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..FakeConfig::px4() }).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.link.url = "udpin:127.0.0.1:0".into();
    let run = runtime::start(c).await.unwrap();
    let link_addr = run.link_addr.expect("udpin has a local address");
    fake.talk_to(link_addr).await;
    let _boxes = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    fake.wait_until(T, "engaged by the operator", |s| s.custom_mode == PX4_OFFBOARD && said(s, "engaged")).await;
    fake.wait_until(T, "the lock said", |s| said(s, "link locked to")).await;

    let spoofer = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let start = Instant::now();
    let (mut sent, mut got, mut seq) = (0u32, 0u32, 0u8);
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    let mut buf = vec![0u8; 2048];
    let header = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
    while start.elapsed().as_secs_f64() < SPOOF_S {
        tokio::select! {
            _ = tick.tick() => {
                let frame = boxtrack::link::frame::RawFrame::encode_v2(MavHeader { sequence: seq, ..header }, &hold_heartbeat());
                seq = seq.wrapping_add(1);
                spoofer.send_to(frame.bytes(), link_addr).await.unwrap();
                sent += 1;
            }
            r = spoofer.recv_from(&mut buf) => if r.is_ok() { got += 1 },
        }
    }
    let end = Instant::now();
    assert!(sent >= 50, "the spoofer sent {sent} heartbeats");
    assert_eq!(got, 0, "nothing of boxtrack's reached the spoofer");
    fake.with(|s| {
        assert!(!said(s, "override"), "the supervisor never saw the spoofed HOLD: {:?}", statustexts(s));
        assert!(said(s, "not the autopilot: "), "the drops are said");
        assert_eq!(s.custom_mode, PX4_OFFBOARD);
        let during = s.received.iter().filter(|r| r.at > start && r.at < end && is_setpoint(&r.msg)).count();
        // 50 Hz for SPOOF_S, with room for a loaded machine.
        assert!(during as f64 >= 0.8 * 50.0 * SPOOF_S, "{during} setpoints reached the real autopilot");
    });
    let summary = run.shutdown().await.unwrap();
    assert!(summary.rejected_other_address >= u64::from(sent) * 9 / 10, "{summary:?}");
    assert_eq!(summary.link_peer_moves, 0, "{summary:?}");
}
