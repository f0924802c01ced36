//! What a map may hold: the bounds every loaded or built lane graph is checked against.
//!
//! Real Argoverse 2 maps lie far inside them (city-frame coordinates of a few
//! kilometres, lane segments under 200 m with at most about 50 boundary points, drivable
//! areas of a few hundred points). They exist so that a corrupt or hostile file is
//! refused with a [`crate::MapError`] naming the element, instead of running a loader or
//! a query out of memory or time: every polyline is short in points and in metres, so
//! densifying it (derived centerlines, [`crate::geometry::resample_spacing`]) stays
//! small.

/// Largest absolute x or y coordinate, metres (UTM northings are below 1e7).
pub const MAX_COORDINATE_M: f64 = 1.0e7;
/// Most points of one polyline (a lane boundary or centerline, an area boundary, a
/// crossing edge).
pub const MAX_POLYLINE_POINTS: usize = 10_000;
/// Longest lane boundary or centerline, metres.
pub const MAX_LANE_LENGTH_M: f64 = 10_000.0;
/// Most successor or predecessor ids of one lane segment.
pub const MAX_LINKS_PER_LANE: usize = 256;
/// Most elements of one section (`lane_segments`, `drivable_areas`,
/// `pedestrian_crossings`).
pub const MAX_SECTION_ELEMENTS: usize = 1_000_000;
/// Largest map file read, bytes.
pub const MAX_MAP_FILE_BYTES: u64 = 512 << 20;
/// Most points [`crate::geometry::resample_spacing`] returns: a spacing finer than the
/// polyline's length over this many points is widened to it.
pub const MAX_RESAMPLED_POINTS: usize = 100_000;
