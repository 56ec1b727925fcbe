//! MAVLink v1/v2 framing: a sans-IO parser that finds CRC-valid frames in a byte stream or
//! in datagrams, and counts everything it throws away.
//!
//! Owns: `RawFrame` (the exact bytes of one frame, with header accessors) and `FrameParser`.
//! Must never: do I/O, decode payloads into messages (that is `MavMessage::parse`, called by
//! `link::inbound`), or silently drop bytes without counting them.
//!
//! # Why our own parser
//! rust-mavlink 0.21 retries bad input inside `recv` (UDP, serial) and never reports it, so
//! garbage and CRC failures would be invisible. This parser follows the crate's own
//! `frame_decoder.rs` (resynchronise one byte after a rejected candidate, so a marker inside
//! a corrupt frame is never lost) and uses the crate's `calculate_crc` with the dialect's
//! CRC_EXTRA, but counts:
//! - `garbage_bytes`: bytes discarded while looking for a frame (bytes of rejected candidates
//!   included: each rejected candidate discards its marker byte, then the search goes on);
//! - `crc_errors`: complete candidates with a known message id whose checksum is wrong;
//! - `unknown_ids`: complete candidates whose message id is not in the dialect (their CRC
//!   cannot be checked, so they are treated as rejected candidates);
//! - `bad_flags`: v2 candidates with incompatibility flags other than SIGNED (0x01) — the
//!   non-standard 32-bit system id flag is refused too;
//! - `truncated`: candidates cut off by the end of a datagram.
//!
//! Counts are of candidates: a corrupt frame whose payload happens to contain another marker
//! can count twice. Frames are counted in `frames`.
//!
//! On a byte stream (TCP, serial) a stray marker whose length byte claims more bytes than
//! have arrived holds the frames behind it until that many bytes are in (at most ~280: a few
//! ms of 50 Hz telemetry); then its CRC fails and they come out. Datagrams never wait.
//!
//! # Public API
//! - `FrameParser::new()`, `push(&[u8])`, `next_frame(at_end: bool) -> Option<RawFrame>`
//!   (`at_end = true` for datagrams: nothing more will follow, so incomplete candidates are
//!   rejected instead of waited for), `stats() -> ParserStats`.
//! - `RawFrame`: `bytes()`, `version()`, `sequence()`, `system_id()`, `component_id()`,
//!   `message_id()`, `payload()`, `is_signed()`, `header()`, `to_v2_raw()`, `decode()`;
//!   `RawFrame::from_bytes(&[u8])` checks one complete frame exactly (tlog reader).

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::ParserError;
use mavlink::{calculate_crc, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// MAVLink 1 start marker.
pub const STX_V1: u8 = 0xFE;
/// MAVLink 2 start marker.
pub const STX_V2: u8 = 0xFD;
/// MAVLink 2 "signed" incompatibility flag.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Largest frame: v2, 255-byte payload, 13-byte signature (the 32-bit sysid extension is
/// refused, so 280 − 3).
pub const MAX_FRAME_LEN: usize = 1 + 9 + 255 + 2 + 13;
const V1_HEADER: usize = 5;
const V2_HEADER: usize = 9;
const SIGNATURE_LEN: usize = 13;

/// The exact bytes of one CRC-valid MAVLink frame (v1 or v2, signed or not).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct RawFrame {
    buf: [u8; MAX_FRAME_LEN],
    len: u16,
}

impl std::fmt::Debug for RawFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawFrame")
            .field("version", &self.version())
            .field("sys", &self.system_id())
            .field("comp", &self.component_id())
            .field("seq", &self.sequence())
            .field("msgid", &self.message_id())
            .field("len", &self.len)
            .finish()
    }
}

/// Why `RawFrame::from_bytes` refused a buffer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("no MAVLink start marker (0xFD/0xFE) at the start, found {0:#04x}")]
    NoMarker(u8),
    #[error("frame is incomplete: {have} of {need} bytes")]
    Incomplete { have: usize, need: usize },
    #[error("frame length {need} does not match the {have} bytes given")]
    LengthMismatch { have: usize, need: usize },
    #[error("unsupported incompatibility flags {0:#04x}")]
    BadFlags(u8),
    #[error("message id {0} is not in the dialect")]
    UnknownId(u32),
    #[error("checksum mismatch for message id {0}")]
    Crc(u32),
}

/// What a candidate at the start of a buffer is.
enum Candidate {
    /// A complete frame of this length.
    Frame(usize),
    /// Not enough bytes yet for the header or the whole frame.
    Incomplete { need: Option<usize> },
    Rejected(FrameError),
}

/// Whether `id` is a message of the dialect (the generated `extra_crc` returns 0 for
/// unknown ids, which is also a legal CRC_EXTRA, so ask for a default message instead).
fn known_id(id: u32) -> bool {
    MavMessage::default_message_from_id(id).is_some()
}

/// Looks at the candidate frame starting at `b[0]` (which must be a marker).
fn examine(b: &[u8]) -> Candidate {
    let (header, id_of): (usize, fn(&[u8]) -> u32) = match b[0] {
        STX_V1 => (V1_HEADER, |b| b[5] as u32),
        STX_V2 => (V2_HEADER, |b| u32::from_le_bytes([b[7], b[8], b[9], 0])),
        other => return Candidate::Rejected(FrameError::NoMarker(other)),
    };
    if b.len() < 3 {
        return Candidate::Incomplete { need: None };
    }
    let mut signature = 0;
    if b[0] == STX_V2 {
        let flags = b[2];
        if flags & !IFLAG_SIGNED != 0 {
            return Candidate::Rejected(FrameError::BadFlags(flags));
        }
        if flags & IFLAG_SIGNED != 0 {
            signature = SIGNATURE_LEN;
        }
    }
    let payload = b[1] as usize;
    let crc_at = 1 + header + payload;
    let len = crc_at + 2 + signature;
    if b.len() < len {
        return Candidate::Incomplete { need: Some(len) };
    }
    let id = id_of(b);
    if !known_id(id) {
        return Candidate::Rejected(FrameError::UnknownId(id));
    }
    let expected = u16::from_le_bytes([b[crc_at], b[crc_at + 1]]);
    if calculate_crc(&b[1..crc_at], MavMessage::extra_crc(id)) != expected {
        return Candidate::Rejected(FrameError::Crc(id));
    }
    Candidate::Frame(len)
}

impl RawFrame {
    fn from_valid(bytes: &[u8]) -> RawFrame {
        let mut buf = [0u8; MAX_FRAME_LEN];
        buf[..bytes.len()].copy_from_slice(bytes);
        RawFrame { buf, len: bytes.len() as u16 }
    }

    /// Checks that `bytes` is exactly one complete, CRC-valid frame.
    pub fn from_bytes(bytes: &[u8]) -> Result<RawFrame, FrameError> {
        let first = *bytes.first().ok_or(FrameError::Incomplete { have: 0, need: 1 })?;
        if first != STX_V1 && first != STX_V2 {
            return Err(FrameError::NoMarker(first));
        }
        match examine(bytes) {
            Candidate::Frame(len) if len == bytes.len() => Ok(RawFrame::from_valid(bytes)),
            Candidate::Frame(len) => Err(FrameError::LengthMismatch { have: bytes.len(), need: len }),
            Candidate::Incomplete { need } => {
                Err(FrameError::Incomplete { have: bytes.len(), need: need.unwrap_or(3) })
            }
            Candidate::Rejected(e) => Err(e),
        }
    }

    /// Serialises `msg` as an unsigned MAVLink 2 frame with `header`.
    pub fn encode_v2(header: MavHeader, msg: &MavMessage) -> RawFrame {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(header, msg);
        RawFrame::from_v2_raw(&raw)
    }

    /// A frame the crate serialised (and possibly signed).
    pub fn from_v2_raw(raw: &MAVLinkV2MessageRaw) -> RawFrame {
        RawFrame::from_valid(raw.raw_bytes())
    }

    /// The frame exactly as on the wire.
    pub fn bytes(&self) -> &[u8] {
        &self.buf[..self.len as usize]
    }

    pub fn version(&self) -> MavlinkVersion {
        if self.buf[0] == STX_V2 {
            MavlinkVersion::V2
        } else {
            MavlinkVersion::V1
        }
    }

    fn is_v2(&self) -> bool {
        self.buf[0] == STX_V2
    }

    pub fn sequence(&self) -> u8 {
        if self.is_v2() { self.buf[4] } else { self.buf[2] }
    }

    pub fn system_id(&self) -> u8 {
        if self.is_v2() { self.buf[5] } else { self.buf[3] }
    }

    pub fn component_id(&self) -> u8 {
        if self.is_v2() { self.buf[6] } else { self.buf[4] }
    }

    pub fn message_id(&self) -> u32 {
        if self.is_v2() {
            u32::from_le_bytes([self.buf[7], self.buf[8], self.buf[9], 0])
        } else {
            self.buf[5] as u32
        }
    }

    /// The payload as sent (MAVLink 2 trims trailing zeros; `MavMessage::parse` restores them).
    pub fn payload(&self) -> &[u8] {
        let start = if self.is_v2() { 1 + V2_HEADER } else { 1 + V1_HEADER };
        &self.buf[start..start + self.buf[1] as usize]
    }

    pub fn is_signed(&self) -> bool {
        self.is_v2() && self.buf[2] & IFLAG_SIGNED != 0
    }

    pub fn header(&self) -> MavHeader {
        MavHeader {
            system_id: self.system_id() as u32,
            component_id: self.component_id(),
            sequence: self.sequence(),
        }
    }

    /// The crate's raw v2 type (for signature checks); `None` for a v1 frame.
    pub fn to_v2_raw(&self) -> Option<MAVLinkV2MessageRaw> {
        if !self.is_v2() {
            return None;
        }
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        buf[..self.len as usize].copy_from_slice(self.bytes());
        Some(MAVLinkV2MessageRaw::from_bytes_unparsed(buf))
    }

    /// The message, decoded with the ardupilotmega dialect.
    pub fn decode(&self) -> Result<MavMessage, ParserError> {
        MavMessage::parse(self.version(), self.message_id(), self.payload())
    }
}

/// What the parser threw away, and what it found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ParserStats {
    pub frames: u64,
    pub garbage_bytes: u64,
    pub crc_errors: u64,
    pub unknown_ids: u64,
    pub bad_flags: u64,
    pub truncated: u64,
}

/// Sans-IO MAVLink frame finder over a byte stream or a sequence of datagrams.
pub struct FrameParser {
    buf: Vec<u8>,
    start: usize,
    stats: ParserStats,
}

impl Default for FrameParser {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameParser {
    pub fn new() -> Self {
        Self { buf: Vec::with_capacity(4096), start: 0, stats: ParserStats::default() }
    }

    pub fn stats(&self) -> ParserStats {
        self.stats
    }

    /// Bytes buffered and not yet consumed.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.start
    }

    /// Throws away whatever is buffered (counted as garbage): the stream it came from has
    /// ended, and a new one does not continue its partial frame.
    pub fn reset(&mut self) {
        let n = self.pending();
        self.discard(n);
        self.buf.clear();
        self.start = 0;
    }

    /// Appends input.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > 4096 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    fn discard(&mut self, n: usize) {
        self.start += n;
        self.stats.garbage_bytes += n as u64;
    }

    /// The next valid frame, if the buffered input holds one. With `at_end`, the input is
    /// known to be complete (end of a datagram): an incomplete candidate is rejected and
    /// the search goes on, so the buffer is empty when this returns `None`.
    pub fn next_frame(&mut self, at_end: bool) -> Option<RawFrame> {
        loop {
            let rest = &self.buf[self.start..];
            let Some(at) = rest.iter().position(|&b| b == STX_V1 || b == STX_V2) else {
                let n = rest.len();
                self.discard(n);
                return None;
            };
            self.discard(at);
            let rest = &self.buf[self.start..];
            match examine(rest) {
                Candidate::Frame(len) => {
                    let frame = RawFrame::from_valid(&rest[..len]);
                    self.start += len;
                    self.stats.frames += 1;
                    return Some(frame);
                }
                Candidate::Incomplete { .. } if !at_end => return None,
                Candidate::Incomplete { .. } => self.stats.truncated += 1,
                Candidate::Rejected(FrameError::Crc(_)) => self.stats.crc_errors += 1,
                Candidate::Rejected(FrameError::UnknownId(_)) => self.stats.unknown_ids += 1,
                Candidate::Rejected(FrameError::BadFlags(_)) => self.stats.bad_flags += 1,
                Candidate::Rejected(_) => {}
            }
            // Rejected: drop the marker and look again from the next byte.
            self.discard(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;

    fn hb_frame(seq: u8) -> RawFrame {
        RawFrame::encode_v2(MavHeader { system_id: 1, component_id: 1, sequence: seq }, &messages::heartbeat())
    }

    fn v1_frame() -> Vec<u8> {
        let mut out = Vec::new();
        mavlink::write_v1_msg(
            &mut out,
            MavHeader { system_id: 3, component_id: 1, sequence: 9 },
            &messages::heartbeat(),
        )
        .unwrap();
        out
    }

    fn drain(p: &mut FrameParser, at_end: bool) -> Vec<RawFrame> {
        std::iter::from_fn(|| p.next_frame(at_end)).collect()
    }

    #[test]
    fn finds_frames_in_every_chunking_of_a_stream() {
        // GIVEN garbage, a v2 frame, a v1 frame, more garbage and a v2 frame
        let mut input = vec![0x00, 0x55, 0xAA];
        input.extend_from_slice(hb_frame(1).bytes());
        input.extend_from_slice(&v1_frame());
        input.extend_from_slice(&[0x11, 0x22]);
        input.extend_from_slice(hb_frame(2).bytes());
        for chunk in 1..=input.len() {
            let mut p = FrameParser::new();
            let mut got = Vec::new();
            for c in input.chunks(chunk) {
                p.push(c);
                got.extend(drain(&mut p, false));
            }
            // THEN all three frames come out intact, and exactly the 5 garbage bytes are counted
            assert_eq!(got.len(), 3, "chunk {chunk}");
            assert_eq!(got[0].bytes(), hb_frame(1).bytes());
            assert_eq!(got[1].version(), MavlinkVersion::V1);
            assert_eq!((got[1].system_id(), got[1].sequence()), (3, 9));
            assert_eq!(got[2].sequence(), 2);
            assert_eq!(p.stats().garbage_bytes, 5, "chunk {chunk}");
            assert_eq!(p.stats().frames, 3);
        }
    }

    #[test]
    fn crc_corruption_is_counted_and_the_next_frame_survives() {
        let mut bad = hb_frame(1).bytes().to_vec();
        bad[12] ^= 0x40; // a payload byte
        let mut p = FrameParser::new();
        p.push(&bad);
        p.push(hb_frame(2).bytes());
        let got = drain(&mut p, true);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].sequence(), 2);
        assert_eq!(p.stats().crc_errors, 1);
        assert_eq!(p.stats().garbage_bytes, bad.len() as u64);
    }

    #[test]
    fn truncated_datagram_does_not_swallow_what_follows() {
        let full = hb_frame(1);
        let mut p = FrameParser::new();
        p.push(&full.bytes()[..10]);
        assert!(p.next_frame(false).is_none(), "a stream waits for more");
        assert!(p.next_frame(true).is_none(), "a datagram ends here");
        assert_eq!(p.stats().truncated, 1);
        assert_eq!(p.pending(), 0);
        p.push(hb_frame(2).bytes());
        assert_eq!(p.next_frame(true).unwrap().sequence(), 2);
    }

    #[test]
    fn unknown_ids_and_bad_flags_are_counted() {
        let mut f = hb_frame(1).bytes().to_vec();
        f[7] = 0xFF; // msgid 0xFFFF..: not in the dialect
        f[8] = 0xFF;
        let mut p = FrameParser::new();
        p.push(&f);
        assert!(drain(&mut p, true).is_empty());
        assert_eq!(p.stats().unknown_ids, 1);
        let mut f = hb_frame(1).bytes().to_vec();
        f[2] = 0x02; // 32-bit sysid flag: refused
        p.push(&f);
        assert!(drain(&mut p, true).is_empty());
        assert_eq!(p.stats().bad_flags, 1);
    }

    #[test]
    fn valid_frames_survive_random_garbage() {
        // Deterministic pseudo-random garbage (with markers in it) between valid frames.
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut input = Vec::new();
        let mut sent = Vec::new();
        for k in 0..200u32 {
            for _ in 0..(next() % 40) {
                let b = next() as u8;
                input.push(if next() % 8 == 0 { STX_V2 } else { b });
            }
            let f = hb_frame(k as u8);
            input.extend_from_slice(f.bytes());
            sent.push(f);
        }
        let mut p = FrameParser::new();
        let mut got = Vec::new();
        for c in input.chunks(61) {
            p.push(c);
            got.extend(drain(&mut p, false));
        }
        got.extend(drain(&mut p, true));
        assert_eq!(got, sent);
        let s = p.stats();
        assert_eq!(s.frames, 200);
        let frame_bytes: usize = sent.iter().map(|f| f.bytes().len()).sum();
        assert_eq!(s.garbage_bytes as usize, input.len() - frame_bytes, "every other byte is counted as garbage");
    }

    #[test]
    fn from_bytes_checks_exactly_one_frame() {
        let f = hb_frame(4);
        assert_eq!(RawFrame::from_bytes(f.bytes()).unwrap(), f);
        assert!(matches!(RawFrame::from_bytes(&f.bytes()[..8]), Err(FrameError::Incomplete { .. })));
        let mut longer = f.bytes().to_vec();
        longer.push(0);
        assert!(matches!(RawFrame::from_bytes(&longer), Err(FrameError::LengthMismatch { .. })));
        assert!(matches!(RawFrame::from_bytes(&[0x00]), Err(FrameError::NoMarker(0))));
        let msg = f.decode().unwrap();
        assert!(matches!(msg, MavMessage::HEARTBEAT(_)));
    }
}
