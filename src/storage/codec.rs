//! How results are stored.
//!
//! A result is stored as the protobuf `eapshape.v1.StoredSolution`: the
//! track, the solved angles and each frame's iterations and status, and
//! nothing derived (a [`SolvedJob`]). A 9,000-frame, 16-link job is 9,000 × (16 + 3) doubles
//! plus a few bytes a frame, about 1.4 MB, where the full JSON report is
//! about 31 MB; encoding and decoding are memcpy-like (packed doubles), and
//! rebuilding the report from it ([`SolvedJob::report`], the service's
//! business, not storage's) is a few milliseconds of arithmetic. Doubles
//! round-trip exactly.

use prost::Message;

use super::StoreError;
use crate::job::{JobInput, SolvedJob};
use crate::kinematics::{Chain, Point};
use crate::proto;
use crate::rates::TipRates;
use crate::solver::track::TrackSummary;
use crate::solver::{FrameFit, FrameSolution, Method, TrackSolution};
use crate::track::TipTrack;

/// The `format` column value of results written by this module.
pub const FORMAT: &str = "eapshape.v1.StoredSolution";

/// Encodes a solved job.
pub fn encode(solved: &SolvedJob) -> Vec<u8> {
    let JobInput {
        chain,
        track,
        tip_rates,
    } = &solved.input;
    let solution = &solved.solution;
    let flat = |points: &[Point]| points.iter().flat_map(|p| [p.x, p.y]).collect::<Vec<_>>();
    let frames = &solution.frames;
    let fits = || frames.iter().filter_map(|f| f.fit.as_ref());
    let stored = proto::StoredSolution {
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
    };
    stored.encode_to_vec()
}

/// Decodes a stored result.
pub fn decode(bytes: &[u8]) -> Result<SolvedJob, StoreError> {
    let corrupt = |m: &str| StoreError::Corrupt(format!("stored solution: {m}"));
    let s = proto::StoredSolution::decode(bytes).map_err(|e| corrupt(&e.to_string()))?;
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
