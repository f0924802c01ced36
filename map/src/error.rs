//! Errors of loading and building a lane graph.

/// Why a map file (or string) could not be turned into a lane graph.
///
/// Every variant names the file (`"<string>"` for a map given as a string) and, where
/// one is involved, the lane segment or other map element at fault.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The file could not be read.
    #[error("map {file}: cannot read: {source}")]
    Io {
        /// The map file.
        file: String,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// The file is not valid JSON.
    #[error("map {file}: not valid JSON: {source}")]
    Json {
        /// The map file.
        file: String,
        /// What the JSON parser said (with line and column).
        source: serde_json::Error,
    },
    /// A required top-level section (`lane_segments`, `drivable_areas`) is missing or
    /// not an object or array.
    #[error("map {file}: section `{section}` is missing or not an object")]
    MissingSection {
        /// The map file.
        file: String,
        /// The section's name.
        section: &'static str,
    },
    /// A map element lacks a required field or a field has the wrong type.
    #[error("map {file}: {element} {id}: {message}")]
    BadElement {
        /// The map file.
        file: String,
        /// What kind of element: `lane segment`, `drivable area`, `pedestrian crossing`.
        element: &'static str,
        /// The element's id (its key in the file).
        id: String,
        /// What the parser said, naming the field.
        message: String,
    },
    /// A lane segment's `id` field differs from its key in `lane_segments`.
    #[error("map {file}: lane segment under key {key} has id {lane_id}")]
    IdMismatch {
        /// The map file.
        file: String,
        /// The key the lane segment is stored under.
        key: String,
        /// The id the lane segment says it has.
        lane_id: u64,
    },
    /// Two lane segments share an id.
    #[error("map {file}: lane segment id {lane_id} appears twice")]
    DuplicateLane {
        /// The map file.
        file: String,
        /// The repeated id.
        lane_id: u64,
    },
    /// A polyline of an element has fewer points than it needs.
    #[error("map {file}: {element} {id}: `{field}` has {points} points, needs at least {needed}")]
    TooFewPoints {
        /// The map file.
        file: String,
        /// What kind of element.
        element: &'static str,
        /// The element's id.
        id: u64,
        /// Which polyline (`left_lane_boundary`, `area_boundary`, ...).
        field: &'static str,
        /// How many points it has.
        points: usize,
        /// How many it needs.
        needed: usize,
    },
    /// A coordinate of an element is NaN or infinite.
    #[error("map {file}: {element} {id}: `{field}` holds a non-finite coordinate")]
    NonFinite {
        /// The map file.
        file: String,
        /// What kind of element.
        element: &'static str,
        /// The element's id.
        id: u64,
        /// Which polyline.
        field: &'static str,
    },
    /// A lane segment's `lane_type` is not one of `VEHICLE`, `BIKE`, `BUS`.
    #[error("map {file}: lane segment {lane_id}: unknown lane_type {value:?}")]
    UnknownLaneType {
        /// The map file.
        file: String,
        /// The lane segment.
        lane_id: u64,
        /// The value found.
        value: String,
    },
    /// The file is larger than [`crate::bounds::MAX_MAP_FILE_BYTES`].
    #[error("map {file}: {bytes} bytes, more than the {max} a map may have")]
    FileTooLarge {
        /// The map file.
        file: String,
        /// Its size.
        bytes: u64,
        /// The bound.
        max: u64,
    },
    /// The file is not valid UTF-8 (cut inside a multi-byte character, say).
    #[error("map {file}: not valid UTF-8 at byte {offset} (in element {element})")]
    NotUtf8 {
        /// The map file.
        file: String,
        /// Byte offset of the first invalid byte.
        offset: usize,
        /// The key of the element whose text encloses it (`?` when none).
        element: String,
    },
    /// A section holds more elements than [`crate::bounds::MAX_SECTION_ELEMENTS`].
    #[error("map {file}: section `{section}` has {count} elements, more than {max}")]
    TooManyElements {
        /// The map file.
        file: String,
        /// The section's name.
        section: &'static str,
        /// How many it has.
        count: usize,
        /// The bound.
        max: usize,
    },
    /// A polyline has more points than [`crate::bounds::MAX_POLYLINE_POINTS`].
    #[error("map {file}: {element} {id}: `{field}` has {points} points, more than {max}")]
    TooManyPoints {
        /// The map file.
        file: String,
        /// What kind of element.
        element: &'static str,
        /// The element's id.
        id: u64,
        /// Which polyline.
        field: &'static str,
        /// How many points it has.
        points: usize,
        /// The bound.
        max: usize,
    },
    /// A coordinate is finite but beyond [`crate::bounds::MAX_COORDINATE_M`].
    #[error("map {file}: {element} {id}: `{field}` holds coordinate {value:e}, beyond +-{max:e} m")]
    CoordinateOutOfRange {
        /// The map file.
        file: String,
        /// What kind of element.
        element: &'static str,
        /// The element's id.
        id: u64,
        /// Which polyline.
        field: &'static str,
        /// The coordinate found.
        value: f64,
        /// The bound.
        max: f64,
    },
    /// A lane boundary or centerline is longer than [`crate::bounds::MAX_LANE_LENGTH_M`].
    #[error("map {file}: lane segment {id}: `{field}` is {length:.0} m long, more than {max} m")]
    LaneTooLong {
        /// The map file.
        file: String,
        /// The lane segment.
        id: u64,
        /// Which polyline.
        field: &'static str,
        /// Its length, metres.
        length: f64,
        /// The bound.
        max: f64,
    },
    /// A lane lists more successors or predecessors than
    /// [`crate::bounds::MAX_LINKS_PER_LANE`].
    #[error("map {file}: lane segment {id}: `{field}` lists {count} ids, more than {max}")]
    TooManyLinks {
        /// The map file.
        file: String,
        /// The lane segment.
        id: u64,
        /// `successors` or `predecessors`.
        field: &'static str,
        /// How many it lists.
        count: usize,
        /// The bound.
        max: usize,
    },
}
