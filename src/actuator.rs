//! Actuators as values: a registered actuator with the defaults its jobs
//! inherit, and the stored versions of its voltage model.
//!
//! Storage keeps these and the service returns them as they are: one type
//! per noun, from the database row to the client's JSON.

use serde::Serialize;
use utoipa::ToSchema;

use crate::model::VoltageModel;
use crate::solver::SolveOptions;

/// A registered actuator.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Actuator {
    /// UUID v7, time-ordered (listings page by it).
    pub id: String,
    /// The lab's name for it.
    pub name: String,
    /// Length L, mm.
    pub length_mm: f64,
    /// Width, mm (recorded for the lab; the planar chain does not use it).
    pub width_mm: f64,
    /// Thickness, mm (likewise).
    pub thickness_mm: f64,
    /// Links of its chain model.
    pub links: u32,
    /// Default solve options of its jobs.
    pub options: SolveOptions,
    /// Creation time, ms since the epoch.
    pub created_at_ms: i64,
}

/// One stored version of an actuator's voltage model: every calibration
/// adds one, and the latest is the one predictions use.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct StoredModel {
    /// Its actuator.
    pub actuator_id: String,
    /// 1 for the first calibration, +1 per refit.
    #[schema(minimum = 1)]
    pub version: u32,
    /// ms since the epoch.
    pub created_at_ms: i64,
    /// The model.
    pub model: VoltageModel,
}
