//! Progress of a long stage, readable on a terminal and in a log alike: on a terminal, indicatif's
//! bar; when standard error is not a terminal (a log file, CI, `nohup`), one plain line each time
//! the stage passes another `LOG_EVERY_PERCENT` percent, with the position, the rate, the ETA and
//! the stage's message (e.g. the loss).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};
use std::io::{IsTerminal, Write};
use std::sync::Mutex;

/// A log line is written each time the progress passes a multiple of this.
pub const LOG_EVERY_PERCENT: u32 = 5;

/// A bar over `len` units named `unit` (e.g. "steps"), printed as `name`; `label` names the bar's
/// message (e.g. "loss", or "" for none).
pub fn bar(len: u64, name: &str, unit: &str, label: &str) -> ProgressBar {
    let label = if label.is_empty() { String::new() } else { format!("  {label} {{msg}}") };
    if std::io::stderr().is_terminal() {
        let bar = ProgressBar::new(len);
        bar.set_style(style(&format!("{name} {{bar:40}} {{pos}}/{{len}} {unit}  {{per_sec}}  eta {{eta}}{label}")));
        return bar;
    }
    // The precise percentage leads the line: `LogLines` reads it to decide which draws to keep
    // (and writes it whole-numbered, rounded down, so 99.6% is not shown as 100%).
    let bar = ProgressBar::with_draw_target(
        Some(len),
        ProgressDrawTarget::term_like_with_hz(Box::new(LogLines::default()), 10),
    );
    bar.set_style(style(&format!(
        "{{percent_precise}}% {name} {{pos}}/{{len}} {unit}  {{per_sec}}  elapsed {{elapsed}}  eta {{eta}}{label}"
    )));
    bar
}

fn style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template).expect("a valid progress template")
}

/// A "terminal" that writes a drawn bar to standard error as a line of its own only when its
/// leading percentage has reached the next multiple of `LOG_EVERY_PERCENT` (or 100).
#[derive(Debug, Default)]
struct LogLines {
    state: Mutex<LogState>,
}

#[derive(Debug, Default)]
struct LogState {
    /// What the current draw has written so far.
    pending: String,
    /// The last percentage bucket written, if any.
    last_bucket: Option<u32>,
}

impl LogState {
    /// Ends a draw: the line, if its percentage starts a new bucket (100 only when done).
    fn finish_draw(&mut self) -> Option<String> {
        let line = std::mem::take(&mut self.pending).trim().to_string();
        let (head, rest) = line.split_once('%')?;
        let percent = head.trim().parse::<f64>().ok()?.floor() as u32;
        let bucket = percent / LOG_EVERY_PERCENT * LOG_EVERY_PERCENT;
        if self.last_bucket.is_some_and(|b| b >= bucket) {
            return None;
        }
        self.last_bucket = Some(bucket);
        Some(format!("{percent:>3}%{rest}"))
    }
}

impl TermLike for LogLines {
    fn width(&self) -> u16 {
        // Wide enough that indicatif never wraps a line.
        400
    }
    fn move_cursor_up(&self, _n: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _n: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _n: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _n: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.write_str(s)
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        self.state.lock().expect("progress state").pending.push_str(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        let line = self.state.lock().expect("progress state").finish_draw();
        match line {
            Some(line) => writeln!(std::io::stderr(), "{line}"),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn draw(state: &mut LogState, text: &str) -> Option<String> {
        state.pending.push('\r');
        state.pending.push_str(text);
        state.pending.push_str("    ");
        state.finish_draw()
    }

    #[test]
    fn a_line_per_bucket_and_the_last_one() {
        let mut s = LogState::default();
        assert_eq!(draw(&mut s, "0.000% bc 0/100 steps").as_deref(), Some("  0% bc 0/100 steps"));
        assert_eq!(draw(&mut s, "3.000% bc 3/100 steps"), None);
        assert_eq!(draw(&mut s, "5.000% bc 5/100 steps").as_deref(), Some("  5% bc 5/100 steps"));
        assert_eq!(draw(&mut s, "9.000% bc 9/100 steps"), None);
        assert_eq!(draw(&mut s, "27.000% bc 27/100 steps").as_deref(), Some(" 27% bc 27/100 steps"));
        assert_eq!(draw(&mut s, "99.600% bc 996/1000 steps").as_deref(), Some(" 99% bc 996/1000 steps"));
        assert_eq!(draw(&mut s, "100.000% bc 1000/1000 steps").as_deref(), Some("100% bc 1000/1000 steps"));
        assert_eq!(draw(&mut s, "100.000% bc 1000/1000 steps"), None, "a finished bar is written once");
        assert_eq!(draw(&mut s, "no percentage"), None);
    }

    #[test]
    fn a_resumed_stage_starts_at_its_own_bucket() {
        let mut s = LogState::default();
        assert_eq!(draw(&mut s, "42.000% bc 42/100").as_deref(), Some(" 42% bc 42/100"));
        assert_eq!(draw(&mut s, "44.000% bc 44/100"), None);
        assert_eq!(draw(&mut s, "45.000% bc 45/100").as_deref(), Some(" 45% bc 45/100"));
    }
}
