//! A termination request as a service sees it. SIGTERM goes to the whole
//! process, so this is a test binary of its own with a single test: no other
//! test's node may see the signal or take it off iceoryx2's flag.

mod common;

use std::time::Duration;

use common::TestRun;
use pd_protocol::{ProtocolError, create_node};

/// A SIGTERM that comes right after the node exists, before the process has
/// waited on it, is caught and not fatal (had iceoryx2's handler not been
/// installed yet, the signal's default action would end this test process),
/// and every later wait reports it, not only the first.
#[test]
fn a_termination_before_the_first_wait_is_seen_by_every_wait() {
    let run = TestRun::new("sigterm");
    let node = create_node(&run.id, "terminated").unwrap();
    // SAFETY: raise(3) delivers the signal to this thread before it returns.
    assert_eq!(unsafe { libc::raise(libc::SIGTERM) }, 0);
    for _ in 0..3 {
        assert!(matches!(
            node.wait(Duration::from_millis(1)),
            Err(ProtocolError::Interrupted)
        ));
    }
    drop(node);
    run.assert_clean_after_drop();
}
