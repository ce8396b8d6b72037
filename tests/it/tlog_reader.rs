//! The tlog decoder on a real bundled log: one byte at a time, in odd chunks
//! and through garbage, it gives the same records as a plain read.

use std::path::Path;

use magbridge::tlog::{Record, TlogDecoder, TlogReader};
use proptest::prelude::*;

fn bundled(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("sitl-logs")
            .join(name),
    )
    .unwrap()
}

fn decode_in_chunks(bytes: &[u8], chunk: impl Fn(usize) -> usize) -> (Vec<Record>, u64) {
    let mut d = TlogDecoder::new();
    let mut out = Vec::new();
    let (mut pos, mut i) = (0, 0);
    while pos < bytes.len() {
        let n = chunk(i).max(1).min(bytes.len() - pos);
        d.push(&bytes[pos..pos + n]);
        pos += n;
        i += 1;
        while let Some(r) = d.next_record() {
            out.push(r);
        }
    }
    d.finish();
    while let Some(r) = d.next_record() {
        out.push(r);
    }
    (out, d.stats().skipped_bytes)
}

#[test]
fn any_split_gives_the_same_records() {
    // v1 and v2 mixed in one file is covered by the unit tests; this is a real v1 flight.
    let bytes = bundled("codelever_copter_2013-10-13_1831.tlog");
    let whole: Vec<Record> = TlogReader::new(&bytes[..]).map(|r| r.unwrap()).collect();
    assert_eq!(whole.len(), 13382);
    let (one, _) = decode_in_chunks(&bytes, |_| 1);
    assert!(one == whole, "one byte at a time");
    let odd = [3, 7, 251, 1, 4096, 13];
    let (chunks, _) = decode_in_chunks(&bytes, |i| odd[i % odd.len()]);
    assert!(chunks == whole, "odd chunks");
}

#[test]
fn garbage_between_records_is_skipped_and_counted() {
    let bytes = bundled("car-loop_seed1.tlog");
    let whole: Vec<Record> = TlogReader::new(&bytes[..]).map(|r| r.unwrap()).collect();
    // Re-frame: stray bytes after every 100th record, zero padding at the end.
    let mut dirty = Vec::new();
    let mut stray = 0u64;
    for (i, r) in whole.iter().enumerate() {
        dirty.extend_from_slice(&r.time_usec.to_be_bytes());
        dirty.extend_from_slice(r.frame.as_bytes());
        if i % 100 == 99 {
            dirty.extend_from_slice(&[0xFD, 0x13, 0x00, 0xFE, 0x42]);
            stray += 5;
        }
    }
    dirty.extend(std::iter::repeat_n(0u8, 3896));
    let (got, skipped) = decode_in_chunks(&dirty, |i| 97 + i % 5);
    assert!(got == whole);
    assert_eq!(skipped, stray + 3896);
}

/// A reader that hands out its bytes in the given chunk sizes, in turn.
struct Chunked<'a> {
    bytes: &'a [u8],
    sizes: Vec<usize>,
    i: usize,
}

impl std::io::Read for Chunked<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.sizes[self.i % self.sizes.len()]
            .min(buf.len())
            .min(self.bytes.len());
        self.i += 1;
        buf[..n].copy_from_slice(&self.bytes[..n]);
        self.bytes = &self.bytes[n..];
        Ok(n)
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Any stretch of a real log, cut anywhere (mid-record too), read in any
    /// chunk sizes through `TlogReader` or pushed in any pieces into the
    /// decoder, gives the records a single read gives.
    #[test]
    fn any_split_of_a_real_log_gives_the_same_records(
        start in 0usize..400_000,
        len in 1usize..40_000,
        reads in prop::collection::vec(1usize..5000, 1..12),
        pushes in prop::collection::vec(1usize..700, 1..12),
    ) {
        let bytes = bundled("copter-survey_seed1.tlog");
        let start = start.min(bytes.len() - 1);
        let slice = &bytes[start..(start + len).min(bytes.len())];
        let whole: Vec<Record> = TlogReader::new(slice).map(|r| r.unwrap()).collect();
        let read: Vec<Record> = TlogReader::new(Chunked { bytes: slice, sizes: reads, i: 0 })
            .map(|r| r.unwrap())
            .collect();
        prop_assert!(read == whole);
        let (pushed, _) = decode_in_chunks(slice, |i| pushes[i % pushes.len()]);
        prop_assert!(pushed == whole);
    }
}
