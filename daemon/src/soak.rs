//! `lampd soak`: runs `lampd serve`, one `lamp-sim publish` (or `--publishers N` of them
//! sending alike at once, to show that none starves another) and two `lamp-sim plan`
//! processes for minutes in a private namespace, samples resident memory
//! (`/proc/<pid>/status` VmRSS) and the daemon's heartbeat over time, and reports dropped
//! scenes, publish-to-prediction latency percentiles and memory growth.
//!
//! `lamp-sim` is looked up beside the `lampd` executable (both live in `target/<profile>/`).
//!
//! With `--chaos` the same processes are killed with SIGKILL at random moments (seeded
//! by `--seed`) and restarted while the publishers inject their fault flags, and every
//! scene published is accounted for: see [`crate::chaos`] for what is done, measured and
//! how each scene is put in exactly one row.
//!
//! The soak runs in a namespace of its own (`soak/<pid>`, iceoryx2 prefix and root folder
//! its own too, removed at the end) unless `--namespace`, `--iceoryx-prefix` and
//! `--iceoryx-root` name others (a test's); it removes the shared-memory files of its own
//! prefix only.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use lamp_client::{Attachment, IpcSettings, StatusReader};
use serde::{Deserialize, Serialize};

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct SoakArgs {
    /// TOML file with a `[soak]` section (its values are the defaults of the flags below).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Minutes to run.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Agents per scene.
    #[arg(long)]
    pub agents: Option<usize>,
    /// Scenes per second (each publisher's).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Synthetic publishers sending alike at the same time (1 to 16): the report says how
    /// many of each one's scenes the planners saw answered (with --chaos, how many the
    /// soak's reader saw; the chaos kills one of them at a time).
    #[arg(long)]
    pub publishers: Option<usize>,
    /// Predictor of the daemon (its own default when not given).
    #[arg(long)]
    pub predictor: Option<String>,
    /// Seconds between memory samples.
    #[arg(long)]
    pub sample_s: Option<f64>,
    /// 0: targets are the scored agents of the scenes; k: every k-th agent.
    #[arg(long)]
    pub target_every: Option<usize>,
    /// Write the report as JSON to this file too.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Kill -9 the publisher, a planner and the daemon at random moments, restart them,
    /// inject the publisher's fault flags, and account for every scene (see
    /// `lamp_daemon::chaos`).
    #[arg(long)]
    pub chaos: bool,
    /// Seed of the chaos: its moments, its victims and the fault flags.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Mean seconds from a restart to the next kill.
    #[arg(long)]
    pub chaos_every_s: Option<f64>,
    /// A killed process stays down a random 0 to this many seconds.
    #[arg(long)]
    pub chaos_max_down_s: Option<f64>,
    /// With --chaos: no fault flags (kills only).
    #[arg(long)]
    pub no_faults: bool,
    /// With --chaos: `[ipc] reader_buffer` of the daemon, so the soak's own reader of
    /// every set keeps up on a loaded machine.
    #[arg(long, default_value_t = 16)]
    pub reader_buffer: usize,
    /// Namespace to run in (default: a private `soak/<pid>`).
    #[arg(long)]
    pub namespace: Option<String>,
    /// iceoryx2 file prefix (default: a private one).
    #[arg(long)]
    pub iceoryx_prefix: Option<String>,
    /// iceoryx2 root folder (default: a private temporary folder).
    #[arg(long)]
    pub iceoryx_root: Option<String>,
}

/// The `[soak]` section of a soak config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SoakConfig {
    /// Minutes to run.
    pub minutes: f64,
    /// Agents per scene.
    pub agents: usize,
    /// Scenes per second, each publisher's.
    pub rate_hz: f64,
    /// Synthetic publishers (1 to [`MAX_SOAK_PUBLISHERS`]).
    pub publishers: usize,
    /// Predictor name ("" for the daemon's default).
    pub predictor: String,
    /// Seconds between memory samples.
    pub sample_s: f64,
    /// 0: scored agents are targets; k: every k-th agent.
    pub target_every: usize,
    /// Seed of the chaos (`--chaos`).
    pub seed: u64,
    /// Mean seconds from a restart to the next kill (`--chaos`).
    pub chaos_every_s: f64,
    /// Most seconds a killed process stays down (`--chaos`).
    pub chaos_max_down_s: f64,
}

impl Default for SoakConfig {
    fn default() -> Self {
        SoakConfig {
            minutes: 10.0,
            agents: 64,
            rate_hz: 10.0,
            publishers: 1,
            predictor: String::new(),
            sample_s: 10.0,
            target_every: 0,
            seed: 1,
            chaos_every_s: 15.0,
            chaos_max_down_s: 2.0,
        }
    }
}

/// Most synthetic publishers a soak runs.
pub const MAX_SOAK_PUBLISHERS: usize = 16;

#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct SoakFile {
    soak: SoakConfig,
}

/// One sample over time.
#[derive(Debug, Clone, Serialize)]
struct Sample {
    t_s: f64,
    lampd_rss_kib: u64,
    /// The first publisher's.
    publisher_rss_kib: u64,
    planner1_rss_kib: u64,
    planner2_rss_kib: u64,
    scenes_received: u64,
    scenes_dropped: u64,
    serve_p99_us: f32,
}

/// Attaches to the daemon of `settings`' namespace once it has come up (retrying every
/// `poll` for at most `up`) and waits at most `heartbeat` for its first heartbeat.
pub(crate) fn await_daemon(
    settings: &IpcSettings,
    up: Duration,
    poll: Duration,
    heartbeat: Duration,
) -> anyhow::Result<(Attachment, StatusReader)> {
    let start = Instant::now();
    let (lamp, mut status) = loop {
        let attempt = Attachment::attach_named(settings, "lampd-soak")
            .and_then(|a| a.status_reader().map(|s| (a, s)));
        match attempt {
            Ok(pair) => break pair,
            Err(_) if start.elapsed() < up => std::thread::sleep(poll),
            Err(e) => return Err(e).context("lampd did not come up"),
        }
    };
    status
        .wait_newer(0, heartbeat)
        .context("no heartbeat from lampd")?;
    Ok((lamp, status))
}

/// Resident memory of a process, KiB, from `/proc/<pid>/status` (0 when unreadable).
pub(crate) fn vm_rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.split_whitespace().next().and_then(|n| n.parse().ok()))
        })
        .unwrap_or(0)
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: plain syscall on our own child's pid.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// Waits for a child up to `timeout`, then kills it; its stdout.
fn finish(mut child: Child, timeout: Duration) -> String {
    let start = Instant::now();
    loop {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut out = String::new();
    if let Some(mut s) = child.stdout.take() {
        let _ = s.read_to_string(&mut out);
    }
    out
}

/// The last line of `text` that parses as a JSON object.
fn last_json(text: &str) -> Option<serde_json::Value> {
    text.lines()
        .rev()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.is_object())
}

/// Kills the children on every exit path.
struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            if let Ok(None) = c.try_wait() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

/// Runs the subcommand.
pub fn run(args: SoakArgs) -> anyhow::Result<()> {
    let mut config = match &args.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<SoakFile>(&text)
                .with_context(|| format!("parsing {}", p.display()))?
                .soak
        }
        None => SoakConfig::default(),
    };
    if let Some(v) = args.minutes {
        config.minutes = v;
    }
    if let Some(v) = args.agents {
        config.agents = v;
    }
    if let Some(v) = args.rate {
        config.rate_hz = v;
    }
    if let Some(v) = args.publishers {
        config.publishers = v;
    }
    if let Some(v) = &args.predictor {
        config.predictor = v.clone();
    }
    if let Some(v) = args.sample_s {
        config.sample_s = v;
    }
    if let Some(v) = args.target_every {
        config.target_every = v;
    }
    if let Some(v) = args.seed {
        config.seed = v;
    }
    if let Some(v) = args.chaos_every_s {
        config.chaos_every_s = v;
    }
    if let Some(v) = args.chaos_max_down_s {
        config.chaos_max_down_s = v;
    }
    if !(config.minutes > 0.0 && config.rate_hz > 0.0 && config.sample_s > 0.0) {
        bail!("soak: minutes, rate and sample_s must be positive");
    }
    if !(1..=MAX_SOAK_PUBLISHERS).contains(&config.publishers) {
        bail!(
            "soak: publishers = {} is not 1 to {MAX_SOAK_PUBLISHERS}",
            config.publishers
        );
    }
    let lampd = std::env::current_exe().context("locating lampd")?;
    let sim = lampd.with_file_name("lamp-sim");
    if !sim.is_file() {
        bail!(
            "{} not found: build it (`cargo build -p lamp-sim`)",
            sim.display()
        );
    }
    let pid = std::process::id();
    // Shared-memory files are removed at the end only under a prefix of the soak's own.
    let private_prefix = args.iceoryx_prefix.is_none();
    let root = std::env::temp_dir().join(format!("lamp-soak-{pid}"));
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let settings = IpcSettings {
        namespace: args
            .namespace
            .clone()
            .unwrap_or_else(|| format!("soak/{pid}")),
        iceoryx_prefix: Some(
            args.iceoryx_prefix
                .clone()
                .unwrap_or_else(|| format!("soak{pid}_")),
        ),
        iceoryx_root: Some(
            args.iceoryx_root
                .clone()
                .unwrap_or_else(|| format!("{}/", root.display())),
        ),
    };
    let ns_args = vec![
        "--namespace".to_string(),
        settings.namespace.clone(),
        "--iceoryx-prefix".to_string(),
        settings.iceoryx_prefix.clone().unwrap_or_default(),
        "--iceoryx-root".to_string(),
        settings.iceoryx_root.clone().unwrap_or_default(),
    ];
    let stream_args = vec![
        "--agents".to_string(),
        config.agents.to_string(),
        "--target-every".to_string(),
        config.target_every.to_string(),
    ];
    let result = if args.chaos {
        let chaos = crate::chaos::ChaosSettings {
            seed: config.seed,
            every_s: config.chaos_every_s,
            max_down_s: config.chaos_max_down_s,
            faults: !args.no_faults,
            reader_buffer: args.reader_buffer,
        };
        crate::chaos::run(&config, &chaos, &lampd, &sim, &settings, &ns_args, &root).and_then(
            |report| {
                if let Some(path) = &args.json {
                    std::fs::write(path, serde_json::to_string_pretty(&report)?)
                        .with_context(|| format!("writing {}", path.display()))?;
                }
                Ok(())
            },
        )
    } else {
        soak(
            &config,
            &lampd,
            &sim,
            &settings,
            &ns_args,
            &stream_args,
            &args,
        )
    };
    let _ = std::fs::remove_dir_all(&root);
    if private_prefix && let Ok(entries) = std::fs::read_dir("/dev/shm") {
        let prefix = format!("soak{pid}_");
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    result
}

fn spawn(path: &Path, args: &[String]) -> anyhow::Result<Child> {
    Command::new(path)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {}", path.display()))
}

fn soak(
    config: &SoakConfig,
    lampd: &Path,
    sim: &Path,
    settings: &IpcSettings,
    ns_args: &[String],
    stream_args: &[String],
    args: &SoakArgs,
) -> anyhow::Result<()> {
    let mut serve_args = vec!["serve".to_string()];
    serve_args.extend(ns_args.iter().cloned());
    if !config.predictor.is_empty() {
        serve_args.extend(["--predictor".to_string(), config.predictor.clone()]);
    }
    let mut children = Children(Vec::new());
    let mut daemon = Command::new(lampd);
    daemon
        .args(&serve_args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    children
        .0
        .push(daemon.spawn().context("starting lampd serve")?);
    let (_lamp, mut status) = await_daemon(
        settings,
        Duration::from_secs(60),
        Duration::from_millis(100),
        Duration::from_secs(30),
    )?;
    let seconds = config.minutes * 60.0;
    let mut plan_args = vec!["plan".to_string()];
    plan_args.extend(ns_args.iter().cloned());
    plan_args.extend(stream_args.iter().cloned());
    plan_args.extend([
        "--json".to_string(),
        "--wait-s".to_string(),
        "60".to_string(),
    ]);
    let planner1 = spawn(sim, &plan_args)?;
    let planner2 = spawn(sim, &plan_args)?;
    std::thread::sleep(Duration::from_millis(500));
    let mut pub_args = vec!["publish".to_string()];
    pub_args.extend(ns_args.iter().cloned());
    pub_args.extend(stream_args.iter().cloned());
    pub_args.extend([
        "--rate-hz".to_string(),
        config.rate_hz.to_string(),
        "--duration-s".to_string(),
        seconds.to_string(),
        "--json".to_string(),
    ]);
    let mut publishers = Vec::new();
    for _ in 0..config.publishers {
        publishers.push(Some(spawn(sim, &pub_args)?));
    }
    let publisher_pids: Vec<u32> = publishers.iter().flatten().map(Child::id).collect();
    let pids = [
        children.0[0].id(),
        publisher_pids[0],
        planner1.id(),
        planner2.id(),
    ];
    println!(
        "soak: {:.1} min, {} agents at {} Hz from {} publisher(s); lampd pid {}, publishers {:?}, planners {} {}",
        config.minutes,
        config.agents,
        config.rate_hz,
        config.publishers,
        pids[0],
        publisher_pids,
        pids[2],
        pids[3]
    );
    let start = Instant::now();
    let mut samples: Vec<Sample> = Vec::new();
    let mut next = Duration::from_secs_f64(1.0_f64.min(config.sample_s));
    let mut publisher_outs = vec![String::new(); publishers.len()];
    loop {
        for (publisher, out) in publishers.iter_mut().zip(publisher_outs.iter_mut()) {
            let done = publisher
                .as_mut()
                .is_some_and(|p| matches!(p.try_wait(), Ok(Some(_))));
            if done && let Some(p) = publisher.take() {
                *out = finish(p, Duration::from_secs(5));
            }
        }
        if publishers.iter().all(Option::is_none) {
            break;
        }
        if start.elapsed() >= next {
            let st = status.latest().ok().flatten();
            let s = Sample {
                t_s: start.elapsed().as_secs_f64(),
                lampd_rss_kib: vm_rss_kib(pids[0]),
                publisher_rss_kib: vm_rss_kib(pids[1]),
                planner1_rss_kib: vm_rss_kib(pids[2]),
                planner2_rss_kib: vm_rss_kib(pids[3]),
                scenes_received: st.map_or(0, |s| s.scenes_received),
                scenes_dropped: st.map_or(0, |s| s.scenes_dropped),
                serve_p99_us: st.map_or(0.0, |s| s.serve_latency.p99_us),
            };
            println!(
                "  t {:7.1} s  lampd rss {} KiB  publisher {} KiB  planners {} / {} KiB  scenes {} dropped {} serve p99 {:.0} us",
                s.t_s,
                s.lampd_rss_kib,
                s.publisher_rss_kib,
                s.planner1_rss_kib,
                s.planner2_rss_kib,
                s.scenes_received,
                s.scenes_dropped,
                s.serve_p99_us
            );
            samples.push(s);
            next += Duration::from_secs_f64(config.sample_s);
        }
        if start.elapsed().as_secs_f64() > seconds + 120.0 {
            bail!("a publisher did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // Let the last sets arrive, then stop the planners (they print their summaries).
    std::thread::sleep(Duration::from_secs(1));
    let final_status = status.latest().ok().flatten();
    signal(&planner1, libc::SIGTERM);
    signal(&planner2, libc::SIGTERM);
    let plan1 = last_json(&finish(planner1, Duration::from_secs(10)));
    let plan2 = last_json(&finish(planner2, Duration::from_secs(10)));
    let published: Vec<Option<serde_json::Value>> =
        publisher_outs.iter().map(|o| last_json(o)).collect();
    let published_total = published
        .iter()
        .map(|p| p.as_ref().and_then(|p| p["published"].as_u64()))
        .sum::<Option<u64>>();
    let lampd_end = vm_rss_kib(pids[0]);
    if let Some(d) = children.0.first() {
        signal(d, libc::SIGTERM);
    }
    let daemon_exit = children.0.pop().map(|c| finish(c, Duration::from_secs(10)));
    let _ = daemon_exit;
    // Memory at start: the first sample after 10 % of the run (warm-up done).
    let warm = samples
        .iter()
        .find(|s| s.t_s >= (seconds * 0.1).min(30.0))
        .or(samples.first());
    let rss_start = warm.map_or(0, |s| s.lampd_rss_kib);
    let rss_end = samples.last().map_or(lampd_end, |s| s.lampd_rss_kib);
    let get = |v: &Option<serde_json::Value>, k: &str| v.as_ref().and_then(|v| v.get(k)).cloned();
    let report = serde_json::json!({
        "minutes": config.minutes,
        "agents": config.agents,
        "rate_hz": config.rate_hz,
        "publishers": config.publishers,
        "predictor": if config.predictor.is_empty() { "default" } else { config.predictor.as_str() },
        "published": published_total,
        "published_each": published.iter().map(|p| get(p, "published")).collect::<Vec<_>>(),
        "daemon_scenes_received": final_status.map(|s| s.scenes_received),
        "daemon_scenes_dropped": final_status.map(|s| s.scenes_dropped),
        "daemon_scenes_missed": final_status.map(|s| s.scenes_missed),
        "daemon_scenes_rejected": final_status.map(|s| s.scenes_rejected),
        "daemon_serve_p99_us": final_status.map(|s| s.serve_latency.p99_us),
        "planners": [plan1, plan2],
        "lampd_rss_start_kib": rss_start,
        "lampd_rss_end_kib": rss_end,
        "lampd_rss_growth_kib": rss_end as i64 - rss_start as i64,
        "samples": samples,
    });
    println!("soak report:");
    println!(
        "  published {}  daemon received {}  dropped {}  missed {}  rejected {}",
        report["published"],
        report["daemon_scenes_received"],
        report["daemon_scenes_dropped"],
        report["daemon_scenes_missed"],
        report["daemon_scenes_rejected"]
    );
    for (i, p) in report["planners"]
        .as_array()
        .into_iter()
        .flatten()
        .enumerate()
    {
        println!(
            "  planner {}: count {} dropped {} stale {} errors {}  latency p50 {} us p99 {} us p99.9 {} us max {} us",
            i + 1,
            p["count"],
            p["dropped"],
            p["stale"],
            p["errors"],
            p["p50_us"],
            p["p99_us"],
            p["p999_us"],
            p["max_us"]
        );
        if config.publishers > 1 {
            println!("    answers per publisher: {}", answers_per_publisher(p));
        }
    }
    if let Some(serve_p99) = final_status.map(|s| s.serve_latency.p99_us) {
        println!(
            "  daemon receive to publish p99 {serve_p99:.0} us; end to end p99 against it: {}",
            end_to_end_against(
                report["planners"].as_array().map_or(&[][..], Vec::as_slice),
                f64::from(serve_p99)
            )
        );
    }
    println!(
        "  lampd resident memory: {} KiB after warm-up, {} KiB at the end ({:+} KiB)",
        rss_start,
        rss_end,
        rss_end as i64 - rss_start as i64
    );
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Each planner's end-to-end p99 as a multiple of the daemon's own receive-to-publish
/// p99 in the same run (`1.02 times, 1.03 times`), or `-` where either is missing.
fn end_to_end_against(planners: &[serde_json::Value], serve_p99_us: f64) -> String {
    planners
        .iter()
        .map(|p| match p["p99_us"].as_f64() {
            Some(p99) if serve_p99_us > 0.0 => format!("{:.2} times", p99 / serve_p99_us),
            _ => "-".to_string(),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// A planner summary's answers per publisher (its `streams`), fewest first, as
/// `count (dropped d)` each: one far below the others is a publisher starved.
fn answers_per_publisher(planner: &serde_json::Value) -> String {
    let mut streams: Vec<(u64, u64)> = planner["streams"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|s| {
            (
                s["count"].as_u64().unwrap_or(0),
                s["dropped"].as_u64().unwrap_or(0),
            )
        })
        .collect();
    streams.sort_unstable();
    if streams.is_empty() {
        return "none".to_string();
    }
    streams
        .iter()
        .map(|(count, dropped)| format!("{count} (dropped {dropped})"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_file_parses_and_rss_reads() {
        let f: SoakFile =
            toml::from_str("[soak]\nminutes = 2.0\nagents = 64\nrate_hz = 10.0\n").unwrap();
        assert_eq!(f.soak.minutes, 2.0);
        assert_eq!(f.soak.sample_s, SoakConfig::default().sample_s);
        let f: SoakFile = toml::from_str("[soak]\nseed = 9\nchaos_every_s = 5.0\n").unwrap();
        assert_eq!((f.soak.seed, f.soak.chaos_every_s), (9, 5.0));
        assert_eq!(f.soak.publishers, 1);
        let f: SoakFile = toml::from_str("[soak]\npublishers = 3\n").unwrap();
        assert_eq!(f.soak.publishers, 3);
        assert!(toml::from_str::<SoakFile>("[soak]\nminuts = 2.0\n").is_err());
        assert!(vm_rss_kib(std::process::id()) > 0);
        assert_eq!(
            last_json("x\n{\"a\": 1}\nnot json\n").unwrap()["a"],
            serde_json::json!(1)
        );
        let planner = serde_json::json!({"streams": [
            {"count": 30, "dropped": 1}, {"count": 0, "dropped": 0}]});
        assert_eq!(
            answers_per_publisher(&planner),
            "0 (dropped 0), 30 (dropped 1)"
        );
        assert_eq!(answers_per_publisher(&serde_json::json!({})), "none");
        let planners = [
            serde_json::json!({"p99_us": 30600}),
            serde_json::json!({"count": 0}),
        ];
        assert_eq!(end_to_end_against(&planners, 30000.0), "1.02 times, -");
        assert_eq!(end_to_end_against(&planners[..1], 0.0), "-");
    }
}
