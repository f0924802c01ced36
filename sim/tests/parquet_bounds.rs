//! The scenario parquet reader bounds what it accepts: extreme timestamps (whose span
//! overflows), absurd step counts, too many rows or tracks, and scenes built from
//! absurd coordinates give typed errors naming the file and the row or track, never a
//! panic or an overflow.

use lamp_sim::av2_parquet::ScenarioBounds;
use lamp_sim::{
    ObjectState, ObjectType, ReadScenarioError, Scenario, SceneConversionError, Track,
    TrackCategory, read_scenario, write_scenario,
};
use std::path::Path;

fn scenario(tracks: usize, steps: usize) -> Scenario {
    Scenario {
        scenario_id: "bounds".into(),
        city: "c".into(),
        focal_track_id: "0".into(),
        start_timestamp: 1_000,
        end_timestamp: 1_000 + 109 * 100_000_000,
        num_timestamps: 110,
        map_id: None,
        slice_id: None,
        tracks: (0..tracks)
            .map(|t| Track {
                track_id: t.to_string(),
                object_type: ObjectType::Vehicle,
                category: if t == 0 {
                    TrackCategory::FocalTrack
                } else {
                    TrackCategory::ScoredTrack
                },
                object_states: (0..steps)
                    .map(|s| ObjectState {
                        observed: s < 50,
                        timestep: s,
                        position: [t as f64 * 5.0 + s as f64, 0.0],
                        heading: 0.0,
                        velocity: [10.0, 0.0],
                    })
                    .collect(),
            })
            .collect(),
    }
}

fn written(s: &Scenario, dir: &Path) -> std::path::PathBuf {
    let path = dir.join("scenario_bounds.parquet");
    write_scenario(s, &path).unwrap();
    path
}

fn names(err: &ReadScenarioError, path: &Path, what: &str) {
    let msg = err.to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    assert!(msg.contains(what), "does not name {what}: {msg}");
}

#[test]
fn extreme_timestamps_are_refused_not_overflowed() {
    let dir = tempfile::tempdir().unwrap();
    // Both within i64, their difference is not; an end before the start; a span of
    // years; a negative time.
    for (start, end) in [
        (-9.0e18 as i64, 9.0e18 as i64),
        (2_000_000_000, 1_000_000_000),
        (0, 100_000_000_000_000_000),
        (-5, 1_000),
    ] {
        let mut s = scenario(2, 110);
        s.start_timestamp = start;
        s.end_timestamp = end;
        let path = written(&s, dir.path());
        match read_scenario(&path) {
            Ok(read) => {
                // What the unbounded reader let through: computing a step's time
                // overflows (a panic in debug builds).
                let t = read.timestamp_ns(55);
                panic!("{start}..{end} accepted (step 55 at {t})");
            }
            Err(err) => {
                assert!(
                    matches!(err, ReadScenarioError::BadValue { row: 0, .. }),
                    "{err}"
                );
                names(&err, &path, "timestamp");
            }
        }
    }
}

#[test]
fn absurd_step_counts_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = scenario(1, 2);
    s.num_timestamps = 1 << 40;
    let path = written(&s, dir.path());
    let err = read_scenario(&path).unwrap_err();
    assert!(
        matches!(
            err,
            ReadScenarioError::BadValue {
                column: "num_timestamps",
                ..
            }
        ),
        "{err}"
    );
    names(&err, &path, "num_timestamps");
}

#[test]
fn too_many_rows_and_tracks_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = written(&scenario(30, 110), dir.path());
    // The defaults read it; smaller bounds, the same checks, refuse it.
    assert_eq!(read_scenario(&path).unwrap().tracks.len(), 30);
    let rows = ScenarioBounds {
        max_rows: 30 * 110 - 1,
        ..ScenarioBounds::default()
    };
    let err = rows.read(&path).unwrap_err();
    assert!(
        matches!(err, ReadScenarioError::TooManyRows { .. }),
        "{err}"
    );
    names(&err, &path, "rows");
    let tracks = ScenarioBounds {
        max_tracks: 29,
        ..ScenarioBounds::default()
    };
    let err = tracks.read(&path).unwrap_err();
    assert!(
        matches!(err, ReadScenarioError::TooManyTracks { ref track_id, .. } if track_id == "29"),
        "{err}"
    );
    names(&err, &path, "track 29");
    let bytes = ScenarioBounds {
        max_file_bytes: 100,
        ..ScenarioBounds::default()
    };
    let err = bytes.read(&path).unwrap_err();
    assert!(matches!(err, ReadScenarioError::TooLarge { .. }), "{err}");
}

#[test]
fn a_track_repeating_a_step_is_refused_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = scenario(2, 110);
    let again = s.tracks[1].object_states[7];
    s.tracks[1].object_states.insert(8, again);
    let path = written(&s, dir.path());
    let err = read_scenario(&path).unwrap_err();
    assert!(
        matches!(err, ReadScenarioError::RepeatedStep { timestep: 7, .. }),
        "{err}"
    );
    names(&err, &path, "track 1");
}

#[test]
fn absurd_coordinates_do_not_become_a_scene() {
    for v in [1e30, -1e12] {
        let mut s = scenario(2, 110);
        s.tracks[1].object_states[40].position[0] = v;
        let err = s.to_scene(49, 1).unwrap_err();
        assert!(
            matches!(err, SceneConversionError::OutOfRange { timestep: 40, ref track_id, .. } if track_id == "1"),
            "{err}"
        );
        s.tracks[1].object_states[40].position[0] = 0.0;
        s.tracks[1].object_states[40].velocity[1] = v;
        assert!(s.to_scene(49, 1).is_err());
    }
}
