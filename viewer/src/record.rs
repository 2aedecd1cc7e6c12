//! Telemetry messages as Rerun entities.
//!
//! | entity | what | timeline |
//! |---|---|---|
//! | `rollout/env<EE>` | where the environment is drawn (a static offset along y) | — |
//! | `rollout/env<EE>/goal` | the reach goal (reach only) | — |
//! | `rollout/env<EE>/episode<NNN>/bodies`, `…/limbs` | the bodies' world positions, the limbs between them | `step` |
//! | `rollout_reward/env<EE>/episode<NNN>`, `rollout_return/…`, `rollout_action/…` | per step (the action: one series per dimension) | `step` |
//! | `episodes/log` | one line per finished episode | `episode`, and `step` (its length) |
//! | `episodes/returns/task<III>/env<EE>` | each episode's return | `episode`, and `step` (its length) |
//! | `denoise/task<III>` | where the task's prompts are drawn (a static offset along x) | — |
//! | `denoise/task<III>/request<R>/poses/bodies`, `…/limbs` | the K* prompt states drawn as robots side by side | `denoise_step` |
//! | `denoise_tokens/task<III>/request<R>` | x^k, a K* × (state, action, reward) tensor | `denoise_step` |
//! | `denoise_state/…`, `denoise_action/…`, `denoise_reward/…` | each token kind, one series per value | `denoise_step` |
//! | `denoise_k/task<III>/request<R>` | the chain step k itself | `denoise_step` |
//! | `latency/<hop>` | each sample, µs | `time` (s since the first sample) |
//! | `latency_histogram/<hop>` | counts over log-spaced bins (lower edges in µs) | `time` |
//!
//! Each kind of series has a root of its own because a view's contents
//! are whole subtrees (`/root/**`).
//!
//! `denoise_step` counts the chain forward, N − k: 0 is pure noise, N the
//! prompt, so playing the timeline shows the prompt emerge.

use std::collections::BTreeMap;

use pd_protocol::{DenoiseFrame, EpisodeResult, Hop, LatencySample, RolloutFrame};
use pd_sim::{Env, Pose, Suite, TaskParams};
use rerun::{
    BarChart, LineStrip3D, LineStrips3D, Points3D, RecordingStream, Scalars, TensorBuffer,
    TensorData, TextLog, Transform3D,
};

use crate::{Result, Telemetry};

/// How far apart along y the environments, and a prompt's token poses, are drawn (m).
pub const ROW_SPACING: f32 = 1.5;

/// How far apart along x the prompts of different tasks are drawn (m).
pub const TASK_SPACING: f32 = 4.0;

/// Histogram bins per decade of µs, from 1 µs to 1 s.
const BINS_PER_DECADE: usize = 5;
const DECADES: usize = 6;

/// A histogram is logged again after this many new samples of its hop (and at the end).
const HISTOGRAM_EVERY: u64 = 500;

/// Entity path of environment `env`.
pub fn env_path(env: u32) -> String {
    format!("rollout/env{env:02}")
}

/// Entity path of episode `episode` of environment `env` under `root`
/// (`rollout`, `rollout_reward`, `rollout_return`, `rollout_action`).
pub fn episode_path(root: &str, env: u32, episode: u32) -> String {
    format!("{root}/env{env:02}/episode{episode:03}")
}

/// Entity path of the chain that answers `request_id` for `task` under
/// `root` (`denoise`, `denoise_tokens`, `denoise_state`, …).
pub fn denoise_path(root: &str, task: u32, request_id: u64) -> String {
    format!("{root}/task{task:03}/request{request_id}")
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

struct Histogram {
    counts: Vec<u64>,
    since_logged: u64,
}

/// Logs telemetry messages to one recording stream.
pub struct Recorder {
    stream: RecordingStream,
    suite: Suite,
    /// Draws prompt states: an environment of the suite, used for its kinematics only.
    drawer: Env,
    /// The limbs between the bodies of a rollout frame (the model's body tree).
    limbs: Vec<[usize; 2]>,
    first_latency_ns: Option<u64>,
    histograms: BTreeMap<u8, Histogram>,
}

impl Recorder {
    /// A recorder for a run of `suite` whose environment `i` runs task `tasks[i]`;
    /// logs where each environment is drawn (and the reach goals) as static data.
    pub fn new(stream: RecordingStream, suite: Suite, tasks: &[usize]) -> Result<Recorder> {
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
        for (i, task) in distinct_tasks(tasks).iter().enumerate() {
            stream.log_static(
                format!("denoise/task{task:03}"),
                &Transform3D::from_translation([TASK_SPACING * i as f32, 0.0, 0.0]),
            )?;
        }
        let drawer = Env::new(suite, tasks.first().copied().unwrap_or(0))?;
        let limbs = drawer.limbs();
        Ok(Recorder {
            stream,
            suite,
            drawer,
            limbs,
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

    /// Logs the histograms once more with every sample in them.
    pub fn finish(&mut self) -> Result<()> {
        let hops: Vec<u8> = self.histograms.keys().copied().collect();
        for hop in hops {
            self.log_histogram(hop)?;
        }
        Ok(())
    }

    fn rollout(&mut self, frame: &RolloutFrame) -> Result<()> {
        let s = &self.stream;
        let path = |root: &str| episode_path(root, frame.env, frame.episode);
        s.set_time_sequence("step", i64::from(frame.step));
        let points: Vec<[f32; 3]> = frame
            .body_positions()
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        s.log(
            format!("{}/bodies", path("rollout")),
            &Points3D::new(points.iter().copied()).with_radii([0.03]),
        )?;
        s.log(
            format!("{}/limbs", path("rollout")),
            &strips(&points, &self.limbs),
        )?;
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

    fn denoise(&mut self, frame: &DenoiseFrame) -> Result<()> {
        let (obs_dim, act_dim, tokens) = (frame.obs_dim(), frame.act_dim(), frame.num_tokens());
        let width = obs_dim + act_dim + 1;
        let values = frame.values();
        let path = |root: &str| denoise_path(root, frame.task, frame.request_id);
        let s = &self.stream;
        s.set_time_sequence(
            "denoise_step",
            i64::from(frame.total_steps.saturating_sub(frame.k)),
        );
        let tensor = TensorData::new(
            vec![tokens as u64, width as u64],
            TensorBuffer::F32(values.to_vec().into()),
        )
        .with_dim_names(["token", "value"]);
        s.log(path("denoise_tokens"), &rerun::Tensor::new(tensor))?;
        let kind = |range: std::ops::Range<usize>| -> Vec<f64> {
            values
                .chunks_exact(width)
                .flat_map(|t| t[range.clone()].iter().map(|&v| f64::from(v)))
                .collect()
        };
        s.log(path("denoise_state"), &Scalars::new(kind(0..obs_dim)))?;
        s.log(
            path("denoise_action"),
            &Scalars::new(kind(obs_dim..obs_dim + act_dim)),
        )?;
        s.log(
            path("denoise_reward"),
            &Scalars::new(kind(obs_dim + act_dim..width)),
        )?;
        s.log(path("denoise_k"), &Scalars::new([f64::from(frame.k)]))?;
        if obs_dim == self.suite.info().obs_dim {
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
                let base = points.len();
                limbs.extend(l.iter().map(|&[a, b]| [a + base, b + base]));
                points.extend(p.iter().map(|q| {
                    [
                        q[0] as f32,
                        q[1] as f32 + ROW_SPACING * t as f32,
                        q[2] as f32,
                    ]
                }));
            }
            s.log(
                format!("{}/poses/bodies", path("denoise")),
                &Points3D::new(points.iter().copied()).with_radii([0.03]),
            )?;
            s.log(
                format!("{}/poses/limbs", path("denoise")),
                &strips(&points, &limbs),
            )?;
        }
        Ok(())
    }

    fn latency(&mut self, sample: &LatencySample) -> Result<()> {
        let Ok(hop) = sample.hop() else { return Ok(()) };
        let first = *self.first_latency_ns.get_or_insert(sample.receive_ns);
        let micros = sample.latency_ns() as f64 / 1e3;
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
            self.log_histogram(hop as u8)?;
        }
        Ok(())
    }

    fn log_histogram(&mut self, hop: u8) -> Result<()> {
        let (Ok(name), Some(histogram)) = (Hop::from_u8(hop), self.histograms.get_mut(&hop)) else {
            return Ok(());
        };
        histogram.since_logged = 0;
        let counts: Vec<f64> = histogram.counts.iter().map(|&c| c as f64).collect();
        let lower_edges: Vec<f64> = (0..counts.len()).map(bin_lower_edge).collect();
        let chart = BarChart::new(counts).with_abscissa(lower_edges);
        self.stream
            .log(format!("latency_histogram/{}", hop_slug(name)), &chart)?;
        Ok(())
    }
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
