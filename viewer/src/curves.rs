//! Training curves: JSON lines on a pipe (`pd train`, `pd tune`) logged as
//! Rerun series, so the training commands need no rerun of their own.
//!
//! Each line is `{"step": N, "values": {"NAME": VALUE, …}}`; every NAME
//! becomes the series `train/NAME` on the `train_step` timeline. A line
//! that is not such an object is refused with its number.

use std::io::BufRead;

use rerun::{RecordingStream, Scalars};
use serde::Deserialize;

use crate::{Result, ViewerError};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CurvePoint {
    step: i64,
    values: std::collections::BTreeMap<String, f64>,
}

/// Logs every line of `lines` to `stream` until the end of the input;
/// returns how many points were logged.
pub fn record_curves(stream: &RecordingStream, lines: impl BufRead) -> Result<u64> {
    let mut points = 0;
    for (number, line) in lines.lines().enumerate() {
        let line = line.map_err(|source| ViewerError::File {
            path: "<stdin>".into(),
            action: "reading the curves",
            source,
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let point: CurvePoint =
            serde_json::from_str(&line).map_err(|e| ViewerError::CurveLine {
                line: number + 1,
                text: line.clone(),
                detail: e.to_string(),
            })?;
        stream.set_time_sequence("train_step", point.step);
        for (name, value) in &point.values {
            stream.log(format!("train/{name}"), &Scalars::new([*value]))?;
        }
        points += 1;
    }
    Ok(points)
}
