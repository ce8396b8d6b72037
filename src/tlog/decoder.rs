//! Streaming tlog decoding with resynchronisation.
//!
//! [`TlogDecoder`] is sans-I/O: bytes go in with [`push`](TlogDecoder::push),
//! records come out of [`next_record`](TlogDecoder::next_record), and the same
//! input gives the same records and the same [`TlogStats`] however it is split
//! into pushes. [`TlogReader`] drives it from any [`Read`].
//!
//! See [`TlogDecoder`] for the resynchronisation rules and the memory bound.

use std::fs::File;
use std::io::{self, Read};
use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::Message;
use serde::Serialize;

use super::{Frame, IFLAG_SIGNED, MAX_FRAME_LEN, STX_V1, STX_V2};

/// Earliest plausible record time: 2000-01-01T00:00:00Z in UNIX microseconds.
pub const MIN_TIME_USEC: u64 = 946_684_800_000_000;
/// Latest plausible record time: 2100-01-01T00:00:00Z in UNIX microseconds.
pub const MAX_TIME_USEC: u64 = 4_102_444_800_000_000;
/// Largest record: timestamp plus the largest packet.
pub const MAX_RECORD_LEN: usize = TIME_LEN + MAX_FRAME_LEN;
/// Bytes [`TlogReader`] hands to the decoder per push.
pub const PUSH_LEN: usize = 4096;
/// Bytes [`TlogReader`] asks of the underlying reader per read.
pub const READ_LEN: usize = 64 * 1024;

const TIME_LEN: usize = 8;
const V1_HEADER_LEN: usize = 6;
const V2_HEADER_LEN: usize = 10;
const CRC_LEN: usize = 2;
const SIGNATURE_LEN: usize = 13;
/// Timestamp, STX, length and (v2) incompatibility flags: enough to tell
/// whether a record could start here.
const START_LEN: usize = TIME_LEN + 3;
/// Most the decoder keeps after draining: a record that is not complete yet
/// and the start of the one after it.
const RETAINED_MAX: usize = MAX_RECORD_LEN + START_LEN;
/// A drained buffer whose capacity is above this is shrunk back.
const SHRINK_ABOVE: usize = 4 * READ_LEN;

/// One tlog record: when the ground station logged it, and the packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// UNIX microseconds, as logged by the ground station.
    pub time_usec: u64,
    pub frame: Frame,
}

/// What the decoder has seen so far.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct TlogStats {
    /// Records delivered, including those with unknown message ids.
    pub records: u64,
    /// Input bytes not delivered in a record: garbage, padding, truncated
    /// records and records dropped for a CRC error.
    pub skipped_bytes: u64,
    /// Well-framed records dropped because their CRC did not match.
    pub crc_errors: u64,
    /// Records whose message id the dialect does not know (CRC unchecked).
    pub unknown_ids: u64,
    /// Records by version; `signed` counts the v2 records with a signature.
    pub v1: u64,
    pub v2: u64,
    pub signed: u64,
}

impl TlogStats {
    fn count(&mut self, packet: &[u8], known_id: bool) {
        self.records += 1;
        if !known_id {
            self.unknown_ids += 1;
        }
        if packet[0] == STX_V2 {
            self.v2 += 1;
            if packet[2] & IFLAG_SIGNED != 0 {
                self.signed += 1;
            }
        } else {
            self.v1 += 1;
        }
    }
}

/// Push-based tlog decoder.
///
/// # Resynchronisation
/// A record is accepted at position `p` when all of these hold:
/// 1. the 8-byte big-endian timestamp lies in [`MIN_TIME_USEC`]..=[`MAX_TIME_USEC`]
///    (years 2000 to 2100);
/// 2. a start marker follows ([`STX_V1`] or [`STX_V2`]), and for v2 no
///    incompatibility flag other than [`IFLAG_SIGNED`] is set;
/// 3. the packet its length byte announces (plus 13 signature bytes when signed)
///    is there;
/// 4. the X.25 CRC over the packet, seeded with the message's CRC_EXTRA, matches.
///
/// When 1–3 hold but 4 does not, the record is doubtful and the decision looks
/// at what follows it. If the bytes after it look like the start of a record
/// (1 and 2), or the input ends there, it is counted in
/// [`crc_errors`](TlogStats::crc_errors) and skipped whole; otherwise the byte
/// at `p` is garbage. Garbage advances one byte and counts one
/// [`skipped_bytes`](TlogStats::skipped_bytes), so a stray byte inside or
/// between records costs only the bytes around it.
///
/// A message id the dialect does not know has no CRC_EXTRA, so its CRC cannot
/// be checked. Such a packet is accepted as a record when what follows looks
/// like a record start (or the input ends), counted in
/// [`unknown_ids`](TlogStats::unknown_ids), and handed on: the caller's
/// [`Frame::parse`] fails on it, while a copier can pass it through unchanged.
///
/// At the end of input ([`finish`](TlogDecoder::finish)) a candidate that would
/// need more bytes is garbage, so the tail of a truncated record is skipped a
/// byte at a time and any complete record inside it is still found. Every input
/// byte ends up in exactly one record or in `skipped_bytes`.
///
/// # Memory
/// The decoder holds only input it has not decoded yet. After `next_record`
/// returns `None` that is at most one incomplete record plus the start of the
/// next (under 300 bytes), moved to the front of the buffer. What a single
/// `push` brings is held until it is drained, so the caller bounds memory by
/// the size of its pushes: [`TlogReader`] pushes [`PUSH_LEN`]-byte slices and
/// drains between them, so it never holds more than about 4.4 KB in the decoder
/// (plus its 64 KiB read buffer), whatever the size of the log. A buffer grown
/// by one huge push is released once it has been drained.
#[derive(Debug, Default)]
pub struct TlogDecoder {
    buf: Vec<u8>,
    /// Start of the undecoded bytes in `buf`.
    pos: usize,
    /// Set by `finish`: incomplete candidates are garbage from then on.
    finished: bool,
    stats: TlogStats,
}

impl TlogDecoder {
    pub fn new() -> Self {
        TlogDecoder {
            buf: Vec::with_capacity(PUSH_LEN + RETAINED_MAX),
            ..Self::default()
        }
    }

    /// Appends input. Drain with [`next_record`](Self::next_record) before
    /// pushing much more: the decoder holds what has not been decoded yet.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.pos == self.buf.len() {
            self.buf.clear();
            self.pos = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Marks the end of input. The records still buffered come out of
    /// `next_record` as before; what cannot be completed is then skipped, and
    /// the stats are final once `next_record` has returned `None`. Bytes pushed
    /// after this are decoded under the same end-of-input rule.
    pub fn finish(&mut self) {
        self.finished = true;
    }

    /// The next complete record, or `None` when more input is needed (or,
    /// after [`finish`](Self::finish), when the input is used up).
    #[inline]
    pub fn next_record(&mut self) -> Option<Record> {
        let len = self.scan()?;
        let bytes = &self.buf[self.pos - len..self.pos];
        let (time, packet) = bytes.split_at(TIME_LEN);
        let mut time_be = [0u8; TIME_LEN];
        time_be.copy_from_slice(time);
        Some(Record {
            time_usec: u64::from_be_bytes(time_be),
            frame: Frame::from_bytes_unchecked(packet),
        })
    }

    /// Advances past garbage and doubtful records to the next record, counts
    /// it and steps over it: the record is the `len` bytes before `pos`.
    /// `None`: more input needed.
    fn scan(&mut self) -> Option<usize> {
        loop {
            let rest = &self.buf[self.pos..];
            if rest.is_empty() {
                self.compact();
                return None;
            }
            match examine(rest, self.finished) {
                Verdict::NeedMore => {
                    self.compact();
                    return None;
                }
                Verdict::Garbage => {
                    self.pos += 1;
                    self.stats.skipped_bytes += 1;
                }
                Verdict::CrcError { len } => {
                    self.pos += len;
                    self.stats.crc_errors += 1;
                    self.stats.skipped_bytes += len as u64;
                }
                Verdict::Record { len, known_id } => {
                    self.stats.count(&rest[TIME_LEN..len], known_id);
                    self.pos += len;
                    return Some(len);
                }
            }
        }
    }

    pub fn stats(&self) -> TlogStats {
        self.stats.clone()
    }

    /// Input bytes held and not decoded yet.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// Moves the undecoded tail to the front, and gives back the memory of a
    /// huge push once it is drained.
    fn compact(&mut self) {
        if self.pos > 0 {
            self.buf.drain(..self.pos);
            self.pos = 0;
        }
        if self.buf.capacity() > SHRINK_ABOVE && self.buf.len() <= RETAINED_MAX {
            self.buf.shrink_to(PUSH_LEN + RETAINED_MAX);
        }
    }
}

/// What the bytes at the current position are.
#[derive(Debug, PartialEq, Eq)]
enum Verdict {
    /// Cannot decide before more input arrives.
    NeedMore,
    /// Not a record start: skip one byte.
    Garbage,
    /// A well-framed record with a bad CRC, followed by a record start: skip it.
    CrcError { len: usize },
    /// A record of `len` bytes (timestamp included).
    Record { len: usize, known_id: bool },
}

/// Whether a record could start at the beginning of `b`.
#[derive(Debug, PartialEq, Eq)]
enum Start {
    Yes,
    No,
    /// Consistent with a record start as far as `b` goes, but `b` is too short to tell.
    Partial,
}

fn need_more(at_end: bool) -> Verdict {
    if at_end {
        Verdict::Garbage
    } else {
        Verdict::NeedMore
    }
}

/// Applies the resynchronisation rules at the start of `b`, the undecoded
/// input. Looks at no more bytes than the rules need, which is what makes the
/// result independent of how the input was split.
fn examine(b: &[u8], at_end: bool) -> Verdict {
    match record_start(b) {
        Start::Yes => {}
        Start::No => return Verdict::Garbage,
        Start::Partial => return need_more(at_end),
    }
    let header_len = if b[TIME_LEN] == STX_V2 {
        V2_HEADER_LEN
    } else {
        V1_HEADER_LEN
    };
    if b.len() < TIME_LEN + header_len {
        return need_more(at_end);
    }
    let payload_len = b[TIME_LEN + 1] as usize;
    let signed = header_len == V2_HEADER_LEN && b[TIME_LEN + 2] & IFLAG_SIGNED != 0;
    let crc_at = header_len + payload_len;
    let frame_len = crc_at + CRC_LEN + if signed { SIGNATURE_LEN } else { 0 };
    let len = TIME_LEN + frame_len;
    let Some(packet) = b.get(TIME_LEN..len) else {
        return need_more(at_end);
    };
    let msg_id = if header_len == V2_HEADER_LEN {
        u32::from_le_bytes([packet[7], packet[8], packet[9], 0])
    } else {
        u32::from(packet[5])
    };
    let extra = MavMessage::extra_crc(msg_id);
    // The dialect answers 0 for ids it does not know, and one message really has 0.
    let known_id = extra != 0 || MavMessage::default_message_from_id(msg_id).is_some();
    if known_id {
        let stored = u16::from_le_bytes([packet[crc_at], packet[crc_at + 1]]);
        if mavlink::calculate_crc(&packet[1..crc_at], extra) == stored {
            return Verdict::Record {
                len,
                known_id: true,
            };
        }
    }
    match record_start(&b[len..]) {
        Start::No => Verdict::Garbage,
        Start::Partial if !at_end => Verdict::NeedMore,
        Start::Yes | Start::Partial => {
            if known_id {
                Verdict::CrcError { len }
            } else {
                Verdict::Record {
                    len,
                    known_id: false,
                }
            }
        }
    }
}

/// Rules 1 and 2: a plausible timestamp, a start marker, and for v2 no
/// incompatibility flag this decoder cannot handle.
fn record_start(b: &[u8]) -> Start {
    if let Some(time) = b.first_chunk::<TIME_LEN>() {
        if !(MIN_TIME_USEC..=MAX_TIME_USEC).contains(&u64::from_be_bytes(*time)) {
            return Start::No;
        }
    } else {
        // Big-endian: the bytes present bound the timestamp from both sides.
        let mut low = [0x00u8; TIME_LEN];
        let mut high = [0xFFu8; TIME_LEN];
        low[..b.len()].copy_from_slice(b);
        high[..b.len()].copy_from_slice(b);
        if u64::from_be_bytes(high) < MIN_TIME_USEC || u64::from_be_bytes(low) > MAX_TIME_USEC {
            return Start::No;
        }
        return Start::Partial;
    }
    match b.get(TIME_LEN) {
        None => Start::Partial,
        Some(&STX_V1) => Start::Yes,
        Some(&STX_V2) => match b.get(TIME_LEN + 2) {
            None => Start::Partial,
            Some(flags) if flags & !IFLAG_SIGNED != 0 => Start::No,
            Some(_) => Start::Yes,
        },
        Some(_) => Start::No,
    }
}

/// Failure to open a tlog file.
#[derive(Debug, thiserror::Error)]
#[error("cannot open tlog {}", .path.display())]
pub struct OpenError {
    pub path: PathBuf,
    #[source]
    pub source: io::Error,
}

/// Reads tlog records from any [`Read`], [`READ_LEN`] bytes at a time: a log
/// of any size is streamed, never loaded whole.
///
/// Reads interrupted by a signal are retried. Any other read error is
/// returned without losing decoder state: calling again continues with the
/// next read.
#[derive(Debug)]
pub struct TlogReader<R> {
    inner: R,
    decoder: TlogDecoder,
    chunk: Box<[u8]>,
    /// `chunk[chunk_pos..chunk_len]` has been read but not pushed yet.
    chunk_pos: usize,
    chunk_len: usize,
    eof: bool,
}

impl TlogReader<File> {
    /// Opens a tlog file.
    ///
    /// # Errors
    /// The file cannot be opened; the error names the path.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, OpenError> {
        let path = path.as_ref();
        File::open(path)
            .map(TlogReader::new)
            .map_err(|source| OpenError {
                path: path.to_path_buf(),
                source,
            })
    }
}

impl<R: Read> TlogReader<R> {
    /// The source being read.
    pub fn get_ref(&self) -> &R {
        &self.inner
    }

    pub fn new(inner: R) -> Self {
        TlogReader {
            inner,
            decoder: TlogDecoder::new(),
            chunk: vec![0u8; READ_LEN].into_boxed_slice(),
            chunk_pos: 0,
            chunk_len: 0,
            eof: false,
        }
    }

    /// The next record, or `None` at the end of the input.
    ///
    /// # Errors
    /// The underlying reader failed (other than with `Interrupted`).
    #[inline]
    pub fn next_record(&mut self) -> io::Result<Option<Record>> {
        loop {
            if let Some(record) = self.decoder.next_record() {
                return Ok(Some(record));
            }
            if self.chunk_pos < self.chunk_len {
                let end = self.chunk_len.min(self.chunk_pos + PUSH_LEN);
                self.decoder.push(&self.chunk[self.chunk_pos..end]);
                self.chunk_pos = end;
                continue;
            }
            if self.eof {
                return Ok(None);
            }
            match self.inner.read(&mut self.chunk) {
                Ok(0) => {
                    self.eof = true;
                    self.decoder.finish();
                }
                Ok(n) => {
                    self.chunk_pos = 0;
                    self.chunk_len = n;
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// What the decoder has seen so far; final once `next_record` returned `None`.
    pub fn stats(&self) -> TlogStats {
        self.decoder.stats()
    }
}

impl<R: Read> Iterator for TlogReader<R> {
    type Item = io::Result<Record>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_record().transpose()
    }
}

#[cfg(test)]
#[path = "decoder_tests.rs"]
mod tests;
