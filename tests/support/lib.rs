//! Support for the end-to-end tests: isolated namespaces, the real binaries, child
//! processes that die with the test, and the line protocol of the helper processes.
//!
//! Each test gets its own [`Namespace`]: a unique LAMP namespace, iceoryx2 file prefix and
//! iceoryx2 root folder (a temporary directory), so tests run in parallel without
//! seeing each other; dropping it removes what iceoryx2 left in `/dev/shm`.
//!
//! Binaries are found beside the test executable (`target/<profile>/deps/x` ->
//! `target/<profile>/lampd`). `cargo test --workspace` builds `lampd` because the
//! lamp-daemon package has an integration test of its own (`daemon/tests/cli.rs`); the
//! helper binaries `lamp-test-publisher` and `lamp-test-planner` belong to this package.
//!
//! ```no_run
//! use lamp_tests::{Namespace, spawn_lampd, wait_for_daemon};
//! let ns = Namespace::new("doc");
//! let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
//! wait_for_daemon(&ns, std::time::Duration::from_secs(20)).unwrap();
//! ```
#![warn(missing_docs)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use lamp_client::{AttachError, Attachment, IpcSettings};

/// The common flags of the helper binaries (the same as `lamp-sim publish` and `plan`).
pub use lamp_sim::IpcArgs;

/// An isolated namespace for one test.
#[derive(Debug)]
pub struct Namespace {
    /// The settings clients use.
    pub settings: IpcSettings,
    dir: tempfile::TempDir,
}

static COUNTER: AtomicU32 = AtomicU32::new(0);

impl Namespace {
    /// A fresh namespace, prefix and root folder; `tag` names the test.
    pub fn new(tag: &str) -> Namespace {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = tempfile::Builder::new()
            .prefix("lamp-e2e-")
            .tempdir()
            .unwrap_or_else(|e| panic!("creating a temporary directory: {e}"));
        Namespace {
            settings: IpcSettings {
                namespace: format!("test/{tag}_{pid}_{n}"),
                iceoryx_prefix: Some(format!("lt{pid}x{n}_")),
                iceoryx_root: Some(format!("{}/", dir.path().display())),
            },
            dir,
        }
    }

    /// The flags that point lampd or a helper binary at this namespace.
    pub fn args(&self) -> Vec<String> {
        let s = &self.settings;
        vec![
            "--namespace".into(),
            s.namespace.clone(),
            "--iceoryx-prefix".into(),
            s.iceoryx_prefix.clone().unwrap_or_default(),
            "--iceoryx-root".into(),
            s.iceoryx_root.clone().unwrap_or_default(),
        ]
    }

    /// The temporary root folder.
    pub fn root(&self) -> &std::path::Path {
        self.dir.path()
    }
}

impl Drop for Namespace {
    fn drop(&mut self) {
        // iceoryx2 keeps shared-memory files named with the prefix in /dev/shm.
        let Some(prefix) = &self.settings.iceoryx_prefix else {
            return;
        };
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(prefix.as_str()) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

/// The path of a binary of the workspace, beside the test executable.
pub fn bin_path(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the test executable")?;
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .context("the test executable has no grandparent directory")?;
    let path = dir.join(name);
    if !path.is_file() {
        bail!(
            "{} not found: build it first (`cargo test --workspace` builds lampd and the \
             test helpers; `cargo build -p lamp-daemon -p lamp-tests` does too)",
            path.display()
        );
    }
    Ok(path)
}

/// A child process that is killed (SIGKILL) and reaped when dropped; its stdout lines
/// arrive on a channel.
#[derive(Debug)]
pub struct Child {
    child: std::process::Child,
    lines: mpsc::Receiver<String>,
    /// The name it was started as.
    pub name: String,
}

impl Child {
    /// Starts `name` (a workspace binary) with `args`.
    pub fn spawn(name: &str, args: &[String]) -> anyhow::Result<Child> {
        let path = bin_path(name)?;
        let mut child = Command::new(&path)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting {}", path.display()))?;
        let stdout = child.stdout.take().context("child stdout")?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Child {
            child,
            lines: rx,
            name: name.to_string(),
        })
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL, then reap.
    pub fn kill9(&mut self) {
        // SAFETY: plain syscall on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGKILL);
        }
        let _ = self.child.wait();
    }

    /// SIGTERM, then wait up to `timeout` for it to exit; its exit status.
    pub fn terminate(&mut self, timeout: Duration) -> anyhow::Result<std::process::ExitStatus> {
        // SAFETY: plain syscall on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status);
            }
            if start.elapsed() > timeout {
                self.kill9();
                bail!("{} did not exit within {timeout:?} of SIGTERM", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for it to exit by itself, up to `timeout` (then kills it and fails).
    pub fn wait_exit(&mut self, timeout: Duration) -> anyhow::Result<std::process::ExitStatus> {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status);
            }
            if start.elapsed() > timeout {
                self.kill9();
                bail!("{} did not exit within {timeout:?}", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The next stdout line, waiting up to `timeout`.
    pub fn next_line(&self, timeout: Duration) -> Option<String> {
        self.lines.recv_timeout(timeout).ok()
    }

    /// Collects stdout lines until `done` says so or `timeout` passes; all lines read.
    pub fn lines_until(
        &self,
        timeout: Duration,
        mut done: impl FnMut(&[String]) -> bool,
    ) -> Vec<String> {
        let start = Instant::now();
        let mut lines = Vec::new();
        while !done(&lines) {
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                break;
            }
            match self.lines.recv_timeout(left) {
                Ok(l) => lines.push(l),
                Err(_) => break,
            }
        }
        lines
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.kill9();
        }
    }
}

/// What a process that ran to its end left: its exit status, stdout and stderr.
#[derive(Debug)]
pub struct Finished {
    /// Exit status.
    pub status: std::process::ExitStatus,
    /// Everything it printed on stdout.
    pub stdout: String,
    /// Everything it printed on stderr.
    pub stderr: String,
}

/// Runs `name` (a workspace binary) with `args` to its end, capturing stdout and stderr;
/// kills it and fails when it runs longer than `timeout`.
pub fn run_to_end(name: &str, args: &[String], timeout: Duration) -> anyhow::Result<Finished> {
    use std::io::Read;
    let path = bin_path(name)?;
    let mut child = Command::new(&path)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", path.display()))?;
    let mut out = child.stdout.take().context("child stdout")?;
    let mut err = child.stderr.take().context("child stderr")?;
    let out_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            bail!("{name} did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Ok(Finished {
        status,
        stdout: out_reader.join().unwrap_or_default(),
        stderr: err_reader.join().unwrap_or_default(),
    })
}

/// Runs `lampd <subcommand>` in `ns` with extra flags to its end (see [`run_to_end`]).
pub fn run_lampd(
    ns: &Namespace,
    subcommand: &str,
    extra: &[&str],
    timeout: Duration,
) -> anyhow::Result<Finished> {
    let mut args = vec![subcommand.to_string()];
    args.extend(ns.args());
    args.extend(extra.iter().map(|s| s.to_string()));
    run_to_end("lampd", &args, timeout)
}

/// Starts the real `lampd serve` in `ns`, with extra flags.
pub fn spawn_lampd(ns: &Namespace, extra: &[&str]) -> anyhow::Result<Child> {
    let mut args = vec!["serve".to_string()];
    args.extend(ns.args());
    args.extend(extra.iter().map(|s| s.to_string()));
    Child::spawn("lampd", &args)
}

/// Starts a helper binary of this package in `ns`, with extra flags.
pub fn spawn_helper(name: &str, ns: &Namespace, extra: &[&str]) -> anyhow::Result<Child> {
    let mut args = ns.args();
    args.extend(extra.iter().map(|s| s.to_string()));
    Child::spawn(name, &args)
}

/// Waits until the daemon of `ns` publishes a heartbeat.
pub fn wait_for_daemon(ns: &Namespace, timeout: Duration) -> anyhow::Result<()> {
    let start = Instant::now();
    loop {
        let attempt = (|| -> Result<bool, AttachError> {
            let lamp = Attachment::attach(&ns.settings)?;
            let mut status = lamp.status_reader()?;
            Ok(status.wait_newer(0, Duration::from_millis(500)).is_ok())
        })();
        match attempt {
            Ok(true) => return Ok(()),
            Ok(false) | Err(AttachError::DaemonNotRunning { .. }) => {}
            Err(e) => return Err(e.into()),
        }
        if start.elapsed() > timeout {
            bail!(
                "lampd in {} did not come up within {timeout:?}",
                ns.settings.namespace
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// One `set ...` line of `lamp-test-planner`, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct SetLine {
    /// Scene sequence answered.
    pub seq: u64,
    /// Scene status code.
    pub scene_status: u32,
    /// Model id.
    pub model: String,
    /// (track id, agent status code, probabilities sum to 1 and 6 finite modes).
    pub agents: Vec<(u64, u8, bool)>,
}

impl SetLine {
    /// Parses `set seq=.. status=.. model=.. agents=id:status:ok,...`.
    pub fn parse(line: &str) -> Option<SetLine> {
        let rest = line.strip_prefix("set ")?;
        let mut seq = None;
        let mut status = None;
        let mut model = None;
        let mut agents = Vec::new();
        for field in rest.split_whitespace() {
            let (k, v) = field.split_once('=')?;
            match k {
                "seq" => seq = v.parse().ok(),
                "status" => status = v.parse().ok(),
                "model" => model = Some(v.to_string()),
                "agents" => {
                    for a in v.split(',').filter(|a| !a.is_empty()) {
                        let mut it = a.split(':');
                        let id = it.next()?.parse().ok()?;
                        let st = it.next()?.parse().ok()?;
                        let ok = it.next()? == "1";
                        agents.push((id, st, ok));
                    }
                }
                _ => {}
            }
        }
        Some(SetLine {
            seq: seq?,
            scene_status: status?,
            model: model?,
            agents,
        })
    }
}

/// Track ids of the synthetic scene of `lamp-test-publisher` with `agents` agents where
/// every `every`-th is a target (the same rule the publisher uses).
pub fn expected_targets(agents: usize, every: usize) -> Vec<u64> {
    (0..agents)
        .filter(|i| i.is_multiple_of(every.max(1)))
        .map(|i| 1000 + i as u64)
        .collect()
}
