//! Load shedding after the pipeline has run full.
//!
//! The queue lets a few frames wait for a worker, so that as many streams as
//! there are places are served at full rate. Under sustained overload those
//! places are always taken, and every frame that gets one waits behind the
//! others: at 10x the sustainable rate the accepted frames' p99 was 2.1-2.8x
//! the unloaded p99. So once a request has found every place taken, for a
//! hold time only frames that a worker can start at once are taken; the
//! rest are refused as at capacity. The hold is renewed only when every
//! place is taken again, never by its own refusals, so a short burst does
//! not leave the server shedding.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

pub(crate) struct Shedder {
    hold: Duration,
    started: Instant,
    /// Milliseconds from `started` to the last time every place was taken,
    /// plus one; 0: never.
    last_full: AtomicU64,
}

impl Shedder {
    /// `hold` zero: never sheds.
    pub(crate) fn new(hold: Duration, started: Instant) -> Self {
        Shedder { hold, started, last_full: AtomicU64::new(0) }
    }

    fn stamp(&self, now: Instant) -> u64 {
        now.saturating_duration_since(self.started).as_millis() as u64 + 1
    }

    /// A request found every place taken at `now`.
    pub(crate) fn ran_full(&self, now: Instant) {
        if !self.hold.is_zero() {
            self.last_full.fetch_max(self.stamp(now), Ordering::Relaxed);
        }
    }

    /// Whether a frame may wait for a worker at `now`.
    pub(crate) fn may_queue(&self, now: Instant) -> bool {
        let last = self.last_full.load(Ordering::Relaxed);
        last == 0 || self.stamp(now).saturating_sub(last) >= self.hold.as_millis() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sheds_for_the_hold_after_running_full_then_queues_again() {
        let t0 = Instant::now();
        let ms = |m: u64| t0 + Duration::from_millis(m);
        let s = Shedder::new(Duration::from_millis(500), t0);
        assert!(s.may_queue(ms(10)), "a server that never ran full queues");
        s.ran_full(ms(100));
        assert!(!s.may_queue(ms(100)));
        assert!(!s.may_queue(ms(599)));
        assert!(s.may_queue(ms(600)), "the hold ends 500 ms after the last time it ran full");
        s.ran_full(ms(900));
        s.ran_full(ms(700)); // a late report of an earlier time does not shorten the hold
        assert!(!s.may_queue(ms(1399)));
        assert!(s.may_queue(ms(1400)));
    }

    #[test]
    fn a_zero_hold_never_sheds() {
        let t0 = Instant::now();
        let s = Shedder::new(Duration::ZERO, t0);
        s.ran_full(t0 + Duration::from_millis(5));
        assert!(s.may_queue(t0 + Duration::from_millis(5)));
    }
}
