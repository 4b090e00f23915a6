//! Load shedding after the pipeline has run full.
//!
//! The queue lets a few frames wait for a worker, so that as many streams as
//! there are places are served at full rate. Under sustained overload those
//! places are always taken, and every frame that gets one waits behind the
//! others: at 10x the sustainable rate the accepted frames' p99 was 2.1-2.8x
//! the unloaded p99. So once a request has found every place taken, for a
//! hold time only frames that a worker can start at once are taken; the
//! rest are refused as at capacity.
//!
//! The hold is renewed when every place is taken again, and when it ends
//! with more requests refused during it than taken (and than the pipeline
//! has places, so that a handful is not read as a trend): demand still
//! above twice what the workers finish. Without that second rule the hold lapsed
//! every `hold` under a steady overload, the queue filled at once, and its
//! frames (two or three a second, each waiting for one to three others)
//! were the accepted frames' p99 (docs/performance.md, twenty-third round).
//! A short burst, or closed-loop streams that back off when refused, leave
//! fewer refusals than frames taken, so the queue comes back for them.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

pub(crate) struct Shedder {
    hold: Duration,
    started: Instant,
    /// Milliseconds from `started` to the start of the current hold, plus
    /// one; 0: never held.
    last_full: AtomicU64,
    /// Requests refused and taken since the hold started.
    refused: AtomicU64,
    taken: AtomicU64,
    /// Workers + queue: fewer refusals than this never renew a hold.
    places: u64,
    /// The last hold lapsed and a request was let queue since.
    released: AtomicBool,
}

impl Shedder {
    /// `hold` zero: never sheds.
    pub(crate) fn new(hold: Duration, places: usize, started: Instant) -> Self {
        Shedder {
            hold,
            started,
            last_full: AtomicU64::new(0),
            refused: AtomicU64::new(0),
            taken: AtomicU64::new(0),
            places: places as u64,
            released: AtomicBool::new(false),
        }
    }

    fn stamp(&self, now: Instant) -> u64 {
        now.saturating_duration_since(self.started).as_millis() as u64 + 1
    }

    fn hold_from(&self, stamp: u64) {
        self.released.store(false, Ordering::Relaxed);
        self.last_full.fetch_max(stamp, Ordering::Relaxed);
        self.refused.store(0, Ordering::Relaxed);
        self.taken.store(0, Ordering::Relaxed);
    }

    /// A request found every place taken at `now`.
    pub(crate) fn ran_full(&self, now: Instant) {
        if !self.hold.is_zero() {
            self.hold_from(self.stamp(now));
        }
    }

    /// A request was refused as at capacity (every place taken, or shed).
    pub(crate) fn refused(&self) {
        self.refused.fetch_add(1, Ordering::Relaxed);
    }

    /// A request was given a place.
    pub(crate) fn taken(&self) {
        self.taken.fetch_add(1, Ordering::Relaxed);
    }

    /// Whether the workers on the network's CPUs stand aside: from the
    /// start of a hold until a request is let queue after it lapsed (only
    /// `may_queue` decides whether a lapsed hold is renewed, and a worker
    /// that took frames in between would run them beside the refusals).
    pub(crate) fn holding(&self) -> bool {
        self.last_full.load(Ordering::Relaxed) != 0 && !self.released.load(Ordering::Relaxed)
    }

    /// Whether a frame may wait for a worker at `now`.
    pub(crate) fn may_queue(&self, now: Instant) -> bool {
        let last = self.last_full.load(Ordering::Relaxed);
        if last == 0 {
            return true;
        }
        let stamp = self.stamp(now);
        if stamp.saturating_sub(last) < self.hold.as_millis() as u64 {
            return false;
        }
        let (refused, taken) = (self.refused.load(Ordering::Relaxed), self.taken.load(Ordering::Relaxed));
        if refused > taken.max(self.places) {
            // still overloaded: a new hold (and fresh counts) from now
            self.hold_from(stamp);
            return false;
        }
        self.released.store(true, Ordering::Relaxed);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sheds_for_the_hold_after_running_full_then_queues_again() {
        let t0 = Instant::now();
        let ms = |m: u64| t0 + Duration::from_millis(m);
        let s = Shedder::new(Duration::from_millis(500), 2, t0);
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
    fn a_hold_that_ends_with_more_refused_than_taken_is_renewed() {
        let t0 = Instant::now();
        let ms = |m: u64| t0 + Duration::from_millis(m);
        let s = Shedder::new(Duration::from_millis(500), 2, t0);
        s.ran_full(ms(100));
        for _ in 0..9 {
            s.refused();
        }
        for _ in 0..3 {
            s.taken();
        }
        assert!(!s.may_queue(ms(599)));
        assert!(!s.may_queue(ms(600)), "9 refused against 3 taken: overload goes on, a new hold from 600");
        assert!(!s.may_queue(ms(1099)), "the new hold lasts its 500 ms");
        s.refused();
        for _ in 0..4 {
            s.taken();
        }
        assert!(s.may_queue(ms(1100)), "1 refused against 4 taken (a burst, or clients that back off): queue again");
        assert!(s.may_queue(ms(1200)));
        // the counts start again with each hold: those of an earlier hold do not carry over
        s.ran_full(ms(1300));
        s.refused();
        s.taken();
        assert!(s.may_queue(ms(1800)), "as many refused as taken is not overload");
        // nor are a few refusals, however few were taken
        s.ran_full(ms(2000));
        s.refused();
        s.refused();
        assert!(s.may_queue(ms(2500)), "2 refused, none taken, 2 places: not a trend");
    }

    #[test]
    fn the_workers_on_network_cpus_stand_aside_until_a_lapsed_hold_is_released() {
        let t0 = Instant::now();
        let ms = |m: u64| t0 + Duration::from_millis(m);
        let s = Shedder::new(Duration::from_millis(500), 2, t0);
        assert!(!s.holding(), "no hold yet");
        s.ran_full(ms(100));
        assert!(s.holding());
        for _ in 0..9 {
            s.refused();
        }
        assert!(s.holding(), "lapsed at 600 but not yet decided: still aside");
        assert!(!s.may_queue(ms(700)), "renewed");
        assert!(s.holding());
        assert!(s.may_queue(ms(1200)), "released: nothing refused since 700");
        assert!(!s.holding());
        s.ran_full(ms(1300));
        assert!(s.holding(), "a new hold");
    }

    #[test]
    fn a_zero_hold_never_sheds() {
        let t0 = Instant::now();
        let s = Shedder::new(Duration::ZERO, 2, t0);
        s.ran_full(t0 + Duration::from_millis(5));
        assert!(s.may_queue(t0 + Duration::from_millis(5)));
    }
}
