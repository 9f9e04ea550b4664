//! The `eapshape` command line: offline solves of tip tracks (`solve`),
//! the parametric voltage model (`fit`, `predict`), the service (`serve`),
//! its health check (`probe`) and its API keys (`keys`).
//!
//! Exit codes: 0 success, 2 bad input (the message names field, line or
//! frame), 1 an I/O failure.

mod keys;
mod model;
mod plot;
mod probe;
mod serve;
mod solve;

use std::io::{IsTerminal, Read, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::error::InputError;
use crate::kinematics::{Chain, DEFAULT_LENGTH_MM, DEFAULT_LINKS};
use crate::solver::{self, AdaptiveBounds, BendDirection, LinearConstraints, SolveOptions};

/// Whole-shape estimation of bending soft actuators from their tip track.
#[derive(Debug, Parser)]
#[command(name = "eapshape", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Solve every frame of a tip track for the whole shape.
    Solve(solve::SolveArgs),
    /// Fit the quintic voltage model to step-response tracks.
    Fit(model::FitArgs),
    /// Predict tip tracks (and shapes) for voltage steps from a fitted model.
    Predict(model::PredictArgs),
    /// Run the service: HTTP and gRPC APIs, the job pool, the database.
    Serve(crate::config::ServeConfig),
    /// Ask a running server's health endpoint (exit 0 on 200): the
    /// container's health check.
    Probe(probe::ProbeArgs),
    /// Make, list and revoke API keys (tenants) on the servers' database.
    Keys(keys::KeysArgs),
    /// Draw a result or a model as SVG (shapes, tip, angles, rates, model).
    Plot(plot::PlotArgs),
    /// Print the HTTP API's OpenAPI 3.1 document (what `GET /openapi.json`
    /// serves), e.g. to generate a client without a running server.
    Openapi,
}

/// Output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// The full shape report (JSON).
    Json,
    /// One row per frame: tip, residual, status and every angle.
    Csv,
}

/// The chain's geometry, shared by every command that builds one.
#[derive(Debug, Clone, Args)]
pub struct GeometryArgs {
    /// Number of links n (2..=256).
    #[arg(long, default_value_t = DEFAULT_LINKS)]
    pub links: usize,
    /// Total length L, mm.
    #[arg(long = "length", value_name = "MM", default_value_t = DEFAULT_LENGTH_MM, allow_negative_numbers = true)]
    pub length_mm: f64,
    /// Custom link lengths, mm, comma separated base to tip (overrides
    /// --links and --length).
    #[arg(
        long,
        value_name = "MM,MM,...",
        value_delimiter = ',',
        allow_negative_numbers = true
    )]
    pub link_lengths: Option<Vec<f64>>,
}

impl GeometryArgs {
    /// The chain these arguments describe.
    pub fn chain(&self) -> Result<Chain, InputError> {
        match &self.link_lengths {
            Some(lengths) => Chain::from_lengths(lengths.clone()),
            None => Chain::uniform(self.links, self.length_mm),
        }
    }
}

/// Method and solver options, shared by `solve` and (later) `predict`.
#[derive(Debug, Clone, Args)]
pub struct MethodArgs {
    /// Inverse-kinematics method: track (default: all frames fitted at
    /// once; short tracks run angleopt), angleopt, jacobian, jacobian-dls,
    /// analytic2, constant-curvature.
    #[arg(long, default_value = "track")]
    pub method: String,
    /// track: the tip noise σ per coordinate, mm (default: estimated from
    /// the track).
    #[arg(long = "noise-mm", value_name = "MM", allow_negative_numbers = true)]
    pub noise_mm: Option<f64>,
    /// track: profile terms beyond the uniform bend (1 linear, 2 quadratic).
    #[arg(long, value_name = "P", default_value_t = crate::solver::TrackOptions::default().profile_terms)]
    pub profile_terms: usize,
    /// AngleOPT tip tolerance, mm (noise-aware; 0 matches the tip exactly).
    #[arg(
        long = "tip-tolerance",
        value_name = "MM",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub tip_tolerance_mm: f64,
    /// AngleOPT temporal weight μ: pull towards the previous frame's shape
    /// (default 0, or 1 with a tip tolerance).
    #[arg(long, value_name = "MU", allow_negative_numbers = true)]
    pub temporal_weight: Option<f64>,
    /// Bend direction: auto, clockwise (towards +x), counter_clockwise.
    #[arg(long, default_value = "auto")]
    pub bend: String,
    /// Allow deflections of both signs (drops one-direction and monotone).
    #[arg(long)]
    pub both_directions: bool,
    /// Drop the monotone-deflection constraint |d_{i-1}| ≤ |d_i|.
    #[arg(long)]
    pub no_monotone: bool,
    /// Largest tip deflection |d_n|, rad.
    #[arg(long, value_name = "RAD", default_value_t = std::f64::consts::PI, allow_negative_numbers = true)]
    pub max_tip_deflection: f64,
    /// Switch the adaptive per-frame bounds off.
    #[arg(long)]
    pub no_adaptive: bool,
    /// Adaptive bounds: angular speed allowed at the clamp, rad/s.
    #[arg(long, value_name = "RAD_PER_S", default_value_t = AdaptiveBounds::default().q0_rad_per_s, allow_negative_numbers = true)]
    pub q0: f64,
    /// Adaptive bounds: growth towards the free end (tip link: 1 + beta times q0).
    #[arg(long, default_value_t = AdaptiveBounds::default().beta, allow_negative_numbers = true)]
    pub beta: f64,
    /// Per-link lower bounds on θ, rad, comma separated.
    #[arg(
        long,
        value_name = "RAD,...",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub lower_bounds: Option<Vec<f64>>,
    /// Per-link upper bounds on θ, rad, comma separated.
    #[arg(
        long,
        value_name = "RAD,...",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub upper_bounds: Option<Vec<f64>>,
    /// Extra linear constraints A·θ ≤ b: a JSON file {"a": [[...]], "b": [...]}.
    #[arg(long, value_name = "FILE")]
    pub constraints: Option<PathBuf>,
    /// Force AngleOPT's general SQP path on every frame.
    #[arg(long)]
    pub no_fast_path: bool,
    /// Iteration limit per frame (AngleOPT's SQP; jacobian-dls).
    #[arg(long, value_name = "N")]
    pub max_iterations: Option<u32>,
    /// Damping λ of jacobian-dls, mm.
    #[arg(long, value_name = "MM", default_value_t = solver::BaselineOptions::default().dls_damping_mm, allow_negative_numbers = true)]
    pub dls_damping: f64,
}

impl MethodArgs {
    /// The solve options these arguments describe.
    pub fn options(&self) -> Result<SolveOptions, CliError> {
        let mut options = SolveOptions {
            method: self.method.parse()?,
            ..SolveOptions::default()
        };
        options.track.noise_mm = self.noise_mm;
        options.track.profile_terms = self.profile_terms;
        let a = &mut options.angleopt;
        a.tip_tolerance_mm = self.tip_tolerance_mm;
        a.temporal_weight = self.temporal_weight;
        a.fast_path = !self.no_fast_path;
        let c = &mut a.constraints;
        c.bend = self.bend.parse::<BendDirection>()?;
        c.one_direction = !self.both_directions;
        c.monotone = !(self.both_directions || self.no_monotone);
        c.max_tip_deflection_rad = self.max_tip_deflection;
        c.adaptive = (!self.no_adaptive).then_some(AdaptiveBounds {
            q0_rad_per_s: self.q0,
            beta: self.beta,
        });
        c.lower_bounds_rad = self.lower_bounds.clone();
        c.upper_bounds_rad = self.upper_bounds.clone();
        if let Some(path) = &self.constraints {
            let text = read_input(path)?;
            let lin: LinearConstraints = serde_json::from_str(&text).map_err(|e| {
                InputError::invalid(
                    "constraints",
                    format!(
                        "{}: expected {{\"a\": [[...]], \"b\": [...]}}: {e}",
                        path.display()
                    ),
                )
            })?;
            c.linear = Some(lin);
        }
        if let Some(n) = self.max_iterations {
            a.max_iterations = n;
            options.baseline.max_iterations = n;
        }
        options.baseline.dls_damping_mm = self.dls_damping;
        Ok(options)
    }
}

/// What can stop a command.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad input: exit code 2.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The server could not start or failed: exit code 1.
    #[error("{0}")]
    Server(String),
    /// A file could not be read or written: exit code 1.
    #[error("{path}: {source}")]
    Io {
        /// The path as given (or `stdin`/`stdout`), so the message names it.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
}

/// Runs the command line and maps failures to exit codes.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("eapshape: error: {e}");
            match e {
                CliError::Input(_) => ExitCode::from(2),
                CliError::Io { .. } | CliError::Server(_) => ExitCode::from(1),
            }
        }
    }
}

fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Solve(args) => solve::run(args),
        Command::Fit(args) => model::fit(args),
        Command::Predict(args) => model::predict(args),
        Command::Serve(config) => serve::run(config),
        Command::Probe(args) => probe::run(args),
        Command::Keys(args) => keys::run(args),
        Command::Plot(args) => plot::run(args),
        Command::Openapi => {
            println!("{}", crate::http::openapi::document());
            Ok(())
        }
    }
}

/// Reads a file, or stdin for `-`.
pub fn read_input(path: &Path) -> Result<String, CliError> {
    let io = |source| CliError::Io {
        path: path.display().to_string(),
        source,
    };
    if path.as_os_str() == "-" {
        let mut text = String::new();
        std::io::stdin().read_to_string(&mut text).map_err(io)?;
        Ok(text)
    } else {
        std::fs::read_to_string(path).map_err(io)
    }
}

/// Writes `text` to stdout, newline-terminated.
pub fn write_stdout(text: &str) -> Result<(), CliError> {
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())
        .and_then(|_| {
            if text.ends_with('\n') {
                Ok(())
            } else {
                out.write_all(b"\n")
            }
        })
        .and_then(|_| out.flush())
        .map_err(|source| CliError::Io {
            path: "stdout".into(),
            source,
        })
}

/// A progress bar on stderr, drawn only when stderr is a terminal and the
/// track is long enough to wait for.
pub(crate) struct ProgressBar {
    total: usize,
    shown: Option<usize>,
    enabled: bool,
}

impl ProgressBar {
    pub(crate) fn new(total: usize) -> Self {
        Self {
            total,
            shown: None,
            enabled: total >= 500 && std::io::stderr().is_terminal(),
        }
    }

    pub(crate) fn update(&mut self, done: usize) {
        if !self.enabled {
            return;
        }
        let percent = done * 100 / self.total;
        if self.shown != Some(percent) {
            self.shown = Some(percent);
            let bar = "#".repeat(percent / 4) + &" ".repeat(25 - percent / 4);
            eprint!("\r[{bar}] {done}/{} frames", self.total);
        }
    }

    pub(crate) fn finish(&self) {
        if self.enabled {
            eprintln!();
        }
    }
}
