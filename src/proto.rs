//! The protobuf messages of `proto/eapshape/v1/eapshape.proto` (generated
//! at build time) and their conversions from the library's types.
//!
//! Both front ends use these conversions: the gRPC service, and the HTTP
//! API when a client asks for `application/x-protobuf`, so the two can never
//! carry different numbers.

#![allow(missing_docs, clippy::all)]

tonic::include_proto!("eapshape.v1");

/// The encoded descriptor set of the schema, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/eapshape_descriptor.bin"));

use crate::accuracy::StatusCounts as Counts;
use crate::model::{StepFit as ModelStepFit, VoltageModel as Model};
use crate::report::{FrameReport, FrameShape, ShapeReport as Report};
use crate::solver::track::{NoiseSource, TrackSummary};
use crate::solver::FrameStatus as Status;

impl From<Status> for FrameStatus {
    fn from(s: Status) -> Self {
        match s {
            Status::Ok => FrameStatus::Ok,
            Status::Unreachable => FrameStatus::Unreachable,
            Status::NotConverged => FrameStatus::NotConverged,
            Status::Outlier => FrameStatus::Outlier,
            Status::AtMaxDeflection => FrameStatus::AtMaxDeflection,
        }
    }
}

impl FrameStatus {
    /// The library's status, if this is one.
    pub fn to_status(self) -> Option<Status> {
        match self {
            FrameStatus::Ok => Some(Status::Ok),
            FrameStatus::Unreachable => Some(Status::Unreachable),
            FrameStatus::NotConverged => Some(Status::NotConverged),
            FrameStatus::Outlier => Some(Status::Outlier),
            FrameStatus::AtMaxDeflection => Some(Status::AtMaxDeflection),
            FrameStatus::Unspecified => None,
        }
    }
}

fn vec2(p: [f64; 2]) -> Option<Vec2> {
    Some(Vec2 { x: p[0], y: p[1] })
}

impl Frame {
    /// A live frame `index`: its shape, without the rates that need its
    /// neighbours.
    pub fn from_shape(index: usize, f: &FrameShape) -> Self {
        Frame {
            index: index as u64,
            t: f.t,
            target: vec2(f.target),
            tip: vec2(f.tip),
            residual: f.residual,
            status: FrameStatus::from(f.status) as i32,
            iterations: f.iterations,
            angles: f.angles.clone(),
            joint_angles: f.joint_angles.clone(),
            joints: f.joints.iter().map(|p| Vec2 { x: p[0], y: p[1] }).collect(),
            curvature: f.curvature.clone(),
            ..Frame::default()
        }
    }

    /// A stored frame, every rate included.
    pub fn from_report(index: usize, f: &FrameReport) -> Self {
        Frame {
            angular_velocity: f.angular_velocity.clone(),
            angular_acceleration: f.angular_acceleration.clone(),
            angular_velocity_jacobian: f.angular_velocity_jacobian.clone(),
            angular_acceleration_jacobian: f.angular_acceleration_jacobian.clone(),
            tip_velocity: vec2(f.tip_velocity),
            tip_acceleration: vec2(f.tip_acceleration),
            joints_sd_mm: f
                .joints_sd_mm
                .iter()
                .flatten()
                .map(|p| Vec2 { x: p[0], y: p[1] })
                .collect(),
            profile: f.profile.clone().unwrap_or_default(),
            ..Frame::from_shape(index, &f.shape)
        }
    }
}

impl From<&Report> for ShapeReport {
    fn from(r: &Report) -> Self {
        ShapeReport::of_range(r, 0)
    }
}

impl ShapeReport {
    /// A report whose frames are a range of a track's starting at frame
    /// `first`: each frame keeps its index in the whole track.
    pub fn of_range(r: &Report, first: usize) -> Self {
        ShapeReport {
            method: r.method.name().to_string(),
            links: r.links as u32,
            length_mm: r.length_mm,
            link_lengths_mm: r.link_lengths_mm.clone(),
            rms: Some(Vec2 {
                x: r.rms.x,
                y: r.rms.y,
            }),
            max_residual_mm: r.max_residual_mm,
            status_counts: Some(StatusCounts::from(&r.status_counts)),
            noise_mm: r.noise_mm,
            track_fit: r.track_fit.as_ref().map(TrackFit::from),
            frames: r
                .frames
                .iter()
                .enumerate()
                .map(|(k, f)| Frame::from_report(first + k, f))
                .collect(),
        }
    }
}

impl From<&Counts> for StatusCounts {
    fn from(c: &Counts) -> Self {
        StatusCounts {
            ok: c.ok as u64,
            unreachable: c.unreachable as u64,
            not_converged: c.not_converged as u64,
            outlier: c.outlier as u64,
            at_max_deflection: c.at_max_deflection as u64,
        }
    }
}

impl From<&StatusCounts> for Counts {
    fn from(c: &StatusCounts) -> Self {
        Counts {
            ok: c.ok as usize,
            unreachable: c.unreachable as usize,
            not_converged: c.not_converged as usize,
            outlier: c.outlier as usize,
            at_max_deflection: c.at_max_deflection as usize,
        }
    }
}

impl From<&TrackSummary> for TrackFit {
    fn from(f: &TrackSummary) -> Self {
        TrackFit {
            noise_mm: f.noise_mm,
            noise_estimated: f.noise_source == NoiseSource::Estimated,
            tips_noise_mm: f.tips_noise_mm,
            noise_xy_mm: f.noise_xy_mm.map(|[x, y]| Vec2 { x, y }),
            fit_sigma_mm: f.fit_sigma_mm,
            amplitude_smoothing: f.amplitude_smoothing,
            profile_smoothing: f.profile_smoothing,
            shape_smoothing: f.shape_smoothing,
            profile_terms: f.profile_terms as u32,
            outliers: f.outliers as u64,
            burst_frames: f.burst_frames as u64,
            projected: f.projected as u64,
            iterations: f.iterations,
        }
    }
}

impl From<&TrackFit> for TrackSummary {
    fn from(f: &TrackFit) -> Self {
        TrackSummary {
            noise_mm: f.noise_mm,
            noise_source: if f.noise_estimated {
                NoiseSource::Estimated
            } else {
                NoiseSource::Given
            },
            tips_noise_mm: f.tips_noise_mm,
            noise_xy_mm: f.noise_xy_mm.as_ref().map(|v| [v.x, v.y]),
            fit_sigma_mm: f.fit_sigma_mm,
            amplitude_smoothing: f.amplitude_smoothing,
            profile_smoothing: f.profile_smoothing,
            shape_smoothing: f.shape_smoothing,
            profile_terms: f.profile_terms as usize,
            outliers: f.outliers as usize,
            burst_frames: f.burst_frames as usize,
            projected: f.projected as usize,
            iterations: f.iterations,
        }
    }
}

impl VoltageModel {
    /// The protobuf form of a stored model version.
    pub fn from_model(m: &Model, actuator_id: &str, version: u32) -> Self {
        VoltageModel {
            format: m.format.clone(),
            length_mm: m.length_mm,
            links: m.links as u32,
            window_start_s: m.window_s[0],
            window_end_s: m.window_s[1],
            starts_at_neutral: m.starts_at_neutral,
            steps: m.steps.iter().map(step_fit).collect(),
            version,
            actuator_id: actuator_id.to_string(),
        }
    }
}

fn step_fit(s: &ModelStepFit) -> StepFit {
    StepFit {
        voltage: s.voltage,
        a: s.a.0.to_vec(),
        b: s.b.0.to_vec(),
        rms_x_mm: s.rms_x_mm,
        rms_y_mm: s.rms_y_mm,
        window_start_s: s.window_s[0],
        window_end_s: s.window_s[1],
        samples: s.samples as u64,
    }
}
