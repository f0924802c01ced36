//! The `publish`, `plan` and `stats` subcommands of `lamp-sim`.

pub mod plan;
pub mod publish;
pub mod stats;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use lamp_sim::{FaultPlan, ReplayConfig, ReplaySource};

pub use lamp_sim::IpcArgs;

/// The scene stream: the publisher and the planner must be given the same values.
#[derive(Debug, Clone, clap::Args)]
pub struct StreamArgs {
    /// `synthetic` (traffic on the daemon's default map), or a data set / scenario file.
    #[arg(long, default_value = "synthetic")]
    pub source: String,
    /// Synthetic scenarios to generate (61 frames each, replayed in a loop).
    #[arg(long, default_value_t = 4)]
    pub scenarios: usize,
    /// Agents per scene (1 to 128).
    #[arg(long, default_value_t = 32)]
    pub agents: usize,
    /// 0: targets are the scored and focal agents; k: every k-th agent is a target.
    #[arg(long, default_value_t = 0)]
    pub target_every: usize,
    /// Seed of the synthetic scenarios and the faults.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Sequence number of the first scene.
    #[arg(long, default_value_t = 1)]
    pub start_seq: u64,
    /// Every n-th scene: a non-finite state in one target agent (0: never).
    #[arg(long, default_value_t = 0)]
    pub fault_non_finite: u64,
    /// Every n-th scene: an agent count over capacity (0: never).
    #[arg(long, default_value_t = 0)]
    pub fault_over_capacity: u64,
    /// Every n-th scene starts a burst of --fault-burst-size scenes sent back to back.
    #[arg(long, default_value_t = 0)]
    pub fault_burst: u64,
    /// Scenes per burst.
    #[arg(long, default_value_t = 8)]
    pub fault_burst_size: u64,
    /// Capture-time jitter, milliseconds either way (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub fault_jitter_ms: f64,
    /// Every n-th scene follows a gap of --fault-gap-steps frames (0: never).
    #[arg(long, default_value_t = 0)]
    pub fault_gap: u64,
    /// Frames skipped by a gap.
    #[arg(long, default_value_t = 10)]
    pub fault_gap_steps: u64,
}

impl StreamArgs {
    /// The replay config.
    pub fn replay(&self) -> ReplayConfig {
        ReplayConfig {
            source: if self.source == "synthetic" {
                ReplaySource::Synthetic {
                    scenarios: self.scenarios,
                }
            } else {
                ReplaySource::Dataset(PathBuf::from(&self.source))
            },
            agents: self.agents,
            target_every: self.target_every,
            seed: self.seed,
        }
    }

    /// The fault plan.
    pub fn faults(&self) -> FaultPlan {
        FaultPlan {
            non_finite_every: self.fault_non_finite,
            over_capacity_every: self.fault_over_capacity,
            burst_every: self.fault_burst,
            burst_size: self.fault_burst_size,
            jitter_ms: self.fault_jitter_ms,
            gap_every: self.fault_gap,
            gap_steps: self.fault_gap_steps,
        }
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Makes SIGINT and SIGTERM set the stop flag instead of killing the process.
pub fn install_stop_handler() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// Whether SIGINT or SIGTERM arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Runs `open` (attach and open ports), retrying while the daemon is not up yet, for
/// up to `wait`.
pub fn open_with_retry<T>(
    wait: std::time::Duration,
    mut open: impl FnMut() -> Result<T, lamp_client::AttachError>,
) -> anyhow::Result<T> {
    let start = std::time::Instant::now();
    loop {
        match open() {
            Ok(a) => return Ok(a),
            Err(lamp_client::AttachError::DaemonNotRunning { .. })
                if start.elapsed() < wait && !stop_requested() =>
            {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            Err(e) => return Err(e.into()),
        }
    }
}
