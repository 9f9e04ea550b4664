//! `eapshape plot`: a picture of a result or a model, as the service draws
//! it (`GET /v1/jobs/{id}/plots/{kind}.svg`), from files.

use std::path::PathBuf;

use clap::Args;

use super::{read_input, write_stdout, CliError};
use crate::error::InputError;
use crate::model::VoltageModel;
use crate::plot::{render_model, JobPlot, PlotKind};
use crate::report::ShapeReport;

/// Arguments of `eapshape plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// For `shapes`, `tip`, `angles` and `rates`: a shape report (what
    /// `eapshape solve` prints, or a job's result); for `model`: a model
    /// (what `eapshape fit` prints, or `GET /v1/actuators/{id}/model`).
    /// `-` reads stdin.
    input: PathBuf,
    /// What to draw: shapes, tip, angles, rates or model.
    #[arg(long, default_value = "shapes")]
    kind: String,
    /// With `--kind model`: the calibration tracks to draw under the fitted
    /// curves, as `V:FILE` (as `eapshape fit` takes them).
    #[arg(long = "track", value_name = "V:FILE", allow_hyphen_values = true)]
    tracks: Vec<String>,
    /// Where to write the SVG (default: stdout).
    #[arg(short = 'o', long, value_name = "FILE")]
    output: Option<PathBuf>,
}

pub(super) fn run(args: PlotArgs) -> Result<(), CliError> {
    let kind: PlotKind = args.kind.parse()?;
    let text = read_input(&args.input)?;
    let input = args.input.display().to_string();
    let bad = |e: serde_json::Error, what: &str| {
        CliError::Input(InputError::invalid(
            input.clone(),
            format!("not {what}: {e}"),
        ))
    };
    let svg = if kind == PlotKind::Model {
        // A bare model, or a stored one (`{actuator_id, version, model}`).
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e, "JSON"))?;
        let model = value.get("model").cloned().unwrap_or(value);
        let model: VoltageModel =
            serde_json::from_value(model).map_err(|e| bad(e, "a voltage model"))?;
        let tracks = super::model::read_calibrations(&args.tracks)?;
        render_model(&model, &tracks)
    } else {
        let report: ShapeReport =
            serde_json::from_str(&text).map_err(|e| bad(e, "a shape report"))?;
        JobPlot::of_report(&report).render(kind)
    }
    .map_err(|e| CliError::Input(InputError::invalid("kind", e.to_string())))?;
    match args.output {
        Some(path) => std::fs::write(&path, svg).map_err(|source| CliError::Io {
            path: path.display().to_string(),
            source,
        }),
        None => write_stdout(&svg),
    }
}
