//! The link task: opens the connection, runs a receive loop and a send loop
//! over it, and reconnects with backoff when either fails.

use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::{MessageReadError, MessageWriteError};
use mavlink::{AsyncConnection, AsyncMavConnection, MAVLinkMessageRaw, MavHeader, Message};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::signing::{LinkSigning, Verdict};
use super::Clock;
use crate::core::bridge::Outgoing;

/// One thing from the link task to the core.
#[derive(Debug)]
pub(super) enum Inbound {
    Message {
        recv_us: u64,
        header: MavHeader,
        msg: MavMessage,
    },
    Malformed,
    /// Dropped by the signature check.
    Rejected(Verdict),
    Down(String),
    Up,
}

/// Aborts the task it owns when dropped, so no task outlives `run`.
pub(super) struct TaskGuard<T>(pub(super) JoinHandle<T>);

impl<T> Drop for TaskGuard<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

pub(crate) type Conn = AsyncConnection<MavMessage>;

pub(crate) async fn connect(url: &str) -> std::io::Result<Conn> {
    let mut c = match url.strip_prefix("udpin:") {
        Some(address) => {
            let socket = udp_in_socket(address)?;
            mavlink::AsyncConnectable::connect_async::<MavMessage>(
                &mavlink::UdpConfig::from_socket(socket, mavlink::UdpMode::Udpin)?,
            )
            .await?
        }
        None => mavlink::connect_async::<MavMessage>(url).await?,
    };
    // ArduPilot ports may speak v1; we send v2.
    c.set_allow_recv_any_version(true);
    c.set_protocol_version(mavlink::MavlinkVersion::V2);
    Ok(c)
}

/// What a UDP input socket asks the kernel to hold for it, bytes.
///
/// Linux's default (`net.core.rmem_default`, 208 KiB) is about 170
/// datagrams: a few milliseconds of a fast log replayed at speed, or of a
/// router's bursts while the machine is busy with something else. What the
/// kernel grants is capped by `net.core.rmem_max`.
const UDP_RECV_BUFFER: usize = 4 << 20;

/// The socket of a `udpin:` link: bound as the `mavlink` crate would bind it
/// (the first of the address's resolutions that binds), with a larger
/// receive buffer, so datagrams wait in the kernel while the bridge is not
/// scheduled instead of being dropped.
fn udp_in_socket(address: &str) -> std::io::Result<std::net::UdpSocket> {
    use std::net::ToSocketAddrs;
    let mut last = std::io::Error::new(
        std::io::ErrorKind::InvalidInput,
        format!("{address}: resolves to no address"),
    );
    for addr in address.to_socket_addrs()? {
        match bind_udp(addr) {
            Ok(socket) => return Ok(socket),
            Err(e) => last = e,
        }
    }
    Err(last)
}

fn bind_udp(addr: std::net::SocketAddr) -> std::io::Result<std::net::UdpSocket> {
    let socket = socket2::Socket::new(
        socket2::Domain::for_address(addr),
        socket2::Type::DGRAM,
        Some(socket2::Protocol::UDP),
    )?;
    if let Err(e) = socket.set_recv_buffer_size(UDP_RECV_BUFFER) {
        tracing::debug!("{addr}: receive buffer left at the system's default: {e}");
    }
    socket.bind(&addr.into())?;
    Ok(socket.into())
}

/// Opens the connection to the autopilot, at the start and at every
/// reconnect: a URL, or a link in memory ([`super::memory`]) for tests.
pub trait Connector: Send + Sync + 'static {
    type Conn: AsyncMavConnection<MavMessage> + Send + Sync + 'static;

    fn connect(&self) -> impl std::future::Future<Output = std::io::Result<Self::Conn>> + Send;

    /// What the log calls it.
    fn name(&self) -> &str;
}

/// A connection URL as the `mavlink` crate spells it.
#[derive(Debug, Clone)]
pub struct Url(pub String);

impl Connector for Url {
    type Conn = Conn;

    async fn connect(&self) -> std::io::Result<Conn> {
        connect(&self.0).await
    }

    fn name(&self) -> &str {
        &self.0
    }
}

const BACKOFF_MIN: Duration = Duration::from_millis(250);
const BACKOFF_MAX: Duration = Duration::from_secs(5);

/// Receives until the transport fails; returns why.
async fn read_loop<C: AsyncMavConnection<MavMessage>>(
    conn: Arc<C>,
    clock: Clock,
    tx: mpsc::Sender<Inbound>,
    signing: Option<Arc<LinkSigning>>,
) -> String {
    if let Some(s) = signing {
        return read_loop_signed(conn, clock, tx, &s).await;
    }
    loop {
        // `try_recv` (not `recv`) so decode errors come back to be counted.
        let item = match conn.try_recv().await {
            Ok((header, msg)) => Inbound::Message {
                recv_us: clock.now_us(),
                header,
                msg,
            },
            Err(MessageReadError::Parse(_)) => Inbound::Malformed,
            Err(MessageReadError::Io(e)) => match e.kind() {
                std::io::ErrorKind::Interrupted
                | std::io::ErrorKind::WouldBlock
                | std::io::ErrorKind::TimedOut => continue,
                _ => return e.to_string(),
            },
        };
        if tx.send(item).await.is_err() {
            return "core stopped".into();
        }
    }
}

/// [`read_loop`] with the signature check: raw packets, checked before they
/// are decoded. (The crate frames raw packets of known ids only, so what the
/// other loop counts as malformed is skipped here without a count.)
async fn read_loop_signed<C: AsyncMavConnection<MavMessage>>(
    conn: Arc<C>,
    clock: Clock,
    tx: mpsc::Sender<Inbound>,
    signing: &LinkSigning,
) -> String {
    loop {
        let raw = match conn.recv_raw().await {
            Ok(raw) => raw,
            Err(MessageReadError::Parse(_)) => continue,
            Err(MessageReadError::Io(e)) => match e.kind() {
                std::io::ErrorKind::Interrupted
                | std::io::ErrorKind::WouldBlock
                | std::io::ErrorKind::TimedOut => continue,
                _ => return e.to_string(),
            },
        };
        let item = match signing.check(&raw) {
            Verdict::Accept => {
                let version = match raw {
                    MAVLinkMessageRaw::V1(_) => mavlink::MavlinkVersion::V1,
                    MAVLinkMessageRaw::V2(_) => mavlink::MavlinkVersion::V2,
                };
                match MavMessage::parse(version, raw.message_id(), raw.payload()) {
                    Ok(msg) => Inbound::Message {
                        recv_us: clock.now_us(),
                        header: MavHeader {
                            system_id: raw.system_id(),
                            component_id: raw.component_id(),
                            sequence: raw.sequence(),
                        },
                        msg,
                    },
                    Err(_) => Inbound::Malformed,
                }
            }
            v => Inbound::Rejected(v),
        };
        if tx.send(item).await.is_err() {
            return "core stopped".into();
        }
    }
}

/// Sends until the transport fails; returns why.
async fn write_loop<C: AsyncMavConnection<MavMessage>>(
    conn: &C,
    rx: &mut mpsc::Receiver<Outgoing>,
    signing: Option<&LinkSigning>,
) -> String {
    while let Some(o) = rx.recv().await {
        let sent = match signing {
            Some(s) => {
                conn.send_raw(&MAVLinkMessageRaw::V2(s.sign(o.header, &o.msg)))
                    .await
            }
            None => conn.send(&o.header, &o.msg).await,
        };
        match sent {
            Ok(_) => {}
            Err(MessageWriteError::Io(e)) => return e.to_string(),
            Err(e) => tracing::warn!("cannot encode {}: {e}", o.msg.message_name()),
        }
    }
    "core stopped".into()
}

/// Owns the connection: serves it until it fails, then reconnects with
/// backoff, forever (it never exits on its own; `run` aborts it).
pub(super) async fn drive_link<K: Connector>(
    link: K,
    first: K::Conn,
    clock: Clock,
    tx: mpsc::Sender<Inbound>,
    mut rx: mpsc::Receiver<Outgoing>,
    signing: Option<Arc<LinkSigning>>,
) {
    let mut conn = Some(first);
    let mut backoff = BACKOFF_MIN;
    loop {
        let c = match conn.take() {
            Some(c) => c,
            None => {
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(BACKOFF_MAX);
                match link.connect().await {
                    Ok(c) => {
                        if tx.send(Inbound::Up).await.is_err() {
                            return;
                        }
                        c
                    }
                    Err(e) => {
                        tracing::debug!("{}: reconnect failed: {e}", link.name());
                        continue;
                    }
                }
            }
        };
        let c = Arc::new(c);
        let opened = Instant::now();
        let mut reader = TaskGuard(tokio::spawn(read_loop(
            c.clone(),
            clock,
            tx.clone(),
            signing.clone(),
        )));
        let why = tokio::select! {
            r = &mut reader.0 => r.unwrap_or_else(|e| e.to_string()),
            w = write_loop(&*c, &mut rx, signing.as_deref()) => w,
        };
        drop(reader);
        if tx.is_closed() {
            return;
        }
        if opened.elapsed() > BACKOFF_MAX * 2 {
            backoff = BACKOFF_MIN;
        }
        if tx.send(Inbound::Down(why)).await.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_udp_input_socket_gets_the_larger_receive_buffer_the_system_allows() {
        let socket = udp_in_socket("127.0.0.1:0").unwrap();
        let granted = socket2::SockRef::from(&socket).recv_buffer_size().unwrap();
        // Linux caps the request at net.core.rmem_max and reports twice what
        // it keeps (the rest is its bookkeeping).
        let cap = std::fs::read_to_string("/proc/sys/net/core/rmem_max")
            .ok()
            .and_then(|s| s.trim().parse::<usize>().ok())
            .unwrap_or(UDP_RECV_BUFFER);
        assert!(
            granted >= UDP_RECV_BUFFER.min(cap),
            "{granted} bytes granted, {cap} allowed"
        );
    }

    #[test]
    fn a_udp_input_address_that_names_no_socket_is_an_error() {
        let e = udp_in_socket("127.0.0.1").unwrap_err();
        assert!(e.to_string().contains("address"), "{e}");
        assert!(udp_in_socket("no-such-host.invalid:14550").is_err());
    }

    #[test]
    fn a_udp_input_address_by_name_binds() {
        let socket = udp_in_socket("localhost:0").unwrap();
        assert!(socket.local_addr().unwrap().ip().is_loopback());
    }
}
