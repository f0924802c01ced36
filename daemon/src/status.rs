//! `lampd status`: the live heartbeat of a namespace, for an operator at a terminal.
//!
//! Attaches to the namespace (from the same config lookup as `lampd serve`, flags laid
//! over it), takes the daemon's last heartbeat and waits for a newer one: only a
//! heartbeat sent while it waits proves that a daemon is alive (the status service keeps
//! the last heartbeat of a daemon that died while clients still hold the service). Prints
//! it and exits 0; exits non-zero, saying why, when no daemon answers in time.

use std::time::Duration;

use anyhow::{Context, anyhow};
use lamp_client::{AttachError, Attachment, WaitError};
use lamp_shared::{DaemonErrorCode, DaemonStatus, model_id_str, monotonic_ns};

/// Arguments of `lampd status`.
#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    /// The config file and the namespace flags.
    #[command(flatten)]
    pub ipc: crate::serve::IpcFlags,
    /// How long to wait for a fresh heartbeat, ms.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
    /// Print the heartbeat as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Runs `lampd status`: prints the live heartbeat, or fails when no daemon answers.
pub fn run(args: StatusArgs) -> anyhow::Result<()> {
    let (config, _) = args.ipc.load()?;
    let settings = config.ipc_settings();
    let namespace = settings.namespace.clone();
    let timeout = Duration::from_millis(args.timeout_ms.max(1));
    let status = live_heartbeat(&settings, timeout)
        .with_context(|| format!("no lampd answers in namespace {namespace:?}"))?;
    if args.json {
        println!("{}", to_json(&status));
    } else {
        print!("{}", describe(&namespace, &status));
    }
    Ok(())
}

/// The first heartbeat sent after this call started waiting (up to `timeout`).
pub fn live_heartbeat(
    settings: &lamp_client::IpcSettings,
    timeout: Duration,
) -> anyhow::Result<DaemonStatus> {
    let lamp = Attachment::attach_named(settings, "lampd-status")?;
    let mut reader = match lamp.status_reader() {
        Ok(r) => r,
        Err(e @ AttachError::DaemonNotRunning { .. }) => return Err(e.into()),
        Err(e) => return Err(anyhow!(e).context("opening the status service")),
    };
    let last = reader.latest()?;
    let after = last.map_or(0, |s| s.heartbeat);
    match reader.wait_newer(after, timeout) {
        Ok(s) => Ok(s),
        Err(WaitError::Timeout { .. }) => Err(match last {
            Some(s) => anyhow!(
                "its last heartbeat ({}, from pid {}) is {:.1} s old and none came within {timeout:?}",
                s.heartbeat,
                s.pid,
                age_s(s.time_ns)
            ),
            None => anyhow!("no heartbeat within {timeout:?}"),
        }),
        Err(e) => Err(e.into()),
    }
}

fn age_s(time_ns: u64) -> f64 {
    monotonic_ns().saturating_sub(time_ns) as f64 / 1e9
}

fn error_name(code: u32) -> String {
    match DaemonErrorCode::from_code(code) {
        Some(c) => format!("{c:?}"),
        None => format!("code {code}"),
    }
}

fn mode_name(mode: u32) -> &'static str {
    match mode {
        0 => "event",
        1 => "busy-poll",
        _ => "unknown",
    }
}

/// The heartbeat in words, one topic a line.
pub fn describe(namespace: &str, s: &DaemonStatus) -> String {
    let l = &s.serve_latency;
    let last_error = if s.last_error == DaemonErrorCode::None.code() {
        "none".to_string()
    } else {
        format!(
            "{} ({:.1} s ago)",
            error_name(s.last_error),
            age_s(s.last_error_time_ns)
        )
    };
    format!(
        "lampd in namespace {namespace:?}: alive\n\
         \x20 pid {}  model {}  mode {}  workers {}\n\
         \x20 heartbeat {} ({:.3} s ago)\n\
         \x20 scenes: received {}  published {}  dropped {}  missed {}  rejected {}  agents rejected {}  last sequence {}\n\
         \x20 requests: answered {}  refused {}\n\
         \x20 workers restarted {}  last error {}\n\
         \x20 receive -> publish (us): p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  ({} sets)\n",
        s.pid,
        model_id_str(&s.model_id),
        mode_name(s.mode),
        s.workers,
        s.heartbeat,
        age_s(s.time_ns),
        s.scenes_received,
        s.sets_published,
        s.scenes_dropped,
        s.scenes_missed,
        s.scenes_rejected,
        s.agents_rejected,
        s.last_sequence,
        s.requests_answered,
        s.requests_refused,
        s.worker_restarts,
        last_error,
        l.p50_us,
        l.p99_us,
        l.p999_us,
        l.max_us,
        l.count,
    )
}

/// The heartbeat as JSON.
pub fn to_json(s: &DaemonStatus) -> serde_json::Value {
    let l = &s.serve_latency;
    serde_json::json!({
        "heartbeat": s.heartbeat,
        "age_s": age_s(s.time_ns),
        "pid": s.pid,
        "mode": mode_name(s.mode),
        "workers": s.workers,
        "model_id": model_id_str(&s.model_id),
        "scenes_received": s.scenes_received,
        "sets_published": s.sets_published,
        "scenes_dropped": s.scenes_dropped,
        "scenes_missed": s.scenes_missed,
        "scenes_rejected": s.scenes_rejected,
        "agents_rejected": s.agents_rejected,
        "requests_answered": s.requests_answered,
        "requests_refused": s.requests_refused,
        "last_sequence": s.last_sequence,
        "worker_restarts": s.worker_restarts,
        "last_error": error_name(s.last_error),
        "last_error_age_s": (s.last_error != 0).then(|| age_s(s.last_error_time_ns)),
        "serve_latency_us": {
            "p50": l.p50_us, "p99": l.p99_us, "p999": l.p999_us, "max": l.max_us, "count": l.count,
        },
    })
}
