//! `lamp-test-publisher`: a perception process for the end-to-end tests. Publishes
//! synthetic scenes at a fixed rate and prints `published <seq>` after each.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use lamp_client::{Attachment, synthetic};
use lamp_shared::monotonic_ns;
use lamp_tests::IpcArgs;

/// Publishes synthetic scenes.
#[derive(Debug, Parser)]
struct Args {
    #[command(flatten)]
    ipc: IpcArgs,
    /// Scenes per second.
    #[arg(long, default_value_t = 20.0)]
    rate_hz: f64,
    /// Scenes to publish (0: until killed).
    #[arg(long, default_value_t = 0)]
    count: u64,
    /// Agents per scene.
    #[arg(long, default_value_t = 16)]
    agents: usize,
    /// Every n-th agent is a target.
    #[arg(long, default_value_t = 2)]
    target_every: usize,
    /// First sequence number.
    #[arg(long, default_value_t = 1)]
    start_seq: u64,
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let lamp = Attachment::attach_named(&args.ipc.settings(), "lamp-test-publisher")?;
    let publisher = lamp
        .scene_publisher()
        .context("opening the scene service")?;
    let period = Duration::from_secs_f64(1.0 / args.rate_hz.max(0.1));
    let start = Instant::now();
    let mut seq = args.start_seq;
    let mut sent = 0u64;
    while args.count == 0 || sent < args.count {
        let mut w = publisher.loan()?;
        w.set_header(seq, monotonic_ns(), 0);
        synthetic::push_agents(
            &mut w,
            args.agents,
            args.target_every,
            start.elapsed().as_secs_f64() + 5.0,
        )?;
        let published = w.publish()?;
        println!("published {}", published.sequence);
        seq += 1;
        sent += 1;
        let next = period * sent as u32;
        if let Some(wait) = next.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    lamp_shared::exit_code(run())
}
