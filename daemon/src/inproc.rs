//! A daemon on a thread of this process, for `lampd demo` and `lampd bench ipc`: the
//! real serve loop over real shared memory, isolated in its own namespace, iceoryx2
//! prefix and temporary root folder, stopped and cleaned up on drop.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, anyhow};
use lamp_client::IpcSettings;

use crate::config::ServeConfig;
use crate::serve::{ServeSummary, serve};

/// A serve loop running on its own thread.
pub struct InProcessDaemon {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<anyhow::Result<ServeSummary>>>,
    settings: IpcSettings,
    _root: tempfile::TempDir,
}

impl InProcessDaemon {
    /// Starts `config` with its `[ipc]` replaced by a fresh namespace `tag/<pid>`, a
    /// fresh prefix and a temporary root; returns once it serves.
    pub fn start(mut config: ServeConfig, tag: &str) -> anyhow::Result<InProcessDaemon> {
        let root = tempfile::Builder::new()
            .prefix("lampd-")
            .tempdir()
            .context("creating a temporary iceoryx2 root")?;
        let pid = std::process::id();
        config.ipc.namespace = format!("{tag}/{pid}");
        config.ipc.iceoryx_prefix = format!("l{tag}{pid}_");
        config.ipc.iceoryx_root = format!("{}/", root.path().display());
        let settings = config.ipc_settings();
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = crossbeam_channel::bounded(1);
        let thread_stop = stop.clone();
        let handle = std::thread::Builder::new()
            .name("lampd-ipc".into())
            .spawn(move || serve(&config, &thread_stop, Some(&ready_tx)))
            .context("spawning the daemon thread")?;
        let mut daemon = InProcessDaemon {
            stop,
            handle: Some(handle),
            settings,
            _root: root,
        };
        if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
            let e = daemon.stop().err().unwrap_or_else(|| anyhow!("no error"));
            return Err(e.context("the daemon did not come up"));
        }
        Ok(daemon)
    }

    /// The settings clients attach with.
    pub fn settings(&self) -> &IpcSettings {
        &self.settings
    }

    /// Stops the loop and returns what it did.
    pub fn stop(&mut self) -> anyhow::Result<ServeSummary> {
        self.stop.store(true, Ordering::SeqCst);
        match self.handle.take() {
            Some(h) => h
                .join()
                .map_err(|_| anyhow!("the daemon thread panicked"))?,
            None => Err(anyhow!("the daemon was already stopped")),
        }
    }
}

impl Drop for InProcessDaemon {
    fn drop(&mut self) {
        if self.handle.is_some() {
            let _ = self.stop();
        }
        if let Some(prefix) = &self.settings.iceoryx_prefix
            && let Ok(entries) = std::fs::read_dir("/dev/shm")
        {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(prefix.as_str()) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}
