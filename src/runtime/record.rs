//! The live loop's tlog sink: every frame in and out, timestamped, flushed at least once a
//! second, so that after SIGKILL every complete record is readable.
//!
//! Owns: the open file and its flush timing. Must never: block the control path for long
//! (writes go to a buffer; the flush is one `write` of at most a second's records), or write
//! anything but complete records (8-byte big-endian µs since the UNIX epoch + one frame).
//! (A stop-gap until `tlog::Writer` lands; the format is the same.)

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

pub struct Recorder {
    out: Option<BufWriter<File>>,
    records: u64,
    last_flush_unix_s: f64,
}

impl Recorder {
    /// No file: records are counted and dropped.
    pub fn none() -> Self {
        Self { out: None, records: 0, last_flush_unix_s: 0.0 }
    }

    pub fn create(path: &Path) -> std::io::Result<Self> {
        let f = File::create(path)?;
        Ok(Self { out: Some(BufWriter::with_capacity(64 * 1024, f)), records: 0, last_flush_unix_s: 0.0 })
    }

    /// One record. A record never straddles a flush: `BufWriter` writes a buffer's worth of
    /// whole `write_all` calls, or passes a large one straight through.
    pub fn frame(&mut self, t_unix_s: f64, frame: &[u8]) -> std::io::Result<()> {
        self.records += 1;
        let Some(out) = &mut self.out else { return Ok(()) };
        let us = (t_unix_s * 1e6).max(0.0) as u64;
        let mut rec = [0u8; 8 + 280];
        rec[..8].copy_from_slice(&us.to_be_bytes());
        let n = frame.len().min(280);
        rec[8..8 + n].copy_from_slice(&frame[..n]);
        out.write_all(&rec[..8 + n])
    }

    /// Flushes if a second has passed since the last flush.
    pub fn maybe_flush(&mut self, now_unix_s: f64) -> std::io::Result<()> {
        if now_unix_s - self.last_flush_unix_s >= 1.0 {
            self.flush(now_unix_s)?;
        }
        Ok(())
    }

    pub fn flush(&mut self, now_unix_s: f64) -> std::io::Result<()> {
        self.last_flush_unix_s = now_unix_s;
        match &mut self.out {
            Some(out) => out.flush(),
            None => Ok(()),
        }
    }

    pub fn records(&self) -> u64 {
        self.records
    }
}
