//! The command line: `demo`, `replay`, `simulate`, `distort`.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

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
    Demo,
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
    },
    /// Writes a simulated ArduPilot-like telemetry log with SIMSTATE truth.
    Simulate {
        #[arg(long)]
        scenario: Scenario,
        #[arg(long)]
        seconds: Option<f64>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long = "outage", value_name = "START:END", value_parser = replay::parse_window)]
        outages: Vec<(f64, f64)>,
        #[arg(long)]
        out: PathBuf,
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
    },
}

fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::embedded()),
    }
}

/// The log `demo` replays, and the outage it masks.
pub const DEMO_LOG: &str = "sitl-logs/car-loop_seed1.tlog";
pub const DEMO_OUTAGE: (f64, f64) = (480.0, 600.0);

fn demo() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bundled = if std::env::current_dir().is_ok_and(|d| d == root) {
        PathBuf::from(DEMO_LOG)
    } else {
        root.join(DEMO_LOG)
    };
    let (log, _tmp) = if bundled.is_file() {
        (bundled, None)
    } else {
        // An installed binary has no checkout beside it: simulate the same log.
        let dir = std::env::temp_dir().join(format!("magbridge-demo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
        let p = dir.join("car-loop_seed1.tlog");
        simulate(Scenario::CarLoop, None, 1, Vec::new(), &p)?;
        (p, Some(dir))
    };
    println!(
        "magbridge demo: replaying {} with GPS masked from {} s to {} s\n",
        log.display(),
        DEMO_OUTAGE.0,
        DEMO_OUTAGE.1
    );
    let opts = ReplayOptions {
        outages: vec![DEMO_OUTAGE],
        progress: true,
        ..Default::default()
    };
    let report = replay::replay(&Config::embedded(), &log, &opts)?;
    print!("{}", report.human());
    if let Some(dir) = _tmp {
        std::fs::remove_dir_all(dir).ok();
    }
    Ok(())
}

fn simulate(
    scenario: Scenario,
    seconds: Option<f64>,
    seed: u64,
    outages: Vec<(f64, f64)>,
    out: &Path,
) -> anyhow::Result<sim::SimSummary> {
    let opts = SimOptions {
        scenario,
        seconds,
        seed,
        outages,
    };
    let tmp = out.with_extension("tlog.partial");
    let file = File::create(&tmp).with_context(|| tmp.display().to_string())?;
    let mut w = TlogWriter::new(BufWriter::new(file));
    let summary = sim::simulate(&opts, &mut w).map_err(|e| anyhow!("{}: {e}", out.display()))?;
    w.finish()
        .and_then(|f| f.into_inner().map_err(|e| e.into_error()))
        .and_then(|f| f.sync_all())
        .with_context(|| tmp.display().to_string())?;
    std::fs::rename(&tmp, out).with_context(|| out.display().to_string())?;
    Ok(summary)
}

/// Runs one command.
///
/// # Errors
/// Anything a person must fix: a bad file, flag or config value.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo => demo(),
        Command::Replay {
            log,
            config,
            outages,
            report,
            sent,
            csv,
            plot,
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
            let r = replay::replay(&cfg, &log, &opts)?;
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
            out,
        } => {
            let s = simulate(scenario, seconds, seed, outages, &out)?;
            println!("{}: {}", out.display(), serde_json::to_string(&s)?);
            Ok(())
        }
        Command::Distort {
            input,
            out,
            hard,
            soft,
        } => {
            let h = crate::distort::parse_hard(&hard).map_err(|e| anyhow!("--hard {e}"))?;
            let s = crate::distort::parse_soft(&soft).map_err(|e| anyhow!("--soft {e}"))?;
            if input.is_dir() {
                return Err(anyhow!(
                    "{}: is a directory, expected a .tlog file",
                    input.display()
                ));
            }
            let r = File::open(&input).with_context(|| input.display().to_string())?;
            let tmp = out.with_extension("tlog.partial");
            let w = File::create(&tmp).with_context(|| tmp.display().to_string())?;
            let stats =
                crate::distort::distort(std::io::BufReader::new(r), BufWriter::new(w), h, s)
                    .map_err(|e| anyhow!("{}: {e}", input.display()))?;
            std::fs::rename(&tmp, &out).with_context(|| out.display().to_string())?;
            println!("{}: {stats:?}", out.display());
            Ok(())
        }
    }
}
