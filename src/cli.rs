//! The command line: `demo`, `run`, `check`, `replay`, `simulate`, `evaluate`, `distort`,
//! `params`.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{anyhow, Context};
use clap::{Parser, Subcommand};

use crate::config::Config;
use crate::replay::{self, ReplayOptions};
use crate::sim::{self, Scenario, SimOptions};
use crate::tlog::TlogWriter;

#[derive(Debug, Parser)]
#[command(
    name = "magbridge",
    version,
    about = "A learned magnetometer heading for the autopilot when GPS is lost"
)]
pub struct Cli {
    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Replays a bundled simulated car loop with a GPS outage and prints the summary.
    Demo {
        /// A ground station listening on HOST:PORT (as SITL's `--out`) gets the
        /// autopilot's telemetry and magbridge's messages, and may set magbridge's
        /// parameters through the autopilot.
        #[arg(long, value_name = "HOST:PORT")]
        gcs: Option<std::net::SocketAddr>,
        /// State directory for the bridge (parameters set from the ground station are kept there).
        #[arg(long)]
        state_dir: Option<PathBuf>,
    },
    /// Runs the live bridge on a MAVLink link to the autopilot until SIGINT or SIGTERM.
    Run {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Connection URL (overrides link.connect): udpin:HOST:PORT, udpout:HOST:PORT,
        /// tcpin:HOST:PORT, tcpout:HOST:PORT, serial:PATH:BAUD.
        #[arg(long)]
        connect: Option<String>,
        /// State directory (overrides state.dir).
        #[arg(long)]
        state_dir: Option<PathBuf>,
    },
    /// Checks that the autopilot is set up to use magbridge's heading: prints each
    /// parameter as ok or the value to set; exit 0 all well, 1 findings, 2 link or config error.
    Check {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Connection URL (overrides link.connect).
        #[arg(long)]
        connect: Option<String>,
    },
    /// Replays a recorded telemetry log and reports how good the heading would have been.
    Replay {
        log: PathBuf,
        #[arg(long)]
        config: Option<PathBuf>,
        /// GPS counts as lost in this window, seconds from the first record (repeatable).
        #[arg(long = "outage", value_name = "START:END", value_parser = replay::parse_window)]
        outages: Vec<(f64, f64)>,
        /// JSON report.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Every message the bridge would send, as a tlog.
        #[arg(long)]
        sent: Option<PathBuf>,
        /// One row per magnetometer sample.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// SVG of heading and errors over time.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Save what was learned by the log's end here, as `run` would
        /// (state.json, written atomically), e.g. for `params`.
        #[arg(long, value_name = "DIR")]
        save_state: Option<PathBuf>,
    },
    /// Writes a simulated ArduPilot-like telemetry log with SIMSTATE truth
    /// (or, with `--format bin`, an onboard log with SIM truth).
    Simulate {
        #[arg(long)]
        scenario: Scenario,
        #[arg(long)]
        seconds: Option<f64>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long = "outage", value_name = "START:END", value_parser = replay::parse_window)]
        outages: Vec<(f64, f64)>,
        /// A local field disturbance peaking at MG milligauss (north-east, 45° up).
        #[arg(long = "anomaly", value_name = "START:END:MG", value_parser = sim::Anomaly::parse)]
        anomalies: Vec<sim::Anomaly>,
        /// What makes ATTITUDE: `simple` (truth plus small errors) or `ekf3`
        /// (a model of ArduPilot's EKF3: compass error by manoeuvre, roll and
        /// pitch drift without GPS, SITL's drifting gyro).
        #[arg(long, default_value = "simple")]
        autopilot: sim::AutopilotKind,
        /// Compass sample rate, Hz (ArduPilot: 10); absent: a fresh field in every RAW_IMU.
        #[arg(long)]
        mag_rate_hz: Option<f64>,
        /// How much older the field in RAW_IMU is than its time_usec, ms (with --mag-rate-hz;
        /// ArduPilot SITL: about 100).
        #[arg(long, default_value_t = 0.0)]
        mag_delay_ms: f64,
        /// With `--autopilot ekf3`: a random walk of the gyro bias, rad/s/√s
        /// (e.g. 4.5e-4), instead of SITL's drift.
        #[arg(long, value_name = "RAD_S_SQRT_S")]
        gyro_walk: Option<f64>,
        /// With `--autopilot simple`: σ of ATTITUDE's yaw error while GPS is
        /// healthy, degrees (a Gauss–Markov process of 20 s; default 0.4; 0: a
        /// perfect reference).
        #[arg(long, value_name = "DEG")]
        attitude_yaw_error_deg: Option<f64>,
        /// σ of the magnetometer's slow drift on each axis, mG (default: the
        /// scenario's, 1.5–2; 0: none).
        #[arg(long, value_name = "MG")]
        mag_drift_mg: Option<f64>,
        /// `tlog` (telemetry, MAVLink) or `bin` (ArduPilot's onboard DataFlash log).
        #[arg(long, value_enum, default_value_t = LogFormat::Tlog)]
        format: LogFormat,
        #[arg(long)]
        out: PathBuf,
    },
    /// Replays each log with each model and prints a table of outage errors.
    Evaluate {
        #[arg(required = true)]
        logs: Vec<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Comma-separated models (default: all).
        #[arg(long)]
        models: Option<String>,
        /// Share of the log masked as an outage where the log has none.
        #[arg(long, default_value_t = 0.3, value_parser = parse_share)]
        mask_tail: f64,
        /// Every row as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Copies a log applying m' = S·m + h to every magnetometer vector.
    Distort {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Hard iron X,Y,Z in milligauss.
        #[arg(long, default_value = "0,0,0", allow_hyphen_values = true)]
        hard: String,
        /// Soft iron matrix "a,b,c;d,e,f;g,h,i".
        #[arg(long, default_value = "1,0,0;0,1,0;0,0,1", allow_hyphen_values = true)]
        soft: String,
        /// Current term X,Y,Z in milligauss per ampere of SYS_STATUS current.
        #[arg(long, default_value = "0,0,0", allow_hyphen_values = true)]
        current: String,
    },
    /// Writes the `field` model's calibration, composed with the autopilot's
    /// own, as ArduPilot COMPASS_* parameters (Mission Planner .param).
    Params {
        /// The state directory of `run` or `replay --save-state`.
        #[arg(long)]
        state_dir: PathBuf,
        /// The .param file to write; standard output without it.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Compose with no autopilot calibration where the state holds none
        /// (an autopilot whose COMPASS_OFS/DIA/ODI/MOT are all unset).
        #[arg(long)]
        assume_uncalibrated: bool,
    },
}

/// What `simulate` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Tlog,
    Bin,
}

fn parse_share(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v < 1.0 => Ok(v),
        _ => Err(format!("{s:?}: must be a share between 0 and 1, e.g. 0.3")),
    }
}

fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::embedded()),
    }
}

/// The demo's simulated autopilot: the car loop with a real GPS outage (fix
/// lost) from 480 s to 560 s, played this many times faster than real time.
pub const DEMO_OUTAGE: (f64, f64) = (480.0, 560.0);
pub const DEMO_SPEED: f64 = 40.0;

/// When the demo's pilot first asks the rover to arm, log s.
pub const DEMO_ARM_AFTER_S: f64 = 30.0;

/// The demo: the simulator plays an ArduPilot rover over loopback UDP, the
/// real live bridge (`live::run`) talks to it, and what the bridge sends
/// reaches the simulator's EKF3-like autopilot, whose ATTITUDE is scored.
fn demo(gcs: Option<std::net::SocketAddr>, state_dir: Option<PathBuf>) -> anyhow::Result<()> {
    let opts = SimOptions {
        scenario: Scenario::CarLoop,
        seconds: None,
        seed: 1,
        outages: vec![DEMO_OUTAGE],
        autopilot: sim::AutopilotKind::Ekf3,
        ..Default::default()
    };
    let simulator = sim::Simulator::new(&opts).map_err(|e| anyhow!("simulator: {e}"))?;
    let mut cfg = Config::embedded();
    cfg.output.switch_source_set = true;
    cfg.state.dir = state_dir;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let sopts = crate::sim::standin::StandinOptions {
        speed: DEMO_SPEED,
        arm_after_s: Some(DEMO_ARM_AFTER_S),
        gcs,
        ..Default::default()
    };
    let (report, summary) = rt.block_on(crate::sim::standin::play_sim_to_run(
        simulator,
        cfg,
        &sopts,
        |addr| {
            println!(
                "magbridge demo: a simulated ArduPilot rover (car loop, 600 s, GPS lost {}–{} s, \
                 an EKF3-like autopilot) plays over UDP {addr} at {DEMO_SPEED}× real time; \
                 `magbridge run` talks to it\n",
                DEMO_OUTAGE.0, DEMO_OUTAGE.1
            );
            if let Some(g) = gcs {
                println!(
                    "  a ground station on {g} gets the telemetry; magbridge is component 197 \
                     (its MB_* parameters)\n"
                );
            }
        },
    ))?;
    print!("{}", demo_summary(&report, &summary));
    Ok(())
}

fn demo_summary(r: &crate::sim::standin::StandinReport, s: &crate::live::RunSummary) -> String {
    use std::fmt::Write as _;
    let mut o = String::new();
    let ours: Vec<_> = r.heartbeats.iter().filter(|h| h.1 == 197).collect();
    let _ = writeln!(
        o,
        "  {} records played over {:.1} s of log in {:.1} s; the bridge sent {} heartbeats \
         (component 197, type {}), asked for messages {:?}",
        r.records_played,
        r.log_duration_s,
        r.wall_s,
        ours.len(),
        ours.first().map_or(0, |h| h.2),
        r.interval_requests.iter().map(|q| q.0).collect::<Vec<_>>()
    );
    let _ = writeln!(
        o,
        "  trained on {} samples, innovation RMS {}, {}",
        s.training_samples,
        s.innovation_rms_deg
            .map_or("-".into(), |v| format!("{v:.2}°")),
        if s.ready { "ready" } else { "not ready" }
    );
    let fmt = |e: &crate::replay::report::ErrorStats| {
        let m = e.summary();
        match (m.rms, m.max_abs) {
            (Some(rms), Some(max)) => format!("{rms:.2}° / {max:.2}°   (n = {})", m.n),
            _ => "-".into(),
        }
    };
    let _ = writeln!(
        o,
        "  heading error against the simulator's truth (RMS / max):"
    );
    let _ = writeln!(
        o,
        "    GPS outage   magnetometer, uncompensated   {}",
        fmt(&r.raw_outage)
    );
    let _ = writeln!(
        o,
        "                 autopilot's own yaw            {}",
        fmt(&r.autopilot_outage)
    );
    let _ = writeln!(
        o,
        "                   first 60 s / last 60 s       {}  |  {}",
        fmt(&r.autopilot_outage_first_60_s),
        fmt(&r.autopilot_outage_last_60_s)
    );
    // Headings go on until GPS is healthy again (EKF3's 10 s of good reports), so
    // each outage is scored up to the next one.
    for (k, &(a, b)) in r.gps_outages.iter().enumerate() {
        let until = r.gps_outages.get(k + 1).map_or(f64::INFINITY, |n| n.0);
        let e = r.heading_errors((a, until));
        let _ = writeln!(
            o,
            "                 sent by magbridge              {}",
            fmt(&e)
        );
        let sent: Vec<f64> = r
            .headings
            .iter()
            .filter(|h| h.log_s >= a && h.log_s < until)
            .map(|h| h.log_s)
            .collect();
        let span = match (sent.first(), sent.last()) {
            (Some(f), Some(l)) if l > f => l - f,
            _ => f64::NAN,
        };
        let sets: Vec<String> = r
            .source_sets
            .iter()
            .map(|(t, set)| format!("set {set} at {t:.1} s"))
            .collect();
        let _ = writeln!(
            o,
            "  GPS outage {a:.1}–{b:.1} s: {} headings sent ({:.1} Hz of log time, until GPS was healthy again); EKF source {}",
            sent.len(),
            sent.len() as f64 / span,
            if sets.is_empty() {
                "not switched".to_string()
            } else {
                sets.join(", ")
            }
        );
    }
    if let Some(a) = &r.autopilot {
        let v = a.vpe_counts;
        let _ = writeln!(
            o,
            "  the autopilot: {} headings fused, {} aligned at the switch, {} rejected by its gate, \
             {} ignored on set 1; {} yaw resets; on set {} at the end",
            v.fused, v.aligned, v.rejected, v.ignored, a.yaw_resets, a.source_set
        );
    }
    if let Some(&(t, _)) = r.arming.first() {
        let refused = r.arming.iter().filter(|a| !a.1).count();
        let _ = writeln!(
            o,
            "  arming (asked from {t:.0} s): {}",
            match r.arming.iter().find(|a| a.1) {
                Some(&(ok, _)) => format!("armed at {ok:.1} s after {refused} refusals"),
                None => format!("refused {refused} times (PreArm: VisOdom: not healthy)"),
            }
        );
    }
    o
}

fn simulate(opts: &SimOptions, format: LogFormat, out: &Path) -> anyhow::Result<sim::SimSummary> {
    let tmp = out.with_extension(match format {
        LogFormat::Tlog => "tlog.partial",
        LogFormat::Bin => "bin.partial",
    });
    let file = File::create(&tmp).with_context(|| tmp.display().to_string())?;
    let sim_err = |e: sim::SimError| anyhow!("{}: {e}", out.display());
    let (summary, written) = match format {
        LogFormat::Tlog => {
            let mut w = TlogWriter::new(BufWriter::new(file));
            let summary = sim::simulate(opts, &mut w).map_err(sim_err)?;
            (summary, w.finish())
        }
        LogFormat::Bin => {
            let (summary, w) = sim::simulate_bin(opts, BufWriter::new(file)).map_err(sim_err)?;
            (summary, Ok(w))
        }
    };
    written
        .and_then(|f| f.into_inner().map_err(|e| e.into_error()))
        .and_then(|f| f.sync_all())
        .with_context(|| tmp.display().to_string())?;
    std::fs::rename(&tmp, out).with_context(|| out.display().to_string())?;
    Ok(summary)
}

/// `magbridge check`: 0 when all is well, 1 with findings.
fn check(config: Option<&Path>, connect: Option<String>) -> anyhow::Result<ExitCode> {
    // What `run` would use, the ground station's settings included.
    let mut cfg =
        crate::config::overrides::Overrides::applied_from_state_dir(&load_config(config)?)?;
    if let Some(c) = connect {
        cfg.link.connect = c;
    }
    let url = cfg.link.connect.clone();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let report = rt.block_on(crate::live::check::check(&cfg, &url))?;
    print!("{}", report.text());
    Ok(if report.findings() == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// Runs one command; the exit code for success (`check` has two).
///
/// # Errors
/// Anything a person must fix: a bad file, flag or config value, a link
/// that cannot be opened.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    if let Command::Check { config, connect } = cli.command {
        return check(config.as_deref(), connect);
    }
    run_other(cli).map(|()| ExitCode::SUCCESS)
}

fn run_other(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Check { .. } => Ok(()),
        Command::Demo { gcs, state_dir } => demo(gcs, state_dir),
        Command::Run {
            config,
            connect,
            state_dir,
        } => {
            let mut cfg = load_config(config.as_deref())?;
            if let Some(c) = connect {
                cfg.link.connect = c;
            }
            if let Some(d) = state_dir {
                cfg.state.dir = Some(d);
            }
            let url = cfg.link.connect.clone();
            // One thread is plenty for a few hundred messages a second, and
            // leaves the companion computer's other cores alone.
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("cannot start the async runtime")?;
            rt.block_on(crate::live::run(cfg, &url, crate::live::signals()))?;
            Ok(())
        }
        Command::Replay {
            log,
            config,
            outages,
            report,
            sent,
            csv,
            plot,
            save_state,
        } => {
            let cfg = load_config(config.as_deref())?;
            let opts = ReplayOptions {
                outages,
                report: report.clone(),
                sent,
                csv,
                plot,
                progress: true,
            };
            let (r, state) = replay::replay_and_learn(&cfg, &log, &opts)?;
            if let Some(dir) = &save_state {
                crate::live::store::StateStore::open(dir)?.save(&state)?;
            }
            if let Some(p) = &report {
                replay::write_report(&r, p)?;
            }
            print!("{}", r.human());
            Ok(())
        }
        Command::Simulate {
            scenario,
            seconds,
            seed,
            outages,
            anomalies,
            autopilot,
            mag_rate_hz,
            mag_delay_ms,
            gyro_walk,
            attitude_yaw_error_deg,
            mag_drift_mg,
            format,
            out,
        } => {
            let opts = SimOptions {
                scenario,
                seconds,
                seed,
                outages,
                anomalies,
                autopilot,
                ekf3: None,
                mag_rate_hz,
                mag_delay_ms,
                gyro: gyro_walk.map_or(sim::GyroError::Sitl, |rad_s_sqrt_s| sim::GyroError::Walk {
                    rad_s_sqrt_s,
                }),
                attitude_yaw_error_deg,
                mag_drift_mgauss: mag_drift_mg,
            };
            let s = simulate(&opts, format, &out)?;
            println!("{}: {}", out.display(), serde_json::to_string(&s)?);
            Ok(())
        }
        Command::Evaluate {
            logs,
            config,
            models,
            mask_tail,
            json,
        } => {
            let cfg = load_config(config.as_deref())?;
            let models = match models {
                Some(m) => crate::replay::evaluate::parse_models(&m)
                    .map_err(|e| anyhow!("--models {e}"))?,
                None => crate::config::ModelKind::ALL.to_vec(),
            };
            let rows = crate::replay::evaluate::evaluate(&cfg, &logs, &models, mask_tail)?;
            if let Some(p) = json {
                let text = serde_json::to_string_pretty(&rows)?;
                std::fs::write(&p, text + "\n").with_context(|| p.display().to_string())?;
            }
            print!("{}", crate::replay::evaluate::table(&rows));
            Ok(())
        }
        Command::Distort {
            input,
            out,
            hard,
            soft,
            current,
        } => {
            let h = crate::tlog::distort::parse_hard(&hard).map_err(|e| anyhow!("--hard {e}"))?;
            let c = crate::tlog::distort::parse_hard(&current).map_err(|e| {
                anyhow!(
                    "--current {}",
                    e.replace("milligauss", "milligauss per ampere")
                )
            })?;
            let s = crate::tlog::distort::parse_soft(&soft).map_err(|e| anyhow!("--soft {e}"))?;
            if input.is_dir() {
                return Err(anyhow!(
                    "{}: is a directory, expected a .tlog file",
                    input.display()
                ));
            }
            let r = File::open(&input).with_context(|| input.display().to_string())?;
            let tmp = out.with_extension("tlog.partial");
            let w = File::create(&tmp).with_context(|| tmp.display().to_string())?;
            let stats = crate::tlog::distort::distort_with_current(
                std::io::BufReader::new(r),
                BufWriter::new(w),
                h,
                s,
                c,
            )
            .map_err(|e| anyhow!("{}: {e}", input.display()))?;
            std::fs::rename(&tmp, &out).with_context(|| out.display().to_string())?;
            println!("{}: {stats:?}", out.display());
            Ok(())
        }
        Command::Params {
            state_dir,
            out,
            assume_uncalibrated,
        } => params(&state_dir, out.as_deref(), assume_uncalibrated),
    }
}

/// `magbridge params`: the saved field calibration as ArduPilot parameters.
fn params(state_dir: &Path, out: Option<&Path>, assume_uncalibrated: bool) -> anyhow::Result<()> {
    use crate::core::compass_cal::{self, ApCompassCal};
    use crate::estimator::samples::CompassId;
    let store = crate::live::store::StateStore::new(
        state_dir,
        std::sync::Arc::new(crate::live::store::SyncWriter),
    );
    let path = store.path();
    let state = store.load()?.ok_or_else(|| {
        anyhow!(
            "{}: no saved state; `magbridge run --state-dir {dir}` or `magbridge replay LOG --save-state {dir}` makes one",
            path.display(),
            dir = state_dir.display()
        )
    })?;
    let field = state.model.field().ok_or_else(|| {
        anyhow!(
            "{}: the saved model is {:?}; only `field` and `hybrid` learn a calibration ([compensator] model)",
            path.display(),
            state.model.name()
        )
    })?;
    let (learned, vertical) = field.learned_where_observed().ok_or_else(|| {
        anyhow!(
            "{}: the field model has learned no calibration yet",
            path.display()
        )
    })?;
    let compass = state.compass.unwrap_or(CompassId::RawImu);
    if compass_cal::instance_suffix(compass).is_none() {
        return Err(anyhow!(
            "{}: the model was trained on {compass:?}, not an ArduPilot compass",
            path.display()
        ));
    }
    let (current, composed_with) = match compass_cal::from_params(compass, &state.compass_params) {
        Ok(c) => (c, "the autopilot's own calibration as it reported it".to_string()),
        Err(_) if assume_uncalibrated => (
            ApCompassCal::NONE,
            "no autopilot calibration (--assume-uncalibrated)".to_string(),
        ),
        Err(missing) => {
            return Err(anyhow!(
                "{}: the autopilot's compass calibration is not in the state (missing {}); connect `magbridge run` to the autopilot once, replay a tlog that holds its parameters, or pass --assume-uncalibrated if it applies none",
                path.display(),
                missing.join(", ")
            ))
        }
    };
    let composed = compass_cal::compose(&current, &learned, field.current_learned())
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let mut header = vec![
        format!(
            "magbridge {}: the field model's calibration",
            env!("CARGO_PKG_VERSION")
        ),
        format!(
            "from {} ({} samples learned)",
            path.display(),
            field.stats().accepted
        ),
        format!("composed with {composed_with}"),
    ];
    if !vertical {
        header.push(
            "the vehicle never tilted enough to show the vertical: the z axis keeps the autopilot's calibration"
                .into(),
        );
    }
    if !field.current_learned() {
        header.push("the current never varied enough: no current term learned".into());
    }
    let text = compass_cal::param_file(compass, &composed, &header);
    match out {
        Some(p) => {
            crate::live::store::write_atomic(p, text.as_bytes(), &crate::live::store::SyncWriter)
                .with_context(|| p.display().to_string())?;
            for w in &composed.warnings {
                eprintln!("warning: {w}");
            }
            println!("{}: written", p.display());
        }
        None => print!("{text}"),
    }
    Ok(())
}
