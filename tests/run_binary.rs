//! The `boxtrack` binary: `check-config` on the shipped configurations and on bad ones, and
//! `run --dry-run` stopped by SIGTERM leaving a complete tlog.

mod run_fake;

use std::process::Command;
use std::time::Duration;

use boxtrack::tlog::TlogReader;
use run_fake::*;

const BIN: &str = env!("CARGO_BIN_EXE_boxtrack");

#[test]
fn shipped_configurations_are_valid_and_print_back() {
    for f in ["configs/px4.toml", "configs/ardupilot.toml", "configs/sitl.toml"] {
        let out = Command::new(BIN).args(["check-config", f]).output().unwrap();
        assert!(out.status.success(), "{f}: {}", String::from_utf8_lossy(&out.stderr));
        let printed = String::from_utf8(out.stdout).unwrap();
        boxtrack::runtime::RunConfig::from_toml(&printed, "printed").unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(printed.contains("control_rate_hz = 50.0"), "{printed}");
    }
}

#[test]
fn a_bad_configuration_names_the_key_and_stops_start_up() {
    let dir = std::env::temp_dir().join(format!("boxtrack-bin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[runtime]\ncontrol_rate_hz = -5\n").unwrap();
    for args in [vec!["check-config", bad.to_str().unwrap()], vec!["run", "--config", bad.to_str().unwrap()]] {
        let out = Command::new(BIN).args(&args).output().unwrap();
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("runtime.control_rate_hz"), "{err}");
    }
}

#[tokio::test]
async fn sigterm_stops_a_dry_run_with_a_complete_tlog() {
    let fake = FakeAutopilot::start(FakeConfig::px4()).await;
    let dir = std::env::temp_dir().join(format!("boxtrack-bin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tlog = dir.join("term.tlog");
    let mut child = Command::new(BIN)
        .args(["run", "--config", "configs/sitl.toml", "--dry-run", "--link", &fake.url()])
        .args(["--detections", "udp:127.0.0.1:0", "--tlog", tlog.to_str().unwrap()])
        .spawn()
        .unwrap();
    fake.wait_until(Duration::from_secs(10), "3 heartbeats", |s| s.count(is_heartbeat) >= 3).await;
    let pid = child.id() as i32;
    // SAFETY: sending a signal to our own child.
    assert_eq!(unsafe { libc_kill(pid, 15) }, 0);
    let wait = tokio::task::spawn_blocking(move || child.wait());
    let status = tokio::time::timeout(Duration::from_secs(10), wait).await.unwrap().unwrap().unwrap();
    assert!(status.success(), "{status:?}");
    let mut reader = TlogReader::open(&tlog).unwrap();
    let n = reader.by_ref().map(|r| r.unwrap()).count();
    assert!(!reader.truncated_tail());
    assert!(n > 100, "{n} records");
    fake.with(|s| assert!(s.received.iter().all(|r| is_heartbeat(&r.msg))));
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}
