//! The pictures of a job's result: shapes, tip, angles, rates.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::RGBColor;

use super::draw::{
    equal_scale, failed, legend, link_colour, span, text, viridis, PANEL_HEIGHT, WIDTH,
};
use super::{JobPlot, PlotError};
use crate::report::FrameReport;
use crate::solver::FrameStatus;

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

const MEASURED: RGBColor = RGBColor(120, 120, 120);
const MODEL: RGBColor = RGBColor(200, 30, 30);
const UNREACHABLE: RGBColor = RGBColor(230, 120, 0);
const OUTLIER: RGBColor = RGBColor(220, 0, 120);
const AT_BOUND: RGBColor = RGBColor(110, 40, 170);
const BAND: RGBColor = RGBColor(60, 120, 220);

fn nothing(plot: &JobPlot) -> PlotError {
    PlotError::Empty(format!(
        "the result has {} frames; there is nothing to draw",
        plot.total
    ))
}

/// The SVG drawn by `draw` on a canvas of `height` px.
fn svg(
    height: u32,
    draw: impl FnOnce(&Area<'_>) -> Result<(), PlotError>,
) -> Result<String, PlotError> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE).map_err(failed)?;
        draw(&root)?;
        root.present().map_err(failed)?;
    }
    Ok(out)
}

/// The caption's account of what is drawn.
fn sampled(plot: &JobPlot, drawn: usize, what: &str) -> String {
    if drawn == plot.total {
        format!("{} frames", plot.total)
    } else {
        format!("{drawn} of {} frames {what}", plot.total)
    }
}

/// `shapes`: the chain at every k-th frame coloured by time, the final
/// shape emphasised with its ±2σ band where the result has one, the
/// measured tips and the model's tip path, flagged frames marked, one
/// scale on both axes, and a time colour bar.
pub fn shapes(plot: &JobPlot) -> Result<String, PlotError> {
    let shapes: Vec<&FrameReport> = plot.shapes().collect();
    let series: Vec<&FrameReport> = plot.series().collect();
    let (Some(first), Some(last)) = (series.first(), shapes.last()) else {
        return Err(nothing(plot));
    };
    let (t0, t1) = (first.shape.t, last.shape.t);
    let when = |t: f64| if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
    let points = || {
        shapes
            .iter()
            .flat_map(|f| f.shape.joints.iter().copied())
            .chain(series.iter().flat_map(|f| [f.shape.target, f.shape.tip]))
    };
    let x = span(points().map(|p| p[0])).ok_or_else(|| nothing(plot))?;
    let y = span(points().map(|p| p[1])).ok_or_else(|| nothing(plot))?;
    svg(800, |root| {
        let caption = format!(
            "{}, {} links: shapes at {}",
            plot.method.name(),
            plot.links,
            sampled(plot, shapes.len(), "drawn")
        );
        let body = root.titled(&caption, text(18)).map_err(failed)?;
        let (left, bar) = body.split_horizontally(WIDTH - 100);
        let (margin, x_labels, y_labels) = (15, 40, 60);
        let (w, h) = left.dim_in_pixel();
        let ((x0, x1), (y0, y1)) =
            equal_scale(x, y, w - 2 * margin - y_labels, h - 2 * margin - x_labels);
        let mut chart = ChartBuilder::on(&left)
            .margin(margin)
            .x_label_area_size(x_labels)
            .y_label_area_size(y_labels)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(failed)?;
        chart
            .configure_mesh()
            .x_desc("x, mm")
            .y_desc("y, mm")
            .label_style(text(13))
            .axis_desc_style(text(15))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()
            .map_err(failed)?;
        if let Some(sd) = &last.joints_sd_mm {
            // A disc of radius 2σ (the larger axis) at every joint.
            let discs = last.shape.joints.iter().zip(sd).map(|(p, s)| {
                let r = 2.0 * s[0].max(s[1]);
                let ring: Vec<(f64, f64)> = (0..16)
                    .map(|k| {
                        let a = k as f64 * std::f64::consts::TAU / 16.0;
                        (p[0] + r * a.cos(), p[1] + r * a.sin())
                    })
                    .collect();
                Polygon::new(ring, BAND.mix(0.25).filled())
            });
            chart
                .draw_series(discs)
                .map_err(failed)?
                .label("final shape ±2σ (joint SD)")
                .legend(|(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 16, y + 5)], BAND.mix(0.25).filled())
                });
        }
        for (k, frame) in shapes.iter().enumerate() {
            let last_one = k + 1 == shapes.len();
            let path = frame.shape.joints.iter().map(|p| (p[0], p[1]));
            if last_one {
                chart
                    .draw_series(LineSeries::new(path, BLACK.stroke_width(3)))
                    .map_err(failed)?
                    .label(format!("final shape, t = {:.3} s", frame.shape.t))
                    .legend(|(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(3))
                    });
            } else {
                let colour = viridis(when(frame.shape.t));
                let drawn = chart
                    .draw_series(LineSeries::new(path, colour.stroke_width(1)))
                    .map_err(failed)?;
                if k == 0 {
                    drawn.label("shapes, coloured by time").legend(|(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], viridis(0.5).stroke_width(1))
                    });
                }
            }
        }
        chart
            .draw_series(
                series.iter().map(|f| {
                    Circle::new((f.shape.target[0], f.shape.target[1]), 2, MEASURED.filled())
                }),
            )
            .map_err(failed)?
            .label("measured tip")
            .legend(|(x, y)| Circle::new((x + 8, y), 3, MEASURED.filled()));
        chart
            .draw_series(LineSeries::new(
                series.iter().map(|f| (f.shape.tip[0], f.shape.tip[1])),
                MODEL.stroke_width(2),
            ))
            .map_err(failed)?
            .label("model tip")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], MODEL.stroke_width(2)));
        mark_flagged(plot, &mut chart)?;
        legend(&mut chart, SeriesLabelPosition::UpperLeft, 13)?;
        colour_bar(&bar, t0, t1)
    })
}

/// Outlier, unreachable, unconverged and deflection-bound frames, marked at
/// their measured tips.
fn mark_flagged<'a>(
    plot: &JobPlot,
    chart: &mut ChartContext<
        'a,
        SVGBackend<'a>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
) -> Result<(), PlotError> {
    for (status, colour, label) in [
        (
            FrameStatus::Outlier,
            OUTLIER,
            "outlier (left out of the fit)",
        ),
        (FrameStatus::Unreachable, UNREACHABLE, "unreachable"),
        (FrameStatus::NotConverged, MODEL, "not converged"),
        (
            FrameStatus::AtMaxDeflection,
            AT_BOUND,
            "at the tip-deflection bound",
        ),
    ] {
        let at: Vec<(f64, f64)> = plot
            .flagged()
            .filter(|f| f.shape.status == status)
            .map(|f| (f.shape.target[0], f.shape.target[1]))
            .collect();
        if at.is_empty() {
            continue;
        }
        chart
            .draw_series(
                at.into_iter()
                    .map(|p| Cross::new(p, 5, colour.stroke_width(2))),
            )
            .map_err(failed)?
            .label(label)
            .legend(move |(x, y)| Cross::new((x + 8, y), 5, colour.stroke_width(2)));
    }
    Ok(())
}

/// A vertical bar of the time colours, labelled in s.
fn colour_bar(area: &Area<'_>, t0: f64, t1: f64) -> Result<(), PlotError> {
    let t1 = if t1 > t0 { t1 } else { t0 + 1.0 };
    let mut bar = ChartBuilder::on(area)
        .margin_top(60)
        .margin_bottom(60)
        .margin_right(30)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..1.0, t0..t1)
        .map_err(failed)?;
    bar.configure_mesh()
        .disable_x_mesh()
        .disable_y_mesh()
        .disable_x_axis()
        .y_desc("t, s")
        .label_style(text(12))
        .axis_desc_style(text(14))
        .draw()
        .map_err(failed)?;
    const STEPS: usize = 64;
    bar.draw_series((0..STEPS).map(|k| {
        let (a, b) = (k as f64 / STEPS as f64, (k + 1) as f64 / STEPS as f64);
        Rectangle::new(
            [(0.0, t0 + a * (t1 - t0)), (1.0, t0 + b * (t1 - t0))],
            viridis((a + b) / 2.0).filled(),
        )
    }))
    .map_err(failed)?;
    Ok(())
}

/// A line of a panel: its legend label (if it has one), colour and points.
struct Line {
    label: Option<String>,
    colour: RGBColor,
    points: Vec<(f64, f64)>,
}

/// One panel of lines over time, measured points as dots where given.
struct Panel<'p> {
    title: String,
    y_desc: &'p str,
    dots: Option<(&'p str, Vec<(f64, f64)>)>,
    lines: Vec<Line>,
    legend: bool,
    y_range: Option<(f64, f64)>,
}

impl Panel<'_> {
    fn y_span(&self) -> Option<(f64, f64)> {
        span(
            self.lines
                .iter()
                .flat_map(|l| l.points.iter())
                .chain(self.dots.iter().flat_map(|(_, p)| p.iter()))
                .map(|p| p.1),
        )
    }

    fn draw(&self, area: &Area<'_>, t: (f64, f64)) -> Result<(), PlotError> {
        let y = self
            .y_range
            .or_else(|| self.y_span())
            .unwrap_or((-1.0, 1.0));
        let t1 = if t.1 > t.0 { t.1 } else { t.0 + 1.0 };
        let mut chart = ChartBuilder::on(area)
            .caption(&self.title, text(16))
            .margin(12)
            .x_label_area_size(38)
            .y_label_area_size(70)
            .build_cartesian_2d(t.0..t1, y.0..y.1)
            .map_err(failed)?;
        chart
            .configure_mesh()
            .x_desc("t, s")
            .y_desc(self.y_desc)
            .label_style(text(12))
            .axis_desc_style(text(14))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()
            .map_err(failed)?;
        if let Some((label, dots)) = &self.dots {
            chart
                .draw_series(dots.iter().map(|&p| Circle::new(p, 2, MEASURED.filled())))
                .map_err(failed)?
                .label(*label)
                .legend(|(x, y)| Circle::new((x + 8, y), 3, MEASURED.filled()));
        }
        for Line {
            label,
            colour,
            points,
        } in &self.lines
        {
            let colour = *colour;
            let drawn = chart
                .draw_series(LineSeries::new(
                    points.iter().copied(),
                    colour.stroke_width(2),
                ))
                .map_err(failed)?;
            if let Some(label) = label {
                drawn.label(label.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                });
            }
        }
        if self.legend {
            legend(&mut chart, SeriesLabelPosition::UpperLeft, 12)?;
        }
        Ok(())
    }
}

/// The time span of the series.
fn times(series: &[&FrameReport]) -> (f64, f64) {
    (
        series.first().map_or(0.0, |f| f.shape.t),
        series.last().map_or(1.0, |f| f.shape.t),
    )
}

/// `tip`: measured against model x(t) and y(t), the RMS in the legend.
pub fn tip(plot: &JobPlot) -> Result<String, PlotError> {
    let series: Vec<&FrameReport> = plot.series().collect();
    if series.is_empty() {
        return Err(nothing(plot));
    }
    let noise = plot
        .noise_mm
        .map_or(String::new(), |s| format!("; tip noise σ = {s:.4} mm"));
    let panel = |axis: usize, rms: f64, name: &str| Panel {
        title: format!(
            "tip {name}(t): {}, {}{}",
            plot.method.name(),
            sampled(plot, series.len(), "drawn"),
            if axis == 0 {
                noise.clone()
            } else {
                String::new()
            }
        ),
        y_desc: if axis == 0 { "x, mm" } else { "y, mm" },
        dots: Some((
            "measured",
            series
                .iter()
                .map(|f| (f.shape.t, f.shape.target[axis]))
                .collect(),
        )),
        lines: vec![Line {
            label: Some(format!("model (RMS {name} = {rms:.4} mm)")),
            colour: MODEL,
            points: series
                .iter()
                .map(|f| (f.shape.t, f.shape.tip[axis]))
                .collect(),
        }],
        legend: true,
        y_range: None,
    };
    let t = times(&series);
    svg(2 * PANEL_HEIGHT, |root| {
        let areas = root.split_evenly((2, 1));
        panel(0, plot.rms.x, "x").draw(&areas[0], t)?;
        panel(1, plot.rms.y, "y").draw(&areas[1], t)
    })
}

/// One line per link of `value(frame, link)`, labelled at the clamp and
/// the tip only (the colours run from one to the other).
fn per_link(
    plot: &JobPlot,
    series: &[&FrameReport],
    symbol: &str,
    value: impl Fn(&FrameReport, usize) -> Option<f64>,
) -> Vec<Line> {
    let links = plot.links;
    (0..links)
        .map(|i| {
            let label = match i {
                0 => Some(format!("{symbol}_1, at the clamp")),
                i if i + 1 == links => Some(format!("{symbol}_{links}, at the tip")),
                _ => None,
            };
            let points = series
                .iter()
                .filter_map(|f| value(f, i).map(|v| (f.shape.t, v)))
                .collect();
            Line {
                label,
                colour: link_colour(i, links),
                points,
            }
        })
        .collect()
}

/// `angles`: the joint angles q_i(t), one line per link.
pub fn angles(plot: &JobPlot) -> Result<String, PlotError> {
    let series: Vec<&FrameReport> = plot.series().collect();
    if series.is_empty() {
        return Err(nothing(plot));
    }
    let panel = Panel {
        title: format!(
            "joint angles q_i(t): {}, {} links, {}",
            plot.method.name(),
            plot.links,
            sampled(plot, series.len(), "drawn")
        ),
        y_desc: "q, rad",
        dots: None,
        lines: per_link(plot, &series, "q", |f, i| {
            f.shape.joint_angles.get(i).copied()
        }),
        legend: true,
        y_range: None,
    };
    let t = times(&series);
    svg(PANEL_HEIGHT + 120, |root| panel.draw(root, t))
}

/// `rates`: angular velocity (top) and acceleration (bottom) per link,
/// by finite differences (left) and by the Jacobian method (right), each
/// row on one scale so the methods compare at a glance.
pub fn rates(plot: &JobPlot) -> Result<String, PlotError> {
    let series: Vec<&FrameReport> = plot.series().collect();
    if series.is_empty() {
        return Err(nothing(plot));
    }
    type Pick = fn(&FrameReport) -> &Vec<f64>;
    let rows: [(&str, &str, &str, Pick, Pick); 2] = [
        (
            "ω",
            "angular velocity",
            "ω, rad/s",
            |f| &f.angular_velocity,
            |f| &f.angular_velocity_jacobian,
        ),
        (
            "α",
            "angular acceleration",
            "α, rad/s²",
            |f| &f.angular_acceleration,
            |f| &f.angular_acceleration_jacobian,
        ),
    ];
    let t = times(&series);
    svg(2 * PANEL_HEIGHT, |root| {
        let areas = root.split_evenly((2, 2));
        for (row, (symbol, what, y_desc, by_differences, by_jacobian)) in rows.iter().enumerate() {
            let panel = |method: &str, pick: Pick| Panel {
                title: format!("{what}, {method}"),
                y_desc,
                dots: None,
                lines: per_link(plot, &series, symbol, |f, i| pick(f).get(i).copied()),
                legend: method == "finite differences",
                y_range: None,
            };
            let mut left = panel("finite differences", *by_differences);
            let mut right = panel("Jacobian method", *by_jacobian);
            let shared = span(
                [left.y_span(), right.y_span()]
                    .into_iter()
                    .flatten()
                    .flat_map(|(a, b)| [a, b]),
            );
            left.y_range = shared;
            right.y_range = shared;
            left.draw(&areas[2 * row], t)?;
            right.draw(&areas[2 * row + 1], t)?;
        }
        Ok(())
    })
}
