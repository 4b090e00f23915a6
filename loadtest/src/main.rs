//! floorloc-loadtest: drives a floorloc server on this machine with frames
//! and reports latency percentiles, status codes and where the server spent
//! the time (the stage timings every answer carries).

mod args;
mod client;
mod driver;
mod frames;
mod proto;
mod report;
mod stats;
mod target;

use std::io::{IsTerminal, Write};
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;

use crate::args::{Mode, Plan};
use crate::client::Client;
use crate::driver::Shared;

#[tokio::main]
async fn main() -> ExitCode {
    let plan = match args::Args::parse().plan() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    match run(plan).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

async fn run(plan: Plan) -> anyhow::Result<()> {
    let target = target::resolve(&plan.target).map_err(anyhow::Error::msg)?;
    let (dir, frames) = frames::load(plan.frames.as_deref(), plan.frame_form)?;
    let frame_bytes = frames::mean_bytes(&frames);
    if !plan.json {
        let form = plan.frame_form.label();
        eprintln!(
            "{} frames from {} ({form}, {frame_bytes:.0} bytes each on average); target {} ({})",
            frames.len(),
            dir.display(),
            target.shown,
            target.addr
        );
    }
    let frames = Arc::new(frames);
    let mut clients = Vec::with_capacity(plan.connections);
    for _ in 0..plan.connections {
        clients.push(Client::connect(&target, &plan).await?);
    }
    let put = match &plan.put_floorplan {
        Some((path, ppm)) => {
            let image = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            Some(clients[0].put_floorplan(image, *ppm).await?)
        }
        None => None,
    };
    warm_up(&plan, &mut clients[0], &frames).await;

    let shared = Arc::new(Shared::default());
    let progress = (!plan.quiet).then(|| tokio::spawn(progress(shared.clone(), plan.duration)));
    // The loops stop by themselves; this bound only guards against a bug.
    let bound = plan.duration + plan.timeout + Duration::from_secs(10);
    let elapsed = tokio::time::timeout(bound, driver::run(&plan, clients, frames.clone(), shared.clone()))
        .await
        .context("the run did not finish within --duration + --timeout")?;
    if let Some(p) = progress {
        p.abort();
        eprintln!();
    }
    let rec = shared.rec.lock().unwrap_or_else(|p| p.into_inner());
    let report = report::Report::new(&plan, (frames.len(), frame_bytes), &rec, elapsed, put);
    if plan.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.text());
    }
    Ok(())
}

/// Requests before the measured phase (plans warm, caches filled), one by one.
async fn warm_up(plan: &Plan, client: &mut Client, frames: &[proto::Frame]) {
    if plan.warmup == 0 {
        return;
    }
    let mut live = None;
    for i in 0..plan.warmup as usize {
        let image = frames[i % frames.len()].clone();
        if plan.mode == Mode::Unary {
            client.unary(image, Instant::now()).await;
            continue;
        }
        if live.is_none() {
            live = client.open_stream(1).await.ok();
        }
        if let Some(l) = live.as_mut() {
            if !l.frame(image, client.timeout).await.1 {
                live = None;
            }
        }
    }
}

async fn progress(shared: Arc<Shared>, duration: Duration) {
    let start = Instant::now();
    let tty = std::io::stderr().is_terminal();
    let every = if tty { Duration::from_secs(1) } else { Duration::from_secs(5) };
    let mut tick = tokio::time::interval_at((start + every).into(), every);
    loop {
        tick.tick().await;
        let (done, errors) = {
            let r = shared.rec.lock().unwrap_or_else(|p| p.into_inner());
            (r.done(), r.errors())
        };
        let t = start.elapsed().as_secs_f64();
        let line = format!(
            "[{t:6.1}s / {:.0}s] {done} done, {:.1}/s, {errors} errors, {} in flight",
            duration.as_secs_f64(),
            done as f64 / t,
            shared.in_flight.load(Ordering::Relaxed)
        );
        let mut err = std::io::stderr().lock();
        let _ = if tty { write!(err, "\r{line}   ") } else { writeln!(err, "{line}") };
        let _ = err.flush();
    }
}
