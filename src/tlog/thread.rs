//! The tlog writer's own thread: it owns the file, writes whole records, and survives a disk
//! that fails.
//!
//! Owns: the file handle(s), the write loop, cutting a failed write back to the last whole
//! record, opening the next file of a rotation, and the counters it shares with
//! `TlogWriter` (`Shared`). Must never: leave a torn record in the middle of a file, grow a
//! queue (the jobs channel is bounded and every buffer comes back), or stop on an I/O error
//! (ENOSPC, EIO, EFBIG: the chunk is counted as lost and the next one is tried).
//!
//! # Why the file is cut back
//! A short write (the disk filled mid-chunk) leaves part of a record at the end of the file.
//! A reader stops cleanly before a torn *last* record, but if writing resumes after space
//! returns, that fragment would sit in the middle of the file and every reader would stop
//! there (`TlogError::Corrupt`). So after a failed write the thread keeps the whole records
//! that reached the file, truncates the rest, and writes the next chunk from there. If even
//! the truncation fails (EIO), nothing more is written to that file until a truncation
//! succeeds: losing records is better than corrupting the ones already written.

use std::fs::{File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use super::TIMESTAMP_LEN;
use crate::link::frame::{STX_V1, STX_V2};

/// Where the thread writes: a file, or a fault-injecting stand-in in tests.
pub(crate) trait Sink: Send + 'static {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize>;
    /// Cuts the file to `len` bytes and puts the write position there.
    fn truncate(&mut self, len: u64) -> io::Result<()>;
    fn sync(&mut self) -> io::Result<()>;
}

impl Sink for File {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        Write::write(self, buf)
    }
    fn truncate(&mut self, len: u64) -> io::Result<()> {
        self.set_len(len)?;
        self.seek(SeekFrom::Start(len)).map(|_| ())
    }
    fn sync(&mut self) -> io::Result<()> {
        self.sync_all()
    }
}

/// Opens a new sink at (or numbered after) a path, never an existing file (a rotation);
/// returns it and the path it has.
pub(crate) type Opener<S> = Box<dyn FnMut(&Path) -> io::Result<(S, PathBuf)> + Send>;

impl Sink for Box<dyn Sink> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        (**self).write(buf)
    }
    fn truncate(&mut self, len: u64) -> io::Result<()> {
        (**self).truncate(len)
    }
    fn sync(&mut self) -> io::Result<()> {
        (**self).sync()
    }
}

/// Creates `path`, or `name-2.ext`, `name-3.ext`… if it exists: never overwrites.
pub(crate) fn create_new_numbered(path: &Path) -> io::Result<(File, PathBuf)> {
    let mut candidate = path.to_path_buf();
    for n in 2..=1000u32 {
        match OpenOptions::new().write(true).create_new(true).open(&candidate) {
            Ok(f) => return Ok((f, candidate)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
                let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                let name = match path.extension() {
                    Some(ext) => format!("{stem}-{n}.{}", ext.to_string_lossy()),
                    None => format!("{stem}-{n}"),
                };
                candidate = path.with_file_name(name);
            }
            Err(e) => return Err(e),
        }
    }
    Err(io::Error::new(io::ErrorKind::AlreadyExists, format!("{} and 999 numbered variants exist", path.display())))
}

/// What the writer thread is asked to do.
pub(crate) enum Job {
    /// Append these bytes (`records` whole records); the buffer comes back for reuse. With
    /// `rotate = Some((at, path))`, the bytes from `at` (a record boundary) go to a new file
    /// at (or numbered after) `path`, after the current one is synced.
    Write { chunk: Vec<u8>, records: u64, rotate: Option<(usize, PathBuf)> },
    /// Answer once everything before has been written.
    Barrier(mpsc::Sender<()>),
}

/// Counters and state the thread publishes (atomics: the runtime polls them without waiting).
#[derive(Debug, Default)]
pub(crate) struct Shared {
    /// The last write failed and no write has succeeded since: logging has stopped.
    pub failing: AtomicBool,
    /// Records that reached the file.
    pub written_records: AtomicU64,
    pub written_bytes: AtomicU64,
    /// Records lost to write errors (the failed part of a chunk).
    pub lost_records: AtomicU64,
    /// Failed writes, truncations and syncs.
    pub write_errors: AtomicU64,
    /// Files opened by rotation, and rotations that could not open their file (the old
    /// file goes on).
    pub rotations: AtomicU64,
    pub rotation_errors: AtomicU64,
    /// The last error, for the announcement.
    pub last_error: Mutex<Option<String>>,
    /// The file being written.
    pub path: Mutex<PathBuf>,
}

impl Shared {
    fn set_error(&self, e: &io::Error) {
        self.write_errors.fetch_add(1, Ordering::Relaxed);
        *self.last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
    }
}

/// The whole records at the start of `chunk[..n]`: (bytes, records). The chunk is whole
/// records by construction (`TlogWriter::append`), so walking their lengths is exact.
pub(crate) fn whole_prefix(chunk: &[u8], n: usize) -> (usize, u64) {
    let (mut at, mut records) = (0usize, 0u64);
    loop {
        let head = at + TIMESTAMP_LEN;
        if head + 3 > chunk.len() {
            break;
        }
        let payload = chunk[head + 1] as usize;
        let len = match chunk[head] {
            STX_V1 => 1 + 5 + payload + 2,
            STX_V2 => 1 + 9 + payload + 2 + if chunk[head + 2] & 0x01 != 0 { 13 } else { 0 },
            _ => break, // cannot happen for our chunks; keep what is certain
        };
        let end = head + len;
        if end > n {
            break;
        }
        at = end;
        records += 1;
    }
    (at, records)
}

struct Worker<S: Sink> {
    sink: S,
    open: Opener<S>,
    /// Length of the file that holds only whole records.
    committed: u64,
    /// A failed write could not be cut back: write nothing until a truncation succeeds.
    tail_dirty: bool,
    shared: Arc<Shared>,
}

impl<S: Sink> Worker<S> {
    fn write_chunk(&mut self, chunk: &[u8], records: u64) {
        if chunk.is_empty() {
            return;
        }
        if self.tail_dirty {
            match self.sink.truncate(self.committed) {
                Ok(()) => self.tail_dirty = false,
                Err(e) => {
                    self.fail(&e, records);
                    return;
                }
            }
        }
        let mut done = 0;
        let mut failure = None;
        while done < chunk.len() {
            match self.sink.write(&chunk[done..]) {
                Ok(0) => {
                    failure = Some(io::Error::new(io::ErrorKind::WriteZero, "the disk took no bytes"));
                    break;
                }
                Ok(n) => done += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            }
        }
        let Some(e) = failure else {
            self.committed += chunk.len() as u64;
            self.shared.written_records.fetch_add(records, Ordering::Relaxed);
            self.shared.written_bytes.fetch_add(chunk.len() as u64, Ordering::Relaxed);
            self.shared.failing.store(false, Ordering::Relaxed);
            return;
        };
        let (keep, kept) = whole_prefix(chunk, done);
        if keep < done {
            if let Err(t) = self.sink.truncate(self.committed + keep as u64) {
                self.shared.set_error(&t);
                self.tail_dirty = true;
            }
        }
        self.committed += keep as u64;
        self.shared.written_records.fetch_add(kept, Ordering::Relaxed);
        self.shared.written_bytes.fetch_add(keep as u64, Ordering::Relaxed);
        self.fail(&e, records - kept);
    }

    fn fail(&mut self, e: &io::Error, lost: u64) {
        self.shared.set_error(e);
        self.shared.lost_records.fetch_add(lost, Ordering::Relaxed);
        self.shared.failing.store(true, Ordering::Relaxed);
    }

    fn rotate(&mut self, path: &Path) {
        match (self.open)(path) {
            Ok((next, at)) => {
                *self.shared.path.lock().unwrap_or_else(|p| p.into_inner()) = at;
                let mut old = std::mem::replace(&mut self.sink, next);
                if let Err(e) = old.sync() {
                    self.shared.set_error(&e);
                }
                self.committed = 0;
                self.tail_dirty = false;
                self.shared.rotations.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                self.shared.rotation_errors.fetch_add(1, Ordering::Relaxed);
                self.shared.set_error(&e);
            }
        }
    }
}

/// The thread and its channels.
pub(crate) struct WriterThread<S: Sink> {
    pub jobs: mpsc::SyncSender<Job>,
    pub spare: mpsc::Receiver<Vec<u8>>,
    pub shared: Arc<Shared>,
    pub join: JoinHandle<S>,
}

impl<S: Sink> WriterThread<S> {
    /// Starts the thread on `sink` (already open at `path`). `queue` bounds the jobs in
    /// flight; `open` makes the next file of a rotation.
    pub fn spawn(sink: S, path: &Path, queue: usize, open: Opener<S>) -> io::Result<WriterThread<S>> {
        let (jobs, rx) = mpsc::sync_channel::<Job>(queue);
        let (spare_tx, spare) = mpsc::sync_channel(queue + 1);
        let shared = Arc::new(Shared { path: Mutex::new(path.to_path_buf()), ..Shared::default() });
        let mut w = Worker { sink, open, committed: 0, tail_dirty: false, shared: shared.clone() };
        let join = std::thread::Builder::new().name(format!("tlog {}", path.display())).spawn(move || {
            for job in rx {
                match job {
                    Job::Write { mut chunk, records, rotate } => {
                        match rotate {
                            Some((at, path)) => {
                                let (_, before) = whole_prefix(&chunk, at);
                                w.write_chunk(&chunk[..at], before);
                                w.rotate(&path);
                                w.write_chunk(&chunk[at..], records - before);
                            }
                            None => w.write_chunk(&chunk, records),
                        }
                        chunk.clear();
                        let _ = spare_tx.try_send(chunk);
                    }
                    Job::Barrier(done) => {
                        let _ = done.send(());
                    }
                }
            }
            w.sink
        })?;
        Ok(WriterThread { jobs, spare, shared, join })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A file in memory whose writes fail on demand: a disk that fills, or that errors.
    #[derive(Clone, Default)]
    pub(crate) struct FlakyDisk {
        pub inner: Arc<Mutex<FlakyState>>,
    }

    #[derive(Default)]
    pub(crate) struct FlakyState {
        pub bytes: Vec<u8>,
        /// Bytes the disk can still take (None: unlimited); a write that would pass it is short.
        pub room: Option<usize>,
        /// Fail every write with EIO.
        pub eio: bool,
        /// Fail truncations too.
        pub truncate_fails: bool,
        pub pos: usize,
    }

    impl Sink for FlakyDisk {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            let mut s = self.inner.lock().unwrap();
            if s.eio {
                return Err(io::Error::from_raw_os_error(5)); // EIO
            }
            let n = match s.room {
                Some(0) => return Err(io::Error::from_raw_os_error(28)), // ENOSPC
                Some(r) => buf.len().min(r),
                None => buf.len(),
            };
            if let Some(r) = &mut s.room {
                *r -= n;
            }
            let pos = s.pos;
            s.bytes.truncate(pos);
            s.bytes.extend_from_slice(&buf[..n]);
            s.pos += n;
            Ok(n)
        }
        fn truncate(&mut self, len: u64) -> io::Result<()> {
            let mut s = self.inner.lock().unwrap();
            if s.truncate_fails {
                return Err(io::Error::from_raw_os_error(5));
            }
            let len = len as usize;
            let freed = s.bytes.len().saturating_sub(len);
            s.bytes.truncate(len);
            s.pos = len;
            if let Some(r) = &mut s.room {
                *r += freed;
            }
            Ok(())
        }
        fn sync(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn whole_prefix_walks_record_lengths() {
        // two v2 heartbeats (8 + 21 bytes each) and a v1 frame (8 + 17)
        let mut chunk = Vec::new();
        for _ in 0..2 {
            chunk.extend_from_slice(&[0; 8]);
            chunk.extend_from_slice(&[STX_V2, 9, 0]);
            chunk.extend_from_slice(&[0; 18]);
        }
        chunk.extend_from_slice(&[0; 8]);
        chunk.extend_from_slice(&[STX_V1, 9]);
        chunk.extend_from_slice(&[0; 15]);
        assert_eq!(chunk.len(), 29 + 29 + 25);
        assert_eq!(whole_prefix(&chunk, chunk.len()), (83, 3));
        assert_eq!(whole_prefix(&chunk, 82), (58, 2));
        assert_eq!(whole_prefix(&chunk, 29), (29, 1));
        assert_eq!(whole_prefix(&chunk, 28), (0, 0));
    }
}
