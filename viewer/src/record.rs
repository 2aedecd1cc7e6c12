//! Telemetry messages as Rerun entities.
//!
//! | entity | what | timeline |
//! |---|---|---|
//! | `rollout/env<EE>` | where the environment is drawn (a static offset along y) | — |
//! | `rollout/env<EE>/goal` | the reach goal (reach only) | — |
//! | `rollout/env<EE>/episode<NNN>/bodies`, `…/limbs` | the bodies' world positions, the limbs between them | `step` |
//! | `rollout/env<EE>/follow` | a ring on the ground under the torso, which the environment's 3D view follows (cheetah, ant) | `step` |
//! | `rollout_reward/env<EE>/episode<NNN>`, `rollout_return/…`, `rollout_action/…` | per step (the action: one series per dimension) | `step` |
//! | `rollout_return_per_task/task<III>` | the task's bar (at x = the task): its environments' mean return so far | `step` |
//! | `episodes/log` | one line per finished episode | `episode`, and `step` (its length) |
//! | `episodes/returns/task<III>/env<EE>` | each episode's return | `episode`, and `step` (its length) |
//! | `denoise/task<III>` | where the task's prompts are drawn (a static offset along x) | — |
//! | `denoise/task<III>/labels` | the two columns' names | — |
//! | `denoise/task<III>/prompt<P>/xk/bodies`, `…/limbs` | x^k's K* states drawn as robots, one above the other (reach: the hand and the object, a line between them) | `step`, `denoise_step` |
//! | `denoise/task<III>/prompt<P>/x0/bodies`, `…/limbs` | beside them x̂⁰, the denoiser's estimate of the prompt from x^k | `step`, `denoise_step` |
//! | `denoise_tokens/task<III>/prompt<P>` | x^k, a K* × (state, action, reward) tensor | `step`, `denoise_step` |
//! | `denoise_state/…`, `denoise_action/…`, `denoise_reward/…` | x^k's values of each kind, one series per value | `step`, `denoise_step` |
//! | `denoise_reward/task<III>/prompt<P>/x0` | x̂⁰'s reward tokens | `step`, `denoise_step` |
//! | `denoise_k/task<III>/prompt<P>` | the chain step k itself | `step`, `denoise_step` |
//! | `latency/<hop>` | each sample, µs | `step` (the step under way when it was received), `time` (s since the first sample) |
//! | `latency_histogram/<hop>` | counts over log-spaced bins (each at x = 10·log10 of its lower edge in µs) | `step`, `time` |
//! | `notes/denoising`, `notes/latency` | why a tab has no data, where the run has none of it | — |
//!
//! `<P>` counts a task's prompt requests from 0 (one per task in a run
//! whose policy never restarts). Each kind of series has a root of its own
//! because a view's contents are whole subtrees (`/root/**`). Every series
//! is named (tasks, tokens, hops), every robot coloured by its task.
//!
//! `denoise_step` counts the chain forward, N − k: 0 is pure noise, N the
//! prompt, so playing the timeline shows the prompt emerge. On `step`,
//! the one timeline of the default layout, the chain sits at −k (−N … 0):
//! it runs before the episode's first step.

use std::collections::BTreeMap;

use pd_protocol::{DenoiseFrame, EpisodeResult, Hop, LatencySample, Message, RolloutFrame};
use pd_sim::{Env, Pose, Robot, Suite, TaskParams};
use rerun::{
    BarChart, LineStrip3D, LineStrips3D, Points3D, RecordingStream, Scalars, SeriesLines,
    TensorBuffer, TensorData, TextDocument, TextLog, Transform3D,
};

use crate::{Result, Telemetry};

/// How far apart along y the environments are drawn (m).
pub const ROW_SPACING: f32 = 1.5;

/// How far apart along x the prompts of different tasks are drawn (m).
pub const TASK_SPACING: f32 = 6.0;

/// The prompt length the pose views are framed for: K* of every committed diffuser.
pub const FRAMED_TOKENS: usize = 5;

/// The bar chart of each task's return so far: one entity per task under it.
pub const RETURN_PER_TASK: &str = "rollout_return_per_task";

/// Entity path of `task`'s bar in [`RETURN_PER_TASK`].
pub fn return_bar_path(task: usize) -> String {
    format!("{RETURN_PER_TASK}/task{task:03}")
}

/// The text the Denoising tab shows for a run without denoise frames.
pub const NOTE_DENOISING: &str = "notes/denoising";
/// The text the Latency tab shows for a run without latency samples.
pub const NOTE_LATENCY: &str = "notes/latency";

/// Histogram bins per decade of µs, from 1 µs to 1 s.
const BINS_PER_DECADE: usize = 5;
const DECADES: usize = 6;

/// A histogram is logged again after this many new samples of its hop (and at the end).
const HISTOGRAM_EVERY: u64 = 50;

/// One colour per task, in the order of [`distinct_tasks`] (Tableau 10).
const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// The colour of x̂⁰'s poses.
const ESTIMATE_COLOUR: [u8; 3] = [90, 90, 90];

/// Entity path of environment `env`.
pub fn env_path(env: u32) -> String {
    format!("rollout/env{env:02}")
}

/// Entity path of the ring environment `env`'s 3D view follows.
pub fn follow_path(env: u32) -> String {
    format!("{}/follow", env_path(env))
}

/// Entity path of episode `episode` of environment `env` under `root`
/// (`rollout`, `rollout_reward`, `rollout_return`, `rollout_action`).
pub fn episode_path(root: &str, env: u32, episode: u32) -> String {
    format!("{root}/env{env:02}/episode{episode:03}")
}

/// Entity path of prompt `prompt` (counted per task from 0) of `task`
/// under `root` (`denoise`, `denoise_tokens`, `denoise_state`, …).
pub fn denoise_path(root: &str, task: u32, prompt: u32) -> String {
    format!("{root}/task{task:03}/prompt{prompt}")
}

/// The run's tasks, each once, in order: how prompts are laid out.
pub fn distinct_tasks(tasks: &[usize]) -> Vec<usize> {
    let mut distinct = tasks.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    distinct
}

/// The entity name of a hop: its report name with spaces and arrows as dashes.
pub fn hop_slug(hop: Hop) -> String {
    hop.name().replace('→', "-to-").replace(' ', "-")
}

/// How a task's prompt poses are laid out in its 3D view: token t of K*
/// at height (K* − 1 − t)·`spacing`, x^k at x = 0 and x̂⁰ at x = `column`;
/// each pose moved so its root body is at x = y = 0 where `centred` (the
/// cheetah's observation holds the torso's x along the track, up to 28 m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseLayout {
    pub spacing: f32,
    pub column: f32,
    pub centred: bool,
    /// Where a pose's points lie around its slot (m): min and max corners.
    pub extent: [[f32; 3]; 2],
}

impl PoseLayout {
    pub fn for_suite(suite: Suite) -> PoseLayout {
        match suite.info().robot {
            Robot::Cheetah => PoseLayout {
                spacing: 1.3,
                column: 2.2,
                centred: true,
                extent: [[-1.05, -0.5, -0.35], [1.05, 0.5, 1.15]],
            },
            Robot::Ant => PoseLayout {
                spacing: 1.8,
                column: 2.6,
                centred: true,
                extent: [[-1.2, -1.2, -0.5], [1.2, 1.2, 1.4]],
            },
            // The hand and the object, at their world positions.
            Robot::Sawyer => PoseLayout {
                spacing: 0.55,
                column: 0.8,
                centred: false,
                extent: [[-0.35, 0.45, -0.25], [0.35, 1.05, 0.55]],
            },
        }
    }

    /// Where token `token` of column `column` (0: x^k, 1: x̂⁰) is drawn.
    pub fn slot(&self, column: usize, token: usize) -> [f32; 3] {
        let height = FRAMED_TOKENS.saturating_sub(1 + token) as f32;
        [self.column * column as f32, 0.0, self.spacing * height]
    }

    /// The box every pose of a prompt of [`FRAMED_TOKENS`] lies in: min and max corners.
    pub fn frame(&self) -> [[f32; 3]; 2] {
        let top = self.slot(0, 0);
        let right = self.slot(1, FRAMED_TOKENS - 1);
        let [lo, hi] = self.extent;
        [
            [lo[0], lo[1], lo[2]],
            [right[0] + hi[0], hi[1], top[2] + hi[2]],
        ]
    }

    /// An eye (position, look target) with [`Self::frame`] in view from the
    /// side, a little from above, in a view at least 0.7 as wide as tall
    /// (the viewer's vertical field of view is 55°).
    pub fn eye(&self) -> ([f32; 3], [f32; 3]) {
        let [lo, hi] = self.frame();
        let centre = [0, 1, 2].map(|i| (lo[i] + hi[i]) / 2.0);
        let size = [0, 1, 2].map(|i| hi[i] - lo[i]);
        let tan_half = (55f32.to_radians() / 2.0).tan();
        let distance =
            (size[2] / 2.0 / tan_half).max(size[0] / 2.0 / (tan_half * 0.7)) * 1.12 + size[1] / 2.0;
        let back = [-0.12f32, -1.0, 0.18];
        let norm = back.iter().map(|v| v * v).sum::<f32>().sqrt();
        (
            [0, 1, 2].map(|i| centre[i] + back[i] / norm * distance),
            centre,
        )
    }
}

/// The ring a travelling robot's view follows: its radius sets how far the
/// eye is (the viewer starts tracking 1.5 times the ring's bounding sphere away).
fn follow_radius(robot: Robot) -> Option<f32> {
    match robot {
        Robot::Cheetah => Some(0.75),
        Robot::Ant => Some(0.9),
        Robot::Sawyer => None,
    }
}

struct Histogram {
    counts: Vec<u64>,
    since_logged: u64,
}

/// Logs telemetry messages to one recording stream.
pub struct Recorder {
    stream: RecordingStream,
    suite: Suite,
    /// The task of each environment.
    tasks: Vec<usize>,
    /// The run's tasks, each once: bars, colours and prompt layout.
    distinct: Vec<usize>,
    /// Draws prompt states: an environment of the suite, used for its kinematics only.
    drawer: Env,
    /// The limbs between the bodies of a rollout frame (the model's body tree).
    limbs: Vec<[usize; 2]>,
    poses: PoseLayout,
    follow: Option<f32>,
    /// Each environment's return so far in its current episode.
    returns: Vec<Option<f64>>,
    /// (env, episode) whose series are named.
    named_episodes: std::collections::BTreeSet<(u32, u32)>,
    /// request id → (task, that task's prompt number).
    prompts: BTreeMap<u64, (u32, u32)>,
    /// (send time, step) of every rollout frame: where a latency sample goes
    /// on `step` is the step of the last frame sent before it was received.
    rollout_steps: Vec<(u64, i64)>,
    /// The last step of [`Self::rollout_steps`]: where the histograms' last rows go.
    step: i64,
    /// Latency samples received after the last rollout frame known to be
    /// sent: their step is known once a later frame comes (or the run ends).
    pending_latency: std::collections::VecDeque<LatencySample>,
    first_latency_ns: Option<u64>,
    histograms: BTreeMap<u8, Histogram>,
}

impl Recorder {
    /// A recorder for a run of `suite` whose environment `i` runs task
    /// `tasks[i]`; logs where each environment is drawn (and the reach
    /// goals), the series' names and, where the run has no denoise frames
    /// (`denoising`) or no latency samples (`latency`), the note its tab shows.
    pub fn new(
        stream: RecordingStream,
        suite: Suite,
        tasks: &[usize],
        denoising: bool,
        latency: bool,
    ) -> Result<Recorder> {
        let distinct = distinct_tasks(tasks);
        for (env, &task) in tasks.iter().enumerate() {
            let offset = [0.0, ROW_SPACING * env as f32, 0.0];
            stream.log_static(env_path(env as u32), &Transform3D::from_translation(offset))?;
            if let TaskParams::Goal { goal, .. } = suite.task(task)? {
                let goal = [goal[0] as f32, goal[1] as f32, goal[2] as f32];
                stream.log_static(
                    format!("{}/goal", env_path(env as u32)),
                    &Points3D::new([goal])
                        .with_radii([0.02])
                        .with_colors([[230, 60, 60]]),
                )?;
            }
        }
        let poses = PoseLayout::for_suite(suite);
        for (i, task) in distinct.iter().enumerate() {
            stream.log_static(
                format!("denoise/task{task:03}"),
                &Transform3D::from_translation([TASK_SPACING * i as f32, 0.0, 0.0]),
            )?;
            let top = poses.slot(0, 0)[2] + poses.extent[1][2] - 0.1;
            stream.log_static(
                format!("denoise/task{task:03}/labels"),
                &Points3D::new([[0.0, 0.0, top], [poses.column, 0.0, top]])
                    .with_radii([0.0])
                    .with_colors([[40, 40, 40]])
                    .with_labels(["x^k", "x̂⁰ (estimate)"])
                    .with_show_labels(true),
            )?;
        }
        for hop in Hop::ALL {
            stream.log_static(
                format!("latency/{}", hop_slug(hop)),
                &SeriesLines::new().with_names([hop.name()]),
            )?;
        }
        if !denoising {
            stream.log_static(
                NOTE_DENOISING,
                &TextDocument::new(
                    "## No reverse chain in this run\n\n\
                     Its prompts do not come from a diffuser (the launch file's `[prompt]` \
                     backend is not `diffuser`), so there is no denoising step to show. \
                     With `backend = \"diffuser\"` and a diffuser checkpoint (committed: \
                     `data/checkpoints/cheetah-vel/diffuser-tuned`, \
                     `data/checkpoints/reach/diffuser`) every step of each prompt's chain, \
                     x^k beside the denoiser's estimate x̂⁰, is recorded here.",
                )
                .with_media_type(rerun::MediaType::markdown()),
            )?;
        }
        if !latency {
            stream.log_static(
                NOTE_LATENCY,
                &TextDocument::new(
                    "## No latency samples in this run\n\n\
                     The launch file has `[telemetry] latency = false`. With \
                     `latency = true` (or under `pd profile`) every hop's samples and \
                     histogram are recorded here, as `pd profile` reports them.",
                )
                .with_media_type(rerun::MediaType::markdown()),
            )?;
        }
        let drawer = Env::new(suite, tasks.first().copied().unwrap_or(0))?;
        let limbs = drawer.limbs();
        Ok(Recorder {
            stream,
            suite,
            tasks: tasks.to_vec(),
            distinct,
            drawer,
            limbs,
            poses,
            follow: follow_radius(suite.info().robot),
            returns: vec![None; tasks.len()],
            named_episodes: Default::default(),
            prompts: BTreeMap::new(),
            rollout_steps: Vec::new(),
            pending_latency: Default::default(),
            step: 0,
            first_latency_ns: None,
            histograms: BTreeMap::new(),
        })
    }

    pub fn record(&mut self, message: &Telemetry) -> Result<()> {
        // The stream's time is sticky: each message sets only its own timeline.
        self.stream.reset_time();
        match message {
            Telemetry::Rollout(frame) => self.rollout(frame),
            Telemetry::Episode(result) => self.episode(result),
            Telemetry::Denoise(frame) => self.denoise(frame),
            Telemetry::Latency(sample) => self.latency(sample),
        }
    }

    /// Logs the latency samples still waiting for their step, then the
    /// histograms once more with every sample in them, at the last step.
    pub fn finish(&mut self) -> Result<()> {
        self.flush_latency(true)?;
        self.stream.reset_time();
        let hops: Vec<u8> = self.histograms.keys().copied().collect();
        for hop in hops {
            self.log_histogram(hop, self.step.max(0))?;
        }
        Ok(())
    }

    fn task_of(&self, env: u32) -> usize {
        self.tasks.get(env as usize).copied().unwrap_or(0)
    }

    /// Names (and colours) the series of a new episode.
    fn name_episode(&mut self, frame: &RolloutFrame) -> Result<()> {
        if !self.named_episodes.insert((frame.env, frame.episode)) {
            return Ok(());
        }
        let task = self.task_of(frame.env);
        let colour = task_colour(&self.distinct, task);
        let mut name = format!("task {task} · env {}", frame.env);
        if frame.episode > 0 {
            name.push_str(&format!(" · episode {}", frame.episode));
        }
        for root in ["rollout_reward", "rollout_return"] {
            self.stream.log_static(
                episode_path(root, frame.env, frame.episode),
                &SeriesLines::new()
                    .with_names([name.as_str()])
                    .with_colors([colour]),
            )?;
        }
        let dims = frame.action().len();
        self.stream.log_static(
            episode_path("rollout_action", frame.env, frame.episode),
            &SeriesLines::new().with_names((0..dims).map(|j| format!("a{j}"))),
        )?;
        Ok(())
    }

    fn rollout(&mut self, frame: &RolloutFrame) -> Result<()> {
        self.name_episode(frame)?;
        let task = self.task_of(frame.env);
        let colour = task_colour(&self.distinct, task);
        let s = &self.stream;
        let path = |root: &str| episode_path(root, frame.env, frame.episode);
        s.set_time_sequence("step", i64::from(frame.step));
        self.step = i64::from(frame.step);
        let points: Vec<[f32; 3]> = frame
            .body_positions()
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        s.log(
            format!("{}/bodies", path("rollout")),
            &Points3D::new(points.iter().copied())
                .with_radii([0.03])
                .with_colors([colour]),
        )?;
        s.log(
            format!("{}/limbs", path("rollout")),
            &strips(&points, &self.limbs).with_colors([colour]),
        )?;
        if let (Some(radius), Some(torso)) = (self.follow, points.first()) {
            s.log(
                follow_path(frame.env),
                &LineStrips3D::new([ring([torso[0], torso[1], 0.0], radius)])
                    .with_radii([0.006])
                    .with_colors([[150, 150, 150]]),
            )?;
        }
        s.log(
            path("rollout_reward"),
            &Scalars::new([f64::from(frame.reward)]),
        )?;
        s.log(
            path("rollout_return"),
            &Scalars::new([f64::from(frame.return_so_far)]),
        )?;
        s.log(
            path("rollout_action"),
            &Scalars::new(frame.action().iter().map(|&a| f64::from(a))),
        )?;
        if let Some(r) = self.returns.get_mut(frame.env as usize) {
            *r = Some(f64::from(frame.return_so_far));
        }
        // One sender's frames come in the order sent (a restarted env's after
        // its predecessor's): the times stay sorted.
        let sent = frame.header().send_time_ns;
        if self
            .rollout_steps
            .last()
            .is_none_or(|&(last, _)| last <= sent)
        {
            self.rollout_steps.push((sent, i64::from(frame.step)));
        }
        self.log_returns_per_task(task)?;
        self.flush_latency(false)
    }

    /// Each task's bar: its environments' mean return so far, at x = the
    /// task (one entity per task, in the task's colour).
    fn log_returns_per_task(&self, task: usize) -> Result<()> {
        let of_task: Vec<f64> = self
            .tasks
            .iter()
            .zip(&self.returns)
            .filter(|(t, _)| **t == task)
            .filter_map(|(_, r)| *r)
            .collect();
        if of_task.is_empty() {
            return Ok(());
        }
        let mean = of_task.iter().sum::<f64>() / of_task.len() as f64;
        let gap = self
            .distinct
            .windows(2)
            .map(|w| (w[1] - w[0]) as f64)
            .fold(f64::INFINITY, f64::min);
        let width = if gap.is_finite() { 0.7 * gap } else { 0.7 };
        // A bar's abscissa is its left edge.
        self.stream.log(
            return_bar_path(task),
            &BarChart::new(vec![mean])
                .with_abscissa(vec![task as f64 - width / 2.0])
                .with_widths([width as f32])
                .with_color(task_colour(&self.distinct, task)),
        )?;
        Ok(())
    }

    fn episode(&mut self, result: &EpisodeResult) -> Result<()> {
        let s = &self.stream;
        s.set_time_sequence("episode", i64::from(result.episode));
        // Also where the episode ends on the step timeline, so the log and
        // the returns show beside the rollout that made them.
        s.set_time_sequence("step", i64::from(result.length));
        let line = format!(
            "task {} env {} episode {}: return {:.3} in {} steps{}",
            result.task,
            result.env,
            result.episode,
            result.episode_return,
            result.length,
            if result.success() {
                ", goal reached"
            } else {
                ""
            }
        );
        s.log("episodes/log", &TextLog::new(line))?;
        s.log(
            format!(
                "episodes/returns/task{:03}/env{:02}",
                result.task, result.env
            ),
            &Scalars::new([f64::from(result.episode_return)]),
        )?;
        Ok(())
    }

    /// The task's prompt number of `frame`'s request, its series named the first time.
    fn prompt_of(&mut self, frame: &DenoiseFrame) -> Result<u32> {
        if let Some(&(_, prompt)) = self.prompts.get(&frame.request_id) {
            return Ok(prompt);
        }
        let prompt = self
            .prompts
            .values()
            .filter(|(task, _)| *task == frame.task)
            .count() as u32;
        self.prompts.insert(frame.request_id, (frame.task, prompt));
        let (obs_dim, act_dim, tokens) = (frame.obs_dim(), frame.act_dim(), frame.num_tokens());
        let path = |root: &str| denoise_path(root, frame.task, prompt);
        let s = &self.stream;
        let token_colours: Vec<[u8; 3]> = (0..tokens).map(|t| PALETTE[t % PALETTE.len()]).collect();
        s.log_static(
            path("denoise_reward"),
            &SeriesLines::new()
                .with_names((1..=tokens).map(|t| format!("x^k, token {t}")))
                .with_colors(token_colours.iter().copied())
                .with_widths([2.5]),
        )?;
        s.log_static(
            format!("{}/x0", path("denoise_reward")),
            &SeriesLines::new()
                .with_names((1..=tokens).map(|t| format!("x̂⁰, token {t}")))
                .with_colors(token_colours.iter().copied())
                .with_widths([1.0]),
        )?;
        s.log_static(
            path("denoise_action"),
            &SeriesLines::new().with_names(
                (1..=tokens).flat_map(|t| (0..act_dim).map(move |j| format!("token {t}, a{j}"))),
            ),
        )?;
        s.log_static(
            path("denoise_state"),
            &SeriesLines::new().with_names(
                (1..=tokens).flat_map(|t| (0..obs_dim).map(move |j| format!("token {t}, s{j}"))),
            ),
        )?;
        s.log_static(
            path("denoise_k"),
            &SeriesLines::new().with_names([format!("k, task {}", frame.task)]),
        )?;
        Ok(prompt)
    }

    fn denoise(&mut self, frame: &DenoiseFrame) -> Result<()> {
        let prompt = self.prompt_of(frame)?;
        let (obs_dim, act_dim, tokens) = (frame.obs_dim(), frame.act_dim(), frame.num_tokens());
        let width = obs_dim + act_dim + 1;
        let values = frame.values();
        // x̂⁰ at k = 0 is the prompt itself.
        let estimate = frame.estimate().unwrap_or(values);
        let path = |root: &str| denoise_path(root, frame.task, prompt);
        let s = &self.stream;
        s.set_time_sequence(
            "denoise_step",
            i64::from(frame.total_steps.saturating_sub(frame.k)),
        );
        s.set_time_sequence("step", -i64::from(frame.k));
        let tensor = TensorData::new(
            vec![tokens as u64, width as u64],
            TensorBuffer::F32(values.to_vec().into()),
        )
        .with_dim_names(["token", "value"]);
        s.log(path("denoise_tokens"), &rerun::Tensor::new(tensor))?;
        let kind = |values: &[f32], range: std::ops::Range<usize>| -> Vec<f64> {
            values
                .chunks_exact(width)
                .flat_map(|t| t[range.clone()].iter().map(|&v| f64::from(v)))
                .collect()
        };
        s.log(
            path("denoise_state"),
            &Scalars::new(kind(values, 0..obs_dim)),
        )?;
        s.log(
            path("denoise_action"),
            &Scalars::new(kind(values, obs_dim..obs_dim + act_dim)),
        )?;
        s.log(
            path("denoise_reward"),
            &Scalars::new(kind(values, obs_dim + act_dim..width)),
        )?;
        s.log(
            format!("{}/x0", path("denoise_reward")),
            &Scalars::new(kind(estimate, obs_dim + act_dim..width)),
        )?;
        s.log(path("denoise_k"), &Scalars::new([f64::from(frame.k)]))?;
        if obs_dim == self.suite.info().obs_dim {
            let colour = task_colour(&self.distinct, frame.task as usize);
            for (column, (name, x, colour)) in
                [("xk", values, colour), ("x0", estimate, ESTIMATE_COLOUR)]
                    .into_iter()
                    .enumerate()
            {
                let (points, limbs) = self.prompt_poses(x, width, obs_dim, column);
                let s = &self.stream;
                s.log(
                    format!("{}/{name}/bodies", path("denoise")),
                    &Points3D::new(points.iter().copied())
                        .with_radii([0.03])
                        .with_colors([colour]),
                )?;
                s.log(
                    format!("{}/{name}/limbs", path("denoise")),
                    &strips(&points, &limbs).with_colors([colour]),
                )?;
            }
        }
        Ok(())
    }

    /// The poses of a prompt's tokens (`values`, tokens of `width`, the
    /// state first) in `column` of the task's view: the points and the limbs.
    fn prompt_poses(
        &mut self,
        values: &[f32],
        width: usize,
        obs_dim: usize,
        column: usize,
    ) -> (Vec<[f32; 3]>, Vec<[usize; 2]>) {
        let mut points = Vec::new();
        let mut limbs = Vec::new();
        for (t, token) in values.chunks_exact(width).enumerate() {
            let obs: Vec<f64> = token[..obs_dim].iter().map(|&v| f64::from(v)).collect();
            // Noise far from any state can be non-finite once de-normalised: that token is not drawn.
            let Ok(Pose {
                points: p,
                limbs: l,
            }) = self.drawer.observed_pose(&obs)
            else {
                continue;
            };
            if p.iter().flatten().any(|v| !v.is_finite()) {
                continue;
            }
            let root = match (self.poses.centred, p.first()) {
                (true, Some(r)) => [r[0], r[1]],
                _ => [0.0, 0.0],
            };
            let slot = self.poses.slot(column, t);
            let base = points.len();
            limbs.extend(l.iter().map(|&[a, b]| [a + base, b + base]));
            if l.is_empty() && p.len() == 2 {
                // The Sawyer's hand and object: a line between them shows how far apart.
                limbs.push([base, base + 1]);
            }
            points.extend(p.iter().map(|q| {
                [
                    (q[0] - root[0]) as f32 + slot[0],
                    (q[1] - root[1]) as f32 + slot[1],
                    q[2] as f32 + slot[2],
                ]
            }));
        }
        (points, limbs)
    }

    fn latency(&mut self, sample: &LatencySample) -> Result<()> {
        self.pending_latency.push_back(*sample);
        self.flush_latency(false)
    }

    /// Logs the waiting latency samples whose step is known (a rollout
    /// frame sent after them has come), or all of them.
    fn flush_latency(&mut self, all: bool) -> Result<()> {
        let known = self.rollout_steps.last().map_or(0, |&(sent, _)| sent);
        while let Some(sample) = self.pending_latency.front().copied() {
            if !all && sample.receive_ns >= known {
                break;
            }
            self.pending_latency.pop_front();
            self.log_latency(&sample)?;
        }
        Ok(())
    }

    fn log_latency(&mut self, sample: &LatencySample) -> Result<()> {
        let Ok(hop) = sample.hop() else { return Ok(()) };
        let first = *self.first_latency_ns.get_or_insert(sample.receive_ns);
        let micros = sample.latency_ns() as f64 / 1e3;
        self.stream.reset_time();
        let step = self.step_at(sample.receive_ns);
        self.stream.set_time_sequence("step", step);
        self.stream
            .set_duration_secs("time", sample.receive_ns.saturating_sub(first) as f64 / 1e9);
        self.stream.log(
            format!("latency/{}", hop_slug(hop)),
            &Scalars::new([micros]),
        )?;
        let histogram = self
            .histograms
            .entry(hop as u8)
            .or_insert_with(|| Histogram {
                counts: vec![0; BINS_PER_DECADE * DECADES],
                since_logged: 0,
            });
        histogram.counts[bin(micros)] += 1;
        histogram.since_logged += 1;
        if histogram.since_logged >= HISTOGRAM_EVERY {
            self.log_histogram(hop as u8, step)?;
        }
        Ok(())
    }

    /// The step under way at `receive_ns`: the last rollout frame's sent
    /// before it, 0 before the first.
    fn step_at(&self, receive_ns: u64) -> i64 {
        let before = self
            .rollout_steps
            .partition_point(|&(sent, _)| sent <= receive_ns);
        before.checked_sub(1).map_or(0, |i| self.rollout_steps[i].1)
    }

    /// Logs `hop`'s histogram at `step` (and at the stream's `time`, where set),
    /// from its first to its last bin with samples.
    fn log_histogram(&mut self, hop: u8, step: i64) -> Result<()> {
        let (Ok(name), Some(histogram)) = (Hop::from_u8(hop), self.histograms.get_mut(&hop)) else {
            return Ok(());
        };
        histogram.since_logged = 0;
        let used = |c: &&u64| **c > 0;
        let first = histogram.counts.iter().position(|c| used(&c)).unwrap_or(0);
        let last = histogram.counts.iter().rposition(|c| used(&c)).unwrap_or(0);
        // One empty bin either side, so a single full bin still reads as a bar.
        let bins = first.saturating_sub(1)..(last + 2).min(histogram.counts.len());
        let counts: Vec<f64> = histogram.counts[bins.clone()]
            .iter()
            .map(|&c| c as f64)
            .collect();
        // x = 10·log10(µs) of each bin's lower edge: 10 is 10 µs, 30 is 1 ms.
        let positions: Vec<f64> = bins.map(|i| 10.0 * bin_lower_edge(i).log10()).collect();
        let chart = BarChart::new(counts)
            .with_abscissa(positions)
            .with_widths([0.9 * 10.0 / BINS_PER_DECADE as f32]);
        self.stream.set_time_sequence("step", step);
        self.stream
            .log(format!("latency_histogram/{}", hop_slug(name)), &chart)?;
        Ok(())
    }
}

/// The colour of `task` among `distinct` (the run's tasks, each once).
fn task_colour(distinct: &[usize], task: usize) -> [u8; 3] {
    let i = distinct.iter().position(|&t| t == task).unwrap_or(0);
    PALETTE[i % PALETTE.len()]
}

/// A closed circle of `radius` around `centre`, flat on its z.
fn ring(centre: [f32; 3], radius: f32) -> LineStrip3D {
    LineStrip3D::from_iter((0..=48).map(|i| {
        let a = std::f32::consts::TAU * i as f32 / 48.0;
        [
            centre[0] + radius * a.cos(),
            centre[1] + radius * a.sin(),
            centre[2],
        ]
    }))
}

/// One two-point strip per limb.
fn strips(points: &[[f32; 3]], limbs: &[[usize; 2]]) -> LineStrips3D {
    LineStrips3D::new(
        limbs
            .iter()
            .filter(|l| l[0] < points.len() && l[1] < points.len())
            .map(|&[a, b]| LineStrip3D::from_iter([points[a], points[b]])),
    )
    .with_radii([0.015])
}

/// The bin of a latency in µs: [`BINS_PER_DECADE`] log-spaced bins per decade
/// from 1 µs; below 1 µs falls in the first, above 1 s in the last.
fn bin(micros: f64) -> usize {
    let position = (micros.max(1.0).log10() * BINS_PER_DECADE as f64).floor();
    (position as usize).min(BINS_PER_DECADE * DECADES - 1)
}

/// The lower edge of bin `i`, µs.
fn bin_lower_edge(i: usize) -> f64 {
    10f64.powf(i as f64 / BINS_PER_DECADE as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latencies_fall_in_log_spaced_bins() {
        assert_eq!(bin(0.2), 0, "below 1 µs: the first bin");
        assert_eq!(bin(1.0), 0);
        assert_eq!(bin(1.5), 0, "10^0.2 = 1.58 is where bin 1 starts");
        assert_eq!(bin(1.6), 1);
        assert_eq!(bin(10.0), BINS_PER_DECADE);
        assert_eq!(bin(39.0), 7, "10^1.4 = 25.1 to 10^1.6 = 39.8");
        assert_eq!(
            bin(5e7),
            BINS_PER_DECADE * DECADES - 1,
            "above 1 s: the last bin"
        );
        for i in 0..BINS_PER_DECADE * DECADES {
            assert_eq!(
                bin(bin_lower_edge(i) * 1.0001),
                i,
                "bin {i} starts at its lower edge"
            );
        }
    }

    #[test]
    fn hop_names_become_entity_names() {
        assert_eq!(hop_slug(Hop::Observations), "env-to-policy-transport");
        assert_eq!(hop_slug(Hop::StepRoundTrip), "step-round-trip");
    }
}
