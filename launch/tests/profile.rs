//! Latency statistics: nearest-rank percentiles per hop, in the hops' order.

use std::collections::BTreeMap;

use pd_launch::{CpuTimes, LatencyProfile};
use pd_protocol::Hop;

#[test]
fn percentiles_are_nearest_rank_in_microseconds() {
    let samples = BTreeMap::from([
        (
            Hop::Actions as u8,
            (1..=100).map(|i| i * 1000).collect::<Vec<u64>>(),
        ),
        (Hop::Observations as u8, vec![5000]),
    ]);
    let profile = LatencyProfile::new("block".into(), 32, Some(0.25), &samples);
    let hops: Vec<&str> = profile.hops.iter().map(|h| h.hop).collect();
    assert_eq!(hops, vec![Hop::Observations.name(), Hop::Actions.name()]);
    let actions = &profile.hops[1];
    assert_eq!(
        (
            actions.count,
            actions.p50_us,
            actions.p90_us,
            actions.p99_us,
            actions.max_us
        ),
        (100, 50.0, 90.0, 99.0, 100.0)
    );
    assert_eq!(profile.hops[0].p99_us, 5.0);
    assert!(profile.table().contains("policy→env transport"));
    assert!(
        profile
            .table()
            .contains("stolen by the hypervisor during the run: 25.0 %")
    );
}

#[test]
fn steal_share_comes_from_the_cpu_line_of_proc_stat() {
    let before =
        CpuTimes::parse("cpu  100 0 50 800 10 0 0 40 0 0\ncpu0 50 0 25 400 5 0 0 20 0 0\n")
            .expect("a cpu line");
    let after = CpuTimes::parse("cpu  160 0 60 900 10 0 0 70 5 0\n").expect("a cpu line");
    assert_eq!((before.total, before.steal), (1000, 40));
    // 200 ticks passed, 30 of them stolen.
    assert_eq!(before.steal_share(after), Some(0.15));
    assert_eq!(after.steal_share(after), None);
    assert_eq!(CpuTimes::parse("intr 1 2 3\n"), None);
}
