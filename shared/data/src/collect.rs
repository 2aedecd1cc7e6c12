//! Collecting datasets: episodes of each (task, quality) by the behaviour
//! policies of pd-sim, one file per pair, on every core. Resumable at file
//! granularity: a file that exists, loads with enough episodes and was made
//! by the same expert is kept; a file is only written (atomically) once all
//! its episodes are in.
//!
//! `medium` is placed per task: its episodes are collected with the suite's
//! share of random steps ([`pd_experts::medium_random_share`]) and, when their
//! mean return lands outside [`MEDIUM_BAND`] of the way from the task's
//! random to its expert return, collected again with the share bisected,
//! so a task whose expert runs faster than the others still gets a medium
//! in the band. The expert and random files it is placed against are
//! collected with it.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use pd_experts::{BehaviourPolicy, CheetahExpert, ReplayHistory};
use pd_sim::{Env, RobotModel, Suite};

use crate::DataError;
use crate::dataset::{Dataset, Episode, Generator};
use crate::layout::{DatasetKey, Quality, dataset_path};
use crate::manifest::{ManifestEntry, SuiteManifest};

/// Where `medium` must land: this share of the way from the task's random
/// return to its expert return (the datasets issue, item 2).
pub const MEDIUM_BAND: (f64, f64) = (0.3, 0.7);

/// Collections of one task's medium file, the first at the suite's random
/// share and each later one at a bisected share, before the one nearest
/// the band's middle is kept.
const MEDIUM_ROUNDS: usize = 8;

/// Whether a medium file `place` of the way from random to expert is in
/// [`MEDIUM_BAND`].
pub fn in_medium_band(place: f64) -> bool {
    (MEDIUM_BAND.0..=MEDIUM_BAND.1).contains(&place)
}

/// How far `mean` is from `random` towards `expert` (0 at random, 1 at
/// expert); `None` when the expert does not beat random.
pub fn share_of_the_way(mean: f64, expert: f64, random: f64) -> Option<f64> {
    (expert > random).then(|| (mean - random) / (expert - random))
}

/// How much of the way from the task's random to its expert return a
/// replay file's episodes span: (best − worst) / (expert − random). A full
/// replay buffer spans near-random to expert, so this is near 1 or above.
pub fn replay_spread(replay: &Dataset, expert: f64, random: f64) -> Option<f64> {
    let returns = &replay.metadata().returns;
    (expert > random).then(|| (returns.max - returns.min) / (expert - random))
}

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
    /// [`pd_experts::BehaviourPolicy::new`] takes).
    pub cheetah_expert: Option<CheetahExpert>,
}

impl CollectPlan {
    fn policy(
        &self,
        env: &Env,
        quality: Quality,
        seed: u64,
    ) -> Result<BehaviourPolicy, pd_experts::ExpertError> {
        match &self.cheetah_expert {
            Some(cheetah) => BehaviourPolicy::with_cheetah_expert(env, quality, seed, cheetah),
            None => BehaviourPolicy::new(env, quality, seed),
        }
    }

    /// The qualities collected: those asked for, with expert and random
    /// when medium is asked for (medium is placed between them).
    pub fn qualities_collected(&self) -> Vec<Quality> {
        let medium = self.qualities.contains(&Quality::Medium);
        let replay = self
            .qualities
            .contains(&Quality::Replay)
            .then_some(Quality::Replay);
        Quality::ALL
            .into_iter()
            .filter(|q| self.qualities.contains(q) || (medium && *q != Quality::Medium))
            .chain(replay)
            .collect()
    }
}

/// What collection reports as it goes (for progress bars and logs).
#[derive(Debug, Clone)]
pub enum CollectEvent {
    /// A file that was already complete; its episodes count as done.
    Kept { key: DatasetKey, episodes: usize },
    EpisodeDone {
        key: DatasetKey,
        episode: usize,
        episode_return: f64,
    },
    Written {
        key: DatasetKey,
        path: PathBuf,
        mean_return: f64,
    },
    /// A medium file's episodes landed outside [`MEDIUM_BAND`]; they are
    /// collected again (as many episodes again) with `next_random_share`.
    MediumRetried {
        key: DatasetKey,
        random_share: f64,
        share_of_the_way: f64,
        next_random_share: f64,
    },
    /// No share tried put the medium file inside [`MEDIUM_BAND`]; the one
    /// nearest its middle is written.
    MediumOutsideBand {
        key: DatasetKey,
        random_share: f64,
        share_of_the_way: f64,
    },
}

/// One (task, quality) file being filled.
struct FileJob {
    key: DatasetKey,
    /// The medium policy's share of random steps, if not the suite's.
    random_share: Option<f64>,
    episodes: Mutex<Vec<Option<Episode>>>,
    remaining: AtomicUsize,
}

impl FileJob {
    fn new(key: DatasetKey, random_share: Option<f64>, episodes: usize) -> FileJob {
        FileJob {
            key,
            random_share,
            episodes: Mutex::new(vec![None; episodes]),
            remaining: AtomicUsize::new(episodes),
        }
    }
}

/// The search for one task's medium random share: the share falls as the
/// return rises, so a medium too close to random raises nothing but
/// lowers the upper bound, and one too close to the expert the reverse.
struct MediumSearch {
    task: usize,
    random_share: f64,
    bounds: (f64, f64),
    expert: f64,
    random: f64,
    /// The collected file nearest the band's middle, with its share and place.
    nearest: Option<(Dataset, f64, f64)>,
    /// Its file is written.
    done: bool,
}

/// Collects every (task, quality) pair of `plan` (with
/// [`CollectPlan::qualities_collected`]); returns the manifest entries of
/// the suite's files (kept and written).
pub fn collect(
    plan: &CollectPlan,
    on_event: &(dyn Fn(CollectEvent) + Sync),
) -> Result<Vec<ManifestEntry>, DataError> {
    for &task in &plan.tasks {
        plan.suite.check_task(task)?;
    }
    let qualities = plan.qualities_collected();
    let model = RobotModel::load(plan.suite.info().robot)?;
    let history = if qualities.contains(&Quality::Replay) {
        Some(ReplayHistory::load(plan.suite)?)
    } else {
        None
    };
    // Refuse a quality the suite has no policy for before anything is
    // written; note which expert each quality's files come from.
    let mut experts = Vec::new();
    if let Some(&task) = plan.tasks.first() {
        let env = Env::with_model(model.clone(), plan.suite, task)?;
        for &quality in &qualities {
            let settings = match &history {
                Some(history) if quality == Quality::Replay => history.settings(plan.episodes),
                _ => plan.policy(&env, quality, plan.seed)?.settings(),
            };
            experts.push((quality, settings["expert"].clone()));
        }
    }
    let work = Work {
        plan,
        model: &model,
        history: history.as_ref(),
    };
    let same_expert = |dataset: &Dataset| {
        experts.iter().any(|(quality, expert)| {
            *quality == dataset.quality()
                && dataset.metadata().generator.settings["expert"] == *expert
        })
    };
    pd_numerics::atomic::remove_stale_temp_files(&crate::layout::suite_dir(&plan.root, plan.suite));
    let manifest = Mutex::new(
        SuiteManifest::load(&plan.root, plan.suite)
            .unwrap_or_else(|_| SuiteManifest::new(plan.suite)),
    );
    let mut jobs = Vec::new();
    let mut medium_tasks = Vec::new();
    for &task in &plan.tasks {
        for &quality in &qualities {
            let key = DatasetKey::new(plan.suite, task, quality);
            match Dataset::load(&dataset_path(&plan.root, key), Some(key)) {
                Ok(existing)
                    if existing.num_episodes() >= plan.episodes && same_expert(&existing) =>
                {
                    lock(&manifest).record(&existing)?;
                    on_event(CollectEvent::Kept {
                        key,
                        episodes: plan.episodes,
                    });
                }
                // Missing, unreadable, too short or another expert's
                // (`--expert`, or a newly installed one): made anew.
                _ if quality == Quality::Medium => medium_tasks.push(task),
                _ => jobs.push(FileJob::new(key, None, plan.episodes)),
            }
        }
    }
    let write = |dataset: Dataset| -> Result<(), DataError> {
        let path = dataset_path(&plan.root, dataset.key());
        dataset.write(&path)?;
        on_event(CollectEvent::Written {
            key: dataset.key(),
            path,
            mean_return: dataset.metadata().returns.mean,
        });
        lock(&manifest).record(&dataset)
    };
    let mut result = run_jobs(&work, &jobs, on_event, &write);
    if result.is_ok() && !medium_tasks.is_empty() {
        let searches = medium_tasks.into_iter().map(|task| {
            // The first pass kept or wrote the task's expert and random files.
            let mean = |quality| {
                lock(&manifest)
                    .entry(task, quality)
                    .expect("expert and random are collected with medium")
                    .mean_return
            };
            MediumSearch {
                task,
                random_share: pd_experts::medium_random_share(plan.suite),
                bounds: (0.0, 1.0),
                expert: mean(Quality::Expert),
                random: mean(Quality::Random),
                nearest: None,
                done: false,
            }
        });
        result = collect_medium(&work, searches.collect(), on_event, &write);
    }
    // Files finished before an error are kept and listed.
    let manifest = manifest.into_inner().unwrap_or_else(|p| p.into_inner());
    manifest.write(&plan.root)?;
    result?;
    let mut entries = Vec::new();
    for &task in &plan.tasks {
        entries.extend(
            qualities
                .iter()
                .filter_map(|&quality| manifest.entry(task, quality).cloned()),
        );
    }
    Ok(entries)
}

/// Collects the medium file of every search, in rounds over all of them.
fn collect_medium(
    work: &Work,
    mut searches: Vec<MediumSearch>,
    on_event: &(dyn Fn(CollectEvent) + Sync),
    write: &(dyn Fn(Dataset) -> Result<(), DataError> + Sync),
) -> Result<(), DataError> {
    let plan = work.plan;
    let middle = (MEDIUM_BAND.0 + MEDIUM_BAND.1) / 2.0;
    for round in 0..MEDIUM_ROUNDS {
        let jobs: Vec<FileJob> = searches
            .iter()
            .map(|s| {
                FileJob::new(
                    DatasetKey::new(plan.suite, s.task, Quality::Medium),
                    Some(s.random_share),
                    plan.episodes,
                )
            })
            .collect();
        let done = Mutex::new(Vec::new());
        run_jobs(work, &jobs, on_event, &|dataset| {
            lock(&done).push(dataset);
            Ok(())
        })?;
        let last_round = round + 1 == MEDIUM_ROUNDS;
        for dataset in done.into_inner().unwrap_or_else(|p| p.into_inner()) {
            let search = searches
                .iter_mut()
                .find(|s| s.task == dataset.task())
                .expect("a search per medium job");
            let Some(place) = share_of_the_way(
                dataset.metadata().returns.mean,
                search.expert,
                search.random,
            ) else {
                // An expert no better than random leaves nothing to place medium against.
                write(dataset)?;
                search.done = true;
                continue;
            };
            if search
                .nearest
                .as_ref()
                .is_none_or(|(_, _, best)| (place - middle).abs() < (best - middle).abs())
            {
                search.nearest = Some((dataset, search.random_share, place));
            }
            if in_medium_band(place) || last_round {
                let (dataset, random_share, place) = search.nearest.take().expect("just set");
                if !in_medium_band(place) {
                    on_event(CollectEvent::MediumOutsideBand {
                        key: dataset.key(),
                        random_share,
                        share_of_the_way: place,
                    });
                }
                write(dataset)?;
                search.done = true;
                continue;
            }
            search.bounds = if place < MEDIUM_BAND.0 {
                (search.bounds.0, search.random_share)
            } else {
                (search.random_share, search.bounds.1)
            };
            let next = (search.bounds.0 + search.bounds.1) / 2.0;
            on_event(CollectEvent::MediumRetried {
                key: DatasetKey::new(plan.suite, search.task, Quality::Medium),
                random_share: search.random_share,
                share_of_the_way: place,
                next_random_share: next,
            });
            search.random_share = next;
        }
        searches.retain(|s| !s.done);
        if searches.is_empty() {
            break;
        }
    }
    Ok(())
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|p| p.into_inner())
}

/// What every episode of a collection reads: the plan, the robot and,
/// for `replay` files, the learner's history.
struct Work<'a> {
    plan: &'a CollectPlan,
    model: &'a std::sync::Arc<RobotModel>,
    history: Option<&'a ReplayHistory>,
}

/// Runs every episode of `jobs` on the plan's threads; `finished` gets
/// each file's dataset as soon as its last episode is in. The first error
/// stops the work and is returned.
fn run_jobs(
    work: &Work,
    jobs: &[FileJob],
    on_event: &(dyn Fn(CollectEvent) + Sync),
    finished: &(dyn Fn(Dataset) -> Result<(), DataError> + Sync),
) -> Result<(), DataError> {
    let plan = work.plan;
    let todo: Vec<(usize, usize)> = (0..jobs.len())
        .flat_map(|j| (0..plan.episodes).map(move |e| (j, e)))
        .collect();
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let first_error = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..plan.threads.max(1).min(todo.len().max(1)) {
            scope.spawn(|| {
                while !abort.load(Ordering::Relaxed) {
                    let Some(&(j, e)) = todo.get(next.fetch_add(1, Ordering::Relaxed)) else {
                        break;
                    };
                    let job = &jobs[j];
                    let result = run_episode(work, job, e).and_then(|(episode, generator)| {
                        let episode_return = episode.rewards.iter().map(|&r| r as f64).sum();
                        lock(&job.episodes)[e] = Some(episode);
                        on_event(CollectEvent::EpisodeDone {
                            key: job.key,
                            episode: e,
                            episode_return,
                        });
                        if job.remaining.fetch_sub(1, Ordering::AcqRel) == 1 {
                            let episodes: Vec<Episode> = lock(&job.episodes)
                                .drain(..)
                                .map(|e| e.expect("every episode is in"))
                                .collect();
                            finished(Dataset::from_episodes(
                                job.key, generator, plan.seed, &episodes,
                            )?)?;
                        }
                        Ok(())
                    });
                    if let Err(error) = result {
                        abort.store(true, Ordering::Relaxed);
                        lock(&first_error).get_or_insert(error);
                    }
                }
            });
        }
    });
    first_error
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .map_or(Ok(()), Err)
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

/// Episode `index` of `job`'s file.
fn run_episode(
    work: &Work,
    job: &FileJob,
    index: usize,
) -> Result<(Episode, Generator), DataError> {
    let (plan, key) = (work.plan, job.key);
    let seed = episode_seed(plan.seed, key, index);
    let mut env = Env::with_model(work.model.clone(), key.suite, key.task)?;
    let (mut policy, replay) = match work.history {
        Some(history) if key.quality == Quality::Replay => (
            history.policy(&env, history.stage_of(index, plan.episodes), seed)?,
            Some(history),
        ),
        _ => (plan.policy(&env, key.quality, seed)?, None),
    };
    if let Some(share) = job.random_share {
        policy.set_random_share(share);
    }
    let info = key.suite.info();
    let mut episode = Episode {
        observations: Vec::new(),
        actions: Vec::new(),
        rewards: Vec::new(),
        terminated: false,
        truncated: false,
    };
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
    // A replay file's generator is the whole history, whichever stage
    // this episode rolled out.
    let generator = match replay {
        Some(history) => Generator {
            name: format!("{}-history", history_expert_name(history)),
            settings: history.settings(plan.episodes),
        },
        None => Generator {
            name: policy.name().to_string(),
            settings: policy.settings(),
        },
    };
    Ok((episode, generator))
}

fn history_expert_name(history: &ReplayHistory) -> &'static str {
    if history.suite == Suite::Reach {
        "reach-scripted"
    } else {
        "sac"
    }
}

/// Every dataset file under `path` (a file, a suite folder or a data root).
pub fn find_datasets(path: &Path) -> Result<Vec<PathBuf>, DataError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut found = Vec::new();
    let mut folders = vec![path.to_path_buf()];
    while let Some(folder) = folders.pop() {
        let entries = std::fs::read_dir(&folder).map_err(|source| DataError::Read {
            path: folder.clone(),
            source,
        })?;
        for entry in entries {
            let entry = entry.map_err(|source| DataError::Read {
                path: folder.clone(),
                source,
            })?;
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
