//! Progress of a long job: a bar with rate and ETA on a terminal, a line every 10 % otherwise (so
//! logs of batch jobs stay readable).

use std::cell::{Cell, RefCell};
use std::io::IsTerminal;
use std::time::Instant;

pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    /// What is counted ("images", "steps").
    unit: String,
    /// Verb of the non-terminal lines ("rendered", "trained").
    verb: String,
    total: usize,
    first: usize,
    done: Cell<usize>,
    message: RefCell<String>,
    start: Instant,
}

impl Progress {
    /// `done` of `total` already finished (a resumed job); `show = false` prints nothing.
    pub fn new(total: usize, done: usize, show: bool, verb: &str, unit: &str) -> Progress {
        let bar = (show && std::io::stderr().is_terminal() && total > 0).then(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            let template = format!(
                "{{spinner}} {verb} [{{bar:40}}] {{pos}}/{{len}} {unit}  {{per_sec}}  ETA {{eta}}  {{msg}}"
            );
            if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
                b.set_style(style.progress_chars("=> "));
            }
            b.set_position(done as u64);
            b.reset_eta();
            b
        });
        Progress {
            bar,
            unit: unit.to_string(),
            verb: if show {
                verb.to_string()
            } else {
                String::new()
            },
            total,
            first: done,
            done: Cell::new(done),
            message: RefCell::new(String::new()),
            start: Instant::now(),
        }
    }

    /// Sets the text shown after the bar (and in the 10 % lines).
    pub fn set_message(&self, msg: String) {
        if let Some(b) = &self.bar {
            b.set_message(msg.clone());
        }
        *self.message.borrow_mut() = msg;
    }

    /// One more item done.
    pub fn inc(&self) {
        let d = self.done.get() + 1;
        self.done.set(d);
        match &self.bar {
            Some(b) => b.inc(1),
            None if !self.verb.is_empty() => {
                let step = (self.total / 10).max(1);
                if d.is_multiple_of(step) || d == self.total {
                    let el = self.start.elapsed().as_secs_f64();
                    let eta = el / (d - self.first) as f64 * self.total.saturating_sub(d) as f64;
                    eprintln!(
                        "{} {d}/{} {} ({el:.0} s elapsed, ETA {eta:.0} s) {}",
                        self.verb,
                        self.total,
                        self.unit,
                        self.message.borrow()
                    );
                }
            }
            None => {}
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}
