//! Progress of long commands: a progress bar on a terminal; plain lines every few seconds
//! (step, rate, ETA and the message) when stderr is a file or a pipe (`nohup`, CI logs), where
//! a bar would print nothing until the end.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Seconds between plain progress lines.
pub const PLAIN_EVERY: Duration = Duration::from_secs(5);

struct Plain {
    what: String,
    len: u64,
    pos: u64,
    /// The position of the first update (a resumed run starts past 0).
    first: Option<u64>,
    /// Seconds left, when the caller knows them (a time budget).
    eta: Option<f64>,
    msg: String,
    start: Instant,
    last: Option<Instant>,
    every: Duration,
    sink: Box<dyn Write + Send>,
}

impl Plain {
    fn line(&mut self, force: bool) {
        let now = Instant::now();
        if !force && self.last.is_some_and(|l| now - l < self.every) {
            return;
        }
        self.last = Some(now);
        let secs = (now - self.start).as_secs_f64();
        let done = self.pos - self.first.unwrap_or(0).min(self.pos);
        let rate = done as f64 / secs.max(1e-9);
        let eta = match self.eta {
            Some(e) => format!(", eta {e:.0} s"),
            None if rate > 0.0 && self.len > self.pos => {
                format!(", eta {:.0} s", (self.len - self.pos) as f64 / rate)
            }
            None => String::new(),
        };
        let len = if self.len > 0 {
            format!("/{}", self.len)
        } else {
            String::new()
        };
        let msg = if self.msg.is_empty() {
            String::new()
        } else {
            format!(" {}", self.msg)
        };
        let _ = writeln!(
            self.sink,
            "[{secs:>7.1}s] {}: {}{len} ({rate:.2}/s{eta}){msg}",
            self.what, self.pos
        );
        let _ = self.sink.flush();
    }
}

/// A progress report: a bar on a terminal, plain lines elsewhere, nothing when quiet.
pub struct Progress {
    bar: indicatif::ProgressBar,
    plain: Option<Mutex<Plain>>,
}

impl Progress {
    /// The report for `total` units of `what` (a bar on a terminal, plain lines otherwise).
    pub fn new(total: usize, what: &str, quiet: bool) -> Self {
        if quiet {
            return Self {
                bar: indicatif::ProgressBar::hidden(),
                plain: None,
            };
        }
        if std::io::stderr().is_terminal() {
            let pb = indicatif::ProgressBar::new(total as u64);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{msg:>12} [{bar:40}] {pos}/{len} {per_sec} eta {eta}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            pb.set_message(what.to_string());
            return Self {
                bar: pb,
                plain: None,
            };
        }
        Self::plain(total, what, PLAIN_EVERY, Box::new(std::io::stderr()))
    }

    /// Plain lines at most every `every` into `sink`.
    pub fn plain(total: usize, what: &str, every: Duration, sink: Box<dyn Write + Send>) -> Self {
        Self {
            bar: indicatif::ProgressBar::hidden(),
            plain: Some(Mutex::new(Plain {
                what: what.to_string(),
                len: total as u64,
                pos: 0,
                first: None,
                eta: None,
                msg: String::new(),
                start: Instant::now(),
                last: None,
                every,
                sink,
            })),
        }
    }

    fn with(&self, f: impl FnOnce(&mut Plain)) {
        if let Some(p) = &self.plain {
            if let Ok(mut p) = p.lock() {
                f(&mut p);
            }
        }
    }

    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.with(|p| {
            p.first.get_or_insert(pos);
            p.pos = pos;
            p.line(false)
        });
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.with(|p| {
            p.pos += n;
            p.line(false)
        });
    }

    pub fn set_length(&self, len: u64) {
        self.bar.set_length(len);
        self.with(|p| p.len = len);
    }

    /// Seconds left as the caller knows them (a time budget), instead of the estimate from
    /// the rate and the length.
    pub fn set_eta(&self, secs: Option<f64>) {
        self.with(|p| p.eta = secs);
    }

    pub fn set_message(&self, msg: String) {
        self.with(|p| p.msg = msg.clone());
        self.bar.set_message(msg);
    }

    /// Ends the report (a last plain line with the final position).
    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
        self.with(|p| p.line(true));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[derive(Clone, Default)]
    struct Sink(Arc<Mutex<Vec<u8>>>);
    impl Write for Sink {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn plain_lines_carry_position_rate_eta_and_message() {
        let sink = Sink::default();
        let p = Progress::plain(10, "train", Duration::ZERO, Box::new(sink.clone()));
        p.set_message("loss 0.1".into());
        p.set_position(4);
        std::thread::sleep(Duration::from_millis(5));
        p.set_position(5);
        p.finish_and_clear();
        let text = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert!(
            lines[0].contains("train: 4/10") && lines[0].contains("loss 0.1"),
            "{text}"
        );
        assert!(lines[1].contains("eta"), "{text}");
        // A resumed run's rate counts its own steps; a known time left is the eta.
        let sink3 = Sink::default();
        let r = Progress::plain(1000, "t", Duration::ZERO, Box::new(sink3.clone()));
        r.set_position(900);
        r.set_eta(Some(42.0));
        r.set_position(901);
        let t3 = String::from_utf8(sink3.0.lock().unwrap().clone()).unwrap();
        assert!(t3.lines().last().unwrap().contains("eta 42 s"), "{t3}");
        assert!(t3.lines().next().unwrap().contains("(0.00/s"), "{t3}");
        // Throttled: with a long interval only the first update and the end print.
        let sink2 = Sink::default();
        let q = Progress::plain(10, "x", Duration::from_secs(3600), Box::new(sink2.clone()));
        for i in 0..10 {
            q.set_position(i);
        }
        q.finish_and_clear();
        assert_eq!(
            String::from_utf8(sink2.0.lock().unwrap().clone())
                .unwrap()
                .lines()
                .count(),
            2
        );
    }
}
