//! The loader bounds what it accepts: text cut inside a multi-byte character, finite
//! but absurd coordinates, huge point counts, absurd lane lengths and link lists give a
//! typed error naming the file and the lane, never a panic, a hang or an allocation
//! without bound. Downstream resampling is bounded too.

use lamp_map::{LaneGraph, MapError, Point2, bounds, geometry};
use std::io::Write;

/// A one-lane map whose lane segment (id 12) is spliced in from its fields.
fn one_lane(left: &str, right: &str, extra: &str) -> String {
    format!(
        r#"{{"lane_segments": {{"12": {{"id": 12, "is_intersection": false, "lane_type": "VEHICLE",
  "left_lane_mark_type": "SOLID_WHITE", "right_lane_mark_type": "NONE",
  "left_lane_boundary": {left}, "right_lane_boundary": {right},
  "predecessors": [], "successors": []{extra}}}}},
  "drivable_areas": {{"5": {{"id": 5, "area_boundary": [{{"x": -1, "y": -3}}, {{"x": 45, "y": -3}}, {{"x": 45, "y": 3}}]}}}},
  "pedestrian_crossings": {{}}}}"#
    )
}

fn line(points: &[(f64, f64)]) -> String {
    let p: Vec<String> = points
        .iter()
        .map(|(x, y)| format!(r#"{{"x": {x:e}, "y": {y:e}, "z": 0.0}}"#))
        .collect();
    format!("[{}]", p.join(", "))
}

fn load_bytes(bytes: &[u8]) -> (String, Result<LaneGraph, MapError>) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bounds_map.json");
    std::fs::File::create(&path)
        .unwrap()
        .write_all(bytes)
        .unwrap();
    let r = LaneGraph::load_av2(&path);
    (path.display().to_string(), r)
}

fn assert_names(err: &MapError, file: &str, what: &str) {
    let msg = err.to_string();
    assert!(msg.contains(file), "error does not name the file: {msg}");
    assert!(msg.contains(what), "error does not name {what}: {msg}");
}

#[test]
fn a_text_cut_inside_a_multibyte_character_never_panics() {
    // Every error position inside a multi-byte character: a syntax error right after
    // the first byte of one (an escape of a non-ASCII character), and the file cut at
    // every byte inside the mark-type names.
    let text = one_lane(
        &line(&[(0.0, 2.0), (20.0, 2.0)]),
        &line(&[(0.0, -1.5), (20.0, -1.5)]),
        r#", "note": "Straße ü 東京 🚗""#,
    );
    assert!(LaneGraph::from_av2_json_str(&text).is_ok());
    for bad in ["\\ß", "\\東", "\\🚗", "\u{1}ü"] {
        let broken = text.replace("Straße", bad);
        let err = LaneGraph::from_av2_json_str(&broken).unwrap_err();
        assert!(err.to_string().contains("<string>"), "{err}");
    }
    let bytes = text.as_bytes();
    for cut in 0..bytes.len() {
        match std::str::from_utf8(&bytes[..cut]) {
            Ok(s) => {
                let _ = LaneGraph::from_av2_json_str(s);
            }
            Err(_) => {
                let (file, r) = load_bytes(&bytes[..cut]);
                let err = r.unwrap_err();
                assert!(matches!(err, MapError::NotUtf8 { .. }), "{err}");
                assert_names(&err, &file, "12");
            }
        }
    }
}

#[test]
fn absurd_coordinates_are_refused_naming_the_lane() {
    for v in [1e30, -1e30, 1e12, f64::MAX] {
        let text = one_lane(
            &line(&[(0.0, 2.0), (v, 2.0)]),
            &line(&[(0.0, -1.5), (20.0, -1.5)]),
            "",
        );
        let (file, r) = load_bytes(text.as_bytes());
        let err = r.unwrap_err();
        assert!(
            matches!(err, MapError::CoordinateOutOfRange { id: 12, .. }),
            "{v}: {err}"
        );
        assert_names(&err, &file, "12");
        assert_names(&err, &file, "left_lane_boundary");
    }
}

#[test]
fn a_lane_longer_than_the_bound_is_refused() {
    // Within the coordinate bound, but 1e7 m long: densified at 2 m it would be five
    // million points.
    let text = one_lane(
        &line(&[(0.0, 2.0), (1e7, 2.0)]),
        &line(&[(0.0, -1.5), (1e7, -1.5)]),
        "",
    );
    let (file, r) = load_bytes(text.as_bytes());
    let err = r.unwrap_err();
    assert!(matches!(err, MapError::LaneTooLong { id: 12, .. }), "{err}");
    assert_names(&err, &file, "12");
}

#[test]
fn huge_point_counts_are_refused() {
    let n = bounds::MAX_POLYLINE_POINTS + 1;
    let pts: Vec<(f64, f64)> = (0..n).map(|i| (i as f64 * 0.01, 2.0)).collect();
    let text = one_lane(&line(&pts), &line(&[(0.0, -1.5), (20.0, -1.5)]), "");
    let (file, r) = load_bytes(text.as_bytes());
    let err = r.unwrap_err();
    assert!(
        matches!(err, MapError::TooManyPoints { id: 12, points, .. } if points == n),
        "{err}"
    );
    assert_names(&err, &file, "12");
}

#[test]
fn huge_link_lists_are_refused() {
    let ids: Vec<String> = (0..=bounds::MAX_LINKS_PER_LANE)
        .map(|i| i.to_string())
        .collect();
    let text = one_lane(
        &line(&[(0.0, 2.0), (20.0, 2.0)]),
        &line(&[(0.0, -1.5), (20.0, -1.5)]),
        "",
    )
    .replace(
        r#""successors": []"#,
        &format!(r#""successors": [{}]"#, ids.join(",")),
    );
    let (file, r) = load_bytes(text.as_bytes());
    let err = r.unwrap_err();
    assert!(
        matches!(err, MapError::TooManyLinks { id: 12, .. }),
        "{err}"
    );
    assert_names(&err, &file, "12");
}

#[test]
fn drivable_areas_and_crossings_are_bounded_too() {
    let text = one_lane(
        &line(&[(0.0, 2.0), (20.0, 2.0)]),
        &line(&[(0.0, -1.5), (20.0, -1.5)]),
        "",
    )
    .replace(r#"{"x": 45, "y": 3}"#, r#"{"x": 45, "y": 3e20}"#);
    let (file, r) = load_bytes(text.as_bytes());
    let err = r.unwrap_err();
    assert!(
        matches!(err, MapError::CoordinateOutOfRange { id: 5, .. }),
        "{err}"
    );
    assert_names(&err, &file, "drivable area");
}

#[test]
fn resampling_by_spacing_is_bounded() {
    // A lane at the length bound, resampled at a tiny spacing, stays within the bound on
    // resampled points; a length beyond any bound (built by hand, not loaded) neither
    // hangs nor allocates without bound.
    for (len, spacing) in [(bounds::MAX_LANE_LENGTH_M, 1e-6), (1e30, 2.0), (1e7, 2.0)] {
        let pts = [Point2::new(0.0, 0.0), Point2::new(len, 0.0)];
        let r = geometry::resample_spacing(&pts, spacing);
        assert!(
            r.len() <= bounds::MAX_RESAMPLED_POINTS,
            "{len} {spacing}: {}",
            r.len()
        );
        assert_eq!(r.first(), Some(&pts[0]));
        assert_eq!(r.last(), Some(&pts[1]));
    }
}
