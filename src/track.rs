//! Tip tracks: what a lab measures, frame by frame.
//!
//! A [`TipTrack`] is validated on construction (finite values, strictly
//! increasing times, at least one frame), so solvers never see a malformed
//! one. Two text forms are accepted:
//!
//! - CSV whose header names the columns `t`, `x`, `y` (seconds,
//!   millimetres; any order, any case, quoted or not, other columns
//!   ignored), one frame a line;
//! - JSON `{"t": [...], "x": [...], "y": [...]}`.
//!
//! Errors name the line (CSV, counted from 1, header included) or the array
//! element (JSON), so a lab engineer can find the bad cell.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::InputError;
use crate::kinematics::Point;

/// Largest |t|, s (about 30 years): times are seconds from a recording's
/// start, and beyond this their differences lose precision.
pub const MAX_TIME_S: f64 = 1e9;
/// Smallest time between frames, s (a 10 MHz camera): closer frames are a
/// unit mistake, and their rates would not be meaningful.
pub const MIN_STEP_S: f64 = 1e-7;
/// Largest |x|, |y|, mm, whatever the chain: ten lengths of the longest.
pub const MAX_COORDINATE_MM: f64 = 1e5;
/// How many lengths from the base a tip may be before it is refused as a
/// mistake (see [`TipTrack::check_scale`]).
pub const MAX_REACH_RATIO: f64 = 10.0;

/// A validated tip track: times (s) and tip positions (mm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TipTrack {
    t: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
}

/// The JSON form of a track, before validation: three arrays of one
/// length.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = TipTrack)]
pub struct TipTrackJson {
    /// Times, s: strictly increasing, at least 1e-7 s apart.
    #[schema(min_items = 1, minimum = -1e9, maximum = 1e9)]
    pub t: Vec<f64>,
    /// Tip x, mm (within 10 lengths of the base).
    #[schema(min_items = 1, minimum = -1e5, maximum = 1e5)]
    pub x: Vec<f64>,
    /// Tip y, mm (within 10 lengths of the base).
    #[schema(min_items = 1, minimum = -1e5, maximum = 1e5)]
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
        if let Some(k) = t.iter().position(|v| v.abs() > MAX_TIME_S) {
            return Err(InputError::invalid(
                format!("t[{k}]"),
                format!("must be within ±{MAX_TIME_S} s, got {}", t[k]),
            ));
        }
        for (name, column) in [("x", &x), ("y", &y)] {
            if let Some(k) = column.iter().position(|v| v.abs() > MAX_COORDINATE_MM) {
                return Err(InputError::invalid(
                    format!("{name}[{k}]"),
                    format!(
                        "must be within ±{MAX_COORDINATE_MM} mm, got {}; are the units mm?",
                        column[k]
                    ),
                ));
            }
        }
        if let Some(k) = (1..t.len()).find(|&k| t[k] - t[k - 1] < MIN_STEP_S) {
            if t[k] > t[k - 1] {
                return Err(InputError::invalid(
                    format!("t[{k}]"),
                    format!(
                        "is {} s after the frame before; frames must be at least {MIN_STEP_S} s \
                         apart (are the units seconds?)",
                        t[k] - t[k - 1]
                    ),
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

    /// Parses CSV with a header naming the columns `t`, `x` and `y`; see
    /// [`Self::read_csv`].
    pub fn parse_csv(text: &str) -> Result<Self, InputError> {
        Self::read_csv(text).map(|(track, _)| track)
    }

    /// Parses CSV as trackers and spreadsheets write it, and says which
    /// columns it read.
    ///
    /// The header names the columns; they are found by name, in any
    /// order, case-insensitively, quoted or not, with an optional unit
    /// (`t`, `time`, `t_s`, `t (s)`; `x`, `x_mm`, `x (mm)`; likewise `y`).
    /// Other columns (`frame`, `confidence`, ...) are ignored and listed
    /// in [`CsvColumns::ignored`]. A byte-order mark, CRLF line ends,
    /// blank lines, spaces around cells, quoted cells and a trailing comma
    /// on every line are all accepted. Every data line must have the
    /// header's number of cells; errors name the line and the column.
    pub fn read_csv(text: &str) -> Result<(Self, CsvColumns), InputError> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty());
        let Some((header_line, header)) = lines.next() else {
            return Err(InputError::invalid(
                "track",
                "the file is empty; expected a CSV header naming the columns t, x and y, and \
                 at least one row",
            ));
        };
        let names = csv_cells(header).map_err(|m| InputError::line(header_line, m))?;
        let (columns, used) =
            CsvColumns::from_header(&names).map_err(|m| InputError::line(header_line, m))?;
        let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
        for (line, row) in lines {
            let cells = csv_cells(row).map_err(|m| InputError::line(line, m))?;
            if cells.len() != names.len() {
                return Err(InputError::line(
                    line,
                    format!(
                        "expected {} cells, as the header has, got {}",
                        names.len(),
                        cells.len()
                    ),
                ));
            }
            for (role, column) in ["t", "x", "y"].iter().zip([&mut t, &mut x, &mut y]) {
                let at = used[role_index(role)];
                let cell = cells[at].as_str();
                let place = format!("column {} (\"{}\")", at + 1, names[at]);
                let value: f64 = cell.parse().map_err(|_| {
                    InputError::line(line, format!("{place}: not a number: \"{cell}\""))
                })?;
                if !value.is_finite() {
                    return Err(InputError::line(
                        line,
                        format!("{place}: must be finite, got {cell}"),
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
        Ok((Self::new(t, x, y)?, columns))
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

    /// Checks the tips against the chain that is to reach them: a tip more
    /// than [`MAX_REACH_RATIO`] lengths from the base is a unit or column
    /// mistake, not a measurement (a tip just beyond reach is fine: its
    /// frame is `unreachable`).
    pub fn check_scale(&self, length_mm: f64) -> Result<(), InputError> {
        let limit = MAX_REACH_RATIO * length_mm;
        match (0..self.len()).find(|&k| self.point(k).norm() > limit) {
            Some(k) => Err(InputError::invalid(
                format!("x[{k}]"),
                format!(
                    "the tip ({}, {}) mm is {:.4} mm from the base, more than {MAX_REACH_RATIO} \
                     × the length ({length_mm} mm); are the units mm and the columns right?",
                    self.x[k],
                    self.y[k],
                    self.point(k).norm()
                ),
            )),
            None => Ok(()),
        }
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

impl From<&TipTrack> for TipTrackJson {
    fn from(track: &TipTrack) -> Self {
        Self {
            t: track.t.clone(),
            x: track.x.clone(),
            y: track.y.clone(),
        }
    }
}

impl TryFrom<TipTrackJson> for TipTrack {
    type Error = InputError;

    fn try_from(raw: TipTrackJson) -> Result<Self, InputError> {
        Self::new(raw.t, raw.x, raw.y)
    }
}

/// Which columns of a CSV file a track was read from, as their header
/// named them; returned to the client so that a surprising file is noticed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct CsvColumns {
    /// The header cell read as time, s.
    pub t: String,
    /// The header cell read as tip x, mm.
    pub x: String,
    /// The header cell read as tip y, mm.
    pub y: String,
    /// Header cells that were not used, in file order.
    pub ignored: Vec<String>,
}

impl CsvColumns {
    /// The columns of a header, and the index of the `t`, `x`, `y` cells.
    fn from_header(names: &[String]) -> Result<(Self, [usize; 3]), String> {
        let mut found: [Option<usize>; 3] = [None; 3];
        for (i, name) in names.iter().enumerate() {
            let Some(role) = column_role(name) else {
                continue;
            };
            let slot = &mut found[role_index(role)];
            if let Some(first) = *slot {
                return Err(format!(
                    "columns {} (\"{}\") and {} (\"{}\") both name {role}; keep one",
                    first + 1,
                    names[first],
                    i + 1,
                    name
                ));
            }
            *slot = Some(i);
        }
        let missing: Vec<&str> = ["t", "x", "y"]
            .into_iter()
            .zip(found)
            .filter(|(_, at)| at.is_none())
            .map(|(role, _)| role)
            .collect();
        let [Some(t), Some(x), Some(y)] = found else {
            return Err(format!(
                "the header has no column {} (it has: {}); name the columns t, x and y \
                 (time in s, tip in mm), in any order",
                missing.join(", "),
                names
                    .iter()
                    .map(|n| format!("\"{n}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        };
        let ignored = names
            .iter()
            .enumerate()
            .filter(|(i, _)| ![t, x, y].contains(i))
            .map(|(_, n)| n.clone())
            .collect();
        Ok((
            Self {
                t: names[t].clone(),
                x: names[x].clone(),
                y: names[y].clone(),
                ignored,
            },
            [t, x, y],
        ))
    }
}

/// The role (`t`, `x`, `y`) a header cell names, if any: the bare name or
/// `time`, with an optional unit (`_s`, ` (s)`, `[s]`; `_mm`, ...).
fn column_role(name: &str) -> Option<&'static str> {
    let lower = name.trim().to_ascii_lowercase();
    let (base, unit) = match lower.find(['(', '[', '_']) {
        Some(at) => {
            let unit = lower[at..].trim_matches(|c| matches!(c, '(' | ')' | '[' | ']' | '_'));
            (lower[..at].trim(), Some(unit.trim()))
        }
        None => (lower.as_str(), None),
    };
    let role = match base {
        "t" | "time" => "t",
        "x" => "x",
        "y" => "y",
        _ => return None,
    };
    match (role, unit) {
        (_, None) | ("t", Some("s")) | ("x" | "y", Some("mm")) => Some(role),
        _ => None,
    }
}

fn role_index(role: &str) -> usize {
    match role {
        "t" => 0,
        "x" => 1,
        _ => 2,
    }
}

/// The cells of one CSV line: split at commas outside double quotes,
/// unquoted (`""` inside quotes is a quote), trimmed. Trailing empty cells
/// (a trailing comma) are dropped.
fn csv_cells(line: &str) -> Result<Vec<String>, String> {
    let mut cells = Vec::new();
    let mut cell = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                cell.push('"');
                chars.next();
            }
            '"' => quoted = !quoted,
            ',' if !quoted => cells.push(std::mem::take(&mut cell).trim().to_string()),
            c => cell.push(c),
        }
    }
    if quoted {
        return Err(format!(
            "column {}: a quoted cell is not closed",
            cells.len() + 1
        ));
    }
    cells.push(cell.trim().to_string());
    while cells.len() > 1 && cells.last().is_some_and(|c| c.is_empty()) {
        cells.pop();
    }
    Ok(cells)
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
        assert!(err("t,x\n0,1\n").starts_with("line 1: the header has no column y"));
        assert!(err("a,b,c\n0,1,2\n").contains("no column t, x, y (it has: \"a\", \"b\", \"c\")"));
        assert!(err("t,x,y,X\n0,1,2,3\n").starts_with("line 1: columns 2 (\"x\") and 4 (\"X\")"));
        assert_eq!(
            err("t,x,y\n0,1,2\n1,abc,3\n"),
            "line 3: column 2 (\"x\"): not a number: \"abc\""
        );
        assert_eq!(
            err("frame,y,x,t\n0,1,2,0\n1,2,3,zz\n"),
            "line 3: column 4 (\"t\"): not a number: \"zz\""
        );
        assert!(
            err("t,x,y\n0,1\n").starts_with("line 2: expected 3 cells, as the header has, got 2")
        );
        assert!(err("t,x,y\n0,1,2,3\n").starts_with("line 2: expected 3 cells"));
        assert!(err("t,x,y\n0,NaN,2\n").starts_with("line 2: column 2 (\"x\"): must be finite"));
        assert!(err("t,x,y\n0,inf,2\n").starts_with("line 2: column 2 (\"x\"): must be finite"));
        assert!(err("t,x,y\n1,0,2\n1,0,2\n").starts_with("line 3: times must be strictly"));
        assert!(err("t,x,y\n").contains("no data rows"));
        assert!(
            err("t,x,y\n\"0,1,2\n").starts_with("line 2: column 1: a quoted cell is not closed")
        );
        // A time column with a unit other than seconds is not taken for t.
        assert!(err("t_ms,x,y\n0,1,2\n").contains("no column t"));
    }

    /// What trackers and spreadsheets write: each variant reads as the
    /// same track, with the columns it names.
    #[test]
    fn csv_variants_from_real_files_are_read_by_header_name() {
        let expected = TipTrack::new(vec![0.0, 0.5], vec![0.0, 0.4], vec![20.0, 19.99]).unwrap();
        let cases: &[(&str, &str, [&str; 3], &[&str])] = &[
            (
                "plain",
                "t,x,y\n0,0,20\n0.5,0.4,19.99\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "extra column",
                "t,x,y,confidence\n0,0,20,0.9\n0.5,0.4,19.99,0.8\n",
                ["t", "x", "y"],
                &["confidence"],
            ),
            (
                "leading column",
                "frame,t,x,y\n1,0,0,20\n2,0.5,0.4,19.99\n",
                ["t", "x", "y"],
                &["frame"],
            ),
            (
                "other order",
                "x,y,t\n0,20,0\n0.4,19.99,0.5\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "upper case",
                "T,X,Y\n0,0,20\n0.5,0.4,19.99\n",
                ["T", "X", "Y"],
                &[],
            ),
            (
                "quoted header and cells",
                "\"t\",\"x\",\"y\"\n\"0\",\"0\",\"20\"\n\"0.5\",\"0.4\",\"19.99\"\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "trailing commas",
                "t,x,y,\n0,0,20,\n0.5,0.4,19.99,\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "CRLF",
                "t,x,y\r\n0,0,20\r\n0.5,0.4,19.99\r\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "BOM",
                "\u{feff}t,x,y\n0,0,20\n0.5,0.4,19.99\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "whitespace and blank lines",
                "  t , x , y \n\n 0 , 0 , 20 \n\n\t0.5,\t0.4,\t19.99\n\n",
                ["t", "x", "y"],
                &[],
            ),
            (
                "units in the header",
                "time (s),x_mm,y [mm]\n0,0,20\n0.5,0.4,19.99\n",
                ["time (s)", "x_mm", "y [mm]"],
                &[],
            ),
            (
                "a quoted cell with a comma",
                "label,t,x,y\n\"a, b\",0,0,20\n\"say \"\"hi\"\"\",0.5,0.4,19.99\n",
                ["t", "x", "y"],
                &["label"],
            ),
        ];
        for (name, text, [t, x, y], ignored) in cases {
            let (track, columns) =
                TipTrack::read_csv(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(track, expected, "{name}");
            assert_eq!(
                columns,
                CsvColumns {
                    t: t.to_string(),
                    x: x.to_string(),
                    y: y.to_string(),
                    ignored: ignored.iter().map(|s| s.to_string()).collect(),
                },
                "{name}"
            );
        }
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
