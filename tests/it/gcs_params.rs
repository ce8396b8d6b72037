//! magbridge's settings from a ground station: a GCS on the stand-in
//! autopilot's second port lists, reads and sets our `MB_*` parameters,
//! routed through the autopilot as ArduPilot routes between its ports; a
//! set value takes effect and survives a restart.

use std::net::SocketAddr;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    MavMessage, MavParamType, HEARTBEAT_DATA, PARAM_REQUEST_LIST_DATA, PARAM_REQUEST_READ_DATA,
    PARAM_SET_DATA, PARAM_VALUE_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use tokio::net::UdpSocket;
use tokio::time::Instant;

use magbridge::config::overrides::SETTINGS;
use magbridge::config::Config;
use magbridge::sim::standin::{play_to_run, StandinOptions, StandinReport};
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::Frame;

const OURS: u8 = 197;

/// A ground station: ours is system 255, component 190 (Mission Planner's).
struct Gcs {
    socket: UdpSocket,
    autopilot: Option<SocketAddr>,
    sequence: u8,
}

impl Gcs {
    async fn bind() -> (Gcs, SocketAddr) {
        let socket = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let addr = socket.local_addr().unwrap();
        (
            Gcs {
                socket,
                autopilot: None,
                sequence: 0,
            },
            addr,
        )
    }

    /// The next message within `timeout`.
    async fn recv(&mut self, timeout: Duration) -> Option<(MavHeader, MavMessage)> {
        let mut buf = [0u8; 512];
        let (n, from) = tokio::time::timeout(timeout, self.socket.recv_from(&mut buf))
            .await
            .ok()?
            .ok()?;
        self.autopilot.get_or_insert(from);
        let f = Frame::from_bytes_unchecked(&buf[..n]);
        Some((f.header(), f.parse().ok()?))
    }

    /// Waits up to `timeout` for a message `pick` takes.
    async fn until<T>(
        &mut self,
        timeout: Duration,
        mut pick: impl FnMut(&MavHeader, &MavMessage) -> Option<T>,
    ) -> Option<T> {
        let end = Instant::now() + timeout;
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            if let Some((h, m)) = self.recv(left).await {
                if let Some(t) = pick(&h, &m) {
                    return Some(t);
                }
            }
        }
        None
    }

    async fn send(&mut self, msg: MavMessage) {
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let f = Frame::encode(MavlinkVersion::V2, header, &msg);
        let to = self.autopilot.expect("the autopilot talked first");
        self.socket.send_to(f.as_bytes(), to).await.unwrap();
    }

    async fn heartbeat(&mut self) {
        self.send(MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()))
            .await;
    }

    async fn read(&mut self, name: &str) -> Option<PARAM_VALUE_DATA> {
        self.send(MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: OURS,
            param_id: name.into(),
        }))
        .await;
        self.until(Duration::from_secs(3), |h, m| our_value(h, m, name))
            .await
    }

    async fn set(&mut self, name: &str, value: f32, t: MavParamType) -> Option<PARAM_VALUE_DATA> {
        self.send(MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: OURS,
            param_id: name.into(),
            param_type: t,
        }))
        .await;
        self.until(Duration::from_secs(3), |h, m| our_value(h, m, name))
            .await
    }
}

fn our_value(h: &MavHeader, m: &MavMessage, name: &str) -> Option<PARAM_VALUE_DATA> {
    match m {
        MavMessage::PARAM_VALUE(v)
            if h.component_id == OURS && v.param_id.to_str().ok() == Some(name) =>
        {
            Some(v.clone())
        }
        _ => None,
    }
}

fn simulated(seconds: f64) -> Vec<(u64, Frame)> {
    sim::records(&SimOptions {
        scenario: Scenario::CarLoop,
        seconds: Some(seconds),
        seed: 1,
        ..Default::default()
    })
    .unwrap()
}

/// Plays a car loop to a real `run` (state in `dir`) with `gcs` on the
/// autopilot's second port, while `session` talks to it.
async fn fly<F, T>(dir: &std::path::Path, seconds: f64, session: F) -> (StandinReport, T)
where
    F: FnOnce(Gcs) -> std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send>>,
    T: Send + 'static,
{
    let (gcs, addr) = Gcs::bind().await;
    let mut cfg = Config::embedded();
    cfg.state.dir = Some(dir.to_owned());
    let opts = StandinOptions {
        speed: 30.0,
        gcs: Some(addr),
        ..Default::default()
    };
    let records = simulated(seconds);
    let run = tokio::spawn(async move { play_to_run(records, cfg, &opts, |_| {}).await });
    let seen = tokio::spawn(session(gcs)).await.unwrap();
    let (report, _) = match run.await.unwrap() {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    (report, seen)
}

/// Headings and keep-alives per second of log time in `window`.
fn output_rate_hz(r: &StandinReport, window: (f64, f64)) -> f64 {
    let n = r
        .headings
        .iter()
        .map(|h| h.log_s)
        .chain(r.keepalives.iter().map(|k| k.0))
        .filter(|&t| t >= window.0 && t < window.1)
        .count();
    n as f64 / (window.1 - window.0)
}

#[derive(Debug, Default)]
struct Session {
    listed: Vec<PARAM_VALUE_DATA>,
    read: Option<PARAM_VALUE_DATA>,
    set: Option<PARAM_VALUE_DATA>,
    refused: Option<PARAM_VALUE_DATA>,
    refusal: Option<String>,
    model_set: Option<PARAM_VALUE_DATA>,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ground_station_lists_reads_and_sets_our_parameters_through_the_autopilot() {
    let dir = tempfile::tempdir().unwrap();
    let default_rate = Config::embedded().output.rate_hz;
    assert_eq!(default_rate, 10.0, "the rate check below assumes it");

    let (r, s) = fly(dir.path(), 300.0, |mut g| {
        Box::pin(async move {
            let mut s = Session::default();
            // The autopilot's telemetry reaches the ground station, and so
            // does our heartbeat, routed.
            let ours = g
                .until(Duration::from_secs(10), |h, m| {
                    matches!(m, MavMessage::HEARTBEAT(_) if h.component_id == OURS).then_some(())
                })
                .await;
            assert!(
                ours.is_some(),
                "no heartbeat of component {OURS} routed to the GCS"
            );
            g.heartbeat().await;
            // The whole list, as QGroundControl asks for it: every component.
            g.send(MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 0,
            }))
            .await;
            while s.listed.len() < SETTINGS.len() {
                let v = g
                    .until(Duration::from_secs(3), |h, m| match m {
                        MavMessage::PARAM_VALUE(v) if h.component_id == OURS => Some(v.clone()),
                        _ => None,
                    })
                    .await;
                match v {
                    Some(v) => s.listed.push(v),
                    None => break,
                }
            }
            s.read = g.read("MB_RATE_HZ").await;
            // 100 s of the autopilot's time at the default rate first.
            let mut first_ms = None;
            g.until(Duration::from_secs(20), |_, m| match m {
                MavMessage::ATTITUDE(a) => {
                    let first = *first_ms.get_or_insert(a.time_boot_ms);
                    (a.time_boot_ms >= first + 100_000).then_some(())
                }
                _ => None,
            })
            .await;
            s.set = g
                .set("MB_RATE_HZ", 5.0, MavParamType::MAV_PARAM_TYPE_REAL32)
                .await;
            g.send(MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: 80.0,
                target_system: 1,
                target_component: OURS,
                param_id: "MB_RATE_HZ".into(),
                param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
            }))
            .await;
            let mut refusal = None;
            s.refused = g
                .until(Duration::from_secs(3), |h, m| {
                    if let MavMessage::STATUSTEXT(t) = m {
                        if h.component_id == OURS {
                            refusal = t.text.to_str().ok().map(str::to_string);
                        }
                    }
                    our_value(h, m, "MB_RATE_HZ")
                })
                .await;
            s.refusal = refusal;
            s.model_set = g
                .set("MB_MODEL", 1.0, MavParamType::MAV_PARAM_TYPE_INT8)
                .await;
            s
        })
    })
    .await;

    // Listed: the count, and every index once, each named as the table says.
    assert_eq!(s.listed.len(), SETTINGS.len(), "{:?}", s.listed);
    let mut indices: Vec<u16> = s.listed.iter().map(|v| v.param_index).collect();
    indices.sort_unstable();
    assert_eq!(indices, (0..SETTINGS.len() as u16).collect::<Vec<_>>());
    for v in &s.listed {
        assert_eq!(v.param_count as usize, SETTINGS.len());
        assert_eq!(
            v.param_id.to_str().ok(),
            Some(SETTINGS[v.param_index as usize].name)
        );
    }
    let read = s.read.expect("MB_RATE_HZ read");
    assert_eq!(
        (read.param_value, read.param_type),
        (10.0, MavParamType::MAV_PARAM_TYPE_REAL32)
    );
    assert_eq!(s.set.map(|v| v.param_value), Some(5.0));
    // Out of range: the value kept, and why.
    assert_eq!(s.refused.map(|v| v.param_value), Some(5.0));
    assert_eq!(
        s.refusal.as_deref(),
        Some("MB_RATE_HZ 80 refused: between 1 and 50")
    );
    assert_eq!(s.model_set.map(|v| v.param_value), Some(1.0));
    let notes: Vec<&str> = r.statustexts.iter().map(|t| t.2.as_str()).collect();
    assert!(
        notes.contains(&"MB_MODEL applies at the next start"),
        "{notes:?}"
    );
    assert!(
        r.routed_to_bridge >= 5 && r.routed_to_gcs > 100,
        "{} {}",
        r.routed_to_bridge,
        r.routed_to_gcs
    );

    // Applied live: the output's rate halves once it is set (the model
    // change waits for the restart).
    let set_at = r
        .statustexts
        .iter()
        .find(|t| t.2 == "MB_MODEL applies at the next start")
        .map_or(f64::NAN, |t| t.0);
    assert!(
        set_at > 90.0 && set_at < 200.0,
        "set at {set_at:.0} s of log"
    );
    let before = output_rate_hz(&r, (5.0, set_at - 10.0));
    let after = output_rate_hz(&r, (set_at + 5.0, 290.0));
    assert!((before - 10.0).abs() < 1.0, "{before:.2} Hz before");
    assert!((after - 5.0).abs() < 0.5, "{after:.2} Hz after");

    // Kept: the overrides file, and a restart that starts with them.
    let text = std::fs::read_to_string(dir.path().join("overrides.toml")).unwrap();
    assert!(
        text.contains("rate_hz = 5.0") && text.contains("model = \"paper\""),
        "{text}"
    );
    let (r2, (rate, model)) = fly(dir.path(), 120.0, |mut g| {
        Box::pin(async move {
            g.until(Duration::from_secs(10), |h, m| {
                matches!(m, MavMessage::HEARTBEAT(_) if h.component_id == OURS).then_some(())
            })
            .await;
            g.heartbeat().await;
            (g.read("MB_RATE_HZ").await, g.read("MB_MODEL").await)
        })
    })
    .await;
    assert_eq!(rate.map(|v| v.param_value), Some(5.0));
    assert_eq!(model.map(|v| v.param_value), Some(1.0));
    let after_restart = output_rate_hz(&r2, (10.0, 110.0));
    println!(
        "output {before:.2} Hz before MB_RATE_HZ = 5 (set by {set_at:.0} s of log), {after:.2} Hz after, {after_restart:.2} Hz after the restart"
    );
    assert!(
        (after_restart - 5.0).abs() < 0.5,
        "{after_restart:.2} Hz after the restart"
    );
}
