//! The budget for work (issue: "work that starves the tick"): `boxtrack run` as its own
//! process, with both of its sockets flooded by the most expensive valid input — 300-box
//! detection frames as fast as a loopback sender can make them, and valid autopilot frames
//! on the link — keeps its control tick and its heartbeat on time.
//!
//! It judges the optimised binary, the one that flies: a debug build is ~30× slower per
//! datagram and, flooded at loopback rates, lets the kernel drop the autopilot's own
//! heartbeats from its full socket buffer (link loss, correctly latched). So it is ignored in
//! debug builds and `.ci/run` runs it with `cargo test --release --test run_flood`.

mod run_fake;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use boxtrack::link::dialect::{self as apm, MavMessage};
use run_fake::*;

const BIN: &str = env!("CARGO_BIN_EXE_boxtrack");
const T: Duration = Duration::from_secs(10);
/// How long both sockets are flooded (bounded; loopback only).
const FLOOD: Duration = Duration::from_secs(4);
/// The window judged: the flood's middle, after it has filled every queue.
const SKIP: Duration = Duration::from_millis(500);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[cfg_attr(debug_assertions, ignore = "judges the release binary: cargo test --release --test run_flood")]
async fn flooded_sockets_leave_the_tick_and_the_heartbeat_on_time() {
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..FakeConfig::px4() }).await;
    let det = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let det_port = det.local_addr().unwrap().port();
    drop(det);
    let dir = std::env::temp_dir().join(format!("boxtrack-flood-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let conf = dir.join("flood.toml");
    std::fs::write(&conf, "[runtime]\nengage = \"manual\"\nlost_s = 60.0\n").unwrap();
    let mut child = std::process::Command::new(BIN)
        .args(["run", "--config", conf.to_str().unwrap(), "--link", &fake.url()])
        .args(["--detections", &format!("udp:127.0.0.1:{det_port}")])
        .env("BOXTRACK_LOG", "warn")
        .spawn()
        .unwrap();
    fake.wait_until(T, "engaged", |s| said(s, "engaged")).await;

    // Detections: 300 boxes a frame (the car first, as detectors list by score), flat out.
    let stop = Arc::new(AtomicBool::new(false));
    let det_stop = stop.clone();
    let detections = std::thread::spawn(move || {
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut sent = 0u64;
        let until = Instant::now() + FLOOD;
        while !det_stop.load(Ordering::Relaxed) && Instant::now() < until && sent < 2_000_000 {
            let _ = socket.send_to(&car_in_clutter_datagram(300), ("127.0.0.1", det_port));
            sent += 1;
        }
        sent
    });
    // The link: valid frames of the autopilot (SYS_STATUS: parsed, checked, recorded), from
    // a thread of its own to the runtime's link socket, so the fake autopilot's own tasks
    // (which count what the runtime sends) are not the ones flooding.
    let frame = fake.frame_bytes(&MavMessage::SYS_STATUS(apm::SYS_STATUS_DATA::default()));
    let runtime_link = fake.with(|s| s.peer).expect("the runtime is talking to the fake");
    let link_stop = stop.clone();
    let link = std::thread::spawn(move || {
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut sent = 0u64;
        let until = Instant::now() + FLOOD;
        while !link_stop.load(Ordering::Relaxed) && Instant::now() < until && sent < 5_000_000 {
            let _ = socket.send_to(&frame, runtime_link);
            sent += 1;
        }
        sent
    });
    let t0 = Instant::now();
    tokio::time::sleep(FLOOD).await; // the flood's length, not a synchronisation: the threads stop themselves
    let link_sent = link.join().unwrap();
    stop.store(true, Ordering::Relaxed);
    let det_sent = detections.join().unwrap();
    let (from, to) = (t0 + SKIP, t0 + FLOOD - SKIP);
    let window_s = (to - from).as_secs_f64();
    let (setpoints, heartbeats) = fake.with(|s| {
        let within = |r: &&Rx| r.at >= from && r.at < to;
        (
            s.received.iter().filter(within).filter(|r| is_setpoint(&r.msg)).count(),
            s.received.iter().filter(within).filter(|r| is_heartbeat(&r.msg)).count(),
        )
    });
    unsafe { kill(child.id() as i32, 15) };
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    eprintln!("flood: {det_sent} detection frames, {link_sent} link frames; {setpoints} setpoints, {heartbeats} heartbeats in {window_s:.1} s");
    assert!(det_sent > 1000 && link_sent > 10_000, "the flood must be a flood: {det_sent} / {link_sent}");
    let rate_hz = setpoints as f64 / window_s;
    assert!(rate_hz >= 0.95 * 50.0, "setpoints at {rate_hz:.1} Hz under the flood (control rate 50 Hz)");
    assert!(heartbeats as f64 >= window_s.floor() - 0.0 && heartbeats >= 2, "{heartbeats} heartbeats in {window_s:.1} s");
}

extern "C" {
    fn kill(pid: i32, sig: i32) -> i32;
}
