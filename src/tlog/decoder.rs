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
mod tests {
    use super::*;
    use crate::tlog::TlogWriter;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavModeFlag, MavSeverity, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA,
        RAW_IMU_DATA, STATUSTEXT_DATA,
    };
    use mavlink::{MavHeader, MavlinkVersion};
    use proptest::prelude::*;

    const T0: u64 = 1_700_000_000_000_000;

    fn header(sequence: u8) -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence,
        }
    }

    fn attitude(yaw: f32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 1000,
            roll: 0.1,
            pitch: -0.2,
            yaw,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.01,
        })
    }

    fn raw_imu(xmag: i16) -> MavMessage {
        MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: 5_000_000,
            xacc: 10,
            yacc: -20,
            zacc: -1000,
            xgyro: 1,
            ygyro: 2,
            zgyro: 3,
            xmag,
            ymag: -120,
            zmag: 400,
            id: 0,
            temperature: 0,
        })
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn statustext(text: &str) -> MavMessage {
        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity: MavSeverity::MAV_SEVERITY_INFO,
            text: text.into(),
            id: 0,
            chunk_seq: 0,
        })
    }

    /// A v2 packet with the signed flag and 13 signature bytes; the CRC covers
    /// the flag but not the signature.
    fn signed(msg: &MavMessage, sequence: u8) -> Frame {
        let plain = Frame::encode(MavlinkVersion::V2, header(sequence), msg);
        let mut bytes = plain.as_bytes().to_vec();
        bytes[2] |= IFLAG_SIGNED;
        let crc_at = bytes.len() - CRC_LEN;
        let crc =
            mavlink::calculate_crc(&bytes[1..crc_at], MavMessage::extra_crc(msg.message_id()));
        bytes[crc_at..].copy_from_slice(&crc.to_le_bytes());
        bytes.extend_from_slice(&[
            0x01, 0x10, 0x20, 0x30, 0x40, 0x50, 0x60, 0xA1, 0xB2, 0xC3, 0xD4, 0xE5, 0xF6,
        ]);
        Frame::from_bytes_unchecked(&bytes)
    }

    /// A v2 packet with a message id outside the dialect (its CRC is made up).
    fn unknown_id_frame() -> Frame {
        let mut bytes = vec![STX_V2, 3, 0, 0, 9, 1, 1, 0xEF, 0xCD, 0xAB, 1, 2, 3];
        bytes.extend_from_slice(&[0x12, 0x34]);
        Frame::from_bytes_unchecked(&bytes)
    }

    /// A stream mixing v1, v2 and a signed v2 packet, with the records it holds.
    fn sample_records() -> Vec<Record> {
        let mut frames = Vec::new();
        for i in 0..12u8 {
            let v = if i % 3 == 0 {
                MavlinkVersion::V1
            } else {
                MavlinkVersion::V2
            };
            frames.push(Frame::encode(v, header(i), &heartbeat()));
            frames.push(Frame::encode(v, header(i), &attitude(f32::from(i) * 0.3)));
            frames.push(Frame::encode(v, header(i), &raw_imu(i16::from(i) * 10)));
            if i == 5 {
                frames.push(signed(&statustext("signed one"), i));
            }
            if i == 7 {
                frames.push(Frame::encode(
                    v,
                    header(i),
                    &statustext("EKF3 IMU0 stopped aiding"),
                ));
            }
        }
        frames
            .into_iter()
            .enumerate()
            .map(|(i, frame)| Record {
                time_usec: T0 + 25_000 * i as u64,
                frame,
            })
            .collect()
    }

    fn to_bytes(records: &[Record]) -> Vec<u8> {
        let mut w = TlogWriter::new(Vec::new());
        for r in records {
            w.write_frame(r.time_usec, &r.frame).unwrap();
        }
        w.finish().unwrap()
    }

    fn record_len(r: &Record) -> usize {
        TIME_LEN + r.frame.as_bytes().len()
    }

    /// Decodes `bytes` pushed in chunks of the given sizes (cycled), draining
    /// after every push.
    fn decode_chunked(bytes: &[u8], sizes: &[usize]) -> (Vec<Record>, TlogStats) {
        let mut d = TlogDecoder::new();
        let mut out = Vec::new();
        let mut rest = bytes;
        let mut sizes = sizes.iter().copied().cycle();
        while !rest.is_empty() {
            let n = sizes.next().unwrap_or(rest.len()).clamp(1, rest.len());
            let (head, tail) = rest.split_at(n);
            d.push(head);
            rest = tail;
            while let Some(r) = d.next_record() {
                out.push(r);
            }
            assert!(d.buffered() <= RETAINED_MAX);
        }
        d.finish();
        while let Some(r) = d.next_record() {
            out.push(r);
        }
        assert_eq!(d.buffered(), 0);
        (out, d.stats())
    }

    fn decode_all(bytes: &[u8]) -> (Vec<Record>, TlogStats) {
        decode_chunked(bytes, &[bytes.len().max(1)])
    }

    /// Every input byte is in a record or counted as skipped.
    fn assert_accounted(bytes: &[u8], records: &[Record], stats: &TlogStats) {
        let in_records: usize = records.iter().map(record_len).sum();
        assert_eq!(in_records as u64 + stats.skipped_bytes, bytes.len() as u64);
        assert_eq!(stats.records, records.len() as u64);
    }

    #[test]
    fn clean_stream_gives_every_record_and_counts_versions() {
        let expected = sample_records();
        let bytes = to_bytes(&expected);
        let (records, stats) = decode_all(&bytes);
        assert_eq!(records, expected);
        let v1 = expected
            .iter()
            .filter(|r| r.frame.version() == MavlinkVersion::V1)
            .count() as u64;
        assert_eq!(
            stats,
            TlogStats {
                records: expected.len() as u64,
                v1,
                v2: expected.len() as u64 - v1,
                signed: 1,
                ..TlogStats::default()
            }
        );
        assert!(records.iter().all(|r| r.frame.parse().is_ok()));
        assert!(records.iter().any(|r| r.frame.is_signed()));
    }

    #[test]
    fn any_chunking_gives_the_same_records() {
        let bytes = to_bytes(&sample_records());
        let whole = decode_all(&bytes);
        for sizes in [&[1][..], &[2], &[3], &[7], &[251], &[3, 7, 251, 1, 64]] {
            assert_eq!(decode_chunked(&bytes, sizes), whole, "chunks {sizes:?}");
        }
    }

    #[test]
    fn garbage_between_records_is_skipped_and_counted() {
        let expected = sample_records();
        let junk: [&[u8]; 5] = [
            b"hello",
            &[STX_V1, STX_V2, STX_V1],
            &[0; 40],
            // A plausible timestamp and a start marker, then nonsense.
            &[
                0x00, 0x06, 0x0A, 0x0B, 0x0C, 0x0D, 0x0E, 0x0F, STX_V1, 200, 1, 2,
            ],
            &[0xFF; 3],
        ];
        let mut bytes = Vec::new();
        let mut junk_len = 0;
        for (i, r) in expected.iter().enumerate() {
            let j = junk[i % junk.len()];
            bytes.extend_from_slice(j);
            junk_len += j.len();
            bytes.extend_from_slice(&to_bytes(std::slice::from_ref(r)));
        }
        for sizes in [&[bytes.len()][..], &[1], &[7, 3]] {
            let (records, stats) = decode_chunked(&bytes, sizes);
            assert_eq!(records, expected);
            assert_eq!(stats.skipped_bytes, junk_len as u64);
            assert_eq!(stats.crc_errors, 0);
            assert_accounted(&bytes, &records, &stats);
        }
    }

    #[test]
    fn zero_padding_at_the_end_is_skipped() {
        let expected = sample_records();
        let mut bytes = to_bytes(&expected);
        bytes.extend_from_slice(&[0u8; 3896]);
        let (records, stats) = decode_all(&bytes);
        assert_eq!(records, expected);
        assert_eq!(stats.skipped_bytes, 3896);
        assert_eq!(stats.crc_errors, 0);
    }

    #[test]
    fn truncated_last_record_is_skipped() {
        let expected = sample_records();
        let bytes = to_bytes(&expected);
        let last = expected.last().map(record_len).unwrap_or(0);
        for cut in [1, 2, 3, last / 2, last - 9, last - 1] {
            let truncated = &bytes[..bytes.len() - cut];
            let (records, stats) = decode_chunked(truncated, &[5]);
            assert_eq!(records, expected[..expected.len() - 1], "cut {cut}");
            assert_eq!(stats.skipped_bytes, (last - cut) as u64, "cut {cut}");
        }
    }

    #[test]
    fn corrupted_crc_drops_that_record_only() {
        let expected = sample_records();
        let mut bytes = to_bytes(&expected);
        let bad = 10;
        let start: usize = expected[..bad].iter().map(record_len).sum();
        // A payload byte: the framing still holds, the CRC does not.
        bytes[start + TIME_LEN + V2_HEADER_LEN + 1] ^= 0x55;
        for sizes in [&[bytes.len()][..], &[1], &[251]] {
            let (records, stats) = decode_chunked(&bytes, sizes);
            let mut survivors = expected.clone();
            survivors.remove(bad);
            assert_eq!(records, survivors);
            assert_eq!(stats.crc_errors, 1);
            assert_eq!(stats.skipped_bytes, record_len(&expected[bad]) as u64);
        }
    }

    #[test]
    fn crc_error_in_the_last_record_is_counted() {
        let expected = sample_records();
        let mut bytes = to_bytes(&expected);
        let n = bytes.len();
        bytes[n - 1] ^= 0x01;
        let (records, stats) = decode_all(&bytes);
        assert_eq!(records, expected[..expected.len() - 1]);
        assert_eq!(stats.crc_errors, 1);
    }

    #[test]
    fn stray_byte_inside_a_record_loses_only_that_record() {
        let expected = sample_records();
        let mut bytes = to_bytes(&expected);
        let hit = 4;
        let start: usize = expected[..hit].iter().map(record_len).sum();
        bytes.insert(start + TIME_LEN + 3, 0xAA);
        let (records, stats) = decode_all(&bytes);
        let mut survivors = expected.clone();
        survivors.remove(hit);
        assert_eq!(records, survivors);
        assert_accounted(&bytes, &records, &stats);
    }

    #[test]
    fn random_bytes_give_no_records_and_no_panic() {
        // xorshift64*: deterministic noise without a dependency.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let bytes: Vec<u8> = (0..1 << 20)
            .map(|_| {
                state ^= state >> 12;
                state ^= state << 25;
                state ^= state >> 27;
                (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 56) as u8
            })
            .collect();
        let (records, stats) = decode_chunked(&bytes, &[4096, 1, 333]);
        assert!(records.is_empty());
        assert_eq!(stats.skipped_bytes, bytes.len() as u64);
    }

    #[test]
    fn unknown_id_is_a_record_only_when_the_next_one_aligns() {
        let good = sample_records();
        let unknown = Record {
            time_usec: T0 - 1,
            frame: unknown_id_frame(),
        };
        let mut with_next = vec![good[0], unknown];
        with_next.extend_from_slice(&good[1..3]);
        let (records, stats) = decode_all(&to_bytes(&with_next));
        assert_eq!(records, with_next);
        assert_eq!(stats.unknown_ids, 1);
        assert!(records[1].frame.parse().is_err());

        // At the very end there is nothing to contradict it.
        let (records, stats) = decode_all(&to_bytes(&[good[0], unknown]));
        assert_eq!(records.len(), 2);
        assert_eq!(stats.unknown_ids, 1);

        // Followed by garbage it is garbage itself.
        let mut bytes = to_bytes(&[good[0], unknown]);
        bytes.extend_from_slice(b"garbage!!");
        bytes.extend_from_slice(&to_bytes(&good[1..2]));
        let (records, stats) = decode_all(&bytes);
        assert_eq!(records, vec![good[0], good[1]]);
        assert_eq!(stats.unknown_ids, 0);
    }

    #[test]
    fn v2_with_unsupported_incompat_flags_is_garbage() {
        let good = sample_records();
        let mut frame = Frame::encode(MavlinkVersion::V2, header(0), &heartbeat())
            .as_bytes()
            .to_vec();
        frame[2] = 0x02;
        let bad = Record {
            time_usec: T0,
            frame: Frame::from_bytes_unchecked(&frame),
        };
        let bytes = to_bytes(&[good[0], bad, good[1]]);
        let (records, stats) = decode_all(&bytes);
        assert_eq!(records, vec![good[0], good[1]]);
        assert_eq!(stats.skipped_bytes, record_len(&bad) as u64);
    }

    #[test]
    fn partial_timestamp_bounds() {
        assert_eq!(record_start(&[]), Start::Partial);
        assert_eq!(record_start(&[0x00, 0x06]), Start::Partial);
        assert_eq!(record_start(&[0x00, 0x00]), Start::No);
        assert_eq!(record_start(&[0x01]), Start::No);
        assert_eq!(record_start(&T0.to_be_bytes()), Start::Partial);
        let mut v2 = T0.to_be_bytes().to_vec();
        v2.extend_from_slice(&[STX_V2, 9]);
        assert_eq!(record_start(&v2), Start::Partial);
        v2.push(IFLAG_SIGNED);
        assert_eq!(record_start(&v2), Start::Yes);
    }

    #[test]
    fn many_records_stream_through_a_small_buffer() {
        // Exercises the fast path on a stream well beyond one read buffer; the
        // speed itself is measured by the replay bench, not here.
        let one = sample_records();
        let mut expected = Vec::new();
        for k in 0..600u64 {
            expected.extend(one.iter().map(|r| Record {
                time_usec: r.time_usec + k * 1_000_000,
                frame: r.frame,
            }));
        }
        let bytes = to_bytes(&expected);
        assert!(bytes.len() > 8 * READ_LEN);
        let mut reader = TlogReader::new(bytes.as_slice());
        let mut n = 0;
        while let Some(r) = reader.next_record().unwrap() {
            assert_eq!(r, expected[n]);
            n += 1;
            assert!(reader.decoder.buf.capacity() <= PUSH_LEN + RETAINED_MAX);
        }
        assert_eq!(n, expected.len());
        assert_eq!(reader.stats().records, expected.len() as u64);
    }

    #[test]
    fn huge_push_is_released_after_draining() {
        let one = sample_records();
        let bytes = to_bytes(&one).repeat(1000);
        let mut d = TlogDecoder::new();
        d.push(&bytes);
        let mut n = 0;
        while d.next_record().is_some() {
            n += 1;
        }
        assert_eq!(n, one.len() * 1000);
        assert!(bytes.len() > SHRINK_ABOVE);
        assert!(d.buf.capacity() <= SHRINK_ABOVE);
    }

    /// Hands out a few bytes per call and an `Interrupted` error in between.
    struct Stuttering<'a> {
        data: &'a [u8],
        calls: usize,
    }

    impl Read for Stuttering<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            self.calls += 1;
            if self.calls.is_multiple_of(3) {
                return Err(io::Error::from(io::ErrorKind::Interrupted));
            }
            let n = buf.len().min(self.data.len()).min(1 + self.calls % 17);
            buf[..n].copy_from_slice(&self.data[..n]);
            self.data = &self.data[n..];
            Ok(n)
        }
    }

    #[test]
    fn reader_survives_short_and_interrupted_reads() {
        let expected = sample_records();
        let bytes = to_bytes(&expected);
        let reader = TlogReader::new(Stuttering {
            data: &bytes,
            calls: 0,
        });
        let records: Vec<Record> = reader.collect::<io::Result<_>>().unwrap();
        assert_eq!(records, expected);
    }

    /// Fails once in the middle of the stream, then goes on.
    struct FailsOnce<'a> {
        data: &'a [u8],
        failed: bool,
    }

    impl Read for FailsOnce<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            if !self.failed && self.data.len() < 300 {
                self.failed = true;
                return Err(io::Error::other("cable pulled"));
            }
            let n = buf.len().min(self.data.len()).min(100);
            buf[..n].copy_from_slice(&self.data[..n]);
            self.data = &self.data[n..];
            Ok(n)
        }
    }

    #[test]
    fn read_error_is_returned_and_loses_no_record() {
        let expected = sample_records();
        let bytes = to_bytes(&expected);
        let mut reader = TlogReader::new(FailsOnce {
            data: &bytes,
            failed: false,
        });
        let mut records = Vec::new();
        let mut errors = 0;
        loop {
            match reader.next_record() {
                Ok(Some(r)) => records.push(r),
                Ok(None) => break,
                Err(_) => errors += 1,
            }
        }
        assert_eq!(errors, 1);
        assert_eq!(records, expected);
    }

    #[test]
    fn open_names_the_missing_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("missing.tlog");
        let err = TlogReader::open(&path).unwrap_err();
        assert_eq!(err.path, path);
        assert_eq!(err.source.kind(), io::ErrorKind::NotFound);
        assert!(err.to_string().contains("missing.tlog"));
    }

    #[test]
    fn open_reads_a_file() {
        let expected = sample_records();
        let mut file = tempfile::NamedTempFile::new().unwrap();
        std::io::Write::write_all(&mut file, &to_bytes(&expected)).unwrap();
        let records: Vec<Record> = TlogReader::open(file.path())
            .unwrap()
            .collect::<io::Result<_>>()
            .unwrap();
        assert_eq!(records, expected);
    }

    /// One message of a few kinds, in either version, possibly signed.
    fn arb_record() -> impl Strategy<Value = Record> {
        (
            0u8..4,
            any::<bool>(),
            any::<i16>(),
            any::<u8>(),
            0u64..1_000_000_000,
        )
            .prop_map(|(kind, v1, value, seq, dt)| {
                let msg = match kind {
                    0 => heartbeat(),
                    1 => attitude(f32::from(value) / 1000.0),
                    2 => raw_imu(value),
                    _ => statustext("prop"),
                };
                let frame = if kind == 3 && v1 {
                    signed(&msg, seq)
                } else if v1 {
                    Frame::encode(MavlinkVersion::V1, header(seq), &msg)
                } else {
                    Frame::encode(MavlinkVersion::V2, header(seq), &msg)
                };
                Record {
                    time_usec: T0 + dt,
                    frame,
                }
            })
    }

    proptest! {
        #[test]
        fn prop_any_split_of_a_valid_stream_gives_its_records(
            expected in prop::collection::vec(arb_record(), 0..40),
            sizes in prop::collection::vec(1usize..300, 1..20),
        ) {
            let bytes = to_bytes(&expected);
            let (records, stats) = decode_chunked(&bytes, &sizes);
            prop_assert_eq!(&records, &expected);
            prop_assert_eq!(stats.skipped_bytes, 0);
        }

        #[test]
        fn prop_damaged_stream_decodes_the_same_however_split(
            records in prop::collection::vec(arb_record(), 1..30),
            damage in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..3), 0..10),
            sizes in prop::collection::vec(1usize..300, 1..20),
        ) {
            let mut bytes = to_bytes(&records);
            for (at, byte, how) in damage {
                let i = at.index(bytes.len() + 1);
                match how {
                    0 => bytes.insert(i, byte),
                    1 if i < bytes.len() => bytes[i] ^= byte,
                    _ if i < bytes.len() => { bytes.remove(i); }
                    _ => {}
                }
            }
            let whole = decode_all(&bytes);
            assert_accounted(&bytes, &whole.0, &whole.1);
            prop_assert_eq!(decode_chunked(&bytes, &sizes), whole);
        }

        #[test]
        fn prop_arbitrary_bytes_never_panic(
            bytes in prop::collection::vec(any::<u8>(), 0..2048),
            sizes in prop::collection::vec(1usize..64, 1..8),
        ) {
            let (records, stats) = decode_chunked(&bytes, &sizes);
            assert_accounted(&bytes, &records, &stats);
        }
    }
}
