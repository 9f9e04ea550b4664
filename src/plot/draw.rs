//! What every picture shares: sizes, fonts, colours, the error mapping,
//! and ranges that hold the data with a margin.

use plotters::coord::CoordTranslate;
use plotters::prelude::*;
use plotters::style::RGBColor;

use super::PlotError;

/// Picture width, px.
pub const WIDTH: u32 = 900;
/// Height of a one-panel picture, px (two panels: twice).
pub const PANEL_HEIGHT: u32 = 420;
/// The font of every text.
pub const FONT: &str = "sans-serif";

/// A drawing error as a [`PlotError`].
pub fn failed<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

/// Viridis at `f` in [0, 1]: perceptually even and readable in grey, for
/// time.
pub fn viridis(f: f64) -> RGBColor {
    const STOPS: [(u8, u8, u8); 5] = [
        (68, 1, 84),
        (59, 82, 139),
        (33, 145, 140),
        (94, 201, 98),
        (253, 231, 37),
    ];
    let f = f.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (f.floor() as usize).min(STOPS.len() - 2);
    let w = f - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + (b as f64 - a as f64) * w).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// A distinct colour per link, the clamp's dark and the tip's light (as
/// time is in the shapes picture).
pub fn link_colour(link: usize, links: usize) -> RGBColor {
    viridis(link as f64 / (links.max(2) - 1) as f64 * 0.9)
}

/// `[lo, hi]` of `values` widened by 5 % each side (and to a unit span
/// when flat); `None` when there are no finite values.
pub fn span(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return None;
    }
    let pad = if hi > lo { (hi - lo) * 0.05 } else { 0.5 };
    Some((lo - pad, hi + pad))
}

/// Ranges around `x` and `y` with one scale on both axes for a plotting
/// area of `width` × `height` px: the narrower range is widened about its
/// centre, so a millimetre is as long across as up.
pub fn equal_scale(
    x: (f64, f64),
    y: (f64, f64),
    width: u32,
    height: u32,
) -> ((f64, f64), (f64, f64)) {
    let per_px = ((x.1 - x.0) / width as f64).max((y.1 - y.0) / height as f64);
    let widen = |(lo, hi): (f64, f64), px: u32| {
        let mid = (lo + hi) / 2.0;
        let half = per_px * px as f64 / 2.0;
        (mid - half, mid + half)
    };
    (widen(x, width), widen(y, height))
}

/// The text style of captions and labels.
pub fn text(size: u32) -> TextStyle<'static> {
    (FONT, size).into_font().color(&BLACK)
}

/// The legend of a chart, drawn alike in every picture: its labels in
/// `size` px on a light, thinly bordered box at `position`.
pub fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    size: u32,
) -> Result<(), PlotError> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font(text(size))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .draw()
        .map_err(failed)
}
