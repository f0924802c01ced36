//! The serve configuration: `configs/default.toml` is compiled in as the defaults, and a
//! config file found by the documented lookup order is laid over it key by key.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use lamp_client::IpcSettings;
use serde::Deserialize;

/// The built-in defaults: `configs/default.toml`, word for word.
pub const DEFAULT_TOML: &str = include_str!("../../configs/default.toml");

/// Environment variable naming a config file (lookup step 2).
pub const CONFIG_ENV: &str = "LAMP_CONFIG";
/// Config file looked for in the current directory (lookup step 3).
pub const LOCAL_CONFIG: &str = "lampd.toml";

/// Largest `[validation] max_capture_lead_ms` accepted: 10 s.
pub const MAX_CAPTURE_LEAD_MS: u64 = 10_000;
/// Largest config file read, bytes (the commented default is under 4 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// Most scene publishers, prediction readers, queued scenes, buffered or borrowed sets
/// per reader, and nodes a config may ask for (each sizes shared memory: a scene is
/// 155 KB, a set 360 KB, so these keep the daemon's segments under a few GB).
pub const MAX_IPC_CAPACITY: [(&str, usize); 6] = [
    ("max_scene_publishers", 64),
    ("max_prediction_readers", 64),
    ("scene_queue", 64),
    ("reader_buffer", 16),
    ("reader_max_borrowed", 16),
    ("max_nodes", 1024),
];
/// Longest `[serve] heartbeat_ms` accepted: one minute.
pub const MAX_HEARTBEAT_MS: u64 = 60_000;
/// Largest `[validation] max_speed_mps` accepted.
pub const MAX_SPEED_BOUND_MPS: f32 = 1.0e4;
/// Largest `[validation] max_coordinate_m` accepted (the map's bound).
pub const MAX_COORDINATE_BOUND_M: f32 = 1.0e7;
/// Longest config string (namespace, prefix, paths, predictor name), bytes.
pub const MAX_CONFIG_STRING: usize = 4096;

/// The whole serve configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeConfig {
    /// `[ipc]`: namespace, iceoryx2 isolation and service capacities.
    pub ipc: IpcConfig,
    /// `[serve]`: loop mode, workers, heartbeat.
    pub serve: LoopConfig,
    /// `[predictor]`: what predicts.
    pub predictor: PredictorConfig,
    /// `[validation]`: plausibility bounds.
    pub validation: ValidationConfig,
    /// `[map]`: the HD map.
    pub map: MapConfig,
}

/// `[ipc]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IpcConfig {
    /// Service namespace.
    pub namespace: String,
    /// iceoryx2 file prefix ("" for iceoryx2's default).
    pub iceoryx_prefix: String,
    /// iceoryx2 root folder ("" for iceoryx2's default).
    pub iceoryx_root: String,
    /// Most scene publishers.
    pub max_scene_publishers: usize,
    /// Most prediction readers.
    pub max_prediction_readers: usize,
    /// Scenes queued for the daemon before the oldest is overwritten unseen.
    pub scene_queue: usize,
    /// Sets buffered per reader.
    pub reader_buffer: usize,
    /// Sets one reader may hold at once.
    pub reader_max_borrowed: usize,
    /// Most nodes per service.
    pub max_nodes: usize,
}

impl IpcConfig {
    /// The capacities [`MAX_IPC_CAPACITY`] bounds, in its order.
    pub fn capacities(&self) -> [usize; 6] {
        [
            self.max_scene_publishers,
            self.max_prediction_readers,
            self.scene_queue,
            self.reader_buffer,
            self.reader_max_borrowed,
            self.max_nodes,
        ]
    }
}

/// How the IPC thread waits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LoopMode {
    /// Sleep on a WaitSet.
    Event,
    /// Spin.
    BusyPoll,
}

impl LoopMode {
    /// The code carried in `DaemonStatus::mode`.
    pub fn code(self) -> u32 {
        match self {
            LoopMode::Event => 0,
            LoopMode::BusyPoll => 1,
        }
    }
}

impl std::str::FromStr for LoopMode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<LoopMode> {
        match s {
            "event" => Ok(LoopMode::Event),
            "busy-poll" => Ok(LoopMode::BusyPoll),
            other => bail!("unknown mode {other:?}: use \"event\" or \"busy-poll\""),
        }
    }
}

/// `[serve]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    /// Event or busy-poll.
    pub mode: LoopMode,
    /// Worker threads (0: inline).
    pub workers: usize,
    /// Heartbeat period, ms.
    pub heartbeat_ms: u64,
}

/// `[predictor]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictorConfig {
    /// Predictor name, see `predictors::build_predictor`.
    pub name: String,
    /// Checkpoint (`.bpk`) for a learned predictor; "" serves the one built into lampd.
    pub model: String,
    /// Model config (TOML) of that checkpoint; "" for lamp-s (`lamp`) or mtr-s (`mtr`).
    #[serde(default)]
    pub model_config: String,
    /// Weight of lane following's modes in a learned predictor's (0 to 1); absent: the
    /// model config's `lane_following_weight`.
    #[serde(default)]
    pub lane_following_weight: Option<f32>,
}

/// `[validation]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationConfig {
    /// Fastest plausible speed, m/s.
    pub max_speed_mps: f32,
    /// Largest plausible |coordinate|, m.
    pub max_coordinate_m: f32,
    /// How far a scene's capture time may be ahead of the daemon's `CLOCK_MONOTONIC`, ms.
    pub max_capture_lead_ms: u64,
}

/// `[map]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapConfig {
    /// Map file ("" for none).
    pub file: String,
}

/// Lays `over` onto `base`, table by table (values of `over` win).
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

impl ServeConfig {
    /// The built-in defaults.
    pub fn builtin() -> ServeConfig {
        Self::from_toml_str(DEFAULT_TOML, "built-in configs/default.toml")
            .unwrap_or_else(|e| panic!("the built-in default config is broken: {e:#}"))
    }

    /// Parses `text` (from `origin`, for messages) laid over the built-in defaults.
    pub fn from_toml_str(text: &str, origin: &str) -> anyhow::Result<ServeConfig> {
        let mut base: toml::Table =
            toml::from_str(DEFAULT_TOML).context("parsing the built-in default config")?;
        let over: toml::Table =
            toml::from_str(text).with_context(|| format!("parsing config {origin}"))?;
        merge(&mut base, over);
        let config: ServeConfig = toml::Value::Table(base)
            .try_into()
            .with_context(|| format!("config {origin}"))?;
        config.check().with_context(|| format!("config {origin}"))?;
        Ok(config)
    }

    /// Reads a config file laid over the built-in defaults.
    pub fn from_file(path: &Path) -> anyhow::Result<ServeConfig> {
        use std::io::Read;
        let reading = || format!("reading config file {}", path.display());
        let mut bytes = Vec::new();
        std::fs::File::open(path)
            .with_context(reading)?
            .take(MAX_CONFIG_BYTES + 1)
            .read_to_end(&mut bytes)
            .with_context(reading)?;
        if bytes.len() as u64 > MAX_CONFIG_BYTES {
            bail!(
                "config file {} is larger than {MAX_CONFIG_BYTES} bytes",
                path.display()
            );
        }
        let text = String::from_utf8(bytes).map_err(|e| {
            anyhow::anyhow!(
                "config file {} is not UTF-8 (byte {})",
                path.display(),
                e.utf8_error().valid_up_to()
            )
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Finds and loads the config by the lookup order: `explicit`, then `$LAMP_CONFIG`,
    /// then `./lampd.toml`, then the built-in defaults. Returns where it came from.
    pub fn load(explicit: Option<&Path>) -> anyhow::Result<(ServeConfig, String)> {
        if let Some(path) = explicit {
            return Ok((Self::from_file(path)?, path.display().to_string()));
        }
        if let Some(env) = std::env::var_os(CONFIG_ENV).filter(|v| !v.is_empty()) {
            let path = PathBuf::from(env);
            let config = Self::from_file(&path).with_context(|| format!("(from ${CONFIG_ENV})"))?;
            return Ok((config, path.display().to_string()));
        }
        let local = Path::new(LOCAL_CONFIG);
        if local.is_file() {
            return Ok((Self::from_file(local)?, LOCAL_CONFIG.to_string()));
        }
        Ok((Self::builtin(), "built-in defaults".to_string()))
    }

    /// Checks values serde cannot.
    pub fn check(&self) -> anyhow::Result<()> {
        lamp_shared::ServiceNames::new(&self.ipc.namespace).context("[ipc] namespace")?;
        if self.ipc.max_scene_publishers == 0 || self.ipc.max_prediction_readers == 0 {
            bail!("[ipc] max_scene_publishers and max_prediction_readers must be at least 1");
        }
        if self.ipc.scene_queue < 2 {
            bail!(
                "[ipc] scene_queue = {} must be at least 2 (the daemon holds one scene while the next arrives)",
                self.ipc.scene_queue
            );
        }
        if self.ipc.reader_buffer == 0 || self.ipc.reader_max_borrowed == 0 {
            bail!("[ipc] reader_buffer and reader_max_borrowed must be at least 1");
        }
        if self.ipc.max_nodes < 2 + self.serve.workers {
            bail!(
                "[ipc] max_nodes = {} is too small for {} workers",
                self.ipc.max_nodes,
                self.serve.workers
            );
        }
        let ipc = &self.ipc;
        for ((key, max), value) in MAX_IPC_CAPACITY.iter().zip(ipc.capacities()) {
            if value > *max {
                bail!("[ipc] {key} = {value} is over {max}");
            }
        }
        for (key, value) in [
            ("[ipc] namespace", &ipc.namespace),
            ("[ipc] iceoryx_prefix", &ipc.iceoryx_prefix),
            ("[ipc] iceoryx_root", &ipc.iceoryx_root),
            ("[predictor] name", &self.predictor.name),
            ("[predictor] model", &self.predictor.model),
            ("[predictor] model_config", &self.predictor.model_config),
            ("[map] file", &self.map.file),
        ] {
            if value.len() > MAX_CONFIG_STRING {
                bail!(
                    "{key} is {} bytes long, over {MAX_CONFIG_STRING}",
                    value.len()
                );
            }
        }
        if self.serve.heartbeat_ms > MAX_HEARTBEAT_MS {
            bail!(
                "[serve] heartbeat_ms = {} is over {MAX_HEARTBEAT_MS}",
                self.serve.heartbeat_ms
            );
        }
        let v = &self.validation;
        if v.max_speed_mps > MAX_SPEED_BOUND_MPS || v.max_coordinate_m > MAX_COORDINATE_BOUND_M {
            bail!(
                "[validation] max_speed_mps = {} or max_coordinate_m = {} is over {MAX_SPEED_BOUND_MPS} or {MAX_COORDINATE_BOUND_M}",
                v.max_speed_mps,
                v.max_coordinate_m
            );
        }
        if self.serve.workers > 64 {
            bail!("[serve] workers = {} is over 64", self.serve.workers);
        }
        if self.serve.heartbeat_ms == 0 {
            bail!("[serve] heartbeat_ms must be at least 1");
        }
        if !(self.validation.max_speed_mps > 0.0 && self.validation.max_coordinate_m > 0.0) {
            bail!("[validation] bounds must be positive");
        }
        if self.validation.max_capture_lead_ms > MAX_CAPTURE_LEAD_MS {
            bail!(
                "[validation] max_capture_lead_ms = {} is over {MAX_CAPTURE_LEAD_MS} (a margin that wide lets one badly stamped scene refuse its publisher's next ones for that long)",
                self.validation.max_capture_lead_ms
            );
        }
        if let Some(w) = self.predictor.lane_following_weight
            && !(0.0..=1.0).contains(&w)
        {
            bail!("[predictor] lane_following_weight = {w} must be between 0 and 1");
        }
        Ok(())
    }

    /// The client-side view of `[ipc]` (the same settings clients must use).
    pub fn ipc_settings(&self) -> IpcSettings {
        let non_empty = |s: &str| (!s.is_empty()).then(|| s.to_string());
        IpcSettings {
            namespace: self.ipc.namespace.clone(),
            iceoryx_prefix: non_empty(&self.ipc.iceoryx_prefix),
            iceoryx_root: non_empty(&self.ipc.iceoryx_root),
        }
    }

    /// The validation bounds.
    pub fn validation_limits(&self) -> lamp_shared::ValidationLimits {
        lamp_shared::ValidationLimits {
            max_speed_mps: self.validation.max_speed_mps,
            max_coordinate_m: self.validation.max_coordinate_m,
            max_capture_lead_ns: self
                .validation
                .max_capture_lead_ms
                .saturating_mul(1_000_000),
        }
    }
}

/// The check behind the `cargo fuzz` target `serve_config` of `fuzz/` (libFuzzer,
/// nightly), replayed over the committed corpus by `cargo test -p lamp-daemon`: `data`
/// as a config file's text must give a config or an error, never a panic, and a config
/// accepted must hold every bound [`ServeConfig::check`] promises.
pub fn fuzz_check_config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(config) = ServeConfig::from_toml_str(text, "<fuzz>") else {
        return;
    };
    assert!(config.check().is_ok());
    for ((key, max), value) in MAX_IPC_CAPACITY.iter().zip(config.ipc.capacities()) {
        assert!(value >= 1 && value <= *max, "{key} = {value}");
    }
    assert!((1..=MAX_HEARTBEAT_MS).contains(&config.serve.heartbeat_ms));
    let limits = config.validation_limits();
    assert!(limits.max_speed_mps > 0.0 && limits.max_speed_mps <= MAX_SPEED_BOUND_MPS);
    assert!(limits.max_coordinate_m > 0.0 && limits.max_coordinate_m <= MAX_COORDINATE_BOUND_M);
    assert!(limits.max_capture_lead_ns <= MAX_CAPTURE_LEAD_MS * 1_000_000);
    let _ = config.ipc_settings();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_defaults_parse_and_are_sensible() {
        let c = ServeConfig::builtin();
        assert_eq!(c.ipc.namespace, "lamp");
        assert_eq!(c.serve.mode, LoopMode::Event);
        assert_eq!(c.predictor.name, "lamp");
        assert_eq!(c.map.file, "");
        assert!(
            c.ipc.scene_queue >= 4,
            "a shallow scene queue loses scenes uncounted"
        );
        assert_eq!(c.ipc_settings().iceoryx_prefix, None);
    }

    #[test]
    fn a_file_overrides_only_what_it_sets() {
        let c = ServeConfig::from_toml_str(
            "[serve]\nmode = \"busy-poll\"\n[ipc]\nnamespace = \"t/x\"\n",
            "test",
        )
        .unwrap();
        assert_eq!(c.serve.mode, LoopMode::BusyPoll);
        assert_eq!(c.ipc.namespace, "t/x");
        assert_eq!(c.serve.workers, ServeConfig::builtin().serve.workers);
        assert_eq!(c.predictor, ServeConfig::builtin().predictor);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let e = ServeConfig::from_toml_str("[serve]\nworkerz = 3\n", "test").unwrap_err();
        assert!(format!("{e:#}").contains("workerz"), "{e:#}");
        let e = ServeConfig::from_toml_str("[serve]\nmode = \"fast\"\n", "test").unwrap_err();
        assert!(format!("{e:#}").contains("fast"), "{e:#}");
        let e = ServeConfig::from_toml_str("[ipc]\nnamespace = \"a b\"\n", "test").unwrap_err();
        assert!(format!("{e:#}").contains("namespace"), "{e:#}");
        assert!(ServeConfig::from_toml_str("[serve]\nheartbeat_ms = 0\n", "test").is_err());
        let e = ServeConfig::from_toml_str("[validation]\nmax_capture_lead_ms = 3600000\n", "test")
            .unwrap_err();
        assert!(format!("{e:#}").contains("max_capture_lead_ms"), "{e:#}");
        let e = ServeConfig::from_toml_str("[ipc]\nscene_queue = 1\n", "test").unwrap_err();
        assert!(format!("{e:#}").contains("scene_queue"), "{e:#}");
        let e = ServeConfig::from_toml_str("[predictor]\nlane_following_weight = -0.5\n", "test")
            .unwrap_err();
        assert!(format!("{e:#}").contains("lane_following_weight"), "{e:#}");
        let c = ServeConfig::from_toml_str("[predictor]\nlane_following_weight = 0.5\n", "test")
            .unwrap();
        assert_eq!(c.predictor.lane_following_weight, Some(0.5));
    }

    #[test]
    fn absurd_capacities_and_bounds_are_refused_naming_the_key() {
        for (text, key) in [
            ("[ipc]\nscene_queue = 1000000000000\n", "scene_queue"),
            (
                "[ipc]\nmax_scene_publishers = 100000\n",
                "max_scene_publishers",
            ),
            (
                "[ipc]\nmax_prediction_readers = 100000\n",
                "max_prediction_readers",
            ),
            ("[ipc]\nreader_buffer = 1000000\n", "reader_buffer"),
            (
                "[ipc]\nreader_max_borrowed = 1000000\n",
                "reader_max_borrowed",
            ),
            ("[ipc]\nmax_nodes = 18446744073709551615\n", "max_nodes"),
            (
                "[serve]\nheartbeat_ms = 18446744073709551615\n",
                "heartbeat_ms",
            ),
            ("[validation]\nmax_coordinate_m = inf\n", "max_coordinate_m"),
            ("[validation]\nmax_speed_mps = 1e30\n", "max_speed_mps"),
            ("[validation]\nmax_speed_mps = nan\n", "[validation]"),
        ] {
            let e = ServeConfig::from_toml_str(text, "test").unwrap_err();
            assert!(format!("{e:#}").contains(key), "{text}: {e:#}");
        }
        let long = format!("[map]\nfile = \"{}\"\n", "m".repeat(MAX_CONFIG_STRING + 1));
        let e = ServeConfig::from_toml_str(&long, "test").unwrap_err();
        assert!(format!("{e:#}").contains("[map] file"), "{e:#}");
    }

    #[test]
    fn huge_or_cut_config_files_are_errors_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.toml");
        let mut text = "[serve]\nworkers = 1\n".to_string();
        text.push_str(&"# padding\n".repeat((MAX_CONFIG_BYTES / 10) as usize + 1));
        std::fs::write(&big, &text).unwrap();
        let e = ServeConfig::from_file(&big).unwrap_err();
        assert!(format!("{e:#}").contains("big.toml"), "{e:#}");
        let cut = dir.path().join("cut.toml");
        let text = "[predictor]\nname = \"lamp\" # Straße\n";
        let at = text.find('ß').unwrap() + 1;
        std::fs::write(&cut, &text.as_bytes()[..at]).unwrap();
        let e = ServeConfig::from_file(&cut).unwrap_err();
        assert!(format!("{e:#}").contains("cut.toml"), "{e:#}");
    }

    #[test]
    fn an_explicit_file_wins_the_lookup() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.toml");
        std::fs::write(&path, "[predictor]\nname = \"noop\"\n").unwrap();
        let (c, origin) = ServeConfig::load(Some(&path)).unwrap();
        assert_eq!(c.predictor.name, "noop");
        assert!(origin.ends_with("x.toml"));
        assert!(ServeConfig::load(Some(&dir.path().join("missing.toml"))).is_err());
    }
}
