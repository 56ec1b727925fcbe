//! The `boxtrack` binary: `check-config` on the shipped configurations and on broken ones,
//! and `run --dry-run` stopped by SIGTERM leaving a complete tlog.

mod run_fake;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use boxtrack::runtime::RunConfig;
use boxtrack::tlog::TlogReader;
use run_fake::*;

const BIN: &str = env!("CARGO_BIN_EXE_boxtrack");

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("boxtrack-bin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn check_config(file: &Path) -> Output {
    Command::new(BIN).arg("check-config").arg(file).output().unwrap()
}

#[test]
fn shipped_configurations_are_valid_and_print_back_identically() {
    for f in ["configs/px4.toml", "configs/ardupilot.toml", "configs/sitl.toml"] {
        let out = check_config(Path::new(f));
        assert!(out.status.success(), "{f}: {}", String::from_utf8_lossy(&out.stderr));
        let printed = String::from_utf8(out.stdout).unwrap();
        let again = RunConfig::from_toml(&printed, "printed").unwrap_or_else(|e| panic!("{f}: {e}"));
        let file = RunConfig::from_toml(&std::fs::read_to_string(f).unwrap(), f).unwrap();
        assert_eq!(again, file, "{f}: the printed configuration means the same");
        // Effective: every section is there, defaults filled in.
        for section in ["[link]", "[autopilot]", "[camera.intrinsics]", "[camera.mount]", "[estimator]", "[controller]",
            "[envelope]", "[body_rate]", "[runtime]", "[detection]", "[tlog]", "[security]"] {
            assert!(printed.contains(section), "{f}: no {section} in\n{printed}");
        }
        assert!(printed.contains("control_rate_hz = 50.0"), "{printed}");
    }
}

#[test]
fn broken_configurations_name_the_key_and_the_reason() {
    let dir = scratch();
    let bad_key = dir.join("bad.key");
    std::fs::write(&bad_key, "not a key").unwrap();
    let cases: Vec<(String, &str, &str)> = vec![
        ("[runtme]\n".into(), "runtme", "unknown field"),
        ("[runtime]\ncontrol_rat_hz = 50\n".into(), "runtime.control_rat_hz", "unknown field"),
        ("[runtime]\ncontrol_rate_hz = \"fast\"\n".into(), "runtime.control_rate_hz", "invalid type"),
        ("[runtime]\ncontrol_rate_hz = -5\n".into(), "runtime.control_rate_hz", "must be in"),
        ("[runtime]\nlost_action = \"explode\"\n".into(), "runtime.lost_action", "unknown variant"),
        ("[runtime]\ncoast_s = 0.1\n".into(), "runtime.coast_s", "track_timeout_s"),
        ("[link]\nurl = \"udp:1.2.3.4:5\"\n".into(), "link.url", "unknown scheme"),
        ("[link]\nurl = \"serial:/dev/ttyS0\"\n".into(), "link.url", "PORT:BAUD"),
        ("[autopilot]\nsystem_id = 300\n".into(), "autopilot.system_id", "invalid value"),
        ("[autopilot]\ncomponent_id = 0\n".into(), "autopilot.component_id", "broadcast"),
        ("[detection]\nbind = \"localhost\"\n".into(), "detection.bind", "IP:PORT"),
        ("[detection]\nsource = \"radar\"\n".into(), "detection.source", "unknown variant"),
        ("[security]\nrequire_signed = true\n".into(), "security.require_signed", "signing_key_file"),
        (format!("[security]\nsigning_key_file = {:?}\n", dir.join("missing.key")), "security.signing_key_file", "missing.key"),
        (format!("[security]\nsigning_key_file = {bad_key:?}\n"), "security.signing_key_file", "64 hex"),
        (format!("# a key that is not one\n[security]\nsigning_key_file = {bad_key:?}\n"), "security.signing_key_file", "line 3, column 20"),
        ("[envelope]\nmax_accel_mps2 = -3\n".into(), "envelope.max_accel_mps2", "must be"),
        ("[estimator]\nframe = \"sideways\"\n".into(), "estimator.frame", "unknown variant"),
        ("[camera.mount]\npitch_up_deg = 120\n".into(), "camera.mount.pitch_up_deg", "must be in"),
        ("[tlog]\npath = \"\"\n".into(), "tlog.path", "empty"),
        ("[runtime\n".into(), "runtime", "line 1"),
    ];
    for (i, (text, key, reason)) in cases.iter().enumerate() {
        let file = dir.join(format!("broken-{i}.toml"));
        std::fs::write(&file, text).unwrap();
        let out = check_config(&file);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{text:?}: {err}");
        assert!(out.stdout.is_empty(), "{text:?}: nothing printed on stdout");
        assert!(err.contains(&format!("`{key}`")), "{text:?}: key {key} not named in {err}");
        assert!(err.contains(reason), "{text:?}: reason {reason:?} not in {err}");
        assert!(err.contains(file.to_str().unwrap()), "{text:?}: file not named in {err}");
    }
    let out = check_config(&dir.join("nowhere.toml"));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read"));
}

#[test]
fn a_bad_configuration_stops_run_before_anything_is_opened() {
    let dir = scratch();
    let bad = dir.join("bad-run.toml");
    std::fs::write(&bad, "[runtime]\ncontrol_rate_hz = -5\n").unwrap();
    let out = Command::new(BIN).args(["run", "--config", bad.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("runtime.control_rate_hz"));
    // A bad command line is named as such.
    let out = Command::new(BIN).args(["run", "--config", "configs/sitl.toml", "--detections", "tcp:1.2.3.4:5"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--detections"));
}

#[tokio::test]
async fn an_existing_tlog_stops_run_naming_it() {
    let fake = FakeAutopilot::start(FakeConfig::px4()).await;
    let tlog = scratch().join("kept.tlog");
    std::fs::write(&tlog, b"an earlier flight").unwrap();
    let out = Command::new(BIN)
        .args(["run", "--config", "configs/sitl.toml", "--link", &fake.url(), "--detections", "udp:127.0.0.1:0"])
        .args(["--tlog", tlog.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(tlog.to_str().unwrap()) && err.contains("already exists"), "{err}");
    assert_eq!(std::fs::read(&tlog).unwrap(), b"an earlier flight");
}

#[tokio::test]
async fn sigterm_stops_a_dry_run_with_a_complete_tlog() {
    let fake = FakeAutopilot::start(FakeConfig::px4()).await;
    let tlog = scratch().join("term.tlog");
    let _ = std::fs::remove_file(&tlog);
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
    let n = reader.by_ref().collect::<Result<Vec<_>, _>>().unwrap().len();
    assert!(!reader.truncated_tail());
    assert!(n > 100, "{n} records");
    fake.with(|s| assert!(s.received.iter().all(|r| is_heartbeat(&r.msg))));
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

#[test]
fn config_errors_are_named_as_the_user_wrote_them_and_check_config_gives_a_verdict() {
    let dir = scratch();
    // A mistyped table header with a comment after it: the header alone is named.
    let typo = dir.join("typo.toml");
    std::fs::write(&typo, "[envelop]   # the safety envelope\nmax_speed_mps = 3.0\n").unwrap();
    let out = check_config(&typo);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("`envelop`: unknown field `envelop`"), "{err}");
    assert!(!err.contains("# the safety"), "{err}");
    // A bad --link is named --link, not the file's link.url.
    let out = Command::new(BIN).args(["run", "--config", "configs/sitl.toml", "--link", "bogus:1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("`--link`") && !err.contains("link.url"), "{err}");
    // A good file: the TOML on stdout, one verdict line on stderr.
    let out = check_config(Path::new("configs/px4.toml"));
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.lines().any(|l| l.starts_with("check-config: configs/px4.toml is valid")), "{err}");
    assert!(!String::from_utf8_lossy(&out.stdout).contains("check-config:"));
}

#[test]
fn every_problem_of_a_file_is_listed_with_its_line_by_check_config_and_run() {
    // GIVEN three different problems: a range error, a mistyped key, a wrong type.
    let file = scratch().join("three.toml");
    std::fs::write(&file, "[runtime]\ncontrol_rate_hz = 0\n\n[link]\nurll = \"udpin:0.0.0.0:14540\"\n[detection]\nmax_age_s = \"old\"\n").unwrap();
    let f = file.to_str().unwrap();
    let expected = [
        format!("{f}: line 2, column 19: `runtime.control_rate_hz`: must be in [2, 200], got 0"),
        format!("{f}: line 5, column 1: `link.urll`: unknown field `urll`"),
        format!("{f}: line 7, column 13: `detection.max_age_s`: invalid type"),
    ];
    // WHEN check-config reads it THEN all three, in file order, then the verdict.
    let out = check_config(&file);
    assert_eq!(out.status.code(), Some(2));
    assert!(out.stdout.is_empty());
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 4, "{err}");
    for (line, want) in lines.iter().zip(&expected) {
        assert!(line.starts_with(want.as_str()), "{line:?} is not {want:?}");
    }
    assert_eq!(lines[3], format!("check-config: {f} is not valid: 3 problems"));
    // AND run stops before opening anything, listing the same three.
    let out = Command::new(BIN).args(["run", "--config", f]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("3 problems in {f}")), "{err}");
    for want in &expected {
        assert!(err.contains(want.as_str()), "{want:?} not in {err}");
    }
}

#[test]
fn run_without_an_autopilot_says_it_waits_in_plain_text() {
    // Nobody listens on this port: boxtrack waits, and says so; stderr is a pipe, so no colour.
    let _ = std::fs::remove_file(scratch().join("waiting.tlog"));
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let mut child = Command::new(BIN)
        .args(["run", "--config", "configs/sitl.toml", "--link", &format!("udpout:127.0.0.1:{port}")])
        .args(["--detections", "udp:127.0.0.1:0", "--tlog", scratch().join("waiting.tlog").to_str().unwrap()])
        .env("BOXTRACK_LOG", "info")
        .env_remove("NO_COLOR")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Every stderr line, as it comes, to this thread: stop the child once it has said it
    // waits (no sleep standing in for that).
    let (tx, lines) = std::sync::mpsc::channel::<String>();
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let waiting = format!("waiting for a HEARTBEAT on udpout:127.0.0.1:{port}");
    let mut err = String::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(15);
    while !err.contains(&waiting) {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match lines.recv_timeout(left) {
            Ok(line) => err.push_str(&(line + "\n")),
            Err(e) => panic!("no {waiting:?} within 15 s ({e}): {err}"),
        }
    }
    // SAFETY: sending a signal to our own child.
    assert_eq!(unsafe { libc_kill(child.id() as i32, 2) }, 0);
    let status = child.wait().unwrap();
    reader.join().unwrap();
    err.extend(lines.try_iter().map(|l| l + "\n"));
    assert!(status.success(), "{status:?}: {err}");
    assert!(!err.contains('\u{1b}'), "ANSI escapes in redirected stderr: {err}");
    // A normal stop is information, and the summary has no Rust Option noise.
    assert!(err.lines().filter(|l| l.contains("boxtrack: stopped")).all(|l| l.contains("INFO")), "{err}");
    assert!(!err.contains("Some(") && !err.contains("None"), "{err}");
    assert!(err.contains("garbage bytes") && err.contains("CRC failures"), "{err}");
}
