//! Tip tracks: what a lab measures, frame by frame.
//!
//! A [`TipTrack`] is validated on construction (finite values, strictly
//! increasing times, at least one frame), so solvers never see a malformed
//! one. Two text forms are accepted:
//!
//! - CSV with the header `t,x,y` (seconds, millimetres), one frame a line;
//! - JSON `{"t": [...], "x": [...], "y": [...]}`.
//!
//! Errors name the line (CSV, counted from 1, header included) or the array
//! element (JSON), so a lab engineer can find the bad cell.

use serde::{Deserialize, Serialize};

use crate::error::InputError;
use crate::kinematics::Point;

/// A validated tip track: times (s) and tip positions (mm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TipTrack {
    t: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
}

/// The JSON form of a track, before validation.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TipTrackJson {
    /// Times, seconds.
    pub t: Vec<f64>,
    /// Tip x, millimetres.
    pub x: Vec<f64>,
    /// Tip y, millimetres.
    pub y: Vec<f64>,
}

impl TipTrack {
    /// Validates three equally long columns.
    pub fn new(t: Vec<f64>, x: Vec<f64>, y: Vec<f64>) -> Result<Self, InputError> {
        if t.is_empty() {
            return Err(InputError::invalid("t", "a track needs at least one frame"));
        }
        for (name, column) in [("x", &x), ("y", &y)] {
            if column.len() != t.len() {
                return Err(InputError::invalid(
                    name,
                    format!("has {} values but t has {}", column.len(), t.len()),
                ));
            }
        }
        for (name, column) in [("t", &t), ("x", &x), ("y", &y)] {
            if let Some(k) = column.iter().position(|v| !v.is_finite()) {
                return Err(InputError::invalid(
                    format!("{name}[{k}]"),
                    format!("must be a finite number, got {}", column[k]),
                ));
            }
        }
        if let Some(k) = (1..t.len()).find(|&k| t[k] <= t[k - 1]) {
            return Err(InputError::invalid(
                format!("t[{k}]"),
                format!(
                    "times must be strictly increasing, but {} follows {}",
                    t[k],
                    t[k - 1]
                ),
            ));
        }
        Ok(Self { t, x, y })
    }

    /// Parses a track from text, CSV or JSON, told apart by the first
    /// non-blank character (`{` means JSON).
    pub fn parse(text: &str) -> Result<Self, InputError> {
        if text.trim_start().starts_with('{') {
            Self::parse_json(text)
        } else {
            Self::parse_csv(text)
        }
    }

    /// Parses the JSON form `{"t": [...], "x": [...], "y": [...]}`.
    pub fn parse_json(text: &str) -> Result<Self, InputError> {
        let raw: TipTrackJson = serde_json::from_str(text)
            .map_err(|e| InputError::line(e.line().max(1), format!("invalid track JSON: {e}")))?;
        Self::try_from(raw)
    }

    /// Parses CSV with the header `t,x,y`. Blank lines are skipped; every
    /// other line must have exactly three numeric cells.
    pub fn parse_csv(text: &str) -> Result<Self, InputError> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty());
        let Some((header_line, header)) = lines.next() else {
            return Err(InputError::invalid(
                "track",
                "the file is empty; expected a CSV header `t,x,y` and at least one row",
            ));
        };
        let columns: Vec<&str> = header.split(',').map(str::trim).collect();
        if columns != ["t", "x", "y"] {
            return Err(InputError::line(
                header_line,
                format!("expected the header `t,x,y`, got `{header}`"),
            ));
        }
        let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
        for (line, row) in lines {
            let cells: Vec<&str> = row.split(',').map(str::trim).collect();
            if cells.len() != 3 {
                return Err(InputError::line(
                    line,
                    format!("expected 3 cells (t,x,y), got {}", cells.len()),
                ));
            }
            for ((name, cell), column) in ["t", "x", "y"]
                .iter()
                .zip(&cells)
                .zip([&mut t, &mut x, &mut y])
            {
                let value: f64 = cell.parse().map_err(|_| {
                    InputError::line(line, format!("column \"{name}\": not a number: \"{cell}\""))
                })?;
                if !value.is_finite() {
                    return Err(InputError::line(
                        line,
                        format!("column \"{name}\": must be finite, got {cell}"),
                    ));
                }
                column.push(value);
            }
            if t.len() >= 2 && t[t.len() - 1] <= t[t.len() - 2] {
                return Err(InputError::line(
                    line,
                    format!(
                        "times must be strictly increasing, but {} follows {}",
                        t[t.len() - 1],
                        t[t.len() - 2]
                    ),
                ));
            }
        }
        if t.is_empty() {
            return Err(InputError::invalid(
                "track",
                "no data rows after the header; a track needs at least one frame",
            ));
        }
        Self::new(t, x, y)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Always false: a track has at least one frame.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Frame times (s).
    pub fn times(&self) -> &[f64] {
        &self.t
    }

    /// Tip x (mm).
    pub fn xs(&self) -> &[f64] {
        &self.x
    }

    /// Tip y (mm).
    pub fn ys(&self) -> &[f64] {
        &self.y
    }

    /// The measured tip of frame `k`.
    pub fn point(&self, k: usize) -> Point {
        Point::new(self.x[k], self.y[k])
    }

    /// The track as CSV with the header `t,x,y`.
    pub fn to_csv(&self) -> String {
        let mut out = String::from("t,x,y\n");
        for k in 0..self.len() {
            out.push_str(&format!(
                "{:?},{:?},{:?}\n",
                self.t[k], self.x[k], self.y[k]
            ));
        }
        out
    }
}

impl TryFrom<TipTrackJson> for TipTrack {
    type Error = InputError;

    fn try_from(raw: TipTrackJson) -> Result<Self, InputError> {
        Self::new(raw.t, raw.x, raw.y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        TipTrack::parse(text).unwrap_err().to_string()
    }

    #[test]
    fn parses_csv_and_json_alike() {
        let a = TipTrack::parse("t,x,y\n0,0,20\n0.5, 0.4 ,19.99\n\n").unwrap();
        let b = TipTrack::parse(r#"{"t":[0,0.5],"x":[0,0.4],"y":[20,19.99]}"#).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.len(), 2);
        assert_eq!(TipTrack::parse(&a.to_csv()).unwrap(), a);
    }

    #[test]
    fn csv_errors_name_the_line_and_column() {
        assert!(err("").contains("empty"));
        assert!(err("t,x\n0,1\n").contains("line 1"));
        assert!(err("t,x,y,z\n0,1,2,3\n").contains("header"));
        assert_eq!(
            err("t,x,y\n0,1,2\n1,abc,3\n"),
            "line 3: column \"x\": not a number: \"abc\""
        );
        assert!(err("t,x,y\n0,1\n").starts_with("line 2: expected 3 cells"));
        assert!(err("t,x,y\n0,1,2,3\n").starts_with("line 2: expected 3 cells"));
        assert!(err("t,x,y\n0,NaN,2\n").starts_with("line 2: column \"x\": must be finite"));
        assert!(err("t,x,y\n0,inf,2\n").starts_with("line 2: column \"x\": must be finite"));
        assert!(err("t,x,y\n1,0,2\n1,0,2\n").starts_with("line 3: times must be strictly"));
        assert!(err("t,x,y\n").contains("no data rows"));
    }

    #[test]
    fn json_errors_name_the_element() {
        assert!(err(r#"{"t":[],"x":[],"y":[]}"#).contains("at least one frame"));
        assert!(err(r#"{"t":[0,1],"x":[0],"y":[1,2]}"#).starts_with("x: has 1 values"));
        assert!(err(r#"{"t":[0,0],"x":[0,0],"y":[1,2]}"#).starts_with("t[1]: times must"));
        assert!(err(r#"{"t":[0],"x":[0],"y":[1],"z":[2]}"#).contains("unknown field"));
        assert!(err(r#"{"t":[0],"x":["a"],"y":[1]}"#).contains("invalid track JSON"));
        assert!(TipTrack::new(vec![0.0], vec![f64::NAN], vec![1.0])
            .unwrap_err()
            .to_string()
            .starts_with("x[0]: must be a finite number"));
    }
}
