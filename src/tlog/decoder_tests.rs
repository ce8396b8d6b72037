//! Tests of the decoder and the reader: any chunking, garbage, truncation,
//! CRC errors, the memory bound, and I/O errors.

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
    let crc = mavlink::calculate_crc(&bytes[1..crc_at], MavMessage::extra_crc(msg.message_id()));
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
