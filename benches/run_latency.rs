//! Benchmark (a report, not a test): `boxtrack run` against the loopback fake autopilot with
//! a detector sending 50 boxes/s. Measures, from outside the process, detection sent →
//! next setpoint received (p50/p99/max), and the process's CPU (share of one core) and RSS
//! while tracking. Run: `cargo bench --bench run_latency` (uses the bench-profile binary;
//! `BOXTRACK_BENCH_S` sets the tracking window, default 20 s; `BOXTRACK_BENCH_RT=N` runs the
//! child with `[runtime] realtime_priority = N`).

#[path = "../tests/run_fake/mod.rs"]
mod run_fake;

use std::time::{Duration, Instant};

use run_fake::*;

const BIN: &str = env!("CARGO_BIN_EXE_boxtrack");

fn proc_cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap() // utime + stime
}

fn proc_rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// (voluntary, involuntary) context switches of the process so far: involuntary ones are
/// the scheduler taking the CPU away (other load), the usual cause of latency outliers here.
fn proc_ctxt_switches(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let field = |name: &str| -> u64 {
        status.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse().ok()).unwrap_or(0)
    };
    (field("voluntary_ctxt_switches:"), field("nonvoluntary_ctxt_switches:"))
}

/// (policy, rt_priority) of the process: SCHED_OTHER is 0, SCHED_FIFO 1.
fn proc_sched(pid: u32) -> (u64, u64) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    (f[38].parse().unwrap_or(0), f[37].parse().unwrap_or(0))
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg").unwrap_or_default().split_whitespace().take(3).collect::<Vec<_>>().join(" ")
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let window_s: f64 = std::env::var("BOXTRACK_BENCH_S").ok().and_then(|s| s.parse().ok()).unwrap_or(20.0);
    let boxes: usize = std::env::var("BOXTRACK_BENCH_BOXES").ok().and_then(|s| s.parse().ok()).unwrap_or(1).max(1);
    let cfg = FakeConfig::px4();
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..cfg }).await;
    let det_port = {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        s.local_addr().unwrap().port()
    };
    let dir = std::env::temp_dir().join(format!("boxtrack-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let conf = dir.join("bench.toml");
    // BOXTRACK_BENCH_RT=N: the child runs with [runtime] realtime_priority = N.
    let rt: u8 = std::env::var("BOXTRACK_BENCH_RT").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    std::fs::write(&conf, format!("[runtime]\nengage = \"manual\"\nlost_s = 60.0\nrealtime_priority = {rt}\n")).unwrap();
    let mut child = std::process::Command::new(BIN)
        .args(["run", "--config", conf.to_str().unwrap(), "--link", &fake.url()])
        .args(["--detections", &format!("udp:127.0.0.1:{det_port}"), "--tlog", dir.join("bench.tlog").to_str().unwrap()])
        .env("BOXTRACK_LOG", "warn")
        .spawn()
        .unwrap();
    let pid = child.id();
    fake.wait_until(Duration::from_secs(10), "engaged", |s| statustexts(s).iter().any(|t| t.contains("engaged"))).await;

    let socket = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let to: std::net::SocketAddr = format!("127.0.0.1:{det_port}").parse().unwrap();
    let mut sent: Vec<Instant> = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    // Warm-up: 2 s of boxes (filter initialised, tracking).
    let warm_until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < warm_until {
        tick.tick().await;
        socket.send_to(&car_ahead_datagram(), to).await.unwrap();
    }
    let (cpu0, t0, cs0) = (proc_cpu_ticks(pid), Instant::now(), proc_ctxt_switches(pid));
    let mut rss_max = 0;
    while t0.elapsed().as_secs_f64() < window_s {
        tick.tick().await;
        // Sample RSS once a second, before the box goes out: reading /proc between the send
        // and the reply would delay this process's own receipt of the setpoint.
        if sent.len().is_multiple_of(50) {
            rss_max = rss_max.max(proc_rss_kb(pid));
        }
        let datagram = car_in_clutter_datagram(boxes);
        sent.push(Instant::now());
        socket.send_to(&datagram, to).await.unwrap();
    }
    let (cpu1, elapsed, cs1) = (proc_cpu_ticks(pid), t0.elapsed().as_secs_f64(), proc_ctxt_switches(pid));
    // Let the last setpoints arrive, then match each box with the first setpoint after it.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let setpoints: Vec<Instant> = fake.with(|s| s.received.iter().filter(|r| is_setpoint(&r.msg)).map(|r| r.at).collect());
    let mut lat_us: Vec<f64> = sent
        .iter()
        .filter_map(|t| setpoints.iter().find(|s| *s >= t).map(|s| s.duration_since(*t).as_secs_f64() * 1e6))
        .collect();
    let rate = setpoints.iter().filter(|s| **s >= t0 && s.duration_since(t0).as_secs_f64() < elapsed).count() as f64 / elapsed;
    let sched = proc_sched(pid); // while the child still runs
    let ticks_per_s = 100.0; // CLK_TCK on Linux
    let cpu = (cpu1 - cpu0) as f64 / ticks_per_s / elapsed * 100.0;
    unsafe { kill(pid as i32, 15) };
    let _ = child.wait();
    println!("boxtrack run, loopback, {:.0} s tracking at 50 frames/s of {boxes} boxes ({} frames):", elapsed, lat_us.len());
    println!("  detection sent -> setpoint received: p50 {:.0} us, p99 {:.0} us, max {:.0} us", quantile(&mut lat_us, 0.5), quantile(&mut lat_us, 0.99), quantile(&mut lat_us, 1.0));
    let (policy, prio) = sched;
    println!("  child scheduling: {} priority {prio} (realtime_priority = {rt})", if policy == 1 { "SCHED_FIFO" } else { "SCHED_OTHER" });
    println!("  setpoint rate {rate:.1} Hz; CPU {cpu:.2} % of one core; RSS max {:.1} MB", rss_max as f64 / 1024.0);
    println!(
        "  context switches in the window: {} voluntary, {} involuntary; load average {}",
        cs1.0 - cs0.0,
        cs1.1 - cs0.1,
        loadavg()
    );
}

extern "C" {
    fn kill(pid: i32, sig: i32) -> i32;
}
