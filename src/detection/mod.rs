//! Detections: bounding boxes from a detector (UDP JSON) or a smart camera (MAVLink
//! CAMERA_TRACKING_IMAGE_STATUS), validated, and the choice of the target among them.
//!
//! Owns: the wire format of detector datagrams, every check a detection must pass (with a
//! counter per reason and rate-limited warnings), `Frame` (what the runtime consumes), target
//! selection, and the tokio UDP source. Must never: depend on the estimator (selection takes
//! the estimator's gate as a closure), let a non-finite number into a `Frame`, or treat bad
//! input as fatal (it is counted and dropped).
//!
//! # Datagram format (one JSON object per UDP datagram)
//! ```json
//! {"t": 1765584000.120, "w": 640, "h": 480,
//!  "detections": [{"x0": 100.0, "y0": 120.0, "x1": 420.0, "y1": 230.0,
//!                  "score": 0.91, "class": "car", "id": 3}]}
//! ```
//! - `t`: capture time, UNIX seconds. Optional: without it the receipt time is used and the
//!   frame is marked `TimeSource::Receipt`. Rounded to the microsecond (what a tlog record
//!   carries exactly).
//! - `w`, `h`: optional image size (px); when present they must equal the camera config.
//! - `detections`: required; an empty list means "frame seen, no target".
//! - Per box: `x0, y0` top-left and `x1, y1` bottom-right (px, required; rounded to `f32`
//!   precision so a record reproduces them exactly); `score` (optional, default 1.0), `class`
//!   (optional string), `id` (optional integer track id). Unknown keys are ignored.
//! - Bare `NaN` / `Infinity` (what Python's `json.dumps` emits) and overflowing numbers such
//!   as `1e999` are understood as non-finite values and counted as such, per box.
//! - A box partly outside the image is clipped to it (counted in `boxes_clipped`); a box with
//!   nothing inside is dropped (`OutOfImage`).
//! - With `classes` configured, boxes of other classes are removed (`boxes_other_class`).
//!
//! # Public API
//! - `Frame { t_capture_unix_s, t_receipt_unix_s, time_source, boxes: Vec<Candidate> }`,
//!   `Candidate { bbox: BoxPx, score, class, id }`, `TimeSource { Capture, Receipt }`
//! - `DetectionConfig` (the `[detection]` section; serde, `Validate`), `DetectionSource`,
//!   `DropReason`, `DetectionCounters`
//! - `Validator::new(cfg, intrinsics)`, `Validator::datagram(bytes, now_unix_s) ->
//!   Result<Frame, DropReason>`, `datagram_at(bytes, Receipt)`, `datagram_from(bytes,
//!   Receipt, Option<SocketAddr>)` (order, duplicates and capture clock per sender;
//!   `allow_from` enforced), `Validator::counters()`, `senders() -> Vec<SenderCount>`
//! - `camera::frame_from_tracking_status(&CAMERA_TRACKING_IMAGE_STATUS_DATA, now, &Intrinsics)`
//! - `select::Selector::new(max_nis)`: locked id, nearest inside the gate (the runtime
//!   passes the estimator's own `nis_gate_box`: one gate)
//! - `udp::UdpSource`: `bind(cfg, intrinsics)` (binds `cfg.bind`), `local_addr()`,
//!   `recv_one()` (cancel-safe), `spawn()`

use serde::{Deserialize, Serialize};

use crate::camera::BoxPx;
use crate::config::{ConfigError, ConfigErrors, Validate};

pub mod camera;
pub mod json;
pub mod select;
pub mod udp;
mod warn;

pub use json::{Receipt, SenderCount, Validator};

/// Where a frame's time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeSource {
    /// The detector's capture time (`t` in the datagram).
    Capture,
    /// No capture time was given: the receipt time stands in (latency unaccounted for).
    Receipt,
}

/// One detected box.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// Box in real-camera pixels, inside the image.
    pub bbox: BoxPx,
    /// Detector confidence (1.0 when not given).
    pub score: f64,
    /// Class label, if given.
    pub class: Option<String>,
    /// The detector's track id, if given.
    pub id: Option<i64>,
}

/// One camera frame's detections.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Capture time (companion UNIX s): the time to take the vehicle's pose at.
    pub t_capture_unix_s: f64,
    /// Receipt time (companion UNIX s).
    pub t_receipt_unix_s: f64,
    pub time_source: TimeSource,
    /// The valid boxes; empty means the frame was seen and showed no target.
    pub boxes: Vec<Candidate>,
}

/// Why a datagram or a box was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DropReason {
    /// Not JSON, or not an object.
    Malformed,
    /// A field has the wrong type or is missing.
    WrongType,
    /// NaN, ±inf or an overflowing number.
    NonFinite,
    /// Box with zero or negative width or height.
    BadBox,
    /// Box entirely outside the image.
    OutOfImage,
    /// `w`/`h` differ from the camera configuration.
    SizeMismatch,
    /// Capture time older than `max_age_s`.
    Stale,
    /// Capture time ahead of the companion clock by more than `max_future_s`.
    Future,
    /// Same capture time as the previous frame.
    Duplicate,
    /// Capture time before the previous frame's (of the same sender).
    OutOfOrder,
    /// From a sender not in `allow_from`.
    NotAllowed,
}

impl DropReason {
    pub const ALL: [DropReason; 11] = [
        DropReason::Malformed,
        DropReason::WrongType,
        DropReason::NonFinite,
        DropReason::BadBox,
        DropReason::OutOfImage,
        DropReason::SizeMismatch,
        DropReason::Stale,
        DropReason::Future,
        DropReason::Duplicate,
        DropReason::OutOfOrder,
        DropReason::NotAllowed,
    ];
    pub const COUNT: usize = Self::ALL.len();

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            DropReason::Malformed => "malformed",
            DropReason::WrongType => "wrong_type",
            DropReason::NonFinite => "non_finite",
            DropReason::BadBox => "bad_box",
            DropReason::OutOfImage => "out_of_image",
            DropReason::SizeMismatch => "size_mismatch",
            DropReason::Stale => "stale",
            DropReason::Future => "future",
            DropReason::Duplicate => "duplicate",
            DropReason::OutOfOrder => "out_of_order",
            DropReason::NotAllowed => "not_allowed",
        }
    }
}

impl std::fmt::Display for DropReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What the validator has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DetectionCounters {
    pub frames_ok: u64,
    /// Frames that carried no `t` and were stamped with their receipt time.
    pub frames_receipt_time: u64,
    pub frames_dropped: [u64; DropReason::COUNT],
    pub boxes_ok: u64,
    pub boxes_clipped: u64,
    /// Valid boxes removed because their class is not one of `classes`.
    pub boxes_other_class: u64,
    /// Boxes beyond the per-frame cap (`Validator::with_max_boxes`), not parsed.
    pub boxes_capped: u64,
    pub boxes_dropped: [u64; DropReason::COUNT],
}

impl DetectionCounters {
    pub fn frames_dropped(&self, r: DropReason) -> u64 {
        self.frames_dropped[r.index()]
    }
    pub fn boxes_dropped(&self, r: DropReason) -> u64 {
        self.boxes_dropped[r.index()]
    }
    pub fn total_frames_dropped(&self) -> u64 {
        self.frames_dropped.iter().sum()
    }
    pub fn total_boxes_dropped(&self) -> u64 {
        self.boxes_dropped.iter().sum()
    }
}

/// Where boxes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DetectionSource {
    /// JSON datagrams on `bind` (`udp::UdpSource`).
    #[default]
    Udp,
    /// CAMERA_TRACKING_IMAGE_STATUS from a camera component of the vehicle (`camera`).
    Camera,
}

/// The `[detection]` section: the detector input, its checks and the target gate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectionConfig {
    /// `udp` or `camera`. Default `udp`.
    pub source: DetectionSource,
    /// `IP:PORT` the UDP source binds (port 0 picks a free one). Default `127.0.0.1:14600`
    /// (a detector on this machine only).
    pub bind: String,
    /// With `source = "camera"`: the camera's component id; 0 = any component of the
    /// vehicle's system (the autopilot's included, for a camera it forwards). Default 0.
    pub camera_component: u8,
    /// Frames whose capture time is older than this are dropped (s). Default 0.5.
    pub max_age_s: f64,
    /// Tolerance for capture times ahead of our clock (s). Default 0.05.
    pub max_future_s: f64,
    /// Classes that can be the target; boxes of other classes (or without a class, when the
    /// list is not empty) are removed from frames and counted in `boxes_other_class`. Empty =
    /// any class. Default empty.
    pub classes: Vec<String>,
    /// At most one warning per reason per this many seconds. Default 5.
    pub warn_interval_s: f64,
    /// Frames buffered by `UdpSource::spawn` between the socket and a consumer. Default 16.
    pub channel_capacity: usize,
    /// The clock of the datagrams' `t`: `companion` (default) or `estimated`.
    pub capture_clock: CaptureClock,
    /// The detectors to follow, as `IP:PORT` of their sending socket (e.g.
    /// `["127.0.0.1:5000"]`); datagrams from any other sender are dropped and counted
    /// (`not_allowed`). Empty = any sender. Order, duplicates and the capture clock are
    /// judged per sender either way. Default empty.
    pub allow_from: Vec<String>,
}

/// Which clock a detector's `t` is on, and so how it is mapped onto the runtime's monotonic
/// clock (docs/detection.md, "Time").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CaptureClock {
    /// This machine's wall clock (a detector next to boxtrack stamping `time.time()`):
    /// mapped exactly by the wall clock's offset from the runtime's clock read at receipt,
    /// so a step of the wall clock (ntpd, timesyncd) is followed from the next frame on; a
    /// frame captured before a step and received after it is judged stale or future.
    #[default]
    Companion,
    /// Another machine's clock: offset and drift estimated from the receipt times
    /// (`clock::ClockMap`: lower envelope, steps confirmed), which maps capture times late
    /// by the smallest latency seen.
    Estimated,
}

impl Default for DetectionConfig {
    fn default() -> Self {
        Self {
            source: DetectionSource::Udp,
            bind: "127.0.0.1:14600".into(),
            camera_component: 0,
            max_age_s: 0.5,
            max_future_s: 0.05,
            classes: Vec::new(),
            warn_interval_s: 5.0,
            channel_capacity: 16,
            capture_clock: CaptureClock::Companion,
            allow_from: Vec::new(),
        }
    }
}

impl DetectionConfig {
    /// `bind` as a socket address.
    pub fn bind_addr(&self) -> Result<std::net::SocketAddr, ConfigError> {
        self.bind.parse().map_err(|_| {
            ConfigError::new("detection.bind", format!("expected IP:PORT such as 127.0.0.1:14600, got {:?}", self.bind))
        })
    }
}

impl Validate for DetectionConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        if let Err(e) = self.bind_addr() {
            errors.push(ConfigError::new(ConfigError::key(key, "bind"), e.reason));
        }
        errors.check(ConfigError::in_range(key, "max_age_s", self.max_age_s, 0.001, 10.0));
        errors.check(ConfigError::in_range(key, "max_future_s", self.max_future_s, 0.0, 10.0));
        errors.check(ConfigError::in_range(key, "warn_interval_s", self.warn_interval_s, 0.0, 3600.0));
        if self.channel_capacity == 0 {
            errors.push(ConfigError::new(ConfigError::key(key, "channel_capacity"), "must be at least 1"));
        }
        if let Some(a) = self.allow_from.iter().find(|a| a.parse::<std::net::SocketAddr>().is_err()) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "allow_from"),
                format!("expected IP:PORT such as 127.0.0.1:5000, got {a:?}"),
            ));
        }
        if self.allow_from.len() > json::MAX_SENDERS {
            errors.push(ConfigError::new(ConfigError::key(key, "allow_from"), format!("at most {} senders", json::MAX_SENDERS)));
        }
        if let Some(c) = self.classes.iter().find(|c| c.trim().is_empty()) {
            errors.push(ConfigError::new(ConfigError::key(key, "classes"), format!("empty class name {c:?}")));
        }
    }
}
