//! The MAVLink connection over loopback UDP and TCP: what goes out is what the builders made,
//! bad input only moves counters, signing and the system filter hold.
//!
//! Every socket is on 127.0.0.1 with port 0; every await has a timeout.

use std::time::Duration;

use boxtrack::controller::Setpoint;
use boxtrack::link::connection::{open, LinkConfig, LinkError, LinkRx, LinkTx, Received};
use boxtrack::link::flavour::AutopilotConfig;
use boxtrack::link::signing::SecurityConfig;
use boxtrack::link::dialect::{
    MavAutopilot, MavFrame, MavMessage, MavModeFlag, MavSeverity, MavState, MavType, HEARTBEAT_DATA,
};
use boxtrack::link::frame::RawFrame;
use boxtrack::link::messages::{self, Target};
use mavlink::{MAVLinkV2MessageRaw, MavHeader, SigningConfig, SigningData};
use nalgebra::Vector3;
use tokio::net::UdpSocket;
use tokio::time::timeout;

const T: Duration = Duration::from_secs(5);

fn autopilot_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

fn frame_from(sys: u8, comp: u8, seq: u8, msg: &MavMessage) -> Vec<u8> {
    RawFrame::encode_v2(MavHeader { system_id: sys as u32, component_id: comp, sequence: seq }, msg).bytes().to_vec()
}

fn text(s: &str) -> MavMessage {
    messages::statustext(MavSeverity::MAV_SEVERITY_INFO, s)
}

async fn recv(rx: &mut LinkRx) -> Received {
    timeout(T, rx.recv()).await.expect("recv timed out").expect("recv failed")
}

/// The `[autopilot]` section locking system `id` (`None`: the first autopilot heard).
fn autopilot(id: Option<u8>) -> AutopilotConfig {
    AutopilotConfig { system_id: id.unwrap_or(0), ..Default::default() }
}

fn url(url: String) -> LinkConfig {
    LinkConfig { url, ..Default::default() }
}

/// A link in `udpin` mode on 127.0.0.1:0 and a fake autopilot socket.
async fn udpin_link(ap: AutopilotConfig, security: SecurityConfig) -> (LinkRx, LinkTx, UdpSocket, std::net::SocketAddr) {
    let link = url("udpin:127.0.0.1:0".into());
    let (rx, tx) = timeout(T, open(&link, &ap, &security)).await.unwrap().unwrap();
    let addr = rx.local_addr().unwrap();
    let ap = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    (rx, tx, ap, addr)
}

async fn recv_datagram(sock: &UdpSocket) -> Vec<u8> {
    let mut buf = vec![0u8; 2048];
    let (n, _) = timeout(T, sock.recv_from(&mut buf)).await.expect("no datagram").unwrap();
    buf.truncate(n);
    buf
}

#[tokio::test]
async fn udpout_sends_heartbeat_and_setpoint_exactly_as_built() {
    let ap = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let url_ = format!("udpout:{}", ap.local_addr().unwrap());
    let (mut rx, mut tx) = timeout(T, open(&url(url_), &autopilot(Some(42)), &SecurityConfig::default())).await.unwrap().unwrap();

    let sent_hb = timeout(T, tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    let sp = Setpoint { v_ned_mps: Vector3::new(1.0, -0.5, 0.2), yaw_rate_radps: 0.1 };
    let msg = messages::velocity_setpoint(tx.target().unwrap(), 10, &sp).unwrap();
    let sent_sp = timeout(T, tx.send(&msg)).await.unwrap().unwrap();

    let got_hb = recv_datagram(&ap).await;
    let got_sp = recv_datagram(&ap).await;
    assert_eq!(got_hb, sent_hb.frame.bytes(), "send returns the exact bytes on the wire");
    assert_eq!(got_sp, sent_sp.frame.bytes());

    let hb = RawFrame::from_bytes(&got_hb).unwrap();
    assert_eq!((hb.system_id(), hb.component_id(), hb.sequence()), (42, 191, 0));
    let MavMessage::HEARTBEAT(h) = hb.decode().unwrap() else { panic!("not a heartbeat") };
    assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
    assert_eq!(h.base_mode.bits(), 0);

    let spf = RawFrame::from_bytes(&got_sp).unwrap();
    assert_eq!(spf.sequence(), 1, "our own sequence counter");
    let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = spf.decode().unwrap() else { panic!() };
    assert_eq!(d.type_mask.bits(), 1479);
    assert_eq!(d.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
    assert_eq!((d.target_system, d.target_component), (42, 1));
    assert_eq!((d.vx, d.vy, d.vz, d.yaw_rate), (1.0, -0.5, 0.2, 0.1));
    assert_eq!(tx.counters().frames, 2);

    // The autopilot answers to the port we sent from.
    ap.send_to(&frame_from(42, 1, 0, &autopilot_heartbeat()), tx.local_addr().unwrap()).await.unwrap();
    assert!(matches!(recv(&mut rx).await.msg, MavMessage::HEARTBEAT(_)));
}

#[tokio::test]
async fn recv_verdict_reports_rejected_frames_too() {
    use boxtrack::link::inbound::Rejection;
    let (mut rx, _tx, ap, addr) = udpin_link(autopilot(Some(1)), SecurityConfig::default()).await;
    ap.send_to(&frame_from(2, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    ap.send_to(&frame_from(1, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    let v = timeout(T, rx.recv_verdict()).await.unwrap().unwrap();
    assert_eq!(v.outcome.unwrap_err(), Rejection::OtherSystem(2));
    assert_eq!(v.frame.system_id(), 2);
    let v = timeout(T, rx.recv_verdict()).await.unwrap().unwrap();
    assert!(v.outcome.unwrap().from_autopilot);
}

#[tokio::test]
async fn udpin_learns_the_autopilot_and_replies_to_it() {
    let (mut rx, mut tx, ap, addr) = udpin_link(autopilot(None), SecurityConfig::default()).await;
    assert!(matches!(tx.send(&messages::heartbeat()).await, Err(LinkError::NoPeerYet)));
    assert!(tx.target().is_none());

    ap.send_to(&frame_from(3, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    let r = recv(&mut rx).await;
    assert!(matches!(r.msg, MavMessage::HEARTBEAT(_)) && r.from_autopilot);
    assert_eq!(rx.autopilot_system_id(), Some(3));
    assert_eq!(tx.target(), Some(Target { system: 3, component: 1 }));

    let sent = timeout(T, tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    let got = recv_datagram(&ap).await;
    assert_eq!(got, sent.frame.bytes());
    assert_eq!(RawFrame::from_bytes(&got).unwrap().system_id(), 3, "our header uses the vehicle's system id");
}

#[tokio::test]
async fn garbage_and_crc_errors_only_move_counters() {
    let (mut rx, _tx, ap, addr) = udpin_link(autopilot(Some(1)), SecurityConfig::default()).await;
    let garbage = [0x00u8, 0x13, 0x37, 0x42, 0x99];
    let mut corrupt = frame_from(1, 1, 0, &text("corrupt me"));
    let last = corrupt.len() - 3;
    corrupt[last] ^= 0xFF;
    let good = frame_from(1, 1, 1, &text("good"));
    ap.send_to(&garbage, addr).await.unwrap();
    ap.send_to(&corrupt, addr).await.unwrap();
    // A truncated frame, then a good one in the same datagram: only the truncation is lost.
    let mut mixed = good[..good.len() - 4].to_vec();
    mixed.extend_from_slice(&frame_from(1, 1, 2, &text("after")));
    ap.send_to(&mixed, addr).await.unwrap();
    ap.send_to(&good, addr).await.unwrap();

    let first = recv(&mut rx).await;
    let MavMessage::STATUSTEXT(s) = &first.msg else { panic!("{:?}", first.msg) };
    assert_eq!(s.text.to_str().unwrap(), "after");
    let second = recv(&mut rx).await;
    assert_eq!(second.frame.bytes(), &good[..]);

    let c = rx.counters();
    assert_eq!(c.datagrams, 4);
    // At least the corrupted frame and the truncated one (whose CRC is cut off); more if a
    // 0xFD inside them (STATUSTEXT's id is 253 = 0xFD) was tried as a candidate too.
    assert!(c.parser.crc_errors >= 2, "{c:?}");
    assert!(c.parser.garbage_bytes >= (garbage.len() + corrupt.len()) as u64, "{c:?}");
    assert_eq!(c.parser.frames, 2);
    assert_eq!(c.inbound.accepted, 2);
}

#[tokio::test]
async fn frames_from_another_system_are_dropped() {
    let (mut rx, _tx, ap, addr) = udpin_link(autopilot(None), SecurityConfig::default()).await;
    ap.send_to(&frame_from(9, 1, 0, &text("before any autopilot")), addr).await.unwrap();
    ap.send_to(&frame_from(1, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    ap.send_to(&frame_from(2, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    ap.send_to(&frame_from(1, 100, 0, &text("camera")), addr).await.unwrap();
    assert!(matches!(recv(&mut rx).await.msg, MavMessage::HEARTBEAT(_)));
    let cam = recv(&mut rx).await;
    assert_eq!((cam.header.system_id, cam.header.component_id, cam.from_autopilot), (1, 100, false));
    let c = rx.counters().inbound;
    assert_eq!((c.before_autopilot, c.other_system, c.accepted), (1, 1, 2));
}

fn key_file(key: &[u8; 32]) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("boxtrack-link-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("signing.key");
    let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::write(&path, hex + "\n").unwrap();
    path
}

fn signed_frame(signer: &SigningData, sys: u8, seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(MavHeader { system_id: sys as u32, component_id: 1, sequence: seq }, msg);
    signer.sign_message(&mut raw);
    raw.raw_bytes().to_vec()
}

#[tokio::test]
async fn signing_required_accepts_signed_rejects_unsigned_and_signs_outgoing() {
    let key = [0x5Au8; 32];
    let security = SecurityConfig { signing_key_file: Some(key_file(&key)), require_signed: true, link_id: 0 };
    let (mut rx, mut tx, ap, addr) = udpin_link(autopilot(None), security).await;
    let signer = SigningData::from_config(SigningConfig::new(key, 1, true, false));
    let wrong = SigningData::from_config(SigningConfig::new([0x11; 32], 1, true, false));

    ap.send_to(&frame_from(1, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    ap.send_to(&signed_frame(&wrong, 1, 1, &autopilot_heartbeat()), addr).await.unwrap();
    ap.send_to(&signed_frame(&signer, 1, 2, &autopilot_heartbeat()), addr).await.unwrap();
    let r = recv(&mut rx).await;
    assert!(r.frame.is_signed());
    assert_eq!(r.header.sequence, 2);
    let c = rx.counters().inbound;
    assert_eq!((c.unsigned_rejected, c.bad_signature, c.accepted), (1, 1, 1));

    // Outgoing frames are signed with our key: a receiver with the key verifies them.
    let sent = timeout(T, tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    let got = recv_datagram(&ap).await;
    assert_eq!(got, sent.frame.bytes());
    let frame = RawFrame::from_bytes(&got).unwrap();
    assert!(frame.is_signed());
    let verifier = SigningData::from_config(SigningConfig::new(key, 0, false, false));
    assert!(verifier.verify_signature(&frame.to_v2_raw().unwrap()));
}

#[tokio::test]
async fn tcpout_reassembles_a_byte_stream() {
    use tokio::io::AsyncWriteExt;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let link = url(format!("tcpout:{}", listener.local_addr().unwrap()));
    let (ap, security) = (autopilot(None), SecurityConfig::default());
    let (link, accepted) = tokio::join!(open(&link, &ap, &security), listener.accept());
    let (mut rx, mut tx) = link.unwrap();
    let (mut server, _) = accepted.unwrap();

    let mut stream = vec![0xAAu8, 0xBB];
    stream.extend(frame_from(1, 1, 0, &autopilot_heartbeat()));
    stream.extend(frame_from(1, 1, 1, &text("split across writes")));
    for chunk in stream.chunks(7) {
        server.write_all(chunk).await.unwrap();
        server.flush().await.unwrap();
    }
    assert!(matches!(recv(&mut rx).await.msg, MavMessage::HEARTBEAT(_)));
    let MavMessage::STATUSTEXT(s) = recv(&mut rx).await.msg else { panic!() };
    assert_eq!(s.text.to_str().unwrap(), "split across writes");
    assert_eq!(rx.counters().parser.garbage_bytes, 2);

    let sent = timeout(T, tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    let mut buf = vec![0u8; sent.frame.bytes().len()];
    use tokio::io::AsyncReadExt;
    timeout(T, server.read_exact(&mut buf)).await.unwrap().unwrap();
    assert_eq!(buf, sent.frame.bytes());

    drop(server);
    assert!(matches!(timeout(T, rx.recv()).await.unwrap(), Err(LinkError::Closed)));
}

/// A TCP peer that accepts and never reads: once the socket buffers are full, a send fails
/// with `WriteTimeout` (transient) instead of hanging; if that frame was torn, the write side
/// is closed and the peer's byte stream is every sent frame whole, then the torn prefix, then
/// EOF (never a frame following half of another).
#[tokio::test]
async fn tcpout_send_to_a_peer_that_never_reads_times_out() {
    use tokio::io::AsyncReadExt;
    // A small receive buffer on the peer so the buffers fill after a few hundred kB at most.
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    sock.bind("127.0.0.1:0".parse().unwrap()).unwrap();
    let listener = sock.listen(1).unwrap();
    let link = LinkConfig { write_timeout_s: 0.05, ..url(format!("tcpout:{}", listener.local_addr().unwrap())) };
    let (ap, security) = (autopilot(Some(1)), SecurityConfig::default());
    let (link, accepted) = tokio::join!(open(&link, &ap, &security), listener.accept());
    let (rx, mut tx) = link.unwrap();
    let (mut peer, _) = accepted.unwrap();

    // The outer timeout is a safety net for a hang (the bug), not a timing assertion.
    let msg = text("filling the socket buffers of a peer that does not read");
    let (sent, err) = timeout(Duration::from_secs(120), async {
        let mut sent = Vec::new();
        loop {
            match tx.send(&msg).await {
                Ok(f) => sent.extend_from_slice(f.frame.bytes()),
                Err(e) => return (sent, e),
            }
        }
    })
    .await
    .expect("send hung: no write timeout");
    let LinkError::WriteTimeout { written, len, .. } = err else { panic!("expected WriteTimeout, got {err:?}") };
    assert!(err.is_transient());
    assert!(written < len);
    assert_eq!(tx.counters().timeouts, 1);

    let next = timeout(T, tx.send(&msg)).await.expect("second send hung").unwrap_err();
    if written > 0 {
        // Torn: the write side is closed for good, and that is not transient.
        assert!(matches!(next, LinkError::WriteClosed), "{next:?}");
        assert!(!next.is_transient());
    } else {
        // Nothing went out: the stream is intact and still full.
        assert!(matches!(next, LinkError::WriteTimeout { written: 0, .. }), "{next:?}");
    }

    // What the peer got: every frame reported sent, whole and in order, then at most the torn
    // prefix, then EOF.
    drop((rx, tx));
    let mut got = Vec::new();
    timeout(Duration::from_secs(60), peer.read_to_end(&mut got)).await.expect("peer read hung").unwrap();
    assert_eq!(got.len(), sent.len() + written);
    assert!(got[..sent.len()] == sent[..], "the stream differs from the frames sent");
}

/// `Link::close` puts both halves down (sends fail at once, transiently; receives never
/// complete), and a reconnect through `connector()` resumes on a fresh TCP connection with
/// the autopilot still identified, our sequence counter and every counter kept.
#[tokio::test]
async fn a_closed_tcp_link_is_reopened_whole() {
    use boxtrack::link::connection::Link;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let cfg = url(format!("tcpout:{}", listener.local_addr().unwrap()));
    let (ap, security) = (autopilot(None), SecurityConfig::default());
    let (link, accepted) = tokio::join!(Link::open(&cfg, &ap, &security, 3.0), listener.accept());
    let mut link = link.unwrap();
    let (mut server, _) = accepted.unwrap();
    server.write_all(&frame_from(4, 1, 0, &autopilot_heartbeat())).await.unwrap();
    // Half a frame, then the server goes away: the half must not prefix the next stream.
    let half = frame_from(4, 1, 1, &text("torn by the hangup"));
    server.write_all(&half[..half.len() / 2]).await.unwrap();
    assert!(matches!(recv(&mut link.rx).await.msg, MavMessage::HEARTBEAT(_)));
    drop(server);
    assert!(matches!(timeout(T, link.rx.recv()).await.unwrap(), Err(LinkError::Closed)));

    link.close();
    assert!(link.is_down());
    let e = timeout(T, link.tx.send(&messages::heartbeat())).await.unwrap().unwrap_err();
    assert!(matches!(e, LinkError::Down) && e.is_transient(), "{e:?}");
    assert!(timeout(Duration::from_millis(50), link.rx.recv()).await.is_err(), "a down link never yields");

    let (t, accepted) = tokio::join!(link.connector().connect(), listener.accept());
    link.resume(t.unwrap());
    let (mut server, _) = accepted.unwrap();
    assert!(!link.is_down());
    assert_eq!(link.rx.autopilot_system_id(), Some(4), "the identified autopilot survives");
    server.write_all(&frame_from(4, 1, 2, &text("after the reopen"))).await.unwrap();
    let MavMessage::STATUSTEXT(s) = recv(&mut link.rx).await.msg else { panic!("not a statustext") };
    assert_eq!(s.text.to_str().unwrap(), "after the reopen");
    let sent = timeout(T, link.tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    assert_eq!(sent.frame.sequence(), 0, "a send refused while down takes no sequence number");
    let mut buf = vec![0u8; sent.frame.bytes().len()];
    timeout(T, server.read_exact(&mut buf)).await.unwrap().unwrap();
    assert_eq!(buf, sent.frame.bytes());
    let (rx, tx) = (link.rx.counters(), link.tx.counters());
    assert_eq!((rx.closes, rx.reopens, tx.down), (1, 1, 1));
    assert_eq!(rx.parser.garbage_bytes, (half.len() / 2) as u64, "the torn half is thrown away, counted");
}

/// udpin: replies are locked to the autopilot's address. A spoofer at another port, same
/// system id, valid unsigned frames, cannot move them nor get a frame accepted; after the
/// real autopilot's silence (`peer_silence`) the address may move, and that is said.
#[tokio::test]
async fn udpin_locks_replies_to_the_autopilot_address() {
    use boxtrack::link::connection::{Link, LinkNotice};
    use boxtrack::link::inbound::Rejection;
    let cfg = url("udpin:127.0.0.1:0".into());
    let mut link = Link::open(&cfg, &autopilot(None), &SecurityConfig::default(), 0.3).await.unwrap();
    let addr = link.rx.local_addr().unwrap();
    let real = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let spoof = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    real.send_to(&frame_from(1, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    assert!(recv(&mut link.rx).await.from_autopilot);
    assert_eq!(link.rx.take_notice(), Some(LinkNotice::PeerLocked(real.local_addr().unwrap())));

    for seq in 0..5 {
        spoof.send_to(&frame_from(1, 1, seq, &autopilot_heartbeat()), addr).await.unwrap();
        let v = timeout(T, link.rx.recv_verdict()).await.unwrap().unwrap();
        assert_eq!(v.outcome.unwrap_err(), Rejection::OtherAddress(spoof.local_addr().unwrap()));
        // The real autopilot keeps talking: its address stays locked.
        real.send_to(&frame_from(1, 1, seq + 1, &text("real")), addr).await.unwrap();
        assert!(matches!(recv(&mut link.rx).await.msg, MavMessage::STATUSTEXT(_)));
    }
    // Said once for this address (not per frame), counted per frame.
    assert!(matches!(link.rx.take_notice(), Some(LinkNotice::OtherAddress { dropped: 1, .. })));
    assert_eq!(link.rx.take_notice(), None);
    assert_eq!(link.rx.counters().other_address, 5);
    timeout(T, link.tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    let _ = recv_datagram(&real).await; // the reply went to the real autopilot
    let mut buf = [0u8; 512];
    assert!(timeout(Duration::from_millis(50), spoof.recv_from(&mut buf)).await.is_err(), "nothing to the spoofer");

    // The old address falls silent past peer_silence (0.3 s): a new one is accepted, and said.
    tokio::time::sleep(Duration::from_millis(400)).await; // the silence under test
    spoof.send_to(&frame_from(1, 1, 9, &autopilot_heartbeat()), addr).await.unwrap();
    assert!(recv(&mut link.rx).await.from_autopilot);
    assert!(matches!(link.rx.take_notice(), Some(LinkNotice::PeerMoved { signed: false, .. })));
    assert_eq!(link.rx.counters().peer_moves, 1);
    timeout(T, link.tx.send(&messages::heartbeat())).await.unwrap().unwrap();
    let _ = recv_datagram(&spoof).await;
}

/// udpin with a key: a verified signed frame from the autopilot moves the address at once.
#[tokio::test]
async fn udpin_a_signed_autopilot_frame_moves_the_address_at_once() {
    use boxtrack::link::connection::{Link, LinkNotice};
    let key = [3u8; 32];
    let dir = std::env::temp_dir().join(format!("boxtrack-lock-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key_file = dir.join("key");
    std::fs::write(&key_file, key).unwrap();
    let security = SecurityConfig { signing_key_file: Some(key_file), ..Default::default() };
    let cfg = url("udpin:127.0.0.1:0".into());
    let mut link = Link::open(&cfg, &autopilot(Some(1)), &security, 30.0).await.unwrap();
    let addr = link.rx.local_addr().unwrap();
    let (a, b) = (UdpSocket::bind("127.0.0.1:0").await.unwrap(), UdpSocket::bind("127.0.0.1:0").await.unwrap());
    a.send_to(&frame_from(1, 1, 0, &autopilot_heartbeat()), addr).await.unwrap();
    recv(&mut link.rx).await;
    let signer = SigningData::from_config(SigningConfig::new(key, 0, true, false));
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(MavHeader { system_id: 1, component_id: 1, sequence: 1 }, &autopilot_heartbeat());
    signer.sign_message(&mut raw);
    b.send_to(raw.raw_bytes(), addr).await.unwrap();
    recv(&mut link.rx).await;
    let _ = link.rx.take_notice();
    assert!(matches!(link.rx.take_notice(), Some(LinkNotice::PeerMoved { signed: true, .. })));
}
