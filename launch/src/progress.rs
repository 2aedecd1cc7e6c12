//! The one progress bar style of the `pd` commands.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` `unit`s named `prefix`, with elapsed time, ETA and a message.
pub fn progress_bar(len: u64, unit: &str, prefix: String) -> ProgressBar {
    let template = format!(
        "{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit}, {{elapsed}} elapsed, ETA {{eta}} {{msg}}"
    );
    let bar = ProgressBar::new(len).with_style(
        ProgressStyle::with_template(&template)
            .expect("a valid progress template")
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix);
    bar
}
