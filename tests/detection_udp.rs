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
