//! Watching a job and streaming its shapes: the long-lived operations.
//!
//! Both wake on signals, not timers: a change this process makes to any
//! job ([`LiveJobs::changed`](crate::workers::LiveJobs::changed)), each
//! frame a local worker publishes, and the service's shutdown. Only what
//! another replica does on a shared PostgreSQL cannot be announced here;
//! that is seen within [`CROSS_REPLICA_POLL`].

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::{FrameRange, JobInfo, Service, ServiceError, PIECE_FRAMES};
use crate::job::JobStatus;
use crate::report::{FrameReport, FrameShape};
use crate::storage::Dialect;
use crate::tenant::Tenant;

/// One frame of [`Service::shapes`].
#[derive(Debug, Clone, PartialEq)]
pub enum ShapeFrame {
    /// Solved moments ago by this process's worker: the shape only.
    Live {
        /// Frame index in the track.
        index: usize,
        /// Its shape.
        shape: FrameShape,
    },
    /// From the stored result, with every rate.
    Stored {
        /// Frame index in the track.
        index: usize,
        /// The whole frame.
        frame: FrameReport,
    },
}

/// How soon a watch or stream sees a change another replica made on a
/// shared PostgreSQL (changes made by this process wake it at once).
pub const CROSS_REPLICA_POLL: Duration = Duration::from_millis(250);

/// On SQLite every change is made by this process and wakes watches at
/// once; this slow look is only a safety net.
const LOCAL_SAFETY_POLL: Duration = Duration::from_secs(5);

/// How often a watch on `dialect` looks for changes no one announced.
pub(super) fn change_poll(dialect: Dialect) -> Duration {
    match dialect {
        Dialect::Postgres => CROSS_REPLICA_POLL,
        Dialect::Sqlite => LOCAL_SAFETY_POLL,
    }
}

impl Service {
    /// Waits for the next change of a job (progress or status) after
    /// `last`; ends with `ShuttingDown` when the server shuts down. It wakes
    /// as soon as this process changes any job; changes made by other
    /// replicas (PostgreSQL) are seen within [`CROSS_REPLICA_POLL`].
    pub async fn next_change(
        &self,
        tenant: &Tenant,
        id: &str,
        last: Option<&JobInfo>,
    ) -> Result<JobInfo, ServiceError> {
        let mut changes = self.live.changes();
        loop {
            self.check_accepting()?;
            changes.borrow_and_update();
            let now: JobInfo = self.job(tenant, id).await?;
            let changed = match last {
                None => true,
                Some(l) => l.status != now.status || l.progress != now.progress,
            };
            if changed {
                return Ok(now);
            }
            tokio::select! {
                _ = changes.changed() => {}
                _ = self.stopped() => {}
                _ = tokio::time::sleep(self.change_poll) => {}
            }
        }
    }

    /// The shapes of a job, frame by frame: live from this process's
    /// worker while it solves (without the rates, which need neighbouring
    /// frames), then the rest from the stored result with every rate.
    /// Ends with `ShuttingDown` at shutdown and `Conflict` if the job
    /// failed or was cancelled.
    pub async fn shapes(
        self: &Arc<Self>,
        tenant: &Tenant,
        id: &str,
    ) -> Result<ReceiverStream<Result<ShapeFrame, ServiceError>>, ServiceError> {
        self.job(tenant, id).await?;
        let (tx, rx) = mpsc::channel(64);
        let service = self.clone();
        let (tenant, id) = (tenant.clone(), id.to_string());
        tokio::spawn(async move {
            tokio::select! {
                () = service.stream_shapes(&tenant, &id, &tx) => {}
                () = service.stopped() => {
                    let _ = tx.send(Err(ServiceError::ShuttingDown)).await;
                }
                () = tx.closed() => {}
            }
        });
        Ok(ReceiverStream::new(rx))
    }

    async fn stream_shapes(
        &self,
        tenant: &Tenant,
        id: &str,
        tx: &mpsc::Sender<Result<ShapeFrame, ServiceError>>,
    ) {
        let mut sent = 0usize;
        let mut changes = self.live.changes();
        loop {
            changes.borrow_and_update();
            if let Some(live) = self.live.get(id) {
                let mut progress = live.watch();
                loop {
                    let finished = progress.borrow_and_update().1;
                    for f in live.frames_since(sent) {
                        let shape = FrameShape::of(
                            &live.chain,
                            live.track.times()[sent],
                            live.track.point(sent),
                            &f,
                        );
                        if tx
                            .send(Ok(ShapeFrame::Live { index: sent, shape }))
                            .await
                            .is_err()
                        {
                            return;
                        }
                        sent += 1;
                    }
                    if finished || progress.changed().await.is_err() {
                        break;
                    }
                }
            }
            let status = match self.job(tenant, id).await {
                Ok(j) => j.status,
                Err(e) => {
                    let _ = tx.send(Err(e)).await;
                    return;
                }
            };
            match status {
                JobStatus::Succeeded => {
                    // The rest (or all) of the frames, with their rates,
                    // one stored piece at a time.
                    let result = match self.open_result(tenant, id, FrameRange::ALL).await {
                        Ok(r) => r,
                        Err(e) => {
                            let _ = tx.send(Err(e)).await;
                            return;
                        }
                    };
                    let total = result.summary().frames;
                    for start in (sent..total).step_by(PIECE_FRAMES) {
                        let piece = start..(start + PIECE_FRAMES).min(total);
                        let frames = match result.frames(piece, |f| f).await {
                            Ok(f) => f,
                            Err(e) => {
                                let _ = tx.send(Err(e)).await;
                                return;
                            }
                        };
                        for (k, frame) in frames.into_iter().enumerate() {
                            let index = start + k;
                            if tx
                                .send(Ok(ShapeFrame::Stored { index, frame }))
                                .await
                                .is_err()
                            {
                                return;
                            }
                        }
                    }
                    return;
                }
                JobStatus::Failed | JobStatus::Cancelled => {
                    let _ = tx
                        .send(Err(ServiceError::Conflict(format!(
                            "job {id} is {}",
                            status.name()
                        ))))
                        .await;
                    return;
                }
                JobStatus::Queued | JobStatus::Running => {
                    // Not (or no longer) solving here: wait for a change.
                    tokio::select! {
                        _ = changes.changed() => {}
                        _ = tokio::time::sleep(self.change_poll) => {}
                    }
                }
            }
        }
    }
}
