//! Progress bars for long work (hidden when stderr is not a terminal, e.g. in tests and CI logs).

use indicatif::{ProgressBar, ProgressStyle};

pub fn bar(total: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})").expect("static template").progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}
