//! The flight record of a live run, read by pymavlink: `boxtrack run` in-process against the
//! fake autopilot with detections, then `$BOXTRACK_PYTHON tests/py/read_tlog.py PATH`
//! (default interpreter `python3`; the test fails, saying so, if pymavlink is missing).
//! What pymavlink finds must be what the run counted and what our own reader finds.

mod run_fake;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use boxtrack::link::dialect::MavMessage;
use boxtrack::runtime;
use boxtrack::runtime::supervisor::EngageMode;
use boxtrack::tlog::TlogReader;
use mavlink::Message;
use run_fake::*;

const T: Duration = Duration::from_secs(15);

/// What `read_tlog.py` prints.
#[derive(Debug, serde::Deserialize)]
struct Report {
    total: u64,
    bad_data: u64,
    types: BTreeMap<String, u64>,
    sources: BTreeMap<String, u64>,
    named: BTreeMap<String, u64>,
    first_time_s: f64,
    last_time_s: f64,
}

fn pymavlink_report(tlog: &Path) -> Report {
    let python = std::env::var("BOXTRACK_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/read_tlog.py");
    let out = std::process::Command::new(&python).arg(&script).arg(tlog).output().unwrap_or_else(|e| {
        panic!("cannot run {python:?} (BOXTRACK_PYTHON): {e}; point BOXTRACK_PYTHON at a Python with pymavlink, e.g. sitl/.venv/bin/python")
    });
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{python} tests/py/read_tlog.py failed ({}): {stderr}\nIf pymavlink is missing: set BOXTRACK_PYTHON to a Python that has it (sitl/.venv/bin/python).",
        out.status
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("read_tlog.py output: {e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// Message counts per `TYPE@SYS:COMP` from our own reader.
fn rust_sources(tlog: &Path) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for rec in TlogReader::open(tlog).unwrap() {
        let (h, msg) = rec.unwrap().decode().unwrap();
        *out.entry(format!("{}@{}:{}", msg.message_name(), h.system_id, h.component_id)).or_insert(0) += 1;
    }
    out
}

#[tokio::test]
async fn pymavlink_reads_every_record_of_a_tracking_run() {
    let cfg = FakeConfig::px4();
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..cfg }).await;
    let dir = std::env::temp_dir().join(format!("boxtrack-run-tlog-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tlog = dir.join("flight.tlog");
    let _ = std::fs::remove_file(&tlog);
    let mut c = config_for(&fake, EngageMode::Manual);
    c.tlog.path = Some(tlog.clone());
    let run = runtime::start(c).await.unwrap();
    assert_eq!(run.tlog_path.as_deref(), Some(tlog.as_path()));
    let boxes = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
    let tracking = std::time::Instant::now();
    fake.wait_until(T, "100 setpoints while tracking", |s| {
        s.received.iter().filter(|r| is_setpoint(&r.msg) && r.at > tracking).count() >= 100
    })
    .await;
    drop(boxes);
    let summary = run.shutdown().await.unwrap();
    // Everything sent has arrived (loopback) before the fake's counts are compared.
    let sent = summary.setpoints_sent + summary.proof_of_life_sent;
    fake.wait_until(T, "every setpoint sent", |s| s.count(is_setpoint) as u64 >= sent).await;

    let py = pymavlink_report(&tlog);
    let ours = rust_sources(&tlog);
    let src = |k: &str| py.sources.get(k).copied().unwrap_or(0);
    let named = |k: &str| py.named.get(k).copied().unwrap_or(0);

    // pymavlink and our reader agree on every frame, and nothing is torn or unreadable.
    assert_eq!(py.bad_data, 0, "{py:?}");
    assert_eq!(py.total, summary.records, "{py:?}\n{summary:?}");
    assert_eq!(py.sources, ours);
    // Our heartbeats and the autopilot's (1 Hz each) over the run's duration.
    let duration_s = py.last_time_s - py.first_time_s;
    assert_eq!(src("HEARTBEAT@1:191"), summary.heartbeats_sent);
    let ap_heartbeats = src("HEARTBEAT@1:1");
    assert!(ap_heartbeats >= 2 && (ap_heartbeats as f64) <= duration_s + 3.0, "{ap_heartbeats} in {duration_s:.1} s");
    // The setpoints: what was sent is what was logged is what the autopilot received.
    let logged = src("SET_POSITION_TARGET_LOCAL_NED@1:191");
    assert_eq!(logged, sent);
    assert_eq!(logged, fake.with(|s| s.count(is_setpoint)) as u64);
    let rate_hz = logged as f64 / duration_s;
    assert!((30.0..=70.0).contains(&rate_hz), "setpoints at {rate_hz:.1} Hz over {duration_s:.1} s");
    // Telemetry as received, at the fake's 50 Hz.
    assert!(src("ATTITUDE@1:1") as f64 >= 0.5 * 50.0 * duration_s, "{py:?}");
    // One detection record set per frame, one selected box per frame, one estimate per step.
    assert!(summary.boxes_fused >= 20, "{summary:?}");
    assert_eq!(named("DEBUG_VECT:DET_TIME"), summary.detection_frames);
    assert_eq!(py.types.get("CAMERA_TRACKING_IMAGE_STATUS").copied().unwrap_or(0), summary.detection_selected);
    assert_eq!(named("DEBUG_VECT:DET_BOX0"), summary.detection_selected);
    assert_eq!(named("DEBUG_VECT:DET_BOX1"), summary.detection_selected);
    for name in ["DEBUG_VECT:TGT_POS", "DEBUG_VECT:TGT_VEL", "DEBUG_VECT:TGT_FEAT", "DEBUG_VECT:TGT_PSD", "DEBUG_VECT:TGT_VSD"] {
        assert_eq!(named(name), summary.estimates_recorded, "{name}");
    }
    for name in ["NAMED_VALUE_FLOAT:TGT_NIS", "NAMED_VALUE_FLOAT:TGT_RANGE", "NAMED_VALUE_INT:TGT_FUSE", "NAMED_VALUE_INT:TGT_VCONF"] {
        assert_eq!(named(name), summary.estimates_recorded, "{name}");
    }
    assert!(summary.estimates_recorded >= summary.boxes_fused);
    // Every detection the runtime received is one frame in the log (none dropped here).
    assert_eq!(summary.detection_dropped, 0);
    assert_eq!(summary.detection_frames, summary.detection_datagrams);
    // The run's STATUSTEXTs are in the log too, as sent.
    let texts = fake.with(|s| s.count(|m| matches!(m, MavMessage::STATUSTEXT(_)))) as u64;
    assert_eq!(src("STATUSTEXT@1:191"), texts);
}

#[tokio::test]
async fn an_existing_tlog_is_never_overwritten() {
    let fake = FakeAutopilot::start(FakeConfig::px4()).await;
    let dir = std::env::temp_dir().join(format!("boxtrack-run-tlog-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tlog = dir.join("exists.tlog");
    std::fs::write(&tlog, b"yesterday's flight").unwrap();
    let mut c = config_for(&fake, EngageMode::Manual);
    c.tlog.path = Some(tlog.clone());
    let err = runtime::start(c).await.err().expect("refused");
    assert!(matches!(&err, runtime::RunError::TlogExists(p) if *p == tlog), "{err}");
    assert!(err.to_string().contains(tlog.to_str().unwrap()), "{err}");
    assert_eq!(std::fs::read(&tlog).unwrap(), b"yesterday's flight");
    // Nothing was sent to the vehicle.
    fake.with(|s| assert!(s.received.is_empty()));
    // `{utc}` gives every run its own file.
    let mut c = config_for(&fake, EngageMode::Manual);
    c.tlog.path = Some(dir.join("run-{utc}.tlog"));
    let run = runtime::start(c).await.unwrap();
    let path = run.tlog_path.clone().unwrap();
    let name = path.file_name().unwrap().to_str().unwrap().to_owned();
    assert!(name.starts_with("run-2") && name.ends_with("Z.tlog") && !name.contains('{'), "{name}");
    run.shutdown().await.unwrap();
    assert!(TlogReader::open(&path).unwrap().count() > 0);
    std::fs::remove_file(&path).unwrap();
}
