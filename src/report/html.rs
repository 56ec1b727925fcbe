//! The report page: one self-contained HTML file (inline CSS and SVG; no script, no font,
//! nothing fetched). The plots are `crate::plot` panels, the same code as `boxtrack sim`'s
//! figures.
//!
//! Each plot is a `<figure class="plot" id="plot-NAME" data-points="N">` (N = finite points
//! drawn); a plot with nothing to draw is a `<figure class="plot missing">` saying which
//! records were not found. The page's tests count on this structure.

use std::fmt::Write;

use super::{quantile, Flight, ENGAGEMENT, NIS_BAND_95, PHASES};
use crate::plot::{render_with_ids, Panel, Series};
use crate::tlog::records::{FusionCode, COUNTERS};

const VEHICLE: &str = "#1f77b4";
const TARGET: &str = "#d62728";
const OTHER: &str = "#2ca02c";
const GREY: &str = "#777777";

/// What the page needs besides the tlog.
#[derive(Debug, Clone)]
pub struct PageOptions {
    /// The controller's desired distance (m), and where it came from.
    pub d_exp_m: f64,
    pub d_exp_source: String,
}

fn esc(t: &str) -> String {
    t.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn fmt_opt(v: Option<f64>, unit: &str, decimals: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.decimals$} {unit}").trim_end().to_owned(),
        _ => "–".into(),
    }
}

fn hms(s: f64) -> String {
    let s = s.max(0.0);
    let (m, sec) = ((s / 60.0).floor(), s % 60.0);
    if m >= 60.0 {
        format!("{}:{:02}:{:04.1}", (m / 60.0).floor(), (m % 60.0) as u32, sec)
    } else {
        format!("{}:{:04.1}", m as u32, sec)
    }
}

fn finite_points(p: &Panel) -> usize {
    p.series.iter().map(|s| s.points.iter().filter(|q| q.0.is_finite() && q.1.is_finite()).count()).sum()
}

/// A panel as a figure, or the note of what it lacks.
fn figure(out: &mut String, id: &str, panel: Panel, needs: &str) {
    if panel.has_data() {
        let n = finite_points(&panel);
        let svg = render_with_ids(&[panel], &format!("{id}-"));
        let _ = writeln!(out, r#"<figure class="plot" id="plot-{id}" data-points="{n}">{svg}</figure>"#);
    } else {
        let _ = writeln!(
            out,
            r#"<figure class="plot missing" id="plot-{id}" data-points="0"><h3>{}</h3><p>No data: {} not found in this tlog.</p></figure>"#,
            esc(&panel.title),
            esc(needs)
        );
    }
}

fn row(out: &mut String, k: &str, v: &str) {
    let _ = writeln!(out, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(v));
}

/// The whole page.
pub fn page(f: &Flight, opt: &PageOptions) -> String {
    let mut o = String::new();
    let name = f.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let _ = writeln!(
        o,
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>boxtrack flight report: {}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em auto; max-width: 1500px; color: #222; }}
h1 {{ font-size: 1.4em; }} h2 {{ font-size: 1.15em; margin-top: 1.4em; border-bottom: 1px solid #ccc; }}
h3 {{ font-size: 1em; margin: 0.3em 0; }}
table {{ border-collapse: collapse; margin: 0.4em 0; font-size: 0.92em; }}
th, td {{ border: 1px solid #ddd; padding: 0.2em 0.6em; text-align: left; vertical-align: top; }}
th {{ background: #f4f4f4; font-weight: normal; }}
.cols {{ display: flex; flex-wrap: wrap; gap: 1.5em; align-items: flex-start; }}
.plots {{ display: flex; flex-wrap: wrap; gap: 0.8em; }}
figure.plot {{ margin: 0; border: 1px solid #e4e4e4; }}
figure.missing {{ width: 700px; padding: 0.6em; background: #fafafa; color: #844; }}
.warn {{ color: #a40; }} .note {{ color: #555; font-size: 0.9em; }}
.guided {{ background: #e3f3e3; }}
</style></head><body>
<h1>boxtrack flight report: {}</h1>"#,
        esc(&name),
        esc(&name)
    );
    notes(&mut o, f);
    summary(&mut o, f, opt);
    let _ = writeln!(o, "<h2>Plots</h2><div class=\"plots\">");
    plots(&mut o, f, opt);
    let _ = writeln!(o, "</div>");
    texts(&mut o, f);
    let _ = writeln!(
        o,
        "<p class=\"note\">Written by <code>boxtrack report</code> {} from {} ({} records, {} bytes). Times are seconds from the first record.</p>\n</body></html>",
        env!("CARGO_PKG_VERSION"),
        esc(&f.path.display().to_string()),
        f.records,
        f.bytes
    );
    o
}

fn notes(o: &mut String, f: &Flight) {
    let mut items = Vec::new();
    if f.truncated_tail {
        items.push("The file ends inside a record (cut short: SIGKILL or power loss); everything before it is shown.".to_owned());
    }
    if let Some(c) = &f.corrupt {
        items.push(format!("Reading stopped: {c}. What came before is shown."));
    }
    if f.undecodable > 0 {
        items.push(format!("{} records did not decode (CRC or unknown message) and were skipped.", f.undecodable));
    }
    if f.dry_run {
        items.push("This was a dry run: setpoints and mode commands were recorded, not sent.".to_owned());
    }
    for m in &f.missing {
        items.push(format!("Not found: {m}."));
    }
    if items.is_empty() {
        return;
    }
    let _ = writeln!(o, "<h2>What this log lacks</h2><ul id=\"notes\">");
    for i in items {
        let _ = writeln!(o, "<li class=\"warn\">{}</li>", esc(&i));
    }
    let _ = writeln!(o, "</ul>");
}

fn summary(o: &mut String, f: &Flight, opt: &PageOptions) {
    let tl = f.timeline();
    let _ = writeln!(o, "<h2>Summary</h2><div class=\"cols\"><table id=\"summary\">");
    row(o, "duration", &hms(f.duration_s()));
    let start = f.t0_unix_us as f64 * 1e-6;
    row(o, "start (UNIX s)", &format!("{start:.3}"));
    let ap = match (f.autopilot, f.vehicle) {
        (Some(a), Some(v)) => format!("{} {} (system {})", a.name(), v.class.name(), f.system_id.unwrap_or(0)),
        (Some(a), None) => format!("{} (system {})", a.name(), f.system_id.unwrap_or(0)),
        _ => "not found (no autopilot HEARTBEAT)".into(),
    };
    row(o, "autopilot", &ap);
    row(o, "engaged (boxtrack's STATUSTEXTs)", &hms(tl.engaged_s));
    row(o, "in offboard / GUIDED (HEARTBEAT)", &hms(f.guided_s()));
    let frames = f.detections.len();
    let boxes: u64 = f.detections.iter().map(|d| d.n_boxes as u64).sum();
    let selected = f.detections.iter().filter(|d| d.selected).count();
    row(o, "detection frames recorded (after validation)", &format!("{frames} ({boxes} boxes)"));
    row(o, "frames with a target offered to the estimator", &selected.to_string());
    row(
        o,
        "boxes fused / initialised / rejected by the NIS gate",
        &format!("{} / {} / {}", f.fuse_count(FusionCode::Fused), f.fuse_count(FusionCode::Initialised), f.fuse_count(FusionCode::RejectedNis)),
    );
    row(o, "estimator steps that failed", &f.fuse_count(FusionCode::Error).to_string());
    let lat = |v: &[f64], q| quantile(v, q).map(|x| x * 1e-3);
    row(
        o,
        "latency capture → setpoint p50 / p99",
        &format!("{} / {}", fmt_opt(lat(&f.latency_capture_us, 0.5), "ms", 2), fmt_opt(lat(&f.latency_capture_us, 0.99), "ms", 2)),
    );
    row(
        o,
        "latency frame recorded → setpoint p50 / p99",
        &format!("{} / {}", fmt_opt(lat(&f.latency_record_us, 0.5), "ms", 3), fmt_opt(lat(&f.latency_record_us, 0.99), "ms", 3)),
    );
    row(o, "setpoints sent", &format!("{} ({} mean while streaming)", f.setpoints.len(), fmt_opt(f.setpoint_rate_hz(), "Hz", 1)));
    row(o, "d_exp", &format!("{:.2} m ({})", opt.d_exp_m, opt.d_exp_source));
    let _ = writeln!(o, "</table>");

    // Drops by reason.
    let _ = writeln!(o, "<table id=\"drops\"><tr><th colspan=\"2\"><b>dropped, by reason</b></th></tr>");
    if f.counters.is_empty() {
        let _ = writeln!(o, "<tr><td colspan=\"2\">no counter records in this log</td></tr>");
    }
    for (name, what) in COUNTERS {
        if let Some(v) = f.counters.get(name) {
            let label = if name.starts_with("DRP_") { format!("detection frames: {what}") } else { what.to_owned() };
            row(o, &label, &v.to_string());
        }
    }
    row(o, "boxes rejected by the NIS gate", &f.fuse_count(FusionCode::RejectedNis).to_string());
    row(o, "detection frames without a target", &(frames - selected).to_string());
    let _ = writeln!(o, "</table>");

    // Resets.
    let _ = writeln!(o, "<table id=\"resets\"><tr><th colspan=\"2\"><b>filter resets ({})</b></th></tr>", f.resets.len());
    for r in f.resets.iter().take(40) {
        row(o, &format!("{:.1} s", r.t_s), &r.reason);
    }
    if f.resets.len() > 40 {
        row(o, "…", &format!("{} more", f.resets.len() - 40));
    }
    let _ = writeln!(o, "</table>");

    // Mode timeline.
    let _ = writeln!(o, "<table id=\"modes\"><tr><th colspan=\"3\"><b>autopilot mode timeline</b></th></tr>");
    if f.modes.is_empty() {
        let _ = writeln!(o, "<tr><td colspan=\"3\">no autopilot HEARTBEAT</td></tr>");
    }
    for m in f.modes.iter().take(60) {
        let cls = if m.guided { " class=\"guided\"" } else { "" };
        let _ = writeln!(
            o,
            "<tr{cls}><td>{:.1} – {:.1} s</td><td>{}</td><td>{}</td></tr>",
            m.t0_s,
            m.t1_s,
            esc(&m.name),
            if m.armed { "armed" } else { "disarmed" }
        );
    }
    if f.modes.len() > 60 {
        let _ = writeln!(o, "<tr><td colspan=\"3\">… {} more</td></tr>", f.modes.len() - 60);
    }
    let _ = writeln!(o, "</table></div>");
}

fn plots(o: &mut String, f: &Flight, opt: &PageOptions) {
    // Tracks: E on x, N on y, one metre the same on both.
    figure(
        o,
        "tracks",
        Panel {
            title: "vehicle and estimated target (local NED, m)".into(),
            x_label: "E (m)".into(),
            y_label: "N (m)".into(),
            equal_aspect: true,
            series: vec![
                Series::new("vehicle (dot: where it ended)", VEHICLE, false, f.vehicle_ned.iter().map(|p| (p.2, p.1)).collect())
                    .with_end_marker(),
                Series::new("estimated target", TARGET, true, f.target_ned.iter().map(|p| (p.2, p.1)).collect()).with_end_marker(),
            ],
            ..Panel::default()
        },
        "LOCAL_POSITION_NED and TGT_POS",
    );
    let end = f.duration_s();
    let has_range = !f.range.is_empty();
    figure(
        o,
        "range",
        Panel {
            title: "distance to the target against d_exp".into(),
            x_label: "t (s)".into(),
            y_label: "m".into(),
            series: vec![
                Series::new("camera–target range (TGT_RANGE)", TARGET, false, f.range.clone()),
                Series::new("horizontal distance", VEHICLE, false, f.horizontal_distance()),
                Series::new("d_exp", GREY, true, if has_range { vec![(0.0, opt.d_exp_m), (end, opt.d_exp_m)] } else { vec![] }),
            ],
            ..Panel::default()
        },
        "TGT_RANGE",
    );
    figure(
        o,
        "image-error",
        Panel {
            title: "image-plane error: selected box centre − image centre".into(),
            x_label: "t (s)".into(),
            y_label: "fraction of the image".into(),
            series: vec![
                Series::new("u (of width)", VEHICLE, false, with_gaps(f.box_centre.iter().map(|p| (p.0, p.1 - 0.5)), 0.5)),
                Series::new("v (of height)", TARGET, false, with_gaps(f.box_centre.iter().map(|p| (p.0, p.2 - 0.5)), 0.5)),
            ],
            ..Panel::default()
        },
        "CAMERA_TRACKING_IMAGE_STATUS records",
    );
    figure(
        o,
        "speed",
        Panel {
            title: "estimated target speed".into(),
            x_label: "t (s)".into(),
            y_label: "m/s".into(),
            series: vec![
                Series::new("horizontal", TARGET, false, f.target_vel.iter().map(|v| (v.0, v.1.hypot(v.2))).collect()),
                Series::new("vertical (down)", GREY, false, f.target_vel.iter().map(|v| (v.0, v.3)).collect()),
            ],
            ..Panel::default()
        },
        "TGT_VEL",
    );
    let nis: Vec<(f64, f64)> = f.nis.iter().copied().filter(|p| p.1.is_finite()).collect();
    let band = |y: f64| if nis.is_empty() { vec![] } else { vec![(0.0, y), (end, y)] };
    let outside = nis.iter().filter(|p| p.1 < NIS_BAND_95.0 || p.1 > NIS_BAND_95.1).count();
    figure(
        o,
        "nis",
        Panel {
            title: format!(
                "NIS of the box rows (m = 3), 95 % band [{}, {}]: {:.1} % outside (5 % expected)",
                NIS_BAND_95.0,
                NIS_BAND_95.1,
                if nis.is_empty() { 0.0 } else { 100.0 * outside as f64 / nis.len() as f64 }
            ),
            x_label: "t (s)".into(),
            y_label: "NIS".into(),
            series: vec![
                Series::new("NIS", TARGET, false, nis.clone()),
                Series::new("95 % band", GREY, true, band(NIS_BAND_95.0)),
                Series::new("", GREY, true, band(NIS_BAND_95.1)),
            ],
            ..Panel::default()
        },
        "TGT_NIS (finite)",
    );
    let tl = f.timeline();
    let has_states = !f.ours.is_empty();
    figure(
        o,
        "states",
        Panel {
            title: "boxtrack's state machine (from its STATUSTEXTs)".into(),
            x_label: "t (s)".into(),
            y_label: "".into(),
            series: if has_states {
                vec![Series::new("phase", TARGET, false, tl.phase), Series::new("engagement", VEHICLE, false, tl.engagement)]
            } else {
                vec![]
            },
            y_ticks: PHASES.iter().chain(ENGAGEMENT.iter()).map(|(y, n)| (*y, (*n).to_owned())).collect(),
            ..Panel::default()
        },
        "boxtrack's STATUSTEXTs",
    );
    let ps = if f.detections.is_empty() { vec![] } else { f.per_second() };
    figure(
        o,
        "detections",
        Panel {
            title: "detections per second".into(),
            x_label: "t (s)".into(),
            y_label: "per second".into(),
            series: vec![
                Series::new("frames recorded", VEHICLE, false, ps.iter().map(|p| (p.0, p.1)).collect()),
                Series::new("boxes fused", OTHER, false, ps.iter().map(|p| (p.0, p.2)).collect()),
            ],
            ..Panel::default()
        },
        "DET_TIME",
    );
}

/// Breaks a line where consecutive samples are more than `gap_s` apart (no box then).
fn with_gaps(points: impl Iterator<Item = (f64, f64)>, gap_s: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut last: Option<f64> = None;
    for (t, y) in points {
        if last.is_some_and(|l| t - l > gap_s) {
            out.push((f64::NAN, f64::NAN));
        }
        out.push((t, y));
        last = Some(t);
    }
    out
}

fn texts(o: &mut String, f: &Flight) {
    let _ = writeln!(o, "<h2>Messages</h2><div class=\"cols\">");
    for (title, list, id) in [("boxtrack's STATUSTEXTs", &f.ours, "ours"), ("the autopilot's STATUSTEXTs", &f.theirs, "theirs")] {
        let _ = writeln!(o, "<table id=\"texts-{id}\"><tr><th colspan=\"2\"><b>{} ({})</b></th></tr>", esc(title), list.len());
        for x in list.iter().take(200) {
            let cls = if x.severity <= 4 { " class=\"warn\"" } else { "" };
            let _ = writeln!(o, "<tr{cls}><td>{:.2} s</td><td>{}</td></tr>", x.t_s, esc(&x.text));
        }
        if list.len() > 200 {
            let _ = writeln!(o, "<tr><td colspan=\"2\">… {} more</td></tr>", list.len() - 200);
        }
        let _ = writeln!(o, "</table>");
    }
    let _ = writeln!(o, "</div>");
}
