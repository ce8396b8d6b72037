//! Synthetic compass errors: copies a tlog with every magnetometer vector
//! distorted by hard and soft iron and the battery current,
//! m' = S·m + h + c·I (body frame, milligauss; `I` the latest SYS_STATUS
//! current, 0 before one or when it is unknown).
//!
//! Simulator logs have a near-perfect magnetometer; distorting them gives a
//! compensator something to learn while SIMSTATE still holds the truth.
//!
//! What is copied how:
//! - RAW_IMU, SCALED_IMU2, SCALED_IMU3 (`xmag`..`zmag`, i16 mG): the result is
//!   rounded (half away from zero) and saturated to i16. HIGHRES_IMU (f32
//!   gauss): `h` is converted to gauss.
//! - An all-zero vector means "no compass" and is left alone, as is a
//!   HIGHRES_IMU vector with a non-finite component.
//! - A record whose vector changes is re-encoded ([`Frame::encode`]) with the
//!   same timestamp, version, sequence, system and component id. Re-encoding
//!   writes no signature (the old one would be invalid) and zero compat flags,
//!   and a v1 packet keeps only the v1 fields (as v1 senders send them).
//! - Every other record, including a magnetometer record whose vector does
//!   not change, is copied byte for byte.
//! - Only records are written: garbage, padding and records dropped by the
//!   decoder (see [`crate::tlog`]) are not copied, and are counted in
//!   [`DistortStats::input`].

use std::io::{self, BufWriter, Read, Write};

use mavlink::dialects::ardupilotmega::{
    MavMessage, HIGHRES_IMU_DATA, RAW_IMU_DATA, SCALED_IMU2_DATA, SCALED_IMU3_DATA, SYS_STATUS_DATA,
};
use mavlink::MessageData;
use serde::Serialize;

use crate::tlog::{Frame, TlogReader, TlogStats, TlogWriter};

/// Milligauss per gauss.
const MGAUSS_PER_GAUSS: f64 = 1000.0;

/// What [`distort`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct DistortStats {
    /// Records written: every record the decoder delivered.
    pub records: u64,
    /// Magnetometer records whose vector changed and that were re-encoded.
    pub modified: u64,
    /// Modified records that were signed in the input and are unsigned now.
    pub signatures_dropped: u64,
    /// All-zero ("no compass") vectors, left as they were.
    pub no_compass: u64,
    /// Magnetometer records whose payload did not parse, copied unchanged.
    pub unparsed: u64,
    /// The decoder's view of the input: bytes skipped, CRC errors, versions.
    pub input: TlogStats,
}

/// Why [`distort`] stopped.
#[derive(Debug, thiserror::Error)]
pub enum DistortError {
    #[error("reading the input tlog")]
    Read(#[source] io::Error),
    #[error("writing the output tlog")]
    Write(#[source] io::Error),
    /// The transform itself is unusable; `name` says which entry.
    #[error("{name} = {value}: must be a finite number")]
    NonFinite { name: String, value: f64 },
}

/// Copies the tlog `input` to `output`, applying m' = `soft`·m + `hard_mgauss`
/// to every magnetometer vector; see the [module documentation](self) for
/// what is copied how.
///
/// # Errors
/// Reading or writing failed, or an entry of `hard_mgauss` or `soft` is not
/// finite. Nothing in the input's content is an error.
pub fn distort<R: Read, W: Write>(
    input: R,
    output: W,
    hard_mgauss: [f64; 3],
    soft: [[f64; 3]; 3],
) -> Result<DistortStats, DistortError> {
    distort_with_current(input, output, hard_mgauss, soft, [0.0; 3])
}

/// [`distort`] with a current term `c` (mG per ampere of SYS_STATUS's
/// `current_battery`).
///
/// # Errors
/// As [`distort`]; a non-finite `c` too.
pub fn distort_with_current<R: Read, W: Write>(
    input: R,
    output: W,
    hard_mgauss: [f64; 3],
    soft: [[f64; 3]; 3],
    current_mgauss_per_a: [f64; 3],
) -> Result<DistortStats, DistortError> {
    for (i, &value) in current_mgauss_per_a.iter().enumerate() {
        if !value.is_finite() {
            return Err(DistortError::NonFinite {
                name: format!("current term[{i}]"),
                value,
            });
        }
    }
    let mut iron = Iron::new(hard_mgauss, soft)?;
    let base_hard = iron.hard_mgauss;
    let mut reader = TlogReader::new(input);
    let mut writer = TlogWriter::new(BufWriter::with_capacity(64 * 1024, output));
    let mut stats = DistortStats::default();
    while let Some(record) = reader.next_record().map_err(DistortError::Read)? {
        if record.frame.msg_id() == SYS_STATUS_DATA::ID {
            if let Ok(MavMessage::SYS_STATUS(st)) = record.frame.parse() {
                // −1: the autopilot does not measure it.
                let amps = if st.current_battery >= 0 {
                    f64::from(st.current_battery) / 100.0
                } else {
                    0.0
                };
                iron.hard_mgauss = [0, 1, 2].map(|i| base_hard[i] + current_mgauss_per_a[i] * amps);
            }
        }
        let frame = match iron.apply_to_frame(&record.frame, &mut stats) {
            Some(modified) => {
                stats.modified += 1;
                if record.frame.is_signed() {
                    stats.signatures_dropped += 1;
                }
                modified
            }
            None => record.frame,
        };
        writer
            .write_frame(record.time_usec, &frame)
            .map_err(DistortError::Write)?;
        stats.records += 1;
    }
    writer.finish().map_err(DistortError::Write)?;
    stats.input = reader.stats();
    Ok(stats)
}

/// The transform, checked finite.
struct Iron {
    hard_mgauss: [f64; 3],
    soft: [[f64; 3]; 3],
}

/// What happened to one vector.
enum Vector<T> {
    NoCompass,
    Unchanged,
    Changed(T),
}

impl Iron {
    fn new(hard_mgauss: [f64; 3], soft: [[f64; 3]; 3]) -> Result<Self, DistortError> {
        for (i, &value) in hard_mgauss.iter().enumerate() {
            if !value.is_finite() {
                return Err(DistortError::NonFinite {
                    name: format!("hard-iron offset[{i}]"),
                    value,
                });
            }
        }
        for (r, row) in soft.iter().enumerate() {
            for (c, &value) in row.iter().enumerate() {
                if !value.is_finite() {
                    return Err(DistortError::NonFinite {
                        name: format!("soft-iron matrix[{r}][{c}]"),
                        value,
                    });
                }
            }
        }
        Ok(Iron { hard_mgauss, soft })
    }

    /// S·m + h.
    fn apply(&self, m: [f64; 3], h: [f64; 3]) -> [f64; 3] {
        let s = &self.soft;
        [0, 1, 2].map(|r| s[r][0] * m[0] + s[r][1] * m[1] + s[r][2] * m[2] + h[r])
    }

    fn mgauss_i16(&self, m: [i16; 3]) -> Vector<[i16; 3]> {
        if m == [0; 3] {
            return Vector::NoCompass;
        }
        // `as` saturates at the i16 range, which is what a saturating sensor does.
        let out = self
            .apply(m.map(f64::from), self.hard_mgauss)
            .map(|v| v.round() as i16);
        if out == m {
            Vector::Unchanged
        } else {
            Vector::Changed(out)
        }
    }

    fn gauss_f32(&self, m: [f32; 3]) -> Vector<[f32; 3]> {
        if m == [0.0; 3] {
            return Vector::NoCompass;
        }
        if !m.iter().all(|v| v.is_finite()) {
            return Vector::Unchanged;
        }
        let h = self.hard_mgauss.map(|v| v / MGAUSS_PER_GAUSS);
        let out = self.apply(m.map(f64::from), h).map(|v| v as f32);
        if out.map(f32::to_bits) == m.map(f32::to_bits) {
            Vector::Unchanged
        } else {
            Vector::Changed(out)
        }
    }

    /// The re-encoded frame when its magnetometer vector changes, else `None`.
    fn apply_to_frame(&self, frame: &Frame, stats: &mut DistortStats) -> Option<Frame> {
        let id = frame.msg_id();
        if ![
            RAW_IMU_DATA::ID,
            SCALED_IMU2_DATA::ID,
            SCALED_IMU3_DATA::ID,
            HIGHRES_IMU_DATA::ID,
        ]
        .contains(&id)
        {
            return None;
        }
        let Ok(mut msg) = frame.parse() else {
            stats.unparsed += 1;
            return None;
        };
        let outcome = match &mut msg {
            MavMessage::RAW_IMU(d) => self.set_i16(&mut d.xmag, &mut d.ymag, &mut d.zmag),
            MavMessage::SCALED_IMU2(d) => self.set_i16(&mut d.xmag, &mut d.ymag, &mut d.zmag),
            MavMessage::SCALED_IMU3(d) => self.set_i16(&mut d.xmag, &mut d.ymag, &mut d.zmag),
            MavMessage::HIGHRES_IMU(d) => self.set_f32(&mut d.xmag, &mut d.ymag, &mut d.zmag),
            _ => Vector::Unchanged,
        };
        match outcome {
            Vector::NoCompass => {
                stats.no_compass += 1;
                None
            }
            Vector::Unchanged => None,
            Vector::Changed(()) => Some(Frame::encode(frame.version(), frame.header(), &msg)),
        }
    }

    fn set_i16(&self, x: &mut i16, y: &mut i16, z: &mut i16) -> Vector<()> {
        match self.mgauss_i16([*x, *y, *z]) {
            Vector::Changed([nx, ny, nz]) => {
                (*x, *y, *z) = (nx, ny, nz);
                Vector::Changed(())
            }
            Vector::NoCompass => Vector::NoCompass,
            Vector::Unchanged => Vector::Unchanged,
        }
    }

    fn set_f32(&self, x: &mut f32, y: &mut f32, z: &mut f32) -> Vector<()> {
        match self.gauss_f32([*x, *y, *z]) {
            Vector::Changed([nx, ny, nz]) => {
                (*x, *y, *z) = (nx, ny, nz);
                Vector::Changed(())
            }
            Vector::NoCompass => Vector::NoCompass,
            Vector::Unchanged => Vector::Unchanged,
        }
    }
}

const HARD_FORMAT: &str = "3 numbers X,Y,Z in milligauss, e.g. \"120,-40,35\"";
const SOFT_FORMAT: &str =
    "3 rows of 3 numbers, a,b,c;d,e,f;g,h,i (rows split by ';'), e.g. \"1,0,0;0,1,0;0,0,1\"";

/// Parses a hard-iron offset `"X,Y,Z"` (milligauss). Spaces around the
/// numbers are allowed.
///
/// # Errors
/// Not three comma-separated finite numbers; the message quotes the input.
pub fn parse_hard(s: &str) -> Result<[f64; 3], String> {
    parse_three(s).map_err(|why| format!("\"{s}\": {why}; expected {HARD_FORMAT}"))
}

/// Parses a soft-iron matrix `"a,b,c;d,e,f;g,h,i"` (rows split by `;`).
/// Spaces around the numbers are allowed.
///
/// # Errors
/// Not three rows of three comma-separated finite numbers; the message
/// quotes the input and names the row.
pub fn parse_soft(s: &str) -> Result<[[f64; 3]; 3], String> {
    let fail = |why: String| format!("\"{s}\": {why}; expected {SOFT_FORMAT}");
    let rows: Vec<&str> = s.split(';').collect();
    if rows.len() != 3 {
        return Err(fail(format!("got {} rows", rows.len())));
    }
    let mut m = [[0.0; 3]; 3];
    for (i, (row, text)) in m.iter_mut().zip(&rows).enumerate() {
        *row = parse_three(text)
            .map_err(|why| fail(format!("row {} \"{}\": {why}", i + 1, text.trim())))?;
    }
    Ok(m)
}

/// Three comma-separated finite numbers.
fn parse_three(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!("got {} numbers", parts.len()));
    }
    let mut out = [0.0; 3];
    for (i, (v, text)) in out.iter_mut().zip(&parts).enumerate() {
        *v = match text.parse::<f64>() {
            Ok(v) if v.is_finite() => v,
            Ok(_) => return Err(format!("value {} \"{text}\" is not finite", i + 1)),
            Err(_) => return Err(format!("value {} \"{text}\" is not a number", i + 1)),
        };
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tlog::{TlogDecoder, IFLAG_SIGNED};
    use mavlink::dialects::ardupilotmega::{HighresImuUpdatedFlags, ATTITUDE_DATA};
    use mavlink::{MavHeader, MavlinkVersion, Message};

    const IDENTITY: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    const T0: u64 = 1_700_000_000_000_000;

    fn header(sequence: u8) -> MavHeader {
        MavHeader {
            system_id: 7,
            component_id: 1,
            sequence,
        }
    }

    fn raw_imu(mag: [i16; 3]) -> MavMessage {
        MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: 123_456,
            xacc: 1,
            yacc: 2,
            zacc: -1000,
            xgyro: 4,
            ygyro: 5,
            zgyro: 6,
            xmag: mag[0],
            ymag: mag[1],
            zmag: mag[2],
            id: 0,
            temperature: 0,
        })
    }

    fn scaled_imu2(mag: [i16; 3]) -> MavMessage {
        MavMessage::SCALED_IMU2(SCALED_IMU2_DATA {
            time_boot_ms: 99,
            xacc: 3,
            yacc: 2,
            zacc: 1,
            xmag: mag[0],
            ymag: mag[1],
            zmag: mag[2],
            ..SCALED_IMU2_DATA::default()
        })
    }

    fn scaled_imu3(mag: [i16; 3]) -> MavMessage {
        MavMessage::SCALED_IMU3(SCALED_IMU3_DATA {
            time_boot_ms: 99,
            xmag: mag[0],
            ymag: mag[1],
            zmag: mag[2],
            ..SCALED_IMU3_DATA::default()
        })
    }

    fn highres_imu(mag_gauss: [f32; 3]) -> MavMessage {
        MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: 77,
            zacc: -9.81,
            xmag: mag_gauss[0],
            ymag: mag_gauss[1],
            zmag: mag_gauss[2],
            abs_pressure: 1013.0,
            fields_updated: HighresImuUpdatedFlags::from_bits_retain(0x1C0),
            ..HIGHRES_IMU_DATA::default()
        })
    }

    fn attitude() -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 5,
            roll: 0.1,
            pitch: 0.2,
            yaw: -2.0,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        })
    }

    /// The same packet with the signed flag, a fresh CRC and 13 signature bytes.
    fn signed(frame: &Frame) -> Frame {
        let mut bytes = frame.as_bytes().to_vec();
        bytes[2] |= IFLAG_SIGNED;
        let crc_at = bytes.len() - 2;
        let crc = mavlink::calculate_crc(&bytes[1..crc_at], MavMessage::extra_crc(frame.msg_id()));
        bytes[crc_at..].copy_from_slice(&crc.to_le_bytes());
        bytes.extend_from_slice(&[0x5A; 13]);
        Frame::from_bytes_unchecked(&bytes)
    }

    fn frames() -> Vec<Frame> {
        let mut out = Vec::new();
        for (i, v) in [MavlinkVersion::V1, MavlinkVersion::V2]
            .into_iter()
            .enumerate()
        {
            let h = header(i as u8);
            out.push(Frame::encode(v, h, &attitude()));
            out.push(Frame::encode(v, h, &raw_imu([200, -150, 410])));
            out.push(Frame::encode(v, h, &scaled_imu2([180, -140, 400])));
            out.push(Frame::encode(v, h, &scaled_imu3([0, 0, 0])));
            out.push(Frame::encode(v, h, &highres_imu([0.21, -0.15, 0.41])));
        }
        out
    }

    fn tlog(frames: &[Frame]) -> Vec<u8> {
        let mut w = TlogWriter::new(Vec::new());
        for (i, f) in frames.iter().enumerate() {
            w.write_frame(T0 + 100_000 * i as u64, f).unwrap();
        }
        w.finish().unwrap()
    }

    fn records(bytes: &[u8]) -> Vec<crate::tlog::Record> {
        let mut d = TlogDecoder::new();
        d.push(bytes);
        d.finish();
        std::iter::from_fn(|| d.next_record()).collect()
    }

    fn run(input: &[u8], hard: [f64; 3], soft: [[f64; 3]; 3]) -> (Vec<u8>, DistortStats) {
        let mut out = Vec::new();
        let stats = distort(input, &mut out, hard, soft).unwrap();
        (out, stats)
    }

    #[test]
    fn identity_gives_a_byte_identical_file() {
        let mut frames = frames();
        frames.push(signed(&Frame::encode(
            MavlinkVersion::V2,
            header(9),
            &raw_imu([1, 2, 3]),
        )));
        let input = tlog(&frames);
        let (out, stats) = run(&input, [0.0; 3], IDENTITY);
        assert_eq!(out, input);
        assert_eq!(stats.records, frames.len() as u64);
        assert_eq!(stats.modified, 0);
        assert_eq!(stats.no_compass, 2);
    }

    #[test]
    fn known_transform_on_raw_imu() {
        let input = tlog(&[Frame::encode(
            MavlinkVersion::V2,
            header(42),
            &raw_imu([100, -50, 300]),
        )]);
        let soft = [[1.1, 0.1, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 1.0]];
        let (out, stats) = run(&input, [10.0, -20.0, 5.5], soft);
        assert_eq!(stats.modified, 1);
        let rec = records(&out);
        assert_eq!(rec.len(), 1);
        assert_eq!(rec[0].time_usec, T0);
        assert_eq!(rec[0].frame.header(), header(42));
        assert_eq!(rec[0].frame.version(), MavlinkVersion::V2);
        // x: 110 - 5 + 10 = 115; y: -45 - 20 = -65; z: 300 + 5.5 = 305.5 → 306.
        assert_eq!(rec[0].frame.parse().unwrap(), raw_imu([115, -65, 306]));
    }

    #[test]
    fn every_compass_message_is_distorted_and_nothing_else() {
        let frames = frames();
        let input = tlog(&frames);
        let (out, stats) = run(&input, [100.0, 0.0, -50.0], IDENTITY);
        // RAW_IMU, SCALED_IMU2 and HIGHRES_IMU in both versions; SCALED_IMU3 has no compass.
        assert_eq!(stats.modified, 6);
        assert_eq!(stats.no_compass, 2);
        let got = records(&out);
        assert_eq!(got.len(), frames.len());
        for (rec, before) in got.iter().zip(&frames) {
            assert_eq!(rec.frame.header(), before.header());
            assert_eq!(rec.frame.version(), before.version());
            let want = match before.parse().unwrap() {
                MavMessage::RAW_IMU(_) => raw_imu([300, -150, 360]),
                MavMessage::SCALED_IMU2(_) => scaled_imu2([280, -140, 350]),
                MavMessage::HIGHRES_IMU(_) => highres_imu([0.31, -0.15, 0.36]),
                _ => {
                    assert_eq!(rec.frame, *before, "untouched byte for byte");
                    continue;
                }
            };
            match (rec.frame.parse().unwrap(), want) {
                (MavMessage::HIGHRES_IMU(a), MavMessage::HIGHRES_IMU(b)) => {
                    for (x, y) in [(a.xmag, b.xmag), (a.ymag, b.ymag), (a.zmag, b.zmag)] {
                        assert!((x - y).abs() < 1e-6, "{x} vs {y}");
                    }
                    assert_eq!(a.abs_pressure, b.abs_pressure);
                    assert_eq!(a.fields_updated, b.fields_updated);
                }
                (a, b) => assert_eq!(a, b),
            }
        }
    }

    #[test]
    fn results_saturate_at_the_i16_range() {
        let input = tlog(&[Frame::encode(
            MavlinkVersion::V1,
            header(1),
            &raw_imu([30000, -30000, 10]),
        )]);
        let soft = [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]];
        let (out, _) = run(&input, [0.0; 3], soft);
        let rec = records(&out);
        assert_eq!(rec[0].frame.parse().unwrap(), raw_imu([32767, -32768, 10]));
    }

    #[test]
    fn modified_signed_packet_loses_its_signature() {
        let plain = Frame::encode(MavlinkVersion::V2, header(3), &raw_imu([10, 20, 30]));
        let input = tlog(&[signed(&plain)]);
        let (out, stats) = run(&input, [1.0, 1.0, 1.0], IDENTITY);
        assert_eq!(stats.signatures_dropped, 1);
        let rec = records(&out);
        assert!(!rec[0].frame.is_signed());
        assert_eq!(rec[0].frame.parse().unwrap(), raw_imu([11, 21, 31]));
    }

    #[test]
    fn garbage_is_not_copied() {
        let frames = frames();
        let mut input = b"junk".to_vec();
        input.extend_from_slice(&tlog(&frames));
        input.extend_from_slice(&[0; 100]);
        let (out, stats) = run(&input, [0.0; 3], IDENTITY);
        assert_eq!(out, tlog(&frames));
        assert_eq!(stats.input.skipped_bytes, 104);
    }

    #[test]
    fn non_finite_transform_is_refused() {
        let err = distort(&[0u8; 0][..], Vec::new(), [0.0, f64::NAN, 0.0], IDENTITY).unwrap_err();
        assert!(err.to_string().contains("hard-iron offset[1]"), "{err}");
        let mut soft = IDENTITY;
        soft[2][0] = f64::INFINITY;
        let err = distort(&[0u8; 0][..], Vec::new(), [0.0; 3], soft).unwrap_err();
        assert!(err.to_string().contains("soft-iron matrix[2][0]"), "{err}");
    }

    #[test]
    fn write_error_is_reported_as_such() {
        struct Full;
        impl Write for Full {
            fn write(&mut self, _: &[u8]) -> io::Result<usize> {
                Err(io::Error::other("disk full"))
            }
            fn flush(&mut self) -> io::Result<()> {
                Err(io::Error::other("disk full"))
            }
        }
        let input = tlog(&frames());
        let err = distort(input.as_slice(), Full, [0.0; 3], IDENTITY).unwrap_err();
        assert!(matches!(err, DistortError::Write(_)), "{err:?}");
    }

    #[test]
    fn parse_hard_accepts_three_numbers() {
        assert_eq!(parse_hard("120,-40,35.5"), Ok([120.0, -40.0, 35.5]));
        assert_eq!(parse_hard(" 1 , 2,3 "), Ok([1.0, 2.0, 3.0]));
    }

    #[test]
    fn parse_hard_explains_what_is_wrong() {
        let e = parse_hard("1,2").unwrap_err();
        assert!(
            e.contains("\"1,2\": got 2 numbers") && e.contains("X,Y,Z"),
            "{e}"
        );
        let e = parse_hard("1,x,3").unwrap_err();
        assert!(e.contains("value 2 \"x\" is not a number"), "{e}");
        let e = parse_hard("1,2,inf").unwrap_err();
        assert!(e.contains("value 3 \"inf\" is not finite"), "{e}");
        assert!(parse_hard("").is_err());
    }

    #[test]
    fn parse_soft_accepts_three_rows() {
        assert_eq!(parse_soft("1,0,0;0,1,0;0,0,1"), Ok(IDENTITY));
        assert_eq!(
            parse_soft("1.1, 0.1, 0 ; 0,0.9,0; 0,0,1"),
            Ok([[1.1, 0.1, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 1.0]])
        );
    }

    #[test]
    fn parse_soft_explains_what_is_wrong() {
        let e = parse_soft("1,0,0;0,1,0").unwrap_err();
        assert!(
            e.contains("got 2 rows") && e.contains("a,b,c;d,e,f;g,h,i"),
            "{e}"
        );
        let e = parse_soft("1,0,0;0,1;0,0,1").unwrap_err();
        assert!(e.contains("row 2 \"0,1\": got 2 numbers"), "{e}");
        let e = parse_soft("1,0,0;0,1,0;0,0,nan").unwrap_err();
        assert!(
            e.contains("row 3 \"0,0,nan\": value 3 \"nan\" is not finite"),
            "{e}"
        );
    }

    #[test]
    fn message_ids_match_the_dialect() {
        assert_eq!(raw_imu([0; 3]).message_id(), 27);
        assert_eq!(scaled_imu2([0; 3]).message_id(), 116);
        assert_eq!(scaled_imu3([0; 3]).message_id(), 129);
        assert_eq!(highres_imu([0.0; 3]).message_id(), 105);
    }
}
