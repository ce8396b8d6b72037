//! Telemetry logs (`.tlog`): each record is a big-endian u64 of UNIX
//! microseconds followed by one raw MAVLink v1 or v2 packet.
//!
//! [`Frame`] holds one raw packet and knows its framing; [`TlogWriter`] writes
//! records; [`TlogDecoder`] (sans-I/O) and [`TlogReader`] (over any `Read`)
//! stream them back with resynchronisation.

mod decoder;
pub mod distort;
mod writer;

pub use decoder::{
    OpenError, Record, TlogDecoder, TlogReader, TlogStats, MAX_RECORD_LEN, MAX_TIME_USEC,
    MIN_TIME_USEC, PUSH_LEN, READ_LEN,
};
pub use writer::TlogWriter;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

/// MAVLink v1 start-of-frame marker.
pub const STX_V1: u8 = 0xFE;
/// MAVLink v2 start-of-frame marker.
pub const STX_V2: u8 = 0xFD;
/// Largest packet: v2 header 10 + payload 255 + CRC 2 + signature 13.
pub const MAX_FRAME_LEN: usize = 280;
/// v2 incompatibility flag: the packet carries a 13-byte signature.
pub const IFLAG_SIGNED: u8 = 0x01;

/// One raw MAVLink packet (v1, v2 or signed v2), exactly as on the wire.
#[derive(Clone, Copy)]
pub struct Frame {
    bytes: [u8; MAX_FRAME_LEN],
    len: u16,
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frame")
            .field("version", &self.version())
            .field("msg_id", &self.msg_id())
            .field("len", &self.len)
            .finish()
    }
}

impl PartialEq for Frame {
    fn eq(&self, other: &Self) -> bool {
        self.as_bytes() == other.as_bytes()
    }
}

impl Frame {
    /// Wraps raw packet bytes without checking them. Callers (the decoder)
    /// have validated the framing; `bytes` longer than [`MAX_FRAME_LEN`] are cut.
    pub fn from_bytes_unchecked(bytes: &[u8]) -> Self {
        let len = bytes.len().min(MAX_FRAME_LEN);
        let mut b = [0u8; MAX_FRAME_LEN];
        b[..len].copy_from_slice(&bytes[..len]);
        Frame {
            bytes: b,
            len: len as u16,
        }
    }

    /// Serialises `msg` into a new unsigned packet of the given version.
    pub fn encode(version: MavlinkVersion, header: MavHeader, msg: &MavMessage) -> Self {
        let mut payload = [0u8; 255];
        let id = msg.message_id();
        let mut len = msg.ser(version, &mut payload);
        let mut b = [0u8; MAX_FRAME_LEN];
        let n = match version {
            MavlinkVersion::V1 => {
                b[0] = STX_V1;
                b[1] = len as u8;
                b[2] = header.sequence;
                b[3] = header.system_id as u8;
                b[4] = header.component_id;
                b[5] = id as u8;
                b[6..6 + len].copy_from_slice(&payload[..len]);
                6 + len
            }
            MavlinkVersion::V2 => {
                // MAVLink 2 drops trailing zero bytes of the payload (at least one byte stays).
                while len > 1 && payload[len - 1] == 0 {
                    len -= 1;
                }
                b[0] = STX_V2;
                b[1] = len as u8;
                b[2] = 0;
                b[3] = 0;
                b[4] = header.sequence;
                b[5] = header.system_id as u8;
                b[6] = header.component_id;
                b[7..10].copy_from_slice(&id.to_le_bytes()[..3]);
                b[10..10 + len].copy_from_slice(&payload[..len]);
                10 + len
            }
        };
        let crc = mavlink::calculate_crc(&b[1..n], MavMessage::extra_crc(id));
        b[n..n + 2].copy_from_slice(&crc.to_le_bytes());
        Frame {
            bytes: b,
            len: (n + 2) as u16,
        }
    }

    /// The packet bytes, start marker to CRC (and signature, if any).
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len as usize]
    }

    pub fn version(&self) -> MavlinkVersion {
        if self.bytes[0] == STX_V2 {
            MavlinkVersion::V2
        } else {
            MavlinkVersion::V1
        }
    }

    fn header_len(&self) -> usize {
        match self.version() {
            MavlinkVersion::V1 => 6,
            MavlinkVersion::V2 => 10,
        }
    }

    pub fn is_signed(&self) -> bool {
        self.version() == MavlinkVersion::V2 && self.bytes[2] & IFLAG_SIGNED != 0
    }

    pub fn header(&self) -> MavHeader {
        let b = &self.bytes;
        match self.version() {
            MavlinkVersion::V1 => MavHeader {
                sequence: b[2],
                system_id: b[3] as u32,
                component_id: b[4],
            },
            MavlinkVersion::V2 => MavHeader {
                sequence: b[4],
                system_id: b[5] as u32,
                component_id: b[6],
            },
        }
    }

    pub fn msg_id(&self) -> u32 {
        let b = &self.bytes;
        match self.version() {
            MavlinkVersion::V1 => b[5] as u32,
            MavlinkVersion::V2 => u32::from_le_bytes([b[7], b[8], b[9], 0]),
        }
    }

    pub fn payload(&self) -> &[u8] {
        let h = self.header_len();
        let n = (self.bytes[1] as usize).min(MAX_FRAME_LEN - h);
        &self.bytes[h..h + n]
    }

    /// Decodes the payload into a message of the ArduPilot dialect.
    ///
    /// # Errors
    /// The message id is not in the dialect, or a field holds an invalid enum value.
    pub fn parse(&self) -> Result<MavMessage, mavlink::error::ParserError> {
        MavMessage::parse(self.version(), self.msg_id(), self.payload())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::ATTITUDE_DATA;

    #[test]
    fn encode_then_parse_round_trips_both_versions() {
        let msg = MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 1234,
            roll: 0.1,
            pitch: -0.2,
            yaw: 3.0,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        });
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 7,
        };
        for v in [MavlinkVersion::V1, MavlinkVersion::V2] {
            let f = Frame::encode(v, header, &msg);
            assert_eq!(f.version(), v);
            assert_eq!(f.header(), header);
            assert_eq!(f.msg_id(), 30);
            assert_eq!(f.parse().unwrap(), msg);
        }
    }
}
