//! Progress of a long command on standard error, one type for every command.
//!
//! On a terminal it is a bar that redraws in place. On anything else (a log file, a pipe,
//! CI) redrawing would pile up as one endless line of carriage returns, so it prints a
//! plain line instead, about every [`LINE_STEP_PERCENT`] % of the work or every
//! [`LINE_INTERVAL`], whichever comes first, and one at the end.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A line is printed each time the work passes another multiple of this share.
pub const LINE_STEP_PERCENT: u64 = 10;
/// ... or when this long has passed since the last line, with some work done since.
pub const LINE_INTERVAL: Duration = Duration::from_secs(10);

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// Nothing at all.
    Hidden,
    /// A redrawn bar: for a terminal.
    Bar,
    /// Plain lines at 10 % steps or every 10 s: for a log.
    Lines,
}

impl Style {
    /// A bar when standard error is a terminal, else lines; nothing when `quiet`.
    pub fn for_stderr(quiet: bool) -> Style {
        if quiet {
            Style::Hidden
        } else if std::io::stderr().is_terminal() {
            Style::Bar
        } else {
            Style::Lines
        }
    }
}

/// The progress of one piece of work of `total` units. Shareable between threads: every
/// method takes `&self`.
pub struct Reporter {
    mode: Mode,
}

enum Mode {
    Hidden,
    Bar(indicatif::ProgressBar),
    Lines(Mutex<Lines>),
}

struct Lines {
    label: String,
    unit: String,
    total: u64,
    position: u64,
    message: String,
    start: Instant,
    last_line: Instant,
    /// The 10 % step of the last line.
    last_step: u64,
    /// The position of the last line.
    printed: Option<u64>,
}

impl Lines {
    fn new(label: &str, unit: &str, total: u64) -> Lines {
        let now = Instant::now();
        Lines {
            label: label.into(),
            unit: unit.into(),
            total,
            position: 0,
            message: String::new(),
            start: now,
            last_line: now,
            last_step: 0,
            printed: None,
        }
    }

    /// The share done, 0–100 %; 100 % of nothing.
    fn percent(&self) -> u64 {
        (self.position.min(self.total) * 100)
            .checked_div(self.total)
            .unwrap_or(100)
    }

    fn step(&self) -> u64 {
        self.percent() / LINE_STEP_PERCENT
    }

    /// The line for the current state.
    fn line(&self) -> String {
        let percent = self.percent();
        let mut line = format!(
            "{} {}/{} {} ({percent} %, {:.0} s)",
            self.label,
            self.position,
            self.total,
            self.unit,
            self.start.elapsed().as_secs_f64()
        );
        if !self.message.is_empty() {
            line.push_str("  ");
            line.push_str(&self.message);
        }
        line
    }

    fn print(&mut self) {
        let line = self.line();
        // A failed write to standard error is nothing the work could act on.
        let _ = writeln!(std::io::stderr().lock(), "{line}");
        self.last_line = Instant::now();
        self.last_step = self.step();
        self.printed = Some(self.position);
    }

    /// Prints when the work has passed another 10 % step, or after the interval.
    fn maybe_print(&mut self) {
        if self.printed == Some(self.position) {
            return;
        }
        if self.step() > self.last_step || self.last_line.elapsed() >= LINE_INTERVAL {
            self.print();
        }
    }
}

impl Reporter {
    /// Progress of `label` (what is being done, e.g. "merged") over `total` `unit`s,
    /// shown in `style`.
    pub fn new(style: Style, label: &str, total: u64, unit: &str) -> Reporter {
        let mode = match style {
            Style::Hidden => Mode::Hidden,
            Style::Bar => {
                let bar = indicatif::ProgressBar::new(total);
                let template = format!(
                    "{{prefix}} {{bar:40}} {{pos}}/{{len}} {}  {{elapsed}} (eta {{eta}})  {{msg}}",
                    unit.replace('{', "{{").replace('}', "}}")
                );
                if let Ok(s) = indicatif::ProgressStyle::with_template(&template) {
                    bar.set_style(s);
                }
                bar.set_prefix(label.to_string());
                Mode::Bar(bar)
            }
            Style::Lines => Mode::Lines(Mutex::new(Lines::new(label, unit, total))),
        };
        Reporter { mode }
    }

    /// Progress shown as standard error suits ([`Style::for_stderr`]).
    pub fn stderr(label: &str, total: u64, unit: &str) -> Reporter {
        Reporter::new(Style::for_stderr(false), label, total, unit)
    }

    /// Progress shown nowhere.
    pub fn hidden() -> Reporter {
        Reporter::new(Style::Hidden, "", 0, "")
    }

    fn with_lines(&self, f: impl FnOnce(&mut Lines)) {
        if let Mode::Lines(lines) = &self.mode {
            let mut l = lines.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            f(&mut l);
        }
    }

    /// `position` of the total units are done.
    pub fn set_position(&self, position: u64) {
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.set_position(position),
            Mode::Lines(_) => self.with_lines(|l| {
                l.position = position;
                l.maybe_print();
            }),
        }
    }

    /// `n` more units are done.
    pub fn inc(&self, n: u64) {
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.inc(n),
            Mode::Lines(_) => self.with_lines(|l| {
                l.position += n;
                l.maybe_print();
            }),
        }
    }

    /// A note shown after the count (rates, state); in lines, it goes with the next one.
    pub fn set_message(&self, message: impl Into<String>) {
        let message = message.into();
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.set_message(message),
            Mode::Lines(_) => self.with_lines(|l| l.message = message),
        }
    }

    /// The work is over: the bar stays drawn; in lines, the last state is printed unless
    /// the last line already showed it.
    pub fn finish(&self) {
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.finish(),
            Mode::Lines(_) => self.with_lines(|l| {
                if l.printed != Some(l.position) {
                    l.print();
                }
            }),
        }
    }

    /// The work is over: the bar is erased; in lines, as [`Reporter::finish`].
    pub fn finish_and_clear(&self) {
        match &self.mode {
            Mode::Bar(bar) => bar.finish_and_clear(),
            _ => self.finish(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lines(total: u64) -> Lines {
        Lines::new("merged", "images", total)
    }

    #[test]
    fn lines_come_at_ten_percent_steps() {
        let mut l = lines(169);
        let mut printed = 0;
        for p in 1..=169 {
            l.position = p;
            let before = l.printed;
            l.maybe_print();
            if l.printed != before {
                printed += 1;
            }
        }
        assert_eq!(printed, 10, "one line per 10 % step");
        assert_eq!(l.printed, Some(169));
        assert!(
            l.line().starts_with("merged 169/169 images (100 %"),
            "{}",
            l.line()
        );
    }

    #[test]
    fn a_slow_step_still_prints_after_the_interval() {
        let mut l = lines(1000);
        l.position = 1;
        l.last_line = Instant::now() - LINE_INTERVAL;
        l.maybe_print();
        assert_eq!(l.printed, Some(1));
        l.maybe_print();
        l.position = 2;
        l.maybe_print();
        assert_eq!(l.printed, Some(1), "not again before the interval");
    }
}
