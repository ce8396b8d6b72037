//! A link in memory: the bridge's end is a [`Memory`] connector for
//! [`super::run_on`], the autopilot's end a [`Peer`] the caller holds. With
//! tokio's paused time a whole `run` goes by without a socket or a wait on
//! the wall clock.

use std::io;
use std::sync::Mutex;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::{MessageReadError, MessageWriteError};
use mavlink::{
    AsyncMavConnection, MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message,
};
use tokio::sync::mpsc;

use super::link::Connector;

/// A message and its header, as the link carries it.
pub type Packet = (MavHeader, MavMessage);

/// Packets either way that may wait on the link.
const DEPTH: usize = 4096;

/// A link between the bridge and a [`Peer`]; it connects once (a reconnect
/// finds it gone, as a cable pulled for good).
pub fn pair() -> (Memory, Peer) {
    let (to_bridge, from_peer) = mpsc::channel(DEPTH);
    let (to_peer, from_bridge) = mpsc::channel(DEPTH);
    (
        Memory {
            conn: Mutex::new(Some(MemoryConn {
                rx: tokio::sync::Mutex::new(from_peer),
                tx: to_peer,
                version: MavlinkVersion::V2,
                any_version: true,
            })),
        },
        Peer {
            tx: to_bridge,
            rx: from_bridge,
        },
    )
}

/// The bridge's end, before it is connected.
pub struct Memory {
    conn: Mutex<Option<MemoryConn>>,
}

/// The autopilot's end: what it sends, and what the bridge sent it.
pub struct Peer {
    pub tx: mpsc::Sender<Packet>,
    pub rx: mpsc::Receiver<Packet>,
}

impl Connector for Memory {
    type Conn = MemoryConn;

    async fn connect(&self) -> io::Result<MemoryConn> {
        let taken = self.conn.lock().ok().and_then(|mut c| c.take());
        taken.ok_or_else(|| io::Error::new(io::ErrorKind::NotConnected, "the memory link is gone"))
    }

    fn name(&self) -> &str {
        "memory"
    }
}

/// The bridge's end, connected.
pub struct MemoryConn {
    rx: tokio::sync::Mutex<mpsc::Receiver<Packet>>,
    tx: mpsc::Sender<Packet>,
    version: MavlinkVersion,
    any_version: bool,
}

fn gone() -> io::Error {
    io::Error::new(io::ErrorKind::BrokenPipe, "the peer has gone")
}

impl AsyncMavConnection<MavMessage> for MemoryConn {
    async fn recv(&self) -> Result<Packet, MessageReadError> {
        self.try_recv().await
    }

    async fn recv_raw(&self) -> Result<MAVLinkMessageRaw, MessageReadError> {
        let (header, msg) = self.try_recv().await?;
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(header, &msg);
        Ok(MAVLinkMessageRaw::V2(raw))
    }

    async fn try_recv(&self) -> Result<Packet, MessageReadError> {
        self.rx
            .lock()
            .await
            .recv()
            .await
            .ok_or_else(|| MessageReadError::Io(gone()))
    }

    async fn send(
        &self,
        header: &MavHeader,
        data: &MavMessage,
    ) -> Result<usize, MessageWriteError> {
        self.tx
            .send((*header, data.clone()))
            .await
            .map_err(|_| MessageWriteError::Io(gone()))?;
        Ok(0)
    }

    async fn send_raw(&self, data: &MAVLinkMessageRaw) -> Result<usize, MessageWriteError> {
        let header = MavHeader {
            system_id: data.system_id(),
            component_id: data.component_id(),
            sequence: data.sequence(),
        };
        let version = match data {
            MAVLinkMessageRaw::V1(_) => MavlinkVersion::V1,
            MAVLinkMessageRaw::V2(_) => MavlinkVersion::V2,
        };
        // What does not parse would not have reached an autopilot either.
        match MavMessage::parse(version, data.message_id(), data.payload()) {
            Ok(msg) => self.send(&header, &msg).await,
            Err(_) => Ok(0),
        }
    }

    fn set_protocol_version(&mut self, version: MavlinkVersion) {
        self.version = version;
    }

    fn protocol_version(&self) -> MavlinkVersion {
        self.version
    }

    fn set_allow_recv_any_version(&mut self, allow: bool) {
        self.any_version = allow;
    }

    fn allow_recv_any_version(&self) -> bool {
        self.any_version
    }

    fn setup_signing(&mut self, _signing: Option<mavlink::SigningConfig>) {}
}
