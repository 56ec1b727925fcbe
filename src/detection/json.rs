//! Detector datagrams (UDP JSON) → validated `Frame`s.
//!
//! Owns: parsing the wire format (module doc of `detection`) and every validity check, with
//! counters per reason. Must never: read a clock (`now` is an argument), panic on input, or
//! let a non-finite number through.

use std::net::SocketAddr;

use serde_json::value::RawValue;
use serde_json::{Map, Value};

use super::warn::WarnLimiter;
use super::{CaptureClock, Candidate, DetectionConfig, DetectionCounters, DropReason, Frame, TimeSource};
use crate::clock::ClockMap;
use crate::camera::{BoxPx, Intrinsics};

/// Senders whose order and clock are tracked one by one; a further sender replaces the one
/// heard from longest ago (`allow_from` bounds the table in a real setup).
pub const MAX_SENDERS: usize = 16;

/// What one sender has sent (`Validator::senders`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SenderCount {
    /// `None`: datagrams handed in without an address (the camera source, tools).
    pub from: Option<SocketAddr>,
    pub frames_ok: u64,
    pub frames_dropped: u64,
}

/// One sender's state: its own last capture time and clock, so a sender never moves
/// another's (a datagram without `t` from one process cannot make the real detector's
/// frames look out of order).
#[derive(Debug, Clone)]
struct Sender {
    count: SenderCount,
    last_t_s: Option<f64>,
    /// The detector clock's mapping, for `CaptureClock::Estimated`.
    clock: ClockMap,
    last_seen_s: f64,
}

impl Sender {
    fn new(from: Option<SocketAddr>, now_s: f64) -> Self {
        Self { count: SenderCount { from, frames_ok: 0, frames_dropped: 0 }, last_t_s: None, clock: ClockMap::default(), last_seen_s: now_s }
    }
}

/// Stateful validator: it remembers each sender's last capture time (duplicates, order) and
/// counts.
#[derive(Debug, Clone)]
pub struct Validator {
    cfg: DetectionConfig,
    width_px: f64,
    height_px: f64,
    /// `allow_from`, parsed (empty: any sender).
    allow: Vec<SocketAddr>,
    senders: Vec<Sender>,
    /// The sender of the datagram being judged (an index into `senders`).
    current: usize,
    counters: DetectionCounters,
    warn: WarnLimiter,
    /// Boxes parsed per datagram (`with_max_boxes`).
    max_boxes: usize,
}

/// When a datagram arrived: the runtime's clock, and how far the companion's wall clock
/// (the one a detector on this machine stamps with) is ahead of it at that moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Receipt {
    pub t_s: f64,
    pub wall_minus_runtime_s: f64,
}

impl Receipt {
    /// A receipt on the detector's own clock (no mapping).
    pub fn same_clock(t_s: f64) -> Self {
        Self { t_s, wall_minus_runtime_s: 0.0 }
    }
}

/// Rounds to the microsecond: what a tlog record carries exactly.
fn round_us(t_s: f64) -> f64 {
    (t_s * 1e6).round() / 1e6
}

/// Rounds to `f32` precision: what a tlog record carries exactly.
fn round_f32(v: f64) -> f64 {
    v as f32 as f64
}

fn non_finite_text(s: &str) -> bool {
    let t = s.trim().trim_start_matches(['+', '-']);
    ["nan", "inf", "infinity"].iter().any(|k| t.eq_ignore_ascii_case(k))
        || s.trim().parse::<f64>().is_ok_and(|v| !v.is_finite())
}

/// A number field: `Ok(None)` if absent or null.
fn number(v: Option<&Value>) -> Result<Option<f64>, DropReason> {
    match v {
        None | Some(Value::Null) => Ok(None),
        Some(Value::Number(n)) => match n.as_f64() {
            Some(x) if x.is_finite() => Ok(Some(x)),
            _ => Err(DropReason::NonFinite),
        },
        Some(Value::String(s)) if non_finite_text(s) => Err(DropReason::NonFinite),
        Some(_) => Err(DropReason::WrongType),
    }
}

fn required(v: Option<&Value>) -> Result<f64, DropReason> {
    number(v)?.ok_or(DropReason::WrongType)
}

/// Rewrites bare `NaN`, `Infinity`, `-Infinity` and overflowing numbers (outside strings)
/// as JSON strings, so the parse succeeds and each value is judged where it stands.
/// `None` if nothing needed rewriting (the input is malformed for another reason).
fn quote_non_finite(text: &str) -> Option<String> {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len() + 16);
    let (mut i, mut copied, mut changed, mut in_str, mut esc) = (0, 0, false, false, false);
    while i < b.len() {
        let c = b[i];
        if in_str {
            match (esc, c) {
                (true, _) => esc = false,
                (false, b'\\') => esc = true,
                (false, b'"') => in_str = false,
                _ => {}
            }
            i += 1;
            continue;
        }
        if c == b'"' {
            in_str = true;
            i += 1;
            continue;
        }
        if c == b'-' || c == b'N' || c == b'I' || c.is_ascii_digit() {
            let start = i;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || matches!(b[i], b'+' | b'-' | b'.')) {
                i += 1;
            }
            let tok = &text[start..i];
            if non_finite_text(tok) {
                out.push_str(&text[copied..start]);
                out.push('"');
                out.push_str(tok);
                out.push('"');
                copied = i;
                changed = true;
            }
            continue;
        }
        i += 1;
    }
    out.push_str(&text[copied..]);
    changed.then_some(out)
}

/// A datagram's top level: its small fields parsed, its detection list left as raw JSON
/// text, so that boxes beyond the cap cost a scan, not a parse.
struct Datagram {
    fields: Map<String, Value>,
    detections: Option<Box<RawValue>>,
}

fn parse_object(bytes: &[u8]) -> Result<Datagram, DropReason> {
    type Top = std::collections::BTreeMap<String, Box<RawValue>>;
    let top = match serde_json::from_slice::<Top>(bytes) {
        Ok(v) => v,
        Err(_) => {
            let text = std::str::from_utf8(bytes).map_err(|_| DropReason::Malformed)?;
            let fixed = quote_non_finite(text).ok_or(DropReason::Malformed)?;
            serde_json::from_str::<Top>(&fixed).map_err(|_| DropReason::Malformed)?
        }
    };
    let mut fields = Map::new();
    let mut detections = None;
    for (key, raw) in top {
        if key == "detections" {
            detections = Some(raw);
        } else {
            fields.insert(key, parse_value(raw.get()).ok_or(DropReason::Malformed)?);
        }
    }
    Ok(Datagram { fields, detections })
}

/// The first `cap` elements of a JSON list, parsed, and how many more there were; `None` if
/// the text is not a list.
fn first_boxes(raw: &RawValue, cap: usize) -> Option<(Vec<Value>, usize)> {
    let (items, extra) = split_list(raw.get(), cap)?;
    Some((items.into_iter().map(|t| parse_value(t).unwrap_or(Value::Null)).collect(), extra))
}

/// Splits the text of a JSON list (already known to be valid JSON) into the texts of its
/// first `cap` elements, and counts the rest: one pass over the bytes, nothing parsed.
fn split_list(text: &str, cap: usize) -> Option<(Vec<&str>, usize)> {
    let b = text.as_bytes();
    let start = b.iter().position(|c| !c.is_ascii_whitespace())?;
    if b[start] != b'[' {
        return None;
    }
    let (mut items, mut extra): (Vec<&str>, usize) = (Vec::new(), 0);
    fn push<'t>(item: &'t str, cap: usize, items: &mut Vec<&'t str>, extra: &mut usize) {
        let item = item.trim();
        if item.is_empty() {
        } else if items.len() < cap {
            items.push(item);
        } else {
            *extra += 1;
        }
    }
    let (mut depth, mut in_string, mut escaped) = (0usize, false, false);
    let mut item_start = start + 1;
    for (i, &c) in b.iter().enumerate().skip(start) {
        if in_string {
            match c {
                _ if escaped => escaped = false,
                b'\\' => escaped = true,
                b'"' => in_string = false,
                _ => {}
            }
            continue;
        }
        match c {
            b'"' => in_string = true,
            b'[' | b'{' => depth += 1,
            b']' | b'}' => {
                depth -= 1;
                if depth == 0 {
                    push(&text[item_start..i], cap, &mut items, &mut extra);
                    break;
                }
            }
            b',' if depth == 1 => {
                push(&text[item_start..i], cap, &mut items, &mut extra);
                item_start = i + 1;
            }
            _ => {}
        }
    }
    Some((items, extra))
}

/// One JSON value, with bare non-finite tokens (`NaN`, `1e999`) understood as strings that
/// the checks then count as non-finite.
fn parse_value(text: &str) -> Option<Value> {
    serde_json::from_str::<Value>(text).ok().or_else(|| serde_json::from_str::<Value>(&quote_non_finite(text)?).ok())
}

impl Validator {
    pub fn new(cfg: DetectionConfig, intrinsics: &Intrinsics) -> Self {
        let warn = WarnLimiter::new(cfg.warn_interval_s);
        // `validate` has checked the addresses; one that does not parse allows nothing.
        let allow = cfg.allow_from.iter().filter_map(|a| a.parse().ok()).collect();
        Self {
            width_px: intrinsics.width_px as f64,
            height_px: intrinsics.height_px as f64,
            allow,
            senders: vec![Sender::new(None, f64::NEG_INFINITY)],
            current: 0,
            counters: DetectionCounters::default(),
            warn,
            max_boxes: usize::MAX,
            cfg,
        }
    }

    /// Parses at most `n` boxes of a datagram; the rest are counted in `boxes_capped`
    /// (`[runtime] max_boxes_per_frame`: the flight core would not consider them).
    pub fn with_max_boxes(mut self, n: usize) -> Self {
        self.max_boxes = n.max(1);
        self
    }

    /// Per sender: frames accepted and dropped (at most `MAX_SENDERS`; senders refused by
    /// `allow_from` are counted in `frames_dropped(NotAllowed)`, not here).
    pub fn senders(&self) -> Vec<SenderCount> {
        self.senders.iter().map(|s| s.count).filter(|c| c.from.is_some() || c.frames_ok + c.frames_dropped > 0).collect()
    }

    /// Makes `from` the sender being judged (a new entry, or the one heard from longest ago
    /// replaced, when the table is full).
    pub(crate) fn select_sender(&mut self, from: Option<SocketAddr>, now_s: f64) {
        let i = match self.senders.iter().position(|s| s.count.from == from) {
            Some(i) => i,
            None if self.senders.len() < MAX_SENDERS => {
                self.senders.push(Sender::new(from, now_s));
                self.senders.len() - 1
            }
            None => {
                let (i, _) = self
                    .senders
                    .iter()
                    .enumerate()
                    .min_by(|a, b| a.1.last_seen_s.total_cmp(&b.1.last_seen_s))
                    .expect("the table is not empty");
                self.senders[i] = Sender::new(from, now_s);
                i
            }
        };
        self.senders[i].last_seen_s = now_s;
        self.current = i;
    }

    pub fn config(&self) -> &DetectionConfig {
        &self.cfg
    }

    pub fn counters(&self) -> DetectionCounters {
        self.counters
    }

    pub(crate) fn counters_mut(&mut self) -> &mut DetectionCounters {
        &mut self.counters
    }

    /// The configured image size (px).
    pub fn image_size(&self) -> (f64, f64) {
        (self.width_px, self.height_px)
    }

    fn drop_frame(&mut self, reason: DropReason, detail: &str, now_s: f64) -> DropReason {
        self.counters.frames_dropped[reason.index()] += 1;
        if reason != DropReason::NotAllowed {
            self.senders[self.current].count.frames_dropped += 1;
        }
        self.warn.warn("detection frame", reason, detail, now_s);
        reason
    }

    fn drop_box(&mut self, reason: DropReason, now_s: f64) {
        self.counters.boxes_dropped[reason.index()] += 1;
        self.warn.warn("detection box", reason, "", now_s);
    }

    /// Parses and validates one datagram received at `now_unix_s`, on the clock the
    /// detector stamps with (tests, tools).
    pub fn datagram(&mut self, bytes: &[u8], now_unix_s: f64) -> Result<Frame, DropReason> {
        self.datagram_at(bytes, Receipt::same_clock(now_unix_s))
    }

    /// The detector's capture time on the runtime's clock (`CaptureClock`); `None` if the
    /// estimated mapping refused it.
    fn map_capture(&mut self, t_detector_s: f64, rx: Receipt) -> Option<f64> {
        match self.cfg.capture_clock {
            CaptureClock::Companion => Some(t_detector_s - rx.wall_minus_runtime_s),
            CaptureClock::Estimated => self.senders[self.current].clock.observe(rx.t_s, t_detector_s).map(|m| m.t_local_s),
        }
    }

    /// Parses and validates one datagram received at `rx` (the runtime's clock, and what the
    /// companion's wall clock read then): the capture time is mapped onto the runtime's
    /// clock before it is judged.
    pub fn datagram_at(&mut self, bytes: &[u8], rx: Receipt) -> Result<Frame, DropReason> {
        self.datagram_from(bytes, rx, None)
    }

    /// As `datagram_at`, from the sender `from` (address and port): order, duplicates and
    /// the capture clock are judged per sender, and with `allow_from` configured a sender not
    /// in it is dropped (`NotAllowed`) before anything else is looked at.
    pub fn datagram_from(&mut self, bytes: &[u8], rx: Receipt, from: Option<SocketAddr>) -> Result<Frame, DropReason> {
        let now_unix_s = rx.t_s;
        if let Some(a) = from.filter(|a| !self.allow.is_empty() && !self.allow.contains(a)) {
            return Err(self.drop_frame(DropReason::NotAllowed, &format!("sender {a} is not in allow_from"), now_unix_s));
        }
        self.select_sender(from, now_unix_s);
        let Datagram { fields: obj, detections } = match parse_object(bytes) {
            Ok(o) => o,
            Err(r) => return Err(self.drop_frame(r, "not a JSON object", now_unix_s)),
        };
        let t = match number(obj.get("t")) {
            Ok(t) => t,
            Err(r) => return Err(self.drop_frame(r, "field `t`", now_unix_s)),
        };
        if let Err(r) = self.check_size(&obj) {
            return Err(self.drop_frame(r, "fields `w`/`h` (image size)", now_unix_s));
        }
        let Some((list, capped)) = detections.as_deref().and_then(|raw| first_boxes(raw, self.max_boxes)) else {
            return Err(self.drop_frame(DropReason::WrongType, "field `detections` must be a list", now_unix_s));
        };
        let (t_capture, source) = match t.map(|t| self.map_capture(t, rx)) {
            Some(Some(t)) => (round_us(t), TimeSource::Capture),
            Some(None) => return Err(self.drop_frame(DropReason::NonFinite, "field `t` (capture clock)", now_unix_s)),
            None => (round_us(now_unix_s), TimeSource::Receipt),
        };
        if let Err(r) = self.check_time(t_capture, now_unix_s) {
            return Err(self.drop_frame(r, &format!("capture time {t_capture:.6} at {now_unix_s:.6}"), now_unix_s));
        }
        self.counters.boxes_capped += capped as u64;
        let mut boxes = Vec::with_capacity(list.len());
        for item in &list {
            match self.candidate(item) {
                Ok(c) if self.wanted_class(&c) => boxes.push(c),
                Ok(_) => self.counters.boxes_other_class += 1,
                Err(r) => self.drop_box(r, now_unix_s),
            }
        }
        Ok(self.accept(t_capture, now_unix_s, source, boxes))
    }

    /// Counts and stamps a frame that passed every check (also used by the camera source).
    pub(crate) fn accept(&mut self, t_capture: f64, now_s: f64, source: TimeSource, boxes: Vec<Candidate>) -> Frame {
        self.senders[self.current].last_t_s = Some(t_capture);
        self.senders[self.current].count.frames_ok += 1;
        self.counters.frames_ok += 1;
        self.counters.boxes_ok += boxes.len() as u64;
        if source == TimeSource::Receipt {
            self.counters.frames_receipt_time += 1;
        }
        Frame { t_capture_unix_s: t_capture, t_receipt_unix_s: now_s, time_source: source, boxes }
    }

    fn wanted_class(&self, c: &Candidate) -> bool {
        let classes = &self.cfg.classes;
        classes.is_empty() || c.class.as_ref().is_some_and(|k| classes.iter().any(|w| w == k))
    }

    fn check_size(&self, obj: &Map<String, Value>) -> Result<(), DropReason> {
        for (key, want) in [("w", self.width_px), ("h", self.height_px)] {
            if let Some(v) = number(obj.get(key))? {
                if v != want {
                    return Err(DropReason::SizeMismatch);
                }
            }
        }
        Ok(())
    }

    pub(crate) fn check_time(&self, t_capture: f64, now_s: f64) -> Result<(), DropReason> {
        if now_s - t_capture > self.cfg.max_age_s {
            return Err(DropReason::Stale);
        }
        if t_capture - now_s > self.cfg.max_future_s {
            return Err(DropReason::Future);
        }
        match self.senders[self.current].last_t_s {
            Some(last) if t_capture == last => Err(DropReason::Duplicate),
            Some(last) if t_capture < last => Err(DropReason::OutOfOrder),
            _ => Ok(()),
        }
    }

    /// A box in pixels, clipped to the image; counts clipping.
    pub(crate) fn checked_box(&mut self, b: BoxPx) -> Result<BoxPx, DropReason> {
        if ![b.x0, b.y0, b.x1, b.y1].iter().all(|v| v.is_finite()) {
            return Err(DropReason::NonFinite);
        }
        if !b.is_well_formed() {
            return Err(DropReason::BadBox);
        }
        let clipped = b.clipped(self.width_px, self.height_px).ok_or(DropReason::OutOfImage)?;
        if clipped != b {
            self.counters.boxes_clipped += 1;
        }
        Ok(clipped)
    }

    fn candidate(&mut self, item: &Value) -> Result<Candidate, DropReason> {
        let Value::Object(o) = item else { return Err(DropReason::WrongType) };
        let coord = |k: &str| required(o.get(k)).map(round_f32);
        let b = BoxPx { x0: coord("x0")?, y0: coord("y0")?, x1: coord("x1")?, y1: coord("y1")? };
        let score = number(o.get("score"))?.map_or(1.0, round_f32);
        let class = match o.get("class") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) => Some(s.clone()),
            Some(_) => return Err(DropReason::WrongType),
        };
        let id = match number(o.get("id"))? {
            None => None,
            Some(v) if v.fract() == 0.0 && v.abs() < 9.0e15 => Some(v as i64),
            Some(_) => return Err(DropReason::WrongType),
        };
        let bbox = self.checked_box(b)?;
        Ok(Candidate { bbox, score, class, id })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_list_is_split_at_its_own_commas_only_and_capped() {
        let text = r#" [ {"class": "a,b]", "x0": [1, 2]}, {"class": "q\"}{,"} ,3, [] ] "#;
        let (items, extra) = split_list(text, 10).unwrap();
        assert_eq!(items, vec![r#"{"class": "a,b]", "x0": [1, 2]}"#, r#"{"class": "q\"}{,"}"#, "3", "[]"]);
        assert_eq!(extra, 0);
        let (items, extra) = split_list(text, 2).unwrap();
        assert_eq!((items.len(), extra), (2, 2));
        assert_eq!(split_list("[]", 5), Some((vec![], 0)));
        assert_eq!(split_list(r#"{"a": 1}"#, 5), None);
    }

    #[test]
    fn boxes_beyond_the_cap_are_counted_not_parsed() {
        let mut v = Validator::new(DetectionConfig::default(), &Intrinsics::default()).with_max_boxes(2);
        let b = r#"{"x0": 10, "y0": 10, "x1": 50, "y1": 50}"#;
        let bad = r#"{"x0": "not a number"}"#;
        let d = format!(r#"{{"t": 100.0, "detections": [{b}, {b}, {bad}, {bad}, {b}]}}"#);
        let f = v.datagram(d.as_bytes(), 100.01).unwrap();
        assert_eq!(f.boxes.len(), 2);
        let c = v.counters();
        assert_eq!((c.boxes_capped, c.total_boxes_dropped()), (3, 0), "the bad boxes past the cap are never judged");
    }

    const NOW: f64 = 1_765_584_000.2;

    fn validator() -> Validator {
        Validator::new(DetectionConfig::default(), &Intrinsics::default())
    }

    fn dgram(t: f64, boxes: &str) -> Vec<u8> {
        format!(r#"{{"t": {t}, "w": 640, "h": 480, "detections": [{boxes}]}}"#).into_bytes()
    }

    const GOOD: &str = r#"{"x0": 100.0, "y0": 120.0, "x1": 420.0, "y1": 230.0, "score": 0.91, "class": "car", "id": 3}"#;

    #[test]
    fn a_good_datagram_becomes_a_frame() {
        let mut v = validator();
        let f = v.datagram(&dgram(NOW - 0.08, GOOD), NOW).unwrap();
        assert_eq!(f.time_source, TimeSource::Capture);
        assert!((f.t_capture_unix_s - (NOW - 0.08)).abs() < 1e-6);
        assert_eq!(f.boxes.len(), 1);
        let c = &f.boxes[0];
        assert_eq!(c.bbox, BoxPx { x0: 100.0, y0: 120.0, x1: 420.0, y1: 230.0 });
        assert_eq!((c.score as f32, c.class.as_deref(), c.id), (0.91, Some("car"), Some(3)));
        assert_eq!(v.counters().frames_ok, 1);
        assert_eq!(v.counters().boxes_ok, 1);
    }

    #[test]
    fn empty_list_is_a_frame_without_target_and_missing_t_uses_receipt_time() {
        let mut v = validator();
        let f = v.datagram(br#"{"detections": []}"#, NOW).unwrap();
        assert!(f.boxes.is_empty());
        assert_eq!(f.time_source, TimeSource::Receipt);
        assert_eq!(f.t_capture_unix_s, round_us(NOW));
        assert_eq!(v.counters().frames_receipt_time, 1);
    }

    #[test]
    fn frame_level_failures_are_counted_by_reason() {
        let cases: &[(&[u8], DropReason)] = &[
            (b"not json", DropReason::Malformed),
            (b"[1, 2]", DropReason::Malformed),
            (br#"{"t": 1.0}"#, DropReason::WrongType),
            (br#"{"t": "soon", "detections": []}"#, DropReason::WrongType),
            (br#"{"t": "NaN", "detections": []}"#, DropReason::NonFinite),
            (br#"{"t": NaN, "detections": []}"#, DropReason::NonFinite),
            (br#"{"t": 1e999, "detections": []}"#, DropReason::NonFinite),
            (br#"{"w": 1280, "h": 720, "detections": []}"#, DropReason::SizeMismatch),
            (br#"{"w": "640", "detections": []}"#, DropReason::WrongType),
            (br#"{"detections": {}}"#, DropReason::WrongType),
        ];
        for (input, reason) in cases {
            let mut v = validator();
            assert_eq!(v.datagram(input, NOW), Err(*reason), "{}", String::from_utf8_lossy(input));
            assert_eq!(v.counters().frames_dropped(*reason), 1);
            assert_eq!(v.counters().total_frames_dropped(), 1);
            assert_eq!(v.counters().frames_ok, 0);
        }
    }

    #[test]
    fn stale_future_duplicate_and_out_of_order_times() {
        let mut v = validator();
        assert_eq!(v.datagram(&dgram(NOW - 0.6, GOOD), NOW), Err(DropReason::Stale));
        assert_eq!(v.datagram(&dgram(NOW + 0.2, GOOD), NOW), Err(DropReason::Future));
        assert!(v.datagram(&dgram(NOW + 0.01, GOOD), NOW).is_ok(), "within the future tolerance");
        assert_eq!(v.datagram(&dgram(NOW + 0.01, GOOD), NOW + 0.02), Err(DropReason::Duplicate));
        assert_eq!(v.datagram(&dgram(NOW - 0.1, GOOD), NOW + 0.02), Err(DropReason::OutOfOrder));
        assert!(v.datagram(&dgram(NOW + 0.03, GOOD), NOW + 0.04).is_ok());
        let c = v.counters();
        for r in [DropReason::Stale, DropReason::Future, DropReason::Duplicate, DropReason::OutOfOrder] {
            assert_eq!(c.frames_dropped(r), 1, "{r}");
        }
        assert_eq!(c.frames_ok, 2);
    }

    #[test]
    fn bad_boxes_are_dropped_and_good_ones_kept() {
        let boxes = [
            GOOD,
            r#"{"x0": 10, "y0": 10, "x1": 10, "y1": 50}"#,           // empty
            r#"{"x0": 50, "y0": 10, "x1": 10, "y1": 50}"#,           // inverted
            r#"{"x0": 700, "y0": 10, "x1": 800, "y1": 50}"#,         // outside
            r#"{"x0": NaN, "y0": 10, "x1": 20, "y1": 50}"#,          // bare NaN
            r#"{"x0": "inf", "y0": 10, "x1": 20, "y1": 50}"#,        // string inf
            r#"{"x0": 1e999, "y0": 10, "x1": 20, "y1": 50}"#,        // overflow
            r#"{"x0": "1", "y0": 10, "x1": 20, "y1": 50}"#,          // string number
            r#"{"y0": 10, "x1": 20, "y1": 50}"#,                     // missing
            r#"{"x0": 1, "y0": 10, "x1": 20, "y1": 50, "id": 2.5}"#, // fractional id
            r#"{"x0": 1, "y0": 10, "x1": 20, "y1": 50, "class": 7}"#,
            r#"{"x0": 1, "y0": 10, "x1": 20, "y1": 50, "score": "NaN"}"#,
            r#"42"#,
            r#"{"x0": -20, "y0": 400, "x1": 40, "y1": 500, "class": "car"}"#, // clipped, kept
        ]
        .join(", ");
        let mut v = validator();
        let f = v.datagram(&dgram(NOW - 0.01, &boxes), NOW).unwrap();
        assert_eq!(f.boxes.len(), 2);
        assert_eq!(f.boxes[1].bbox, BoxPx { x0: 0.0, y0: 400.0, x1: 40.0, y1: 480.0 });
        assert_eq!(f.boxes[1].score, 1.0);
        let c = v.counters();
        assert_eq!(c.boxes_dropped(DropReason::BadBox), 2);
        assert_eq!(c.boxes_dropped(DropReason::OutOfImage), 1);
        assert_eq!(c.boxes_dropped(DropReason::NonFinite), 4);
        assert_eq!(c.boxes_dropped(DropReason::WrongType), 5);
        assert_eq!(c.boxes_clipped, 1);
        assert_eq!(c.boxes_ok, 2);
    }

    #[test]
    fn boxes_of_other_classes_are_removed_and_counted() {
        let cfg = DetectionConfig { classes: vec!["car".into()], ..Default::default() };
        let mut v = Validator::new(cfg, &Intrinsics::default());
        let boxes = [GOOD, r#"{"x0": 1, "y0": 1, "x1": 9, "y1": 9, "class": "person"}"#, r#"{"x0": 1, "y0": 1, "x1": 9, "y1": 9}"#].join(",");
        let f = v.datagram(&dgram(NOW, &boxes), NOW).unwrap();
        assert_eq!(f.boxes.len(), 1);
        assert_eq!(f.boxes[0].class.as_deref(), Some("car"));
        assert_eq!(v.counters().boxes_other_class, 2);
        assert_eq!(v.counters().total_boxes_dropped(), 0, "not a validity problem");
    }

    #[test]
    fn quoting_leaves_strings_alone() {
        assert_eq!(quote_non_finite(r#"{"a": "NaN and \"Infinity\"", "b": NaN}"#).unwrap(),
            r#"{"a": "NaN and \"Infinity\"", "b": "NaN"}"#);
        assert_eq!(quote_non_finite(r#"{"a": -Infinity, "b": 1e999, "c": 1.5e3}"#).unwrap(),
            r#"{"a": "-Infinity", "b": "1e999", "c": 1.5e3}"#);
        assert!(quote_non_finite(r#"{"a": tru}"#).is_none());
    }

    #[test]
    fn coordinates_are_rounded_to_what_a_record_carries() {
        let mut v = validator();
        let b = r#"{"x0": 100.123456789, "y0": 120.0, "x1": 420.0, "y1": 230.0}"#;
        let f = v.datagram(&dgram(NOW - 0.0123456789, b), NOW).unwrap();
        assert_eq!(f.boxes[0].bbox.x0, 100.123_456_789_f64 as f32 as f64);
        // A whole number of microseconds (serde_json's float parsing may be 1 ulp off, so
        // compare within a microsecond), which a record's u64 µs reproduces bit for bit.
        let us = (f.t_capture_unix_s * 1e6).round();
        assert_eq!(us / 1e6, f.t_capture_unix_s);
        assert!((f.t_capture_unix_s - (NOW - 0.0123456789)).abs() <= 1e-6);
    }

    fn at(port: u16) -> Option<SocketAddr> {
        Some(SocketAddr::from(([127, 0, 0, 1], port)))
    }

    #[test]
    fn a_sender_without_t_never_moves_another_senders_clock() {
        // GIVEN the real detector (port 5000) stamping capture times 80 ms old, and a
        // second process (port 6000) sending frames without `t` between each of them
        let mut v = validator();
        for k in 0..50 {
            let now = NOW + 0.02 * k as f64;
            let noise = v.datagram_from(br#"{"detections": []}"#, Receipt::same_clock(now), at(6000));
            assert!(noise.is_ok(), "another sender's own frames are judged on their own");
            // THEN every real frame is accepted: its predecessor is its own last frame
            let real = v.datagram_from(&dgram(now - 0.08, GOOD), Receipt::same_clock(now + 0.001), at(5000));
            assert!(real.is_ok(), "frame {k}: {real:?}");
        }
        let s = v.senders();
        let real = s.iter().find(|c| c.from == at(5000)).unwrap();
        assert_eq!((real.frames_ok, real.frames_dropped), (50, 0));
        // AND order is still judged within one sender
        assert_eq!(v.datagram_from(&dgram(NOW - 0.5, GOOD), Receipt::same_clock(NOW + 1.0), at(5000)), Err(DropReason::Stale));
        assert_eq!(v.datagram_from(&dgram(NOW + 0.85, GOOD), Receipt::same_clock(NOW + 1.0), at(5000)), Err(DropReason::OutOfOrder));
    }

    #[test]
    fn allow_from_follows_the_configured_detector_and_counts_the_rest() {
        let cfg = DetectionConfig { allow_from: vec!["127.0.0.1:5000".into()], ..Default::default() };
        let mut v = Validator::new(cfg, &Intrinsics::default());
        assert!(v.datagram_from(&dgram(NOW, GOOD), Receipt::same_clock(NOW), at(5000)).is_ok());
        for port in [5001, 6000, 6000] {
            let r = v.datagram_from(&dgram(NOW + 0.01, GOOD), Receipt::same_clock(NOW + 0.01), at(port));
            assert_eq!(r, Err(DropReason::NotAllowed));
        }
        assert_eq!(v.counters().frames_dropped(DropReason::NotAllowed), 3);
        assert_eq!(v.counters().frames_ok, 1);
        assert_eq!(v.senders().len(), 1, "refused senders take no slot");
        // Datagrams handed in without an address (camera source, tools) are not refused
        assert!(v.datagram(&dgram(NOW + 0.02, GOOD), NOW + 0.02).is_ok());
    }

    #[test]
    fn the_sender_table_is_bounded() {
        let mut v = validator();
        for port in 0..1000u16 {
            let now = NOW + port as f64 * 1e-3;
            assert!(v.datagram_from(br#"{"detections": []}"#, Receipt::same_clock(now), at(10_000 + port)).is_ok());
        }
        assert!(v.senders.len() <= MAX_SENDERS);
        assert_eq!(v.counters().frames_ok, 1000);
    }

    #[test]
    fn allow_from_is_validated() {
        use crate::config::Validate;
        let bad = DetectionConfig { allow_from: vec!["localhost".into()], ..Default::default() };
        assert_eq!(bad.validate("detection").unwrap_err().key, "detection.allow_from");
        let good = DetectionConfig { allow_from: vec!["127.0.0.1:5000".into(), "[::1]:5000".into()], ..Default::default() };
        assert!(good.validate("detection").is_ok());
    }
}
