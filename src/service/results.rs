//! Results, read one range of frames at a time.
//!
//! A long job's report does not fit comfortably in memory (about 3.5 KB of
//! JSON a frame: 3.5 GB for a million frames), so it is never built whole.
//! Its frames are stored in chunks (see `storage::codec`); a range is
//! reported from the chunks that hold it and the few frames either side
//! its rates reach ([`REACH_FRAMES`]), which gives exactly the frames the
//! whole report would have. The front ends stream a result piece by piece
//! ([`OpenResult::pieces`]), so what a request holds is a piece or two,
//! whatever the frame count; answers that must be built whole (a protobuf
//! message) are limited to [`MAX_WHOLE_FRAMES`] and take ranges.

use std::ops::Range;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::{Service, ServiceError};
use crate::error::InputError;
use crate::job::{JobStatus, ResultSummary};
use crate::rates::REACH_FRAMES;
use crate::report::{FrameReport, ShapeReport};
use crate::storage::codec::{self, Opened};
use crate::storage::Store;
use crate::tenant::Tenant;

/// The most frames an answer that is built whole in memory may carry (a
/// protobuf report, over HTTP or gRPC): about 35 MB of protobuf. Longer
/// results are read in ranges, or streamed (JSON, NDJSON, `StreamShapes`).
pub const MAX_WHOLE_FRAMES: usize = 20_000;

/// Frames per piece of a streamed result: one stored chunk, about 3.5 MB
/// of JSON for 16 links.
pub const PIECE_FRAMES: usize = codec::CHUNK_FRAMES;

/// Which frames of a result a client asks for: `from` (default 0) up to
/// but not including `to` (default: every frame; larger is cut to the
/// last).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameRange {
    /// First frame.
    pub from: Option<u64>,
    /// One past the last frame.
    pub to: Option<u64>,
}

/// The largest frame index a range may name: 2^53 - 1, the largest integer
/// every JSON client reads exactly (far beyond any `--max-frames`).
pub const MAX_FRAME_INDEX: u64 = (1 << 53) - 1;

impl FrameRange {
    /// A range as a client wrote it, each end checked against
    /// `MAX_FRAME_INDEX` (2⁵³ − 1) under the name the front end gives it.
    pub fn new(from: Option<u64>, to: Option<u64>, names: [&str; 2]) -> Result<Self, InputError> {
        for (value, name) in [(from, names[0]), (to, names[1])] {
            if let Some(v) = value.filter(|v| *v > MAX_FRAME_INDEX) {
                return Err(InputError::invalid(
                    name,
                    format!("{v} is beyond the largest frame index, {MAX_FRAME_INDEX}"),
                ));
            }
        }
        Ok(FrameRange { from, to })
    }

    /// Every frame.
    pub const ALL: FrameRange = FrameRange {
        from: None,
        to: None,
    };

    /// The frames this range names of a result of `total` frames. Read
    /// like a slice that cannot fail: both ends are cut to the frame count
    /// and a `to` at or below `from` names no frames, so a client paging
    /// through a result stops at its first empty page, and every range a
    /// client can write is an answer, not an error.
    pub fn resolve(&self, total: usize) -> Range<usize> {
        let to = self.to.map_or(total as u64, |t| t.min(total as u64)) as usize;
        let from = (self.from.unwrap_or(0).min(total as u64) as usize).min(to);
        from..to
    }
}

/// A succeeded job's result, opened: its summary, and its frames to read
/// by ranges.
#[derive(Clone)]
pub struct OpenResult {
    store: Store,
    id: String,
    frames: Frames,
    summary: ResultSummary,
    range: Range<usize>,
}

/// Where an open result's frames come from.
#[derive(Clone)]
enum Frames {
    /// Stored chunks, read by range under this header.
    Chunked(Arc<crate::proto::StoredSolution>),
    /// A result stored whole (before chunks), reported once on open.
    Reported(Arc<Vec<FrameReport>>),
}

impl std::fmt::Debug for OpenResult {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenResult")
            .field("id", &self.id)
            .field("range", &self.range)
            .finish_non_exhaustive()
    }
}

impl OpenResult {
    /// What the result says of its whole track.
    pub fn summary(&self) -> &ResultSummary {
        &self.summary
    }

    /// The frames asked for.
    pub fn range(&self) -> Range<usize> {
        self.range.clone()
    }

    /// The report of the frames asked for, built whole: for answers that
    /// cannot be streamed, so at most [`MAX_WHOLE_FRAMES`] frames.
    pub async fn report(&self) -> Result<ShapeReport, ServiceError> {
        let range = self.range();
        if range.len() > MAX_WHOLE_FRAMES {
            return Err(ServiceError::TooLarge(format!(
                "frames {} to {} are {} frames; an answer built whole carries at most {MAX_WHOLE_FRAMES}: \
                 ask for a range (HTTP ?from=&to=, gRPC from_frame/to_frame), or stream it \
                 (HTTP JSON or NDJSON, gRPC StreamShapes)",
                range.start,
                range.end,
                range.len()
            )));
        }
        let frames = self.frames(range, |frames| frames).await?;
        Ok(self.summary.report(frames))
    }

    /// Frames `range` reported and handed to `then`, on a blocking thread
    /// (decoding, the report's arithmetic and the front end's encoding are
    /// CPU work). Reads only the chunks that hold the range and the frames
    /// its rates reach.
    pub async fn frames<T, F>(&self, range: Range<usize>, then: F) -> Result<T, ServiceError>
    where
        T: Send + 'static,
        F: FnOnce(Vec<FrameReport>) -> T + Send + 'static,
    {
        let total = self.summary.frames;
        let range = range.start.min(total)..range.end.min(total);
        let header = match &self.frames {
            Frames::Reported(all) => {
                let all = all.clone();
                return tokio::task::spawn_blocking(move || then(all[range].to_vec()))
                    .await
                    .map_err(|e| ServiceError::Internal(e.to_string()));
            }
            Frames::Chunked(header) => header.clone(),
        };
        let reach = range.start.saturating_sub(REACH_FRAMES)..(range.end + REACH_FRAMES).min(total);
        let chunks = self
            .store
            .result_chunks(&self.id, reach.start as u64..reach.end as u64)
            .await?;
        let first = chunks.first().map_or(0, |c| c.0 as usize);
        if first > reach.start {
            return Err(ServiceError::Internal(format!(
                "job {}: stored result has no chunk for frame {}",
                self.id, reach.start
            )));
        }
        tokio::task::spawn_blocking(move || {
            let bodies: Vec<Vec<u8>> = chunks.into_iter().map(|c| c.1).collect();
            // Only the frames the rates reach are decoded and reported.
            let window =
                codec::decode_window(&header, &bodies, reach.start - first..reach.end - first)?;
            Ok(then(window.frame_reports(
                range.start - reach.start..range.end - reach.start,
            )))
        })
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))?
    }

    /// The frames asked for, in pieces of [`PIECE_FRAMES`], each reported
    /// and handed to `encode` (with its first frame's index) on a blocking
    /// thread; one piece is made while the last is being sent, no more.
    /// An error ends the stream.
    pub fn pieces<T, F>(self, encode: F) -> ReceiverStream<Result<T, ServiceError>>
    where
        T: Send + 'static,
        F: Fn(usize, Vec<FrameReport>) -> T + Send + Sync + 'static,
    {
        let (tx, rx) = mpsc::channel(1);
        let encode = Arc::new(encode);
        tokio::spawn(async move {
            let range = self.range();
            for start in range.clone().step_by(PIECE_FRAMES) {
                let piece = start..(start + PIECE_FRAMES).min(range.end);
                let encode = encode.clone();
                let item = self.frames(piece, move |f| encode(start, f)).await;
                let failed = item.is_err();
                if tx.send(item).await.is_err() || failed {
                    return;
                }
            }
        });
        ReceiverStream::new(rx)
    }
}

impl Service {
    /// The result of a succeeded job, opened for reading frames `range`.
    pub async fn open_result(
        &self,
        tenant: &Tenant,
        id: &str,
        range: FrameRange,
    ) -> Result<OpenResult, ServiceError> {
        let job = self.job(tenant, id).await?;
        if job.status != JobStatus::Succeeded {
            let detail = match (&job.status, &job.error) {
                (JobStatus::Failed, Some(e)) => format!(": {e}"),
                (JobStatus::Running | JobStatus::Queued, _) => {
                    format!(" ({}/{} frames)", job.progress.done, job.progress.total)
                }
                _ => String::new(),
            };
            return Err(ServiceError::Conflict(format!(
                "job {id} is {}{detail}; its result is not available",
                job.status.name()
            )));
        }
        let (format, bytes) = self.store.result(id).await?.ok_or_else(|| {
            ServiceError::Internal(format!("job {id} succeeded but has no stored result"))
        })?;
        let (summary, frames) = tokio::task::spawn_blocking(move || {
            Ok::<_, ServiceError>(match codec::open(&format, &bytes)? {
                Opened::Chunked { summary, header } => {
                    (*summary, Frames::Chunked(Arc::from(header)))
                }
                Opened::Whole(solved) => (
                    ResultSummary::of(&solved),
                    Frames::Reported(Arc::new(solved.report().frames)),
                ),
            })
        })
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))??;
        let range = range.resolve(summary.frames);
        Ok(OpenResult {
            store: self.store.clone(),
            id: id.to_string(),
            frames,
            summary,
            range,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_resolve_like_slices_that_cannot_fail() {
        let r = |from, to| FrameRange { from, to }.resolve(10);
        assert_eq!(r(None, None), 0..10);
        assert_eq!(r(Some(3), None), 3..10);
        assert_eq!(r(Some(3), Some(5)), 3..5);
        assert_eq!(r(None, Some(50)), 0..10, "cut to the last frame");
        assert_eq!(r(Some(10), None), 10..10, "past the end: no frames");
        assert_eq!(r(Some(50), Some(60)), 10..10);
        assert_eq!(r(Some(5), Some(5)), 5..5);
        assert_eq!(r(Some(7), Some(2)), 2..2, "to below from: no frames");
        assert_eq!(FrameRange::ALL.resolve(0), 0..0);
        let names = ["from", "to"];
        assert!(FrameRange::new(Some(MAX_FRAME_INDEX), None, names).is_ok());
        let e = FrameRange::new(None, Some(MAX_FRAME_INDEX + 1), names).unwrap_err();
        assert!(e.to_string().starts_with("to: "), "{e}");
    }
}
