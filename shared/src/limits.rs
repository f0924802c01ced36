//! Fixed capacities of the wire contract and the time base.

/// Most agents in one scene snapshot.
pub const MAX_AGENTS: usize = 128;
/// Observed states per agent: 5 s at 10 Hz, oldest first; the last is "now".
pub const HISTORY_STEPS: usize = 50;
/// Predicted points per mode: 6 s at 10 Hz, the first is 0.1 s after "now".
pub const FUTURE_STEPS: usize = 60;
/// Trajectories (modes) predicted per target agent.
pub const MODES: usize = 6;
/// Time between two steps, in seconds.
pub const STEP_SECONDS: f32 = 0.1;
/// Time between two steps, in nanoseconds.
pub const STEP_NANOS: u64 = 100_000_000;
