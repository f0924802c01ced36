//! Reader and writer of Argoverse 2 scenario parquet files, with exactly the real schema.
//!
//! A scenario file has one row per track per step where the track exists, tracks one
//! after another, with the columns of [`scenario_schema`] (the schema of the real AV2
//! files, as written by the AV2 API through pandas and pyarrow): `observed`, `track_id`,
//! `object_type`, `object_category`, `timestep`, `position_x`, `position_y`, `heading`,
//! `velocity_x`, `velocity_y`, `scenario_id`, `start_timestamp`, `end_timestamp`,
//! `num_timestamps`, `focal_track_id`, `city`, `map_id`, `slice_id`. Every column is
//! nullable; strings are UTF-8, integers int64 (`map_id` uint64), the two timestamps
//! doubles (nanoseconds), as the real files written by fastparquet have them.
//!
//! [`read_scenario`] reads a file into a [`Scenario`] as the AV2 API's
//! `load_argoverse_scenario_parquet` does (tracks in order of first appearance, type and
//! category from each track's first row); [`write_scenario`] (or a [`ScenarioWriter`],
//! which keeps its buffers from one file to the next) writes one so that it reads back
//! identical. The encodings are chosen for writing speed (dictionary strings,
//! delta-packed integers, no statistics); any parquet reader reads them.

use std::collections::HashMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use arrow_array::types::Int32Type;
use arrow_array::{
    Array, ArrayRef, BooleanArray, DictionaryArray, Float64Array, Int32Array, Int64Array,
    LargeStringArray, RecordBatch, StringArray, UInt64Array,
};
use arrow_schema::{ArrowError, DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::arrow_writer::ArrowWriterOptions;
use parquet::arrow::{ArrowSchemaConverter, ArrowWriter, add_encoded_arrow_schema_to_metadata};
use parquet::basic::{Compression, Encoding};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::SchemaDescriptor;

use crate::scenario::{ObjectState, ObjectType, Scenario, Track, TrackCategory};

/// Column names of the scenario parquet, in file order.
pub const COLUMNS: [&str; 18] = [
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
    "focal_track_id",
    "city",
    "map_id",
    "slice_id",
];

/// The arrow schema of an AV2 scenario parquet file: the columns of [`COLUMNS`] with
/// the types and nullability of the real files.
pub fn scenario_schema() -> SchemaRef {
    static SCHEMA: OnceLock<SchemaRef> = OnceLock::new();
    SCHEMA
        .get_or_init(|| {
            let field = |name: &str, data_type: DataType| Field::new(name, data_type, true);
            Arc::new(Schema::new(vec![
                field("observed", DataType::Boolean),
                field("track_id", DataType::Utf8),
                field("object_type", DataType::Utf8),
                field("object_category", DataType::Int64),
                field("timestep", DataType::Int64),
                field("position_x", DataType::Float64),
                field("position_y", DataType::Float64),
                field("heading", DataType::Float64),
                field("velocity_x", DataType::Float64),
                field("velocity_y", DataType::Float64),
                field("scenario_id", DataType::Utf8),
                field("start_timestamp", DataType::Float64),
                field("end_timestamp", DataType::Float64),
                field("num_timestamps", DataType::Int64),
                field("focal_track_id", DataType::Utf8),
                field("city", DataType::Utf8),
                field("map_id", DataType::UInt64),
                field("slice_id", DataType::Utf8),
            ]))
        })
        .clone()
}

/// What went wrong reading a scenario parquet file.
#[derive(Debug, thiserror::Error)]
pub enum ReadScenarioError {
    /// The file could not be opened.
    #[error("cannot open scenario file {path}: {source}")]
    Open {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not readable parquet.
    #[error("scenario file {path} is not readable parquet: {source}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: parquet::errors::ParquetError,
    },
    /// A batch of rows could not be decoded.
    #[error("scenario file {path}: cannot decode rows: {source}")]
    Arrow {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: arrow_schema::ArrowError,
    },
    /// A column is missing.
    #[error("scenario file {path} has no column `{column}`")]
    MissingColumn {
        /// The file.
        path: PathBuf,
        /// The column.
        column: &'static str,
    },
    /// A column has another type than the AV2 schema's.
    #[error("scenario file {path}: column `{column}` is {found}, expected {expected}")]
    ColumnType {
        /// The file.
        path: PathBuf,
        /// The column.
        column: &'static str,
        /// The type in the file.
        found: DataType,
        /// The AV2 type.
        expected: DataType,
    },
    /// A value is null.
    #[error("scenario file {path}: column `{column}` is null at row {row}")]
    Null {
        /// The file.
        path: PathBuf,
        /// The column.
        column: &'static str,
        /// Row index in the file.
        row: usize,
    },
    /// A value is outside what the schema allows.
    #[error("scenario file {path}: column `{column}` at row {row}: {what}")]
    BadValue {
        /// The file.
        path: PathBuf,
        /// The column.
        column: &'static str,
        /// Row index in the file.
        row: usize,
        /// What is wrong.
        what: String,
    },
    /// The file has no rows, so no scenario id.
    #[error("scenario file {path} has no rows")]
    Empty {
        /// The file.
        path: PathBuf,
    },
}

/// What went wrong writing a scenario parquet file.
#[derive(Debug, thiserror::Error)]
pub enum WriteScenarioError {
    /// The file could not be created.
    #[error("cannot create scenario file {path}: {source}")]
    Create {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Encoding failed.
    #[error("cannot write scenario file {path}: {source}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: parquet::errors::ParquetError,
    },
    /// The rows did not form a valid batch.
    #[error("cannot build the rows of scenario {scenario_id}: {source}")]
    Arrow {
        /// The scenario.
        scenario_id: String,
        /// The cause.
        source: arrow_schema::ArrowError,
    },
    /// A number does not fit the schema's integer columns.
    #[error("scenario {scenario_id}: {what} does not fit an int64 column")]
    Overflow {
        /// The scenario.
        scenario_id: String,
        /// Which number.
        what: &'static str,
    },
}

/// One string column, either arrow string layout.
enum Strings<'a> {
    Small(&'a StringArray),
    Large(&'a LargeStringArray),
}

impl Strings<'_> {
    fn get(&self, row: usize) -> Option<&str> {
        match self {
            Strings::Small(a) => (!a.is_null(row)).then(|| a.value(row)),
            Strings::Large(a) => (!a.is_null(row)).then(|| a.value(row)),
        }
    }
}

/// The columns of one record batch, typed.
struct Columns<'a> {
    observed: &'a BooleanArray,
    track_id: Strings<'a>,
    object_type: Strings<'a>,
    object_category: &'a Int64Array,
    timestep: &'a Int64Array,
    position_x: &'a Float64Array,
    position_y: &'a Float64Array,
    heading: &'a Float64Array,
    velocity_x: &'a Float64Array,
    velocity_y: &'a Float64Array,
    scenario_id: Strings<'a>,
    start_timestamp: &'a Float64Array,
    end_timestamp: &'a Float64Array,
    num_timestamps: &'a Int64Array,
    focal_track_id: Strings<'a>,
    city: Strings<'a>,
    map_id: Option<&'a UInt64Array>,
    slice_id: Option<Strings<'a>>,
}

fn column<'a>(
    batch: &'a RecordBatch,
    path: &Path,
    name: &'static str,
) -> Result<&'a ArrayRef, ReadScenarioError> {
    batch
        .column_by_name(name)
        .ok_or_else(|| ReadScenarioError::MissingColumn {
            path: path.to_path_buf(),
            column: name,
        })
}

fn typed<'a, T: 'static>(
    batch: &'a RecordBatch,
    path: &Path,
    name: &'static str,
    expected: DataType,
) -> Result<&'a T, ReadScenarioError> {
    let array = column(batch, path, name)?;
    array
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| ReadScenarioError::ColumnType {
            path: path.to_path_buf(),
            column: name,
            found: array.data_type().clone(),
            expected,
        })
}

fn strings<'a>(
    batch: &'a RecordBatch,
    path: &Path,
    name: &'static str,
) -> Result<Strings<'a>, ReadScenarioError> {
    let array = column(batch, path, name)?;
    if let Some(a) = array.as_any().downcast_ref::<StringArray>() {
        return Ok(Strings::Small(a));
    }
    if let Some(a) = array.as_any().downcast_ref::<LargeStringArray>() {
        return Ok(Strings::Large(a));
    }
    Err(ReadScenarioError::ColumnType {
        path: path.to_path_buf(),
        column: name,
        found: array.data_type().clone(),
        expected: DataType::Utf8,
    })
}

impl<'a> Columns<'a> {
    fn new(batch: &'a RecordBatch, path: &Path) -> Result<Columns<'a>, ReadScenarioError> {
        let ints = |name| typed::<Int64Array>(batch, path, name, DataType::Int64);
        let floats = |name| typed::<Float64Array>(batch, path, name, DataType::Float64);
        Ok(Columns {
            observed: typed::<BooleanArray>(batch, path, "observed", DataType::Boolean)?,
            track_id: strings(batch, path, "track_id")?,
            object_type: strings(batch, path, "object_type")?,
            object_category: ints("object_category")?,
            timestep: ints("timestep")?,
            position_x: floats("position_x")?,
            position_y: floats("position_y")?,
            heading: floats("heading")?,
            velocity_x: floats("velocity_x")?,
            velocity_y: floats("velocity_y")?,
            scenario_id: strings(batch, path, "scenario_id")?,
            start_timestamp: floats("start_timestamp")?,
            end_timestamp: floats("end_timestamp")?,
            num_timestamps: ints("num_timestamps")?,
            focal_track_id: strings(batch, path, "focal_track_id")?,
            city: strings(batch, path, "city")?,
            map_id: match batch.column_by_name("map_id") {
                Some(_) => Some(typed::<UInt64Array>(
                    batch,
                    path,
                    "map_id",
                    DataType::UInt64,
                )?),
                None => None,
            },
            slice_id: match batch.column_by_name("slice_id") {
                Some(_) => Some(strings(batch, path, "slice_id")?),
                None => None,
            },
        })
    }
}

/// Reads a row's value or says which column is null.
struct RowReader<'p> {
    path: &'p Path,
    row: usize,
}

impl RowReader<'_> {
    fn null(&self, column: &'static str) -> ReadScenarioError {
        ReadScenarioError::Null {
            path: self.path.to_path_buf(),
            column,
            row: self.row,
        }
    }

    fn bad(&self, column: &'static str, what: String) -> ReadScenarioError {
        ReadScenarioError::BadValue {
            path: self.path.to_path_buf(),
            column,
            row: self.row,
            what,
        }
    }

    fn string<'s>(
        &self,
        array: &'s Strings<'_>,
        row: usize,
        column: &'static str,
    ) -> Result<&'s str, ReadScenarioError> {
        array.get(row).ok_or_else(|| self.null(column))
    }

    fn int(
        &self,
        array: &Int64Array,
        row: usize,
        column: &'static str,
    ) -> Result<i64, ReadScenarioError> {
        if array.is_null(row) {
            return Err(self.null(column));
        }
        Ok(array.value(row))
    }

    fn timestamp(
        &self,
        array: &Float64Array,
        row: usize,
        column: &'static str,
    ) -> Result<i64, ReadScenarioError> {
        let value = self.float(array, row, column)?;
        // 2^63 as a double: the first value past i64's range.
        if !value.is_finite() || value.fract() != 0.0 || value.abs() >= 9.223_372_036_854_776e18 {
            return Err(self.bad(
                column,
                format!("{value} is not a time in integer nanoseconds"),
            ));
        }
        Ok(value as i64)
    }

    fn float(
        &self,
        array: &Float64Array,
        row: usize,
        column: &'static str,
    ) -> Result<f64, ReadScenarioError> {
        if array.is_null(row) {
            return Err(self.null(column));
        }
        Ok(array.value(row))
    }
}

/// Reads an AV2 scenario parquet file.
///
/// Tracks come in the order of their first row, states sorted by step. Values are
/// checked for nulls, known object types and categories, and steps within
/// `num_timestamps`; positions are not checked for finiteness here (that is
/// [`Scenario::to_scene`]'s job), so a file round-trips whatever it holds.
pub fn read_scenario(path: &Path) -> Result<Scenario, ReadScenarioError> {
    let file = File::open(path).map_err(|source| ReadScenarioError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.with_batch_size(8192).build())
        .map_err(|source| ReadScenarioError::Parquet {
            path: path.to_path_buf(),
            source,
        })?;
    let mut header: Option<Scenario> = None;
    let mut tracks: Vec<Track> = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    let mut base_row = 0usize;
    for batch in reader {
        let batch = batch.map_err(|source| ReadScenarioError::Arrow {
            path: path.to_path_buf(),
            source,
        })?;
        let c = Columns::new(&batch, path)?;
        for row in 0..batch.num_rows() {
            let r = RowReader {
                path,
                row: base_row + row,
            };
            if header.is_none() {
                let num = r.int(c.num_timestamps, row, "num_timestamps")?;
                let num = usize::try_from(num)
                    .map_err(|_| r.bad("num_timestamps", format!("{num} is negative")))?;
                header = Some(Scenario {
                    scenario_id: r.string(&c.scenario_id, row, "scenario_id")?.to_string(),
                    city: r.string(&c.city, row, "city")?.to_string(),
                    focal_track_id: r
                        .string(&c.focal_track_id, row, "focal_track_id")?
                        .to_string(),
                    start_timestamp: r.timestamp(c.start_timestamp, row, "start_timestamp")?,
                    end_timestamp: r.timestamp(c.end_timestamp, row, "end_timestamp")?,
                    num_timestamps: num,
                    map_id: c
                        .map_id
                        .and_then(|a| (!a.is_null(row)).then(|| a.value(row))),
                    slice_id: c
                        .slice_id
                        .as_ref()
                        .and_then(|a| a.get(row))
                        .map(str::to_string),
                    tracks: Vec::new(),
                });
            }
            let num_timestamps = header.as_ref().map_or(0, |h| h.num_timestamps);
            if c.observed.is_null(row) {
                return Err(r.null("observed"));
            }
            let observed = c.observed.value(row);
            let timestep = r.int(c.timestep, row, "timestep")?;
            let timestep = usize::try_from(timestep)
                .ok()
                .filter(|t| *t < num_timestamps)
                .ok_or_else(|| {
                    r.bad(
                        "timestep",
                        format!("{timestep} is outside 0..{num_timestamps}"),
                    )
                })?;
            let state = ObjectState {
                observed,
                timestep,
                position: [
                    r.float(c.position_x, row, "position_x")?,
                    r.float(c.position_y, row, "position_y")?,
                ],
                heading: r.float(c.heading, row, "heading")?,
                velocity: [
                    r.float(c.velocity_x, row, "velocity_x")?,
                    r.float(c.velocity_y, row, "velocity_y")?,
                ],
            };
            let track_id = r.string(&c.track_id, row, "track_id")?;
            match index.get(track_id) {
                Some(&i) => tracks[i].object_states.push(state),
                None => {
                    let type_name = r.string(&c.object_type, row, "object_type")?;
                    let object_type = ObjectType::parse(type_name).ok_or_else(|| {
                        r.bad(
                            "object_type",
                            format!("`{type_name}` is not an AV2 object type"),
                        )
                    })?;
                    let code = r.int(c.object_category, row, "object_category")?;
                    let category = TrackCategory::from_code(code).ok_or_else(|| {
                        r.bad(
                            "object_category",
                            format!("{code} is not a track category (0 to 3)"),
                        )
                    })?;
                    index.insert(track_id.to_string(), tracks.len());
                    tracks.push(Track {
                        track_id: track_id.to_string(),
                        object_type,
                        category,
                        object_states: vec![state],
                    });
                }
            }
        }
        base_row += batch.num_rows();
    }
    let Some(mut scenario) = header else {
        return Err(ReadScenarioError::Empty {
            path: path.to_path_buf(),
        });
    };
    for track in &mut tracks {
        track.object_states.sort_by_key(|s| s.timestep);
    }
    scenario.tracks = tracks;
    Ok(scenario)
}

/// The schema of the batches written: [`scenario_schema`] with the string columns as
/// arrow dictionaries (each distinct string is then hashed once per file, not once per
/// row). The file still has the physical schema and the arrow schema hint of
/// [`scenario_schema`], so it reads back with plain UTF-8 columns.
fn write_schema() -> SchemaRef {
    static SCHEMA: OnceLock<SchemaRef> = OnceLock::new();
    SCHEMA
        .get_or_init(|| {
            let fields: Vec<Field> = scenario_schema()
                .fields()
                .iter()
                .map(|f| match f.data_type() {
                    DataType::Utf8 => Field::new(
                        f.name(),
                        DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)),
                        f.is_nullable(),
                    ),
                    _ => f.as_ref().clone(),
                })
                .collect();
            Arc::new(Schema::new(fields))
        })
        .clone()
}

/// Writer settings, chosen for speed (the values read back the same whatever the
/// encoding): one row group, no statistics (no reader of scenarios uses them); the string
/// columns dictionary encoded (a scenario has a handful of distinct strings: track ids,
/// object types and per-file constants), the integers delta packed, the doubles plain;
/// snappy, except on the noisy state doubles where it finds nothing to compress.
fn writer_options() -> Result<ArrowWriterOptions, parquet::errors::ParquetError> {
    static SETTINGS: OnceLock<Result<(WriterProperties, SchemaDescriptor), String>> =
        OnceLock::new();
    let settings = SETTINGS.get_or_init(|| {
        let schema = scenario_schema();
        let mut builder = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_dictionary_enabled(false)
            .set_statistics_enabled(EnabledStatistics::None)
            .set_offset_index_disabled(true)
            // A scenario's rows in one batch per column (a few thousand rows).
            .set_write_batch_size(1 << 16);
        for f in schema.fields() {
            let column = || f.name().as_str().into();
            builder = match f.name().as_str() {
                // Noisy doubles: snappy finds nothing to compress.
                "position_x" | "position_y" | "heading" | "velocity_x" | "velocity_y" => {
                    builder.set_column_compression(column(), Compression::UNCOMPRESSED)
                }
                _ if f.data_type() == &DataType::Utf8 => {
                    builder.set_column_dictionary_enabled(column(), true)
                }
                // Steps count up, the others are constant along a track or a file.
                _ if matches!(f.data_type(), DataType::Int64 | DataType::UInt64) => {
                    builder.set_column_encoding(column(), Encoding::DELTA_BINARY_PACKED)
                }
                _ => builder,
            };
        }
        let mut props = builder.build();
        add_encoded_arrow_schema_to_metadata(&schema, &mut props);
        let parquet_schema = ArrowSchemaConverter::new()
            .convert(&schema)
            .map_err(|e| e.to_string())?;
        Ok((props, parquet_schema))
    });
    let (props, parquet_schema) = settings
        .as_ref()
        .map_err(|e| parquet::errors::ParquetError::General(e.clone()))?;
    Ok(ArrowWriterOptions::new()
        .with_properties(props.clone())
        .with_parquet_schema(parquet_schema.clone())
        .with_skip_arrow_metadata(true))
}

/// A string column of `rows` rows: the dictionary `values` indexed by `keys`.
fn dictionary_column(keys: &Int32Array, values: StringArray) -> Result<ArrayRef, ArrowError> {
    Ok(Arc::new(DictionaryArray::<Int32Type>::try_new(
        keys.clone(),
        Arc::new(values),
    )?))
}

/// The rows of a scenario as an arrow batch with the string columns as dictionaries (see
/// [`write_schema`]).
fn scenario_batch(scenario: &Scenario) -> Result<RecordBatch, WriteScenarioError> {
    let overflow = |what| WriteScenarioError::Overflow {
        scenario_id: scenario.scenario_id.clone(),
        what,
    };
    let arrow_error = |source| WriteScenarioError::Arrow {
        scenario_id: scenario.scenario_id.clone(),
        source,
    };
    let rows: usize = scenario.tracks.iter().map(|t| t.object_states.len()).sum();
    let num_timestamps =
        i64::try_from(scenario.num_timestamps).map_err(|_| overflow("num_timestamps"))?;
    let tracks = i32::try_from(scenario.tracks.len()).map_err(|_| overflow("track count"))?;
    let mut observed = Vec::with_capacity(rows);
    let mut track = Vec::with_capacity(rows);
    let mut object_category = Vec::with_capacity(rows);
    let mut timestep = Vec::with_capacity(rows);
    let mut position_x = Vec::with_capacity(rows);
    let mut position_y = Vec::with_capacity(rows);
    let mut heading = Vec::with_capacity(rows);
    let mut velocity_x = Vec::with_capacity(rows);
    let mut velocity_y = Vec::with_capacity(rows);
    for (k, t) in (0..tracks).zip(&scenario.tracks) {
        let category = t.category.code();
        for state in &t.object_states {
            observed.push(state.observed);
            track.push(k);
            object_category.push(category);
            timestep.push(i64::try_from(state.timestep).map_err(|_| overflow("timestep"))?);
            position_x.push(state.position[0]);
            position_y.push(state.position[1]);
            heading.push(state.heading);
            velocity_x.push(state.velocity[0]);
            velocity_y.push(state.velocity[1]);
        }
    }
    let track = Int32Array::from(track);
    let zeros = Int32Array::from(vec![0; rows]);
    let constant_str = |value: Option<&str>| -> Result<ArrayRef, WriteScenarioError> {
        match value {
            Some(v) => dictionary_column(&zeros, StringArray::from(vec![v])).map_err(arrow_error),
            None => dictionary_column(&Int32Array::new_null(rows), StringArray::from(vec![""]))
                .map_err(arrow_error),
        }
    };
    let repeat_int = |value: i64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(
            value, rows,
        )))
    };
    let repeat_float = |value: f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(std::iter::repeat_n(
            value, rows,
        )))
    };
    let map_id: ArrayRef = match scenario.map_id {
        Some(v) => Arc::new(UInt64Array::from_iter_values(std::iter::repeat_n(v, rows))),
        None => Arc::new(UInt64Array::new_null(rows)),
    };
    let track_ids = StringArray::from_iter_values(scenario.tracks.iter().map(|t| &t.track_id));
    let object_types =
        StringArray::from_iter_values(scenario.tracks.iter().map(|t| t.object_type.as_str()));
    let columns: Vec<ArrayRef> = vec![
        Arc::new(BooleanArray::from(observed)),
        dictionary_column(&track, track_ids).map_err(arrow_error)?,
        dictionary_column(&track, object_types).map_err(arrow_error)?,
        Arc::new(Int64Array::from(object_category)),
        Arc::new(Int64Array::from(timestep)),
        Arc::new(Float64Array::from(position_x)),
        Arc::new(Float64Array::from(position_y)),
        Arc::new(Float64Array::from(heading)),
        Arc::new(Float64Array::from(velocity_x)),
        Arc::new(Float64Array::from(velocity_y)),
        constant_str(Some(&scenario.scenario_id))?,
        repeat_float(scenario.start_timestamp as f64),
        repeat_float(scenario.end_timestamp as f64),
        repeat_int(num_timestamps),
        constant_str(Some(&scenario.focal_track_id))?,
        constant_str(Some(&scenario.city))?,
        map_id,
        constant_str(scenario.slice_id.as_deref())?,
    ];
    RecordBatch::try_new(write_schema(), columns).map_err(arrow_error)
}

/// Writes scenario parquet files, keeping its file buffer from one file to the next
/// (what `lamp-sim dataset` uses; [`write_scenario`] makes one per call).
#[derive(Debug, Default)]
pub struct ScenarioWriter {
    file: Vec<u8>,
}

impl ScenarioWriter {
    /// A writer with empty buffers.
    pub fn new() -> ScenarioWriter {
        ScenarioWriter::default()
    }

    /// Encodes a scenario as AV2 scenario parquet into the writer's buffer and returns it.
    pub fn encode(
        &mut self,
        scenario: &Scenario,
        path_for_errors: &Path,
    ) -> Result<&[u8], WriteScenarioError> {
        let batch = scenario_batch(scenario)?;
        let parquet_error = |source| WriteScenarioError::Parquet {
            path: path_for_errors.to_path_buf(),
            source,
        };
        self.file.clear();
        let options = writer_options().map_err(parquet_error)?;
        let mut writer = ArrowWriter::try_new_with_options(&mut self.file, write_schema(), options)
            .map_err(parquet_error)?;
        writer.write(&batch).map_err(parquet_error)?;
        writer.close().map_err(parquet_error)?;
        Ok(&self.file)
    }

    /// Writes a scenario as an AV2 scenario parquet file (it reads back identical with
    /// [`read_scenario`]).
    pub fn write(&mut self, scenario: &Scenario, path: &Path) -> Result<(), WriteScenarioError> {
        let bytes = self.encode(scenario, path)?;
        std::fs::write(path, bytes).map_err(|source| WriteScenarioError::Create {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Writes a scenario as AV2 scenario parquet to any writer.
pub fn write_scenario_to<W: Write>(
    scenario: &Scenario,
    mut sink: W,
    path_for_errors: &Path,
) -> Result<W, WriteScenarioError> {
    let mut writer = ScenarioWriter::new();
    let bytes = writer.encode(scenario, path_for_errors)?;
    sink.write_all(bytes)
        .map_err(|source| WriteScenarioError::Create {
            path: path_for_errors.to_path_buf(),
            source,
        })?;
    Ok(sink)
}

/// Writes a scenario as an AV2 scenario parquet file (it reads back identical with
/// [`read_scenario`]).
pub fn write_scenario(scenario: &Scenario, path: &Path) -> Result<(), WriteScenarioError> {
    ScenarioWriter::new().write(scenario, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::NOW_STEP;
    use crate::test_data::real_scenario_file;

    #[test]
    fn reads_the_real_sample() {
        let Some(path) = real_scenario_file() else {
            return;
        };
        let s = read_scenario(&path).unwrap();
        assert_eq!(s.scenario_id, "0a1e6f0a-1817-4a98-b02e-db8c9327d151");
        assert_eq!(s.city, "austin");
        assert_eq!(s.focal_track_id, "138951");
        assert_eq!(s.num_timestamps, 110);
        assert_eq!(s.tracks.len(), 58);
        assert_eq!(s.map_id, Some(74806));
        assert!(s.slice_id.is_some());
        assert_eq!(s.end_timestamp - s.start_timestamp, 109 * 100_000_000);
        let rows: usize = s.tracks.iter().map(|t| t.object_states.len()).sum();
        assert_eq!(rows, 2434);
        let focal = s.focal_track().unwrap();
        assert_eq!(focal.category, TrackCategory::FocalTrack);
        assert_eq!(focal.object_states.len(), 110);
        assert!(
            focal
                .object_states
                .iter()
                .all(|st| st.observed == (st.timestep < 50))
        );
        assert_eq!(
            s.tracks
                .iter()
                .filter(|t| t.category == TrackCategory::FocalTrack)
                .count(),
            1
        );
        assert!(s.tracks.iter().any(|t| t.track_id == "AV"));
        for t in &s.tracks {
            assert!(
                t.object_states
                    .windows(2)
                    .all(|w| w[0].timestep < w[1].timestep)
            );
        }
        // The scene at the last observed step and the future of the scored agents.
        let scene = s.to_scene(NOW_STEP, 0).unwrap();
        let focal_id = crate::track_id_to_u64("138951");
        let focal_agent = scene
            .agents
            .iter()
            .find(|a| a.track_id == focal_id)
            .unwrap();
        assert!(focal_agent.predict);
        assert!(focal_agent.history.iter().all(|h| h.valid));
        let gt = s.ground_truth(NOW_STEP);
        assert!(
            gt.iter()
                .any(|g| g.track_id == focal_id && g.valid.iter().all(|v| *v))
        );
        assert_eq!(gt.len(), scene.agents.iter().filter(|a| a.predict).count());
    }

    #[test]
    fn the_real_schema_is_the_one_written() {
        let Some(path) = real_scenario_file() else {
            return;
        };
        let file = File::open(&path).unwrap();
        let real = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
        let real_fields = real.schema().fields().clone();
        assert_eq!(real_fields, scenario_schema().fields().clone());
        let names: Vec<&str> = real_fields.iter().map(|f| f.name().as_str()).collect();
        assert_eq!(names, COLUMNS);
    }

    #[test]
    fn written_file_reads_back_identical_with_the_real_schema() {
        let Some(path) = real_scenario_file() else {
            return;
        };
        let original = read_scenario(&path).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("scenario_copy.parquet");
        write_scenario(&original, &out).unwrap();
        let copy = read_scenario(&out).unwrap();
        assert_eq!(copy, original);
        let written = ParquetRecordBatchReaderBuilder::try_new(File::open(&out).unwrap()).unwrap();
        let real = ParquetRecordBatchReaderBuilder::try_new(File::open(&path).unwrap()).unwrap();
        assert_eq!(written.schema().fields(), real.schema().fields());
        assert_eq!(
            written.metadata().file_metadata().num_rows(),
            real.metadata().file_metadata().num_rows()
        );
        // Physical parquet schema as well (types, logical types, repetition).
        let physical = |b: &ParquetRecordBatchReaderBuilder<File>| {
            b.metadata()
                .file_metadata()
                .schema_descr()
                .columns()
                .iter()
                .map(|c| (c.name().to_string(), c.physical_type(), c.converted_type()))
                .collect::<Vec<_>>()
        };
        assert_eq!(physical(&written), physical(&real));
    }

    #[test]
    fn bad_files_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        let junk = dir.path().join("junk.parquet");
        std::fs::write(&junk, b"PAR1 this is not parquet").unwrap();
        assert!(matches!(
            read_scenario(&junk),
            Err(ReadScenarioError::Parquet { .. })
        ));
        assert!(matches!(
            read_scenario(&dir.path().join("missing.parquet")),
            Err(ReadScenarioError::Open { .. })
        ));
        // A file with an unknown object type and one with a step past the end.
        let mut s = Scenario {
            scenario_id: "x".into(),
            city: "c".into(),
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
                object_states: vec![ObjectState {
                    observed: true,
                    timestep: 200,
                    position: [0.0, 0.0],
                    heading: 0.0,
                    velocity: [0.0, 0.0],
                }],
            }],
        };
        let bad = dir.path().join("bad.parquet");
        write_scenario(&s, &bad).unwrap();
        assert!(matches!(
            read_scenario(&bad),
            Err(ReadScenarioError::BadValue {
                column: "timestep",
                ..
            })
        ));
        s.tracks.clear();
        write_scenario(&s, &bad).unwrap();
        assert!(matches!(
            read_scenario(&bad),
            Err(ReadScenarioError::Empty { .. })
        ));
    }

    #[test]
    fn missing_optional_ids_round_trip_as_none() {
        let s = Scenario {
            scenario_id: "y".into(),
            city: "synthetic".into(),
            focal_track_id: "AV".into(),
            start_timestamp: 1_000_000,
            end_timestamp: 1_000_000 + 109 * 100_000_000,
            num_timestamps: 110,
            map_id: None,
            slice_id: None,
            tracks: vec![Track {
                track_id: "AV".into(),
                object_type: ObjectType::Bus,
                category: TrackCategory::FocalTrack,
                object_states: (0..110)
                    .map(|t| ObjectState {
                        observed: t < 50,
                        timestep: t,
                        position: [t as f64 * 0.5, -3.25],
                        heading: 0.1,
                        velocity: [5.0, 0.0],
                    })
                    .collect(),
            }],
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.parquet");
        write_scenario(&s, &p).unwrap();
        assert_eq!(read_scenario(&p).unwrap(), s);
    }
}
