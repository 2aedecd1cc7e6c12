//! B environments stepped together across the machine's cores. Each worker
//! thread owns a fixed chunk of the batch for the batch's lifetime; the
//! caller's thread steps the first chunk itself, so a step costs one hand-off
//! per worker and no allocation. Hand-offs spin briefly before they block: a
//! blocking wake-up costs ~40 µs on this VM (docs/design.md), as much as
//! a whole cheetah step.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a hand-off spins before it blocks: longer than a batch step of
/// the cheap suites, short enough that an idle batch gives its core back.
const SPIN: Duration = Duration::from_micros(200);

/// A counter that one side bumps and the other waits to move past.
#[derive(Debug, Default)]
struct Signal {
    generation: AtomicU64,
    lock: Mutex<()>,
    moved: Condvar,
}

impl Signal {
    fn notify(&self) {
        self.generation.fetch_add(1, Ordering::Release);
        let _guard = self.lock.lock().unwrap_or_else(|p| p.into_inner());
        self.moved.notify_all();
    }

    /// Waits until the generation differs from `seen`; returns the new one.
    fn wait_past(&self, seen: u64) -> u64 {
        let deadline = Instant::now() + SPIN;
        loop {
            let now = self.generation.load(Ordering::Acquire);
            if now != seen {
                return now;
            }
            if Instant::now() >= deadline {
                break;
            }
            std::hint::spin_loop();
        }
        let mut guard = self.lock.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            let now = self.generation.load(Ordering::Acquire);
            if now != seen {
                return now;
            }
            guard = self.moved.wait(guard).unwrap_or_else(|p| p.into_inner());
        }
    }
}

/// The two signals between the caller and one worker.
#[derive(Debug, Default)]
struct HandOff {
    start: Signal,
    finished: Signal,
    shutdown: AtomicBool,
}

use crate::SimError;
use crate::assets::RobotModel;
use crate::env::{Env, EnvSpec, Outcome, check_vector};
use crate::suite::Suite;

#[derive(Debug)]
struct Chunk {
    envs: Vec<Env>,
    actions: Vec<f64>,
    obs: Vec<f64>,
    outcomes: Vec<Outcome>,
}

impl Chunk {
    fn step(&mut self, act_dim: usize, obs_dim: usize) {
        self.outcomes.clear();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let outcome = env
                .step_into(
                    &self.actions[i * act_dim..(i + 1) * act_dim],
                    &mut self.obs[i * obs_dim..(i + 1) * obs_dim],
                )
                .expect("batch inputs are validated before the chunks are stepped");
            self.outcomes.push(outcome);
        }
    }
}

#[derive(Debug)]
struct Worker {
    hand_off: Arc<HandOff>,
    finished_seen: u64,
    thread: Option<JoinHandle<()>>,
}

/// A batch of environments of one suite (tasks may differ), stepped with one
/// call. Results are identical to stepping the same environments one by one.
#[derive(Debug)]
pub struct BatchEnv {
    suite: Suite,
    len: usize,
    obs_dim: usize,
    act_dim: usize,
    /// Chunk k holds environments offsets[k]..offsets[k + 1].
    offsets: Vec<usize>,
    chunks: Vec<Arc<Mutex<Chunk>>>,
    workers: Vec<Worker>,
}

impl BatchEnv {
    /// One environment per entry of `tasks`, on as many threads as the
    /// machine has cores (at most one per environment).
    pub fn new(suite: Suite, tasks: &[usize]) -> Result<BatchEnv, SimError> {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        BatchEnv::with_threads(suite, tasks, threads)
    }

    pub fn with_threads(
        suite: Suite,
        tasks: &[usize],
        threads: usize,
    ) -> Result<BatchEnv, SimError> {
        if tasks.is_empty() {
            return Err(SimError::EmptyBatch);
        }
        for &task in tasks {
            suite.check_task(task)?;
        }
        let info = suite.info();
        let model = RobotModel::load(info.robot)?;
        let threads = threads.clamp(1, tasks.len());
        let offsets: Vec<usize> = (0..=threads).map(|k| k * tasks.len() / threads).collect();
        let mut chunks = Vec::with_capacity(threads);
        for k in 0..threads {
            let envs = tasks[offsets[k]..offsets[k + 1]]
                .iter()
                .map(|&t| Env::with_model(model.clone(), suite, t))
                .collect::<Result<Vec<_>, _>>()?;
            let n = envs.len();
            chunks.push(Arc::new(Mutex::new(Chunk {
                envs,
                actions: vec![0.0; n * info.act_dim],
                obs: vec![0.0; n * info.obs_dim],
                outcomes: Vec::with_capacity(n),
            })));
        }
        let workers = chunks[1..]
            .iter()
            .map(|chunk| spawn_worker(chunk.clone(), info.act_dim, info.obs_dim))
            .collect();
        Ok(BatchEnv {
            suite,
            len: tasks.len(),
            obs_dim: info.obs_dim,
            act_dim: info.act_dim,
            offsets,
            chunks,
            workers,
        })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn suite(&self) -> Suite {
        self.suite
    }

    pub fn threads(&self) -> usize {
        self.chunks.len()
    }

    /// Resets environment i with `seed`s[i]; writes the first observations
    /// into `obs` (B × obs_dim).
    pub fn reset(&mut self, seeds: &[u64], obs: &mut [f64]) -> Result<(), SimError> {
        self.check_batch("seeds", seeds.len(), 1)?;
        self.check_batch("observations", obs.len(), self.obs_dim)?;
        for i in 0..self.len {
            let first = self.with_env(i, |env| env.reset(seeds[i]));
            obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(&first);
        }
        Ok(())
    }

    /// Steps every environment with its action (B × act_dim, row-major);
    /// writes the observations into `obs` (B × obs_dim) and returns each
    /// environment's outcome. All inputs are checked before anything steps,
    /// so an error leaves every environment as it was.
    pub fn step(&mut self, actions: &[f64], obs: &mut [f64]) -> Result<Vec<Outcome>, SimError> {
        let name = self.suite.name();
        self.check_batch("actions", actions.len(), self.act_dim)?;
        self.check_batch("observations", obs.len(), self.obs_dim)?;
        for (k, chunk) in self.chunks.iter().enumerate() {
            let chunk = lock(chunk);
            for (j, env) in chunk.envs.iter().enumerate() {
                let i = self.offsets[k] + j;
                let in_batch = |source| SimError::InBatch {
                    env: i,
                    source: Box::new(source),
                };
                check_vector(
                    name,
                    "action",
                    &actions[i * self.act_dim..(i + 1) * self.act_dim],
                    self.act_dim,
                )
                .map_err(in_batch)?;
                if env.is_done() {
                    return Err(in_batch(SimError::EpisodeOver { suite: name }));
                }
            }
        }
        for (k, chunk) in self.chunks.iter().enumerate() {
            lock(chunk).actions.copy_from_slice(
                &actions[self.offsets[k] * self.act_dim..self.offsets[k + 1] * self.act_dim],
            );
        }
        for worker in &self.workers {
            worker.hand_off.start.notify();
        }
        lock(&self.chunks[0]).step(self.act_dim, self.obs_dim);
        for worker in &mut self.workers {
            worker.finished_seen = worker.hand_off.finished.wait_past(worker.finished_seen);
        }
        let mut outcomes = Vec::with_capacity(self.len);
        for (k, chunk) in self.chunks.iter().enumerate() {
            let chunk = lock(chunk);
            obs[self.offsets[k] * self.obs_dim..self.offsets[k + 1] * self.obs_dim]
                .copy_from_slice(&chunk.obs);
            outcomes.extend_from_slice(&chunk.outcomes);
        }
        Ok(outcomes)
    }

    /// Runs `f` on environment i (for resets, state access, body positions).
    pub fn with_env<R>(&self, i: usize, f: impl FnOnce(&mut Env) -> R) -> R {
        assert!(i < self.len, "environment {i} of a batch of {}", self.len);
        let k = self.offsets.partition_point(|&start| start <= i) - 1;
        f(&mut lock(&self.chunks[k]).envs[i - self.offsets[k]])
    }

    pub fn spec(&self, i: usize) -> EnvSpec {
        self.with_env(i, |env| env.spec().clone())
    }

    fn check_batch(&self, what: &'static str, got: usize, per_env: usize) -> Result<(), SimError> {
        let expected = self.len * per_env;
        if got == expected {
            Ok(())
        } else {
            Err(SimError::BatchSize {
                what,
                envs: self.len,
                per_env,
                expected,
                got,
            })
        }
    }
}

impl Drop for BatchEnv {
    fn drop(&mut self) {
        for mut worker in self.workers.drain(..) {
            worker.hand_off.shutdown.store(true, Ordering::Release);
            worker.hand_off.start.notify();
            if let Some(thread) = worker.thread.take() {
                let _ = thread.join();
            }
        }
    }
}

fn spawn_worker(chunk: Arc<Mutex<Chunk>>, act_dim: usize, obs_dim: usize) -> Worker {
    let hand_off = Arc::new(HandOff::default());
    let theirs = hand_off.clone();
    let thread = std::thread::Builder::new()
        .name("pd-sim-batch".into())
        .spawn(move || {
            let mut seen = 0;
            loop {
                seen = theirs.start.wait_past(seen);
                if theirs.shutdown.load(Ordering::Acquire) {
                    break;
                }
                lock(&chunk).step(act_dim, obs_dim);
                theirs.finished.notify();
            }
        })
        .expect("spawning a batch worker thread");
    Worker {
        hand_off,
        finished_seen: 0,
        thread: Some(thread),
    }
}

fn lock(chunk: &Mutex<Chunk>) -> MutexGuard<'_, Chunk> {
    // A chunk is only poisoned if stepping panicked; its data is still the
    // last consistent state.
    chunk
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}
