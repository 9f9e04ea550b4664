//! The numerical library on its own — kinematics, the solvers, rates, the
//! voltage model — against truth known independently of it: analytic arcs,
//! elastica, closed-form two-link answers and the simulated track in
//! `tests/data/`. Pure functions only: no processes, sockets or databases.
//!
//! One test binary rather than one per file: each binary links the whole
//! crate, and on two cores the links cost more than the tests.

#[path = "../common/mod.rs"]
mod common;

mod angleopt;
mod baselines;
mod finite_answers;
mod kinematics;
mod model;
mod rates;
mod shape_truth;
mod track_truth;
