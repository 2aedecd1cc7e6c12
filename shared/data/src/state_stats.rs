//! One state mean and standard deviation per suite (Prompt-DT normalises
//! every state it sees, in training and at evaluation, by the statistics of
//! the training data). They travel with the model checkpoints, hence serde.

use pd_sim::Suite;
use serde::{Deserialize, Serialize};

use crate::{DataError, Dataset};

/// The smallest standard deviation a state dimension gets. Some dimensions
/// never move in the data — reach zeroes its goal slots and pads the object
/// quaternion, for instance — and their true std of 0 would divide by zero;
/// with the floor, such a dimension normalises to (x − mean)·1e6, i.e. 0
/// for the constant value it always has.
pub const STD_FLOOR: f32 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateStats {
    pub suite: Suite,
    /// `[obs_dim]`
    pub mean: Vec<f32>,
    /// `[obs_dim]`, population std over every step, at least [`STD_FLOOR`].
    pub std: Vec<f32>,
}

impl StateStats {
    /// The statistics of every observation of every dataset; all must be of
    /// one suite, and together hold at least one step.
    pub fn from_datasets(datasets: &[&Dataset]) -> Result<StateStats, DataError> {
        let suite = datasets.first().ok_or(DataError::NoStates)?.suite();
        if let Some(other) = datasets.iter().find(|d| d.suite() != suite) {
            return Err(DataError::MixedSuites {
                what: "state statistics",
                expected: suite,
                found: other.suite(),
            });
        }
        let obs_dim = suite.info().obs_dim;
        let steps: usize = datasets.iter().map(|d| d.num_steps()).sum();
        if steps == 0 {
            return Err(DataError::NoStates);
        }
        let rows = || {
            datasets
                .iter()
                .flat_map(|d| d.observations().chunks_exact(obs_dim))
        };
        // Two passes in f64: a million steps of f32 sums would lose digits.
        let mut mean = vec![0.0f64; obs_dim];
        for row in rows() {
            mean.iter_mut()
                .zip(row)
                .for_each(|(m, &x)| *m += f64::from(x));
        }
        mean.iter_mut().for_each(|m| *m /= steps as f64);
        let mut variance = vec![0.0f64; obs_dim];
        for row in rows() {
            variance
                .iter_mut()
                .zip(row)
                .zip(&mean)
                .for_each(|((v, &x), m)| *v += (f64::from(x) - m).powi(2));
        }
        Ok(StateStats {
            suite,
            mean: mean.iter().map(|&m| m as f32).collect(),
            std: variance
                .iter()
                .map(|&v| ((v / steps as f64).sqrt() as f32).max(STD_FLOOR))
                .collect(),
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.suite.info().obs_dim
    }

    /// (state − mean) / std.
    pub fn normalise(&self, state: &[f32]) -> Result<Vec<f32>, DataError> {
        let mut normalised = vec![0.0; state.len()];
        self.normalise_into(state, &mut normalised)?;
        Ok(normalised)
    }

    /// (state − mean) / std into `out`, without allocating.
    pub fn normalise_into(&self, state: &[f32], out: &mut [f32]) -> Result<(), DataError> {
        self.check_width("state", state.len())?;
        self.check_width("output", out.len())?;
        self.check_widths()?;
        self.apply(state, out);
        Ok(())
    }

    /// Statistics read from a checkpoint may be of any width: checks that
    /// the mean and std are as wide as the suite's observations.
    pub(crate) fn check_widths(&self) -> Result<(), DataError> {
        self.check_width("statistics mean", self.mean.len())?;
        self.check_width("statistics std", self.std.len())
    }

    pub(crate) fn check_width(&self, what: &'static str, found: usize) -> Result<(), DataError> {
        let expected = self.obs_dim();
        if found == expected {
            Ok(())
        } else {
            Err(DataError::StateWidth {
                what,
                suite: self.suite,
                found,
                expected,
            })
        }
    }

    /// The normalisation itself; callers have checked both widths.
    pub(crate) fn apply(&self, state: &[f32], out: &mut [f32]) {
        for (((o, &x), &m), &s) in out.iter_mut().zip(state).zip(&self.mean).zip(&self.std) {
            *o = (x - m) / s;
        }
    }
}
