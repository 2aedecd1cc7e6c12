//! Helpers shared by the tests: a unique run per test, the check that a
//! dropped run left nothing behind, and a clean-up that runs pass or fail.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

use pd_protocol::RunId;

/// A run id unique to this test in this process, whose files are removed on
/// drop, pass or fail. Declare it before the node so the node is dropped first.
pub struct TestRun {
    pub id: RunId,
}

impl TestRun {
    pub fn new(tag: &str) -> Self {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let id = format!("t{}-{n}-{tag}", std::process::id());
        let id: String = id
            .chars()
            .take(pd_protocol::names::MAX_RUN_ID_LEN)
            .collect();
        Self {
            id: RunId::new(&id).unwrap(),
        }
    }

    /// Every file or folder of this run that iceoryx2 left.
    pub fn leftovers(&self) -> Vec<PathBuf> {
        pd_protocol::cleanup::run_files(&self.id)
    }

    /// Call once every node of the run is dropped: iceoryx2 removed all the
    /// run's files except its persistent node counter (see `pd_protocol::cleanup`),
    /// and `remove_run_files` removes that.
    pub fn assert_clean_after_drop(&self) {
        let left = self.leftovers();
        assert!(
            left.iter()
                .all(|p| p.to_string_lossy().ends_with(".global_mgmt")),
            "files besides the node counter survived the drop: {left:?}"
        );
        pd_protocol::cleanup::remove_run_files(&self.id).unwrap();
        assert_eq!(self.leftovers(), Vec::<PathBuf>::new());
    }
}

impl Drop for TestRun {
    fn drop(&mut self) {
        let _ = pd_protocol::cleanup::remove_run_files(&self.id);
    }
}
