//! How results are stored.
//!
//! A result is stored as protobuf `eapshape.v1.StoredSolution`s: the
//! track, the solved angles and each frame's iterations and status, and
//! nothing derived (a [`SolvedJob`]), in pieces — a header with the chain,
//! the fit and the tip summary, and chunks of [`CHUNK_FRAMES`] consecutive
//! frames — so a range of a long result is read and decoded without the
//! rest, and memory per request does not grow with the frame count. A
//! 9,000-frame, 16-link job is 9,000 × (16 + 3) doubles plus a few bytes a
//! frame, about 1.4 MB, where the full JSON report is about 31 MB; encoding
//! and decoding are memcpy-like (packed doubles), and rebuilding a report
//! from them ([`SolvedJob::report`], the service's business, not
//! storage's) is a few milliseconds of arithmetic. Doubles round-trip
//! exactly.

use std::ops::Range;

use prost::Message;

use super::StoreError;
use crate::accuracy::{Rms, StatusCounts, TipMetrics};
use crate::job::{JobInput, ResultSummary, SolvedJob};
use crate::kinematics::{Chain, Point};
use crate::proto;
use crate::rates::TipRates;
use crate::solver::track::TrackSummary;
use crate::solver::{FrameFit, FrameSolution, Method, TrackSolution};
use crate::track::TipTrack;

/// The `format` of results written by this module: a header in `results`,
/// the frames in `result_chunks`.
pub const FORMAT: &str = "eapshape.v2.StoredResult";

/// The `format` of results stored whole, before chunks (still read).
pub const WHOLE_FORMAT: &str = "eapshape.v1.StoredSolution";

/// Frames per stored chunk: a range read decodes at most this many frames
/// more than it sends at each end. About 150 KB of doubles for 16 links,
/// and 3.5 MB of JSON once reported.
pub const CHUNK_FRAMES: usize = 1024;

/// A result ready to store.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedResult {
    /// The header (`results.body`).
    pub header: Vec<u8>,
    /// The chunks in frame order: (first frame, frames, body).
    pub chunks: Vec<(u64, u64, Vec<u8>)>,
}

/// A stored result, opened: its summary, and how its frames are read.
#[derive(Debug, Clone)]
pub enum Opened {
    /// Frames in chunks; read a range with [`decode_window`].
    Chunked {
        /// Of the whole track.
        summary: Box<ResultSummary>,
        /// The header as stored, which each window's chunks extend.
        header: Box<proto::StoredSolution>,
    },
    /// A result stored whole (before chunks): every frame, decoded.
    Whole(Box<SolvedJob>),
}

/// Encodes a solved job: its header, and its frames in chunks of
/// [`CHUNK_FRAMES`].
pub fn encode(solved: &SolvedJob) -> EncodedResult {
    encode_chunked(solved, CHUNK_FRAMES)
}

/// [`encode`] with a chosen chunk size (tests use small ones).
pub fn encode_chunked(solved: &SolvedJob, chunk_frames: usize) -> EncodedResult {
    let chunk_frames = chunk_frames.max(1);
    let whole = stored_solution(solved);
    let summary = ResultSummary::of(solved);
    let frames = summary.frames;
    let mut header = proto::StoredSolution {
        method: whole.method.clone(),
        link_lengths_mm: whole.link_lengths_mm.clone(),
        track_fit: whole.track_fit,
        frames: frames as u64,
        chunk_frames: chunk_frames as u32,
        ..Default::default()
    };
    let m = &summary.metrics;
    header.rms = Some(proto::Vec2 {
        x: m.rms.x,
        y: m.rms.y,
    });
    header.max_residual_mm = m.max_residual_mm;
    header.status_counts = Some(proto::StatusCounts::from(&m.status_counts));
    let chunks = (0..frames)
        .step_by(chunk_frames)
        .map(|first| {
            let range = first..(first + chunk_frames).min(frames);
            let n = range.len() as u64;
            (
                first as u64,
                n,
                frames_of(&whole, frames, range).encode_to_vec(),
            )
        })
        .collect();
    EncodedResult {
        header: header.encode_to_vec(),
        chunks,
    }
}

/// The per-frame fields of frames `range` of `whole` (of `frames` frames).
fn frames_of(
    whole: &proto::StoredSolution,
    frames: usize,
    range: Range<usize>,
) -> proto::StoredSolution {
    // Each per-frame field holds a fixed number of values per frame (or
    // none at all).
    fn part<T: Clone>(v: &[T], frames: usize, range: &Range<usize>) -> Vec<T> {
        if v.is_empty() || frames == 0 {
            return Vec::new();
        }
        let per = v.len() / frames;
        v[range.start * per..range.end * per].to_vec()
    }
    proto::StoredSolution {
        t: part(&whole.t[..frames], frames, &range),
        x: part(&whole.x[..frames], frames, &range),
        y: part(&whole.y[..frames], frames, &range),
        angles: part(&whole.angles, frames, &range),
        iterations: part(&whole.iterations, frames, &range),
        status: part(&whole.status, frames, &range),
        tip_velocity: part(&whole.tip_velocity, frames, &range),
        tip_acceleration: part(&whole.tip_acceleration, frames, &range),
        fit_parameters: part(&whole.fit_parameters, frames, &range),
        joints_sd_mm: part(&whole.joints_sd_mm, frames, &range),
        ..Default::default()
    }
}

/// Opens a stored result from its `results` row.
pub fn open(format: &str, bytes: &[u8]) -> Result<Opened, StoreError> {
    let corrupt = |m: &str| StoreError::Corrupt(format!("stored result: {m}"));
    match format {
        WHOLE_FORMAT => Ok(Opened::Whole(Box::new(decode(bytes)?))),
        FORMAT => {
            let header =
                proto::StoredSolution::decode(bytes).map_err(|e| corrupt(&e.to_string()))?;
            let method: Method = header
                .method
                .parse()
                .map_err(|_| corrupt("unknown method"))?;
            let chain = Chain::from_lengths(header.link_lengths_mm.clone())
                .map_err(|e| corrupt(&e.to_string()))?;
            let counts = header.status_counts.unwrap_or_default();
            let rms = header.rms.unwrap_or_default();
            let summary = ResultSummary {
                method,
                chain,
                fit: header.track_fit.as_ref().map(TrackSummary::from),
                metrics: TipMetrics {
                    rms: Rms { x: rms.x, y: rms.y },
                    max_residual_mm: header.max_residual_mm,
                    status_counts: StatusCounts::from(&counts),
                },
                frames: header.frames as usize,
            };
            Ok(Opened::Chunked {
                summary: Box::new(summary),
                header: Box::new(header),
            })
        }
        other => Err(corrupt(&format!("unknown format {other:?}"))),
    }
}

/// Frames `keep` (counted from the first chunk's first frame) of
/// consecutive chunks (as read from `result_chunks`, in order) under their
/// header, decoded as one solve of those frames: a range is decoded, and
/// later reported, without the rest of its chunks.
pub fn decode_window(
    header: &proto::StoredSolution,
    chunks: &[Vec<u8>],
    keep: Range<usize>,
) -> Result<SolvedJob, StoreError> {
    let mut whole = proto::StoredSolution::default();
    for bytes in chunks {
        let c = proto::StoredSolution::decode(bytes.as_slice())
            .map_err(|e| StoreError::Corrupt(format!("stored result chunk: {e}")))?;
        whole.t.extend(c.t);
        whole.x.extend(c.x);
        whole.y.extend(c.y);
        whole.angles.extend(c.angles);
        whole.iterations.extend(c.iterations);
        whole.status.extend(c.status);
        whole.tip_velocity.extend(c.tip_velocity);
        whole.tip_acceleration.extend(c.tip_acceleration);
        whole.fit_parameters.extend(c.fit_parameters);
        whole.joints_sd_mm.extend(c.joints_sd_mm);
    }
    let frames = whole.iterations.len();
    if keep.start > keep.end || keep.end > frames {
        return Err(StoreError::Corrupt(format!(
            "stored result chunks hold {frames} frames, not frames {keep:?}"
        )));
    }
    let mut window = frames_of(&whole, frames, keep);
    window.method = header.method.clone();
    window.link_lengths_mm = header.link_lengths_mm.clone();
    window.track_fit = header.track_fit;
    from_stored(window)
}

/// The whole stored form of a solved job.
fn stored_solution(solved: &SolvedJob) -> proto::StoredSolution {
    let JobInput {
        chain,
        track,
        tip_rates,
    } = &solved.input;
    let solution = &solved.solution;
    let flat = |points: &[Point]| points.iter().flat_map(|p| [p.x, p.y]).collect::<Vec<_>>();
    let frames = &solution.frames;
    let fits = || frames.iter().filter_map(|f| f.fit.as_ref());
    proto::StoredSolution {
        method: solution.method.name().to_string(),
        link_lengths_mm: chain.lengths_mm().to_vec(),
        t: track.times().to_vec(),
        x: track.xs().to_vec(),
        y: track.ys().to_vec(),
        angles: frames
            .iter()
            .flat_map(|f| f.angles.iter().copied())
            .collect(),
        iterations: frames.iter().map(|f| f.iterations).collect(),
        status: frames
            .iter()
            .map(|f| proto::FrameStatus::from(f.status) as i32)
            .collect(),
        tip_velocity: tip_rates
            .as_ref()
            .map(|r| flat(&r.velocity))
            .unwrap_or_default(),
        tip_acceleration: tip_rates
            .as_ref()
            .map(|r| flat(&r.acceleration))
            .unwrap_or_default(),
        fit_parameters: fits().flat_map(|f| f.parameters.iter().copied()).collect(),
        joints_sd_mm: fits().flat_map(|f| flat(&f.joints_sd_mm)).collect(),
        track_fit: solution.fit.as_ref().map(proto::TrackFit::from),
        ..Default::default()
    }
}

/// Encodes a solved job whole, as results were stored before chunks (for
/// the tests of reading those).
pub fn encode_whole(solved: &SolvedJob) -> Vec<u8> {
    stored_solution(solved).encode_to_vec()
}

/// Decodes a result stored whole ([`WHOLE_FORMAT`]).
pub fn decode(bytes: &[u8]) -> Result<SolvedJob, StoreError> {
    let s = proto::StoredSolution::decode(bytes)
        .map_err(|e| StoreError::Corrupt(format!("stored solution: {e}")))?;
    from_stored(s)
}

fn from_stored(s: proto::StoredSolution) -> Result<SolvedJob, StoreError> {
    let corrupt = |m: &str| StoreError::Corrupt(format!("stored solution: {m}"));
    let method: Method = s.method.parse().map_err(|_| corrupt("unknown method"))?;
    let chain = Chain::from_lengths(s.link_lengths_mm).map_err(|e| corrupt(&e.to_string()))?;
    let n = chain.links();
    let frames = s.iterations.len();
    if s.angles.len() != frames * n || s.status.len() != frames || s.t.len() < frames {
        return Err(corrupt("inconsistent lengths"));
    }
    let track = TipTrack::new(s.t, s.x, s.y).map_err(|e| corrupt(&e.to_string()))?;
    let summary = s.track_fit.as_ref().map(TrackSummary::from);
    let per_frame = summary.as_ref().map(|f| (f.profile_terms + 1, 2 * (n + 1)));
    if let Some((p, j)) = per_frame {
        if s.fit_parameters.len() != frames * p || s.joints_sd_mm.len() != frames * j {
            return Err(corrupt("inconsistent fit lengths"));
        }
    }
    let solutions = (0..frames)
        .map(|k| {
            let status = proto::FrameStatus::try_from(s.status[k])
                .ok()
                .and_then(proto::FrameStatus::to_status)
                .ok_or_else(|| corrupt("unknown frame status"))?;
            let mut solution = FrameSolution::new(
                &chain,
                s.angles[k * n..(k + 1) * n].to_vec(),
                track.point(k),
                s.iterations[k],
                status,
            );
            solution.fit = per_frame.map(|(p, j)| FrameFit {
                parameters: s.fit_parameters[k * p..(k + 1) * p].to_vec(),
                joints_sd_mm: s.joints_sd_mm[k * j..(k + 1) * j]
                    .chunks_exact(2)
                    .map(|c| Point::new(c[0], c[1]))
                    .collect(),
            });
            Ok(solution)
        })
        .collect::<Result<Vec<_>, StoreError>>()?;
    let points = |flat: &[f64]| {
        flat.chunks_exact(2)
            .map(|c| Point::new(c[0], c[1]))
            .collect::<Vec<_>>()
    };
    let tip_rates = (!s.tip_velocity.is_empty()).then(|| TipRates {
        velocity: points(&s.tip_velocity),
        acceleration: points(&s.tip_acceleration),
    });
    Ok(SolvedJob {
        input: JobInput {
            chain,
            track,
            tip_rates,
        },
        solution: TrackSolution {
            method,
            frames: solutions,
            fit: summary,
        },
    })
}
