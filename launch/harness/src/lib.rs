//! The research harness behind `pd eval`, `pd experiment` and `pd report`:
//! the services' library code run in one process, a policy's scores on a
//! suite's test tasks, the paper's experiments and their report. The `pd`
//! commands parse arguments, print progress and call these.
//!
//! - [`in_process`]: the env, policy and prompt services' library code in
//!   one process ([`run_local`]).
//! - [`evaluate`]: a policy backend's returns and normalised scores on test tasks (`pd eval`).
//! - [`experiment`]: the paper's experiments as resumable grids of cells (`pd experiment`).
//! - [`report`]: their tables beside the paper's, the claims that held, the plots (`pd report`).
//! - [`template`]: the report's prose, Markdown templates with named placeholders.
//! - [`error`]: [`HarnessError`]: the error of the crate each came from, and the cell or file it stopped at.

pub mod error;
pub mod evaluate;
pub mod experiment;
pub mod in_process;
pub mod report;
pub mod template;

pub use error::{HarnessError, MissingCheckpoint};
pub use evaluate::{EvalConfig, EvalReport, TaskResult, evaluate};
pub use in_process::{LocalPolicy, run_local, same_returns};
