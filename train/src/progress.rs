//! Progress for long training runs: a log that goes to the terminal and to the run's log
//! file, and progress bars.

use std::io::Write as _;

use indicatif::{ProgressBar, ProgressStyle};

/// A line-by-line log: stderr and the run's log file.
pub(crate) struct Log {
    pub(crate) file: std::fs::File,
}

impl Log {
    pub(crate) fn say(&mut self, s: &str) {
        eprintln!("{s}");
        let _ = writeln!(self.file, "{s}");
    }
}

/// A progress bar of `len` steps of `what`.
pub(crate) fn bar(len: usize, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len as u64);
    if let Ok(st) = ProgressStyle::with_template(&format!(
        "{{prefix:>10}} [{{bar:40}}] {{pos}}/{{len}} {what} {{elapsed}} (eta {{eta}}) {{msg}}"
    )) {
        b.set_style(st.progress_chars("=> "));
    }
    b
}
