//! Writes a DataFlash log from the messages an ArduPilot would stream, in
//! ArduPilot 4.x's layouts and units (`LogStructure.h`, `AP_Compass`,
//! `AP_GPS`, `AP_InertialSensor`, `AP_BattMonitor`, SITL's `SIM`): the
//! simulator's `--format bin`. Reading them back is the crate's job.

use std::io::{self, Write};

use mavlink::dialects::ardupilotmega::{MavMessage, MavType};

use super::guard::{FMT_LEN, FMT_TYPE, MAGIC};
use super::{GPS_EPOCH_UNIX_MS, GPS_LEAP_MS, MS_PER_WEEK};
use crate::estimator::angle;

/// One message type: its id, name, format characters and labels.
struct Layout {
    id: u8,
    name: &'static str,
    format: &'static str,
    labels: &'static str,
}

const FMT: Layout = Layout {
    id: FMT_TYPE,
    name: "FMT",
    format: "BBnNZ",
    labels: "Type,Length,Name,Format,Columns",
};
const PARM: Layout = Layout {
    id: 0x81,
    name: "PARM",
    format: "QNff",
    labels: "TimeUS,Name,Value,Default",
};
const MSG: Layout = Layout {
    id: 0x82,
    name: "MSG",
    format: "QZ",
    labels: "TimeUS,Message",
};
const IMU: Layout = Layout {
    id: 0x83,
    name: "IMU",
    format: "QBffffffIIfBBHH",
    labels: "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
};
const MAG: Layout = Layout {
    id: 0x84,
    name: "MAG",
    format: "QBhhhhhhhhhBI",
    labels: "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S",
};
const ATT: Layout = Layout {
    id: 0x85,
    name: "ATT",
    format: "QccccCCCCB",
    labels: "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF",
};
const GPS: Layout = Layout {
    id: 0x86,
    name: "GPS",
    format: "QBBIHBcLLeffffB",
    labels: "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U",
};
const GPA: Layout = Layout {
    id: 0x87,
    name: "GPA",
    format: "QBCCCCfBIH",
    labels: "TimeUS,I,VDop,HAcc,VAcc,SAcc,YAcc,VV,SMS,Delta",
};
const BAT: Layout = Layout {
    id: 0x88,
    name: "BAT",
    format: "QBfffffcfBBB",
    labels: "TimeUS,Inst,Volt,VoltR,Curr,CurrTot,EnrgTot,Temp,Res,RemPct,H,SH",
};
const SIM: Layout = Layout {
    id: 0x89,
    name: "SIM",
    format: "QccCfLLffff",
    labels: "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4",
};

const LAYOUTS: [&Layout; 10] = [&FMT, &PARM, &MSG, &IMU, &MAG, &ATT, &GPS, &GPA, &BAT, &SIM];

fn field_len(c: u8) -> usize {
    match c {
        b'b' | b'B' | b'M' => 1,
        b'h' | b'H' | b'c' | b'C' => 2,
        b'q' | b'Q' | b'd' => 8,
        b'N' => 16,
        b'a' | b'Z' => 64,
        _ => 4,
    }
}

impl Layout {
    fn len(&self) -> usize {
        3 + self.format.bytes().map(field_len).sum::<usize>()
    }
}

/// One field value as the format character wants it.
#[derive(Debug, Clone, Copy)]
enum V<'a> {
    U(u64),
    I(i64),
    F(f64),
    S(&'a str),
}

/// Standard gravity, m/s² (a mG is a thousandth of it).
const G_M_S2: f64 = 9.806_65;

fn centi(v: f64) -> i64 {
    (v * 100.0).round() as i64
}

/// ZYX Euler angles (rad) to the quaternion SIM logs, [w, x, y, z].
fn quaternion(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
}

fn firmware(vehicle: MavType) -> &'static str {
    use MavType::*;
    match vehicle {
        MAV_TYPE_GROUND_ROVER | MAV_TYPE_SURFACE_BOAT => "ArduRover V4.5.7 (magbridge simulator)",
        MAV_TYPE_FIXED_WING => "ArduPlane V4.5.7 (magbridge simulator)",
        MAV_TYPE_SUBMARINE => "ArduSub V4.5.7 (magbridge simulator)",
        _ => "ArduCopter V4.5.7 (magbridge simulator)",
    }
}

/// Writes DataFlash records: all FMT records first, then one record (or two:
/// IMU and MAG, GPS and GPA) per message handed in.
pub struct BinWriter<W: Write> {
    out: W,
    /// UNIX µs minus boot µs: record times of messages without a time of their
    /// own become TimeUS with it, and GPS times come from it.
    unix_minus_boot_us: i64,
    started: bool,
    firmware_written: bool,
    records: u64,
    bytes: u64,
    buf: Vec<u8>,
}

impl<W: Write> BinWriter<W> {
    pub fn new(out: W, unix_minus_boot_us: i64) -> Self {
        BinWriter {
            out,
            unix_minus_boot_us,
            started: false,
            firmware_written: false,
            records: 0,
            bytes: 0,
            buf: Vec::with_capacity(256),
        }
    }

    /// Records written (FMT included).
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Bytes written.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    fn record(&mut self, layout: &Layout, values: &[V]) -> io::Result<()> {
        self.buf.clear();
        self.buf.extend_from_slice(&MAGIC);
        self.buf.push(layout.id);
        for (c, v) in layout.format.bytes().zip(values.iter().copied()) {
            let as_i = |v: V| match v {
                V::U(u) => i64::try_from(u).unwrap_or(i64::MAX),
                V::I(i) => i,
                V::F(f) => f.round() as i64,
                V::S(_) => 0,
            };
            let as_f = |v: V| match v {
                V::U(u) => u as f64,
                V::I(i) => i as f64,
                V::F(f) => f,
                V::S(_) => 0.0,
            };
            let b = &mut self.buf;
            match c {
                b'b' => b.push(as_i(v).clamp(-128, 127) as i8 as u8),
                b'B' | b'M' => b.push(as_i(v).clamp(0, 255) as u8),
                b'h' | b'c' => {
                    b.extend_from_slice(&(as_i(v).clamp(-32768, 32767) as i16).to_le_bytes())
                }
                b'H' | b'C' => b.extend_from_slice(&(as_i(v).clamp(0, 65535) as u16).to_le_bytes()),
                b'i' | b'L' | b'e' => b.extend_from_slice(
                    &(as_i(v).clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32).to_le_bytes(),
                ),
                b'I' | b'E' => b.extend_from_slice(
                    &(as_i(v).clamp(0, i64::from(u32::MAX)) as u32).to_le_bytes(),
                ),
                b'f' => b.extend_from_slice(&(as_f(v) as f32).to_le_bytes()),
                b'd' => b.extend_from_slice(&as_f(v).to_le_bytes()),
                b'q' => b.extend_from_slice(&as_i(v).to_le_bytes()),
                b'Q' => b.extend_from_slice(
                    &match v {
                        V::U(u) => u,
                        other => u64::try_from(as_i(other).max(0)).unwrap_or(0),
                    }
                    .to_le_bytes(),
                ),
                _ => {
                    let n = field_len(c);
                    let s = match v {
                        V::S(s) => s.as_bytes(),
                        _ => &[],
                    };
                    let k = s.len().min(n);
                    b.extend_from_slice(&s[..k]);
                    b.resize(b.len() + n - k, 0);
                }
            }
        }
        // A layout and its values are written together here; a short list
        // would leave the record shorter than its FMT says.
        self.buf.resize(layout.len(), 0);
        self.out.write_all(&self.buf)?;
        self.records += 1;
        self.bytes += self.buf.len() as u64;
        Ok(())
    }

    fn start(&mut self) -> io::Result<()> {
        self.started = true;
        for l in LAYOUTS {
            let len = l.len() as u64;
            debug_assert!(
                len as usize <= usize::from(u8::MAX)
                    && (l.id != FMT_TYPE || len as usize == FMT_LEN)
            );
            self.record(
                &FMT,
                &[
                    V::U(u64::from(l.id)),
                    V::U(len),
                    V::S(l.name),
                    V::S(l.format),
                    V::S(l.labels),
                ],
            )?;
        }
        Ok(())
    }

    fn boot_us(&self, record_unix_us: u64) -> u64 {
        let t = i128::from(record_unix_us) - i128::from(self.unix_minus_boot_us);
        u64::try_from(t.max(0)).unwrap_or(0)
    }

    /// GPS week and millisecond of week at boot time `boot_us`.
    fn gps_time(&self, boot_us: u64) -> (i64, i64) {
        let unix_ms = (i128::from(boot_us) + i128::from(self.unix_minus_boot_us)) / 1000;
        let gps_ms = i64::try_from(unix_ms).unwrap_or(0) - GPS_EPOCH_UNIX_MS + GPS_LEAP_MS;
        (
            gps_ms.div_euclid(MS_PER_WEEK),
            gps_ms.rem_euclid(MS_PER_WEEK),
        )
    }

    /// Writes what ArduPilot would log for `msg`, received at `record_unix_us`.
    /// Messages it would not log (GLOBAL_POSITION_INT: POS is not read back)
    /// are left out.
    ///
    /// # Errors
    /// The underlying writer failed.
    pub fn write_message(&mut self, record_unix_us: u64, msg: &MavMessage) -> io::Result<()> {
        if !self.started {
            self.start()?;
        }
        let now = self.boot_us(record_unix_us);
        match msg {
            MavMessage::HEARTBEAT(h) if !self.firmware_written => {
                self.firmware_written = true;
                self.record(&MSG, &[V::U(now), V::S(firmware(h.mavtype))])?;
                let frame_class = match h.mavtype {
                    MavType::MAV_TYPE_SURFACE_BOAT => Some(2.0),
                    MavType::MAV_TYPE_GROUND_ROVER => Some(1.0),
                    _ => None,
                };
                if let Some(c) = frame_class {
                    self.record(&PARM, &[V::U(now), V::S("FRAME_CLASS"), V::F(c), V::F(1.0)])?;
                }
            }
            MavMessage::RAW_IMU(m) => {
                let t = m.time_usec;
                let gyro = [m.xgyro, m.ygyro, m.zgyro].map(|g| V::F(f64::from(g) * 1e-3));
                let acc = [m.xacc, m.yacc, m.zacc].map(|a| V::F(f64::from(a) * G_M_S2 * 1e-3));
                self.record(
                    &IMU,
                    &[
                        V::U(t),
                        V::U(0),
                        gyro[0],
                        gyro[1],
                        gyro[2],
                        acc[0],
                        acc[1],
                        acc[2],
                        V::U(0),
                        V::U(0),
                        V::F(25.0),
                        V::U(1),
                        V::U(1),
                        V::U(0),
                        V::U(0),
                    ],
                )?;
                if (m.xmag, m.ymag, m.zmag) != (0, 0, 0) {
                    let mag = [m.xmag, m.ymag, m.zmag].map(|v| V::I(i64::from(v)));
                    let zero = V::I(0);
                    self.record(
                        &MAG,
                        &[
                            V::U(t),
                            V::U(0),
                            mag[0],
                            mag[1],
                            mag[2],
                            zero,
                            zero,
                            zero,
                            zero,
                            zero,
                            zero,
                            V::U(1),
                            V::U(0),
                        ],
                    )?;
                }
            }
            MavMessage::ATTITUDE(m) => {
                let deg = |r: f32| f64::from(r).to_degrees();
                let yaw_deg = angle::wrap_2pi(f64::from(m.yaw)).to_degrees();
                self.record(
                    &ATT,
                    &[
                        V::U(u64::from(m.time_boot_ms) * 1000),
                        V::I(0),
                        V::I(centi(deg(m.roll))),
                        V::I(0),
                        V::I(centi(deg(m.pitch))),
                        V::I(0),
                        V::I(centi(yaw_deg) % 36_000),
                        V::I(0),
                        V::I(0),
                        V::U(3),
                    ],
                )?;
            }
            MavMessage::GPS_RAW_INT(m) => {
                let t = m.time_usec;
                let (week, ms) = self.gps_time(t);
                let unknown = |v: u16, scale: f64| {
                    if v == u16::MAX {
                        V::F(f64::NAN)
                    } else {
                        V::F(f64::from(v) * scale)
                    }
                };
                self.record(
                    &GPS,
                    &[
                        V::U(t),
                        V::U(0),
                        V::U(m.fix_type as u64),
                        V::I(ms),
                        V::I(week),
                        V::U(u64::from(m.satellites_visible)),
                        V::U(u64::from(m.eph)),
                        V::I(i64::from(m.lat)),
                        V::I(i64::from(m.lon)),
                        // Alt is 'e': centimetres.
                        V::F(f64::from(m.alt) / 10.0),
                        unknown(m.vel, 0.01),
                        unknown(m.cog, 0.01),
                        V::F(0.0),
                        V::F(0.0),
                        V::U(1),
                    ],
                )?;
                // HAcc, VAcc, SAcc are 'C': centimetres (per second).
                let cm = |mm: u32| V::F(f64::from(mm) / 10.0);
                self.record(
                    &GPA,
                    &[
                        V::U(t),
                        V::U(0),
                        V::U(u64::from(m.epv)),
                        cm(m.h_acc),
                        cm(m.v_acc),
                        cm(m.vel_acc),
                        V::F(0.0),
                        V::U(1),
                        V::U(t / 1000),
                        V::U(200),
                    ],
                )?;
            }
            MavMessage::SYS_STATUS(m) if m.current_battery >= 0 => {
                let volt = f64::from(m.voltage_battery) / 1000.0;
                self.record(
                    &BAT,
                    &[
                        V::U(now),
                        V::U(0),
                        V::F(volt),
                        V::F(volt),
                        V::F(f64::from(m.current_battery) / 100.0),
                        V::F(0.0),
                        V::F(0.0),
                        V::I(2500),
                        V::F(0.0),
                        V::U(u64::try_from(m.battery_remaining).unwrap_or(0)),
                        V::U(1),
                        V::U(0),
                    ],
                )?;
            }
            MavMessage::SIMSTATE(m) => {
                let (r, p, y) = (f64::from(m.roll), f64::from(m.pitch), f64::from(m.yaw));
                let q = quaternion(r, p, y);
                self.record(
                    &SIM,
                    &[
                        V::U(now),
                        V::I(centi(r.to_degrees())),
                        V::I(centi(p.to_degrees())),
                        V::I(centi(angle::wrap_2pi(y).to_degrees()) % 36_000),
                        V::F(0.0),
                        V::I(i64::from(m.lat)),
                        V::I(i64::from(m.lng)),
                        V::F(q[0]),
                        V::F(q[1]),
                        V::F(q[2]),
                        V::F(q[3]),
                    ],
                )?;
            }
            _ => {}
        }
        Ok(())
    }

    /// Flushes and returns the inner writer.
    ///
    /// # Errors
    /// The final flush failed.
    pub fn finish(mut self) -> io::Result<W> {
        if !self.started {
            self.start()?;
        }
        self.out.flush()?;
        Ok(self.out)
    }
}
