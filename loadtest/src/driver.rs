//! Closed loop (workers with one request outstanding each) and open loop
//! (sends planned at a fixed rate whatever the answers), for unary calls
//! and for streams. Every loop stops at the request count or the deadline,
//! whichever comes first.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio::task::JoinSet;

use crate::args::{Mode, Plan};
use crate::client::{client_timeout, Client, Frames, Live};
use crate::stats::{Outcome, Recorder};

/// What the workers share: the recorder and the counters the progress line
/// reads.
#[derive(Default)]
pub struct Shared {
    pub rec: Mutex<Recorder>,
    pub in_flight: AtomicUsize,
}

impl Shared {
    fn record(&self, o: Outcome) {
        self.rec.lock().unwrap_or_else(|p| p.into_inner()).record(o);
        self.in_flight.fetch_sub(1, Ordering::Relaxed);
    }

    fn skip(&self) {
        self.rec.lock().unwrap_or_else(|p| p.into_inner()).client_skipped += 1;
    }

    fn sent_late(&self, lag: Duration) {
        self.rec.lock().unwrap_or_else(|p| p.into_inner()).send_lag(lag);
    }
}

/// Hands out request slots until the count or the deadline is reached.
struct Budget {
    taken: AtomicU64,
    limit: Option<u64>,
    deadline: Instant,
}

impl Budget {
    fn take(&self) -> bool {
        if Instant::now() >= self.deadline {
            return false;
        }
        let n = self.taken.fetch_add(1, Ordering::Relaxed);
        self.limit.is_none_or(|l| n < l)
    }
}

/// Runs the measured phase; returns when every request has finished.
pub async fn run(plan: &Plan, clients: Vec<Client>, frames: Frames, shared: Arc<Shared>) -> Duration {
    let start = Instant::now();
    let deadline = start + plan.duration;
    let mut set = JoinSet::new();
    match plan.rate {
        None => {
            let budget = Arc::new(Budget { taken: AtomicU64::new(0), limit: plan.requests, deadline });
            for w in 0..plan.concurrency {
                let client = clients[w % clients.len()].clone();
                let (budget, frames, shared) = (budget.clone(), frames.clone(), shared.clone());
                // Sequence streams walk the frames in order from the first.
                let first = if plan.mode == Mode::Sequence { 0 } else { w };
                match plan.mode {
                    Mode::Unary => set.spawn(closed_unary(client, budget, frames, shared, first)),
                    Mode::Stream | Mode::Sequence => set.spawn(closed_stream(client, budget, frames, shared, first)),
                };
            }
        }
        Some(rate) => {
            let period = Duration::from_secs_f64(1.0 / rate);
            match plan.mode {
                Mode::Unary => open_unary(plan, &clients, &frames, &shared, &mut set, start, period).await,
                Mode::Stream | Mode::Sequence => {
                    open_streams(plan, &clients, &frames, &shared, &mut set, start, period).await
                }
            }
        }
    }
    while set.join_next().await.is_some() {}
    start.elapsed()
}

async fn closed_unary(mut client: Client, budget: Arc<Budget>, frames: Frames, shared: Arc<Shared>, mut i: usize) {
    while budget.take() {
        shared.in_flight.fetch_add(1, Ordering::Relaxed);
        let o = client.unary(frames[i % frames.len()].clone(), Instant::now()).await;
        shared.record(o);
        i += 1;
    }
}

async fn closed_stream(mut client: Client, budget: Arc<Budget>, frames: Frames, shared: Arc<Shared>, mut i: usize) {
    let mut live: Option<Live> = None;
    while budget.take() {
        shared.in_flight.fetch_add(1, Ordering::Relaxed);
        let since = Instant::now();
        let stream = match live.as_mut() {
            Some(l) => l,
            None => match client.open_stream(1).await {
                Ok(l) => live.insert(l),
                Err(status) => {
                    shared.record(Live::outcome(Err(status), since).0);
                    continue;
                }
            },
        };
        let (o, usable) = stream.frame(frames[i % frames.len()].clone(), client.timeout).await;
        shared.record(o);
        if !usable {
            live = None;
        }
        i += 1;
    }
}

/// The planned send times: `start + k * period` up to the count or deadline.
fn planned(plan: &Plan, start: Instant, period: Duration) -> impl Iterator<Item = Instant> + Send + 'static {
    let deadline = start + plan.duration;
    let limit = plan.requests.unwrap_or(u64::MAX);
    (0..limit).map(move |k| start + period.mul_f64(k as f64)).take_while(move |&t| t < deadline)
}

/// The planned send times, each handed over when it comes. tokio's timer
/// wheel has a 1 ms tick, so `sleep_until` wakes up to a millisecond after
/// the planned time, and an open loop measures from the planned time: at
/// 950 req/s that lag was part of every latency the generator reported
/// (about 0.5 ms at the median). A thread of its own sleeps with the OS's
/// timer instead (tens of microseconds late); what lag remains is reported
/// (`send_lag_ms`).
fn pace(plan: &Plan, start: Instant, period: Duration) -> mpsc::Receiver<(usize, Instant)> {
    let (tx, rx) = mpsc::channel(1024);
    let times = planned(plan, start, period);
    std::thread::Builder::new()
        .name("loadtest-pacer".into())
        .spawn(move || {
            for (k, t) in times.enumerate() {
                let now = Instant::now();
                if t > now {
                    std::thread::sleep(t - now);
                }
                if tx.blocking_send((k, t)).is_err() {
                    return; // the loop stopped
                }
            }
        })
        .expect("spawning the pacing thread");
    rx
}

/// The open loop's sends as they come due: each one's lag is recorded, and
/// one past `--max-in-flight` is counted as skipped instead of returned.
/// A returned send is counted in flight.
struct Sends {
    ticks: mpsc::Receiver<(usize, Instant)>,
    shared: Arc<Shared>,
    cap: usize,
}

impl Sends {
    fn start(plan: &Plan, start: Instant, period: Duration, shared: &Arc<Shared>) -> Self {
        Sends { ticks: pace(plan, start, period), shared: shared.clone(), cap: plan.max_in_flight }
    }

    async fn next(&mut self) -> Option<(usize, Instant)> {
        loop {
            let (k, t) = self.ticks.recv().await?;
            self.shared.sent_late(t.elapsed());
            if self.shared.in_flight.load(Ordering::Relaxed) >= self.cap {
                self.shared.skip();
                continue;
            }
            self.shared.in_flight.fetch_add(1, Ordering::Relaxed);
            return Some((k, t));
        }
    }
}

async fn open_unary(
    plan: &Plan,
    clients: &[Client],
    frames: &Frames,
    shared: &Arc<Shared>,
    set: &mut JoinSet<()>,
    start: Instant,
    period: Duration,
) {
    let mut sends = Sends::start(plan, start, period, shared);
    while let Some((k, t)) = sends.next().await {
        while set.try_join_next().is_some() {}
        let mut client = clients[k % clients.len()].clone();
        let image = frames[k % frames.len()].clone();
        let shared = shared.clone();
        set.spawn(async move {
            let o = client.unary(image, t).await;
            shared.record(o);
        });
    }
}

async fn open_streams(
    plan: &Plan,
    clients: &[Client],
    frames: &Frames,
    shared: &Arc<Shared>,
    set: &mut JoinSet<()>,
    start: Instant,
    period: Duration,
) {
    let depth = plan.max_in_flight.div_ceil(plan.concurrency);
    let mut senders = Vec::with_capacity(plan.concurrency);
    for w in 0..plan.concurrency {
        let (tx, rx) = mpsc::channel(depth);
        senders.push(tx);
        let client = clients[w % clients.len()].clone();
        set.spawn(open_stream_worker(client, frames.clone(), rx, shared.clone(), depth));
    }
    let mut sends = Sends::start(plan, start, period, shared);
    while let Some((k, t)) = sends.next().await {
        if senders[k % senders.len()].try_send(t).is_err() {
            shared.in_flight.fetch_sub(1, Ordering::Relaxed);
            shared.skip();
        }
    }
}

async fn next_answer(live: Option<&mut Live>) -> Result<Option<crate::proto::LocalizeStreamResponse>, tonic::Status> {
    match live {
        Some(l) => l.answers.message().await,
        None => std::future::pending().await,
    }
}

/// One stream of an open loop: sends each planned frame at its time without
/// waiting for earlier answers, and matches answers to send times in order
/// (the server answers a stream's frames in order). A failed stream fails
/// every frame outstanding on it and is reopened for the next.
async fn open_stream_worker(
    mut client: Client,
    frames: Frames,
    mut plans: mpsc::Receiver<Instant>,
    shared: Arc<Shared>,
    depth: usize,
) {
    let mut pending: VecDeque<Instant> = VecDeque::new();
    let mut live: Option<Live> = None;
    let mut i = 0usize;
    let mut closed = false;
    let far = Instant::now() + Duration::from_secs(86_400);
    while !(closed && pending.is_empty()) {
        let head_deadline = pending.front().map_or(far, |&t| t + client.timeout);
        let fail_all = |pending: &mut VecDeque<Instant>, o: &Outcome| {
            for t in pending.drain(..) {
                shared.record(Outcome { latency: t.elapsed(), ..o.clone() });
            }
        };
        tokio::select! {
            p = plans.recv(), if !closed => {
                let Some(t) = p else { closed = true; continue };
                if live.is_none() {
                    match client.open_stream(depth).await {
                        Ok(l) => live = Some(l),
                        Err(status) => {
                            shared.record(Live::outcome(Err(status), t).0);
                            continue;
                        }
                    }
                }
                pending.push_back(t);
                let sent = match live.as_ref() {
                    Some(l) => l.send(frames[i % frames.len()].clone()).await,
                    None => false,
                };
                i += 1;
                if !sent {
                    fail_all(&mut pending, &Live::outcome(Ok(None), t).0);
                    live = None;
                }
            }
            answer = next_answer(live.as_mut()), if !pending.is_empty() => {
                let t = pending.pop_front().unwrap_or_else(Instant::now);
                let (o, usable) = Live::outcome(answer, t);
                if !usable {
                    fail_all(&mut pending, &o);
                    live = None;
                }
                shared.record(o);
            }
            () = tokio::time::sleep_until(head_deadline.into()), if !pending.is_empty() => {
                let o = client_timeout(head_deadline - client.timeout);
                fail_all(&mut pending, &o);
                live = None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;
    use crate::args::Args;

    #[tokio::test]
    async fn the_pacer_hands_over_every_planned_time_in_order_and_not_early() {
        let args = ["floorloc-loadtest", "--rate", "2000", "--requests", "40"];
        let plan = Args::try_parse_from(args).unwrap().plan().unwrap();
        let start = Instant::now();
        let period = Duration::from_micros(500);
        let mut ticks = pace(&plan, start, period);
        let mut got = Vec::new();
        while let Some((k, t)) = ticks.recv().await {
            // handed over in order and no earlier than planned
            assert_eq!(k, got.len());
            assert!(Instant::now() >= t);
            got.push(t);
        }
        let want: Vec<Instant> = planned(&plan, start, period).collect();
        assert_eq!(want.len(), 40);
        assert_eq!(got, want);
    }

    #[tokio::test]
    async fn sends_past_the_in_flight_cap_are_skipped_and_every_lag_is_recorded() {
        let args = ["floorloc-loadtest", "--rate", "2000", "--requests", "10", "--max-in-flight", "3"];
        let plan = Args::try_parse_from(args).unwrap().plan().unwrap();
        let shared = Arc::new(Shared::default());
        let mut sends = Sends::start(&plan, Instant::now(), Duration::from_micros(500), &shared);
        let mut got = Vec::new();
        while let Some((k, _)) = sends.next().await {
            got.push(k); // nothing answers, so the first three stay in flight
        }
        assert_eq!(got, vec![0, 1, 2]);
        assert_eq!(shared.in_flight.load(Ordering::Relaxed), 3);
        let rec = shared.rec.lock().unwrap();
        assert_eq!(rec.client_skipped, 7);
        assert_eq!(rec.sorted_send_lag().len(), 10);
    }
}
