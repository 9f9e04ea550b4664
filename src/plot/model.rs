//! The picture of an actuator's voltage model: per calibrated voltage, its
//! calibration track and the fitted quintic X(t), Y(t) (the paper's Figs.
//! 11-12).

use plotters::prelude::*;
use plotters::style::RGBColor;

use super::draw::{failed, legend, span, text, viridis, PANEL_HEIGHT, WIDTH};
use super::PlotError;
use crate::model::{Calibration, VoltageModel};

/// Points per fitted curve.
const CURVE_POINTS: usize = 200;

/// `model`: the calibration tracks (dots, where they were stored) and the
/// fitted quintics (lines) of every voltage, x(t) above y(t), coloured by
/// voltage.
pub fn render_model(model: &VoltageModel, tracks: &[Calibration]) -> Result<String, PlotError> {
    if model.steps.is_empty() {
        return Err(PlotError::Empty(
            "the model has no calibrated voltage".into(),
        ));
    }
    let (t0, t1) = (
        model.window_s[0],
        model.window_s[1].max(model.window_s[0] + 1e-9),
    );
    let voltages: Vec<f64> = model.steps.iter().map(|s| s.voltage).collect();
    let (v0, v1) = (
        voltages.iter().copied().fold(f64::INFINITY, f64::min),
        voltages.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let colour = |v: f64| -> RGBColor {
        viridis(if v1 > v0 {
            (v - v0) / (v1 - v0) * 0.9
        } else {
            0.0
        })
    };
    let curve = |step: &crate::model::StepFit, axis: usize| -> Vec<(f64, f64)> {
        let (a, b) = (step.window_s[0], step.window_s[1]);
        (0..=CURVE_POINTS)
            .map(|k| {
                let t = a + (b - a) * k as f64 / CURVE_POINTS as f64;
                let q = if axis == 0 { &step.a } else { &step.b };
                (t, q.value(t))
            })
            .collect()
    };
    let dots = |c: &Calibration, axis: usize| -> Vec<(f64, f64)> {
        let values = if axis == 0 {
            c.track.xs()
        } else {
            c.track.ys()
        };
        c.track
            .times()
            .iter()
            .copied()
            .zip(values.iter().copied())
            .collect()
    };
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, 2 * PANEL_HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(failed)?;
        let areas = root.split_evenly((2, 1));
        for (axis, area) in areas.iter().enumerate() {
            let name = if axis == 0 { "x" } else { "y" };
            let y = span(
                model
                    .steps
                    .iter()
                    .flat_map(|s| curve(s, axis))
                    .chain(tracks.iter().flat_map(|c| dots(c, axis)))
                    .map(|p| p.1),
            )
            .unwrap_or((-1.0, 1.0));
            let title = format!(
                "tip {name}(t) by voltage: fitted quintics (lines){}",
                if tracks.is_empty() {
                    "; calibration tracks not stored with this model".to_string()
                } else {
                    " and calibration tracks (dots)".to_string()
                }
            );
            let mut chart = ChartBuilder::on(area)
                .caption(title, text(16))
                .margin(12)
                .x_label_area_size(38)
                .y_label_area_size(70)
                .build_cartesian_2d(t0..t1, y.0..y.1)
                .map_err(failed)?;
            chart
                .configure_mesh()
                .x_desc("t from the step, s")
                .y_desc(format!("{name}, mm"))
                .label_style(text(12))
                .axis_desc_style(text(14))
                .light_line_style(RGBColor(242, 242, 242))
                .draw()
                .map_err(failed)?;
            for c in tracks {
                let colour = colour(c.voltage);
                chart
                    .draw_series(
                        dots(c, axis)
                            .into_iter()
                            .map(|p| Circle::new(p, 2, colour.mix(0.6).filled())),
                    )
                    .map_err(failed)?;
            }
            for step in &model.steps {
                let colour = colour(step.voltage);
                let rms = if axis == 0 {
                    step.rms_x_mm
                } else {
                    step.rms_y_mm
                };
                chart
                    .draw_series(LineSeries::new(curve(step, axis), colour.stroke_width(2)))
                    .map_err(failed)?
                    .label(format!("{} V (fit RMS {rms:.4} mm)", step.voltage))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                    });
            }
            // x(t) rises from the clamp, y(t) falls: the legend goes
            // where the curves are not.
            let position = if axis == 0 {
                SeriesLabelPosition::UpperLeft
            } else {
                SeriesLabelPosition::UpperRight
            };
            legend(&mut chart, position, 12)?;
        }
        root.present().map_err(failed)?;
    }
    Ok(out)
}
