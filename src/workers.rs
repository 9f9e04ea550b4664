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

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::runtime::Handle;

use crate::kinematics::Chain;
use crate::service::spec::ResolvedJob;
use crate::solver::{self, FrameSolution};
use crate::storage::{codec, ClaimedJob, Store};
use crate::telemetry::Telemetry;
use crate::track::TipTrack;

/// Timing of the pool.
#[derive(Debug, Clone, Copy)]
pub struct WorkerSettings {
    /// How long a claim holds before another worker may take the job.
    pub lease: Duration,
    /// How often a running job records progress and renews its lease.
    pub heartbeat: Duration,
    /// How often an idle worker looks for work it was not told about
    /// (jobs of other replicas, expired leases).
    pub poll: Duration,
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
    finished: AtomicBool,
    changed: tokio::sync::Notify,
}

impl LiveJob {
    /// Frames `from..` solved so far, and whether the solve has ended.
    pub fn frames_since(&self, from: usize) -> (Vec<FrameSolution>, bool) {
        let finished = self.finished.load(Ordering::Acquire);
        let frames = self.frames.lock().unwrap_or_else(|e| e.into_inner());
        (
            frames.get(from..).map(<[_]>::to_vec).unwrap_or_default(),
            finished,
        )
    }

    /// Waits until a frame is added or the solve ends.
    pub async fn changed(&self) {
        self.changed.notified().await;
    }
}

/// The jobs being solved in this process.
#[derive(Debug, Default)]
pub struct LiveJobs {
    jobs: Mutex<HashMap<String, Arc<LiveJob>>>,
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

    fn start(&self, id: &str, chain: Chain, track: TipTrack) -> Arc<LiveJob> {
        let job = Arc::new(LiveJob {
            chain,
            track,
            frames: Mutex::new(Vec::new()),
            finished: AtomicBool::new(false),
            changed: tokio::sync::Notify::new(),
        });
        self.jobs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id.to_string(), job.clone());
        job
    }

    fn finish(&self, id: &str) {
        if let Some(job) = self
            .jobs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id)
        {
            job.finished.store(true, Ordering::Release);
            job.changed.notify_waiters();
        }
    }
}

struct Shared {
    store: Arc<dyn Store>,
    runtime: Handle,
    doorbell: Arc<Doorbell>,
    live: Arc<LiveJobs>,
    telemetry: Arc<Telemetry>,
    settings: WorkerSettings,
    /// Stop claiming new jobs.
    draining: AtomicBool,
    /// Hand the job in hand back to the queue now.
    abort: AtomicBool,
    alive: AtomicUsize,
}

/// The running pool.
pub struct WorkerPool {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl WorkerPool {
    /// Starts `count` worker threads.
    pub fn start(
        count: usize,
        store: Arc<dyn Store>,
        runtime: Handle,
        doorbell: Arc<Doorbell>,
        live: Arc<LiveJobs>,
        telemetry: Arc<Telemetry>,
        settings: WorkerSettings,
    ) -> Self {
        let shared = Arc::new(Shared {
            store,
            runtime,
            doorbell,
            live,
            telemetry,
            settings,
            draining: AtomicBool::new(false),
            abort: AtomicBool::new(false),
            alive: AtomicUsize::new(0),
        });
        let instance = uuid::Uuid::now_v7().simple().to_string();
        let threads = (0..count)
            .map(|i| {
                let shared = shared.clone();
                let name = format!("{}-{i}", &instance[20..]);
                shared.alive.fetch_add(1, Ordering::SeqCst);
                std::thread::Builder::new()
                    .name(format!("eapshape-worker-{i}"))
                    .spawn(move || {
                        work(&shared, &name);
                        shared.alive.fetch_sub(1, Ordering::SeqCst);
                    })
                    .expect("the OS gives us a thread")
            })
            .collect();
        Self { shared, threads }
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
        let deadline = Instant::now() + grace;
        while self.shared.alive.load(Ordering::SeqCst) > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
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
        (self.shared.alive.load(Ordering::SeqCst), self.expected)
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
    while !shared.draining.load(Ordering::SeqCst) {
        match shared
            .runtime
            .block_on(shared.store.claim(worker, lease_ms))
        {
            Ok(Some(job)) => run(shared, worker, job),
            Ok(None) => shared.doorbell.wait(shared.settings.poll),
            Err(e) => {
                tracing::error!(error = %e, "claiming a job failed");
                shared.doorbell.wait(shared.settings.poll);
            }
        }
    }
}

fn run(shared: &Shared, worker: &str, job: ClaimedJob) {
    let span = tracing::info_span!("job", id = %job.id, attempt = job.attempts, worker);
    let _enter = span.enter();
    let store = &shared.store;
    let resolved: Result<ResolvedJob, String> =
        serde_json::from_str(&job.spec).map_err(|e| e.to_string());
    let parts = resolved.and_then(|r| r.parts().map(|p| (r, p)).map_err(|e| e.to_string()));
    let (resolved, (chain, track, tip_rates)) = match parts {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(error = %e, "stored job is unreadable");
            let _ = shared.runtime.block_on(store.fail(
                &job.id,
                worker,
                &format!("stored job is unreadable: {e}"),
            ));
            return;
        }
    };
    tracing::info!(frames = track.len(), method = %resolved.options.method, "solving");
    let live = shared.live.start(&job.id, chain.clone(), track.clone());
    let started = Instant::now();
    let lease_ms = shared.settings.lease.as_millis() as i64;
    let mut last_beat = Instant::now();
    let mut streamed = 0;
    let mut stop: Option<Stop> = None;
    let solved = solver::solve_track(&chain, &track, &resolved.options, |p| {
        // Live frames: one by one for the per-frame methods, all at once
        // when `track`'s last pass ends.
        if p.frames.len() > streamed {
            live.frames
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .extend_from_slice(&p.frames[streamed..]);
            streamed = p.frames.len();
            live.changed.notify_waiters();
        }
        if shared.abort.load(Ordering::SeqCst) {
            stop = Some(Stop::Shutdown);
            return ControlFlow::Break(());
        }
        if last_beat.elapsed() >= shared.settings.heartbeat {
            last_beat = Instant::now();
            match shared
                .runtime
                .block_on(store.heartbeat(&job.id, worker, p.done as u64, lease_ms))
            {
                Ok(true) => {}
                Ok(false) => {
                    stop = Some(Stop::LeaseLost);
                    return ControlFlow::Break(());
                }
                Err(e) => tracing::warn!(error = %e, "progress update failed; going on"),
            }
        }
        ControlFlow::Continue(())
    });
    let solution = match solved {
        Ok(s) => s,
        Err(e) => {
            let _ = shared
                .runtime
                .block_on(store.fail(&job.id, worker, &e.to_string()));
            shared.live.finish(&job.id);
            return;
        }
    };
    let frames = &solution.frames;
    let elapsed = started.elapsed().as_secs_f64();
    match stop {
        Some(Stop::Shutdown) => {
            tracing::info!(
                done = frames.len(),
                "shutting down: job handed back to the queue"
            );
            let _ = shared.runtime.block_on(store.release(&job.id, worker));
        }
        Some(Stop::LeaseLost) => {
            tracing::info!(
                done = frames.len(),
                "job cancelled (or taken over); stopped"
            );
        }
        None => {
            shared.telemetry.job_solve_seconds.observe(elapsed);
            let bytes = codec::encode(&chain, &track, &solution, tip_rates.as_ref());
            match shared.runtime.block_on(store.complete(
                &job.id,
                worker,
                frames.len() as u64,
                &bytes,
            )) {
                Ok(true) => tracing::info!(seconds = elapsed, bytes = bytes.len(), "job succeeded"),
                Ok(false) => {
                    tracing::info!("job was cancelled before it completed; result dropped")
                }
                Err(e) => {
                    tracing::error!(error = %e, "storing the result failed; the job will be retried")
                }
            }
        }
    }
    shared.live.finish(&job.id);
}
