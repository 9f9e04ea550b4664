//! Pictures of a job's result and of an actuator's model (see
//! [`crate::plot`]). A result's frames stream past and only those the
//! picture draws are kept, so a picture of any result costs bounded memory
//! and one pass over its chunks.

use tokio_stream::StreamExt;

use super::{FrameRange, Service, ServiceError};
use crate::plot::{render_model, JobPlot, PlotError, PlotKind};
use crate::report::FrameReport;
use crate::tenant::Tenant;

impl From<PlotError> for ServiceError {
    fn from(e: PlotError) -> Self {
        match e {
            PlotError::Draw(detail) => ServiceError::Internal(detail),
            other => ServiceError::Conflict(other.to_string()),
        }
    }
}

impl Service {
    /// The SVG picture `kind` of a succeeded job's result (409 before).
    pub async fn job_plot(
        &self,
        tenant: &Tenant,
        id: &str,
        kind: PlotKind,
    ) -> Result<String, ServiceError> {
        let open = self
            .open_result(tenant, id, FrameRange::new(None, None, ["from", "to"])?)
            .await?;
        let summary = open.summary();
        let mut plot = JobPlot::new(
            summary.method,
            summary.chain.links(),
            summary.metrics.rms,
            summary.fit.as_ref().map(|f| f.noise_mm),
            summary.frames,
        );
        let sampler = plot.sampler();
        // Each piece is thinned on its blocking thread; the flagged-frame
        // cap, which needs the count so far, is applied here.
        let mut pieces = open.pieces(move |start, frames| {
            frames
                .into_iter()
                .enumerate()
                .map(|(k, f)| (start + k, f))
                .filter(|(k, f)| sampler.keeps(*k, f.shape.status))
                .collect::<Vec<(usize, FrameReport)>>()
        });
        while let Some(piece) = pieces.next().await {
            for (k, frame) in piece? {
                plot.push(k, &frame);
            }
        }
        tokio::task::spawn_blocking(move || plot.render(kind))
            .await
            .map_err(|e| ServiceError::Internal(e.to_string()))?
            .map_err(ServiceError::from)
    }

    /// The SVG picture of an actuator's current voltage model over the
    /// calibration tracks it was fitted to (404 with no model).
    pub async fn model_plot(
        &self,
        tenant: &Tenant,
        actuator_id: &str,
    ) -> Result<String, ServiceError> {
        let stored = self.model(tenant, actuator_id).await?;
        let tracks = self
            .store
            .model_calibrations(actuator_id, stored.version)
            .await?;
        tokio::task::spawn_blocking(move || render_model(&stored.model, &tracks))
            .await
            .map_err(|e| ServiceError::Internal(e.to_string()))?
            .map_err(ServiceError::from)
    }
}
