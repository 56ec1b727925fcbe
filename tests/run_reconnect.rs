//! `boxtrack run` when the link's transport fails in flight: a serial device that hangs up
//! (a pty whose other end, socat, exits and comes back) and a TCP server that drops the
//! connection and re-accepts. boxtrack must stay alive, latch link loss and say so, reopen
//! by itself, and track again only after the operator's edge into offboard.
//!
//! Both bridges carry boxtrack's byte stream to the UDP fake autopilot (`run_fake`), one
//! frame per datagram, and the fake's datagrams back into the stream.

mod run_fake;

use std::io::BufRead;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use boxtrack::link::frame::FrameParser;
use boxtrack::runtime;
use boxtrack::runtime::config::RunConfig;
use boxtrack::runtime::supervisor::EngageMode;
use run_fake::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, UdpSocket};

const T: Duration = Duration::from_secs(10);
/// How long the transport stays broken: long enough for several reopen attempts to fail
/// (0.1 + 0.2 + 0.4 s of backoff).
const OUTAGE: Duration = Duration::from_millis(900);

fn turning(sp: &[f32; 4]) -> bool {
    sp[3].abs() > 1e-3
}

fn setpoints_after(s: &State, at: Instant) -> usize {
    s.received.iter().filter(|r| r.at > at && is_setpoint(&r.msg)).count()
}

/// The flight both tests fly: engaged and tracking, the transport breaks (`cut`), stays
/// broken for `OUTAGE`, comes back (`restore`); boxtrack must say the loss and the
/// reopening, stay silent while the vehicle is still in offboard, send the proof of life
/// once the operator leaves offboard, and track again after the operator's switch back.
async fn fly_through_a_link_failure<B: Bridge>(fake: &FakeAutopilot, mut bridge: B, cfg: RunConfig) {
    let (offboard, manual) = (PX4_OFFBOARD, PX4_POSCTL);
    let run = runtime::start(cfg).await.unwrap();
    let _boxes = DetectionSender::start_offset(run.detection_addr.unwrap(), 50.0, 60.0).await;
    fake.wait_until(T, "engaged by the operator", |s| s.custom_mode == offboard && said(s, "engaged")).await;
    let engaged = Instant::now();
    fake.wait_until(T, "turning setpoints", |s| velocity_setpoints_after(s, engaged).iter().any(turning)).await;

    bridge.cut().await;
    let cut = Instant::now();
    tokio::time::sleep(OUTAGE).await; // the fault's duration, not a synchronisation
    bridge.restore().await;
    fake.wait_until(T, "link reopened", |s| said(s, "link reopened")).await;
    fake.wait_until(T, "the link loss said after reopening", |s| said(s, "link lost")).await;
    // Two heartbeats from the fake after the reopening: boxtrack has seen the vehicle still
    // in offboard, and sends nothing there (a setpoint would fly; latched).
    let reopened = Instant::now();
    fake.wait_until(T, "2 heartbeats after reopening", |s| {
        s.received.iter().filter(|r| is_heartbeat(&r.msg) && r.at > reopened).count() >= 2
    })
    .await;
    fake.with(|s| assert_eq!(setpoints_after(s, cut), 0, "nothing streamed into offboard after the loss"));

    // The operator's edge: out of offboard (the zeros resume), and back in.
    assert!(fake.pilot_sets_mode(manual).await);
    let left = Instant::now();
    fake.wait_until(T, "proof of life", |s| setpoints_after(s, left) >= 10).await;
    fake.with(|s| assert!(velocity_setpoints_after(s, left).iter().all(|sp| *sp == [0.0; 4])));
    assert!(fake.pilot_sets_mode(offboard).await, "PX4 accepts offboard: the stream is live");
    let back = Instant::now();
    fake.wait_until(T, "re-engaged", |s| said(s, "re-engaged")).await;
    fake.wait_until(T, "tracking setpoints after re-engagement", |s| {
        velocity_setpoints_after(s, back).iter().any(turning)
    })
    .await;

    let summary = run.shutdown().await.expect("the run ends cleanly at shutdown, not at the failure");
    assert!(summary.link_failures >= 1 && summary.link_reopens >= 1, "{summary:?}");
    assert!(summary.link_reopen_failures >= 1, "the outage outlasted the first attempts: {summary:?}");
    assert!(summary.sends_while_down >= 1, "heartbeats went on being attempted: {summary:?}");
    bridge.cut().await;
}

trait Bridge {
    async fn cut(&mut self);
    async fn restore(&mut self);
}

/// Frames from a byte stream to the fake, one per datagram; the fake's datagrams back.
async fn pump<R, W>(mut r: R, mut w: W, fake: SocketAddr)
where
    R: tokio::io::AsyncRead + Unpin,
    W: tokio::io::AsyncWrite + Unpin,
{
    let udp = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    udp.connect(fake).await.unwrap();
    let mut parser = FrameParser::new();
    let (mut buf, mut dgram) = (vec![0u8; 4096], vec![0u8; 4096]);
    loop {
        tokio::select! {
            n = r.read(&mut buf) => {
                let Ok(n @ 1..) = n else { return };
                parser.push(&buf[..n]);
                while let Some(f) = parser.next_frame(false) {
                    let _ = udp.send(f.bytes()).await;
                }
            }
            n = udp.recv(&mut dgram) => {
                let Ok(n) = n else { continue };
                if w.write_all(&dgram[..n]).await.is_err() {
                    return;
                }
            }
        }
    }
}

/// A loopback TCP server in front of the fake: `cut` drops the connection and the listener
/// (connects are refused meanwhile), `restore` listens again on the same port.
struct TcpBridge {
    addr: SocketAddr,
    fake: SocketAddr,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl TcpBridge {
    async fn start(fake: SocketAddr) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        Self { addr, fake, task: Some(tokio::spawn(Self::serve(listener, fake))) }
    }

    async fn serve(listener: TcpListener, fake: SocketAddr) {
        loop {
            let Ok((stream, _)) = listener.accept().await else { return };
            let (r, w) = stream.into_split();
            pump(r, w, fake).await;
        }
    }
}

impl Bridge for TcpBridge {
    async fn cut(&mut self) {
        if let Some(t) = self.task.take() {
            t.abort();
            let _ = t.await;
        }
    }

    async fn restore(&mut self) {
        let listener = TcpListener::bind(self.addr).await.expect("the port is free again (SO_REUSEADDR)");
        self.task = Some(tokio::spawn(Self::serve(listener, self.fake)));
    }
}

/// socat between a pty (`PTY,link=…`) and the fake; `cut` ends socat (SIGTERM: it closes
/// the master, so boxtrack's reads fail as on a USB-serial unplug, and removes the link),
/// `restore` starts it again on the same path.
struct PtyBridge {
    path: std::path::PathBuf,
    fake: SocketAddr,
    child: Option<std::process::Child>,
}

impl PtyBridge {
    fn available() -> bool {
        std::process::Command::new("socat").arg("-V").output().is_ok_and(|o| o.status.success())
    }

    async fn start(path: std::path::PathBuf, fake: SocketAddr) -> Self {
        let mut b = Self { path, fake, child: None };
        b.restore().await;
        b
    }
}

impl Bridge for PtyBridge {
    async fn cut(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            tokio::task::spawn_blocking(move || c.wait()).await.unwrap().unwrap();
        }
    }

    async fn restore(&mut self) {
        let mut child = std::process::Command::new("socat")
            .args(["-d", "-d"])
            .arg(format!("PTY,link={},raw,echo=0", self.path.display()))
            .arg(format!("UDP:{}", self.fake))
            .stdin(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("socat starts");
        // Ready when socat says it has entered its transfer loop (the pty and its link exist).
        let stderr = child.stderr.take().unwrap();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        std::thread::spawn(move || {
            let mut ready_tx = Some(ready_tx);
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                if line.contains("starting data transfer loop") {
                    if let Some(t) = ready_tx.take() {
                        let _ = t.send(());
                    }
                }
            }
        });
        tokio::time::timeout(T, ready_rx).await.expect("socat ready in time").expect("socat ready");
        self.child = Some(child);
    }
}

impl Drop for PtyBridge {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn config(url: String, fake: &FakeAutopilot) -> RunConfig {
    let mut c = config_for(fake, EngageMode::Manual);
    c.link.url = url;
    c
}

#[tokio::test]
async fn tcp_server_drops_and_reaccepts_mid_flight() {
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..FakeConfig::px4() }).await;
    let bridge = TcpBridge::start(fake.addr).await;
    let cfg = config(format!("tcpout:{}", bridge.addr), &fake);
    fly_through_a_link_failure(&fake, bridge, cfg).await;
}

#[tokio::test]
async fn serial_pty_hangs_up_and_comes_back_mid_flight() {
    if !PtyBridge::available() {
        assert!(std::env::var_os("CI").is_none(), "socat is needed in CI (.ci/run installs it)");
        eprintln!("SKIPPED: socat not installed");
        return;
    }
    let dir = std::env::temp_dir().join(format!("boxtrack-pty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("ttyFC");
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..FakeConfig::px4() }).await;
    let bridge = PtyBridge::start(path.clone(), fake.addr).await;
    let cfg = config(format!("serial:{}:921600", path.display()), &fake);
    fly_through_a_link_failure(&fake, bridge, cfg).await;
}
