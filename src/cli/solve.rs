//! `eapshape solve`: every frame of a tip track to a whole shape.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use super::{read_input, write_stdout, CliError, Format, GeometryArgs, MethodArgs, ProgressBar};
use crate::kinematics::Chain;
use crate::rates::TipRates;
use crate::report::ShapeReport;
use crate::solver::{self, SolveOptions};
use crate::track::TipTrack;

/// Arguments of `eapshape solve`.
#[derive(Debug, Args)]
pub struct SolveArgs {
    /// The tip track: CSV with header t,x,y (s, mm) or JSON
    /// {"t": [...], "x": [...], "y": [...]}; `-` reads stdin.
    track: PathBuf,
    #[command(flatten)]
    geometry: GeometryArgs,
    #[command(flatten)]
    method: MethodArgs,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    format: Format,
    /// Print the pure solve time (no I/O) to stderr.
    #[arg(long)]
    timings: bool,
}

pub(super) fn run(args: SolveArgs) -> Result<(), CliError> {
    let chain = args.geometry.chain()?;
    let options = args.method.options()?;
    let track = TipTrack::parse(&read_input(&args.track)?)?;
    let report = solve_report(&chain, &track, &options, None, args.timings)?;
    let text = match args.format {
        Format::Json => serde_json::to_string(&report).expect("a report always serialises"),
        Format::Csv => report.to_csv(),
    };
    write_stdout(&text)
}

/// Solves a track and builds its report, with a progress bar on a
/// terminal. Tip rates come from `tip_rates` when known analytically.
pub(super) fn solve_report(
    chain: &Chain,
    track: &TipTrack,
    options: &SolveOptions,
    tip_rates: Option<&TipRates>,
    timings: bool,
) -> Result<ShapeReport, CliError> {
    let mut progress = ProgressBar::new(track.len());
    let started = Instant::now();
    let solution = solver::solve_track(chain, track, options, |p| {
        progress.update(p.done);
        ControlFlow::Continue(())
    })?;
    let elapsed = started.elapsed();
    progress.finish();
    if timings {
        eprintln!(
            "solved {} frames in {:.3} ms ({:.3} µs/frame)",
            solution.frames.len(),
            elapsed.as_secs_f64() * 1e3,
            elapsed.as_secs_f64() * 1e6 / solution.frames.len() as f64
        );
    }
    let targets: Vec<_> = (0..track.len()).map(|k| track.point(k)).collect();
    Ok(ShapeReport::build(
        chain,
        track.times(),
        &targets,
        &solution,
        tip_rates,
    ))
}
