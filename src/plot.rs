//! Hand-written SVG line charts, enough for the paper's figures and the flight report: a few
//! series per panel, axes with round ticks (or named ticks, for a state timeline), a legend on
//! its own background in a corner or, for many overlaid series, under the plot where it
//! covers nothing, optionally an equal-aspect (map) panel. `boxtrack sim` writes these as
//! files (`sim::record`), `boxtrack report` inlines them in its HTML page (`report`).
//!
//! Owns: turning series of points into SVG text. Must never: do I/O (the caller writes the
//! string), or emit a non-finite coordinate (non-finite points break a line instead).

use std::fmt::Write;

/// One line on a panel.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    /// CSS colour.
    pub colour: &'static str,
    pub dashed: bool,
    pub points: Vec<(f64, f64)>,
    /// A dot on the last finite point (where a track ends; visible even if it never moved).
    pub end_marker: bool,
}

impl Series {
    pub fn new(name: &str, colour: &'static str, dashed: bool, points: Vec<(f64, f64)>) -> Self {
        Self { name: name.to_owned(), colour, dashed, points, end_marker: false }
    }

    pub fn with_end_marker(mut self) -> Self {
        self.end_marker = true;
        self
    }
}

/// Where a panel's legend goes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Legend {
    /// Top right inside the plot, on a translucent white box: for a few series, whose top
    /// right corner is usually empty.
    #[default]
    Inside,
    /// Under the plot, outside the data (the panel grows by its rows): for series overlaid
    /// across the whole plot, where any corner would hide some of them.
    Below,
}

/// One panel: axes, labels and its series.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Same scale on both axes (trajectories in the plane).
    pub equal_aspect: bool,
    pub series: Vec<Series>,
    /// Named y ticks (value, label) instead of numeric ones, e.g. the states of a timeline.
    /// Empty: numeric ticks.
    pub y_ticks: Vec<(f64, String)>,
    pub legend: Legend,
}

impl Panel {
    /// Whether any series has at least one finite point.
    pub fn has_data(&self) -> bool {
        self.series.iter().any(|s| s.points.iter().any(|p| p.0.is_finite() && p.1.is_finite()))
    }

    /// The series the legend names.
    fn named(&self) -> Vec<&Series> {
        self.series.iter().filter(|s| !s.name.is_empty()).collect()
    }

    /// Width (px) of one legend entry: the swatch, then the longest name.
    fn legend_entry_w(&self) -> f64 {
        40.0 + 7.0 * self.named().iter().map(|s| s.name.chars().count()).max().unwrap_or(0) as f64
    }

    /// Legend entries per row and rows, when the legend is below the plot.
    fn legend_grid(&self) -> (usize, usize) {
        let n = self.named().len();
        let per_row = (((PANEL_W - MARGIN_L - MARGIN_R) / self.legend_entry_w()).floor() as usize).max(1);
        (per_row, n.div_ceil(per_row))
    }

    /// The panel's height in the document (px).
    fn height(&self) -> f64 {
        match self.legend {
            Legend::Inside => PANEL_H,
            Legend::Below => PANEL_H + LEGEND_ROW_H * self.legend_grid().1 as f64 + LEGEND_GAP,
        }
    }
}

/// Lines longer than this are thinned (every k-th point) to keep the files small.
const MAX_POINTS: usize = 4000;

const PANEL_W: f64 = 720.0;
const PANEL_H: f64 = 360.0;
const MARGIN_L: f64 = 110.0;
const MARGIN_R: f64 = 20.0;
const MARGIN_T: f64 = 34.0;
const MARGIN_B: f64 = 46.0;
/// One row of a legend (px), and the gap above a legend under the plot.
const LEGEND_ROW_H: f64 = 16.0;
const LEGEND_GAP: f64 = 6.0;

/// Panels stacked vertically in one SVG document.
pub fn render(panels: &[Panel]) -> String {
    render_with_ids(panels, "")
}

/// As `render`, with `id_prefix` before the document's element ids, so several SVGs can be
/// inlined in one HTML page without their clip paths colliding.
pub fn render_with_ids(panels: &[Panel], id_prefix: &str) -> String {
    let height: f64 = panels.iter().map(Panel::height).sum();
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{PANEL_W}" height="{height}" viewBox="0 0 {PANEL_W} {height}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let mut y_off = 0.0;
    for p in panels {
        render_panel(&mut s, p, y_off, id_prefix);
        y_off += p.height();
    }
    s.push_str("</svg>\n");
    s
}

/// A 1-2-5 tick step giving about `target` intervals over `span`.
pub fn nice_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(1e-12);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

#[derive(Debug, Clone, Copy)]
struct Range {
    lo: f64,
    hi: f64,
}

impl Range {
    fn of<'a>(values: impl Iterator<Item = &'a f64>) -> Range {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values.filter(|v| v.is_finite()) {
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
        if !lo.is_finite() {
            return Range { lo: 0.0, hi: 1.0 };
        }
        if hi - lo < 1e-9 {
            return Range { lo: lo - 0.5, hi: hi + 0.5 };
        }
        let pad = 0.03 * (hi - lo);
        Range { lo: lo - pad, hi: hi + pad }
    }
    fn span(&self) -> f64 {
        self.hi - self.lo
    }
    fn widen_to(&self, span: f64) -> Range {
        let mid = 0.5 * (self.lo + self.hi);
        Range { lo: mid - 0.5 * span, hi: mid + 0.5 * span }
    }
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

fn escape(t: &str) -> String {
    t.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

fn render_panel(s: &mut String, p: &Panel, y_off: f64, id_prefix: &str) {
    let (x0, y0) = (MARGIN_L, y_off + MARGIN_T);
    let (w, h) = (PANEL_W - MARGIN_L - MARGIN_R, PANEL_H - MARGIN_T - MARGIN_B);
    let mut xr = Range::of(p.series.iter().flat_map(|s| s.points.iter().map(|q| &q.0)));
    let mut yr = Range::of(p.series.iter().flat_map(|s| s.points.iter().map(|q| &q.1)).chain(p.y_ticks.iter().map(|t| &t.0)));
    if p.equal_aspect {
        // Metres per pixel the same on both axes: widen the tighter one.
        let scale = (xr.span() / w).max(yr.span() / h);
        xr = xr.widen_to(scale * w);
        yr = yr.widen_to(scale * h);
    }
    let px = |x: f64| x0 + (x - xr.lo) / xr.span() * w;
    let py = |y: f64| y0 + h - (y - yr.lo) / yr.span() * h;
    let _ = writeln!(s, r##"<text x="{}" y="{}" font-size="14" font-weight="bold">{}</text>"##, x0, y_off + 20.0, escape(&p.title));
    let _ = writeln!(s, r##"<rect x="{x0}" y="{y0}" width="{w}" height="{h}" fill="none" stroke="#444"/>"##);
    // Grid and ticks.
    let xs = nice_step(xr.span(), 8.0);
    let mut t = (xr.lo / xs).ceil() * xs;
    while t <= xr.hi {
        let x = px(t);
        let _ = writeln!(s, r##"<line x1="{x:.1}" y1="{y0}" x2="{x:.1}" y2="{:.1}" stroke="#e4e4e4"/>"##, y0 + h);
        let _ = writeln!(s, r##"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##, y0 + h + 16.0, fmt_tick(t, xs));
        t += xs;
    }
    let mut y_ticks = p.y_ticks.clone();
    if y_ticks.is_empty() {
        let ys = nice_step(yr.span(), 6.0);
        let mut t = (yr.lo / ys).ceil() * ys;
        while t <= yr.hi {
            y_ticks.push((t, fmt_tick(t, ys)));
            t += ys;
        }
    }
    for (t, label) in &y_ticks {
        let y = py(*t);
        let _ = writeln!(s, r##"<line x1="{x0}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e4e4e4"/>"##, x0 + w);
        let _ = writeln!(s, r##"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##, x0 - 6.0, y + 4.0, escape(label));
    }
    let _ = writeln!(s, r##"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"##, x0 + w / 2.0, y0 + h + 36.0, escape(&p.x_label));
    let (lx, ly) = (14.0, y0 + h / 2.0);
    let _ = writeln!(s, r##"<text x="{lx}" y="{ly:.1}" text-anchor="middle" transform="rotate(-90 {lx} {ly:.1})">{}</text>"##, escape(&p.y_label));
    // Series, clipped to the plot area.
    let clip = format!("{id_prefix}clip{}", (y_off as i64));
    let _ = writeln!(s, r##"<clipPath id="{clip}"><rect x="{x0}" y="{y0}" width="{w}" height="{h}"/></clipPath>"##);
    for series in &p.series {
        let stride = series.points.len().div_ceil(MAX_POINTS).max(1);
        let dash = if series.dashed { r#" stroke-dasharray="6 4""# } else { "" };
        let mut d = String::new();
        let mut pen_down = false;
        for (i, &(x, y)) in series.points.iter().enumerate() {
            let last = i + 1 == series.points.len();
            if i % stride != 0 && !last {
                continue;
            }
            if !(x.is_finite() && y.is_finite()) {
                pen_down = false;
                continue;
            }
            let _ = write!(d, "{}{:.1},{:.1} ", if pen_down { "L" } else { "M" }, px(x), py(y));
            pen_down = true;
        }
        let _ = writeln!(
            s,
            r##"<path d="{}" fill="none" stroke="{}" stroke-width="1.4"{dash} clip-path="url(#{clip})"/>"##,
            d.trim_end(),
            series.colour
        );
        if let Some(&(x, y)) = series.points.iter().rev().find(|p| p.0.is_finite() && p.1.is_finite()).filter(|_| series.end_marker) {
            let _ = writeln!(s, r##"<circle cx="{:.1}" cy="{:.1}" r="4" fill="{}" clip-path="url(#{clip})"/>"##, px(x), py(y), series.colour);
        }
    }
    match p.legend {
        Legend::Inside => legend_inside(s, p, x0, y0, w),
        Legend::Below => legend_below(s, p, x0, y_off + PANEL_H + LEGEND_GAP),
    }
}

/// Top right, on a mostly opaque white box, so lines under it do not run through the text.
fn legend_inside(s: &mut String, p: &Panel, x0: f64, y0: f64, w: f64) {
    let named = p.named();
    if named.is_empty() {
        return;
    }
    let lw = p.legend_entry_w();
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="{lw:.1}" height="{:.1}" fill="white" fill-opacity="0.85" stroke="#bbb"/>"##,
        x0 + w - lw - 6.0,
        y0 + 4.0,
        LEGEND_ROW_H * named.len() as f64 + 6.0
    );
    for (i, series) in named.into_iter().enumerate() {
        legend_entry(s, series, x0 + w - lw, y0 + 18.0 + LEGEND_ROW_H * i as f64);
    }
}

/// Rows of entries from `top` down, under the x axis label: outside the plot area.
fn legend_below(s: &mut String, p: &Panel, x0: f64, top: f64) {
    let (per_row, _) = p.legend_grid();
    let lw = p.legend_entry_w();
    for (i, series) in p.named().into_iter().enumerate() {
        let (row, col) = (i / per_row, i % per_row);
        legend_entry(s, series, x0 + lw * col as f64, top + 12.0 + LEGEND_ROW_H * row as f64);
    }
}

/// One entry: a swatch of the line's stroke, then its name; `ly` is the text's baseline.
fn legend_entry(s: &mut String, series: &Series, lx: f64, ly: f64) {
    let dash = if series.dashed { r#" stroke-dasharray="6 4""# } else { "" };
    let _ = writeln!(s, r##"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2"{dash}/>"##, ly - 4.0, lx + 24.0, ly - 4.0, series.colour);
    let _ = writeln!(s, r##"<text x="{:.1}" y="{ly:.1}">{}</text>"##, lx + 30.0, escape(&series.name));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_steps_are_1_2_5() {
        assert_eq!(nice_step(10.0, 10.0), 1.0);
        assert_eq!(nice_step(200.0, 8.0), 20.0);
        assert_eq!(nice_step(0.3, 6.0), 0.05);
        assert_eq!(nice_step(1000.0, 8.0), 100.0);
    }

    #[test]
    fn renders_well_formed_svg_without_non_finite_numbers() {
        let pts: Vec<(f64, f64)> = (0..10_000).map(|i| (i as f64 * 0.02, (i as f64 * 0.01).sin())).collect();
        let mut gap = pts.clone();
        gap[500].1 = f64::NAN;
        let p = Panel {
            title: "a < b & c".into(),
            x_label: "t (s)".into(),
            y_label: "y".into(),
            equal_aspect: false,
            series: vec![Series::new("truth", "black", false, pts), Series::new("estimate", "red", true, gap)],
            y_ticks: Vec::new(),
            legend: Legend::Inside,
        };
        let svg = render(&[p.clone(), Panel { equal_aspect: true, ..p }]);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
        assert!(svg.contains("a &lt; b &amp; c"));
        assert_eq!(svg.matches("<path").count(), 4);
        // Thinned: far fewer coordinates than points.
        assert!(svg.len() < 400_000, "{}", svg.len());
    }

    #[test]
    fn a_legend_inside_sits_on_a_background_drawn_over_the_lines() {
        let p = Panel { series: vec![Series::new("truth", "black", false, vec![(0.0, 0.0), (1.0, 1.0)])], ..Panel::default() };
        let svg = render(&[p]);
        let background = svg.find(r#"fill="white" fill-opacity="#).expect("a legend background");
        assert!(background > svg.rfind("<path").unwrap(), "the background must come after (over) the lines");
        assert!(svg.find(">truth</text>").unwrap() > background, "and the names over the background");
    }

    #[test]
    fn a_legend_below_is_under_the_plot_area_and_the_panel_grows_for_it() {
        let series: Vec<Series> = (0..5).map(|i| Series::new(&format!("variant {i}"), "black", false, vec![(0.0, 0.0), (1.0, i as f64)])).collect();
        let p = Panel { series, legend: Legend::Below, ..Panel::default() };
        let (per_row, rows) = p.legend_grid();
        assert!(per_row >= 1 && rows * per_row >= 5 && (rows - 1) * per_row < 5);
        let svg = render(&[p.clone(), p]);
        let height = PANEL_H + LEGEND_ROW_H * rows as f64 + LEGEND_GAP;
        assert!(svg.contains(&format!(r#"height="{}""#, 2.0 * height)), "two panels, each grown by its legend");
        let bottom_of_first_plot = PANEL_H - MARGIN_B;
        let first = svg.find(">variant 0</text>").unwrap();
        let y: f64 = svg[..first].rsplit(" y=\"").next().unwrap().split('"').next().unwrap().parse().unwrap();
        assert!(y - 12.0 > bottom_of_first_plot && y < height, "baseline {y} not between the plot and the next panel");
    }

    #[test]
    fn equal_aspect_gives_equal_scales() {
        // A 100 × 10 rectangle: the y range must be widened so that 1 m is the same size.
        let p = Panel {
            equal_aspect: true,
            series: vec![Series::new("r", "black", false, vec![(0.0, 0.0), (100.0, 10.0)])],
            ..Panel::default()
        };
        let svg = render(&[p]);
        let d = svg.split("<path d=\"").nth(1).unwrap().split('"').next().unwrap();
        let nums: Vec<f64> =
            d.split(|c: char| c == 'M' || c == 'L' || c == ',' || c == ' ').filter(|t| !t.is_empty()).map(|t| t.parse().unwrap()).collect();
        let (dx, dy) = (nums[2] - nums[0], nums[1] - nums[3]);
        assert!((dx / 100.0 - dy / 10.0).abs() < 0.02 * dx / 100.0 + 0.1, "dx {dx} dy {dy}");
    }
}
