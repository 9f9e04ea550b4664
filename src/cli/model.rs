//! `eapshape fit` and `eapshape predict`: the parametric voltage model.

use std::path::PathBuf;

use clap::Args;

use super::solve::solve_report;
use super::{read_input, write_stdout, CliError, Format, MethodArgs};
use crate::error::InputError;
use crate::kinematics::{Chain, DEFAULT_LENGTH_MM, DEFAULT_LINKS};
use crate::model::{Calibration, FitOptions, Prediction, Sampling, VoltageModel};
use crate::track::TipTrack;

/// Arguments of `eapshape fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// A calibration: the step voltage and its tip track (CSV t,x,y or
    /// JSON), as `V:FILE`. Repeat once per voltage.
    #[arg(
        long = "track",
        value_name = "V:FILE",
        required = true,
        allow_hyphen_values = true
    )]
    tracks: Vec<String>,
    /// The actuator's length L, mm.
    #[arg(long = "length", value_name = "MM", default_value_t = DEFAULT_LENGTH_MM, allow_negative_numbers = true)]
    length_mm: f64,
    /// Links to solve predicted shapes with.
    #[arg(long, default_value_t = DEFAULT_LINKS)]
    links: usize,
    /// Pin every fit to the neutral tip (0, L) at t = 0.
    #[arg(long)]
    start_at_neutral: bool,
}

pub(super) fn fit(args: FitArgs) -> Result<(), CliError> {
    let calibrations = read_calibrations(&args.tracks)?;
    let options = FitOptions {
        length_mm: args.length_mm,
        links: args.links,
        start_at_neutral: args.start_at_neutral,
    };
    let model = VoltageModel::fit(&calibrations, &options)?;
    write_stdout(&serde_json::to_string_pretty(&model).expect("a model always serialises"))
}

/// Calibrations given as `V:FILE` (`--track`), read.
pub(super) fn read_calibrations(specs: &[String]) -> Result<Vec<Calibration>, CliError> {
    let mut calibrations = Vec::with_capacity(specs.len());
    for (i, spec) in specs.iter().enumerate() {
        let (voltage, path) = spec.split_once(':').ok_or_else(|| {
            InputError::invalid(
                format!("--track {spec}"),
                "expected V:FILE, e.g. 0.5:step-0.5V.csv",
            )
        })?;
        let voltage: f64 = voltage.trim().parse().map_err(|_| {
            InputError::invalid(
                format!("--track {spec}"),
                format!("\"{voltage}\" is not a voltage"),
            )
        })?;
        let text = read_input(path.as_ref())?;
        let track = TipTrack::parse(&text)
            .map_err(|e| InputError::invalid(format!("tracks[{i}] ({path})"), e.to_string()))?;
        calibrations.push(Calibration { voltage, track });
    }
    Ok(calibrations)
}

/// Arguments of `eapshape predict`.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// The model written by `eapshape fit`.
    #[arg(long, value_name = "FILE")]
    model: PathBuf,
    /// The step voltage, V; repeat for several steps (each from rest at t = 0).
    #[arg(
        long = "voltage",
        value_name = "V",
        required = true,
        allow_negative_numbers = true
    )]
    voltages: Vec<f64>,
    /// Length of the prediction, s (with --rate).
    #[arg(
        long,
        value_name = "S",
        requires = "rate",
        conflicts_with = "times",
        allow_negative_numbers = true
    )]
    duration: Option<f64>,
    /// Samples per second (with --duration).
    #[arg(
        long,
        value_name = "HZ",
        requires = "duration",
        allow_negative_numbers = true
    )]
    rate: Option<f64>,
    /// Sample times: a file with the header `t` and one time (s) a line,
    /// or a JSON array; a track CSV (t,x,y) works too.
    #[arg(long, value_name = "FILE")]
    times: Option<PathBuf>,
    /// Predict outside the calibrated voltages or time window (flagged).
    #[arg(long)]
    allow_extrapolation: bool,
    /// Output: `csv` prints t,x,y; `json` the prediction with its rates.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    format: Format,
    /// Also solve every predicted frame for its shape (the `solve` report).
    #[arg(long)]
    shapes: bool,
    #[command(flatten)]
    method: MethodArgs,
}

pub(super) fn predict(args: PredictArgs) -> Result<(), CliError> {
    let model = VoltageModel::from_json(&read_input(&args.model)?).map_err(|e| {
        InputError::invalid(format!("model ({})", args.model.display()), e.to_string())
    })?;
    let sampling = match (&args.times, args.duration, args.rate) {
        (Some(path), _, _) => Sampling::Times(parse_times(&read_input(path)?)?),
        (None, Some(duration_s), Some(rate_hz)) => Sampling::Rate {
            duration_s,
            rate_hz,
        },
        _ => {
            return Err(InputError::invalid(
                "schedule",
                "give the samples as --duration S --rate HZ, or --times FILE",
            )
            .into())
        }
    };
    let predictions = args
        .voltages
        .iter()
        .map(|v| model.predict(*v, &sampling, args.allow_extrapolation))
        .collect::<Result<Vec<Prediction>, _>>()?;
    for p in predictions.iter().filter(|p| p.extrapolated) {
        eprintln!(
            "eapshape: warning: {} V: extrapolated beyond the calibration",
            p.voltage
        );
    }
    if args.shapes {
        let chain = Chain::uniform(model.links, model.length_mm)?;
        let options = args.method.options()?;
        let reports = predictions
            .iter()
            .map(|p| solve_report(&chain, &p.track()?, &options, Some(&p.tip_rates()), false))
            .collect::<Result<Vec<_>, _>>()?;
        let text = match args.format {
            Format::Json if reports.len() == 1 => serde_json::to_string(&reports[0]),
            Format::Json => serde_json::to_string(&reports),
            Format::Csv => Ok(reports
                .iter()
                .map(|r| r.to_csv())
                .collect::<Vec<_>>()
                .join("\n")),
        };
        return write_stdout(&text.expect("reports always serialise"));
    }
    let text = match args.format {
        Format::Json if predictions.len() == 1 => {
            serde_json::to_string_pretty(&predictions[0]).unwrap()
        }
        Format::Json => serde_json::to_string_pretty(&predictions).unwrap(),
        Format::Csv => prediction_csv(&predictions),
    };
    write_stdout(&text)
}

/// `t,x,y` for one voltage; `voltage,t,x,y` for several.
fn prediction_csv(predictions: &[Prediction]) -> String {
    let several = predictions.len() > 1;
    let mut out = String::from(if several {
        "voltage,t,x,y\n"
    } else {
        "t,x,y\n"
    });
    for p in predictions {
        for k in 0..p.t.len() {
            if several {
                out.push_str(&format!("{:?},", p.voltage));
            }
            out.push_str(&format!("{:?},{:?},{:?}\n", p.t[k], p.x[k], p.y[k]));
        }
    }
    out
}

/// Times from a JSON array, a one-column CSV with the header `t`, or the
/// `t` column of a track.
fn parse_times(text: &str) -> Result<Vec<f64>, InputError> {
    let trimmed = text.trim_start();
    if trimmed.starts_with('[') {
        return serde_json::from_str(trimmed).map_err(|e| {
            InputError::line(e.line().max(1), format!("invalid JSON array of times: {e}"))
        });
    }
    if trimmed.starts_with('{') || trimmed.starts_with("t,") {
        return Ok(TipTrack::parse(text)?.times().to_vec());
    }
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    match lines.next() {
        Some((_, "t")) => {}
        Some((n, other)) => {
            return Err(InputError::line(
                n,
                format!("expected the header `t`, got `{other}`"),
            ))
        }
        None => return Err(InputError::invalid("times", "the file is empty")),
    }
    lines
        .map(|(n, cell)| match cell.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(InputError::line(
                n,
                format!("not a finite time: \"{cell}\""),
            )),
        })
        .collect()
}
