//! Soft Actor-Critic (Haarnoja et al. 2018, with the learned temperature of
//! "SAC: algorithms and applications"), goal-conditioned across every task of
//! a suite: the expert of the ant's and the cheetah's data. MPPI cannot walk
//! the ant within a data budget (issue 3), its cheetah gaits are not
//! imitable by a Prompt-DT, and the paper's data came from SAC replay
//! buffers too.
//!
//! Read in the order of its files as CleanRL's `sac_continuous_action.py`
//! reads top to bottom: the settings (`config`), the networks and their
//! optimiser (`networks`), the replay buffer (`replay`), the loop
//! (`training`), and the trained policy (`policy`). The goal reaches the
//! networks as features appended to the observation ([`goal_features`]), so
//! one network serves all tasks. Episodes that end by the time limit are not
//! terminal: their value is bootstrapped. Training stops and resumes at
//! checkpoints (networks, optimiser moments, replay buffer); a resumed run
//! starts fresh episodes and reseeds its noise from the step it resumes at.

mod config;
mod networks;
mod policy;
mod replay;
mod training;

pub use config::{SacConfig, expert_name};
pub use networks::goal_features;
pub use policy::SacPolicy;
pub use training::{EpisodeStats, Sac, SacEvent, install_snapshots, snapshot_path, snapshots};

#[cfg(test)]
mod tests {
    use super::config::SacConfig;
    use super::replay::{GoalSpace, ReplayBuffer, goal_reward};
    use super::training::{Sac, Worker};
    use pd_sim::Env;
    use pd_sim::RobotModel;
    use pd_sim::{Suite, TaskParams};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use crate::ExpertError;

    /// For each suite SAC trains on: a transition stored from one task,
    /// relabelled with another task's goal, earns what the environment pays
    /// in that task, once the upright penalty is added back.
    #[test]
    fn a_relabelled_transition_earns_what_the_environment_pays_for_that_goal() {
        for (suite, other) in [
            (Suite::AntDir, 13),
            (Suite::CheetahDir, 1),
            (Suite::CheetahVel, 17),
        ] {
            let robot = suite.info().robot;
            let model = RobotModel::load(robot).unwrap();
            let config = SacConfig {
                upright_weight: 0.5,
                ..SacConfig::new(suite)
            };
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut buffer = ReplayBuffer::new(10, suite).unwrap();
            let mut worker = Worker::start(&model, suite, &mut rng).unwrap();
            let action: Vec<f32> = (0..suite.info().act_dim)
                .map(|i| (0.37 * i as f32).sin())
                .collect();
            let num_tasks = suite.info().num_tasks;
            let mut twin = Env::with_model(
                model.clone(),
                suite,
                (worker.env.spec().task + other) % num_tasks,
            )
            .unwrap();
            twin.set_state(&worker.env.state()).unwrap();
            worker
                .step(&action, &mut buffer, &model, &config, &mut rng)
                .unwrap();
            let action64: Vec<f64> = action.iter().map(|&a| f64::from(a)).collect();
            let paid = twin.step(&action64).unwrap().reward;
            let velocity = [buffer.velocities[0] as f64, buffer.velocities[1] as f64];
            let penalty = 0.5 * (1.0 - robot.uprightness(&twin.state().qpos));
            let relabelled = buffer.base_rewards[0] as f64
                + goal_reward(&twin.spec().params, velocity)
                + penalty;
            assert!(
                (relabelled - paid).abs() < 1e-4,
                "{suite}: relabelled {relabelled}, paid {paid}"
            );
        }
    }

    #[test]
    fn relabelled_goals_cover_the_suite_and_reach_is_refused() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let GoalSpace::Velocity { low, high } = GoalSpace::of(Suite::CheetahVel).unwrap() else {
            panic!("cheetah-vel's goal is a velocity")
        };
        assert_eq!((low, high), (0.075, 3.0));
        let directions: Vec<f64> = (0..64)
            .map(
                |_| match GoalSpace::of(Suite::CheetahDir).unwrap().draw(&mut rng) {
                    TaskParams::Direction { dir } => dir,
                    other => panic!("{other:?}"),
                },
            )
            .collect();
        assert!(
            directions.iter().all(|d| d.abs() == 1.0)
                && directions.contains(&1.0)
                && directions.contains(&-1.0),
            "{directions:?}"
        );
        let Err(err) = Sac::new(SacConfig::new(Suite::Reach)) else {
            panic!("reach has no SAC expert")
        };
        assert!(
            matches!(err, ExpertError::InvalidSetting { .. })
                && err.to_string().contains("reach's expert is scripted"),
            "{err}"
        );
    }
}
