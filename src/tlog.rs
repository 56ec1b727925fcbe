//! The `.tlog` flight record: writer, reader, and the records of boxtrack's own state.
//!
//! Owns: the file format (per record: 8-byte big-endian µs since the UNIX epoch, then one
//! complete MAVLink frame, no header, no padding — what QGC, MAVProxy and pymavlink write),
//! buffering and flushing, and reading it back. `tlog::records` defines how detections and
//! estimates are written as standard messages (see `docs/tlog.md`).
//! Must never: write part of a record, write anything that is not a whole MAVLink frame, or
//! overwrite an existing file.
//!
//! # Durability guarantee
//! Records are assembled whole in a memory buffer. The buffer is handed to the writer's own
//! thread (`tlog::thread`), which writes it to the file at once, when it passes 48 KiB, when
//! a record is written and the last hand-over is at least `flush_interval` (1 s) old, on
//! `tick()` (the runtime calls it from its 1 Hz timer, so a quiet log is flushed too), on
//! `flush()` (which also waits until the thread has written everything), and on `finish()`
//! (flush + fsync; call it after SIGINT/SIGTERM). So the caller never waits for the disk: a
//! write that blocks (dirty-page throttling, a slow SD card) stalls the thread, not the
//! control loop. After SIGKILL, everything the thread has written survives (the page cache
//! belongs to the kernel), i.e. every record older than about one second; each of them is
//! whole. Only a power loss can leave a torn last record, and the reader stops cleanly
//! before it (`TlogReader::truncated_tail`).
//!
//! # A disk that stalls or fails
//! Memory is fixed: `queue_buffers + 1` buffers of `BUF_CAP` bytes (default 9 × ~48 KiB),
//! made once and passed back and forth; the jobs channel is bounded. When all of them wait
//! for a stalled disk, new records are dropped and counted (`TlogStats::dropped`,
//! `LogState::Degraded`). A write that fails (ENOSPC, EIO, EFBIG) costs its records
//! (`lost`), the thread cuts the file back to its last whole record and tries the next
//! buffer, so logging resumes by itself when space returns and the file never holds a torn
//! record in its middle (`LogState::Stopped`, then `Ok`). None of this is an error for the
//! caller: the flight goes on; `poll_health()` says what to announce.
//!
//! # Foreign frames and rotation
//! `write_foreign` records frames the inbound filter rejected at `foreign_per_s` per source
//! (`tlog::foreign`), so a flood cannot fill the disk. With `rotate_bytes` / `rotate_us` a
//! new file is started at a record boundary, named by `namer` (the `{utc}` template), never
//! over an existing file (`-2`, `-3`… are appended to a name that exists).
//!
//! # Public API
//! - `TlogWriter::create(path)` / `create_with(path, TlogOptions)` (starts its writer
//!   thread), `write_frame(t_unix_us, &[u8])` (must be one whole frame),
//!   `write_foreign(t_unix_us, &[u8]) -> bool` (rate-limited per source),
//!   `write_record(t_unix_us, system_id, &MavMessage)` (our own records: component 191, the
//!   writer's own sequence), `tick()`, `flush()`, `finish() -> TlogStats`, `stats()`,
//!   `health() -> TlogHealth`, `poll_health() -> Option<TlogNotice>`, `foreign_counts()`,
//!   `current_path()`
//! - `TlogReader::open(path)` / `TlogReader::new(impl Read)`: iterator of
//!   `Result<TlogRecord, TlogError>`; `truncated_tail()` after the end
//! - `TlogRecord { t_unix_us, frame: Vec<u8> }`, `TlogRecord::decode() -> (MavHeader, MavMessage)`
//! - `unix_now_us()` (re-exported from `link::connection`)

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use crate::link::frame::{FrameError, RawFrame, MAX_FRAME_LEN, STX_V1, STX_V2};
use crate::link::messages::OUR_COMPONENT_ID;

pub use crate::link::connection::unix_now_us;

pub mod foreign;
pub mod records;
mod thread;

pub use foreign::{ForeignCount, ForeignGate, ForeignSource};
use thread::{Job, Opener, Sink, WriterThread};

/// Size of the timestamp before each frame.
pub const TIMESTAMP_LEN: usize = 8;
const FLUSH_AT_BYTES: usize = 48 * 1024;
/// A buffer's fixed size: a buffer under `FLUSH_AT_BYTES` always has room for one more
/// record, and a record never makes a buffer reallocate (`append` checks against this).
const BUF_CAP: usize = FLUSH_AT_BYTES + TIMESTAMP_LEN + MAX_FRAME_LEN;

#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    #[error("tlog {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("not a MAVLink frame ({reason}); refusing to write it to the tlog")]
    NotAFrame { reason: FrameError },
    #[error("tlog corrupt at byte {offset}: expected a MAVLink start marker, found {found:#04x}")]
    Corrupt { offset: u64, found: u8 },
    #[error("tlog record at byte {offset} does not decode: {reason}")]
    Undecodable { offset: u64, reason: String },
}

/// What a writer has done with its records.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TlogStats {
    /// Records taken into a buffer, to be written.
    pub records: u64,
    pub bytes: u64,
    /// Buffers handed to the writer thread.
    pub flushes: u64,
    /// Records that reached the file(s) (after `finish`: `records - lost`).
    pub written: u64,
    /// Records dropped because every buffer was waiting for the disk (a stalled card).
    pub dropped: u64,
    /// Records the disk refused (ENOSPC, EIO, EFBIG); the file keeps only whole records.
    pub lost: u64,
    /// Failed writes, truncations, syncs or file creations.
    pub write_errors: u64,
    /// Foreign frames recorded and skipped by the per-source rate (`write_foreign`).
    pub foreign_recorded: u64,
    pub foreign_skipped: u64,
    /// New files opened by rotation (the first file not counted).
    pub rotations: u64,
}

/// The writer's options (`[tlog]` in the run configuration).
#[derive(Clone)]
pub struct TlogOptions {
    /// Start a new file before one would pass this many bytes (None: never).
    pub rotate_bytes: Option<u64>,
    /// Start a new file when the current one's first record is this old (µs; None: never).
    pub rotate_us: Option<u64>,
    /// The next file's name from its start time (UNIX s), e.g. the `{utc}` template; the
    /// name is numbered (`-2`, `-3`…) if it exists. None: the first file's name, numbered.
    pub namer: Option<Arc<dyn Fn(f64) -> PathBuf + Send + Sync>>,
    /// Foreign frames recorded per second per source (`ForeignGate`).
    pub foreign_per_s: f64,
    /// Buffers that may wait for the disk (each `BUF_CAP`, about 48 KiB); one more is filled.
    pub queue_buffers: usize,
}

impl Default for TlogOptions {
    fn default() -> Self {
        Self { rotate_bytes: None, rotate_us: None, namer: None, foreign_per_s: 10.0, queue_buffers: 8 }
    }
}

impl fmt::Debug for TlogOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlogOptions")
            .field("rotate_bytes", &self.rotate_bytes)
            .field("rotate_us", &self.rotate_us)
            .field("namer", &self.namer.as_ref().map(|_| ".."))
            .field("foreign_per_s", &self.foreign_per_s)
            .field("queue_buffers", &self.queue_buffers)
            .finish()
    }
}

/// How logging is going.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogState {
    /// Every record is being written.
    Ok,
    /// Every buffer is waiting for the disk, or records were dropped since the last poll:
    /// the disk does not keep up.
    Degraded,
    /// The last write failed (disk full, I/O error): nothing is being written.
    Stopped,
}

/// A polled snapshot (`TlogWriter::health`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlogHealth {
    pub state: LogState,
    /// Records dropped (queue full) and lost (write errors) so far.
    pub dropped: u64,
    pub lost: u64,
    pub write_errors: u64,
    pub last_error: Option<String>,
}

/// A change of `LogState` to announce (`TlogWriter::poll_health`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TlogNotice {
    Degraded { dropped: u64 },
    Stopped { error: String, lost: u64 },
    Resumed { dropped: u64, lost: u64 },
}

impl TlogNotice {
    pub fn is_warning(&self) -> bool {
        !matches!(self, TlogNotice::Resumed { .. })
    }
}

impl fmt::Display for TlogNotice {
    // Short: a STATUSTEXT carries 50 characters.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TlogNotice::Degraded { dropped } => write!(f, "tlog degraded: disk slow, {dropped} dropped"),
            TlogNotice::Stopped { error, lost } => {
                let short: String = error.chars().take(24).collect();
                write!(f, "tlog stopped: {short} ({lost} lost)")
            }
            TlogNotice::Resumed { dropped, lost } => write!(f, "tlog resumed ({} lost)", dropped + lost),
        }
    }
}

pub struct TlogWriter {
    /// The first file's path.
    path: PathBuf,
    options: TlogOptions,
    buf: Vec<u8>,
    buf_records: u64,
    /// Where in `buf` the next file starts, and its name (one rotation per buffer).
    rotate_at: Option<(usize, PathBuf)>,
    /// A buffer back from the thread whose hand-over failed, used before the next spare.
    reserve: Option<Vec<u8>>,
    /// Buffers made so far (never more than `queue_buffers + 1`).
    allocated: usize,
    /// The last hand-over found every buffer waiting for the disk.
    starved: bool,
    last_flush: Instant,
    flush_interval: Duration,
    seq: u8,
    stats: TlogStats,
    /// Bytes accepted for the current file, and its first record's time.
    file_bytes: u64,
    file_start_us: Option<u64>,
    foreign: ForeignGate,
    /// The state last announced, and the drop count at the last poll.
    announced: LogState,
    dropped_at_poll: u64,
    io: Option<WriterThread<Box<dyn Sink>>>,
}

impl TlogWriter {
    /// Creates `path` (never overwrites: an existing file is an error), default options.
    pub fn create(path: impl AsRef<Path>) -> Result<TlogWriter, TlogError> {
        Self::create_with(path, TlogOptions::default())
    }

    /// Creates `path` (never overwrites) with rotation, foreign-frame rate and queue size.
    pub fn create_with(path: impl AsRef<Path>, options: TlogOptions) -> Result<TlogWriter, TlogError> {
        let path = path.as_ref().to_path_buf();
        let io_err = |source| TlogError::Io { path: path.clone(), source };
        let file = OpenOptions::new().write(true).create_new(true).open(&path).map_err(io_err)?;
        let open: Opener<Box<dyn Sink>> = Box::new(|p: &Path| {
            thread::create_new_numbered(p).map(|(f, at)| (Box::new(f) as Box<dyn Sink>, at))
        });
        Self::with_sink(path.clone(), Box::new(file), open, options).map_err(io_err)
    }

    fn with_sink(path: PathBuf, sink: Box<dyn Sink>, open: Opener<Box<dyn Sink>>, options: TlogOptions) -> io::Result<TlogWriter> {
        let queue = options.queue_buffers.max(1);
        // Jobs in flight: at most `queue` writes, plus a rotation and a barrier.
        let io = WriterThread::spawn(sink, &path, queue + 2, open)?;
        Ok(TlogWriter {
            buf: Vec::with_capacity(BUF_CAP),
            buf_records: 0,
            rotate_at: None,
            reserve: None,
            allocated: 1,
            starved: false,
            path,
            last_flush: Instant::now(),
            flush_interval: Duration::from_secs(1),
            seq: 0,
            stats: TlogStats::default(),
            file_bytes: 0,
            file_start_us: None,
            foreign: ForeignGate::new(options.foreign_per_s),
            announced: LogState::Ok,
            dropped_at_poll: 0,
            options: TlogOptions { queue_buffers: queue, ..options },
            io: Some(io),
        })
    }

    /// The first file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file being written now (differs from `path()` after a rotation).
    pub fn current_path(&self) -> PathBuf {
        match &self.io {
            Some(io) => io.shared.path.lock().unwrap_or_else(|p| p.into_inner()).clone(),
            None => self.path.clone(),
        }
    }

    pub fn stats(&self) -> TlogStats {
        let mut s = self.stats;
        if let Some(io) = &self.io {
            let sh = &io.shared;
            s.written = sh.written_records.load(Ordering::Relaxed);
            s.lost = sh.lost_records.load(Ordering::Relaxed);
            s.write_errors = sh.write_errors.load(Ordering::Relaxed);
            s.rotations = sh.rotations.load(Ordering::Relaxed);
        }
        let (recorded, skipped) = self.foreign.totals();
        (s.foreign_recorded, s.foreign_skipped) = (recorded, skipped);
        s
    }

    /// Foreign frames per source: recorded and skipped.
    pub fn foreign_counts(&self) -> Vec<ForeignCount> {
        self.foreign.counts()
    }

    /// How logging is going now (cheap: atomics; call it from the 1 Hz timer).
    pub fn health(&self) -> TlogHealth {
        let s = self.stats();
        let failing = self.io.as_ref().is_some_and(|io| io.shared.failing.load(Ordering::Relaxed));
        let state = if failing {
            LogState::Stopped
        } else if self.starved || s.dropped > self.dropped_at_poll {
            LogState::Degraded
        } else {
            LogState::Ok
        };
        let last_error = self.io.as_ref().and_then(|io| io.shared.last_error.lock().unwrap_or_else(|p| p.into_inner()).clone());
        TlogHealth { state, dropped: s.dropped, lost: s.lost, write_errors: s.write_errors, last_error }
    }

    /// What changed since the last poll, to announce (STATUSTEXT): logging degraded,
    /// stopped, or resumed. At most one notice per call; call it at a steady rate (1 Hz).
    pub fn poll_health(&mut self) -> Option<TlogNotice> {
        let h = self.health();
        self.dropped_at_poll = h.dropped;
        if h.state == self.announced {
            return None;
        }
        self.announced = h.state;
        Some(match h.state {
            LogState::Degraded => TlogNotice::Degraded { dropped: h.dropped },
            LogState::Stopped => TlogNotice::Stopped { error: h.last_error.unwrap_or_default(), lost: h.lost },
            LogState::Ok => TlogNotice::Resumed { dropped: h.dropped, lost: h.lost },
        })
    }

    /// Appends one record: `frame` must be exactly one complete, CRC-valid MAVLink frame.
    /// Never waits for the disk; what the disk cannot take is counted (`stats`, `health`).
    pub fn write_frame(&mut self, t_unix_us: u64, frame: &[u8]) -> Result<(), TlogError> {
        RawFrame::from_bytes(frame).map_err(|reason| TlogError::NotAFrame { reason })?;
        self.append(t_unix_us, frame);
        Ok(())
    }

    /// A frame the inbound filter rejected (another system, unsigned, before the autopilot…):
    /// recorded at `foreign_per_s` per (system, component), counted either way. Returns
    /// whether it was recorded.
    pub fn write_foreign(&mut self, t_unix_us: u64, frame: &[u8]) -> Result<bool, TlogError> {
        let raw = RawFrame::from_bytes(frame).map_err(|reason| TlogError::NotAFrame { reason })?;
        if !self.foreign.admit(raw.system_id(), raw.component_id(), t_unix_us) {
            return Ok(false);
        }
        self.append(t_unix_us, frame);
        Ok(true)
    }

    fn append(&mut self, t_unix_us: u64, frame: &[u8]) {
        let len = TIMESTAMP_LEN + frame.len();
        self.maybe_rotate(t_unix_us, len as u64);
        if self.buf.len() + len > BUF_CAP {
            self.hand_over();
        }
        if self.buf.len() + len > BUF_CAP {
            // Every buffer is waiting for the disk: drop rather than grow.
            self.stats.dropped += 1;
            return;
        }
        self.buf.extend_from_slice(&t_unix_us.to_be_bytes());
        self.buf.extend_from_slice(frame);
        self.buf_records += 1;
        self.stats.records += 1;
        self.stats.bytes += len as u64;
        self.file_bytes += len as u64;
        self.file_start_us.get_or_insert(t_unix_us);
        if self.buf.len() >= FLUSH_AT_BYTES || self.last_flush.elapsed() >= self.flush_interval {
            self.hand_over();
        }
    }

    /// Starts the next file before this record if the current one is big or old enough: the
    /// buffer is handed over, or (the disk is behind) the boundary is marked in it. A second
    /// rotation in the same buffer waits for the next one (only when the disk is far behind:
    /// `rotate_mb` is at least twice a buffer, and buffers go every second).
    fn maybe_rotate(&mut self, t_unix_us: u64, len: u64) {
        let by_size = self.options.rotate_bytes.is_some_and(|b| self.file_bytes + len > b);
        let by_age = match (self.options.rotate_us, self.file_start_us) {
            (Some(d), Some(t0)) => t_unix_us.saturating_sub(t0) >= d,
            _ => false,
        };
        if self.file_bytes == 0 || !(by_size || by_age) {
            return;
        }
        self.hand_over();
        if self.rotate_at.is_some() {
            return;
        }
        let next = match &self.options.namer {
            Some(name) => name(t_unix_us as f64 * 1e-6),
            None => self.path.clone(),
        };
        self.rotate_at = Some((self.buf.len(), next));
        self.file_bytes = 0;
        self.file_start_us = None;
    }

    /// Writes one of boxtrack's own records (`tlog::records`) as system `system_id`,
    /// component 191, with the writer's own sequence counter. Returns the frame.
    pub fn write_record(&mut self, t_unix_us: u64, system_id: u8, msg: &MavMessage) -> Result<RawFrame, TlogError> {
        let header = MavHeader { system_id: system_id as u32, component_id: OUR_COMPONENT_ID, sequence: self.seq };
        self.seq = self.seq.wrapping_add(1);
        let frame = RawFrame::encode_v2(header, msg);
        self.append(t_unix_us, frame.bytes());
        Ok(frame)
    }

    /// Flushes if the last flush is `flush_interval` old (call at least once a second).
    /// Disk trouble is not an error here: it is in `health()`.
    pub fn tick(&mut self) -> Result<(), TlogError> {
        if self.last_flush.elapsed() >= self.flush_interval {
            self.hand_over();
        }
        Ok(())
    }

    /// A buffer for the next records: one back from the thread, or a new one while fewer
    /// than `queue_buffers + 1` exist; None when all are waiting for the disk.
    fn next_buffer(&mut self) -> Option<Vec<u8>> {
        if let Some(b) = self.reserve.take() {
            return Some(b);
        }
        if let Some(b) = self.io.as_ref().and_then(|io| io.spare.try_recv().ok()) {
            return Some(b);
        }
        if self.allocated <= self.options.queue_buffers {
            self.allocated += 1;
            return Some(Vec::with_capacity(BUF_CAP));
        }
        None
    }

    /// Gives the buffer to the writer thread without waiting for the disk. If every buffer
    /// is still queued, keeps filling this one (`append` drops what does not fit).
    fn hand_over(&mut self) {
        self.last_flush = Instant::now();
        if (self.buf.is_empty() && self.rotate_at.is_none()) || self.io.is_none() {
            return;
        }
        let Some(next) = self.next_buffer() else {
            self.starved = true;
            return;
        };
        self.starved = false;
        let chunk = std::mem::replace(&mut self.buf, next);
        let records = std::mem::take(&mut self.buf_records);
        let rotate = self.rotate_at.take();
        let io = self.io.as_ref().expect("checked above");
        match io.jobs.try_send(Job::Write { chunk, records, rotate }) {
            Ok(()) => self.stats.flushes += 1,
            Err(TrySendError::Full(Job::Write { chunk, records, rotate })) => {
                // Cannot happen with the channel sized for every buffer; keep the records.
                self.reserve = Some(std::mem::replace(&mut self.buf, chunk));
                self.buf_records = records;
                self.rotate_at = rotate;
            }
            Err(TrySendError::Full(_)) => unreachable!("we sent a write"),
            Err(TrySendError::Disconnected(_)) => {
                // The thread is gone (it panicked): these records cannot be written.
                self.stats.dropped += records;
            }
        }
    }

    /// Hands everything buffered to the writer thread and waits until it is written (this
    /// one does wait for the disk). An error if the last write failed.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        if self.io.is_none() {
            return Ok(());
        }
        let stopped = || io::Error::other("the tlog writer thread has stopped");
        while !self.buf.is_empty() || self.rotate_at.is_some() {
            self.hand_over();
            if self.buf.is_empty() && self.rotate_at.is_none() {
                break;
            }
            let io = self.io.as_ref().expect("checked above");
            match io.spare.recv() {
                Ok(b) => self.reserve = Some(b),
                Err(_) => return Err(self.io_err(stopped())),
            }
        }
        let io = self.io.as_ref().expect("checked above");
        let (done, wait) = mpsc::channel();
        if io.jobs.send(Job::Barrier(done)).is_err() || wait.recv().is_err() {
            return Err(self.io_err(stopped()));
        }
        if io.shared.failing.load(Ordering::Relaxed) {
            let e = io.shared.last_error.lock().unwrap_or_else(|p| p.into_inner()).clone().unwrap_or_default();
            return Err(self.io_err(io::Error::other(format!("the last write failed: {e}"))));
        }
        Ok(())
    }

    fn io_err(&self, source: io::Error) -> TlogError {
        TlogError::Io { path: self.current_path(), source }
    }

    /// Flushes and syncs to disk; the end of a clean shutdown. Records the disk refused are
    /// counted in the stats (`lost`), not an error; a failed sync is.
    pub fn finish(mut self) -> Result<TlogStats, TlogError> {
        let _ = self.flush();
        let stats_before = self.stats();
        let path = self.current_path();
        let Some(io) = self.io.take() else { return Ok(stats_before) };
        let WriterThread { jobs, join, shared, .. } = io;
        drop(jobs);
        let mut sink = join.join().map_err(|_| self.io_err(io::Error::other("the tlog writer thread panicked")))?;
        let mut stats = stats_before;
        stats.written = shared.written_records.load(Ordering::Relaxed);
        stats.lost = shared.lost_records.load(Ordering::Relaxed);
        stats.write_errors = shared.write_errors.load(Ordering::Relaxed);
        stats.rotations = shared.rotations.load(Ordering::Relaxed);
        sink.sync().map_err(|source| TlogError::Io { path, source })?;
        Ok(stats)
    }
}

impl Drop for TlogWriter {
    fn drop(&mut self) {
        // Best effort on unwinding or an early return; `finish` is the checked path.
        if self.io.is_some() {
            self.hand_over();
            if let Some(io) = self.io.take() {
                drop(io.jobs);
                let _ = io.join.join();
            }
        }
    }
}

/// One record of a tlog.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlogRecord {
    /// Timestamp, µs since the UNIX epoch.
    pub t_unix_us: u64,
    /// The frame bytes exactly as recorded.
    pub frame: Vec<u8>,
    /// Byte offset of the record in the file.
    pub offset: u64,
}

impl TlogRecord {
    /// Checks the frame's CRC and decodes it with the ardupilotmega dialect.
    pub fn decode(&self) -> Result<(MavHeader, MavMessage), TlogError> {
        let undecodable = |reason: String| TlogError::Undecodable { offset: self.offset, reason };
        let raw = RawFrame::from_bytes(&self.frame).map_err(|e| undecodable(e.to_string()))?;
        let msg = raw.decode().map_err(|e| undecodable(e.to_string()))?;
        Ok((raw.header(), msg))
    }
}

/// Reads records until the end; a truncated final record ends the iteration quietly
/// (`truncated_tail()` tells), a missing start marker is an error (and ends it).
pub struct TlogReader<R: Read> {
    r: R,
    offset: u64,
    truncated_tail: bool,
    done: bool,
}

impl TlogReader<BufReader<File>> {
    pub fn open(path: impl AsRef<Path>) -> Result<Self, TlogError> {
        let path = path.as_ref();
        let f = File::open(path).map_err(|source| TlogError::Io { path: path.to_path_buf(), source })?;
        Ok(TlogReader::new(BufReader::new(f)))
    }
}

/// Reads as much of `buf` as the input has; returns how many bytes were read.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

impl<R: Read> TlogReader<R> {
    pub fn new(r: R) -> Self {
        Self { r, offset: 0, truncated_tail: false, done: false }
    }

    /// Whether the file ended inside a record.
    pub fn truncated_tail(&self) -> bool {
        self.truncated_tail
    }

    fn next_record(&mut self) -> Result<Option<TlogRecord>, TlogError> {
        let io_err = |source| TlogError::Io { path: PathBuf::from("<tlog>"), source };
        let mut head = [0u8; TIMESTAMP_LEN + 3];
        let n = read_up_to(&mut self.r, &mut head).map_err(io_err)?;
        if n == 0 {
            return Ok(None);
        }
        if n < TIMESTAMP_LEN + 1 {
            self.truncated_tail = true;
            return Ok(None);
        }
        let marker = head[TIMESTAMP_LEN];
        if marker != STX_V1 && marker != STX_V2 {
            return Err(TlogError::Corrupt { offset: self.offset + TIMESTAMP_LEN as u64, found: marker });
        }
        if n < head.len() {
            self.truncated_tail = true;
            return Ok(None);
        }
        let payload = head[TIMESTAMP_LEN + 1] as usize;
        let len = match marker {
            STX_V1 => 1 + 5 + payload + 2,
            _ => 1 + 9 + payload + 2 + if head[TIMESTAMP_LEN + 2] & 0x01 != 0 { 13 } else { 0 },
        };
        let mut frame = vec![0u8; len];
        frame[..3].copy_from_slice(&head[TIMESTAMP_LEN..]);
        let got = read_up_to(&mut self.r, &mut frame[3..]).map_err(io_err)?;
        if got < len - 3 {
            self.truncated_tail = true;
            return Ok(None);
        }
        let t_unix_us = u64::from_be_bytes(head[..TIMESTAMP_LEN].try_into().expect("8 bytes"));
        let record = TlogRecord { t_unix_us, frame, offset: self.offset };
        self.offset += (TIMESTAMP_LEN + len) as u64;
        Ok(Some(record))
    }
}

impl<R: Read> Iterator for TlogReader<R> {
    type Item = Result<TlogRecord, TlogError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let r = self.next_record().transpose();
        if !matches!(r, Some(Ok(_))) {
            self.done = true;
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages::{heartbeat, statustext};
    use mavlink::dialects::ardupilotmega::MavSeverity;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("boxtrack-tlog-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        let _ = std::fs::remove_file(&p);
        p
    }

    #[test]
    fn records_are_timestamp_then_frame_big_endian() {
        let p = tmp("layout.tlog");
        let mut w = TlogWriter::create(&p).unwrap();
        let f = w.write_record(0x0006_6278_af8a_e893, 1, &heartbeat()).unwrap();
        w.finish().unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], &[0x00, 0x06, 0x62, 0x78, 0xaf, 0x8a, 0xe8, 0x93]);
        assert_eq!(&bytes[8..], f.bytes());
        assert_eq!(&bytes[8..15], &[0xfd, 0x09, 0x00, 0x00, 0x00, 0x01, 0xbf]);
    }

    #[test]
    fn writer_refuses_what_is_not_a_frame_and_never_overwrites() {
        let p = tmp("refuse.tlog");
        let mut w = TlogWriter::create(&p).unwrap();
        assert!(matches!(w.write_frame(1, b"hello"), Err(TlogError::NotAFrame { .. })));
        assert_eq!(w.stats().records, 0);
        drop(w);
        assert!(matches!(TlogWriter::create(&p), Err(TlogError::Io { .. })));
    }

    #[test]
    fn reader_stops_before_a_torn_tail_and_reports_corruption() {
        let p = tmp("torn.tlog");
        let mut w = TlogWriter::create(&p).unwrap();
        w.write_record(10, 1, &heartbeat()).unwrap();
        w.write_record(20, 1, &statustext(MavSeverity::MAV_SEVERITY_INFO, "hi")).unwrap();
        w.finish().unwrap();
        let full = std::fs::read(&p).unwrap();
        for cut in 1..full.len() {
            let mut r = TlogReader::new(&full[..cut]);
            let n = r.by_ref().collect::<Result<Vec<_>, _>>().unwrap().len();
            let first_len = 8 + 21; // heartbeat v2 frame: 12 + 9 payload
            let want = usize::from(cut >= first_len);
            assert_eq!(n, want, "cut at {cut}");
            assert_eq!(r.truncated_tail(), cut != first_len, "cut at {cut}");
        }
        let mut bad = full.clone();
        bad[8] = 0x00;
        let first = TlogReader::new(&bad[..]).next().unwrap();
        assert!(matches!(first, Err(TlogError::Corrupt { offset: 8, found: 0 })));
    }

    // ---- a disk that stalls, fills or fails ------------------------------------------------

    use std::sync::{Condvar, Mutex};
    use thread::tests::FlakyDisk;

    /// A heartbeat record: 8 + 21 bytes.
    const REC: usize = 29;

    fn no_rotation() -> Opener<Box<dyn Sink>> {
        Box::new(|_p: &Path| Err(io::Error::other("no rotation in this test")))
    }

    fn on_disk(disk: &FlakyDisk, options: TlogOptions) -> TlogWriter {
        TlogWriter::with_sink(PathBuf::from("<flaky>"), Box::new(disk.clone()), no_rotation(), options).unwrap()
    }

    /// Every record of `bytes`, which must read to the end without a torn tail or corruption.
    fn whole_records(bytes: &[u8]) -> Vec<TlogRecord> {
        let mut r = TlogReader::new(bytes);
        let out: Vec<_> = r.by_ref().collect::<Result<_, _>>().expect("no corruption");
        assert!(!r.truncated_tail(), "a torn record in the file");
        assert!(out.iter().all(|rec| rec.decode().is_ok()));
        out
    }

    /// A disk whose writes block until it is released (an SD card that stalls).
    #[derive(Clone, Default)]
    struct StalledDisk {
        open: Arc<(Mutex<bool>, Condvar)>,
        inner: FlakyDisk,
    }

    impl StalledDisk {
        fn release(&self) {
            *self.open.0.lock().unwrap() = true;
            self.open.1.notify_all();
        }
    }

    impl Sink for StalledDisk {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            let mut open = self.open.0.lock().unwrap();
            while !*open {
                open = self.open.1.wait(open).unwrap();
            }
            drop(open);
            self.inner.write(buf)
        }
        fn truncate(&mut self, len: u64) -> io::Result<()> {
            self.inner.truncate(len)
        }
        fn sync(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_stalled_disk_drops_records_counted_and_memory_stays_fixed() {
        // GIVEN a disk that takes nothing, and 2 buffers that may wait for it
        let disk = StalledDisk::default();
        let opts = TlogOptions { queue_buffers: 2, ..Default::default() };
        let mut w =
            TlogWriter::with_sink(PathBuf::from("<stalled>"), Box::new(disk.clone()), no_rotation(), opts).unwrap();
        // Dropped before `w` if an assertion fails, so the writer's Drop does not wait forever.
        struct ReleaseOnDrop(StalledDisk);
        impl Drop for ReleaseOnDrop {
            fn drop(&mut self) {
                self.0.release();
            }
        }
        let _release = ReleaseOnDrop(disk.clone());
        // WHEN 20 000 records (580 kB) arrive
        const N: u64 = 20_000;
        for k in 0..N {
            w.write_record(k, 1, &heartbeat()).unwrap();
        }
        // THEN what fits in the 3 buffers is kept, the rest dropped and counted, nothing grew
        let s = w.stats();
        assert_eq!(s.records + s.dropped, N);
        let per_buffer = (BUF_CAP / REC) as u64;
        assert!(s.records <= 3 * per_buffer && s.records >= 2 * per_buffer, "{s:?}");
        assert!(w.allocated <= 3, "buffers made: {}", w.allocated);
        assert_eq!(w.buf.capacity(), BUF_CAP, "the buffer never reallocated");
        assert_eq!(w.health().state, LogState::Degraded);
        assert_eq!(w.poll_health(), Some(TlogNotice::Degraded { dropped: s.dropped }));
        assert_eq!(w.poll_health(), None, "still behind: said once");
        // WHEN the disk comes back, THEN everything kept is written, whole, and it is said
        // (The flush waits for the writer to hand the buffers back: a record written before
        // that could still find no buffer free and be dropped, as it once did under load.)
        disk.release();
        w.flush().unwrap();
        w.write_record(N, 1, &heartbeat()).unwrap();
        w.flush().unwrap();
        assert_eq!(w.poll_health(), Some(TlogNotice::Resumed { dropped: s.dropped, lost: 0 }));
        let done = w.finish().unwrap();
        assert_eq!(done.written, done.records);
        let recs = whole_records(&disk.inner.inner.lock().unwrap().bytes);
        assert_eq!(recs.len() as u64, done.written);
        assert_eq!(recs.last().unwrap().t_unix_us, N);
    }

    #[test]
    fn a_full_disk_stops_logging_keeps_whole_records_and_resumes_when_space_returns() {
        // GIVEN a disk with room for 10 000 bytes: 344.8 records, so a write is cut mid-record
        let disk = FlakyDisk::default();
        disk.inner.lock().unwrap().room = Some(10_000);
        let mut w = on_disk(&disk, TlogOptions::default());
        for k in 0..1000 {
            w.write_record(k, 1, &heartbeat()).unwrap();
        }
        // WHEN it is flushed THEN the write fails, logging is stopped and says so
        assert!(w.flush().is_err());
        let h = w.health();
        assert_eq!(h.state, LogState::Stopped);
        assert!(h.last_error.as_deref().unwrap().contains("No space left"), "{h:?}");
        assert!(matches!(w.poll_health(), Some(TlogNotice::Stopped { lost: 656, .. })), "{:?}", w.health());
        // AND the file holds only whole records, all of them readable
        let kept = whole_records(&disk.inner.lock().unwrap().bytes).len();
        assert_eq!(kept, 10_000 / REC);
        // WHEN more records come while the disk is still full THEN they are lost, counted
        for k in 1000..1100 {
            w.write_record(k, 1, &heartbeat()).unwrap();
        }
        assert!(w.flush().is_err());
        assert_eq!(w.poll_health(), None, "still stopped: said once");
        // WHEN space returns THEN writing resumes after the last whole record
        disk.inner.lock().unwrap().room = None;
        for k in 1100..1200 {
            w.write_record(k, 1, &heartbeat()).unwrap();
        }
        w.flush().unwrap();
        assert_eq!(w.poll_health(), Some(TlogNotice::Resumed { dropped: 0, lost: 656 + 100 }));
        let s = w.finish().unwrap();
        assert_eq!((s.records, s.written, s.lost), (1200, 344 + 100, 756));
        let recs = whole_records(&disk.inner.lock().unwrap().bytes);
        assert_eq!(recs.len(), 444);
        assert_eq!(recs[343].t_unix_us, 343);
        assert_eq!(recs[344].t_unix_us, 1100, "the next record after the gap is whole");
    }

    #[test]
    fn an_io_error_that_also_fails_the_truncation_corrupts_nothing() {
        // GIVEN a disk that cuts a write mid-record and then cannot truncate (EIO)
        let disk = FlakyDisk::default();
        {
            let mut d = disk.inner.lock().unwrap();
            d.room = Some(1000);
            d.truncate_fails = true;
        }
        let mut w = on_disk(&disk, TlogOptions::default());
        for k in 0..100 {
            w.write_record(k, 1, &heartbeat()).unwrap();
        }
        assert!(w.flush().is_err());
        // WHILE writes fail with EIO nothing more is written
        {
            let mut d = disk.inner.lock().unwrap();
            d.room = None;
            d.eio = true;
        }
        w.write_record(100, 1, &heartbeat()).unwrap();
        assert!(w.flush().is_err());
        assert!(w.health().last_error.unwrap().contains("Input/output"));
        // WHEN the disk recovers THEN the torn tail is cut before anything new is written
        {
            let mut d = disk.inner.lock().unwrap();
            d.eio = false;
            d.truncate_fails = false;
        }
        w.write_record(101, 1, &heartbeat()).unwrap();
        w.flush().unwrap();
        let s = w.finish().unwrap();
        let recs = whole_records(&disk.inner.lock().unwrap().bytes);
        assert_eq!(recs.len(), 1000 / REC + 1);
        assert_eq!(recs.last().unwrap().t_unix_us, 101);
        assert_eq!((s.written, s.lost), (recs.len() as u64, 102 - recs.len() as u64));
    }

    #[test]
    fn foreign_frames_are_sampled_per_source() {
        let disk = FlakyDisk::default();
        let mut w = on_disk(&disk, TlogOptions { foreign_per_s: 5.0, ..Default::default() });
        let spoof = RawFrame::encode_v2(MavHeader { system_id: 1, component_id: 1, sequence: 0 }, &heartbeat());
        let gcs = RawFrame::encode_v2(MavHeader { system_id: 255, component_id: 190, sequence: 0 }, &heartbeat());
        // 10 s of a 10 kHz flood from 1/1, and a GCS heartbeat at 1 Hz
        let mut recorded = 0;
        for k in 0..100_000u64 {
            recorded += u64::from(w.write_foreign(k * 100, spoof.bytes()).unwrap());
            if k % 10_000 == 0 {
                assert!(w.write_foreign(k * 100, gcs.bytes()).unwrap(), "the GCS at 1 Hz is all recorded");
            }
        }
        assert!(recorded <= 5 + 5 * 10, "{recorded}");
        assert!(matches!(w.write_foreign(0, b"junk"), Err(TlogError::NotAFrame { .. })));
        let c = w.foreign_counts();
        assert_eq!((c[0].source, c[0].recorded + c[0].skipped), (ForeignSource::new(1, 1), 100_000));
        assert_eq!((c[1].source, c[1].recorded, c[1].skipped), (ForeignSource::new(255, 190), 10, 0));
        let s = w.finish().unwrap();
        assert_eq!((s.foreign_recorded, s.foreign_skipped), (recorded + 10, 100_000 - recorded));
        assert_eq!(whole_records(&disk.inner.lock().unwrap().bytes).len() as u64, recorded + 10);
    }

    #[test]
    fn rotation_by_size_and_age_starts_new_files_and_never_overwrites() {
        let dir = std::env::temp_dir().join(format!("boxtrack-tlog-rotate-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // A file the namer will produce already exists: it must be left alone.
        std::fs::write(dir.join("r-1.tlog"), b"keep me").unwrap();
        let namer_dir = dir.clone();
        let opts = TlogOptions {
            rotate_bytes: Some(2000),
            rotate_us: Some(10_000_000),
            namer: Some(Arc::new(move |t_s| namer_dir.join(format!("r-{}.tlog", t_s as u64)))),
            // Enough buffers that each rotation gets a buffer of its own however slow the
            // thread is (the test of the boundary marked inside a buffer is the next one).
            queue_buffers: 64,
            ..Default::default()
        };
        let mut w = TlogWriter::create_with(dir.join("r-0.tlog"), opts).unwrap();
        // 600 records in 1.2 s (size rotations, named r-0 / r-1 numbered), then 30 at 1 Hz
        for k in 0..600u64 {
            w.write_record(k * 2000, 1, &heartbeat()).unwrap();
        }
        for k in 0..30u64 {
            w.write_record(2_000_000 + k * 1_000_000, 1, &heartbeat()).unwrap();
        }
        let s = w.finish().unwrap();
        assert_eq!(std::fs::read(dir.join("r-1.tlog")).unwrap(), b"keep me");
        let mut total = 0;
        let mut files = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.ends_with("r-1.tlog") {
                continue;
            }
            let bytes = std::fs::read(&p).unwrap();
            assert!(bytes.len() <= 2000, "{} is {} bytes", p.display(), bytes.len());
            let recs = whole_records(&bytes);
            assert!(!recs.is_empty());
            let span = recs.last().unwrap().t_unix_us - recs[0].t_unix_us;
            assert!(span < 10_000_000, "{}: {span} µs", p.display());
            total += recs.len();
            files += 1;
        }
        assert_eq!(total, 630);
        // 630 × 29 B / 2000 B → at least 10 files by size; the spans above checked the age
        assert_eq!(s.rotations + 1, files);
        assert!(files >= 10, "{files}");
        assert!(dir.join("r-0-2.tlog").exists() && dir.join("r-1-2.tlog").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_rotation_while_the_disk_is_behind_splits_the_buffer_at_a_record() {
        // GIVEN a stalled first file, one buffer that may wait, hand-over on every record
        let first = StalledDisk::default();
        let next: Arc<Mutex<Vec<(PathBuf, FlakyDisk)>>> = Arc::default();
        let made = next.clone();
        let open: Opener<Box<dyn Sink>> = Box::new(move |p: &Path| {
            let d = FlakyDisk::default();
            made.lock().unwrap().push((p.to_path_buf(), d.clone()));
            Ok((Box::new(d) as Box<dyn Sink>, p.to_path_buf()))
        });
        let opts = TlogOptions {
            rotate_bytes: Some(2000),
            queue_buffers: 1,
            namer: Some(Arc::new(|_| PathBuf::from("second.tlog"))),
            ..Default::default()
        };
        let mut w = TlogWriter::with_sink(PathBuf::from("first.tlog"), Box::new(first.clone()), open, opts).unwrap();
        w.flush_interval = Duration::ZERO;
        // WHEN 100 records arrive: the first goes to the stalled thread, the rest wait in
        // the one buffer, and the rotation after 2000 bytes is marked inside it
        for k in 0..100 {
            w.write_record(k, 1, &heartbeat()).unwrap();
        }
        assert!(w.rotate_at.is_some(), "the boundary waits in the buffer");
        first.release();
        let s = w.finish().unwrap();
        // THEN each file holds whole records up to the size, in order, nothing lost
        let a = whole_records(&first.inner.inner.lock().unwrap().bytes);
        let files = next.lock().unwrap();
        assert_eq!(files.len(), 1);
        assert_eq!(files[0].0, PathBuf::from("second.tlog"));
        let b = whole_records(&files[0].1.inner.lock().unwrap().bytes);
        assert_eq!(a.len(), 2000 / REC);
        assert_eq!(a.len() + b.len(), 100);
        assert_eq!(b[0].t_unix_us, a.len() as u64);
        assert_eq!((s.written, s.rotations), (100, 1));
    }
}
