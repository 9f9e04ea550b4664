//! Errors of the library.
//!
//! Everything a caller can get wrong is an [`InputError`] that names *where*
//! (a field, a line of a file, a frame), so that the CLI, and later the HTTP
//! and gRPC front ends, can report it verbatim with the right status.

use thiserror::Error;

/// Something the caller supplied is malformed or out of range.
///
/// The `Display` form always starts with the place, e.g.
/// `line 7, column "x": not a number: "abc"` or
/// `links: must be between 2 and 256, got 1`.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum InputError {
    /// A named field or option is invalid.
    #[error("{field}: {message}")]
    Invalid {
        /// The field, option or array element, e.g. `t[3]` or `links`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A line of a text input (CSV) is invalid; lines count from 1.
    #[error("line {line}: {message}")]
    Line {
        /// 1-based line number in the input.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
}

impl InputError {
    /// An invalid field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The same error, placed inside `parent`: a field `f` becomes
    /// `parent.f` (an array element `f[3]` likewise), so that an error from
    /// a nested part of a request names its whole path.
    pub fn within(self, parent: &str) -> Self {
        match self {
            Self::Invalid { field, message } => Self::Invalid {
                field: format!("{parent}.{field}"),
                message,
            },
            line => line,
        }
    }

    /// An invalid line of a text input.
    pub fn line(line: usize, message: impl Into<String>) -> Self {
        Self::Line {
            line,
            message: message.into(),
        }
    }
}
