//! `magbridge check`: the link part of the setup check. Connects as `run`
//! does, identifies the autopilot from its heartbeat, reads the parameters
//! [`crate::core::check`] names and returns its lines.

use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{AsyncMavConnection, ConnectionAddress, MAVLinkMessageRaw, MavHeader};
use tokio::sync::mpsc;
use tokio::time::Instant;

use crate::config::Config;
use crate::core::check::{self, Line, ParamReader, Vehicle};
use crate::core::citizen;
use crate::core::output::Firmware;
use crate::core::telemetry::{self, Telemetry};
use crate::live::signing::LinkSigning;
use crate::live::{connect, Conn, LiveError};

/// How long to wait for the autopilot's heartbeat.
pub const HEARTBEAT_WAIT: Duration = Duration::from_secs(10);

/// What the check found.
#[derive(Debug, Clone)]
pub struct CheckReport {
    pub system: (u8, u8),
    pub firmware: Firmware,
    pub vehicle: Vehicle,
    pub lines: Vec<Line>,
}

impl CheckReport {
    pub fn findings(&self) -> usize {
        self.lines.iter().filter(|l| l.is_finding()).count()
    }

    /// The report for a person: a header, one line per parameter, a verdict.
    pub fn text(&self) -> String {
        let mut s = format!(
            "{} {} (system {}, component {})\n",
            self.firmware.name(),
            self.vehicle.name(),
            self.system.0,
            self.system.1
        );
        for l in &self.lines {
            s += &format!("{l}\n");
        }
        s += &match self.findings() {
            0 => "all well: the autopilot will use magbridge's heading\n".to_string(),
            n => format!("{n} to change (a VISO_TYPE or EKF2_EV_DELAY change needs a reboot)\n"),
        };
        s
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    #[error(transparent)]
    Live(#[from] LiveError),
    #[error("{url}: no heartbeat from an autopilot within {} s", HEARTBEAT_WAIT.as_secs())]
    NoAutopilot { url: String },
    #[error("{url}: the autopilot answered none of {asked} parameter requests")]
    NoParameters { url: String, asked: usize },
    #[error("{url}: the link failed: {reason}")]
    Link { url: String, reason: String },
}

/// Connects to `url`, identifies the autopilot and reads its parameters.
///
/// # Errors
/// A bad URL or signing key, a link that cannot be opened or fails, no
/// autopilot heartbeat, or no parameter answered at all.
pub async fn check(cfg: &Config, url: &str) -> Result<CheckReport, CheckError> {
    ConnectionAddress::parse_address(url).map_err(|reason| LiveError::Address {
        url: url.to_owned(),
        reason,
    })?;
    let signing = LinkSigning::from_settings(&cfg.link.signing).map_err(LiveError::from)?;
    let conn = Arc::new(connect(url).await.map_err(|reason| LiveError::Connect {
        url: url.to_owned(),
        reason,
    })?);
    let (tx, mut rx) = mpsc::channel::<Result<(MavHeader, MavMessage), String>>(256);
    let reader = {
        let conn = conn.clone();
        tokio::spawn(async move {
            loop {
                let item = match conn.try_recv().await {
                    Ok(m) => Ok(m),
                    Err(MessageReadError::Parse(_)) => continue,
                    Err(MessageReadError::Io(e)) => match e.kind() {
                        std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut => continue,
                        _ => Err(e.to_string()),
                    },
                };
                let stop = item.is_err();
                if tx.send(item).await.is_err() || stop {
                    return;
                }
            }
        })
    };
    let result = session(cfg, url, &conn, signing.as_ref(), &mut rx).await;
    reader.abort();
    result
}

async fn send(
    conn: &Conn,
    signing: Option<&LinkSigning>,
    seq: &mut u8,
    sys: u8,
    cfg: &Config,
    msg: &MavMessage,
) {
    let header = MavHeader {
        system_id: u32::from(sys),
        component_id: cfg.output.component_id,
        sequence: *seq,
    };
    *seq = seq.wrapping_add(1);
    // A failed send shows as missing answers; the reader reports a dead link.
    let _ = match signing {
        Some(s) => conn
            .send_raw(&MAVLinkMessageRaw::V2(s.sign(header, msg)))
            .await
            .map(|_| ()),
        None => conn.send(&header, msg).await.map(|_| ()),
    };
}

async fn session(
    cfg: &Config,
    url: &str,
    conn: &Conn,
    signing: Option<&LinkSigning>,
    rx: &mut mpsc::Receiver<Result<(MavHeader, MavMessage), String>>,
) -> Result<CheckReport, CheckError> {
    let start = Instant::now();
    let mut seq = 0u8;
    let our_sys = if cfg.input.system_id != 0 {
        cfg.input.system_id
    } else {
        1
    };
    let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    let mut found: Option<((u8, u8), Firmware, Vehicle)> = None;
    let mut reader: Option<ParamReader> = None;
    loop {
        tokio::select! {
            _ = heartbeat.tick() => {
                let sys = found.map_or(our_sys, |f| f.0 .0);
                send(conn, signing, &mut seq, sys, cfg, &citizen::heartbeat()).await;
            }
            _ = tick.tick() => {
                let Some((target, firmware, vehicle)) = found else {
                    if start.elapsed() > HEARTBEAT_WAIT {
                        return Err(CheckError::NoAutopilot { url: url.to_owned() });
                    }
                    continue;
                };
                let r = reader.get_or_insert_with(|| {
                    ParamReader::new(firmware, check::wanted(firmware, vehicle, cfg))
                });
                let mut out = Vec::new();
                r.poll(start.elapsed().as_secs_f64(), target, &mut out);
                for m in &out {
                    send(conn, signing, &mut seq, target.0, cfg, m).await;
                }
                if let Some(params) = r.result() {
                    if r.answers == 0 && !params.is_empty() {
                        return Err(CheckError::NoParameters {
                            url: url.to_owned(),
                            asked: params.len(),
                        });
                    }
                    return Ok(CheckReport {
                        system: target,
                        firmware,
                        vehicle,
                        lines: check::findings(&params, firmware, vehicle, cfg),
                    });
                }
            }
            item = rx.recv() => {
                let (header, msg) = match item {
                    Some(Ok(m)) => m,
                    Some(Err(reason)) => {
                        return Err(CheckError::Link { url: url.to_owned(), reason })
                    }
                    None => {
                        return Err(CheckError::Link { url: url.to_owned(), reason: "closed".into() })
                    }
                };
                match (&msg, found) {
                    (MavMessage::HEARTBEAT(hb), None) => {
                        if let Some(Telemetry::Heartbeat(info)) = telemetry::from_mavlink(&header, &msg) {
                            let wanted = (cfg.input.system_id == 0 || cfg.input.system_id == info.system_id)
                                && (cfg.input.component_id == 0 || cfg.input.component_id == info.component_id);
                            if info.is_autopilot && wanted {
                                let firmware = if info.is_ardupilot {
                                    Firmware::ArduPilot
                                } else if info.is_px4 {
                                    Firmware::Px4
                                } else {
                                    Firmware::Other
                                };
                                found = Some((
                                    (info.system_id, info.component_id),
                                    firmware,
                                    Vehicle::from_mav_type(hb.mavtype),
                                ));
                            }
                        }
                    }
                    (_, Some(((s, c), _, _))) if header.system_id == u32::from(s) && header.component_id == c => {
                        if let Some(r) = reader.as_mut() {
                            r.on_message(&msg);
                        }
                    }
                    _ => {}
                }
            }
        }
    }
}
