//! `boxtrack fake-detector --scenario NAME|FILE --link URL --send udp:127.0.0.1:PORT
//! [--truth FILE] [--seed N] [--placement relative|absolute] [--start-alt M] [--duration S]
//! [--pose-lag-ms MS]`: a stand-in for a camera and detector next to a simulated flight.
//!
//! It reads the vehicle's pose from the autopilot over MAVLink (`link`: connection, vehicle
//! tracker with pose history; it asks for ATTITUDE and LOCAL_POSITION_NED at the camera rate
//! or 50 Hz, whichever is higher), waits for the start rule, then at the scenario's camera
//! rate makes a frame from the pose at the capture time (`fake_detector`, which calls the
//! simulator's world and detector) and sends it as a detection datagram. Loopback only.
//! Must never: hold the camera or detector model (that is `sim::world`), or send anything
//! to the autopilot but its heartbeat and stream requests.
//!
//! stdout: `READY` once the sockets are open, `STARTED <t0_unix_s>` when the scenario starts,
//! and a JSON summary (frame counts by outcome) when it ends. Exit 0 at the scenario's end or
//! on SIGINT/SIGTERM.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context};
use tokio::net::UdpSocket;
use tokio::time::MissedTickBehavior;

use crate::fake_detector::{datagram, truth_row, Counts, FakeDetector, Meta, Placement, PlacementMode, StartRule, TRUTH_HEADER};
use crate::link::connection::{self, unix_now_s, LinkAddress, LinkConfig, LinkRx, LinkTx};
use crate::link::flavour::AutopilotConfig;
use crate::link::messages;
use crate::link::signing::SecurityConfig;
use crate::link::vehicle::{stream_request_messages, StreamRates, VehicleConfig, VehicleTracker};
use crate::sim::scenario::Scenario;

/// Arguments of `boxtrack fake-detector`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A built-in scenario (paper, figure8, stop-and-go, occlusions, sprint, u-turn, slalom,
    /// brake, head-on, pedestrian) or a TOML file.
    #[arg(long)]
    pub scenario: String,
    /// MAVLink link to the autopilot (loopback): udpout:127.0.0.1:PORT, udpin:127.0.0.1:PORT
    /// or tcpout:127.0.0.1:PORT.
    #[arg(long)]
    pub link: String,
    /// Where to send the detection datagrams: udp:127.0.0.1:PORT (`boxtrack run --detections`).
    #[arg(long)]
    pub send: String,
    /// Write the target's ground truth here (CSV, one row per frame), and `<FILE>.json`
    /// with the run's placement, start time and metric settings.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Seed of the detector's noise (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// `relative`: the scenario's vehicle start is moved onto the vehicle's pose at the start;
    /// `absolute`: scenario coordinates are the autopilot's local NED.
    #[arg(long, value_enum, default_value_t = PlacementMode::Relative)]
    pub placement: PlacementMode,
    /// Start once the vehicle is armed and this high above the target's ground (m; default
    /// 80% of the scenario's start height).
    #[arg(long)]
    pub start_alt: Option<f64>,
    /// Scenario time to run (s; default the scenario's `duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Capture time = now − this (ms), so that the pose is interpolated from telemetry rather
    /// than extrapolated; it is also the detector's latency seen by `boxtrack run`.
    #[arg(long, default_value_t = 40.0)]
    pub pose_lag_ms: f64,
}

/// Everything checked and opened before the loop.
struct Setup {
    scenario: Scenario,
    seed: u64,
    duration_s: f64,
    rule: StartRule,
    send_to: SocketAddr,
    lag_s: f64,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    let setup = check(&args)?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    rt.block_on(run(setup, &args))
}

fn check(args: &Args) -> anyhow::Result<Setup> {
    let (scenario, _) = Scenario::load(&args.scenario)?;
    check_link_loopback(&args.link)?;
    let send_to = parse_send(&args.send)?;
    let duration_s = args.duration.unwrap_or(scenario.duration_s);
    if !(duration_s.is_finite() && duration_s > 0.0) {
        bail!("--duration must be a positive number of seconds, got {duration_s}");
    }
    let mut rule = StartRule::for_scenario(&scenario);
    if let Some(a) = args.start_alt {
        if !a.is_finite() {
            bail!("--start-alt must be finite, got {a}");
        }
        rule.min_alt_m = a;
    }
    if !(args.pose_lag_ms.is_finite() && (0.0..=200.0).contains(&args.pose_lag_ms)) {
        bail!("--pose-lag-ms must be in [0, 200] (the pose history keeps 2 s, extrapolation 0.1 s), got {}", args.pose_lag_ms);
    }
    let seed = args.seed.unwrap_or(scenario.seed);
    Ok(Setup { scenario, seed, duration_s, rule, send_to, lag_s: args.pose_lag_ms * 1e-3 })
}

fn check_link_loopback(url: &str) -> anyhow::Result<()> {
    let addr = LinkAddress::parse(url).map_err(|e| anyhow::anyhow!("--link: {e}"))?;
    let host = match &addr {
        LinkAddress::UdpIn { host, .. } | LinkAddress::UdpOut { host, .. } | LinkAddress::TcpOut { host, .. } => host,
        LinkAddress::Serial { .. } => bail!("--link: the fake detector is for simulation; use a loopback udp/tcp link, not {url:?}"),
    };
    if !is_loopback_host(host) {
        bail!("--link: loopback only (127.0.0.1, ::1 or localhost), got {host:?} in {url:?}");
    }
    Ok(())
}

fn is_loopback_host(host: &str) -> bool {
    host == "localhost" || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

fn parse_send(s: &str) -> anyhow::Result<SocketAddr> {
    let rest = s.strip_prefix("udp:").ok_or_else(|| anyhow::anyhow!("--send: expected udp:127.0.0.1:PORT, got {s:?}"))?;
    let addr: SocketAddr = rest.parse().map_err(|_| anyhow::anyhow!("--send: expected udp:IP:PORT, got {s:?}"))?;
    if !addr.ip().is_loopback() || addr.port() == 0 {
        bail!("--send: loopback address with a port only (udp:127.0.0.1:PORT), got {s:?}");
    }
    Ok(addr)
}

/// The ground-truth files.
struct Truth {
    csv: BufWriter<File>,
    meta_path: PathBuf,
}

impl Truth {
    fn create(path: &Path) -> anyhow::Result<Self> {
        let f = File::create(path).with_context(|| format!("--truth {}", path.display()))?;
        let mut csv = BufWriter::new(f);
        writeln!(csv, "{TRUTH_HEADER}")?;
        let mut meta_path = path.as_os_str().to_owned();
        meta_path.push(".json");
        Ok(Self { csv, meta_path: meta_path.into() })
    }
}

/// The state of the loop.
struct Loop {
    setup: Setup,
    tracker: VehicleTracker,
    det: Option<FakeDetector>,
    out: UdpSocket,
    truth: Option<Truth>,
    truth_path: Option<PathBuf>,
    placement_mode: PlacementMode,
    counts: Counts,
    last_stream_request_s: Option<f64>,
}

async fn run(setup: Setup, args: &Args) -> anyhow::Result<()> {
    let link_cfg = LinkConfig { url: args.link.clone(), ..LinkConfig::default() };
    let (mut rx, mut tx) = connection::open(&link_cfg, &AutopilotConfig::default(), &SecurityConfig::default())
        .await
        .with_context(|| format!("--link {}", args.link))?;
    let out = UdpSocket::bind(if setup.send_to.is_ipv4() { "127.0.0.1:0" } else { "[::1]:0" }).await.context("detection socket")?;
    let truth = args.truth.as_deref().map(Truth::create).transpose()?;
    let camera_hz = setup.scenario.rates.camera_hz;
    let mut lp = Loop {
        setup,
        tracker: VehicleTracker::new(VehicleConfig::default()),
        det: None,
        out,
        truth,
        truth_path: args.truth.clone(),
        placement_mode: args.placement,
        counts: Counts::default(),
        last_stream_request_s: None,
    };
    let mut camera = tokio::time::interval(Duration::from_secs_f64(1.0 / camera_hz));
    camera.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
    heartbeat.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let shutdown = shutdown_signal();
    tokio::pin!(shutdown);
    println!("READY");
    std::io::stdout().flush().ok();
    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            r = rx.recv() => match r {
                Ok(m) if m.from_autopilot => {
                    lp.tracker.handle(m.t_unix_us as f64 * 1e-6, &m.msg);
                }
                Ok(_) => {}
                Err(e) if e.is_transient() => {}
                Err(e) => return Err(e).context("link"),
            },
            _ = heartbeat.tick() => lp.housekeeping(&mut tx).await,
            _ = camera.tick() => {
                if lp.camera_tick().await? {
                    break;
                }
            }
        }
    }
    lp.finish(&rx)
}

impl Loop {
    /// Heartbeat, and the stream requests (again every 5 s: harmless, and a lost one or an
    /// autopilot reboot is covered).
    async fn housekeeping(&mut self, tx: &mut LinkTx) {
        let _ = tx.send(&messages::heartbeat()).await;
        let now = unix_now_s();
        let Some(target) = tx.target() else { return };
        if self.last_stream_request_s.is_some_and(|t| now - t < 5.0) {
            return;
        }
        let hz = self.setup.scenario.rates.camera_hz.max(50.0);
        for m in stream_request_messages(target, &StreamRates { attitude_hz: hz, position_hz: hz }) {
            let _ = tx.send(&m).await;
        }
        self.last_stream_request_s = Some(now);
    }

    /// One camera tick; true when the scenario is over.
    async fn camera_tick(&mut self) -> anyhow::Result<bool> {
        let t = unix_now_s() - self.setup.lag_s;
        let Some(vehicle) = self.tracker.state_at(t) else {
            if self.det.is_some() {
                self.counts.no_pose += 1;
            }
            return Ok(false);
        };
        let det = match &mut self.det {
            Some(d) => d,
            None => {
                if !self.setup.rule.holds(&self.setup.scenario, self.tracker.armed(), &vehicle) {
                    return Ok(false);
                }
                self.start(t, &vehicle)?;
                self.det.as_mut().expect("just started")
            }
        };
        if det.finished(t) {
            return Ok(true);
        }
        let f = det.frame(t, &vehicle);
        let text = datagram(t, &self.setup.scenario.camera, f.detection.bbox.as_ref());
        // A full socket buffer or no listener yet is a lost frame, as for a real detector.
        let _ = self.out.send_to(text.as_bytes(), self.setup.send_to).await;
        self.counts.add(f.detection.outcome);
        if let Some(tr) = &mut self.truth {
            writeln!(tr.csv, "{}", truth_row(&f))?;
        }
        Ok(false)
    }

    fn start(&mut self, t0: f64, vehicle: &crate::geometry::VehicleState) -> anyhow::Result<()> {
        let s = &self.setup.scenario;
        let placement = Placement::of(self.placement_mode, s, vehicle);
        let det = FakeDetector::new(s, self.setup.seed, self.setup.duration_s, placement, t0);
        if let Some(tr) = &self.truth {
            let meta = Meta::new(s, self.setup.seed, self.setup.duration_s, self.placement_mode, &det, self.setup.rule);
            std::fs::write(&tr.meta_path, serde_json::to_string_pretty(&meta)? + "\n")
                .with_context(|| format!("writing {}", tr.meta_path.display()))?;
        }
        eprintln!(
            "fake-detector: scenario `{}` started at {t0:.3} (vehicle N {:.2} E {:.2} D {:.2}, yaw {:.1}°; placement {:?})",
            s.name,
            vehicle.r_ned_m.x,
            vehicle.r_ned_m.y,
            vehicle.r_ned_m.z,
            vehicle.yaw_rad().to_degrees(),
            placement
        );
        println!("STARTED {t0:.6}");
        std::io::stdout().flush().ok();
        self.det = Some(det);
        Ok(())
    }

    fn finish(mut self, rx: &LinkRx) -> anyhow::Result<()> {
        if let Some(tr) = &mut self.truth {
            tr.csv.flush().with_context(|| format!("writing {}", self.truth_path.as_ref().map_or(String::new(), |p| p.display().to_string())))?;
        }
        let c = rx.counters();
        eprintln!(
            "fake-detector: {} frames ({} detected), {} ticks without a pose; link {} datagrams, {} vehicle samples",
            self.counts.frames,
            self.counts.detected,
            self.counts.no_pose,
            c.datagrams,
            self.tracker.counters().attitude_samples + self.tracker.counters().position_samples,
        );
        println!("{}", serde_json::json!({ "started": self.det.is_some(), "counts": self.counts }));
        Ok(())
    }
}

/// Completes on SIGINT or SIGTERM.
async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
        let _ = tokio::signal::ctrl_c().await;
        return;
    };
    tokio::select! {
        _ = term.recv() => {}
        _ = int.recv() => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_is_accepted() {
        assert!(parse_send("udp:127.0.0.1:14600").is_ok());
        assert!(parse_send("udp:[::1]:14600").is_ok());
        for bad in ["udp:10.0.0.1:14600", "udp:0.0.0.0:14600", "127.0.0.1:14600", "udp:127.0.0.1:0", "udp:127.0.0.1"] {
            assert!(parse_send(bad).is_err(), "{bad}");
        }
        assert!(check_link_loopback("udpout:127.0.0.1:14540").is_ok());
        assert!(check_link_loopback("tcpout:localhost:5760").is_ok());
        for bad in ["udpin:0.0.0.0:14540", "udpout:192.168.1.2:14540", "serial:/dev/ttyUSB0:57600", "udp:127.0.0.1:1"] {
            assert!(check_link_loopback(bad).is_err(), "{bad}");
        }
    }
}
