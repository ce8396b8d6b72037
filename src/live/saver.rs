//! The saved state: the bridge to start with, and saving in the background.

use std::time::Duration;

use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::store::StateStore;
use super::FAULT_REPORT_EVERY_S;
use crate::config::Config;
use crate::core::bridge::Bridge;
use crate::core::state::StateError;

/// The bridge to start with: the saved one when `store` has a usable state,
/// else a fresh one. A state that is corrupt, of another version or does not
/// fit the configuration is renamed aside (kept) with one log line.
pub fn load_bridge(cfg: &Config, store: Option<&StateStore>) -> (Bridge, bool) {
    let Some(store) = store else {
        return (Bridge::new(cfg), false);
    };
    let path = store.path();
    let why = match store.load() {
        Ok(None) => {
            tracing::info!("{}: no saved state: starting fresh", path.display());
            return (Bridge::new(cfg), false);
        }
        Ok(Some(st)) => match Bridge::restore(cfg, st) {
            Ok(b) => {
                tracing::info!(
                    "{}: state restored ({} model, {})",
                    path.display(),
                    b.model_name(),
                    match b.readiness() {
                        Ok(()) => "ready".to_string(),
                        Err(why) => format!("not ready: {why}"),
                    }
                );
                return (b, true);
            }
            Err(e) => e,
        },
        Err(e @ StateError::Io { .. }) => {
            // Unreadable (permissions): not ours to move; the next save tells.
            tracing::warn!("{e}: starting fresh");
            return (Bridge::new(cfg), false);
        }
        Err(e) => e,
    };
    match store.set_aside(&why) {
        Ok(to) => tracing::warn!(
            "{}: {why}: set aside as {}, starting fresh",
            path.display(),
            to.display()
        ),
        Err(e) => tracing::warn!(
            "{}: {why}: starting fresh (cannot set it aside: {e})",
            path.display()
        ),
    }
    (Bridge::new(cfg), false)
}

/// Lets a persistent fault be reported at most once every
/// [`FAULT_REPORT_EVERY_S`] (tokio's clock, so paused-time tests see it).
#[derive(Debug, Default)]
pub(super) struct Throttle {
    last: Option<Instant>,
}

impl Throttle {
    pub(super) fn ready(&mut self) -> bool {
        let due = self
            .last
            .is_none_or(|t| t.elapsed() >= Duration::from_secs_f64(FAULT_REPORT_EVERY_S));
        if due {
            self.last = Some(Instant::now());
        }
        due
    }
}

/// Saves in the background so a slow disk (an SD card's fsync) never delays
/// a heading; one save at a time. A save that fails (a full, read-only or
/// deleted state dir) is retried at the next period; the fault is reported
/// at most once a minute and shown in the status until a save succeeds.
pub(super) struct Saver {
    pub(super) store: StateStore,
    pending: Option<JoinHandle<Result<(), StateError>>>,
    pub(super) saves: u64,
    pub(super) failed: u64,
    /// The last failure, while saves fail.
    pub(super) fault: Option<String>,
    /// Failed saves since the fault was last reported.
    unreported: u64,
    throttle: Throttle,
    pub(super) fault_reports: u64,
}

impl Saver {
    pub(super) fn new(store: StateStore) -> Self {
        Saver {
            store,
            pending: None,
            saves: 0,
            failed: 0,
            fault: None,
            unreported: 0,
            throttle: Throttle::default(),
            fault_reports: 0,
        }
    }

    /// Counts a background save that has finished, without waiting.
    pub(super) async fn reap(&mut self) {
        if self.pending.as_ref().is_some_and(|h| h.is_finished()) {
            self.finish_pending().await;
        }
    }

    async fn finish_pending(&mut self) {
        if let Some(h) = self.pending.take() {
            self.count(h.await.unwrap_or_else(|e| {
                Err(StateError::Io {
                    path: self.store.path(),
                    source: std::io::Error::other(e),
                })
            }));
        }
    }

    fn count(&mut self, r: Result<(), StateError>) {
        match r {
            Ok(()) => {
                self.saves += 1;
                if let Some(f) = self.fault.take() {
                    tracing::info!(
                        "{}: state saved again (the last of {} failed saves: {f})",
                        self.store.path().display(),
                        self.failed
                    );
                    self.unreported = 0;
                }
            }
            Err(e) => {
                self.failed += 1;
                self.unreported += 1;
                if self.throttle.ready() {
                    self.fault_reports += 1;
                    tracing::warn!(
                        "cannot save the state: {e} ({} failed saves since the last report; heading output goes on, saving is retried every state.save_every_s, this is reported at most once a minute)",
                        self.unreported
                    );
                    self.unreported = 0;
                }
                self.fault = Some(e.to_string());
            }
        }
    }

    pub(super) async fn periodic(&mut self, st: crate::core::state::BridgeState) {
        if self.pending.as_ref().is_some_and(|h| !h.is_finished()) {
            tracing::debug!("previous save still running: skipping this one");
            return;
        }
        self.finish_pending().await;
        let store = self.store.clone();
        self.pending = Some(tokio::task::spawn_blocking(move || store.save(&st)));
    }

    pub(super) async fn last(&mut self, st: crate::core::state::BridgeState) {
        self.finish_pending().await;
        let r = self.store.save(&st);
        if r.is_ok() {
            tracing::info!("{}: state saved", self.store.path().display());
        }
        self.count(r);
    }
}
