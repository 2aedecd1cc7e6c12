//! Log lines on a stderr that several processes share.

use std::io::Write;

/// Writes `line` and its newline to stderr in one `write(2)`.
///
/// The launcher and its children share one stderr. `eprintln!` writes each
/// formatted piece and the newline apart, so another process's line can land
/// inside one of ours, and whoever reads the log line by line (a user's grep,
/// the launcher's tests) then finds neither. A pipe keeps a write of up to
/// `PIPE_BUF` (4096) bytes whole.
///
/// When nobody reads stderr any more (`pd launch … 2>&1 | head`, a closed
/// terminal) the process stops as on Ctrl-C: it raises SIGTERM, which its
/// wait loop sees, so it ends the run and removes its files instead of
/// running on unheard or dying half-way.
pub fn log_line(line: &str) {
    if let Err(e) = std::io::stderr().write_all(format!("{line}\n").as_bytes())
        && e.kind() == std::io::ErrorKind::BrokenPipe
    {
        // SAFETY: raise only sends a signal to this process.
        unsafe { libc::raise(libc::SIGTERM) };
    }
}
