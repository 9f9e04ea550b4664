//! The service layer: every operation of the API, once.
//!
//! The HTTP and gRPC front ends translate their requests into calls on
//! [`Service`] and its answers back into their formats; validation,
//! storage, queueing and solving all happen here, so the two protocols
//! cannot drift apart.

mod access;
pub mod error;
mod plots;
mod rate;
mod results;
pub mod spec;
mod stream;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{watch, Semaphore};

pub use error::{ErrorCode, ServiceError};
pub use results::{FrameRange, OpenResult, MAX_WHOLE_FRAMES, PIECE_FRAMES};
use spec::{ActuatorDefaults, ActuatorSpec, CalibrationSpec, JobSpec};
pub use stream::{ShapeFrame, CROSS_REPLICA_POLL};

pub use crate::actuator::{Actuator, StoredModel};
use crate::error::InputError;
pub use crate::job::JobInfo;
use crate::job::{JobStatus, ResolvedJob, SolvedJob};
use crate::model::{Calibration, FitOptions, VoltageModel};
use crate::report::ShapeReport;
use crate::solver;
use crate::storage::{self, Inserted, NewJob, QueueLimits, Store};
use crate::telemetry::Telemetry;
use crate::tenant::Tenant;
use crate::track::TipTrack;
use crate::workers::{Doorbell, LiveJobs, Liveness};

/// Limits the service enforces.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Queued jobs at most; beyond, submissions get "queue full".
    pub queue_limit: u64,
    /// Queued jobs of one tenant at most, so one lab cannot fill the queue
    /// for all.
    pub tenant_queue_limit: u64,
    /// Requests per second one keyed tenant may make (a burst of two
    /// seconds' worth allowed); 0: no limit.
    pub tenant_rate_per_s: f64,
    /// Frames a job may have.
    pub max_frames_per_job: usize,
    /// Frames a synchronous solve may have.
    pub max_sync_frames: usize,
    /// Concurrent synchronous solves (each on a blocking thread). Twice the
    /// cores keeps them busy while other requests parse, encode and write.
    pub sync_solvers: usize,
    /// Longest a synchronous solve may take before the client is told to
    /// submit a job instead: frames bound a request's size, this its cost
    /// (many links and a hard SQP can take seconds a frame).
    pub sync_timeout: Duration,
}

/// One page of a listing.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Page<T> {
    /// The items, in creation order.
    pub items: Vec<T>,
    /// The cursor of the next page (`after=`), if there may be one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next: Option<String>,
}

/// Largest page.
pub const MAX_PAGE: u32 = 1000;

/// How long `/readyz` and `/metrics` wait for the database: a probe must
/// answer within a load balancer's patience, outage or not.
pub const READY_TIMEOUT: Duration = Duration::from_millis(800);

/// Largest encoded page, bytes: a page stops early (with a `next` cursor)
/// rather than grow past it, so a listing stays well inside the 4 MiB a
/// default gRPC client takes, whatever the items hold.
pub const MAX_PAGE_BYTES: usize = 1 << 20;

impl<T: Serialize> Page<T> {
    /// The page of `items` (in cursor order) that fits [`MAX_PAGE_BYTES`],
    /// always at least one item; `full` says the store had more to give.
    fn within_budget(mut items: Vec<T>, full: bool, id: impl Fn(&T) -> &String) -> Self {
        let mut bytes = 0;
        let mut keep = items.len();
        for (i, item) in items.iter().enumerate() {
            bytes += serde_json::to_vec(item).map_or(0, |v| v.len());
            if i > 0 && bytes > MAX_PAGE_BYTES {
                keep = i;
                break;
            }
        }
        let cut = keep < items.len();
        items.truncate(keep);
        let next = (full || cut)
            .then(|| items.last().map(|item| id(item).clone()))
            .flatten();
        Self { items, next }
    }
}

/// Every operation of the API, with what it needs: the database, the
/// limits, the doorbell of the local worker pool and its live jobs. The
/// front ends hold it in an `Arc` and call nothing else.
pub struct Service {
    store: Store,
    limits: Limits,
    doorbell: Arc<Doorbell>,
    live: Arc<LiveJobs>,
    telemetry: Arc<Telemetry>,
    sync_solvers: Arc<Semaphore>,
    liveness: Option<Liveness>,
    /// `true` from shutdown on: a watch, so waiting streams wake at once.
    stopping: watch::Sender<bool>,
    /// How often a watch looks for changes no one announced here.
    change_poll: Duration,
    /// Each keyed tenant's request budget.
    rates: rate::TenantRates,
}

impl Service {
    /// A service over `store`.
    pub fn new(
        store: Store,
        limits: Limits,
        doorbell: Arc<Doorbell>,
        live: Arc<LiveJobs>,
        telemetry: Arc<Telemetry>,
    ) -> Self {
        Self {
            change_poll: stream::change_poll(store.dialect()),
            store,
            sync_solvers: Arc::new(Semaphore::new(limits.sync_solvers.max(1))),
            limits,
            doorbell,
            live,
            telemetry,
            liveness: None,
            stopping: watch::Sender::default(),
            rates: rate::TenantRates::default(),
        }
    }

    /// Attaches the worker pool's liveness for readiness checks.
    pub fn with_liveness(mut self, liveness: Liveness) -> Self {
        self.liveness = Some(liveness);
        self
    }

    /// The process's metrics.
    pub fn telemetry(&self) -> &Telemetry {
        &self.telemetry
    }

    /// Refuses new work from now on, and ends open watches and streams
    /// (shutdown): a client watching a job that will only run after the
    /// restart must not hold the server up.
    pub fn stop_accepting(&self) {
        self.stopping.send_replace(true);
    }

    /// False once the server is shutting down.
    pub fn is_accepting(&self) -> bool {
        !*self.stopping.borrow()
    }

    /// Closes the database pool (after shutdown).
    pub async fn close(&self) {
        self.store.close().await;
    }

    /// Resolves when the server starts shutting down.
    pub async fn stopped(&self) {
        let mut rx = self.stopping.subscribe();
        let _ = rx.wait_for(|stop| *stop).await;
    }

    fn check_accepting(&self) -> Result<(), ServiceError> {
        if self.is_accepting() {
            Ok(())
        } else {
            Err(ServiceError::ShuttingDown)
        }
    }

    /// Registers an actuator.
    pub async fn create_actuator(
        &self,
        tenant: &Tenant,
        spec: ActuatorSpec,
    ) -> Result<Actuator, ServiceError> {
        let options = spec.validate()?;
        let record = Actuator {
            id: uuid::Uuid::now_v7().to_string(),
            name: spec.name.trim().to_string(),
            length_mm: spec.length_mm,
            width_mm: spec.width_mm,
            thickness_mm: spec.thickness_mm,
            links: spec.links.unwrap_or(crate::kinematics::DEFAULT_LINKS) as u32,
            options,
            created_at_ms: storage::now_ms(),
        };
        self.store.insert_actuator(tenant, &record).await?;
        tracing::info!(id = %record.id, name = %record.name, "actuator registered");
        Ok(record)
    }

    /// One actuator.
    pub async fn actuator(&self, tenant: &Tenant, id: &str) -> Result<Actuator, ServiceError> {
        check_id("actuator", id)?;
        let record =
            self.store
                .actuator(tenant, id)
                .await?
                .ok_or_else(|| ServiceError::NotFound {
                    what: "actuator",
                    id: id.to_string(),
                })?;
        Ok(record)
    }

    /// A page of actuators.
    pub async fn actuators(
        &self,
        tenant: &Tenant,
        after: Option<&str>,
        limit: Option<u32>,
    ) -> Result<Page<Actuator>, ServiceError> {
        let limit = page_limit(limit)?;
        let items = self.store.actuators(tenant, after, limit).await?;
        let full = items.len() == limit as usize;
        Ok(Page::within_budget(items, full, |a| &a.id))
    }

    async fn resolve(&self, tenant: &Tenant, spec: &JobSpec) -> Result<ResolvedJob, ServiceError> {
        let actuator = match &spec.actuator_id {
            // A path id that long is not found; a field that long is wrong.
            Some(id) if id.chars().count() > MAX_ID_LEN => {
                return Err(InputError::invalid(
                    "actuator_id",
                    format!("must be at most {MAX_ID_LEN} characters (ids are 36-character UUIDs)"),
                )
                .into())
            }
            Some(id) => Some(self.actuator(tenant, id).await?),
            None => None,
        };
        let defaults = actuator.as_ref().map(|a| ActuatorDefaults {
            id: a.id.clone(),
            length_mm: a.length_mm,
            links: a.links as usize,
            options: a.options.clone(),
        });
        let model = match (&spec.schedule, &actuator) {
            (Some(_), Some(a)) => Some(self.current_model(&a.id).await?.ok_or_else(|| {
                ServiceError::Conflict(format!(
                    "actuator {} has no voltage model yet; calibrate it first (HTTP POST /v1/actuators/{}/calibrations, or gRPC Calibrate)",
                    a.id, a.id
                ))
            })?),
            (Some(_), None) => {
                return Err(InputError::invalid("actuator_id", "a voltage schedule needs the actuator whose model predicts it").into())
            }
            _ => None,
        };
        let resolved = spec::resolve(spec, defaults.as_ref(), model.as_ref().map(|m| &m.model))?;
        Ok(resolved)
    }

    /// Stores and queues a job. A known `idempotency_key` returns the job
    /// it created (or a conflict, if the request differs).
    pub async fn submit(
        &self,
        tenant: &Tenant,
        spec: JobSpec,
        idempotency_key: Option<String>,
    ) -> Result<JobInfo, ServiceError> {
        self.check_accepting()?;
        let resolved = self.resolve(tenant, &spec).await?;
        if resolved.frames() > self.limits.max_frames_per_job {
            return Err(ServiceError::TooLarge(format!(
                "{} frames exceed this server's limit of {} frames per job",
                resolved.frames(),
                self.limits.max_frames_per_job
            )));
        }
        let request_hash = fingerprint(&serde_json::to_string(&spec).expect("specs serialise"));
        let job = NewJob {
            id: uuid::Uuid::now_v7().to_string(),
            tenant: tenant.clone(),
            job: resolved,
            idempotency_key: idempotency_key.as_deref().map(|k| tenant.scoped_key(k)),
            request_hash: request_hash.clone(),
        };
        let limits = QueueLimits {
            total: self.limits.queue_limit,
            per_tenant: self.limits.tenant_queue_limit,
        };
        match self.store.insert_job(&job, limits).await? {
            Inserted::New(record) => {
                tracing::info!(id = %record.id, frames = record.progress.total, "job queued");
                self.doorbell.ring();
                Ok(record)
            }
            Inserted::Existing(record, hash) if hash == request_hash => Ok(record),
            Inserted::Existing(record, _) => Err(ServiceError::Conflict(format!(
                "Idempotency-Key {:?} was used for a different request (job {})",
                idempotency_key.unwrap_or_default(),
                record.id
            ))),
            Inserted::QueueFull => Err(ServiceError::QueueFull {
                limit: self.limits.queue_limit,
                whose: "",
                retry_after_s: 5,
            }),
            Inserted::TenantQueueFull => Err(ServiceError::QueueFull {
                limit: self.limits.tenant_queue_limit,
                whose: " of this tenant",
                retry_after_s: 5,
            }),
        }
    }

    /// One job.
    pub async fn job(&self, tenant: &Tenant, id: &str) -> Result<JobInfo, ServiceError> {
        check_id("job", id)?;
        self.store
            .job(tenant, id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "job",
                id: id.to_string(),
            })
    }

    /// Cancels a queued or running job.
    pub async fn cancel(&self, tenant: &Tenant, id: &str) -> Result<JobInfo, ServiceError> {
        let before = self.job(tenant, id).await?;
        if before.status.is_final() {
            return Err(ServiceError::Conflict(format!(
                "job {id} already {}; only queued or running jobs can be cancelled",
                before.status.name()
            )));
        }
        let after = self
            .store
            .cancel(tenant, id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "job",
                id: id.to_string(),
            })?;
        self.live.changed();
        tracing::info!(
            id,
            from = before.status.name(),
            to = after.status.name(),
            "job cancel requested"
        );
        Ok(after)
    }

    /// A page of jobs, optionally of one status.
    pub async fn jobs(
        &self,
        tenant: &Tenant,
        status: Option<&str>,
        after: Option<&str>,
        limit: Option<u32>,
    ) -> Result<Page<JobInfo>, ServiceError> {
        let status = status
            .map(|s| {
                s.parse::<JobStatus>()
                    .map_err(|m| InputError::invalid("status", m))
            })
            .transpose()?;
        let limit = page_limit(limit)?;
        let items = self.store.jobs(tenant, status, after, limit).await?;
        let full = items.len() == limit as usize;
        Ok(Page::within_budget(items, full, |j: &JobInfo| &j.id))
    }

    /// Solves a short track directly, on a blocking thread, and hands the
    /// report to `encode` on that same thread: the front end's encoding
    /// (JSON, protobuf) of a long report is work for a blocking thread too,
    /// and doing both in one task saves a hop and bounds the encoders by
    /// the same limit as the solvers.
    pub async fn solve<T, F>(
        &self,
        tenant: &Tenant,
        spec: JobSpec,
        encode: F,
    ) -> Result<T, ServiceError>
    where
        T: Send + 'static,
        F: FnOnce(ShapeReport) -> T + Send + 'static,
    {
        self.check_accepting()?;
        let resolved = self.resolve(tenant, &spec).await?;
        if resolved.frames() > self.limits.max_sync_frames {
            return Err(ServiceError::TooLarge(format!(
                "{} frames exceed the synchronous limit of {} frames; submit it as a job instead (HTTP POST /v1/jobs, or gRPC SubmitJob)",
                resolved.frames(),
                self.limits.max_sync_frames
            )));
        }
        let limit = self.limits.sync_timeout;
        let deadline = tokio::time::Instant::now() + limit;
        let too_long = || {
            ServiceError::TooLarge(format!(
                "the solve took longer than the synchronous limit of {} s; submit it as a job \
                 instead (HTTP POST /v1/jobs, or gRPC SubmitJob)",
                limit.as_secs_f64()
            ))
        };
        // Waiting for a free solver counts against the same deadline.
        let permit = tokio::time::timeout_at(deadline, self.sync_solvers.clone().acquire_owned())
            .await
            .map_err(|_| too_long())?
            .map_err(|_| ServiceError::ShuttingDown)?;
        let started = Instant::now();
        // Past the deadline the client gets its answer at once and the
        // solve stops after its current frame; the permit is held until
        // then, so abandoned solves still count against the limit.
        let give_up = Arc::new(AtomicBool::new(false));
        let stop = give_up.clone();
        let solving = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            solve_resolved_until(&resolved, &stop).map(encode)
        });
        let encoded = match tokio::time::timeout_at(deadline, solving).await {
            Ok(joined) => joined.map_err(|e| ServiceError::Internal(e.to_string()))??,
            Err(_) => {
                give_up.store(true, Ordering::Relaxed);
                return Err(too_long());
            }
        };
        self.telemetry
            .sync_solve_seconds
            .observe(started.elapsed().as_secs_f64());
        Ok(encoded)
    }

    /// Fits and stores a voltage model for an actuator.
    pub async fn calibrate(
        &self,
        tenant: &Tenant,
        actuator_id: &str,
        spec: CalibrationSpec,
    ) -> Result<StoredModel, ServiceError> {
        let actuator = self.actuator(tenant, actuator_id).await?;
        let mut calibrations = Vec::with_capacity(spec.calibrations.len());
        for (i, c) in spec.calibrations.into_iter().enumerate() {
            let track = TipTrack::try_from(c.track).map_err(|e| {
                InputError::invalid(format!("calibrations[{i}].track"), e.to_string())
            })?;
            calibrations.push(Calibration {
                voltage: c.voltage,
                track,
            });
        }
        let options = FitOptions {
            length_mm: actuator.length_mm,
            links: actuator.links as usize,
            start_at_neutral: spec.start_at_neutral,
        };
        // The tracks come back from the fit to be stored beside the model.
        let (model, calibrations) = tokio::task::spawn_blocking(move || {
            (VoltageModel::fit(&calibrations, &options), calibrations)
        })
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
        let model = model.map_err(|e| match e {
            InputError::Invalid { field, message } => {
                InputError::invalid(field.replacen("tracks", "calibrations", 1), message)
            }
            other => other,
        })?;
        let stored = self
            .store
            .insert_model(actuator_id, model, &calibrations)
            .await?;
        tracing::info!(actuator = actuator_id, version = stored.version,
            voltages = ?stored.model.voltages(), "voltage model stored");
        Ok(stored)
    }

    /// The current voltage model of an actuator.
    pub async fn model(
        &self,
        tenant: &Tenant,
        actuator_id: &str,
    ) -> Result<StoredModel, ServiceError> {
        self.actuator(tenant, actuator_id).await?;
        self.current_model(actuator_id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "voltage model of actuator",
                id: actuator_id.to_string(),
            })
    }

    async fn current_model(&self, actuator_id: &str) -> Result<Option<StoredModel>, ServiceError> {
        Ok(self.store.model(actuator_id).await?)
    }

    /// Every stored model version of an actuator.
    pub async fn model_versions(
        &self,
        tenant: &Tenant,
        actuator_id: &str,
    ) -> Result<Vec<u32>, ServiceError> {
        self.actuator(tenant, actuator_id).await?;
        Ok(self.store.model_versions(actuator_id).await?)
    }

    /// Readiness: the database answers and every worker is alive.
    pub async fn ready(&self) -> Result<(), String> {
        // The driver's words can name hosts and users: they go to the log,
        // and the open `/readyz` says only what is wrong.
        match tokio::time::timeout(READY_TIMEOUT, self.store.ping()).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "readiness: the database takes no write");
                return Err("database unavailable".into());
            }
            Err(_) => {
                tracing::warn!("readiness: the database did not answer within {READY_TIMEOUT:?}");
                return Err("database unavailable".into());
            }
        }
        if let Some(l) = &self.liveness {
            let (alive, expected) = l.workers();
            if alive < expected {
                return Err(format!("{alive} of {expected} workers alive"));
            }
        }
        if !self.is_accepting() {
            return Err("shutting down".into());
        }
        Ok(())
    }

    /// The Prometheus exposition text. It is served during a database
    /// outage too — an outage is when it is wanted most — without the job
    /// counts, and with `eapshape_database_up 0`.
    pub async fn metrics_text(&self) -> String {
        let counts = match tokio::time::timeout(READY_TIMEOUT, self.store.job_counts()).await {
            Ok(Ok(counts)) => Some(counts),
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "metrics: job counts unavailable");
                None
            }
            Err(_) => {
                tracing::warn!("metrics: job counts took longer than {READY_TIMEOUT:?}");
                None
            }
        };
        self.telemetry.render(counts.as_deref())
    }
}

/// Solves a resolved job in the calling (blocking) thread.
pub fn solve_resolved(job: &ResolvedJob) -> Result<ShapeReport, ServiceError> {
    solve_resolved_until(job, &AtomicBool::new(false))
}

/// [`solve_resolved`], stopping between frames once `stop` is set (the
/// answer is then of no use and is dropped).
fn solve_resolved_until(job: &ResolvedJob, stop: &AtomicBool) -> Result<ShapeReport, ServiceError> {
    let input = job.input()?;
    let solution = solver::solve_track(&input.chain, &input.track, &job.options, |_| {
        if stop.load(Ordering::Relaxed) {
            std::ops::ControlFlow::Break(())
        } else {
            std::ops::ControlFlow::Continue(())
        }
    })?;
    Ok(SolvedJob { input, solution }.report())
}

/// Ids are UUIDs the service handed out: an empty one (gRPC lets a client
/// forget the field) is a mistake worth naming, and a very long one is not
/// echoed back whole. Any other id that names nothing — blanks included —
/// is simply not found: the API documents the id as a string, and every
/// string is a fair question.
fn check_id(what: &'static str, id: &str) -> Result<(), ServiceError> {
    if id.is_empty() {
        return Err(InputError::invalid("id", format!("the {what} id is empty")).into());
    }
    if id.len() > MAX_ID_LEN || id.chars().any(char::is_control) {
        // No such id exists; say so without echoing it whole.
        let shown: String = id
            .chars()
            .take(MAX_ID_LEN)
            .filter(|c| !c.is_control())
            .collect();
        return Err(ServiceError::NotFound {
            what,
            id: format!("{shown}…"),
        });
    }
    Ok(())
}

/// The longest id looked up (service ids are 36-character UUIDs).
const MAX_ID_LEN: usize = 64;

fn page_limit(limit: Option<u32>) -> Result<u32, ServiceError> {
    match limit.unwrap_or(100) {
        0 => Err(InputError::invalid("limit", "must be at least 1").into()),
        n if n > MAX_PAGE => {
            Err(InputError::invalid("limit", format!("must be at most {MAX_PAGE}, got {n}")).into())
        }
        n => Ok(n),
    }
}

/// FNV-1a, 64 bits: enough to tell a retried request from a different one
/// reusing its idempotency key.
fn fingerprint(text: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}
