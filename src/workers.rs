//! The job pool: a fixed number of plain OS threads that claim jobs from the
//! database and solve them. Solves never run on the async runtime's
//! threads; a worker reaches the (async) store through the runtime's
//! handle, blocking only itself.
//!
//! A worker renews its lease every [`WorkerSettings::heartbeat`] with the
//! frames done so far, which is also how it learns that its job was
//! cancelled: the renewal finds the job no longer running under its name,
//! and the solve stops between two frames. On shutdown, workers finish the
//! job in hand within the grace period; after it, they hand the job back to
//! the queue between frames, for the next start.
//!
//! Through a database outage workers back off (100 ms, doubling up to the
//! poll interval) rather than spin; a job in hand goes on solving, and its
//! end is written once the database is back. That write is conditional on
//! the worker's lease, so whether it lands or another worker took the job
//! over meanwhile, the job ends once.
//!
//! Nothing here waits by polling what it could be told: idle workers sleep
//! on a [`Doorbell`] that a submission (or, on PostgreSQL, another
//! replica's `NOTIFY`) rings, and the pool's shutdown waits on the workers'
//! own exit. The one timer left is the idle workers' slow look for leases
//! that ran out, which no one can announce (their holder died).

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::runtime::Handle;
use tokio::sync::watch;

use crate::job::SolvedJob;
use crate::kinematics::Chain;
use crate::solver::{self, FrameSolution};
use crate::storage::dialect::QueueEvents;
use crate::storage::{codec, ClaimedJob, Store, StoreError};
use crate::telemetry::Telemetry;
use crate::track::TipTrack;

/// Timing of the pool.
#[derive(Debug, Clone, Copy)]
pub struct WorkerSettings {
    /// How long a claim holds before another worker may take the job.
    pub lease: Duration,
    /// How often a running job records progress and renews its lease.
    pub heartbeat: Duration,
    /// How often an idle worker looks for work no one announced: leases
    /// that ran out, and (should a `NOTIFY` be missed) other replicas' jobs.
    pub poll: Duration,
}

impl WorkerSettings {
    /// The timing that follows from a lease: renewals well inside it, and a
    /// look for expired leases twice per lease (at most every 5 s).
    pub fn for_lease(lease: Duration) -> Self {
        Self {
            lease,
            heartbeat: Duration::from_millis(100).min(lease / 4),
            poll: Duration::from_secs(5).min(lease / 2),
        }
    }
}

/// Wakes idle workers when a job is queued.
#[derive(Debug, Default)]
pub struct Doorbell {
    rung: Mutex<u64>,
    bell: Condvar,
}

impl Doorbell {
    /// Wakes every waiting worker.
    pub fn ring(&self) {
        *self.rung.lock().unwrap_or_else(|e| e.into_inner()) += 1;
        self.bell.notify_all();
    }

    fn wait(&self, timeout: Duration) {
        let guard = self.rung.lock().unwrap_or_else(|e| e.into_inner());
        let seen = *guard;
        let _ = self
            .bell
            .wait_timeout_while(guard, timeout, |rung| *rung == seen);
    }
}

/// A job being solved in this process, for streaming its frames live.
#[derive(Debug)]
pub struct LiveJob {
    /// The chain being solved.
    pub chain: Chain,
    /// The track being solved.
    pub track: TipTrack,
    frames: Mutex<Vec<FrameSolution>>,
    /// Frames published so far, and whether the solve has ended: a watch,
    /// so a streamer wakes on each change and never misses the end.
    progress: watch::Sender<(usize, bool)>,
}

impl LiveJob {
    /// Frames `from..` solved so far.
    pub fn frames_since(&self, from: usize) -> Vec<FrameSolution> {
        let frames = self.frames.lock().unwrap_or_else(|e| e.into_inner());
        frames.get(from..).map(<[_]>::to_vec).unwrap_or_default()
    }

    /// A receiver of `(frames published, finished)`.
    pub fn watch(&self) -> watch::Receiver<(usize, bool)> {
        self.progress.subscribe()
    }

    fn publish(&self, frames: &[FrameSolution]) {
        let mut held = self.frames.lock().unwrap_or_else(|e| e.into_inner());
        if frames.len() > held.len() {
            let from = held.len();
            held.extend_from_slice(&frames[from..]);
            let n = held.len();
            drop(held);
            self.progress.send_modify(|p| p.0 = n);
        }
    }
}

/// The jobs being solved in this process, and a signal whenever this
/// process changes a job (a watch of a job wakes on it instead of polling).
#[derive(Debug, Default)]
pub struct LiveJobs {
    jobs: Mutex<HashMap<String, Arc<LiveJob>>>,
    changes: watch::Sender<()>,
}

impl LiveJobs {
    /// The live job `id`, if it is being solved here.
    pub fn get(&self, id: &str) -> Option<Arc<LiveJob>> {
        self.jobs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
            .cloned()
    }

    /// Says that some job changed (progress, status).
    pub fn changed(&self) {
        self.changes.send_replace(());
    }

    /// A receiver that sees every [`Self::changed`].
    pub fn changes(&self) -> watch::Receiver<()> {
        self.changes.subscribe()
    }

    fn start(&self, id: &str, chain: Chain, track: TipTrack) -> Arc<LiveJob> {
        let job = Arc::new(LiveJob {
            chain,
            track,
            frames: Mutex::new(Vec::new()),
            progress: watch::Sender::new((0, false)),
        });
        self.jobs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id.to_string(), job.clone());
        job
    }

    fn finish(&self, id: &str) {
        let job = self
            .jobs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id);
        if let Some(job) = job {
            job.progress.send_modify(|p| p.1 = true);
        }
        self.changed();
    }
}

struct Shared {
    store: Store,
    runtime: Handle,
    doorbell: Arc<Doorbell>,
    live: Arc<LiveJobs>,
    telemetry: Arc<Telemetry>,
    settings: WorkerSettings,
    /// Stop claiming new jobs.
    draining: AtomicBool,
    /// Hand the job in hand back to the queue now.
    abort: AtomicBool,
    /// Threads still running, with a condition the last one to end signals.
    alive: Mutex<usize>,
    ended: Condvar,
}

/// The running pool.
pub struct WorkerPool {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    listener: Option<tokio::task::JoinHandle<()>>,
}

/// What the pool works with.
pub struct PoolParts {
    /// Where jobs are claimed and results written.
    pub store: Store,
    /// The runtime the store's futures run on.
    pub runtime: Handle,
    /// Rung by the service when it queues a job.
    pub doorbell: Arc<Doorbell>,
    /// Where running jobs publish their frames.
    pub live: Arc<LiveJobs>,
    /// The process's metrics.
    pub telemetry: Arc<Telemetry>,
    /// Announcements of other replicas' jobs, if the backend has them.
    pub queue_events: Option<QueueEvents>,
}

impl WorkerPool {
    /// Starts `count` worker threads.
    pub fn start(count: usize, parts: PoolParts, settings: WorkerSettings) -> Self {
        let shared = Arc::new(Shared {
            store: parts.store,
            runtime: parts.runtime,
            doorbell: parts.doorbell,
            live: parts.live,
            telemetry: parts.telemetry,
            settings,
            draining: AtomicBool::new(false),
            abort: AtomicBool::new(false),
            alive: Mutex::new(count),
            ended: Condvar::new(),
        });
        let listener = parts.queue_events.filter(|_| count > 0).map(|mut events| {
            let doorbell = shared.doorbell.clone();
            shared.runtime.spawn(async move {
                loop {
                    events.next().await;
                    doorbell.ring();
                }
            })
        });
        let instance = uuid::Uuid::now_v7().simple().to_string();
        // Workers log where the code that started them logs.
        let dispatch = tracing::dispatcher::get_default(Clone::clone);
        let threads = (0..count)
            .map(|i| {
                let shared = shared.clone();
                let name = format!("{}-{i}", &instance[20..]);
                let dispatch = dispatch.clone();
                std::thread::Builder::new()
                    .name(format!("eapshape-worker-{i}"))
                    .spawn(move || {
                        tracing::dispatcher::with_default(&dispatch, || work(&shared, &name));
                        let mut alive = shared.alive.lock().unwrap_or_else(|e| e.into_inner());
                        *alive -= 1;
                        shared.ended.notify_all();
                    })
                    .expect("the OS gives us a thread")
            })
            .collect();
        Self {
            shared,
            threads,
            listener,
        }
    }

    /// A handle that stops the pool from claiming new jobs, for the signal
    /// handler: from SIGTERM on, queued jobs stay queued for the next start.
    pub fn drainer(&self) -> Drainer {
        Drainer {
            shared: self.shared.clone(),
        }
    }

    /// A handle to ask how many workers are alive.
    pub fn liveness(&self) -> Liveness {
        Liveness {
            shared: self.shared.clone(),
            expected: self.threads.len(),
        }
    }

    /// Stops the pool: no new claims; running jobs get `grace` to finish,
    /// then are handed back to the queue. Blocks until every thread ended.
    pub fn shutdown(self, grace: Duration) {
        self.drainer().drain();
        if let Some(l) = &self.listener {
            l.abort();
        }
        let alive = self.shared.alive.lock().unwrap_or_else(|e| e.into_inner());
        let _ = self
            .shared
            .ended
            .wait_timeout_while(alive, grace, |n| *n > 0);
        self.shared.abort.store(true, Ordering::SeqCst);
        for t in self.threads {
            let _ = t.join();
        }
    }
}

/// Stops the pool from claiming new jobs.
#[derive(Clone)]
pub struct Drainer {
    shared: Arc<Shared>,
}

impl Drainer {
    /// No new claims from now on; the jobs in hand run on.
    pub fn drain(&self) {
        self.shared.draining.store(true, Ordering::SeqCst);
        self.shared.doorbell.ring();
    }
}

/// Whether the pool's workers are alive (for readiness).
#[derive(Clone)]
pub struct Liveness {
    shared: Arc<Shared>,
    expected: usize,
}

impl Liveness {
    /// (alive, started) worker counts.
    pub fn workers(&self) -> (usize, usize) {
        let alive = *self.shared.alive.lock().unwrap_or_else(|e| e.into_inner());
        (alive, self.expected)
    }
}

/// Why a job stopped before its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stop {
    /// The server is shutting down: the job goes back to the queue.
    Shutdown,
    /// The job was cancelled or its lease taken over by another worker.
    LeaseLost,
}

fn work(shared: &Shared, worker: &str) {
    let lease_ms = shared.settings.lease.as_millis() as i64;
    let mut outage = Outage::new(shared.settings.poll);
    while !shared.draining.load(Ordering::SeqCst) {
        match shared
            .runtime
            .block_on(shared.store.claim(worker, lease_ms))
        {
            Ok(claimed) => {
                outage.over();
                match claimed {
                    Some(job) => run(shared, worker, job),
                    None => shared.doorbell.wait(shared.settings.poll),
                }
            }
            Err(e) => {
                let pause = outage.failed(&e, "claiming a job");
                shared.doorbell.wait(pause);
            }
        }
    }
}

/// A worker's view of a database outage: how long to wait before the next
/// try (doubling from 100 ms up to a cap, so an outage costs a few
/// statements, not a spin), and one log line when it starts and one when
/// it ends instead of one per try.
struct Outage {
    next: Duration,
    cap: Duration,
    since: Option<Instant>,
}

impl Outage {
    const FIRST: Duration = Duration::from_millis(100);

    fn new(cap: Duration) -> Self {
        Self {
            next: Self::FIRST,
            cap: cap.max(Self::FIRST),
            since: None,
        }
    }

    /// Records a failed statement; the pause before the next try.
    fn failed(&mut self, e: &StoreError, doing: &str) -> Duration {
        if self.since.is_none() {
            self.since = Some(Instant::now());
            if e.is_outage() {
                tracing::warn!(error = %e, "{doing} failed: the database is unavailable; retrying with back-off");
            } else {
                tracing::error!(error = %e, "{doing} failed; retrying with back-off");
            }
        } else {
            tracing::debug!(error = %e, "{doing} failed again");
        }
        let pause = self.next;
        self.next = (self.next * 2).min(self.cap);
        pause
    }

    /// Records a statement that went through.
    fn over(&mut self) {
        if let Some(since) = self.since.take() {
            tracing::info!(
                seconds = since.elapsed().as_secs_f64(),
                "the database answers again"
            );
        }
        self.next = Self::FIRST;
    }
}

/// Writes a job's end (`complete`, `fail`, `release`): through an outage
/// it tries again with back-off until the database takes it, for as long
/// as the pool is not aborting, so a job solved during an outage is stored
/// once the database is back. The write itself is conditional on this
/// worker's lease, so a retry after a lost lease writes nothing: a job
/// ends once. `None` when the write failed for good (the lease then runs
/// out and the job is claimed again).
fn settle(
    shared: &Shared,
    doing: &str,
    write: impl Fn() -> Result<bool, StoreError>,
) -> Option<bool> {
    let mut outage = Outage::new(Duration::from_secs(1));
    loop {
        match write() {
            Ok(held) => {
                outage.over();
                return Some(held);
            }
            Err(e) if e.is_outage() && !shared.abort.load(Ordering::SeqCst) => {
                let until = Instant::now() + outage.failed(&e, doing);
                while Instant::now() < until && !shared.abort.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "{doing} failed");
                return None;
            }
        }
    }
}

fn run(shared: &Shared, worker: &str, claimed: ClaimedJob) {
    let span = tracing::info_span!("job", id = %claimed.id, attempt = claimed.attempts, worker);
    let _enter = span.enter();
    let (store, id) = (&shared.store, claimed.id.as_str());
    let parts = claimed.job.and_then(|job| {
        job.input()
            .map(|input| (job, input))
            .map_err(|e| e.to_string())
    });
    let (job, input) = match parts {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(error = %e, "stored job is unreadable");
            let message = format!("stored job is unreadable: {e}");
            settle(shared, "failing the job", || {
                shared.runtime.block_on(store.fail(id, worker, &message))
            });
            shared.live.changed();
            return;
        }
    };
    tracing::info!(frames = input.track.len(), method = %job.options.method, "solving");
    let live = shared
        .live
        .start(id, input.chain.clone(), input.track.clone());
    shared.live.changed(); // queued → running
    let started = Instant::now();
    let lease_ms = shared.settings.lease.as_millis() as i64;
    let mut last_beat = Instant::now();
    let mut beat_outage = Outage::new(shared.settings.lease);
    let solved = solver::solve_track_until(&input.chain, &input.track, &job.options, |c| {
        // Live frames: one by one for the per-frame methods, all at once
        // when `track`'s last pass ends.
        live.publish(c.frames);
        if shared.abort.load(Ordering::SeqCst) {
            return ControlFlow::Break(Stop::Shutdown);
        }
        if last_beat.elapsed() >= shared.settings.heartbeat {
            last_beat = Instant::now();
            match shared
                .runtime
                .block_on(store.heartbeat(id, worker, c.done as u64, lease_ms))
            {
                Ok(held) => {
                    beat_outage.over();
                    if !held {
                        return ControlFlow::Break(Stop::LeaseLost);
                    }
                    shared.live.changed();
                }
                // The solve goes on; its end is stored once the database
                // is back (see `settle`).
                Err(e) => last_beat += beat_outage.failed(&e, "renewing the lease"),
            }
        }
        ControlFlow::Continue(())
    });
    let solver::Solved { solution, stopped } = match solved {
        Ok(solved) => solved,
        Err(e) => {
            let message = e.to_string();
            settle(shared, "failing the job", || {
                shared.runtime.block_on(store.fail(id, worker, &message))
            });
            shared.live.finish(id);
            return;
        }
    };
    let done = solution.frames.len();
    let elapsed = started.elapsed().as_secs_f64();
    match stopped {
        Some(Stop::Shutdown) => {
            tracing::info!(done, "shutting down: job handed back to the queue");
            settle(shared, "handing the job back", || {
                shared
                    .runtime
                    .block_on(store.release(id, worker))
                    .map(|()| true)
            });
        }
        Some(Stop::LeaseLost) => {
            tracing::info!(done, "job cancelled (or taken over); stopped");
        }
        None => {
            shared.telemetry.job_solve_seconds.observe(elapsed);
            let encoded = codec::encode(&SolvedJob { input, solution });
            let stored = settle(shared, "storing the result", || {
                shared
                    .runtime
                    .block_on(store.complete(id, worker, done as u64, &encoded))
            });
            match stored {
                Some(true) => tracing::info!(
                    seconds = elapsed,
                    chunks = encoded.chunks.len(),
                    bytes = encoded.header.len() + encoded.chunks.iter().map(|c| c.2.len()).sum::<usize>(),
                    "job succeeded"
                ),
                Some(false) => tracing::info!(
                    "job no longer held (cancelled, or its lease ran out and another worker took it); result dropped"
                ),
                None if shared.abort.load(Ordering::SeqCst) => {
                    tracing::warn!("shutting down before the result could be stored; the job will run again")
                }
                None => {
                    // Not an outage: storing it again would fail again.
                    let message = "the result could not be stored; the server's log has the details";
                    settle(shared, "failing the job", || {
                        shared.runtime.block_on(store.fail(id, worker, message))
                    });
                }
            }
        }
    }
    shared.live.finish(id);
}
