//! Gymnasium `Box` spaces: the bounds of observations and actions, shared
//! by the suite table and the environments that define their own.

use serde::Serialize;

/// The per-dimension bounds of a Gymnasium `Box` space; an unbounded side
/// is infinite (JSON: the strings `"-inf"` and `"inf"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BoxBounds {
    #[serde(serialize_with = "bounds_as_json")]
    pub low: &'static [f64],
    #[serde(serialize_with = "bounds_as_json")]
    pub high: &'static [f64],
}

/// Numbers, with the infinities as `"inf"` and `"-inf"`, which JSON has no
/// number for (Python's `float()` and numpy read both forms).
fn bounds_as_json<S: serde::Serializer>(bounds: &&[f64], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeSeq;
    let mut seq = s.serialize_seq(Some(bounds.len()))?;
    for &b in bounds.iter() {
        match b {
            f64::INFINITY => seq.serialize_element("inf")?,
            f64::NEG_INFINITY => seq.serialize_element("-inf")?,
            _ => seq.serialize_element(&b)?,
        }
    }
    seq.end()
}

/// Gymnasium's HalfCheetah and Ant observation spaces are unbounded.
pub(crate) const UNBOUNDED: BoxBounds = BoxBounds {
    low: &[f64::NEG_INFINITY; 27],
    high: &[f64::INFINITY; 27],
};

/// The first `dim` dimensions of `bounds`.
pub(crate) const fn first(bounds: BoxBounds, dim: usize) -> BoxBounds {
    BoxBounds {
        low: bounds.low.split_at(dim).0,
        high: bounds.high.split_at(dim).0,
    }
}

/// Every actuator of the three robots takes controls in [−1, 1].
pub(crate) const UNIT_ACTIONS: BoxBounds = BoxBounds {
    low: &[-1.0; 8],
    high: &[1.0; 8],
};
