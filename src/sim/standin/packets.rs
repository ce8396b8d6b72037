//! The packets the stand-in makes and checks beyond the log's: the
//! spoofer's poisoned copies, signatures, and garbage.

use std::net::SocketAddr;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion};
use tokio::net::UdpSocket;

use crate::estimator::angle;
use crate::live::signing::LinkSigning;
use crate::tlog::Frame;

/// The spoofer's own socket and ids.
pub(super) struct SpoofPeer {
    pub(super) socket: UdpSocket,
    pub(super) ids: (u8, u8),
    pub(super) signer: Option<LinkSigning>,
}

impl SpoofPeer {
    pub(super) async fn send(&self, msg: &MavMessage, to: SocketAddr) -> std::io::Result<()> {
        let header = MavHeader {
            system_id: u32::from(self.ids.0),
            component_id: self.ids.1,
            sequence: 0,
        };
        self.socket
            .send_to(&encode(self.signer.as_ref(), header, msg), to)
            .await?;
        Ok(())
    }
}

/// `msg` as a MAVLink 2 packet, signed when a signer is given.
pub(super) fn encode(signer: Option<&LinkSigning>, header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    match signer {
        Some(s) => s.sign(header, msg).raw_bytes().to_vec(),
        None => Frame::encode(MavlinkVersion::V2, header, msg)
            .as_bytes()
            .to_vec(),
    }
}

/// The spoofer's version of a record: the same message, poisoned.
pub(super) fn poisoned(msg: MavMessage) -> Option<MavMessage> {
    Some(match msg {
        MavMessage::HEARTBEAT(h) => MavMessage::HEARTBEAT(h),
        MavMessage::ATTITUDE(mut a) => {
            a.yaw = angle::wrap_pi(f64::from(a.yaw) + std::f64::consts::FRAC_PI_2) as f32;
            MavMessage::ATTITUDE(a)
        }
        MavMessage::RAW_IMU(mut m) => {
            m.xmag = m.xmag.saturating_neg();
            m.ymag = m.ymag.saturating_neg();
            MavMessage::RAW_IMU(m)
        }
        MavMessage::GPS_RAW_INT(mut g) => {
            use mavlink::dialects::ardupilotmega::GpsFixType;
            let healthy = g.fix_type as u8 >= 3;
            if healthy {
                g.fix_type = GpsFixType::GPS_FIX_TYPE_NO_FIX;
            } else {
                g.fix_type = GpsFixType::GPS_FIX_TYPE_RTK_FIXED;
                g.satellites_visible = 20;
                g.eph = 60;
                g.h_acc = 100;
                g.vel_acc = 50;
                g.lat = 473_977_418;
                g.lon = 85_455_939;
            }
            MavMessage::GPS_RAW_INT(g)
        }
        _ => return None,
    })
}

/// Checks a packet's signature the way the MAVLink 2 specification defines it,
/// independently of the `mavlink` crate: the first 6 bytes of
/// SHA-256(key ‖ the packet up to and including the timestamp) are the last 6.
pub(super) fn signature_verifies(key: &[u8; 32], packet: &[u8]) -> bool {
    use sha2::{Digest, Sha256};
    let signed = packet.first() == Some(&crate::tlog::STX_V2)
        && packet
            .get(2)
            .is_some_and(|f| f & crate::tlog::IFLAG_SIGNED != 0);
    if !signed || packet.len() < 10 + 2 + 13 {
        return false;
    }
    let (body, sig) = packet.split_at(packet.len() - 6);
    let mut h = Sha256::new();
    h.update(key);
    h.update(body);
    h.finalize()[..6] == *sig
}

/// The length of the MAVLink packet at the start of `b`, if it starts with one.
pub(super) fn packet_len(b: &[u8]) -> Option<usize> {
    match (b.first(), b.get(1), b.get(2)) {
        (Some(&crate::tlog::STX_V1), Some(&len), _) => Some(6 + len as usize + 2),
        (Some(&crate::tlog::STX_V2), Some(&len), Some(&flags)) => Some(
            10 + len as usize
                + 2
                + if flags & crate::tlog::IFLAG_SIGNED != 0 {
                    13
                } else {
                    0
                },
        ),
        _ => None,
    }
}

/// Bytes no autopilot would send: random, sprinkled with start markers, and a
/// well-framed v2 packet of a message id no dialect has.
pub(super) fn garbage(seed: u64) -> Vec<u8> {
    let mut rng = crate::estimator::rng::SplitMix64::new(seed);
    let mut b: Vec<u8> = (0..64).map(|_| (rng.next_u64() & 0xFF) as u8).collect();
    b[5] = crate::tlog::STX_V2;
    b[30] = crate::tlog::STX_V1;
    let mut unknown = vec![
        crate::tlog::STX_V2,
        4,
        0,
        0,
        0,
        1,
        1,
        0x3F,
        0x9C,
        0x00,
        1,
        2,
        3,
        4,
    ];
    let crc = mavlink::calculate_crc(&unknown[1..], 0);
    unknown.extend_from_slice(&crc.to_le_bytes());
    b.extend_from_slice(&unknown);
    b
}
