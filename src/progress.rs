//! Progress bars for long work (hidden when stderr is not a terminal, e.g. in tests and CI logs),
//! and, where a bar is hidden, plain progress lines now and then, so that a run of hours in the
//! background still says in its log how far it is.

use indicatif::{ProgressBar, ProgressStyle};
use std::time::{Duration, Instant};

pub fn bar(total: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})").expect("static template").progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// How often a hidden bar's line goes into a log.
pub const LOG_EVERY: Duration = Duration::from_secs(300);

/// A bar's stand-in in a log: a line at most once per `every`, and only while the bar is hidden
/// (on a terminal the bar says it).
pub struct LogLines {
    every: Duration,
    last: Option<Instant>,
}

impl LogLines {
    pub fn every(every: Duration) -> Self {
        LogLines { every, last: None }
    }

    /// Print `line()` if `pb` is hidden and the last line is `every` old (the first at once);
    /// `line` is not called otherwise.
    pub fn tick(&mut self, pb: &ProgressBar, line: impl FnOnce() -> String) {
        if !pb.is_hidden() || self.last.is_some_and(|t| t.elapsed() < self.every) {
            return;
        }
        self.last = Some(Instant::now());
        eprintln!("{}", line());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_go_out_only_for_a_hidden_bar_and_no_more_often_than_asked() {
        let hidden = ProgressBar::hidden();
        let mut lines = LogLines::every(Duration::from_secs(3600));
        let mut said = 0;
        for _ in 0..3 {
            lines.tick(&hidden, || {
                said += 1;
                String::new()
            });
        }
        assert_eq!(said, 1, "the first at once, then none within the hour");
        let mut often = LogLines::every(Duration::ZERO);
        for _ in 0..3 {
            often.tick(&hidden, || {
                said += 1;
                String::new()
            });
        }
        assert_eq!(said, 4);
        let shown = ProgressBar::with_draw_target(Some(10), indicatif::ProgressDrawTarget::term_like(Box::new(NoTerm)));
        assert!(!shown.is_hidden());
        often.tick(&shown, || panic!("a visible bar says it itself"));
    }

    /// A terminal that draws nowhere: a bar drawn to it is not hidden.
    #[derive(Debug)]
    struct NoTerm;
    impl indicatif::TermLike for NoTerm {
        fn width(&self) -> u16 {
            80
        }
        fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
            Ok(())
        }
        fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
            Ok(())
        }
        fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
            Ok(())
        }
        fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
            Ok(())
        }
        fn write_line(&self, _: &str) -> std::io::Result<()> {
            Ok(())
        }
        fn write_str(&self, _: &str) -> std::io::Result<()> {
            Ok(())
        }
        fn clear_line(&self) -> std::io::Result<()> {
            Ok(())
        }
        fn flush(&self) -> std::io::Result<()> {
            Ok(())
        }
    }
}
