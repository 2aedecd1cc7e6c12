//! Collecting datasets: episodes of each (task, quality) by the behaviour
//! policies of pd-sim, one file per pair, on every core. Resumable at file
//! granularity: a file that exists and loads with enough episodes is kept;
//! a file is only written (atomically) once all its episodes are in.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use pd_sim::{BehaviourPolicy, CheetahExpert, Env, RobotModel, Suite};

use crate::dataset::{Dataset, Episode, Generator};
use crate::layout::{dataset_path, DatasetKey, Quality};
use crate::manifest::{ManifestEntry, SuiteManifest};
use crate::DataError;

#[derive(Debug, Clone)]
pub struct CollectPlan {
    pub suite: Suite,
    pub tasks: Vec<usize>,
    pub qualities: Vec<Quality>,
    /// Episodes per (task, quality) file.
    pub episodes: usize,
    /// The data root: files go to `{root}/{suite}/`.
    pub root: PathBuf,
    pub seed: u64,
    pub threads: usize,
    /// The cheetah's expert, if not its default (SAC, as
    /// [`pd_sim::BehaviourPolicy::new`] takes).
    pub cheetah_expert: Option<CheetahExpert>,
}

impl CollectPlan {
    fn policy(&self, env: &Env, quality: Quality, seed: u64) -> Result<BehaviourPolicy, pd_sim::SimError> {
        match &self.cheetah_expert {
            Some(cheetah) => BehaviourPolicy::with_cheetah_expert(env, quality, seed, cheetah),
            None => BehaviourPolicy::new(env, quality, seed),
        }
    }
}

/// What collection reports as it goes (for progress bars and logs).
#[derive(Debug, Clone)]
pub enum CollectEvent {
    /// A file that was already complete; its episodes count as done.
    Kept { key: DatasetKey, episodes: usize },
    EpisodeDone { key: DatasetKey, episode: usize, episode_return: f64 },
    Written { key: DatasetKey, path: PathBuf, mean_return: f64 },
}

/// One (task, quality) file being filled.
struct FileJob {
    key: DatasetKey,
    episodes: Mutex<Vec<Option<Episode>>>,
    remaining: AtomicUsize,
}

/// Collects every (task, quality) pair of `plan`; returns the manifest
/// entries of the suite's files (kept and written).
pub fn collect(plan: &CollectPlan, on_event: &(dyn Fn(CollectEvent) + Sync)) -> Result<Vec<ManifestEntry>, DataError> {
    for &task in &plan.tasks {
        plan.suite.check_task(task)?;
    }
    let model = RobotModel::load(plan.suite.info().robot)?;
    // Refuse a quality the suite has no policy for before anything is written.
    if let Some(&task) = plan.tasks.first() {
        let env = Env::with_model(model.clone(), plan.suite, task)?;
        for &quality in &plan.qualities {
            plan.policy(&env, quality, plan.seed)?;
        }
    }
    pd_sim::atomic::remove_stale_temp_files(&crate::layout::suite_dir(&plan.root, plan.suite));
    let mut manifest = SuiteManifest::load(&plan.root, plan.suite).unwrap_or_else(|_| SuiteManifest::new(plan.suite));
    let mut jobs = Vec::new();
    for &task in &plan.tasks {
        for &quality in &plan.qualities {
            let key = DatasetKey::new(plan.suite, task, quality);
            match Dataset::load(&dataset_path(&plan.root, key), Some(key)) {
                Ok(existing) if existing.num_episodes() >= plan.episodes => {
                    manifest.record(&existing)?;
                    on_event(CollectEvent::Kept { key, episodes: plan.episodes });
                }
                // Missing, unreadable or too short: made anew.
                _ => jobs.push(FileJob { key, episodes: Mutex::new(vec![None; plan.episodes]), remaining: AtomicUsize::new(plan.episodes) }),
            }
        }
    }

    let work: Vec<(usize, usize)> = (0..jobs.len()).flat_map(|j| (0..plan.episodes).map(move |e| (j, e))).collect();
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let written = Mutex::new(Vec::new());
    let first_error = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..plan.threads.max(1).min(work.len().max(1)) {
            scope.spawn(|| {
                while !abort.load(Ordering::Relaxed) {
                    let Some(&(j, e)) = work.get(next.fetch_add(1, Ordering::Relaxed)) else { break };
                    let job = &jobs[j];
                    let result = run_episode(plan, &model, job.key, episode_seed(plan.seed, job.key, e)).and_then(|(episode, generator)| {
                        let episode_return = episode.rewards.iter().map(|&r| r as f64).sum();
                        job.episodes.lock().unwrap_or_else(|p| p.into_inner())[e] = Some(episode);
                        on_event(CollectEvent::EpisodeDone { key: job.key, episode: e, episode_return });
                        if job.remaining.fetch_sub(1, Ordering::AcqRel) == 1 {
                            let episodes: Vec<Episode> = job.episodes.lock().unwrap_or_else(|p| p.into_inner()).drain(..).map(|e| e.expect("every episode is in")).collect();
                            let dataset = Dataset::from_episodes(job.key, generator, plan.seed, &episodes)?;
                            let path = dataset_path(&plan.root, job.key);
                            dataset.write(&path)?;
                            on_event(CollectEvent::Written { key: job.key, path, mean_return: dataset.metadata().returns.mean });
                            written.lock().unwrap_or_else(|p| p.into_inner()).push(dataset);
                        }
                        Ok(())
                    });
                    if let Err(error) = result {
                        abort.store(true, Ordering::Relaxed);
                        first_error.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert(error);
                    }
                }
            });
        }
    });
    // Files finished before an error are kept and listed.
    for dataset in written.into_inner().unwrap_or_else(|p| p.into_inner()) {
        manifest.record(&dataset)?;
    }
    manifest.write(&plan.root)?;
    if let Some(error) = first_error.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(error);
    }
    let mut entries = Vec::new();
    for &task in &plan.tasks {
        entries.extend(plan.qualities.iter().filter_map(|&quality| manifest.entry(task, quality).cloned()));
    }
    Ok(entries)
}

/// A seed per (plan seed, task, quality, episode), so any subset of a plan
/// makes the same episodes as the whole.
fn episode_seed(seed: u64, key: DatasetKey, episode: usize) -> u64 {
    let mut z = seed ^ ((key.task as u64) << 40) ^ ((key.quality as u64) << 32) ^ episode as u64;
    // splitmix64's finaliser spreads neighbouring inputs apart.
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn run_episode(plan: &CollectPlan, model: &std::sync::Arc<RobotModel>, key: DatasetKey, seed: u64) -> Result<(Episode, Generator), DataError> {
    let mut env = Env::with_model(model.clone(), key.suite, key.task)?;
    let mut policy = plan.policy(&env, key.quality, seed)?;
    let info = key.suite.info();
    let mut episode = Episode { observations: Vec::new(), actions: Vec::new(), rewards: Vec::new(), terminated: false, truncated: false };
    let mut obs = env.reset(seed);
    loop {
        let action = policy.act(&env, &obs)?;
        let step = env.step(&action)?;
        episode.observations.extend(obs.iter().map(|&v| v as f32));
        episode.actions.extend(action.iter().map(|&v| v as f32));
        episode.rewards.push(step.reward as f32);
        obs = step.obs;
        if step.terminated || step.truncated {
            episode.terminated = step.terminated;
            episode.truncated = step.truncated;
            break;
        }
        debug_assert!(episode.rewards.len() < info.horizon);
    }
    let generator = Generator { name: policy.name().to_string(), settings: policy.settings() };
    Ok((episode, generator))
}

/// Every dataset file under `path` (a file, a suite folder or a data root).
pub fn find_datasets(path: &Path) -> Result<Vec<PathBuf>, DataError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut found = Vec::new();
    let mut folders = vec![path.to_path_buf()];
    while let Some(folder) = folders.pop() {
        let entries = std::fs::read_dir(&folder).map_err(|source| DataError::Read { path: folder.clone(), source })?;
        for entry in entries {
            let entry = entry.map_err(|source| DataError::Read { path: folder.clone(), source })?;
            let p = entry.path();
            if p.is_dir() {
                folders.push(p);
            } else if p.extension().is_some_and(|e| e == "safetensors") {
                found.push(p);
            }
        }
    }
    found.sort();
    Ok(found)
}
