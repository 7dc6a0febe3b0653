//! The `emps` command: CAD to particles, and (later stages) the E-MPS solver.

mod bench;
mod case;
mod plot;
mod ranks;
mod render;
mod run;
mod shape;
mod surface;
mod voxelize;
mod wavemaker;
mod waves;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "emps", version, about = "Explicit MPS particle simulation of free-surface water hitting rigid bodies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Turn an STL solid into particles on a cubic lattice, and report what was found and lost.
    Voxelize(voxelize::VoxelizeArgs),
    /// Run a case file: snapshots, log, checkpoints and a summary in the output folder.
    Run(run::RunArgs),
    /// Draw the rigid bodies' trajectories of one or more runs into one PNG.
    Plot(plot::PlotArgs),
    /// Draw a run's snapshots as pictures (PNG, or an animated GIF), headless.
    Render(render::RenderArgs),
    /// Reconstruct the water's free surface of a run's snapshots (splashsurf), for ParaView and render.
    Surface(surface::SurfaceArgs),
    /// The waves a run's gauges saw: heights, periods, against the paddle's target; reflection.
    Waves(waves::WavesArgs),
    /// Validate a case file and print what it would create.
    Check(run::CheckArgs),
    /// Measure the solver's speed (particle-steps per second) on the standard 3D dam break.
    Bench(bench::BenchArgs),
    /// Generate a built-in shape as an STL file.
    #[command(subcommand)]
    Shape(shape::ShapeCommand),
}

fn main() -> ExitCode {
    // Behave like other command-line tools when the reader of stdout goes away (`emps ... | head`):
    // end quietly instead of failing on the next print.
    #[cfg(unix)]
    // SAFETY: setting a signal disposition to its default before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.use_stderr() => {
            // One line, like every other error of emps: clap's message with what it lists on the
            // lines below it (the missing <CASE>, say), without the usage hint.
            let text = e.to_string();
            let parts: Vec<&str> = text
                .lines()
                .take_while(|l| !l.starts_with("Usage:") && !l.starts_with("For more information"))
                .map(|l| l.trim())
                .filter(|l| !l.is_empty())
                .collect();
            let joined = parts.join(" ");
            let line = joined.trim_start_matches("error: ");
            eprintln!("emps: error: {line}");
            return ExitCode::from(EXIT_USAGE);
        }
        Err(e) => {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
    };
    let result = match cli.command {
        Command::Voxelize(args) => voxelize::run(args),
        Command::Shape(cmd) => shape::run(cmd),
        Command::Bench(args) => bench::run(args),
        Command::Run(args) => run::run(args),
        Command::Check(args) => run::check(args),
        Command::Plot(args) => plot::run(args),
        Command::Render(args) => render::run(args),
        Command::Surface(args) => surface::run(args),
        Command::Waves(args) => waves::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // A rank of a split run that stopped with rank 0, which said why.
        Err(e) if e.downcast_ref::<run::Stopped>().is_some() => ExitCode::from(e.downcast_ref::<run::Stopped>().map_or(1, |s| s.0)),
        Err(e) => {
            eprintln!("emps: error: {}", error_line(&e));
            if e.downcast_ref::<run::BlowUp>().is_some() {
                ExitCode::from(EXIT_BLOW_UP)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// An error and its causes on one line.
pub(crate) fn error_line(e: &anyhow::Error) -> String {
    let mut msg = format!("{e}");
    for cause in e.chain().skip(1) {
        // Errors that print their source already are not repeated.
        let c = cause.to_string();
        if !msg.ends_with(&c) {
            msg.push_str(&format!(": {c}"));
        }
    }
    msg
}

/// Exit codes (README): 0 done; 1 an error (bad input, a file that cannot be read or written);
/// 2 a command line clap cannot parse; 3 a run stopped by a blow-up (its last good state kept).
const EXIT_USAGE: u8 = 2;
pub(crate) const EXIT_BLOW_UP: u8 = 3;

/// Parses "X,Y,Z" into three finite numbers.
pub(crate) fn parse_triple(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!("expected three comma-separated numbers X,Y,Z, got '{s}'"));
    }
    let mut out = [0.0; 3];
    for (o, p) in out.iter_mut().zip(&parts) {
        let v: f64 = p.parse().map_err(|_| format!("'{p}' is not a number (expected X,Y,Z)"))?;
        if !v.is_finite() {
            return Err(format!("'{p}' is not finite (expected X,Y,Z)"));
        }
        *o = v;
    }
    Ok(out)
}

/// Parses a positive finite length.
pub(crate) fn parse_positive(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("'{s}' is not a number"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("{s} is not a positive finite number"));
    }
    Ok(v)
}

/// Memory the machine can still give, from /proc/meminfo (None where unknown).
pub(crate) fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
