//! lamp-map: the HD-map lane graph of LAMP.
//!
//! A [`LaneGraph`] holds lane segments ([`LaneSegment`]: type, intersection flag,
//! boundaries, centerline, successors, predecessors, left/right neighbours, width),
//! drivable-area polygons and pedestrian crossings, with R*-trees (rstar) over the
//! centerline segments and the drivable areas. It is built from
//! - Argoverse 2 map JSON ([`LaneGraph::load_av2`], [`LaneGraph::from_av2_json_str`];
//!   centerlines are derived from the boundaries where the file has none), written back
//!   by [`LaneGraph::to_av2_json`];
//! - a procedural generator ([`SyntheticMapConfig`], TOML, plus a seed): multi-lane
//!   roads, curves, 4-way and T intersections with left, straight and right turn lanes.
//!
//! Queries, all in f64 world metres with nalgebra types:
//! - [`LaneGraph::nearest_lanes`], [`LaneGraph::lanes_within`],
//!   [`LaneGraph::in_drivable_area`], [`LaneGraph::polylines_near`] (map polylines for
//!   the model, in any frame);
//! - [`LaneGraph::reachable_lanes`]: the lanes reachable from a pose within a distance
//!   budget along successors and same-direction neighbours ([`ReachableSet`], with
//!   [`ReachableSet::distance_to`] for the intention selector's teacher);
//! - [`LaneGraph::match_trajectory`] / [`ReachableSet::match_trajectory`]: the lanes a
//!   trajectory follows, step connectivity, driving against the lane direction — the
//!   lane rules of the FR metric.
//!
//! Map-edge exits (successor, predecessor or neighbour ids that name no lane of the file,
//! as in every cropped AV2 map) are kept and counted in [`MapStats`], never errors.
//!
//! ```
//! use lamp_map::{Isometry2, LaneGraph, Point2, SyntheticMapConfig, Vector2};
//!
//! let graph = SyntheticMapConfig::default().generate(7).unwrap();
//! let lane = &graph.lanes()[0];
//! let start = lane.point_at(1.0);
//! let pose = Isometry2::new(Vector2::new(start.x, start.y), lane.heading_at(1.0));
//! let nearest = graph.nearest_lanes(&pose, 1, 5.0);
//! assert_eq!(nearest[0].lane_id, lane.id);
//! assert!(graph.in_drivable_area(&start));
//! let reachable = graph.reachable_lanes(&pose, 100.0);
//! assert!(reachable.contains(lane.id));
//! assert!(reachable.distance_to(&start) < 1e-6);
//! let ahead = lane.point_at(3.0);
//! let m = graph.match_trajectory(&pose, &[lane.point_at(2.0), ahead]);
//! assert!(m.follows_lane_rules());
//! # let _ = Point2::new(0.0, 0.0);
//! ```
#![warn(missing_docs)]

mod av2;
pub mod bounds;
mod error;
pub mod fuzzing;
pub mod geometry;
mod graph;
mod matching;
mod query;
mod reach;
mod synthetic;

pub use error::MapError;
pub use graph::{
    DrivableArea, LaneGraph, LaneId, LaneSegment, LaneSegmentSpec, LaneType, MapStats,
    PedestrianCrossing,
};
pub use matching::{StepLaneMatch, TrajectoryLaneMatch, TrajectoryMatchConfig};
pub use nalgebra::{Isometry2, Point2, Vector2};
pub use query::{LaneMatch, LanePiece, LanePieces, LaneProjection, MapPolyline};
pub use reach::{LaneRoute, ReachableConfig, ReachableLane, ReachableSet};
pub use synthetic::{DEFAULT_MAP_SEED, SyntheticMapConfig, SyntheticMapError};
