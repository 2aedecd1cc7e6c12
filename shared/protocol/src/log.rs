//! Log lines on a stderr that several processes share.

use std::io::Write;

/// Writes `line` and its newline to stderr in one `write(2)`.
///
/// The launcher and its children share one stderr. `eprintln!` writes each
/// formatted piece and the newline apart, so another process's line can land
/// inside one of ours, and whoever reads the log line by line (a user's grep,
/// the launcher's tests) then finds neither. A pipe keeps a write of up to
/// `PIPE_BUF` (4096) bytes whole.
pub fn log_line(line: &str) {
    let _ = std::io::stderr().write_all(format!("{line}\n").as_bytes());
}
