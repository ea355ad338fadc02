//! Progress bars for long work (hidden when stderr is not a terminal, e.g. in tests and CI logs),
//! and, where a bar is hidden, plain progress lines now and then, so that a run of hours in the
//! background still says in its log how far it is.

use indicatif::{HumanDuration, ProgressBar, ProgressState, ProgressStyle};
use std::time::{Duration, Instant};

pub fn bar(total: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("static template")
            .with_key("eta", |s: &ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{:#}", HumanDuration(time_to_go(s.elapsed(), s.pos(), s.len().unwrap_or(0))));
            })
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// The mean time of the work done so far, times the work left. indicatif's own estimate weighs
/// the last few increments, and work that finishes in batches (an evaluation's trials, stepped
/// together) makes them bursts: after two batches of 8 antmaze trials in 22 minutes it said 3
/// days, where that pace leaves 6.5 hours.
pub fn time_to_go(elapsed: Duration, done: u64, total: u64) -> Duration {
    elapsed.mul_f64(total.saturating_sub(done) as f64 / done.max(1) as f64)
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
    fn the_time_to_go_is_the_mean_time_so_far_times_what_is_left() {
        // Two batches of 8 in 22 minutes: 284 trials left at 82.5 s each.
        assert_eq!(time_to_go(Duration::from_secs(22 * 60), 16, 300), Duration::from_secs_f64(284.0 * 82.5));
        assert_eq!(time_to_go(Duration::from_secs(60), 300, 300), Duration::ZERO);
        // Nothing done yet gives a number, not a panic.
        assert_eq!(time_to_go(Duration::from_secs(60), 0, 300), Duration::from_secs(300 * 60));
    }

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
