//! Progress bars for long work: count, rate and ETA on stderr.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `len` items labelled `what` (hidden when stderr is not a terminal
/// and `quiet` is set).
pub fn bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    let style =
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
    pb.set_style(style);
    pb.set_message(what.to_string());
    pb
}
