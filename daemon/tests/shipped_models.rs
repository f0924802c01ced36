//! The shipped checkpoints (the ones embedded in `lampd`) against the quality conditions of
//! issues 17 and 18 that they meet, measured the way a user measures them: `lampd eval`
//! through the binary, on real traffic the models were never trained or chosen on, and on
//! a synthetic seed nobody tuned on. The figures are README's ("Where the shipped models
//! stand against issues 17 and 18"); the bounds are the issues' own. So a new checkpoint,
//! or a change to serving, features or the metrics that loses one of them fails here
//! instead of in a report. (The conditions they do not meet, the diversity ratio of
//! issue 17 and lamp-scene's gate on the real scored vehicles, are not asserted.)

mod common;

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use common::{lampd_eval, number, shared_data};

/// The nuScenes scenes never trained or chosen on. The other four of the eight
/// (0061, 0553, 0916, 1094) are mixed into training by `configs/train.toml`'s `[[mix]]`
/// and chose among runs and servings.
const HELD_OUT_NUSCENES: [&str; 4] = ["scene-0103", "scene-0655", "scene-1077", "scene-1100"];

/// A folder of links to the real scenarios that were never trained or chosen on: the
/// three AV2 scenarios (`av2`) and the windows of the held-out nuScenes scenes
/// (`nuscenes`). `None` when the shared data is not beside the checkout.
fn held_out_real(dir: &Path, av2: bool, nuscenes: bool) -> Option<PathBuf> {
    let out = dir.join(match (av2, nuscenes) {
        (true, false) => "av2",
        (false, true) => "nuscenes",
        _ => "real",
    });
    std::fs::create_dir_all(&out).unwrap();
    let mut scenarios = Vec::new();
    if av2 {
        scenarios.push(shared_data("av2/forecasting")?);
        let samples = shared_data("av2/samples")?;
        for entry in std::fs::read_dir(samples).unwrap() {
            scenarios.push(entry.unwrap().path());
        }
    }
    if nuscenes {
        let root = shared_data("nuscenes-mini")?;
        for entry in std::fs::read_dir(root).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if path.is_dir() && HELD_OUT_NUSCENES.iter().any(|s| name.starts_with(s)) {
                scenarios.push(path);
            }
        }
    }
    for (i, scenario) in scenarios.iter().enumerate() {
        std::os::unix::fs::symlink(scenario, out.join(format!("{i:02}"))).unwrap();
    }
    Some(out)
}

/// The JSON table of one `lampd eval` run.
struct Table(serde_json::Value);

impl Table {
    /// Runs `lampd eval --data data` with a `--predictor` for each of `predictors` and the
    /// `extra` arguments, and reads the table it writes with `--json`.
    fn eval(data: &Path, predictors: &[&str], extra: &[&str], json: &Path) -> Table {
        let mut args: Vec<&OsStr> = vec![OsStr::new("--data"), data.as_os_str()];
        for p in predictors {
            args.extend([OsStr::new("--predictor"), OsStr::new(p)]);
        }
        args.extend(extra.iter().map(OsStr::new));
        args.extend([OsStr::new("--json"), json.as_os_str()]);
        lampd_eval(args);
        Table(serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap())
    }

    /// The vehicles' row of `predictor`, over all of them or over one `bucket`.
    fn vehicles(&self, predictor: &str, bucket: Option<&str>) -> &serde_json::Value {
        self.0["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| {
                r["predictor"] == predictor
                    && r["subset"] == "vehicles"
                    && r.get("bucket").and_then(|b| b.as_str()) == bucket
            })
            .unwrap_or_else(|| panic!("no vehicles row of {predictor} {bucket:?}: {}", self.0))
    }

    /// `key` of the vehicles' row of `predictor` (over all of them).
    fn of(&self, predictor: &str, key: &str) -> f64 {
        number(self.vehicles(predictor, None), key)
    }

    /// Issue 18's quality gate on the vehicles of a set (`name` in the messages):
    /// lamp-scene's minFDE6 within 5 % of lamp-s's, its FR at least lamp-s's minus 0.01,
    /// its DwF at least 0.95 times lamp-s's.
    fn assert_lamp_scene_within_the_gate(&self, name: &str) {
        let (lamp, scene) = (self.of("lamp", "minFDE6"), self.of("lamp-scene", "minFDE6"));
        assert!(
            scene <= 1.05 * lamp,
            "{name}: minFDE6 lamp-scene {scene:.3}, lamp {lamp:.3}"
        );
        let (lamp, scene) = (self.of("lamp", "FR"), self.of("lamp-scene", "FR"));
        assert!(
            scene >= lamp - 0.01,
            "{name}: FR lamp-scene {scene:.3}, lamp {lamp:.3}"
        );
        let (lamp, scene) = (self.of("lamp", "DwF"), self.of("lamp-scene", "DwF"));
        assert!(
            scene >= 0.95 * lamp,
            "{name}: DwF lamp-scene {scene:.3}, lamp {lamp:.3}"
        );
    }

    /// Issue 17's accuracy conditions on the vehicles of a real set (`name` in the
    /// messages): lamp's minFDE6 at most 0.8 times lane following's, mtr's at most lane
    /// following's.
    fn assert_learned_models_beat_lane_following(&self, name: &str) {
        let lamp = self.of("lamp", "minFDE6");
        let lane = self.of("lane", "minFDE6");
        let mtr = self.of("mtr", "minFDE6");
        assert!(
            lamp <= 0.8 * lane,
            "{name}: lamp {lamp:.3} against lane following {lane:.3}"
        );
        assert!(
            mtr <= lane,
            "{name}: mtr {mtr:.3} against lane following {lane:.3}"
        );
    }

    /// Issue 17's condition on the vehicles travelling 30 m or more: lamp's minFDE6 below
    /// lane following's.
    fn assert_lamp_beats_lane_following_when_travelling_far(&self, name: &str) {
        let far = |p: &str| number(self.vehicles(p, Some("travel >=30m")), "minFDE6");
        assert!(
            far("lamp") < far("lane"),
            "{name}, 30 m or more: lamp {:.3} against lane following {:.3}",
            far("lamp"),
            far("lane")
        );
    }
}

/// Issue 17 on real traffic: lamp's minFDE6 for vehicles at most 0.8 times lane
/// following's, below it for the vehicles travelling 30 m or more, its DAC at least 0.95
/// (on the AV2 maps; the nuScenes maps are approximations, their NOTICE says), and mtr-s
/// at least as accurate as lane following. Measured on each real set alone.
#[test]
fn lamp_beats_lane_following_on_real_traffic_it_never_saw() {
    let dir = tempfile::tempdir().unwrap();
    let predictors = ["lamp", "mtr", "lane"];
    let Some(av2) = held_out_real(dir.path(), true, false) else {
        return;
    };
    let Some(nuscenes) = held_out_real(dir.path(), false, true) else {
        return;
    };
    let av2 = Table::eval(&av2, &predictors, &[], &dir.path().join("av2.json"));
    let nuscenes = Table::eval(
        &nuscenes,
        &predictors,
        &[],
        &dir.path().join("nuscenes.json"),
    );
    // The sets README measures: 4 and 25 scored vehicles.
    assert_eq!(av2.of("lamp", "count"), 4.0, "{}", av2.0);
    assert_eq!(nuscenes.of("lamp", "count"), 25.0, "{}", nuscenes.0);
    // README: lamp AV2 1.676, nuScenes 2.367; mtr 1.811, 3.921; lane following 2.583,
    // 4.326.
    av2.assert_learned_models_beat_lane_following("AV2");
    nuscenes.assert_learned_models_beat_lane_following("nuScenes");
    // README: 1.000.
    let dac = av2.of("lamp", "DAC");
    assert!(dac >= 0.95, "AV2: lamp's DAC {dac:.3}");
    // README: 2.053 against 4.701 for nuScenes' 16 such vehicles. (AV2's two are equal
    // under both, 2.979: lane following's mode is lamp's best there.)
    nuscenes.assert_lamp_beats_lane_following_when_travelling_far("nuScenes");
}

/// The same on every vehicle tracked through the whole future of those real scenarios
/// (`--targets full-tracks`: parked and passing cars too), pooled.
#[test]
fn lamp_beats_lane_following_on_every_fully_tracked_real_vehicle() {
    let dir = tempfile::tempdir().unwrap();
    let Some(real) = held_out_real(dir.path(), true, true) else {
        return;
    };
    let table = Table::eval(
        &real,
        &["lamp", "mtr", "lane", "lamp-scene"],
        &["--targets", "full-tracks"],
        &dir.path().join("full.json"),
    );
    // README: 207 vehicles; lamp 1.023, mtr 1.502, lane following 2.024; of the 41
    // travelling 30 m or more, 2.588, 5.221 and 4.656.
    assert_eq!(table.of("lamp", "count"), 207.0, "{}", table.0);
    table.assert_learned_models_beat_lane_following("full tracks");
    table.assert_lamp_beats_lane_following_when_travelling_far("full tracks");
    // README: 0.99 / -0.004 / 1.10 (lamp-scene 1.017, FR 0.357, DwF 5.427; lamp-s 1.023,
    // 0.361, 4.92). Not so on the 29 scored vehicles, which are not asserted.
    table.assert_lamp_scene_within_the_gate("full tracks");
}

/// Issue 17's synthetic comparison and issue 18's quality gate on seed 2031, which was
/// generated only to measure: the six maps of the training data of an earlier stop, the
/// command in EXPERIMENTS.md ("Before speed matching"), its test split (300 scenarios,
/// 428 vehicles). lamp-s against mtr-s: FR at least 0.10 higher, minFDE6 at most 1.10
/// times (issue 17). lamp-scene against lamp-s: minFDE6 within 5 %, FR at least lamp-s's
/// minus 0.01, DwF at least 0.95 times (issue 18).
#[test]
fn lamp_keeps_its_lead_over_mtr_and_lamp_scene_stays_within_the_gate_on_a_fresh_seed() {
    let dir = tempfile::tempdir().unwrap();
    let Some(av2_maps) = shared_data("av2/maps") else {
        return;
    };
    let mut maps: Vec<lamp_sim::MapSource> = ["synthetic:1", "synthetic:2", "synthetic:3"]
        .iter()
        .map(|m| lamp_sim::MapSource::parse(m).unwrap())
        .collect();
    for city in ["MIA_city_47894", "PIT_city_57819", "PIT_city_71109"] {
        maps.push(lamp_sim::MapSource::File(
            av2_maps.join(format!("{city}.json")),
        ));
    }
    let spec = lamp_sim::DatasetSpec {
        maps,
        scenarios: 3000,
        seed: 2031,
        scenarios_per_log: 20,
        traffic: lamp_sim::TrafficConfig::default(),
        observation: lamp_sim::ObservationConfig::default(),
    };
    let data = dir.path().join("synth-2031");
    lamp_sim::write_dataset(&spec, &data, |_| {}).unwrap();
    let table = Table::eval(
        &data,
        &["lamp", "mtr", "lamp-scene"],
        &["--split", "test"],
        &dir.path().join("seed-2031.json"),
    );
    assert_eq!(table.of("lamp", "count"), 428.0, "{}", table.0);
    // README: FR 0.975 against 0.761; minFDE6 2.216 against 2.552.
    let (lamp_fr, mtr_fr) = (table.of("lamp", "FR"), table.of("mtr", "FR"));
    assert!(
        lamp_fr >= mtr_fr + 0.10,
        "FR: lamp {lamp_fr:.3}, mtr {mtr_fr:.3}"
    );
    let (lamp, mtr) = (table.of("lamp", "minFDE6"), table.of("mtr", "minFDE6"));
    assert!(lamp <= 1.10 * mtr, "minFDE6: lamp {lamp:.3}, mtr {mtr:.3}");
    // README: 0.97 / -0.006 / 1.07 (minFDE6 2.157, FR 0.968, DwF 13.92 against 13.00).
    table.assert_lamp_scene_within_the_gate("seed 2031");
}
