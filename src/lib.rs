//! # eapshape
//!
//! The whole shape of a bending soft actuator at every instant, from nothing
//! more than where its tip was.
//!
//! An electroactive-polymer actuator is modelled as a planar hyper-redundant
//! chain ([`kinematics::Chain`], 16 links by default) and each frame of a
//! measured tip track ([`track::TipTrack`]) is turned into a whole shape by
//! constrained inverse kinematics ([`solver`], AngleOPT and the paper's
//! baselines). [`rates`] adds angular velocities and accelerations,
//! [`accuracy`] the paper's accuracy measures, and [`report`] assembles the
//! document the CLI prints.
//!
//! The numerical modules are pure: no I/O, no async, no global state.
//! Units: millimetres, seconds, radians. Angles are absolute from +x; the
//! neutral actuator lies along +y.
//!
//! The service is built on them in layers that each use only those below
//! (the README draws them; a test enforces them): the domain values
//! ([`job`], [`actuator`]), [`storage`], the job pool ([`workers`]), the one
//! [`service`] layer, the [`http`] and [`grpc`] front ends, and the
//! application ([`server::App`]) that assembles them.

pub mod accuracy;
pub mod actuator;
pub mod cli;
pub mod config;
pub mod error;
pub mod grpc;
pub mod http;
pub mod job;
pub mod json;
pub mod kinematics;
pub mod model;
pub mod plot;
pub mod proto;
pub mod rates;
pub mod report;
pub mod server;
pub mod service;
pub mod solver;
pub mod storage;
pub mod telemetry;
pub mod tenant;
pub mod track;
pub mod workers;

pub use error::InputError;
pub use kinematics::{Chain, Point};
pub use report::ShapeReport;
pub use solver::{FrameSolution, FrameStatus, Method, SolveOptions, TrackSolver};
pub use track::TipTrack;
