//! `boxtrack replay`: a tlog written by the runtime in-process (fake autopilot over loopback,
//! a detection stream, a loss and a re-acquisition) is replayed from the file alone; every
//! recorded estimate must come back to the bit, and a different estimator must not.

mod run_fake;

use std::path::{Path, PathBuf};
use std::time::Duration;

use boxtrack::replay::{replay, ReplayReport};
use boxtrack::runtime;
use boxtrack::runtime::config::RunConfig;
use boxtrack::runtime::supervisor::EngageMode;
use boxtrack::tlog::TlogReader;
use run_fake::*;

const T: Duration = Duration::from_secs(10);

fn count_texts(s: &State, word: &str) -> usize {
    statustexts(s).iter().filter(|t| t.contains(word)).count()
}

/// Flies: boxes until tracking has fused a while, a gap until lost (the filter is dropped),
/// boxes again until tracking is regained. Returns the configuration used.
async fn fly(tlog: &Path) -> RunConfig {
    let px4 = FakeConfig::px4();
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..px4 }).await;
    let mut c = config_for(&fake, EngageMode::Manual);
    c.runtime.lost_s = 30.0;
    // The filter would bridge the ~1 s gap on its own: only the runtime's reset (recorded as
    // TGT_RESET) drops it, so the replay must follow that record to match.
    c.estimator.max_dt_s = 5.0;
    c.tlog.path = Some(tlog.to_path_buf());
    let run = runtime::start(c.clone()).await.unwrap();
    fake.wait_until(T, "telemetry flowing", |s| s.count(is_setpoint) >= 10).await;
    let to = run.detection_addr.unwrap();
    let sender = DetectionSender::start(to, 50.0).await;
    fake.wait_until(T, "tracking", |s| count_texts(s, "tracking") >= 1).await;
    let n0 = fake.with(|s| s.count(is_setpoint));
    fake.wait_until(T, "setpoints while tracking", |s| s.count(is_setpoint) >= n0 + 50).await;
    drop(sender);
    fake.wait_until(T, "lost", |s| count_texts(s, "lost") >= 1).await;
    let sender = DetectionSender::start(to, 50.0).await;
    fake.wait_until(T, "tracking again", |s| count_texts(s, "tracking") >= 2).await;
    let n1 = fake.with(|s| s.count(is_setpoint));
    fake.wait_until(T, "setpoints while tracking again", |s| s.count(is_setpoint) >= n1 + 20).await;
    drop(sender);
    let summary = run.shutdown().await.unwrap();
    assert!(summary.boxes_fused >= 40, "{summary:?}");
    c
}

fn replay_file(cfg: &RunConfig, tlog: &Path) -> ReplayReport {
    replay(cfg, TlogReader::open(tlog).unwrap()).unwrap()
}

fn scratch(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("boxtrack-replay-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[tokio::test]
async fn a_recorded_flight_replays_bit_identically_and_only_with_its_own_estimator() {
    let dir = scratch("flight");
    let tlog = dir.join("flight.tlog");
    let cfg = fly(&tlog).await;

    let r = replay_file(&cfg, &tlog);
    assert!(r.recorded_steps >= 40, "{r:?}");
    assert!(r.resets >= 1, "the loss dropped the filter: {} steps", r.recorded_steps);
    assert_eq!(r.no_pose, 0, "{r:?}");
    assert_eq!(r.matched.len() as u64, r.recorded_steps, "{:?} {:?}", r.only_recorded, r.only_replayed);
    assert_eq!(r.replayed_steps, r.recorded_steps);
    assert_eq!(r.max_abs_diff(), 0.0);
    assert!(r.identical());

    // A different measurement noise gives different estimates: the comparison can fail.
    let mut other = cfg.clone();
    other.estimator.r_diag = other.estimator.r_diag.map(|r| r * 4.0);
    let r = replay_file(&other, &tlog);
    assert!(!r.identical());
    assert!(r.max_abs_diff() > 1e-4, "{}", r.max_abs_diff());

    // The command line says the same, as one JSON object.
    let cfg_file = dir.join("run.toml");
    std::fs::write(&cfg_file, cfg.to_toml()).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_boxtrack"))
        .args(["replay", tlog.to_str().unwrap(), "--config", cfg_file.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["identical"], true, "{v}");
    assert_eq!(v["max_abs_diff"], 0.0, "{v}");
    assert_eq!(v["matched_steps"], v["recorded_steps"], "{v}");

    // Against a config that does not reproduce the flight: exit 1, unless --what-if.
    let other_file = dir.join("other.toml");
    std::fs::write(&other_file, other.to_toml()).unwrap();
    let replay = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_boxtrack"))
            .args(["replay", tlog.to_str().unwrap(), "--config", other_file.to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = replay(&[]);
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("NOT identical"));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--what-if"));
    assert!(replay(&["--what-if"]).status.success());
    std::fs::remove_dir_all(&dir).ok();
}
