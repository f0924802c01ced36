//! `lamp-test-planner`: a planning process for the end-to-end tests. Reads every
//! prediction set in place and prints one line per set:
//! `set seq=<n> status=<scene status> model=<id> agents=<track>:<status>:<ok>,...`
//! where `ok` is 1 when the agent has six finite modes whose probabilities sum to 1.

use std::io::Write;
use std::time::Duration;

use clap::Parser;
use lamp_client::{Attachment, WaitError};
use lamp_shared::AgentStatus;
use lamp_tests::IpcArgs;

/// Reads prediction sets.
#[derive(Debug, Parser)]
struct Args {
    #[command(flatten)]
    ipc: IpcArgs,
    /// Hold each set this long before taking the next (a slow planner).
    #[arg(long, default_value_t = 0)]
    slow_ms: u64,
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let lamp = Attachment::attach_named(&args.ipc.settings(), "lamp-test-planner")?;
    let reader = lamp.prediction_reader()?;
    println!("ready");
    let mut last = None;
    let stdout = std::io::stdout();
    loop {
        let set = match reader.wait_until(Duration::from_millis(200), "next", |s| {
            Some(s.header.sequence) != last
        }) {
            Ok(set) => set,
            Err(WaitError::Timeout { .. }) => continue,
            Err(e) => return Err(e.into()),
        };
        last = Some(set.header.sequence);
        let mut line = format!(
            "set seq={} status={} model={} agents=",
            set.header.sequence,
            set.header.scene_status,
            set.model_id()
        );
        for p in set.predictions() {
            let has = AgentStatus::from_code(p.status).is_some_and(|s| s.has_prediction());
            let sum: f32 = p.probs.iter().sum();
            let finite = p.modes.iter().flatten().flatten().all(|v| v.is_finite());
            let ok = has && (sum - 1.0).abs() < 1e-4 && finite;
            line.push_str(&format!("{}:{}:{},", p.track_id, p.status, u8::from(ok)));
        }
        {
            let mut out = stdout.lock();
            writeln!(out, "{line}")?;
            out.flush()?;
        }
        if args.slow_ms > 0 {
            std::thread::sleep(Duration::from_millis(args.slow_ms));
        }
        drop(set);
    }
}

fn main() -> std::process::ExitCode {
    lamp_shared::exit_code(run())
}
