//! The data-collection policies: the cheetah's default (SAC) expert runs at
//! the goal velocity and stays upright, the three qualities are ordered, and
//! the MPPI settings are checked; correlated planning noise makes smoother
//! MPPI actions (missing expert files: tests/missing_expert.rs; SAC
//! training: tests/sac.rs).

use pd_experts::{
    BehaviourPolicy, CheetahExpert, ExpertError, MppiConfig, MppiExpert, Quality, mppi_config,
};
use pd_sim::{Env, SimError, Suite};

fn episode_return(suite: Suite, task: usize, quality: Quality, steps: usize) -> (f64, f64) {
    let mut env = Env::new(suite, task).unwrap();
    let mut policy = BehaviourPolicy::new(&env, quality, 3).unwrap();
    let mut obs = env.reset(3);
    let (mut total, mut min_cos_pitch) = (0.0, 1.0f64);
    for _ in 0..steps {
        let step = env.step(&policy.act(&env, &obs).unwrap()).unwrap();
        total += step.reward;
        min_cos_pitch = min_cos_pitch.min(env.state().qpos[2].cos());
        obs = step.obs;
    }
    (total, min_cos_pitch)
}

#[test]
fn the_cheetah_expert_tracks_the_goal_velocity_upright_and_the_qualities_are_ordered() {
    // cheetah-vel task 7: goal 0.6. Random actions cost ~0.84 per step here.
    let steps = 60;
    let (expert, expert_pitch) = episode_return(Suite::CheetahVel, 7, Quality::Expert, steps);
    let (medium, _) = episode_return(Suite::CheetahVel, 7, Quality::Medium, steps);
    let (random, _) = episode_return(Suite::CheetahVel, 7, Quality::Random, steps);
    assert!(
        expert > -0.4 * steps as f64,
        "expert return {expert} over {steps} steps"
    );
    assert!(
        expert > medium && medium > random,
        "expert {expert} > medium {medium} > random {random}"
    );
    assert!(
        expert_pitch > 0.5,
        "the expert stays on its feet: min cos(pitch) {expert_pitch}"
    );
}

#[test]
fn reach_qualities_are_ordered() {
    let (expert, _) = episode_return(Suite::Reach, 6, Quality::Expert, 150);
    let (random, _) = episode_return(Suite::Reach, 6, Quality::Random, 150);
    assert!(expert > random, "expert {expert} > random {random}");
}

#[test]
fn bad_mppi_settings_and_qualities_are_refused() {
    let env = Env::new(Suite::CheetahVel, 0).unwrap();
    for (bad, field) in [
        (
            MppiConfig {
                horizon: 1,
                ..MppiConfig::default()
            },
            "MPPI horizon",
        ),
        (
            MppiConfig {
                noise_correlation: 1.0,
                ..MppiConfig::default()
            },
            "MPPI noise_correlation",
        ),
        (
            MppiConfig {
                noise_correlation: -0.1,
                ..MppiConfig::default()
            },
            "MPPI noise_correlation",
        ),
        (
            MppiConfig {
                temperature: f64::NAN,
                ..MppiConfig::default()
            },
            "MPPI temperature",
        ),
    ] {
        let err = MppiExpert::new(&env, bad, 0).unwrap_err();
        assert!(
            matches!(err, ExpertError::InvalidSetting { what, .. } if what == field),
            "{err:?}"
        );
    }
    let ant = Env::new(Suite::AntDir, 0).unwrap();
    let err = MppiExpert::new(&ant, MppiConfig::default(), 0).unwrap_err();
    assert!(
        matches!(
            err,
            ExpertError::Sim(SimError::PolicyNotForSuite { policy: "mppi", .. })
        ) && err.to_string().contains("runs only on the cheetah suites"),
        "{err}"
    );
    let err = "excellent".parse::<Quality>().unwrap_err();
    assert_eq!(
        err.to_string(),
        "unknown dataset quality 'excellent': expected expert, medium, random or replay"
    );
}

/// The mean over action dimensions of the lag-1 autocorrelation of the
/// expert's actions over `steps` steps of cheetah-vel task 7.
fn action_autocorrelation(noise_correlation: f64, steps: usize) -> f64 {
    let mut env = Env::new(Suite::CheetahVel, 7).unwrap();
    let mppi = MppiConfig {
        noise_correlation,
        ..mppi_config(Suite::CheetahVel)
    };
    let mut policy =
        BehaviourPolicy::with_cheetah_expert(&env, Quality::Expert, 3, &CheetahExpert::Mppi(mppi))
            .unwrap();
    let mut obs = env.reset(3);
    let mut actions = Vec::new();
    for _ in 0..steps {
        let action = policy.act(&env, &obs).unwrap();
        obs = env.step(&action).unwrap().obs;
        actions.push(action);
    }
    let dims = actions[0].len();
    let per_dim = (0..dims).map(|d| {
        let x: Vec<f64> = actions.iter().map(|a| a[d]).collect();
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let var: f64 = x.iter().map(|v| (v - mean).powi(2)).sum();
        x.windows(2)
            .map(|w| (w[0] - mean) * (w[1] - mean))
            .sum::<f64>()
            / var
    });
    per_dim.sum::<f64>() / dims as f64
}

#[test]
fn correlated_planning_noise_makes_smoother_actions() {
    let (white, smooth) = (
        action_autocorrelation(0.0, 80),
        action_autocorrelation(0.9, 80),
    );
    assert!(
        smooth > white + 0.2,
        "lag-1 autocorrelation: ρ 0.9 gives {smooth:.3}, white noise {white:.3}"
    );
}
