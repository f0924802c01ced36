//! Writing a synthetic data set in LAMP's shared-map layout (see [`crate::dataset`]).
//!
//! Scenarios come from simulated logs ([`ScenarioGenerator`]), `scenarios_per_log`
//! consecutive 11 s windows each; logs take the maps in turn. A whole log goes to one
//! split, and every log has its own time span, so no test (or validation) scenario
//! shares a map region at the same time with a training one: leakage between splits
//! is ruled out the way Argoverse 2 does it, by splitting per log. The split of log `k`
//! is fixed by `k mod 10` (1 val, 2 test, the others train), so even small sets have
//! all three splits.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use lamp_map::{LaneGraph, MapError, SyntheticMapConfig, SyntheticMapError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::av2_parquet::{ScenarioWriter, WriteScenarioError};
use crate::dataset::{
    MANIFEST_FILE, MANIFEST_FORMAT, Manifest, ManifestMap, ManifestScenario, Split,
};
use crate::generate::{LogInfo, ObservationConfig, ScenarioGenerator};
use crate::traffic::{TrafficConfig, TrafficError, TrafficMap};

/// Where a map of a synthetic data set comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum MapSource {
    /// An Argoverse 2 map JSON file.
    File(PathBuf),
    /// A generated map: a generator config and its seed.
    Synthetic {
        /// Generator config.
        config: SyntheticMapConfig,
        /// Generator seed.
        seed: u64,
    },
}

impl MapSource {
    /// Parses a `--maps` item: `synthetic`, `synthetic:SEED`, `synthetic:CONFIG.toml:SEED`,
    /// or a path to an AV2 map JSON file.
    pub fn parse(text: &str) -> Result<MapSource, String> {
        let Some(rest) = text.strip_prefix("synthetic") else {
            return Ok(MapSource::File(PathBuf::from(text)));
        };
        let parts: Vec<&str> = rest
            .strip_prefix(':')
            .map(|r| r.split(':').collect())
            .unwrap_or_default();
        let (config, seed) = match parts.as_slice() {
            [] => (SyntheticMapConfig::default(), lamp_map::DEFAULT_MAP_SEED),
            [seed] => (SyntheticMapConfig::default(), parse_seed(seed)?),
            [file, seed] => {
                let text =
                    std::fs::read_to_string(file).map_err(|e| format!("map config {file}: {e}"))?;
                let config = SyntheticMapConfig::from_toml_str(&text)
                    .map_err(|e| format!("map config {file}: {e}"))?;
                (config, parse_seed(seed)?)
            }
            _ => {
                return Err(format!(
                    "`{text}`: expected synthetic, synthetic:SEED or synthetic:CONFIG.toml:SEED"
                ));
            }
        };
        Ok(MapSource::Synthetic { config, seed })
    }

    /// A short name for the map (file stem, or `synthetic_<seed>`).
    pub fn name(&self) -> String {
        match self {
            MapSource::File(p) => p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "map".to_string()),
            MapSource::Synthetic { seed, .. } => format!("synthetic_{seed}"),
        }
    }
}

fn parse_seed(text: &str) -> Result<u64, String> {
    text.parse()
        .map_err(|_| format!("`{text}` is not a seed (an unsigned integer)"))
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    /// The maps, used by the logs in turn.
    pub maps: Vec<MapSource>,
    /// Scenarios in all.
    pub scenarios: usize,
    /// Seed of everything random.
    pub seed: u64,
    /// Consecutive scenarios cut from one log.
    pub scenarios_per_log: usize,
    /// Traffic parameters.
    pub traffic: TrafficConfig,
    /// Sensor and tracker model.
    pub observation: ObservationConfig,
}

/// What went wrong writing a data set.
#[derive(Debug, thiserror::Error)]
pub enum WriteDatasetError {
    /// No map was given, or no scenario asked for.
    #[error("data set spec: {0}")]
    Spec(String),
    /// A map file could not be read (the map error names the file).
    #[error("{source}")]
    Map {
        /// The map file.
        path: PathBuf,
        /// The cause.
        source: MapError,
    },
    /// A synthetic map could not be generated.
    #[error("synthetic map {name}: {source}")]
    Synthetic {
        /// The map's name.
        name: String,
        /// The cause.
        source: SyntheticMapError,
    },
    /// Traffic could not run on a map.
    #[error("map {name}: {source}")]
    Traffic {
        /// The map's name.
        name: String,
        /// The cause.
        source: TrafficError,
    },
    /// A file or folder could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A scenario file could not be written.
    #[error(transparent)]
    Scenario(#[from] WriteScenarioError),
}

/// The split of log `k` (see the module docs).
pub fn split_of_log(k: usize) -> Split {
    match k % 10 {
        1 => Split::Val,
        2 => Split::Test,
        _ => Split::Train,
    }
}

/// First time stamp of log `k`: logs are a day apart, from 2024-01-01 (a multiple of
/// 1 ms, exact as a double).
fn log_start(k: usize) -> i64 {
    1_704_067_200_000_000_000 + k as i64 * 86_400_000_000_000
}

/// Writes a synthetic data set under `out` and returns its manifest (also written to
/// `out/lamp_dataset.json`). `progress` is called after each scenario with the count
/// so far. Deterministic for a spec: the same spec writes the same files.
pub fn write_dataset(
    spec: &DatasetSpec,
    out: &Path,
    mut progress: impl FnMut(usize),
) -> Result<Manifest, WriteDatasetError> {
    if spec.maps.is_empty() {
        return Err(WriteDatasetError::Spec("no map given".into()));
    }
    if spec.scenarios_per_log == 0 {
        return Err(WriteDatasetError::Spec(
            "scenarios_per_log must be at least 1".into(),
        ));
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| WriteDatasetError::Io { path, source }
    };
    let maps_dir = out.join("maps");
    std::fs::create_dir_all(&maps_dir).map_err(io(&maps_dir))?;
    let mut prepared: Vec<(ManifestMap, Arc<TrafficMap>)> = Vec::new();
    for (i, source) in spec.maps.iter().enumerate() {
        let mut name = source.name();
        if prepared.iter().any(|(m, _)| m.name == name) {
            name = format!("{name}_{i}");
        }
        let graph = match source {
            MapSource::File(path) => {
                LaneGraph::load_av2(path).map_err(|source| WriteDatasetError::Map {
                    path: path.clone(),
                    source,
                })?
            }
            MapSource::Synthetic { config, seed } => {
                config
                    .generate(*seed)
                    .map_err(|source| WriteDatasetError::Synthetic {
                        name: name.clone(),
                        source,
                    })?
            }
        };
        let file = format!("maps/{name}.json");
        let path = out.join(&file);
        match source {
            MapSource::File(src) => std::fs::copy(src, &path).map(|_| ()),
            MapSource::Synthetic { .. } => std::fs::write(&path, graph.to_av2_json()),
        }
        .map_err(io(&path))?;
        let tmap = Arc::new(TrafficMap::new(
            Arc::new(graph),
            &spec.traffic,
            spec.seed ^ i as u64,
        ));
        prepared.push((
            ManifestMap {
                name,
                file,
                map_id: i as u32 + 1,
            },
            tmap,
        ));
    }
    let mut writer = ScenarioWriter::new();
    let mut seeds = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut scenarios = Vec::with_capacity(spec.scenarios);
    let mut log = 0usize;
    while scenarios.len() < spec.scenarios {
        let (map, tmap) = &prepared[log % prepared.len()];
        let split = split_of_log(log);
        let log_seed: u64 = seeds.random();
        let log_id = crate::generate::random_uuid(&mut ChaCha8Rng::seed_from_u64(log_seed));
        let info = LogInfo {
            log_id: log_id.clone(),
            city: map.name.clone(),
            map_id: Some(u64::from(map.map_id)),
            start_timestamp: log_start(log),
        };
        let mut generator = ScenarioGenerator::new(
            tmap.clone(),
            spec.traffic.clone(),
            spec.observation.clone(),
            log_seed,
            info,
        )
        .map_err(|source| WriteDatasetError::Traffic {
            name: map.name.clone(),
            source,
        })?;
        let left = spec.scenarios - scenarios.len();
        for _ in 0..spec.scenarios_per_log.min(left) {
            let scenario = generator.next_scenario();
            let rel = format!(
                "{}/{}/scenario_{}.parquet",
                split.as_str(),
                scenario.scenario_id,
                scenario.scenario_id
            );
            let path = out.join(&rel);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(io(dir))?;
            }
            writer.write(&scenario, &path)?;
            scenarios.push(ManifestScenario {
                scenario_id: scenario.scenario_id.clone(),
                file: rel,
                split,
                map: map.name.clone(),
                log_id: log_id.clone(),
                start_timestamp: scenario.start_timestamp,
                end_timestamp: scenario.end_timestamp,
            });
            progress(scenarios.len());
        }
        log += 1;
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT.to_string(),
        seed: spec.seed,
        maps: prepared.into_iter().map(|(m, _)| m).collect(),
        scenarios,
    };
    let path = out.join(MANIFEST_FILE);
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| WriteDatasetError::Io {
        path: path.clone(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(manifest)
}

/// Pairs of (test or val scenario, train scenario) that share a map and overlap in time.
pub fn split_leaks(manifest: &Manifest) -> Vec<(String, String)> {
    let mut leaks = Vec::new();
    for a in manifest
        .scenarios
        .iter()
        .filter(|s| s.split != Split::Train)
    {
        for b in manifest
            .scenarios
            .iter()
            .filter(|s| s.split == Split::Train)
        {
            let overlap =
                a.start_timestamp <= b.end_timestamp && b.start_timestamp <= a.end_timestamp;
            if a.map == b.map && (overlap || a.log_id == b.log_id) {
                leaks.push((a.scenario_id.clone(), b.scenario_id.clone()));
            }
        }
    }
    leaks
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Dataset;

    fn spec(seed: u64) -> DatasetSpec {
        DatasetSpec {
            maps: vec![
                MapSource::parse("synthetic:7").unwrap(),
                MapSource::parse("synthetic:8").unwrap(),
            ],
            scenarios: 22,
            seed,
            scenarios_per_log: 4,
            traffic: TrafficConfig::default(),
            observation: ObservationConfig::default(),
        }
    }

    fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    out.push((
                        p.strip_prefix(dir).unwrap().to_path_buf(),
                        std::fs::read(&p).unwrap(),
                    ));
                }
            }
        }
        out.sort();
        out
    }

    #[test]
    fn deterministic_split_without_leaks_and_readable() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let mut calls = 0;
        let manifest = write_dataset(&spec(3), a.path(), |_| calls += 1).unwrap();
        assert_eq!(calls, 22);
        write_dataset(&spec(3), b.path(), |_| {}).unwrap();
        assert_eq!(files(a.path()), files(b.path()), "same seed, same bytes");
        assert_eq!(manifest.scenarios.len(), 22);
        for split in Split::ALL {
            assert!(
                manifest.scenarios.iter().any(|s| s.split == split),
                "{split:?} present"
            );
        }
        assert!(split_leaks(&manifest).is_empty());
        let ds = Dataset::open(a.path()).unwrap();
        assert_eq!(ds.len(), 22);
        let loaded: Vec<_> = ds.iter().collect::<Result<_, _>>().unwrap();
        assert!(
            loaded
                .iter()
                .all(|l| l.entry.map_id >= 1 && !l.map.lanes().is_empty())
        );
        let test_only = Dataset::open(&a.path().join("test")).unwrap();
        assert!(
            test_only
                .entries()
                .iter()
                .all(|e| e.split == Some(Split::Test))
        );
        let other = tempfile::tempdir().unwrap();
        let m2 = write_dataset(&spec(4), other.path(), |_| {}).unwrap();
        assert_ne!(
            m2.scenarios[0].scenario_id,
            manifest.scenarios[0].scenario_id
        );
    }

    #[test]
    fn leak_check_finds_a_shared_log() {
        let mut manifest = Manifest {
            format: MANIFEST_FORMAT.into(),
            seed: 0,
            maps: vec![],
            scenarios: vec![],
        };
        for (id, split, start) in [("a", Split::Train, 0), ("b", Split::Test, 5)] {
            manifest.scenarios.push(ManifestScenario {
                scenario_id: id.into(),
                file: String::new(),
                split,
                map: "m".into(),
                log_id: id.into(),
                start_timestamp: start,
                end_timestamp: start + 10,
            });
        }
        assert_eq!(split_leaks(&manifest).len(), 1);
    }
}
