//! The UDP detection source over loopback: valid datagrams arrive as frames in order, bad
//! ones only move counters, and a full channel drops (and counts) instead of blocking.

use std::time::Duration;

use boxtrack::camera::Intrinsics;
use boxtrack::detection::udp::UdpSource;
use boxtrack::detection::{DetectionConfig, DropReason, TimeSource};
use boxtrack::link::connection::unix_now_s;
use tokio::net::UdpSocket;
use tokio::time::timeout;

const T: Duration = Duration::from_secs(5);

fn cfg() -> DetectionConfig {
    DetectionConfig { bind: "127.0.0.1:0".into(), channel_capacity: 2, ..Default::default() }
}

fn datagram(t: f64, x0: f64) -> String {
    format!(r#"{{"t": {t:.6}, "w": 640, "h": 480, "detections": [{{"x0": {x0}, "y0": 100, "x1": 300, "y1": 200, "id": 1}}]}}"#)
}

#[tokio::test]
async fn valid_frames_arrive_and_bad_ones_are_counted() {
    let source = UdpSource::bind(cfg(), &Intrinsics::default()).await.unwrap();
    let addr = source.local_addr().unwrap();
    assert!(addr.ip().is_loopback());
    let (mut frames, handle) = source.spawn();
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();

    let now = unix_now_s();
    for d in [
        datagram(now, 10.0),
        "garbage".to_owned(),
        datagram(now - 5.0, 10.0), // stale
        r#"{"w": 1280, "h": 720, "detections": []}"#.to_owned(),
        format!(r#"{{"t": {:.6}, "detections": [{{"x0": NaN, "y0": 1, "x1": 2, "y1": 3}}]}}"#, now + 0.001),
    ] {
        sender.send_to(d.as_bytes(), addr).await.unwrap();
    }
    let first = timeout(T, frames.recv()).await.unwrap().unwrap();
    assert_eq!(first.time_source, TimeSource::Capture);
    assert_eq!(first.boxes.len(), 1);
    assert_eq!(first.boxes[0].bbox.x0, 10.0);
    let second = timeout(T, frames.recv()).await.unwrap().unwrap();
    assert!(second.boxes.is_empty(), "the NaN box is dropped, the frame kept");

    let c = handle.counters().validation;
    assert_eq!(c.frames_ok, 2);
    assert_eq!(c.frames_dropped(DropReason::Malformed), 1);
    assert_eq!(c.frames_dropped(DropReason::Stale), 1);
    assert_eq!(c.frames_dropped(DropReason::SizeMismatch), 1);
    assert_eq!(c.boxes_dropped(DropReason::NonFinite), 1);
    handle.task.abort();
}

#[tokio::test]
async fn a_full_channel_drops_and_counts() {
    let mut source = UdpSource::bind(cfg(), &Intrinsics::default()).await.unwrap();
    let addr = source.local_addr().unwrap();
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    // Direct use without the channel first.
    let now = unix_now_s();
    sender.send_to(datagram(now, 5.0).as_bytes(), addr).await.unwrap();
    let f = timeout(T, source.next_frame()).await.unwrap().unwrap();
    assert_eq!(f.boxes[0].bbox.x0, 5.0);

    let (mut frames, handle) = source.spawn();
    // Capacity 2, nobody reading: 5 valid frames → 3 dropped. The sixth datagram is a marker
    // we wait for through the counters (it is malformed, so it is counted, not queued).
    for k in 0..5 {
        sender.send_to(datagram(now + 0.001 * (k + 1) as f64, 10.0 + k as f64).as_bytes(), addr).await.unwrap();
    }
    sender.send_to(b"end", addr).await.unwrap();
    timeout(T, async {
        while handle.counters().validation.frames_dropped(DropReason::Malformed) == 0 {
            tokio::task::yield_now().await;
        }
    })
    .await
    .expect("the source never processed the marker");
    assert_eq!(handle.counters().channel_full, 3);
    let a = frames.recv().await.unwrap();
    let b = frames.recv().await.unwrap();
    assert_eq!((a.boxes[0].bbox.x0, b.boxes[0].bbox.x0), (10.0, 11.0), "the oldest two were kept, in order");
    handle.task.abort();
}

/// A second sender on loopback at 5 000 datagrams/s (5 000 in all) while the real detector
/// sends 100 frames at 100 Hz: every real frame that arrives is accepted, whether the noise
/// is refused by `allow_from` or judged on its own clock.
async fn noisy_neighbour(allow_real: bool) {
    let real = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let noisy = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let real_addr = real.local_addr().unwrap();
    let allow_from = if allow_real { vec![real_addr.to_string()] } else { Vec::new() };
    let mut source = UdpSource::bind(DetectionConfig { allow_from, ..cfg() }, &Intrinsics::default()).await.unwrap();
    let addr = source.local_addr().unwrap();
    const NOISE: u64 = 5_000;
    const REAL: u64 = 100;
    let noise = tokio::spawn(async move {
        // 5 per millisecond tick: 5 k/s, bounded in count (and so in time, about 1 s)
        let mut tick = tokio::time::interval(Duration::from_millis(1));
        for _ in 0..NOISE / 5 {
            tick.tick().await;
            for _ in 0..5 {
                noisy.send_to(br#"{"detections": []}"#, addr).await.unwrap();
            }
        }
    });
    let detector = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        for k in 0..REAL {
            tick.tick().await;
            real.send_to(datagram(unix_now_s(), 10.0 + k as f64).as_bytes(), addr).await.unwrap();
        }
    });
    let real_count = |s: &UdpSource| s.senders().into_iter().find(|c| c.from == Some(real_addr));
    timeout(Duration::from_secs(20), async {
        while real_count(&source).is_none_or(|c| c.frames_ok + c.frames_dropped < REAL) {
            source.recv_one().await.unwrap();
        }
    })
    .await
    .expect("the real detector's frames did not all arrive");
    let c = real_count(&source).unwrap();
    assert_eq!((c.frames_ok, c.frames_dropped), (REAL, 0), "every real frame accepted");
    detector.await.unwrap();
    noise.await.unwrap();
    let counters = source.counters();
    if allow_real {
        assert!(counters.frames_dropped(DropReason::NotAllowed) > 0, "the noise was refused: {counters:?}");
        assert_eq!(counters.frames_ok, REAL);
    } else {
        assert_eq!(counters.frames_dropped(DropReason::OutOfOrder), 0, "{counters:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_noisy_second_sender_refused_by_allow_from_leaves_every_real_frame() {
    noisy_neighbour(true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_noisy_second_sender_without_t_never_moves_the_real_detectors_clock() {
    noisy_neighbour(false).await;
}
