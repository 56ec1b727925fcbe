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
//! thread, which `write_all`s it to the file at once, when it passes 48 KiB, when a record is
//! written and the last hand-over is at least `flush_interval` (1 s) old, on `tick()` (the
//! runtime calls it from its 1 Hz timer, so a quiet log is flushed too), on `flush()` (which
//! also waits until the thread has written everything), and on `finish()` (flush + fsync;
//! call it after SIGINT/SIGTERM). So the caller never waits for the disk: a write that
//! blocks (dirty-page throttling, a slow SD card) stalls the thread, not the control loop.
//! After SIGKILL, everything the thread has written survives (the page cache belongs to the
//! kernel), i.e. every record older than about one second; each of them is whole. Only a
//! power loss or a short write (disk full) can leave a torn last record, and the reader stops
//! cleanly before it (`TlogReader::truncated_tail`). A write error is reported by the next
//! call after it (and by `flush` / `finish`); what the thread could not write is dropped.
//!
//! # Public API
//! - `TlogWriter::create(path)` (starts its writer thread), `write_frame(t_unix_us, &[u8])`
//!   (must be one whole frame), `write_record(t_unix_us, system_id, &MavMessage)` (our own
//!   records: component 191, the writer's own sequence), `tick()`, `flush()`,
//!   `finish() -> TlogStats`, `stats()`
//! - `TlogReader::open(path)` / `TlogReader::new(impl Read)`: iterator of
//!   `Result<TlogRecord, TlogError>`; `truncated_tail()` after the end
//! - `TlogRecord { t_unix_us, frame: Vec<u8> }`, `TlogRecord::decode() -> (MavHeader, MavMessage)`
//! - `unix_now_us()` (re-exported from `link::connection`)

use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use crate::link::frame::{FrameError, RawFrame, MAX_FRAME_LEN, STX_V1, STX_V2};
use crate::link::messages::OUR_COMPONENT_ID;

pub use crate::link::connection::unix_now_us;

pub mod records;

/// Size of the timestamp before each frame.
pub const TIMESTAMP_LEN: usize = 8;
const FLUSH_AT_BYTES: usize = 48 * 1024;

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

/// What a writer has written.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TlogStats {
    pub records: u64,
    pub bytes: u64,
    pub flushes: u64,
}

pub struct TlogWriter {
    path: PathBuf,
    buf: Vec<u8>,
    last_flush: Instant,
    flush_interval: Duration,
    seq: u8,
    stats: TlogStats,
    io: Option<WriterThread>,
}

/// What the writer thread is asked to do.
enum Job {
    /// Append these bytes (whole records); the buffer comes back for reuse.
    Write(Vec<u8>),
    /// Answer once everything before has been written.
    Barrier(mpsc::Sender<()>),
}

/// The thread that owns the file.
struct WriterThread {
    jobs: mpsc::Sender<Job>,
    spare: mpsc::Receiver<Vec<u8>>,
    /// The first write error, kept until reported.
    error: Arc<Mutex<Option<io::Error>>>,
    join: JoinHandle<File>,
}

impl WriterThread {
    fn spawn(mut file: File, path: &Path) -> io::Result<WriterThread> {
        let (jobs, rx) = mpsc::channel::<Job>();
        let (spare_tx, spare) = mpsc::channel();
        let error = Arc::new(Mutex::new(None));
        let seen = error.clone();
        let join = std::thread::Builder::new().name(format!("tlog {}", path.display())).spawn(move || {
            for job in rx {
                match job {
                    Job::Write(mut chunk) => {
                        if let Err(e) = file.write_all(&chunk) {
                            seen.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert(e);
                        }
                        chunk.clear();
                        let _ = spare_tx.send(chunk);
                    }
                    Job::Barrier(done) => {
                        let _ = done.send(());
                    }
                }
            }
            file
        })?;
        Ok(WriterThread { jobs, spare, error, join })
    }

    fn take_error(&self) -> Option<io::Error> {
        self.error.lock().unwrap_or_else(|p| p.into_inner()).take()
    }
}

impl TlogWriter {
    /// Creates `path` (never overwrites: an existing file is an error).
    pub fn create(path: impl AsRef<Path>) -> Result<TlogWriter, TlogError> {
        let path = path.as_ref().to_path_buf();
        let io_err = |source| TlogError::Io { path: path.clone(), source };
        let file = OpenOptions::new().write(true).create_new(true).open(&path).map_err(io_err)?;
        let io = WriterThread::spawn(file, &path).map_err(io_err)?;
        Ok(TlogWriter {
            buf: Vec::with_capacity(FLUSH_AT_BYTES + TIMESTAMP_LEN + MAX_FRAME_LEN),
            path,
            last_flush: Instant::now(),
            flush_interval: Duration::from_secs(1),
            seq: 0,
            stats: TlogStats::default(),
            io: Some(io),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn stats(&self) -> TlogStats {
        self.stats
    }

    fn io_err(&self, source: io::Error) -> TlogError {
        TlogError::Io { path: self.path.clone(), source }
    }

    /// Appends one record: `frame` must be exactly one complete, CRC-valid MAVLink frame.
    pub fn write_frame(&mut self, t_unix_us: u64, frame: &[u8]) -> Result<(), TlogError> {
        RawFrame::from_bytes(frame).map_err(|reason| TlogError::NotAFrame { reason })?;
        self.append(t_unix_us, frame)
    }

    fn append(&mut self, t_unix_us: u64, frame: &[u8]) -> Result<(), TlogError> {
        self.buf.extend_from_slice(&t_unix_us.to_be_bytes());
        self.buf.extend_from_slice(frame);
        self.stats.records += 1;
        self.stats.bytes += (TIMESTAMP_LEN + frame.len()) as u64;
        if self.buf.len() >= FLUSH_AT_BYTES || self.last_flush.elapsed() >= self.flush_interval {
            self.hand_over()?;
        }
        Ok(())
    }

    /// Writes one of boxtrack's own records (`tlog::records`) as system `system_id`,
    /// component 191, with the writer's own sequence counter. Returns the frame.
    pub fn write_record(&mut self, t_unix_us: u64, system_id: u8, msg: &MavMessage) -> Result<RawFrame, TlogError> {
        let header = MavHeader { system_id: system_id as u32, component_id: OUR_COMPONENT_ID, sequence: self.seq };
        self.seq = self.seq.wrapping_add(1);
        let frame = RawFrame::encode_v2(header, msg);
        self.append(t_unix_us, frame.bytes())?;
        Ok(frame)
    }

    /// Flushes if the last flush is `flush_interval` old (call at least once a second).
    pub fn tick(&mut self) -> Result<(), TlogError> {
        if self.last_flush.elapsed() >= self.flush_interval {
            self.hand_over()?;
        }
        Ok(())
    }

    /// Gives the buffer to the writer thread (without waiting for the disk) and reports a
    /// write error the thread met since the last call.
    fn hand_over(&mut self) -> Result<(), TlogError> {
        self.last_flush = Instant::now();
        let Some(io) = &self.io else { return Ok(()) };
        if let Some(e) = io.take_error() {
            return Err(self.io_err(e));
        }
        if self.buf.is_empty() {
            return Ok(());
        }
        let next = io.spare.try_recv().unwrap_or_else(|_| Vec::with_capacity(self.buf.capacity()));
        let chunk = std::mem::replace(&mut self.buf, next);
        if io.jobs.send(Job::Write(chunk)).is_err() {
            return Err(self.io_err(io::Error::other("the tlog writer thread has stopped")));
        }
        self.stats.flushes += 1;
        Ok(())
    }

    /// Hands everything buffered to the kernel, and waits until it is written.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.hand_over()?;
        let Some(io) = &self.io else { return Ok(()) };
        let (done, wait) = mpsc::channel();
        if io.jobs.send(Job::Barrier(done)).is_err() || wait.recv().is_err() {
            return Err(self.io_err(io::Error::other("the tlog writer thread has stopped")));
        }
        match io.take_error() {
            Some(e) => Err(self.io_err(e)),
            None => Ok(()),
        }
    }

    /// Flushes and syncs to disk; the end of a clean shutdown.
    pub fn finish(mut self) -> Result<TlogStats, TlogError> {
        self.flush()?;
        let file = self.stop_thread()?;
        file.sync_all().map_err(|e| self.io_err(e))?;
        Ok(self.stats)
    }

    /// Ends the writer thread after it has written what it was given; returns the file.
    fn stop_thread(&mut self) -> Result<File, TlogError> {
        let io = self.io.take().ok_or_else(|| self.io_err(io::Error::other("already finished")))?;
        let WriterThread { jobs, join, error, .. } = io;
        drop(jobs);
        let file = join.join().map_err(|_| self.io_err(io::Error::other("the tlog writer thread panicked")))?;
        let failed = error.lock().unwrap_or_else(|p| p.into_inner()).take();
        match failed {
            Some(e) => Err(self.io_err(e)),
            None => Ok(file),
        }
    }
}

impl Drop for TlogWriter {
    fn drop(&mut self) {
        // Best effort on unwinding or an early return; `finish` is the checked path.
        if self.io.is_some() {
            let _ = self.hand_over();
            let _ = self.stop_thread();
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
}
