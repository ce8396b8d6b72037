//! Passes only whole, well-defined DataFlash records on to the crate's reader.
//!
//! `ardupilot_binlog::Reader` panics on a FMT record whose length is below
//! the 3-byte header (it subtracts 3 from it), and it gives up for good after
//! 256 bad headers in a row. Both can come from a corrupted or foreign file.
//! The guard frames the stream the same way the reader does (magic, type, the
//! length its FMT gave), drops what does not frame, and refuses FMT records
//! the reader could not decode with, so the reader only ever sees a clean log.

use std::cell::RefCell;
use std::io::{self, Read};
use std::rc::Rc;

/// Every DataFlash record starts with these two bytes.
pub const MAGIC: [u8; 2] = [0xA3, 0x95];
/// The FMT record's type, and its fixed length (header 3 + payload 86).
pub const FMT_TYPE: u8 = 0x80;
pub const FMT_LEN: usize = 89;
/// FMT's own format, the one the reader bootstraps with.
const FMT_FORMAT: &[u8] = b"BBnNZ";

/// How much input one refill asks for.
const READ_LEN: usize = 64 * 1024;

/// What the guard has seen, shared with whoever owns the reader that owns it.
#[derive(Debug, Default)]
pub struct GuardState {
    /// Input bytes read so far.
    pub bytes: u64,
    /// Whole records passed on (FMT included), and their bytes.
    pub records: u64,
    pub passed_bytes: u64,
    /// Input bytes not passed on: garbage, records of a type no FMT defined,
    /// refused FMT records, and a partial record at the end.
    pub skipped_bytes: u64,
    /// FMT records refused (a length, type or format the reader cannot use).
    pub bad_formats: u64,
    /// Bytes of a record cut short by the end of the input.
    pub truncated_bytes: u64,
    /// The read error that ended the input early, if any (the crate's
    /// reader would take it for the end of the file).
    pub error: Option<io::Error>,
}

impl GuardState {
    /// The counts, without the error (which cannot be copied).
    pub fn counts(&self) -> GuardState {
        GuardState {
            bytes: self.bytes,
            records: self.records,
            passed_bytes: self.passed_bytes,
            skipped_bytes: self.skipped_bytes,
            bad_formats: self.bad_formats,
            truncated_bytes: self.truncated_bytes,
            error: None,
        }
    }
}

/// Size in bytes of one DataFlash format character, `None` for a character
/// the reader does not know (its `field_size`).
fn field_len(c: u8) -> Option<usize> {
    Some(match c {
        b'b' | b'B' | b'M' => 1,
        b'h' | b'H' | b'c' | b'C' => 2,
        b'i' | b'I' | b'e' | b'E' | b'f' | b'L' | b'n' => 4,
        b'q' | b'Q' | b'd' => 8,
        b'N' => 16,
        b'a' | b'Z' => 64,
        _ => return None,
    })
}

/// The format string of an FMT payload (bytes 6..22, NUL-padded).
fn fmt_format(payload: &[u8]) -> &[u8] {
    let f = &payload[6..22];
    let end = f.iter().position(|&b| b == 0).unwrap_or(f.len());
    &f[..end]
}

/// The (type, length) an FMT record defines, when the reader can decode
/// records of that type with it: the length covers the header and every
/// field, every format character is known, and FMT itself is not redefined.
pub fn check_fmt(record: &[u8]) -> Option<(u8, u8)> {
    let payload = record.get(3..FMT_LEN)?;
    let (ty, len) = (payload[0], payload[1]);
    let format = fmt_format(payload);
    let fields: usize = format
        .iter()
        .map(|&c| field_len(c))
        .sum::<Option<usize>>()?;
    if usize::from(len) < 3 + fields {
        return None;
    }
    if ty == FMT_TYPE && !(usize::from(len) == FMT_LEN && format == FMT_FORMAT) {
        return None;
    }
    Some((ty, len))
}

/// A `Read` that yields only whole records of defined types.
pub struct Guard<R> {
    inner: R,
    /// Input not yet framed, from `start`.
    buf: Vec<u8>,
    start: usize,
    /// Framed records not yet read out, from `out_start`.
    out: Vec<u8>,
    out_start: usize,
    /// Record length per type; 0 until an FMT defines it.
    lens: [u8; 256],
    eof: bool,
    state: Rc<RefCell<GuardState>>,
}

impl<R: Read> Guard<R> {
    pub fn new(inner: R) -> (Self, Rc<RefCell<GuardState>>) {
        let state = Rc::new(RefCell::new(GuardState::default()));
        let mut lens = [0u8; 256];
        lens[usize::from(FMT_TYPE)] = FMT_LEN as u8;
        let g = Guard {
            inner,
            buf: Vec::new(),
            start: 0,
            out: Vec::new(),
            out_start: 0,
            lens,
            eof: false,
            state: Rc::clone(&state),
        };
        (g, state)
    }

    fn skip(&mut self, n: usize) {
        self.start += n;
        self.state.borrow_mut().skipped_bytes += n as u64;
    }

    /// Reads more input; false at the end (or on an error, kept in the state).
    fn refill(&mut self) -> bool {
        if self.eof {
            return false;
        }
        self.buf.drain(..self.start);
        self.start = 0;
        let old = self.buf.len();
        self.buf.resize(old + READ_LEN, 0);
        loop {
            match self.inner.read(&mut self.buf[old..]) {
                Ok(0) => {
                    self.buf.truncate(old);
                    self.eof = true;
                    return false;
                }
                Ok(n) => {
                    self.buf.truncate(old + n);
                    self.state.borrow_mut().bytes += n as u64;
                    return true;
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    self.buf.truncate(old);
                    self.eof = true;
                    self.state.borrow_mut().error = Some(e);
                    return false;
                }
            }
        }
    }

    /// Frames records into `out` until there is one, or the input ends.
    fn frame(&mut self) {
        while self.out_start >= self.out.len() {
            let avail = &self.buf[self.start..];
            let Some(at) = avail.windows(2).position(|w| w == MAGIC) else {
                // Keep a last 0xA3: it may start the next read's magic.
                let keep = usize::from(avail.last() == Some(&MAGIC[0]));
                self.skip(avail.len() - keep);
                if !self.refill() {
                    self.finish();
                    return;
                }
                continue;
            };
            self.skip(at);
            let avail = &self.buf[self.start..];
            let Some(&ty) = avail.get(2) else {
                if !self.refill() {
                    self.finish();
                    return;
                }
                continue;
            };
            let len = usize::from(self.lens[usize::from(ty)]);
            if len == 0 {
                self.skip(1);
                continue;
            }
            if avail.len() < len {
                if !self.refill() {
                    self.finish();
                    return;
                }
                continue;
            }
            let record = &avail[..len];
            if ty == FMT_TYPE {
                match check_fmt(record) {
                    Some((t, l)) => self.lens[usize::from(t)] = l,
                    None => {
                        self.state.borrow_mut().bad_formats += 1;
                        self.skip(1);
                        continue;
                    }
                }
            }
            self.out.clear();
            self.out_start = 0;
            self.out.extend_from_slice(record);
            self.start += len;
            let mut s = self.state.borrow_mut();
            s.records += 1;
            s.passed_bytes += len as u64;
        }
    }

    /// The end of the input: what is left is a partial record or garbage.
    fn finish(&mut self) {
        let rest = self.buf.len() - self.start;
        if rest > 0 {
            let partial = self.buf[self.start..].starts_with(&MAGIC);
            self.skip(rest);
            if partial {
                self.state.borrow_mut().truncated_bytes += rest as u64;
            }
        }
    }
}

impl<R: Read> Read for Guard<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.frame();
        let pending = &self.out[self.out_start..];
        let n = pending.len().min(buf.len());
        buf[..n].copy_from_slice(&pending[..n]);
        self.out_start += n;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fmt(ty: u8, len: u8, name: &str, format: &str, labels: &str) -> Vec<u8> {
        let mut r = vec![MAGIC[0], MAGIC[1], FMT_TYPE, ty, len];
        let mut p = [0u8; 84];
        p[..name.len()].copy_from_slice(name.as_bytes());
        p[4..4 + format.len()].copy_from_slice(format.as_bytes());
        p[20..20 + labels.len()].copy_from_slice(labels.as_bytes());
        r.extend_from_slice(&p);
        r
    }

    fn read_all(bytes: &[u8], chunk: usize) -> (Vec<u8>, GuardState) {
        let (mut g, state) = Guard::new(bytes);
        let mut out = Vec::new();
        let mut b = vec![0u8; chunk];
        loop {
            let n = g.read(&mut b).unwrap();
            if n == 0 {
                break;
            }
            out.extend_from_slice(&b[..n]);
        }
        let s = state.borrow().counts();
        (out, s)
    }

    #[test]
    fn given_a_clean_log_then_it_passes_unchanged_in_any_chunking() {
        let mut log = fmt(0x81, 11, "TST", "Q", "TimeUS");
        for t in 0..5u64 {
            log.extend_from_slice(&[MAGIC[0], MAGIC[1], 0x81]);
            log.extend_from_slice(&t.to_le_bytes());
        }
        for chunk in [1, 3, 7, 4096] {
            let (out, s) = read_all(&log, chunk);
            assert_eq!(out, log);
            assert_eq!((s.records, s.skipped_bytes), (6, 0));
        }
    }

    #[test]
    fn given_an_fmt_shorter_than_its_header_then_it_is_refused_and_its_records_dropped() {
        let mut log = fmt(0x81, 2, "BAD", "", "");
        log.extend_from_slice(&[MAGIC[0], MAGIC[1], 0x81, 0, 0]);
        let (out, s) = read_all(&log, 64);
        assert!(out.is_empty());
        assert_eq!(s.bad_formats, 1);
        assert_eq!(s.skipped_bytes, log.len() as u64);
    }

    #[test]
    fn given_formats_the_reader_cannot_use_then_check_fmt_refuses_them() {
        assert_eq!(
            check_fmt(&fmt(0x81, 11, "TST", "Q", "TimeUS")),
            Some((0x81, 11))
        );
        // Fields longer than the record.
        assert_eq!(check_fmt(&fmt(0x81, 10, "TST", "Q", "TimeUS")), None);
        // A character the reader does not know.
        assert_eq!(check_fmt(&fmt(0x81, 12, "TST", "Qx", "TimeUS,X")), None);
        // FMT redefined.
        assert_eq!(check_fmt(&fmt(FMT_TYPE, 20, "FMT", "Q", "T")), None);
        let own = "Type,Length,Name,Format,Labels";
        assert_eq!(
            check_fmt(&fmt(FMT_TYPE, 89, "FMT", "BBnNZ", own)),
            Some((FMT_TYPE, 89))
        );
    }

    #[test]
    fn given_a_record_cut_by_the_end_then_what_came_before_passes() {
        let mut log = fmt(0x81, 11, "TST", "Q", "TimeUS");
        log.extend_from_slice(&[MAGIC[0], MAGIC[1], 0x81]);
        log.extend_from_slice(&7u64.to_le_bytes());
        let whole = log.len();
        log.extend_from_slice(&[MAGIC[0], MAGIC[1], 0x81, 1, 2]);
        let (out, s) = read_all(&log, 5);
        assert_eq!(out, &log[..whole]);
        assert_eq!((s.truncated_bytes, s.skipped_bytes), (5, 5));
    }

    #[test]
    fn given_garbage_between_records_then_it_is_skipped_and_counted() {
        let mut log = fmt(0x81, 11, "TST", "Q", "TimeUS");
        log.extend_from_slice(&[0xA3, 0x00, 0xFF, 0xA3]);
        log.extend_from_slice(&[MAGIC[0], MAGIC[1], 0x81]);
        log.extend_from_slice(&9u64.to_le_bytes());
        let (out, s) = read_all(&log, 2);
        assert_eq!(s.records, 2);
        assert_eq!(s.skipped_bytes, 4);
        assert_eq!(out.len(), log.len() - 4);
    }
}
