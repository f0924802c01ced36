//! One test per malformed-file case: each gives an error naming the file and the lane
//! segment, never a panic. Files are written to a temporary folder.

use lamp_map::{LaneGraph, MapError};
use std::io::Write;

/// A valid two-lane map; `lane` is spliced in as the second lane segment.
fn map_with(lane: &str) -> String {
    format!(
        r#"{{
  "lane_segments": {{
    "11": {{"id": 11, "is_intersection": false, "lane_type": "VEHICLE",
      "left_lane_boundary": [{{"x": 0.0, "y": 2.0, "z": 0.0}}, {{"x": 20.0, "y": 2.0, "z": 0.0}}],
      "right_lane_boundary": [{{"x": 0.0, "y": -1.5, "z": 0.0}}, {{"x": 20.0, "y": -1.5, "z": 0.0}}],
      "left_lane_mark_type": "SOLID_YELLOW", "right_lane_mark_type": "SOLID_WHITE",
      "left_neighbor_id": null, "right_neighbor_id": null,
      "predecessors": [], "successors": [12, 99]}},
    {lane}
  }},
  "drivable_areas": {{"5": {{"id": 5, "area_boundary": [{{"x": -1, "y": -3, "z": 0}}, {{"x": 45, "y": -3, "z": 0}}, {{"x": 45, "y": 3, "z": 0}}, {{"x": -1, "y": 3, "z": 0}}]}}}},
  "pedestrian_crossings": {{}}
}}"#
    )
}

const GOOD_LANE: &str = r#""12": {"id": 12, "is_intersection": false, "lane_type": "VEHICLE", "extra_field": [1, 2],
      "left_lane_boundary": [{"x": 20.0, "y": 2.0, "z": 0.0}, {"x": 40.0, "y": 2.0, "z": 0.0}],
      "right_lane_boundary": [{"x": 20.0, "y": -1.5, "z": 0.0}, {"x": 40.0, "y": -1.5, "z": 0.0}],
      "left_lane_mark_type": "SOLID_YELLOW", "right_lane_mark_type": "SOLID_WHITE",
      "left_neighbor_id": null, "right_neighbor_id": null,
      "predecessors": [11], "successors": []}"#;

fn load(text: &str) -> (String, Result<LaneGraph, MapError>) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad_map.json");
    std::fs::File::create(&path)
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let r = LaneGraph::load_av2(&path);
    (path.display().to_string(), r)
}

fn assert_names(err: &MapError, file: &str, lane: &str) {
    let msg = err.to_string();
    assert!(msg.contains(file), "error does not name the file: {msg}");
    assert!(msg.contains(lane), "error does not name lane {lane}: {msg}");
}

#[test]
fn the_valid_base_map_loads_and_ignores_unknown_fields() {
    let (_, r) = load(&map_with(GOOD_LANE));
    let g = r.unwrap();
    assert_eq!(g.lanes().len(), 2);
    assert_eq!(g.stats().connection_exits, 1);
    assert_eq!(g.successors_in_graph(11), vec![12]);
}

#[test]
fn bad_json_names_file_and_lane() {
    let broken = GOOD_LANE.replace(r#""is_intersection": false"#, r#""is_intersection": fals"#);
    let (file, r) = load(&map_with(&broken));
    let err = r.unwrap_err();
    assert_names(&err, &file, "12");
}

#[test]
fn truncated_file_is_a_json_error() {
    let text = map_with(GOOD_LANE);
    let (file, r) = load(&text[..text.len() / 3]);
    let err = r.unwrap_err();
    assert!(err.to_string().contains(&file));
}

#[test]
fn boundary_of_one_point_names_the_lane() {
    let bad = GOOD_LANE.replace(
        r#""left_lane_boundary": [{"x": 20.0, "y": 2.0, "z": 0.0}, {"x": 40.0, "y": 2.0, "z": 0.0}]"#,
        r#""left_lane_boundary": [{"x": 20.0, "y": 2.0, "z": 0.0}]"#,
    );
    let (file, r) = load(&map_with(&bad));
    let err = r.unwrap_err();
    assert!(
        matches!(
            err,
            MapError::TooFewPoints {
                id: 12,
                points: 1,
                ..
            }
        ),
        "{err}"
    );
    assert_names(&err, &file, "12");
}

#[test]
fn non_finite_coordinate_names_the_lane() {
    for token in ["NaN", "Infinity", "1e999"] {
        let bad = GOOD_LANE.replace(
            r#""x": 40.0, "y": 2.0"#,
            &format!(r#""x": {token}, "y": 2.0"#),
        );
        let (file, r) = load(&map_with(&bad));
        let err = r.unwrap_err();
        assert_names(&err, &file, "12");
    }
}

#[test]
fn id_differing_from_key_names_both() {
    let bad = GOOD_LANE.replace(r#""id": 12"#, r#""id": 13"#);
    let (file, r) = load(&map_with(&bad));
    let err = r.unwrap_err();
    assert!(
        matches!(err, MapError::IdMismatch { lane_id: 13, .. }),
        "{err}"
    );
    assert_names(&err, &file, "12");
    assert_names(&err, &file, "13");
}

#[test]
fn missing_required_field_names_lane_and_field() {
    let bad = GOOD_LANE.replace(r#""successors": []"#, r#""not_successors": []"#);
    let (file, r) = load(&map_with(&bad));
    let err = r.unwrap_err();
    assert_names(&err, &file, "12");
    assert!(err.to_string().contains("successors"), "{err}");
}

#[test]
fn wrong_field_type_names_the_lane() {
    let bad = GOOD_LANE.replace(r#""predecessors": [11]"#, r#""predecessors": "11""#);
    let (file, r) = load(&map_with(&bad));
    assert_names(&r.unwrap_err(), &file, "12");
}

#[test]
fn unknown_lane_type_names_the_lane() {
    let bad = GOOD_LANE.replace(r#""lane_type": "VEHICLE""#, r#""lane_type": "HOVERCRAFT""#);
    let (file, r) = load(&map_with(&bad));
    let err = r.unwrap_err();
    assert!(
        matches!(err, MapError::UnknownLaneType { lane_id: 12, .. }),
        "{err}"
    );
    assert_names(&err, &file, "12");
}

#[test]
fn missing_lane_segments_section_is_named() {
    let (file, r) = load(r#"{"drivable_areas": {}, "pedestrian_crossings": {}}"#);
    let err = r.unwrap_err();
    assert!(matches!(
        err,
        MapError::MissingSection {
            section: "lane_segments",
            ..
        }
    ));
    assert!(err.to_string().contains(&file));
}

#[test]
fn missing_file_is_an_io_error_naming_it() {
    let err = LaneGraph::load_av2("/nonexistent/lamp/map.json").unwrap_err();
    assert!(matches!(err, MapError::Io { .. }));
    assert!(err.to_string().contains("/nonexistent/lamp/map.json"));
}

#[test]
fn garbage_never_panics() {
    let base = map_with(GOOD_LANE);
    // Every prefix length and a few byte flips: errors or graphs, never panics.
    for cut in (0..base.len()).step_by(37) {
        let _ = LaneGraph::from_av2_json_str(&base[..cut]);
    }
    let bytes = base.as_bytes();
    for i in (0..bytes.len()).step_by(23) {
        let mut b = bytes.to_vec();
        b[i] = b'#';
        if let Ok(s) = String::from_utf8(b) {
            let _ = LaneGraph::from_av2_json_str(&s);
        }
    }
}
