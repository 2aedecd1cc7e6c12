//! Latency statistics: nearest-rank percentiles per hop, in the hops' order.

use std::collections::BTreeMap;

use pd_launch::LatencyProfile;
use pd_protocol::Hop;

#[test]
fn percentiles_are_nearest_rank_in_microseconds() {
    let samples = BTreeMap::from([
        (Hop::Actions as u8, (1..=100).map(|i| i * 1000).collect::<Vec<u64>>()),
        (Hop::Observations as u8, vec![5000]),
    ]);
    let profile = LatencyProfile::new("block".into(), 32, &samples);
    let hops: Vec<&str> = profile.hops.iter().map(|h| h.hop).collect();
    assert_eq!(hops, vec![Hop::Observations.name(), Hop::Actions.name()]);
    let actions = &profile.hops[1];
    assert_eq!((actions.count, actions.p50_us, actions.p90_us, actions.p99_us, actions.max_us), (100, 50.0, 90.0, 99.0, 100.0));
    assert_eq!(profile.hops[0].p99_us, 5.0);
    assert!(profile.table().contains("policy→env transport"));
}
