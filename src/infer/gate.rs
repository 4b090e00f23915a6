//! How many inference threads may run frames at once: all of them, until
//! they are starved of CPU.
//!
//! Two workers on two cores answer twice the frames of one, as long as each
//! gets its core. When something else takes the cores (under overload the
//! async threads answering thousands of refusals a second, a load generator
//! or another process on the same host), the two share what is left: each
//! frame then takes up to twice as long, for little more throughput than
//! one worker would give on that share. At 10x overload on the 2-core
//! development host the accepted frames' stages ran at 2.3x their unloaded
//! times (docs/performance.md, twenty-second round) and their p99 at 3-3.6x
//! the unloaded p99.
//!
//! So each worker measures, for every frame that ran while another worker
//! was running one too, the CPU time its thread got against the wall time
//! the frame took (`cpu_share`). While that share (a moving average) is
//! below a floor, one worker fewer may run at a time: a worker that takes a
//! job waits at the gate until another has finished, and while shedding the
//! admission control takes only as many frames as may run, so under
//! overload the surplus is refused at once instead. Every
//! `PROBE_AFTER` at a lower limit the gate lets one more worker run again,
//! and keeps it if the share holds above the floor.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// At a lower limit, how long before one more worker is let run again to
/// see whether the cores are back. Each probe costs a few slow frames while
/// the cores stay taken, so it is rare next to the frames between probes.
pub(crate) const PROBE_AFTER: Duration = Duration::from_secs(5);

/// Frames with a share measured at the current limit before it may fall:
/// each one measured while the cores stay taken is a slow frame, and a
/// probe's must stay well under 1 % of the frames between probes.
const SAMPLES: u32 = 3;

/// Weight of a new frame in the moving average.
const ALPHA: f64 = 0.5;

/// The limit's controller, apart from the threads (tested alone).
#[derive(Debug, Clone)]
pub(crate) struct Controller {
    workers: usize,
    /// A share below this lowers the limit; 0 never does.
    floor: f64,
    limit: usize,
    share: f64,
    samples: u32,
    changed: Instant,
}

impl Controller {
    pub(crate) fn new(workers: usize, floor: f64, now: Instant) -> Self {
        Controller { workers, floor, limit: workers, share: 1.0, samples: 0, changed: now }
    }

    pub(crate) fn limit(&self) -> usize {
        self.limit
    }

    fn set(&mut self, limit: usize, now: Instant) {
        self.limit = limit;
        self.share = 1.0;
        self.samples = 0;
        self.changed = now;
    }

    /// A frame that ran beside another got `share` of a core; the limit after it.
    pub(crate) fn observe(&mut self, share: f64, now: Instant) -> usize {
        if self.floor <= 0.0 || self.limit < 2 {
            return self.limit;
        }
        self.share = if self.samples == 0 { share } else { self.share + ALPHA * (share - self.share) };
        self.samples += 1;
        if self.samples >= SAMPLES && self.share < self.floor {
            self.set(self.limit - 1, now);
        }
        self.limit
    }

    /// The limit at `now`: one more once a lower one has lasted `PROBE_AFTER`.
    pub(crate) fn tick(&mut self, now: Instant) -> usize {
        if self.limit < self.workers && now.saturating_duration_since(self.changed) >= PROBE_AFTER {
            self.set(self.limit + 1, now);
        }
        self.limit
    }
}

/// The running limit shared by the workers.
pub(crate) struct Gate {
    state: Mutex<State>,
    turn: Condvar,
    /// The limit as last set, for the admission control (read without the lock).
    limit: AtomicUsize,
}

struct State {
    running: usize,
    control: Controller,
}

/// A worker's leave to run the job it holds; given back when dropped.
pub(crate) struct Slot<'a> {
    gate: &'a Gate,
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        let mut s = self.gate.lock();
        s.running -= 1;
        drop(s);
        self.gate.turn.notify_all();
    }
}

impl Gate {
    /// `floor` 0: every worker always runs.
    pub(crate) fn new(workers: usize, floor: f64) -> Self {
        let control = Controller::new(workers, floor, Instant::now());
        Gate {
            limit: AtomicUsize::new(control.limit()),
            state: Mutex::new(State { running: 0, control }),
            turn: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// How many workers may run frames at once now.
    pub(crate) fn limit(&self) -> usize {
        self.limit.load(Ordering::Relaxed)
    }

    /// Waits until fewer workers run than the limit allows, then takes a place.
    pub(crate) fn enter(&self) -> Slot<'_> {
        let mut s = self.lock();
        loop {
            let limit = s.control.tick(Instant::now());
            self.limit.store(limit, Ordering::Relaxed);
            if s.running < limit {
                break;
            }
            // woken by a slot given back or a probe's timer
            s = self.turn.wait_timeout(s, PROBE_AFTER).unwrap_or_else(|e| e.into_inner()).0;
        }
        s.running += 1;
        Slot { gate: self }
    }

    /// Whether another worker is running a job beside the caller's (the
    /// caller holding its slot).
    pub(crate) fn shared(&self) -> bool {
        self.lock().running >= 2
    }

    /// A frame that ran beside another got `share` of a core.
    pub(crate) fn observe(&self, share: f64) {
        let mut s = self.lock();
        let before = s.control.limit();
        let limit = s.control.observe(share, Instant::now());
        self.limit.store(limit, Ordering::Relaxed);
        drop(s);
        if limit != before {
            tracing::info!(share, limit, "inference threads starved of CPU: fewer run at once");
        }
    }
}

/// The calling thread's CPU time so far, where the OS tells it.
pub(crate) fn thread_cpu_time() -> Option<Duration> {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: writes the timespec it is given, nothing else.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
        (rc == 0).then(|| Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32))
    }
    #[cfg(not(unix))]
    {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_starved_pair_steps_down_then_probes_back_up() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut c = Controller::new(2, 0.6, t0);
        // well fed: stays at 2
        for i in 0..20 {
            assert_eq!(c.observe(0.9, at(i)), 2);
        }
        // starved: not on the first frame (a burst), then down to 1
        assert_eq!(c.observe(0.45, at(100)), 2);
        let mut limit = 2;
        for i in 0..3 {
            limit = c.observe(0.45, at(120 + i));
        }
        assert_eq!(limit, 1);
        // just after a change, the first frames measured do not move it
        let mut fresh = Controller::new(2, 0.6, t0);
        assert_eq!(fresh.observe(0.1, t0), 2);
        assert_eq!(fresh.observe(0.1, t0), 2);
        assert_eq!(fresh.observe(0.1, t0), 1);
        // at 1 there is no pair to measure; nothing moves it but the probe
        assert_eq!(c.observe(0.1, at(200)), 1);
        assert_eq!(c.tick(at(125 + 4_990)), 1);
        assert_eq!(c.tick(at(125 + 5_000)), 2, "the probe after PROBE_AFTER");
        // the cores are back: it stays
        for i in 0..20 {
            assert_eq!(c.observe(0.85, at(5_200 + i)), 2);
        }
        assert_eq!(c.tick(at(20_000)), 2, "never above the workers");
    }

    #[test]
    fn one_slow_frame_among_fed_ones_does_not_step_down() {
        let t0 = Instant::now();
        let mut c = Controller::new(2, 0.6, t0);
        for share in [0.9, 0.9, 0.9, 0.9, 0.3, 0.9, 0.9] {
            assert_eq!(c.observe(share, t0), 2);
        }
    }

    #[test]
    fn a_zero_floor_or_one_worker_never_changes() {
        let t0 = Instant::now();
        let mut off = Controller::new(2, 0.0, t0);
        let mut one = Controller::new(1, 0.6, t0);
        for _ in 0..10 {
            assert_eq!(off.observe(0.1, t0), 2);
            assert_eq!(one.observe(0.1, t0), 1);
        }
        assert_eq!(off.tick(t0 + PROBE_AFTER), 2);
        assert_eq!(one.tick(t0 + PROBE_AFTER), 1);
    }

    #[test]
    fn the_gate_lets_no_more_than_the_limit_run() {
        let gate = Gate::new(2, 0.6);
        let a = gate.enter();
        let b = gate.enter();
        assert!(gate.shared());
        // starve it down to 1 while both run
        for _ in 0..SAMPLES + 2 {
            gate.observe(0.3);
        }
        assert_eq!(gate.limit(), 1);
        drop(a);
        // one still runs: a third entry must wait until it leaves
        let entered = std::sync::atomic::AtomicBool::new(false);
        std::thread::scope(|s| {
            s.spawn(|| {
                let _c = gate.enter();
                entered.store(true, Ordering::SeqCst);
            });
            std::thread::sleep(Duration::from_millis(50));
            assert!(!entered.load(Ordering::SeqCst), "entered beside a running worker at limit 1");
            drop(b);
        });
        assert!(entered.load(Ordering::SeqCst));
        assert!(!gate.shared());
    }

    #[test]
    fn a_busy_thread_reads_most_of_its_wall_time_as_cpu() {
        let Some(c0) = thread_cpu_time() else { return };
        let w0 = Instant::now();
        let mut x = 0u64;
        while w0.elapsed() < Duration::from_millis(30) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let share = (thread_cpu_time().unwrap() - c0).as_secs_f64() / w0.elapsed().as_secs_f64();
        // a loaded test machine may take most of it; it must not read as idle,
        // nor as the whole process's time (the other tests' threads)
        assert!(share > 0.05 && share <= 1.05, "share {share}");
    }
}
