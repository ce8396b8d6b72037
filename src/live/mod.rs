//! The live bridge (`magbridge run`): the sans-I/O core driven by a MAVLink
//! link with tokio.
//!
//! One link task owns the connection (a receive loop and a send loop over
//! it, reconnecting with backoff when either fails); the core in between
//! ([`LiveCore`]) gets every message with its arrival time and returns what
//! to send. [`run`] takes the link's URL and a shutdown future, so a test runs
//! the whole program against a stand-in autopilot ([`standin`]).

pub mod check;
pub mod memory;
pub mod signing;
pub mod store;

mod link;
mod saver;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use mavlink::ConnectionAddress;
use tokio::sync::mpsc;
use tokio::time::Instant;

use crate::config::overrides::Overrides;
use crate::config::Config;
use crate::core::bridge::Outgoing;
use crate::core::state::StateError;
use link::{drive_link, Inbound, TaskGuard};
pub use link::{Connector, Url};
use saver::{Saver, Throttle};
use signing::{LinkSigning, SigningError};
use store::StateStore;

pub use crate::core::session::{
    LinkCounters, LinkState, LiveCore, RunSummary, Status, FAULT_REPORT_EVERY_S,
};
pub(crate) use link::{connect, Conn};
pub use saver::load_bridge;

/// What `run` could not start with.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("{url}: not a connection URL (udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcpout:HOST:PORT, serial:PATH:BAUD): {reason}")]
    Address { url: String, reason: std::io::Error },
    // `reason`, not `source`: the message carries it already, and a source
    // would be printed a second time by `{:#}` at the top.
    #[error("{url}: cannot open the link: {reason}")]
    Connect { url: String, reason: std::io::Error },
    #[error("the link task stopped unexpectedly")]
    LinkTask,
    #[error("state.dir {0}")]
    State(#[from] StateError),
    #[error(transparent)]
    Signing(#[from] SigningError),
    #[error(transparent)]
    Overrides(#[from] crate::config::ConfigLoadError),
}

/// Wall clock: UNIX µs at the start plus tokio's monotonic time since, so that
/// tests with paused time see a consistent clock.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    unix_start_us: u64,
    start: Instant,
}

impl Clock {
    pub fn start() -> Self {
        let unix_start_us = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0);
        Clock {
            unix_start_us,
            start: Instant::now(),
        }
    }

    pub fn now_us(&self) -> u64 {
        self.unix_start_us + self.start.elapsed().as_micros() as u64
    }

    pub fn wall_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

/// How often the link timeout, command retries and rates are looked at.
const TICK: Duration = Duration::from_millis(100);
/// The status line's period.
pub const STATUS_EVERY: Duration = Duration::from_secs(10);

/// Runs the live bridge on the link `url` until `shutdown` completes.
///
/// # Errors
/// The URL does not parse, the link cannot be opened at the start (a
/// serial device that does not exist, a port in use), or the signing key
/// file cannot be read. Later failures of the
/// link are reconnected, never returned.
pub async fn run(
    cfg: Config,
    url: &str,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, LiveError> {
    let store = cfg
        .state
        .dir
        .as_deref()
        .map(|d| StateStore::new(d, Arc::new(store::SyncWriter)));
    run_with_store(cfg, url, store, shutdown).await
}

/// [`run`] with the state kept by `store` (which `run` makes from
/// `state.dir`): a test passes one whose writer fails like a full disk.
///
/// # Errors
/// As [`run`].
pub async fn run_with_store(
    cfg: Config,
    url: &str,
    store: Option<StateStore>,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, LiveError> {
    ConnectionAddress::parse_address(url).map_err(|reason| LiveError::Address {
        url: url.to_owned(),
        reason,
    })?;
    run_on(cfg, Url(url.to_owned()), store, shutdown).await
}

/// [`run_with_store`] on a link already chosen: what [`run`] opens from a
/// URL, or a link in memory ([`memory`]) for a test on paused time.
///
/// # Errors
/// As [`run`], but for the URL.
pub async fn run_on<K: Connector>(
    cfg: Config,
    link: K,
    store: Option<StateStore>,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, LiveError> {
    // What the ground station set lies over the config file.
    let overrides = match &store {
        Some(s) => Overrides::load(s.dir())?,
        None => Overrides::default(),
    };
    let cfg = match &store {
        Some(s) if !overrides.is_empty() => {
            let cfg = overrides.apply(&cfg, &Overrides::path_in(s.dir()))?;
            tracing::info!(
                "{}: settings set from the ground station applied",
                Overrides::path_in(s.dir()).display()
            );
            cfg
        }
        _ => cfg,
    };
    let signing = LinkSigning::from_settings(&cfg.link.signing)?.map(Arc::new);
    if signing.is_some() {
        tracing::info!(
            "MAVLink 2 signing on (link id {}); unsigned packets {}",
            cfg.link.signing.link_id,
            if cfg.link.signing.require {
                "dropped"
            } else {
                "accepted"
            }
        );
    }
    let first = link.connect().await.map_err(|reason| LiveError::Connect {
        url: link.name().to_owned(),
        reason,
    })?;
    tracing::info!("{}: link open", link.name());
    let clock = Clock::start();
    let (in_tx, mut in_rx) = mpsc::channel::<Inbound>(1024);
    let (out_tx, out_rx) = mpsc::channel::<Outgoing>(256);
    let _link = TaskGuard(tokio::spawn(drive_link(
        link, first, clock, in_tx, out_rx, signing,
    )));

    let mut saver = match store {
        Some(store) => {
            // A state dir that cannot be made now is a fault like any later
            // one: heading goes on, and every save tries again.
            if let Err(e) = store.create_dir() {
                tracing::warn!(
                    "cannot create the state dir: {e}: heading output goes on, saving is retried"
                );
            }
            let stale = store.remove_stale_temps();
            if stale > 0 {
                tracing::info!("removed {stale} temporary files of interrupted saves");
            }
            Some(Saver::new(store))
        }
        None => {
            tracing::info!("state.dir not set: what is learned is not kept across runs");
            None
        }
    };
    let (bridge, restored) = load_bridge(&cfg, saver.as_ref().map(|s| &s.store));
    let mut core = LiveCore::with_bridge(&cfg, bridge).with_overrides(overrides);
    let save_every = Duration::from_secs_f64(cfg.state.save_every_s);
    let mut save = tokio::time::interval_at(Instant::now() + save_every, save_every);
    save.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut status = tokio::time::interval_at(Instant::now() + STATUS_EVERY, STATUS_EVERY);
    status.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut status_throttle = Throttle::default();
    tokio::pin!(shutdown);

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            item = in_rx.recv() => match item {
                Some(Inbound::Message { recv_us, header, msg }) => {
                    core.on_message(clock.wall_s(), recv_us, &header, &msg);
                }
                Some(Inbound::Malformed) => core.link.malformed += 1,
                Some(Inbound::Rejected(v)) => core.on_rejected(clock.wall_s(), v),
                Some(Inbound::Down(why)) => core.on_link_down(&why),
                Some(Inbound::Up) => core.on_link_up(),
                None => return Err(LiveError::LinkTask),
            },
            _ = heartbeat.tick() => core.heartbeat(),
            _ = tick.tick() => {
                core.on_tick(clock.wall_s());
                if let Some(s) = saver.as_mut() {
                    s.reap().await;
                }
            }
            _ = status.tick() => report_status(&core, &cfg, saver.as_ref(), &mut status_throttle),
            _ = save.tick(), if saver.is_some() => {
                if let Some(s) = saver.as_mut() {
                    s.periodic(core.bridge.snapshot()).await;
                }
            }
        }
        if let Some(text) = core.take_unsaved_settings() {
            save_settings(&mut core, saver.as_ref(), &text);
        }
        for o in core.out.drain(..) {
            match out_tx.try_send(o) {
                Ok(()) => {}
                // A stale heading is worth nothing: drop rather than queue.
                Err(mpsc::error::TrySendError::Full(_)) => core.link.dropped_out += 1,
                Err(mpsc::error::TrySendError::Closed(_)) => return Err(LiveError::LinkTask),
            }
        }
    }
    tracing::info!("shutting down");
    let mut summary = core.summary();
    summary.restored = restored;
    if let Some(s) = saver.as_mut() {
        s.last(core.bridge.snapshot()).await;
        summary.saves = s.saves;
        summary.failed_saves = s.failed;
        summary.save_fault_reports = s.fault_reports;
    }
    report_status(&core, &cfg, saver.as_ref(), &mut status_throttle);
    Ok(summary)
}

/// Keeps what the ground station set; a failure is told to it (the value
/// holds until the restart).
fn save_settings(core: &mut LiveCore, saver: Option<&Saver>, text: &str) {
    let Some(saver) = saver else { return };
    if let Err(e) = saver.store.save_overrides(text) {
        tracing::warn!("cannot keep the settings set from the ground station: {e}");
        core.bridge.tell(crate::core::notices::Notice::new(
            crate::core::notices::Severity::Warning,
            "settings not saved: state dir fails",
        ));
    }
}

fn report_status(core: &LiveCore, cfg: &Config, saver: Option<&Saver>, throttle: &mut Throttle) {
    let mut s = core.status();
    if let Some(sv) = saver {
        s.saves = sv.saves;
        s.failed_saves = sv.failed;
        s.state_fault = sv.fault.clone();
    }
    tracing::info!(
        "status: link {}, GPS {}, trained {} samples, innovation RMS {}, magnetometer delay {:.0} ms, {}, {} headings sent, {} received ({} malformed, {} unsigned and {} badly signed dropped)",
        s.link,
        s.gps,
        s.training_samples,
        s.innovation_rms_deg
            .map_or("-".to_string(), |v| format!("{v:.2}°")),
        s.mag_delay_ms,
        match &s.not_ready {
            None => "ready".to_string(),
            Some(why) => format!("not ready ({why})"),
        },
        s.sent,
        s.received,
        s.malformed,
        s.unsigned_dropped,
        s.bad_signature_dropped
    );
    if let Some(p) = &cfg.state.status_file {
        // A few hundred bytes every 10 s, one fsync: blocking the runtime
        // for it is cheaper than a thread.
        let r = serde_json::to_string(&s)
            .map_err(std::io::Error::other)
            .and_then(|j| store::write_atomic(p, (j + "\n").as_bytes(), &store::SyncWriter));
        if let Err(e) = r {
            if throttle.ready() {
                tracing::warn!(
                    "{}: cannot write the status file: {e} (reported at most once a minute)",
                    p.display()
                );
            }
        }
    }
}

/// Completes on SIGINT or SIGTERM.
pub async fn signals() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    r = tokio::signal::ctrl_c() => if r.is_err() { std::future::pending::<()>().await },
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                if tokio::signal::ctrl_c().await.is_err() {
                    std::future::pending::<()>().await;
                }
            }
        }
    }
    #[cfg(not(unix))]
    {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}
