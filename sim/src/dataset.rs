//! Data sets of scenarios with their maps: the Argoverse 2 layout, and LAMP's synthetic
//! layout with shared maps and a manifest.
//!
//! **Argoverse 2 layout** (what the real data set ships): one folder per scenario holding
//! `scenario_<id>.parquet` and its local map `log_map_archive_<id>.json`, the folders
//! grouped under `train/`, `val/` and `test/`. A folder holding the two files directly
//! (such as the sample in `shared/data/av2/forecasting/`) is a one-scenario data set.
//!
//! **LAMP synthetic layout** (what `lamp-sim dataset` writes): the same scenario folders
//! `<split>/<id>/scenario_<id>.parquet`, but the map is shared: `maps/<name>.json` (Argoverse
//! 2 map JSON) referenced from the manifest [`MANIFEST_FILE`] at the root, which also
//! records each scenario's split, sensor log and time span ([`Manifest`]).
//!
//! [`Dataset::open`] accepts either, at the root, at a split folder, at one scenario folder
//! or at one scenario file; a scenario folder with its own `log_map_archive_*.json` uses
//! that map, otherwise the manifest found in the folder or an ancestor names it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use lamp_map::{LaneGraph, MapError};
use serde::{Deserialize, Serialize};

use crate::av2_parquet::{ReadScenarioError, read_scenario};
use crate::scenario::Scenario;

/// File name of the manifest of a LAMP synthetic data set.
pub const MANIFEST_FILE: &str = "lamp_dataset.json";
/// Format tag written in every manifest.
pub const MANIFEST_FORMAT: &str = "lamp-dataset-v1";

/// A data-set split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training scenarios.
    Train,
    /// Validation scenarios.
    Val,
    /// Test scenarios.
    Test,
}

impl Split {
    /// All splits.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The folder name (`train`, `val`, `test`).
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    /// The split of a folder name, `None` for another name.
    pub fn parse(name: &str) -> Option<Split> {
        Split::ALL.into_iter().find(|s| s.as_str() == name)
    }
}

/// One map of a synthetic data set, as listed in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestMap {
    /// Map name (also the `city` of its scenarios).
    pub name: String,
    /// Map file, relative to the data-set root.
    pub file: String,
    /// Map id put into scenes of this map (never 0).
    pub map_id: u32,
}

/// One scenario of a synthetic data set, as listed in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestScenario {
    /// Scenario id.
    pub scenario_id: String,
    /// Scenario parquet file, relative to the data-set root.
    pub file: String,
    /// Its split.
    pub split: Split,
    /// Name of its map in [`Manifest::maps`].
    pub map: String,
    /// The simulated sensor log it was cut from.
    pub log_id: String,
    /// Time of its first step, nanoseconds.
    pub start_timestamp: i64,
    /// Time of its last step, nanoseconds.
    pub end_timestamp: i64,
}

/// The manifest of a LAMP synthetic data set ([`MANIFEST_FILE`] at its root).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`MANIFEST_FORMAT`].
    pub format: String,
    /// Seed the set was generated with.
    pub seed: u64,
    /// The maps.
    pub maps: Vec<ManifestMap>,
    /// The scenarios.
    pub scenarios: Vec<ManifestScenario>,
}

/// What went wrong opening or reading a data set.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A folder or file could not be read.
    #[error("data set: cannot read {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The manifest is not valid.
    #[error("data set manifest {path}: {message}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// No scenario file was found.
    #[error("data set {path}: no scenario_*.parquet file found")]
    NoScenarios {
        /// Where it looked.
        path: PathBuf,
    },
    /// A scenario has no map beside it and no manifest names one.
    #[error(
        "data set: scenario {scenario} has no log_map_archive_*.json beside it and no {MANIFEST_FILE} names its map"
    )]
    NoMap {
        /// The scenario file.
        scenario: PathBuf,
    },
    /// A scenario file could not be read.
    #[error(transparent)]
    Scenario(#[from] ReadScenarioError),
    /// A map file could not be read (the map error names the file).
    #[error("data set: {source}")]
    Map {
        /// The map file.
        path: PathBuf,
        /// The cause.
        source: MapError,
    },
}

/// One scenario of a data set: where its files are.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetEntry {
    /// Scenario id (from the file name `scenario_<id>.parquet`).
    pub scenario_id: String,
    /// The scenario parquet file.
    pub scenario_path: PathBuf,
    /// Its map JSON file.
    pub map_path: PathBuf,
    /// Its split, when the layout says: the manifest, or the nearest `train`/`val`/`test`
    /// folder above the file, at or below the folder opened (see [`Dataset::open`]).
    pub split: Option<Split>,
    /// The map id for scenes (from the manifest; 0 when not known).
    pub map_id: u32,
    /// The sensor log it was cut from (from the manifest).
    pub log_id: Option<String>,
}

/// A scenario read from a data set with its map.
#[derive(Debug, Clone)]
pub struct LoadedScenario {
    /// Where it came from.
    pub entry: DatasetEntry,
    /// The scenario.
    pub scenario: Scenario,
    /// Its lane graph (shared between scenarios of one map).
    pub map: Arc<LaneGraph>,
}

/// A data set: its scenarios in a fixed order (sorted by file path).
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    entries: Vec<DatasetEntry>,
    manifest: Option<Manifest>,
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The id in a file name `<prefix><id><suffix>`.
fn id_in_name<'a>(name: &'a str, prefix: &str, suffix: &str) -> Option<&'a str> {
    name.strip_prefix(prefix)?.strip_suffix(suffix)
}

/// Finds the manifest in `dir` or one of its ancestors.
fn find_manifest(dir: &Path) -> Option<PathBuf> {
    let mut cur = Some(dir);
    while let Some(d) = cur {
        let candidate = d.join(MANIFEST_FILE);
        if candidate.is_file() {
            return Some(candidate);
        }
        cur = d.parent();
    }
    None
}

/// Largest manifest read, bytes (a million scenarios' entries).
pub const MAX_MANIFEST_BYTES: u64 = 512 << 20;

/// Reads and checks a manifest file.
pub fn read_manifest(path: &Path) -> Result<Manifest, DatasetError> {
    use std::io::Read;
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX_MANIFEST_BYTES + 1).read_to_end(&mut bytes))
        .map_err(io_error(path))?;
    if bytes.len() as u64 > MAX_MANIFEST_BYTES {
        return Err(DatasetError::Manifest {
            path: path.to_path_buf(),
            message: format!("larger than {MAX_MANIFEST_BYTES} bytes"),
        });
    }
    let text = String::from_utf8(bytes).map_err(|e| DatasetError::Manifest {
        path: path.to_path_buf(),
        message: format!("not UTF-8 at byte {}", e.utf8_error().valid_up_to()),
    })?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| DatasetError::Manifest {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if manifest.format != MANIFEST_FORMAT {
        return Err(DatasetError::Manifest {
            path: path.to_path_buf(),
            message: format!(
                "format is `{}`, expected `{MANIFEST_FORMAT}`",
                manifest.format
            ),
        });
    }
    for s in &manifest.scenarios {
        if !manifest.maps.iter().any(|m| m.name == s.map) {
            return Err(DatasetError::Manifest {
                path: path.to_path_buf(),
                message: format!("scenario {} names unknown map `{}`", s.scenario_id, s.map),
            });
        }
    }
    Ok(manifest)
}

/// Collects `scenario_*.parquet` files under `dir`, recursively.
fn collect_scenarios(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), DatasetError> {
    let mut children: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io_error(dir))?
        .map(|e| e.map(|e| e.path()).map_err(io_error(dir)))
        .collect::<Result<_, _>>()?;
    children.sort();
    for child in children {
        if child.is_dir() {
            collect_scenarios(&child, out)?;
        } else if child
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| id_in_name(n, "scenario_", ".parquet").is_some())
        {
            out.push(child);
        }
    }
    Ok(())
}

/// The `log_map_archive_*.json` in a scenario's folder (the one with its id first).
fn map_beside(scenario: &Path, scenario_id: &str) -> Option<PathBuf> {
    let dir = scenario.parent()?;
    let exact = dir.join(format!("log_map_archive_{scenario_id}.json"));
    if exact.is_file() {
        return Some(exact);
    }
    let mut maps: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| id_in_name(n, "log_map_archive_", ".json").is_some())
        })
        .collect();
    maps.sort();
    maps.into_iter().next()
}

/// The split of a scenario file from the layout under the folder `root` that was opened
/// (Argoverse 2: `<split>/<id>/scenario_<id>.parquet`): the nearest `train`, `val` or
/// `test` folder above the file that is `root` itself or inside it. Folders above `root`
/// never count, so a data set that lives somewhere below a folder named `train` is not
/// labelled by it.
fn split_in_layout(root: &Path, file: &Path) -> Option<Split> {
    file.ancestors()
        .skip(1)
        .take_while(|a| a.starts_with(root))
        .filter_map(|a| a.file_name().and_then(|n| n.to_str()))
        .find_map(Split::parse)
}

impl Dataset {
    /// Opens a data set at a root, split folder, scenario folder or scenario file, in
    /// either layout (see the module docs).
    ///
    /// Splits come from the manifest when one lists the scenario, otherwise from the
    /// layout at or below `path` only: the nearest `train`/`val`/`test` folder above the
    /// file that is `path` or inside it (`<path>/<split>/<id>/scenario_<id>.parquet`, or
    /// `<path>/<id>/scenario_<id>.parquet` when `path` is itself a split folder). Folders
    /// above `path` never name a split, so a scenario folder or file opened on its own
    /// has none unless a manifest says.
    pub fn open(path: &Path) -> Result<Dataset, DatasetError> {
        let (dir, files) = if path.is_file() {
            let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
            (dir, vec![path.to_path_buf()])
        } else {
            let mut files = Vec::new();
            collect_scenarios(path, &mut files)?;
            (path.to_path_buf(), files)
        };
        if files.is_empty() {
            return Err(DatasetError::NoScenarios {
                path: path.to_path_buf(),
            });
        }
        let manifest_path = find_manifest(&dir);
        let manifest = manifest_path.as_deref().map(read_manifest).transpose()?;
        let manifest_root = manifest_path
            .as_deref()
            .and_then(Path::parent)
            .map(Path::to_path_buf);
        // Manifest entries by scenario id.
        let listed: HashMap<&str, &ManifestScenario> = manifest
            .iter()
            .flat_map(|m| m.scenarios.iter())
            .map(|s| (s.scenario_id.as_str(), s))
            .collect();
        let mut entries = Vec::with_capacity(files.len());
        for file in files {
            let name = file.file_name().and_then(|n| n.to_str()).unwrap_or("");
            let scenario_id = id_in_name(name, "scenario_", ".parquet")
                .unwrap_or(name)
                .to_string();
            let in_manifest = listed.get(scenario_id.as_str());
            let entry = if let Some(map_path) = map_beside(&file, &scenario_id) {
                DatasetEntry {
                    split: in_manifest
                        .map(|s| s.split)
                        .or_else(|| split_in_layout(&dir, &file)),
                    map_id: 0,
                    log_id: in_manifest.map(|s| s.log_id.clone()),
                    scenario_id,
                    scenario_path: file,
                    map_path,
                }
            } else if let (Some(s), Some(m), Some(root)) =
                (in_manifest, manifest.as_ref(), manifest_root.as_ref())
            {
                // read_manifest checked that the map exists.
                let map = m.maps.iter().find(|mm| mm.name == s.map);
                let Some(map) = map else {
                    return Err(DatasetError::NoMap { scenario: file });
                };
                DatasetEntry {
                    split: Some(s.split),
                    map_id: map.map_id,
                    log_id: Some(s.log_id.clone()),
                    map_path: root.join(&map.file),
                    scenario_id,
                    scenario_path: file,
                }
            } else {
                return Err(DatasetError::NoMap { scenario: file });
            };
            entries.push(entry);
        }
        entries.sort_by(|a, b| a.scenario_path.cmp(&b.scenario_path));
        Ok(Dataset {
            root: manifest_root.unwrap_or(dir),
            entries,
            manifest,
        })
    }

    /// The root folder (the manifest's folder, or the folder opened).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The manifest, for a synthetic data set.
    pub fn manifest(&self) -> Option<&Manifest> {
        self.manifest.as_ref()
    }

    /// The scenarios, sorted by file path.
    pub fn entries(&self) -> &[DatasetEntry] {
        &self.entries
    }

    /// Number of scenarios.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether there is no scenario.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Only the scenarios of one split (those whose split is unknown are dropped).
    pub fn with_split(mut self, split: Split) -> Dataset {
        self.entries.retain(|e| e.split == Some(split));
        self
    }

    /// Only the scenarios that `keep` accepts.
    pub fn filtered(mut self, keep: impl FnMut(&DatasetEntry) -> bool) -> Dataset {
        let mut keep = keep;
        self.entries.retain(|e| keep(e));
        self
    }

    /// At most the first `n` scenarios.
    pub fn truncated(mut self, n: usize) -> Dataset {
        self.entries.truncate(n);
        self
    }

    /// Reads the scenario of entry `i` (no map).
    pub fn read_scenario(&self, i: usize) -> Option<Result<Scenario, DatasetError>> {
        self.entries
            .get(i)
            .map(|e| read_scenario(&e.scenario_path).map_err(DatasetError::from))
    }

    /// Iterates over the scenarios with their maps, in order; a map shared by several
    /// scenarios is loaded once.
    pub fn iter(&self) -> DatasetIter<'_> {
        let mut uses: HashMap<&Path, usize> = HashMap::new();
        for e in &self.entries {
            *uses.entry(e.map_path.as_path()).or_default() += 1;
        }
        let shared = uses
            .into_iter()
            .filter(|(_, n)| *n > 1)
            .map(|(p, _)| p.to_path_buf())
            .collect();
        DatasetIter {
            dataset: self,
            next: 0,
            shared,
            cache: HashMap::new(),
        }
    }
}

/// Iterator over the scenarios of a [`Dataset`] with their maps.
pub struct DatasetIter<'a> {
    dataset: &'a Dataset,
    next: usize,
    shared: std::collections::HashSet<PathBuf>,
    cache: HashMap<PathBuf, Arc<LaneGraph>>,
}

impl DatasetIter<'_> {
    fn map(&mut self, path: &Path) -> Result<Arc<LaneGraph>, DatasetError> {
        if let Some(m) = self.cache.get(path) {
            return Ok(m.clone());
        }
        let map = Arc::new(
            LaneGraph::load_av2(path).map_err(|source| DatasetError::Map {
                path: path.to_path_buf(),
                source,
            })?,
        );
        if self.shared.contains(path) {
            self.cache.insert(path.to_path_buf(), map.clone());
        }
        Ok(map)
    }
}

impl Iterator for DatasetIter<'_> {
    type Item = Result<LoadedScenario, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        let entry = self.dataset.entries.get(self.next)?.clone();
        self.next += 1;
        Some((|| {
            let scenario = read_scenario(&entry.scenario_path)?;
            let map = self.map(&entry.map_path)?;
            Ok(LoadedScenario {
                entry,
                scenario,
                map,
            })
        })())
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.dataset.entries.len() - self.next;
        (left, Some(left))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_data::av2_dir;

    #[test]
    fn the_real_sample_folder_is_a_one_scenario_data_set() {
        let Some(dir) = av2_dir() else {
            return;
        };
        let ds = Dataset::open(&dir.join("forecasting")).unwrap();
        assert_eq!(ds.len(), 1);
        let e = &ds.entries()[0];
        assert_eq!(e.scenario_id, "0a1e6f0a-1817-4a98-b02e-db8c9327d151");
        assert!(
            e.map_path
                .ends_with("log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json")
        );
        assert_eq!(e.split, None);
        let loaded: Vec<_> = ds.iter().collect::<Result<_, _>>().unwrap();
        assert_eq!(loaded.len(), 1);
        assert_eq!(loaded[0].scenario.tracks.len(), 58);
        assert!(!loaded[0].map.lanes().is_empty());
        // The file itself opens too.
        let one = Dataset::open(&e.scenario_path).unwrap();
        assert_eq!(one.entries(), ds.entries());
    }

    #[test]
    fn av2_layout_with_split_folders() {
        let Some(dir) = av2_dir() else {
            return;
        };
        let src = dir.join("forecasting");
        let id = "0a1e6f0a-1817-4a98-b02e-db8c9327d151";
        let tmp = tempfile::tempdir().unwrap();
        for split in ["train", "val"] {
            let folder = tmp.path().join(split).join(id);
            std::fs::create_dir_all(&folder).unwrap();
            for f in [
                format!("scenario_{id}.parquet"),
                format!("log_map_archive_{id}.json"),
            ] {
                std::fs::copy(src.join(&f), folder.join(&f)).unwrap();
            }
        }
        let ds = Dataset::open(tmp.path()).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.entries()[0].split, Some(Split::Train));
        assert_eq!(ds.entries()[1].split, Some(Split::Val));
        assert_eq!(ds.clone().with_split(Split::Val).len(), 1);
        let val = Dataset::open(&tmp.path().join("val")).unwrap();
        assert_eq!(val.len(), 1);
    }

    /// A scenario folder in the Argoverse 2 layout: a small scenario and a map beside it.
    fn put_scenario(folder: &Path, id: &str) {
        use crate::scenario::{ObjectState, ObjectType, Track, TrackCategory};
        std::fs::create_dir_all(folder).unwrap();
        let scenario = Scenario {
            scenario_id: id.into(),
            city: "synthetic".into(),
            focal_track_id: "1".into(),
            start_timestamp: 0,
            end_timestamp: 109 * 100_000_000,
            num_timestamps: 110,
            map_id: None,
            slice_id: None,
            tracks: vec![Track {
                track_id: "1".into(),
                object_type: ObjectType::Vehicle,
                category: TrackCategory::FocalTrack,
                object_states: (0..110)
                    .map(|t| ObjectState {
                        observed: t < 50,
                        timestep: t,
                        position: [t as f64, 0.0],
                        heading: 0.0,
                        velocity: [10.0, 0.0],
                    })
                    .collect(),
            }],
        };
        crate::av2_parquet::write_scenario(
            &scenario,
            &folder.join(format!("scenario_{id}.parquet")),
        )
        .unwrap();
        std::fs::write(
            folder.join(format!("log_map_archive_{id}.json")),
            LaneGraph::default_map().to_av2_json(),
        )
        .unwrap();
    }

    fn splits(ds: &Dataset) -> Vec<(String, Option<Split>)> {
        ds.entries()
            .iter()
            .map(|e| (e.scenario_id.clone(), e.split))
            .collect()
    }

    #[test]
    fn splits_come_from_the_layout_below_the_opened_folder_only() {
        let tmp = tempfile::tempdir().unwrap();
        // A data root that itself lives under a folder named `train`.
        let root = tmp.path().join("train").join("checkout").join("data");
        put_scenario(&root.join("val").join("a"), "a");
        put_scenario(&root.join("b"), "b");
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(
            splits(&ds),
            // Sorted by path: `b/` before `val/`.
            [("b".to_string(), None), ("a".to_string(), Some(Split::Val))]
        );
        assert!(ds.clone().with_split(Split::Train).is_empty());
        assert_eq!(ds.with_split(Split::Val).len(), 1);
        // A split folder opened on its own names its scenarios' split.
        let val = Dataset::open(&root.join("val")).unwrap();
        assert_eq!(splits(&val), [("a".to_string(), Some(Split::Val))]);
        // A scenario folder or file opened on its own has no split: `val` is above it.
        let folder = Dataset::open(&root.join("val").join("a")).unwrap();
        assert_eq!(splits(&folder), [("a".to_string(), None)]);
        let file = Dataset::open(&root.join("val").join("a").join("scenario_a.parquet")).unwrap();
        assert_eq!(splits(&file), [("a".to_string(), None)]);
        // The scenarios still read with their maps.
        let loaded: Vec<_> = Dataset::open(&root)
            .unwrap()
            .iter()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(loaded.len(), 2);
        assert!(loaded.iter().all(|l| l.scenario.tracks.len() == 1));
    }

    #[test]
    fn missing_map_and_empty_folder_are_errors() {
        let tmp = tempfile::tempdir().unwrap();
        assert!(matches!(
            Dataset::open(tmp.path()),
            Err(DatasetError::NoScenarios { .. })
        ));
        std::fs::write(tmp.path().join("scenario_x.parquet"), b"junk").unwrap();
        assert!(matches!(
            Dataset::open(tmp.path()),
            Err(DatasetError::NoMap { .. })
        ));
        std::fs::write(tmp.path().join("log_map_archive_x.json"), b"{}").unwrap();
        let ds = Dataset::open(tmp.path()).unwrap();
        assert!(matches!(
            ds.iter().next(),
            Some(Err(DatasetError::Scenario(_)))
        ));
        std::fs::write(tmp.path().join(MANIFEST_FILE), b"{\"format\": 1}").unwrap();
        assert!(matches!(
            Dataset::open(tmp.path()),
            Err(DatasetError::Manifest { .. })
        ));
    }

    #[test]
    fn a_manifest_cut_inside_a_character_names_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join(MANIFEST_FILE);
        let text = r#"{"format": "Straße"#;
        let at = text.find('ß').unwrap() + 1;
        std::fs::write(&path, &text.as_bytes()[..at]).unwrap();
        let e = read_manifest(&path).unwrap_err();
        assert!(matches!(e, DatasetError::Manifest { .. }), "{e}");
        assert!(e.to_string().contains(MANIFEST_FILE), "{e}");
    }
}
