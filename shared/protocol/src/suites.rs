//! The suites' wire ids: the `u32` a message carries for its suite. They are
//! fixed here, by name, so that reordering a suite list anywhere else cannot
//! change what a running peer reads.

use crate::error::{ProtocolError, Result};

/// The suite names (pd-sim's `Suite::name`) in wire-id order: the id is the
/// position. Append only: a removed or moved name changes old recordings.
pub const SUITE_WIRE_NAMES: [&str; 5] = [
    "cheetah-dir",
    "cheetah-vel",
    "ant-dir",
    "ant-dir-ood",
    "reach",
];

/// The wire id of the suite called `name`.
pub fn suite_wire_id(name: &str) -> Result<u32> {
    SUITE_WIRE_NAMES
        .iter()
        .position(|&known| known == name)
        .map(|id| id as u32)
        .ok_or_else(|| ProtocolError::UnknownSuite {
            name: name.to_string(),
            known: SUITE_WIRE_NAMES.join(", "),
        })
}

/// The name of the suite a message's wire id stands for, if any.
pub fn suite_wire_name(id: u32) -> Option<&'static str> {
    SUITE_WIRE_NAMES.get(id as usize).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_and_unknown_names_are_refused() {
        for (id, name) in SUITE_WIRE_NAMES.iter().enumerate() {
            assert_eq!(suite_wire_id(name), Ok(id as u32));
            assert_eq!(suite_wire_name(id as u32), Some(*name));
        }
        assert_eq!(suite_wire_name(5), None);
        let err = suite_wire_id("hopper").unwrap_err();
        assert_eq!(
            err.to_string(),
            "suite 'hopper' has no wire id: expected one of cheetah-dir, cheetah-vel, ant-dir, \
             ant-dir-ood, reach"
        );
    }
}
