//! As-of sampling (DESIGN §3): per stream, a time-ordered buffer of recent messages, and the
//! rule that says when a frame time can be decided and which message (or pair, when
//! interpolating) it gets.
//!
//! Completeness: messages arrive in log-time order. A `log`-time stream has seen every message
//! up to the latest log time minus one nanosecond (another message may share the latest
//! time). A `header`-time stream is assumed to have stamps no more than `reorder_window`
//! before their log time, so it is complete up to `now − window − 1`; within that window
//! messages are re-sorted by stamp. A message whose time is at or before a frame already
//! decided arrived too late to be used and is reported as `time_backwards`.

use std::collections::VecDeque;

/// One message on a stream, at its stream time `t` (log time or header stamp).
#[derive(Debug, Clone)]
pub(crate) struct Sample<V> {
    pub t: u64,
    pub log_t: u64,
    pub v: V,
}

/// What a frame gets from one stream.
#[derive(Debug)]
pub(crate) enum Pick<'a, V> {
    /// The latest message at or before the frame time (or one exactly at it).
    One { s: &'a Sample<V>, age: u64 },
    /// Interpolation: `a` at or before, `b` after the frame time; `w` is `b`'s weight.
    Two {
        a: &'a Sample<V>,
        b: &'a Sample<V>,
        w: f64,
        age: u64,
    },
    /// Nothing usable: no message yet (`None`), or the latest is older than `max_age` (or,
    /// interpolating, no message follows within `max_age`).
    Stale { age: Option<u64> },
}

/// A message that arrived after frames at or after its time were decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Late {
    /// The last frame time already decided.
    pub sealed: u64,
}

/// The buffer of one stream within one episode.
#[derive(Debug)]
pub(crate) struct StreamBuf<V> {
    buf: VecDeque<Sample<V>>,
    window_ns: u64,
    pub max_age_ns: u64,
    interpolate: bool,
    sealed: Option<u64>,
    pub first_t: Option<u64>,
    pub last_t: Option<u64>,
    pub messages: u64,
}

impl<V> StreamBuf<V> {
    pub(crate) fn new(window_ns: u64, max_age_ns: u64, interpolate: bool) -> Self {
        StreamBuf {
            buf: VecDeque::new(),
            window_ns,
            max_age_ns,
            interpolate,
            sealed: None,
            first_t: None,
            last_t: None,
            messages: 0,
        }
    }

    /// Adds a message in stream-time order (messages with equal times keep arrival order).
    pub(crate) fn push(&mut self, s: Sample<V>) -> Result<(), Late> {
        if let Some(sealed) = self.sealed {
            if s.t <= sealed {
                return Err(Late { sealed });
            }
        }
        self.messages += 1;
        self.first_t = Some(self.first_t.map_or(s.t, |f| f.min(s.t)));
        self.last_t = Some(self.last_t.map_or(s.t, |l| l.max(s.t)));
        // Nearly always appended at the back; a header stamp out of order walks back a little.
        let mut i = self.buf.len();
        while i > 0 && self.buf[i - 1].t > s.t {
            i -= 1;
        }
        self.buf.insert(i, s);
        Ok(())
    }

    /// Every message with a stream time up to the result has arrived.
    pub(crate) fn complete_until(&self, now: u64, end: bool) -> u64 {
        if end {
            u64::MAX
        } else {
            now.saturating_sub(self.window_ns).saturating_sub(1)
        }
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// The earliest buffered time.
    pub(crate) fn front_t(&self) -> Option<u64> {
        self.buf.front().map(|s| s.t)
    }

    /// Whether the pick at `t` can no longer change, given completeness up to `c`.
    pub(crate) fn decidable(&self, t: u64, c: u64) -> bool {
        if c < t {
            return false;
        }
        if !self.interpolate || c >= t.saturating_add(self.max_age_ns) {
            return true;
        }
        // Interpolating needs the first message after `t`; it is known once any message in
        // (t, c] has arrived (all before `c` have), or an exact hit makes it unnecessary.
        let i = self.buf.partition_point(|s| s.t < t);
        self.buf.get(i).is_some_and(|s| s.t <= c)
    }

    /// What a frame at `t` gets.
    pub(crate) fn pick(&self, t: u64) -> Pick<'_, V> {
        let idx = self.buf.partition_point(|s| s.t <= t);
        let Some(a) = idx.checked_sub(1).and_then(|i| self.buf.get(i)) else {
            return Pick::Stale { age: None };
        };
        let age = t - a.t;
        if age > self.max_age_ns {
            return Pick::Stale { age: Some(age) };
        }
        if !self.interpolate || age == 0 {
            return Pick::One { s: a, age };
        }
        match self.buf.get(idx) {
            Some(b) if b.t - t <= self.max_age_ns => {
                let w = (t - a.t) as f64 / (b.t - a.t) as f64;
                Pick::Two {
                    a,
                    b,
                    w,
                    age: age.max(b.t - t),
                }
            }
            Some(b) => Pick::Stale { age: Some(b.t - t) },
            None => Pick::Stale { age: Some(age) },
        }
    }

    /// After deciding a frame at `t`: later frames can only use the latest message at or
    /// before `t` and newer ones, and no message at or before `t` may arrive any more.
    pub(crate) fn seal(&mut self, t: u64) {
        self.drop_before(t);
        self.sealed = Some(t);
    }

    /// Frees messages older than the latest one at or before `bound` (which is kept), without
    /// sealing: used while the episode waits for a stream that has not started.
    pub(crate) fn drop_before(&mut self, bound: u64) {
        let idx = self.buf.partition_point(|s| s.t <= bound);
        if idx > 1 {
            self.buf.drain(..idx - 1);
        }
    }

    /// Drains the buffered samples (reference streams hand their times to the timeline).
    pub(crate) fn pop_front_if(&mut self, f: impl Fn(&Sample<V>) -> bool) -> Option<Sample<V>> {
        if self.buf.front().is_some_and(f) {
            self.buf.pop_front()
        } else {
            None
        }
    }
}

/// Linear interpolation of two vectors of the same length (checked by the caller).
pub(crate) fn lerp(a: &[f64], b: &[f64], w: f64) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + (y - x) * w).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buf(samples: &[u64], max_age: u64, interpolate: bool) -> StreamBuf<f64> {
        let mut b = StreamBuf::new(0, max_age, interpolate);
        for &t in samples {
            b.push(Sample {
                t,
                log_t: t,
                v: t as f64,
            })
            .expect("push");
        }
        b
    }

    fn value(p: Pick<'_, f64>) -> Option<f64> {
        match p {
            Pick::One { s, .. } => Some(s.v),
            Pick::Two { a, b, w, .. } => Some(a.v + (b.v - a.v) * w),
            Pick::Stale { .. } => None,
        }
    }

    #[test]
    fn as_of_never_uses_the_future() {
        let b = buf(&[100, 200, 300], 50, false);
        assert_eq!(value(b.pick(99)), None, "before the first message");
        assert_eq!(
            value(b.pick(100)),
            Some(100.0),
            "at a message: that message"
        );
        assert_eq!(value(b.pick(150)), Some(100.0), "between: the earlier");
        assert_eq!(value(b.pick(199)), None, "older than max_age");
        assert_eq!(value(b.pick(249)), Some(200.0));
        assert_eq!(value(b.pick(251)), None);
        assert!(matches!(b.pick(400), Pick::Stale { age: Some(100) }));
    }

    #[test]
    fn interpolation_needs_both_neighbours() {
        let b = buf(&[100, 200], 80, true);
        assert_eq!(value(b.pick(150)), Some(150.0));
        assert_eq!(value(b.pick(125)), Some(125.0));
        assert_eq!(
            value(b.pick(200)),
            Some(200.0),
            "exact hit needs no successor"
        );
        assert_eq!(
            value(b.pick(119)),
            None,
            "successor more than max_age ahead"
        );
        assert_eq!(
            value(b.pick(181)),
            None,
            "predecessor more than max_age back"
        );
        assert_eq!(
            value(b.pick(210)),
            None,
            "no successor: stale, never extrapolated"
        );
        let sparse = buf(&[100, 300], 80, true);
        assert_eq!(value(sparse.pick(150)), None, "successor beyond max_age");
        // Decidable only once the successor is known or can no longer come in time.
        assert!(!b.decidable(150, 149));
        assert!(b.decidable(150, 200));
        let early = buf(&[100], 80, true);
        assert!(!early.decidable(150, 229));
        assert!(early.decidable(150, 230));
    }

    #[test]
    fn reorders_within_window_and_refuses_late() {
        let mut b: StreamBuf<f64> = StreamBuf::new(50, 1000, false);
        for t in [100, 130, 120, 140] {
            b.push(Sample {
                t,
                log_t: t,
                v: t as f64,
            })
            .expect("push");
        }
        assert_eq!(value(b.pick(125)), Some(120.0));
        assert_eq!(b.complete_until(200, false), 149);
        b.seal(135);
        assert_eq!(
            b.front_t(),
            Some(130),
            "keeps the latest at or before the seal"
        );
        assert_eq!(
            b.push(Sample {
                t: 135,
                log_t: 210,
                v: 0.0
            }),
            Err(Late { sealed: 135 })
        );
        assert!(b
            .push(Sample {
                t: 136,
                log_t: 210,
                v: 0.0
            })
            .is_ok());
    }
}
