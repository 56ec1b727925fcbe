//! `boxtrack doctor --config FILE [--link URL] [--detections udp:HOST:PORT]`: a preflight
//! check against the live autopilot, printed as a ✔/✘ checklist with the fix for each ✘.
//! Exit 0 when everything passes, 1 when something does not, 2 when it cannot start.
//!
//! What it sends: HEARTBEAT (1 Hz, as `run`), MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION),
//! PARAM_REQUEST_READ, TIMESYNC and the SET_MESSAGE_INTERVAL requests `run` makes. Must
//! never: write a parameter (no PARAM_SET), send a setpoint or a mode command. The
//! judgements are `crate::doctor`.

use std::time::{Duration, Instant};

use anyhow::Context;

use crate::detection::udp::UdpSource;
use crate::detection::{DetectionSource, DropReason, Receipt};
use crate::doctor::{self, Check, Port};
use crate::link::connection::{self, unix_now_s, unix_now_us, LinkRx, LinkTx, Received};
use crate::link::dialect::{MavMessage, PARAM_REQUEST_READ_DATA};
use crate::link::flavour::Autopilot;
use crate::link::messages;
use crate::link::vehicle::StreamRates;
use crate::runtime::config::RunConfig;

/// Arguments of `boxtrack doctor`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub setup: super::check_config::ConfigArgs,
    /// Seconds to wait for the autopilot's first HEARTBEAT.
    #[arg(long, default_value_t = 10.0)]
    pub wait_s: f64,
    /// Seconds to listen for detections.
    #[arg(long, default_value_t = 3.0)]
    pub detection_s: f64,
    /// PX4: the MAVLink instance boxtrack is on (`MAV_<n>_MODE`, `MAV_<n>_RATE`).
    #[arg(long, default_value_t = 1)]
    pub mavlink_instance: u8,
    /// ArduPilot: the serial port boxtrack is on (`SERIAL<n>_PROTOCOL`, `SERIAL<n>_BAUD`).
    #[arg(long, default_value_t = 2)]
    pub serial_port: u8,
}

pub fn main(args: Args) -> anyhow::Result<bool> {
    let cfg = args.setup.load(None, false)?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    let checks = rt.block_on(run(&cfg, &args))?;
    let failed = checks.iter().filter(|c| !c.ok).count();
    println!(
        "boxtrack doctor: {} of {} checks passed{}",
        checks.len() - failed,
        checks.len(),
        if failed == 0 { "; ready to fly".to_owned() } else { format!("; {failed} to fix (✘ above)") }
    );
    Ok(failed == 0)
}

/// Prints each check as it is made, and returns them all.
async fn run(cfg: &RunConfig, args: &Args) -> anyhow::Result<Vec<Check>> {
    let mut checks = Vec::new();
    let mut add = |c: Check| {
        println!("{c}");
        checks.push(c);
    };
    let (rx, tx) = connection::open(&cfg.link, &cfg.autopilot, &cfg.security).await.with_context(|| format!("link {}", cfg.link.url))?;
    let mut s = Session { rx, tx, last_hb: None, heard: Vec::new() };
    // 1. The autopilot.
    let url = cfg.link.url.clone();
    let t0 = Instant::now();
    let mut said = Instant::now();
    eprintln!("boxtrack doctor: waiting for a HEARTBEAT on {url}");
    let hb = loop {
        let got = s
            .wait(Duration::from_secs(2), |r| match &r.msg {
                MavMessage::HEARTBEAT(h) if r.from_autopilot => Some(h.clone()),
                _ => None,
            })
            .await?;
        if let Some(h) = got {
            break Some(h);
        }
        if t0.elapsed().as_secs_f64() >= args.wait_s {
            break None;
        }
        if said.elapsed() >= Duration::from_secs(2) {
            eprintln!("boxtrack doctor: waiting for a HEARTBEAT on {url} ({:.0} s)", t0.elapsed().as_secs_f64());
            said = Instant::now();
        }
    };
    let Some(hb) = hb else {
        add(Check::fail(
            "autopilot",
            format!("no autopilot HEARTBEAT on {url} in {:.0} s", args.wait_s),
            "check the wiring (TELEM2 TX/RX crossed, ground), the URL and baud, and that the port speaks MAVLink 2 (docs/deploy.md)",
        ));
        return Ok(checks);
    };
    let forced = cfg.autopilot.forced();
    let Some(autopilot) = forced.or(Autopilot::from_mav(hb.autopilot)) else {
        add(Check::fail("autopilot", format!("HEARTBEAT autopilot {:?}", hb.autopilot), "boxtrack flies PX4 and ArduPilot; set [autopilot] flavour if it is one of them"));
        return Ok(checks);
    };
    let target = s.tx.target().context("the autopilot's system is known once its HEARTBEAT is in")?;
    let mode = autopilot.mode_of(hb.custom_mode).name().into_owned();

    // 2. AUTOPILOT_VERSION.
    let mut version = None;
    for _ in 0..3 {
        s.send(&messages::request_message(target, 148)).await?;
        version = s
            .wait(Duration::from_millis(1500), |r| match &r.msg {
                MavMessage::AUTOPILOT_VERSION(v) if r.from_autopilot => Some(v.flight_sw_version),
                _ => None,
            })
            .await?;
        if version.is_some() {
            break;
        }
    }
    let who = format!("{} (system {}), {:?}, mode {mode}", autopilot.name(), target.system, hb.mavtype);
    add(match version {
        Some(v) => Check::pass("autopilot", format!("{who}, firmware {}", doctor::firmware_version(v))),
        None => Check::fail("autopilot", format!("{who}; no AUTOPILOT_VERSION"), "the autopilot does not answer MAV_CMD_REQUEST_MESSAGE(148): firmware older than PX4 1.10 / ArduPilot 4.0?"),
    });

    // 3. Parameters (read only).
    let port = Port { px4_instance: args.mavlink_instance, ardupilot_serial: args.serial_port };
    for name in doctor::parameters(autopilot, port) {
        let mut value = None;
        for _ in 0..3 {
            let mut id = [0u8; 16];
            id[..name.len().min(16)].copy_from_slice(&name.as_bytes()[..name.len().min(16)]);
            let req = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: -1,
                target_system: target.system,
                target_component: target.component,
                param_id: id.into(),
            });
            s.send(&req).await?;
            value = s
                .wait(Duration::from_millis(1000), |r| match &r.msg {
                    MavMessage::PARAM_VALUE(p) if r.from_autopilot && p.param_id.to_str().unwrap_or("").trim_end_matches('\0') == name => {
                        Some(doctor::param_value(autopilot, p.param_value, p.param_type))
                    }
                    _ => None,
                })
                .await?;
            if value.is_some() {
                break;
            }
        }
        add(doctor::judge_param(autopilot, &name, value, cfg));
    }

    // 4. TIMESYNC.
    let (mut rtts, mut offsets) = (Vec::new(), Vec::new());
    const N_SYNC: usize = 10;
    for _ in 0..N_SYNC {
        let sent_us = unix_now_us();
        s.send(&messages::timesync_request(sent_us)).await?;
        let ts1 = (sent_us as i64) * 1000;
        let answer = s
            .wait(Duration::from_millis(200), |r| match &r.msg {
                MavMessage::TIMESYNC(t) if r.from_autopilot && t.tc1 != 0 && t.ts1 == ts1 => Some((t.tc1, r.t_unix_us)),
                _ => None,
            })
            .await?;
        if let Some((tc1, back_us)) = answer {
            let rtt = (back_us as f64 - sent_us as f64) * 1e-6;
            rtts.push(rtt);
            // Our UNIX time at the middle of the round trip minus the autopilot's clock.
            offsets.push((sent_us as f64 + back_us as f64) * 0.5e-6 - tc1 as f64 * 1e-9);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    add(doctor::judge_timesync(&rtts, &offsets, N_SYNC));

    // 5. Telemetry at the requested rates.
    let hz = cfg.link.telemetry_rate_hz;
    if hz > 0.0 {
        for m in crate::link::vehicle::stream_request_messages(target, &StreamRates { attitude_hz: hz, position_hz: hz }) {
            s.send(&m).await?;
        }
        // Let the new rates take effect before measuring.
        s.wait(Duration::from_millis(500), |_| None::<()>).await?;
    }
    s.heard.clear();
    let window = cfg.runtime.telemetry_check_s.max(2.0);
    s.wait(Duration::from_secs_f64(window), |_| None::<()>).await?;
    let count = |f: fn(&MavMessage) -> bool| s.heard.iter().filter(|m| f(m)).count() as f64 / window;
    let att = count(|m| matches!(m, MavMessage::ATTITUDE(_)));
    let pos = count(|m| matches!(m, MavMessage::LOCAL_POSITION_NED(_)));
    let cam = s.heard.iter().filter(|m| matches!(m, MavMessage::CAMERA_TRACKING_IMAGE_STATUS(_))).count();
    add(doctor::judge_rates(cfg, att, pos));

    // 6. Detections.
    match cfg.detection.source {
        DetectionSource::Udp => {
            let mut src = UdpSource::bind(cfg.detection.clone(), &cfg.camera.intrinsics)
                .await
                .with_context(|| format!("detection socket {} (is boxtrack run already using it?)", cfg.detection.bind))?;
            let where_ = format!("udp:{}", src.local_addr().map(|a| a.to_string()).unwrap_or_else(|_| cfg.detection.bind.clone()));
            let mut ages = Vec::new();
            let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(args.detection_s);
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(deadline) => break,
                    f = src.recv_one_with(|| Receipt::same_clock(unix_now_s())) => {
                        if let Some(f) = f.context("detection socket")? {
                            ages.push(f.t_receipt_unix_s - f.t_capture_unix_s);
                        }
                    }
                }
                s.heartbeat_if_due().await?;
            }
            let c = src.counters();
            let dropped: Vec<(String, u64)> = DropReason::ALL.iter().map(|r| (r.name().to_owned(), c.frames_dropped(*r))).collect();
            let received = c.frames_ok + c.total_frames_dropped();
            add(doctor::judge_detections(cfg, &where_, received, &ages, &dropped, args.detection_s));
        }
        DetectionSource::Camera => add(if cam > 0 {
            Check::pass("detections", format!("{cam} CAMERA_TRACKING_IMAGE_STATUS in {window:.0} s from the vehicle"))
        } else {
            Check::fail("detections", format!("no CAMERA_TRACKING_IMAGE_STATUS in {window:.0} s"), "start tracking on the camera, or check [detection] camera_component")
        }),
    }
    Ok(checks)
}

/// The link, our heartbeat, and the messages heard from the autopilot while waiting.
struct Session {
    rx: LinkRx,
    tx: LinkTx,
    last_hb: Option<Instant>,
    heard: Vec<MavMessage>,
}

impl Session {
    async fn send(&mut self, msg: &MavMessage) -> anyhow::Result<()> {
        match self.tx.send(msg).await {
            Ok(_) => Ok(()),
            Err(e) if e.is_transient() => Ok(()),
            Err(e) => Err(e).context("link"),
        }
    }

    async fn heartbeat_if_due(&mut self) -> anyhow::Result<()> {
        if self.last_hb.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            self.last_hb = Some(Instant::now());
            self.send(&messages::heartbeat()).await?;
        }
        Ok(())
    }

    /// Receives for up to `d` (sending our heartbeat on time) until `pick` returns something.
    async fn wait<T>(&mut self, d: Duration, mut pick: impl FnMut(&Received) -> Option<T>) -> anyhow::Result<Option<T>> {
        let deadline = tokio::time::Instant::now() + d;
        loop {
            self.heartbeat_if_due().await?;
            let next_hb = tokio::time::Instant::now() + Duration::from_millis(250);
            tokio::select! {
                _ = tokio::time::sleep_until(deadline) => return Ok(None),
                _ = tokio::time::sleep_until(next_hb) => {}
                r = self.rx.recv() => {
                    let r = r.context("link")?;
                    if r.from_autopilot {
                        self.heard.push(r.msg.clone());
                    }
                    if let Some(v) = pick(&r) {
                        return Ok(Some(v));
                    }
                }
            }
        }
    }
}
