//! MAVLink 2 message signing on the live link (`[link.signing]`): the secret
//! from `link.signing.key_file`, a signature on everything we send, and a
//! verdict on everything that arrives.
//!
//! The check itself (SHA-256 over key, packet and the 48-bit timestamp, and
//! a timestamp that must grow per (link id, system, component) stream so a
//! recorded packet cannot be played again) is the `mavlink` crate's
//! [`SigningData`]; this module decides what to do with unsigned packets and
//! keeps the verdicts apart so they can be counted.

use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, SigningConfig, SigningData};
use sha2::{Digest, Sha256};

use crate::config::SigningConfig as SigningSettings;

/// `MAVLINK_IFLAG_SIGNED`: the packet carries a 13-byte signature.
const IFLAG_SIGNED: u8 = 0x01;

/// Why the key could not be had.
#[derive(Debug, thiserror::Error)]
pub enum SigningError {
    /// (`reason`, not `source`: the message already says it, and a source
    /// would print it twice in the one-line report.)
    #[error("link.signing.key_file {path}: {reason}")]
    Read {
        path: PathBuf,
        reason: std::io::Error,
    },
    #[error(
        "link.signing.key_file {path}: empty: must hold 64 hex digits (the key) or a passphrase"
    )]
    Empty { path: PathBuf },
}

/// The 32-byte secret from a key file's text: exactly 64 hex digits are the
/// key itself, anything else is a passphrase whose SHA-256 is the key (what
/// MAVProxy's `signing setup PASSPHRASE` does). Whitespace around it (a
/// final newline) is not part of it. `None` when nothing is left.
pub fn key_from_text(text: &str) -> Option<[u8; 32]> {
    let t = text.trim();
    if t.is_empty() {
        return None;
    }
    if t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit()) {
        let mut key = [0u8; 32];
        for (k, pair) in key.iter_mut().zip(t.as_bytes().chunks_exact(2)) {
            let hi = (pair[0] as char).to_digit(16)?;
            let lo = (pair[1] as char).to_digit(16)?;
            *k = (hi * 16 + lo) as u8;
        }
        return Some(key);
    }
    Some(Sha256::digest(t.as_bytes()).into())
}

/// Reads the key file.
///
/// # Errors
/// The file cannot be read (missing, no permission, not text), or is empty.
pub fn load_key(path: &Path) -> Result<[u8; 32], SigningError> {
    let text = std::fs::read_to_string(path).map_err(|reason| SigningError::Read {
        path: path.to_owned(),
        reason,
    })?;
    key_from_text(&text).ok_or_else(|| SigningError::Empty {
        path: path.to_owned(),
    })
}

pub use crate::core::session::Verdict;

/// Signing on one link: one [`SigningData`] for both directions, as the
/// crate's own connections keep it (its timestamp only moves forwards).
pub struct LinkSigning {
    data: SigningData,
    require: bool,
}

impl LinkSigning {
    pub fn new(key: [u8; 32], link_id: u8, require: bool) -> Self {
        LinkSigning {
            data: SigningData::from_config(SigningConfig::new(key, link_id, true, !require)),
            require,
        }
    }

    /// From the configuration: `None` when no key file is set.
    ///
    /// # Errors
    /// The key file cannot be read or is empty.
    pub fn from_settings(s: &SigningSettings) -> Result<Option<Self>, SigningError> {
        let Some(path) = &s.key_file else {
            return Ok(None);
        };
        Ok(Some(Self::new(load_key(path)?, s.link_id, s.require)))
    }

    pub fn check(&self, raw: &MAVLinkMessageRaw) -> Verdict {
        match raw {
            MAVLinkMessageRaw::V2(m) if m.incompatibility_flags() & IFLAG_SIGNED != 0 => {
                if self.data.verify_signature(m) {
                    Verdict::Accept
                } else {
                    Verdict::BadSignature
                }
            }
            _ if self.require => Verdict::Unsigned,
            _ => Verdict::Accept,
        }
    }

    /// The packet for `msg`, MAVLink 2, signed.
    pub fn sign(&self, header: MavHeader, msg: &MavMessage) -> MAVLinkV2MessageRaw {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message_for_signing(header, msg);
        self.data.sign_message(&mut raw);
        raw
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::HEARTBEAT_DATA;

    #[test]
    fn sixty_four_hex_digits_are_the_key_anything_else_a_passphrase() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = key_from_text(hex).unwrap();
        assert_eq!(k[0..4], [0x00, 0x11, 0x22, 0x33]);
        assert_eq!(k[31], 0xff);
        // MAVProxy: hashlib.sha256(b"magbridge").digest()
        let p = key_from_text("magbridge\n").unwrap();
        assert_eq!(
            p[0..4],
            [0xef, 0xd1, 0xed, 0xf3],
            "sha256(magbridge) = {p:02x?}"
        );
        // 63 or 65 hex digits are a passphrase, not a key.
        assert_eq!(
            key_from_text(&hex[..63]),
            Some(Sha256::digest(&hex.as_bytes()[..63]).into())
        );
        assert_eq!(key_from_text(" \n"), None);
    }

    #[test]
    fn a_packet_signed_with_the_key_passes_once_others_are_told_apart() {
        let key = [7u8; 32];
        let ours = LinkSigning::new(key, 1, true);
        let peer = LinkSigning::new(key, 2, true);
        let stranger = LinkSigning::new([8u8; 32], 2, true);
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let good = MAVLinkMessageRaw::V2(peer.sign(header, &msg));
        assert_eq!(ours.check(&good), Verdict::Accept);
        assert_eq!(ours.check(&good), Verdict::BadSignature, "a replay");
        assert_eq!(
            ours.check(&MAVLinkMessageRaw::V2(peer.sign(header, &msg))),
            Verdict::Accept
        );
        assert_eq!(
            ours.check(&MAVLinkMessageRaw::V2(stranger.sign(header, &msg))),
            Verdict::BadSignature
        );
        let mut plain = MAVLinkV2MessageRaw::new();
        plain.serialize_message(header, &msg);
        let plain = MAVLinkMessageRaw::V2(plain);
        assert_eq!(ours.check(&plain), Verdict::Unsigned);
        assert_eq!(
            LinkSigning::new(key, 1, false).check(&plain),
            Verdict::Accept
        );
    }
}
