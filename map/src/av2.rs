//! Argoverse 2 map JSON: the loader and the writer.
//!
//! The file holds three sections keyed by id (an array of elements is accepted too):
//! `lane_segments`, `drivable_areas`, `pedestrian_crossings`. Sensor-log maps carry no
//! `centerline`: it is derived from the boundaries. Unknown fields are ignored.

use crate::MapError;
use crate::graph::{DrivableArea, LaneGraph, LaneSegmentSpec, LaneType, PedestrianCrossing};
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::io::Read;
use std::path::Path;

#[derive(Debug, Deserialize, Serialize, Clone, Copy)]
struct Av2Point {
    x: f64,
    y: f64,
    #[serde(default)]
    z: f64,
}

#[derive(Debug, Deserialize)]
struct Av2Lane {
    id: u64,
    is_intersection: bool,
    lane_type: String,
    left_lane_boundary: Vec<Av2Point>,
    right_lane_boundary: Vec<Av2Point>,
    #[serde(default)]
    left_lane_mark_type: Option<String>,
    #[serde(default)]
    right_lane_mark_type: Option<String>,
    #[serde(default)]
    left_neighbor_id: Option<u64>,
    #[serde(default)]
    right_neighbor_id: Option<u64>,
    predecessors: Vec<u64>,
    successors: Vec<u64>,
    #[serde(default)]
    centerline: Option<Vec<Av2Point>>,
}

#[derive(Debug, Deserialize)]
struct Av2Area {
    id: u64,
    area_boundary: Vec<Av2Point>,
}

#[derive(Debug, Deserialize)]
struct Av2Crossing {
    id: u64,
    edge1: Vec<Av2Point>,
    edge2: Vec<Av2Point>,
}

#[derive(Serialize)]
struct OutLane<'a> {
    id: u64,
    is_intersection: bool,
    lane_type: &'static str,
    left_lane_boundary: Vec<Av2Point>,
    right_lane_boundary: Vec<Av2Point>,
    left_lane_mark_type: &'a str,
    right_lane_mark_type: &'a str,
    left_neighbor_id: Option<u64>,
    right_neighbor_id: Option<u64>,
    predecessors: &'a [u64],
    successors: &'a [u64],
    centerline: Vec<Av2Point>,
}

#[derive(Serialize)]
struct OutArea {
    id: u64,
    area_boundary: Vec<Av2Point>,
}

#[derive(Serialize)]
struct OutCrossing {
    id: u64,
    edge1: Vec<Av2Point>,
    edge2: Vec<Av2Point>,
}

fn points(p: &[Av2Point]) -> Vec<Point2<f64>> {
    p.iter().map(|q| Point2::new(q.x, q.y)).collect()
}

fn out_points(p: &[Point2<f64>]) -> Vec<Av2Point> {
    p.iter()
        .map(|q| Av2Point {
            x: q.x,
            y: q.y,
            z: 0.0,
        })
        .collect()
}

/// The elements of a section with their keys (object keys, or `id` / index for arrays).
fn section_entries(
    file: &str,
    root: &mut serde_json::Map<String, Value>,
    section: &'static str,
    required: bool,
) -> Result<Vec<(String, Value)>, MapError> {
    let count = match root.get(section) {
        Some(Value::Object(map)) => map.len(),
        Some(Value::Array(items)) => items.len(),
        _ => 0,
    };
    if count > crate::bounds::MAX_SECTION_ELEMENTS {
        return Err(MapError::TooManyElements {
            file: file.to_string(),
            section,
            count,
            max: crate::bounds::MAX_SECTION_ELEMENTS,
        });
    }
    match root.remove(section) {
        Some(Value::Object(map)) => Ok(map.into_iter().collect()),
        Some(Value::Array(items)) => Ok(items
            .into_iter()
            .enumerate()
            .map(|(i, v)| {
                let key = match v.get("id") {
                    Some(id) => id.to_string(),
                    None => format!("#{i}"),
                };
                (key, v)
            })
            .collect()),
        None | Some(Value::Null) if !required => Ok(Vec::new()),
        _ => Err(MapError::MissingSection {
            file: file.to_string(),
            section,
        }),
    }
}

/// The key of the lane segment (or other element) whose text encloses byte `offset`:
/// the last `"<digits>": {` before it. Used to name the element in a syntax error.
fn enclosing_key(text: &str, offset: usize) -> Option<String> {
    // The offset comes from a parser's line and column and may fall inside a
    // multi-byte character: step back to the character's start before slicing.
    let mut end = offset.min(text.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    while let Some(pos) = text[..end].rfind("\":") {
        // Look for `"digits":` followed by optional spaces and `{`.
        let after = text[pos + 2..].trim_start();
        let start = text[..pos].rfind('"');
        if let Some(start) = start {
            let key = &text[start + 1..pos];
            if !key.is_empty() && key.bytes().all(|b| b.is_ascii_digit()) && after.starts_with('{')
            {
                return Some(key.to_string());
            }
        }
        end = pos;
    }
    None
}

fn line_col_offset(text: &str, line: usize, column: usize) -> usize {
    let mut offset = 0;
    for (i, l) in text.split_inclusive('\n').enumerate() {
        if i + 1 == line {
            return offset + column.saturating_sub(1).min(l.len());
        }
        offset += l.len();
    }
    text.len()
}

impl LaneGraph {
    /// Loads an Argoverse 2 map JSON file (a log map archive or a city map).
    ///
    /// Errors name the file and, where one is at fault, the lane segment id.
    pub fn load_av2(path: impl AsRef<Path>) -> Result<LaneGraph, MapError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let io = |source| MapError::Io {
            file: file.clone(),
            source,
        };
        let f = std::fs::File::open(path).map_err(io)?;
        let max = crate::bounds::MAX_MAP_FILE_BYTES;
        let mut bytes = Vec::new();
        // Read one byte past the bound, so a file that grows while read is caught too.
        f.take(max + 1).read_to_end(&mut bytes).map_err(io)?;
        if bytes.len() as u64 > max {
            let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(max + 1);
            return Err(MapError::FileTooLarge {
                file,
                bytes: len,
                max,
            });
        }
        Self::from_av2_json_bytes(&file, &bytes)
    }

    /// Reads Argoverse 2 map JSON from bytes (a file's content); `file` names it in
    /// errors. Bytes that are not UTF-8 are [`MapError::NotUtf8`], naming the element.
    pub fn from_av2_json_bytes(file: &str, bytes: &[u8]) -> Result<LaneGraph, MapError> {
        match std::str::from_utf8(bytes) {
            Ok(text) => Self::parse_av2(file, text),
            Err(e) => {
                let valid = e.valid_up_to();
                // The prefix before the first invalid byte is valid UTF-8.
                let prefix = std::str::from_utf8(&bytes[..valid]).unwrap_or_default();
                Err(MapError::NotUtf8 {
                    file: file.to_string(),
                    offset: valid,
                    element: enclosing_key(prefix, valid).unwrap_or_else(|| "?".to_string()),
                })
            }
        }
    }

    /// Reads Argoverse 2 map JSON from a string; errors name the file as `<string>`.
    pub fn from_av2_json_str(json: &str) -> Result<LaneGraph, MapError> {
        Self::parse_av2("<string>", json)
    }

    /// Reads Argoverse 2 map JSON from a string; `file` names it in errors.
    pub fn parse_av2(file: &str, json: &str) -> Result<LaneGraph, MapError> {
        let root: Value = serde_json::from_str(json).map_err(|source| {
            let near = enclosing_key(json, line_col_offset(json, source.line(), source.column()));
            match near {
                Some(key) => MapError::BadElement {
                    file: file.to_string(),
                    element: "element",
                    id: key,
                    message: format!("not valid JSON: {source}"),
                },
                None => MapError::Json {
                    file: file.to_string(),
                    source,
                },
            }
        })?;
        let Value::Object(mut root) = root else {
            return Err(MapError::MissingSection {
                file: file.to_string(),
                section: "lane_segments",
            });
        };
        let lane_entries = section_entries(file, &mut root, "lane_segments", true)?;
        let area_entries = section_entries(file, &mut root, "drivable_areas", true)?;
        let crossing_entries = section_entries(file, &mut root, "pedestrian_crossings", false)?;

        let bad = |element: &'static str, id: &str, e: serde_json::Error| MapError::BadElement {
            file: file.to_string(),
            element,
            id: id.to_string(),
            message: e.to_string(),
        };
        let mut specs = Vec::with_capacity(lane_entries.len());
        for (key, value) in lane_entries {
            let lane: Av2Lane =
                serde_json::from_value(value).map_err(|e| bad("lane segment", &key, e))?;
            if key.parse::<u64>().ok() != Some(lane.id) && !key.starts_with('#') {
                return Err(MapError::IdMismatch {
                    file: file.to_string(),
                    key,
                    lane_id: lane.id,
                });
            }
            let lane_type = LaneType::from_av2_name(&lane.lane_type).ok_or_else(|| {
                MapError::UnknownLaneType {
                    file: file.to_string(),
                    lane_id: lane.id,
                    value: lane.lane_type.clone(),
                }
            })?;
            specs.push(LaneSegmentSpec {
                id: lane.id,
                lane_type,
                is_intersection: lane.is_intersection,
                left_boundary: points(&lane.left_lane_boundary),
                right_boundary: points(&lane.right_lane_boundary),
                left_mark_type: lane.left_lane_mark_type.unwrap_or_default(),
                right_mark_type: lane.right_lane_mark_type.unwrap_or_default(),
                centerline: lane.centerline.as_deref().map(points),
                successors: lane.successors,
                predecessors: lane.predecessors,
                left_neighbor: lane.left_neighbor_id,
                right_neighbor: lane.right_neighbor_id,
            });
        }
        let mut areas = Vec::with_capacity(area_entries.len());
        for (key, value) in area_entries {
            let a: Av2Area =
                serde_json::from_value(value).map_err(|e| bad("drivable area", &key, e))?;
            areas.push(DrivableArea {
                id: a.id,
                boundary: points(&a.area_boundary),
            });
        }
        let mut crossings = Vec::with_capacity(crossing_entries.len());
        for (key, value) in crossing_entries {
            let c: Av2Crossing =
                serde_json::from_value(value).map_err(|e| bad("pedestrian crossing", &key, e))?;
            crossings.push(PedestrianCrossing {
                id: c.id,
                edge1: points(&c.edge1),
                edge2: points(&c.edge2),
            });
        }
        LaneGraph::from_parts(file, specs, areas, crossings)
    }

    /// Writes the graph as Argoverse 2 map JSON (with centerlines; z is 0), which
    /// [`LaneGraph::from_av2_json_str`] reads back.
    pub fn to_av2_json(&self) -> String {
        let mut lanes = serde_json::Map::new();
        for l in &self.lanes {
            let out = OutLane {
                id: l.id,
                is_intersection: l.is_intersection,
                lane_type: l.lane_type.av2_name(),
                left_lane_boundary: out_points(&l.left_boundary),
                right_lane_boundary: out_points(&l.right_boundary),
                left_lane_mark_type: &l.left_mark_type,
                right_lane_mark_type: &l.right_mark_type,
                left_neighbor_id: l.left_neighbor,
                right_neighbor_id: l.right_neighbor,
                predecessors: &l.predecessors,
                successors: &l.successors,
                centerline: out_points(&l.centerline),
            };
            lanes.insert(
                l.id.to_string(),
                serde_json::to_value(out).unwrap_or(Value::Null),
            );
        }
        let mut areas = serde_json::Map::new();
        for a in &self.drivable_areas {
            let out = OutArea {
                id: a.id,
                area_boundary: out_points(&a.boundary),
            };
            areas.insert(
                a.id.to_string(),
                serde_json::to_value(out).unwrap_or(Value::Null),
            );
        }
        let mut crossings = serde_json::Map::new();
        for c in &self.pedestrian_crossings {
            let out = OutCrossing {
                id: c.id,
                edge1: out_points(&c.edge1),
                edge2: out_points(&c.edge2),
            };
            crossings.insert(
                c.id.to_string(),
                serde_json::to_value(out).unwrap_or(Value::Null),
            );
        }
        let mut root = serde_json::Map::new();
        root.insert("drivable_areas".into(), Value::Object(areas));
        root.insert("lane_segments".into(), Value::Object(lanes));
        root.insert("pedestrian_crossings".into(), Value::Object(crossings));
        Value::Object(root).to_string()
    }
}
