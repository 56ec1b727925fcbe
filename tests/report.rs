//! `boxtrack report` on real flight records: a tracking run of `boxtrack run` against the
//! fake autopilot, the same file cut short as SIGKILL or a power loss would leave it, and a
//! file with nothing but telemetry. Every plot of the full run has data; the cut one still
//! renders and says so; the bare one names every record it lacks. The headless Chromium check
//! of the page (`page_loads_in_headless_chromium`, needs the `chromium` binary) is ignored by
//! default; `.ci/run` runs it.

mod run_fake;

use std::path::{Path, PathBuf};
use std::time::Duration;

use boxtrack::report::html::{page, PageOptions};
use boxtrack::runtime;
use boxtrack::runtime::supervisor::EngageMode;
use run_fake::*;

const T: Duration = Duration::from_secs(15);
const PLOTS: [&str; 7] = ["tracks", "range", "image-error", "speed", "nis", "states", "detections"];

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("boxtrack-report-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A tracking run's tlog (the fake's operator engages; 50 boxes/s).
async fn flight_tlog(name: &str) -> PathBuf {
    let fake = FakeAutopilot::start(FakeConfig { operator_engages: true, ..FakeConfig::px4() }).await;
    let tlog = dir().join(name);
    let _ = std::fs::remove_file(&tlog);
    let mut c = config_for(&fake, EngageMode::Manual);
    c.tlog.path = Some(tlog.clone());
    let run = runtime::start(c).await.unwrap();
    let boxes = DetectionSender::start(run.detection_addr.unwrap(), 50.0).await;
    fake.wait_until(T, "tracking", |s| said(s, "tracking")).await;
    let tracking = std::time::Instant::now();
    fake.wait_until(T, "150 setpoints while tracking", |s| {
        s.received.iter().filter(|r| is_setpoint(&r.msg) && r.at > tracking).count() >= 150
    })
    .await;
    drop(boxes);
    // Let it coast and lose the target, so the timeline has more than one state.
    fake.wait_until(T, "target lost", |s| said(s, "target lost")).await;
    run.shutdown().await.unwrap();
    tlog
}

fn render(tlog: &Path) -> (boxtrack::report::Flight, String) {
    let f = boxtrack::report::read(tlog).unwrap();
    let html = page(&f, &PageOptions { d_exp_m: 5.5, d_exp_source: "test".into() });
    (f, html)
}

/// `data-points` of each plot figure, by id.
fn plot_points(html: &str) -> Vec<(String, usize)> {
    html.split("<figure class=\"plot")
        .skip(1)
        .map(|s| {
            let id = s.split("id=\"plot-").nth(1).unwrap().split('"').next().unwrap().to_owned();
            let n = s.split("data-points=\"").nth(1).unwrap().split('"').next().unwrap().parse().unwrap();
            (id, n)
        })
        .collect()
}

fn assert_self_contained(html: &str) {
    assert!(html.starts_with("<!DOCTYPE html>") && html.trim_end().ends_with("</html>"));
    for banned in ["<script", "http://", "https://", "@import", "url(http", "<link"] {
        // The SVG namespace is the one URL allowed (it is a name, never fetched).
        let n = html.matches(banned).count() - if banned == "http://" { html.matches("http://www.w3.org/2000/svg").count() } else { 0 };
        assert_eq!(n, 0, "{banned} in the page");
    }
    assert!(!html.contains("NaN") && !html.contains("inf\""));
}

#[tokio::test]
async fn every_plot_of_a_tracking_run_has_data_and_a_cut_log_still_renders() {
    let tlog = flight_tlog("flight.tlog").await;
    let (f, html) = render(&tlog);
    assert_self_contained(&html);
    let points = plot_points(&html);
    assert_eq!(points.iter().map(|p| p.0.as_str()).collect::<Vec<_>>(), PLOTS);
    for (id, n) in &points {
        assert!(*n >= 5, "plot {id} has {n} points");
    }
    assert!(!html.contains("figure class=\"plot missing"), "{:?}", f.missing);
    // What the summary says comes from the log: the autopilot, fused boxes, states, counters.
    assert!(f.missing.is_empty(), "{:?}", f.missing);
    assert_eq!(f.autopilot, Some(boxtrack::link::flavour::Autopilot::Px4));
    assert!(f.fuse_count(boxtrack::tlog::records::FusionCode::Fused) >= 20);
    assert!(f.latency_record_us.len() >= 20 && f.setpoint_rate_hz().unwrap() > 20.0);
    assert!(f.timeline().engaged_s > 0.5, "{:?}", f.ours);
    assert!(html.contains("target lost"));
    assert!(f.resets.iter().any(|r| r.reason == "target lost"), "{:?}", f.resets);
    if let Ok(out) = std::env::var("BOXTRACK_REPORT_OUT") {
        std::fs::write(out, &html).unwrap();
    }

    // Cut inside a record, as a SIGKILL during a write or a power loss leaves it.
    let bytes = std::fs::read(&tlog).unwrap();
    let cut = dir().join("cut.tlog");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3 + 5]).unwrap();
    let (fc, html) = render(&cut);
    assert!(fc.truncated_tail && fc.records < f.records && fc.records > 100);
    assert!(html.contains("cut short"));
    assert_self_contained(&html);
}

#[test]
fn a_log_without_boxtrack_records_names_what_it_lacks() {
    use boxtrack::link::dialect::{self as apm, MavMessage};
    // Only the autopilot's HEARTBEAT: what a tlog from another program could hold.
    let path = dir().join("bare.tlog");
    let _ = std::fs::remove_file(&path);
    let mut w = boxtrack::tlog::TlogWriter::create(&path).unwrap();
    let hb = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: PX4_POSCTL,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: apm::MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    });
    for i in 0..3u64 {
        let mut raw = mavlink::MAVLinkV2MessageRaw::new();
        raw.serialize_message(mavlink::MavHeader { system_id: 1, component_id: 1, sequence: i as u8 }, &hb);
        w.write_frame(1_700_000_000_000_000 + i * 1_000_000, raw.raw_bytes()).unwrap();
    }
    w.finish().unwrap();
    let (f, html) = render(&path);
    assert_self_contained(&html);
    assert_eq!(f.records, 3);
    assert!(f.missing.contains(&"TGT_POS") && f.missing.contains(&"DET_TIME"), "{:?}", f.missing);
    assert!(html.contains("Not found: TGT_POS."));
    assert_eq!(f.modes.len(), 1);
    assert_eq!(f.modes[0].name, "POSCTL");
    // Every plot is there, saying what it lacks instead of drawing nothing.
    let points = plot_points(&html);
    assert_eq!(points.len(), PLOTS.len());
    assert!(points.iter().all(|p| p.1 == 0));
    assert_eq!(html.matches("No data:").count(), PLOTS.len());
}

/// Renders a tracking run's report in headless Chromium: the page loads with no console
/// error, each plot's SVG is in the DOM with a drawn line, and a screenshot is taken
/// (`BOXTRACK_REPORT_SCREENSHOT`, default in the temp directory) for a person to look at.
#[tokio::test]
#[ignore = "needs the chromium binary (Debian package `chromium`); .ci/run runs it"]
async fn page_loads_in_headless_chromium() {
    let tlog = flight_tlog("chromium.tlog").await;
    let (_, html) = render(&tlog);
    let page_path = dir().join("report.html");
    std::fs::write(&page_path, &html).unwrap();
    let chromium = std::env::var("BOXTRACK_CHROMIUM").unwrap_or_else(|_| "chromium".into());
    let profile = dir().join("chromium-profile");
    let url = format!("file://{}", page_path.display());
    let common = |c: &mut std::process::Command| {
        c.args(["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions"])
            .arg(format!("--user-data-dir={}", profile.display()))
            .args(["--enable-logging=stderr", "--v=0"]);
    };
    let mut dump = std::process::Command::new(&chromium);
    common(&mut dump);
    let out = dump.arg("--dump-dom").arg(&url).output().unwrap_or_else(|e| panic!("cannot run {chromium}: {e}"));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let dom = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Chromium logs page console messages as `CONSOLE(...)` / "Uncaught"; a page without
    // script has none, and a broken SVG or a failed load would show here.
    for bad in ["CONSOLE", "Uncaught", "ERR_FILE_NOT_FOUND", "Failed to load"] {
        assert!(!stderr.contains(bad), "{bad} in chromium's log:\n{stderr}");
    }
    for id in PLOTS {
        let fig = dom.split(&format!("id=\"plot-{id}\"")).nth(1).unwrap_or_else(|| panic!("plot {id} not in the DOM"));
        let fig = fig.split("</figure>").next().unwrap();
        assert!(fig.contains("<svg"), "plot {id} has no svg");
        assert!(fig.split("<path d=\"M").skip(1).any(|p| p.split('"').next().unwrap().contains(" L")), "plot {id} draws no line");
    }
    let shot = std::env::var("BOXTRACK_REPORT_SCREENSHOT").map(PathBuf::from).unwrap_or_else(|_| dir().join("report.png"));
    let mut s = std::process::Command::new(&chromium);
    common(&mut s);
    let out = s.arg(format!("--screenshot={}", shot.display())).arg("--window-size=1500,3000").arg(&url).output().unwrap();
    assert!(out.status.success() && shot.exists(), "{}", String::from_utf8_lossy(&out.stderr));
    eprintln!("screenshot: {}", shot.display());
}
