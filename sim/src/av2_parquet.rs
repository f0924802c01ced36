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
//! identical. The writer encodes the pages itself, for speed (the parquet crate
//! writes the page headers and the footer): one row group, one data page per column,
//! standard encodings only (dictionary pages with RLE runs, one per track, for the
//! strings, integers and timestamps; bit-packed steps; plain doubles and booleans), no
//! compression and no statistics, so any parquet reader reads them.

use std::collections::HashMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use bytes::Bytes;
use parquet::basic::{Compression, Encoding, Type as PhysicalType};
use parquet::column::page::{CompressedPage, Page, PageWriter};
use parquet::column::reader::{ColumnReaderImpl, get_typed_column_reader};
use parquet::column::writer::ColumnCloseResult;
use parquet::data_type::{BoolType, ByteArray, ByteArrayType, DataType, DoubleType, Int64Type};
use parquet::errors::ParquetError;
use parquet::file::metadata::ColumnChunkMetaData;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::reader::{FileReader, RowGroupReader, SerializedFileReader};
use parquet::file::writer::{
    SerializedFileWriter, SerializedPageWriter, SerializedRowGroupWriter, TrackedWrite,
};
use parquet::schema::types::{ColumnDescPtr, SchemaDescPtr, SchemaDescriptor};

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

/// The parquet schema of an AV2 scenario parquet file: the columns of [`COLUMNS`] with
/// the physical and logical types and the nullability of the real files (every column
/// optional; strings UTF-8 byte arrays, integers int64, `map_id` unsigned int64, the
/// timestamps and the states doubles).
pub fn scenario_schema() -> SchemaDescPtr {
    static SCHEMA: OnceLock<SchemaDescPtr> = OnceLock::new();
    SCHEMA
        .get_or_init(|| {
            let message = "message schema {
                OPTIONAL BOOLEAN observed;
                OPTIONAL BYTE_ARRAY track_id (STRING);
                OPTIONAL BYTE_ARRAY object_type (STRING);
                OPTIONAL INT64 object_category;
                OPTIONAL INT64 timestep;
                OPTIONAL DOUBLE position_x;
                OPTIONAL DOUBLE position_y;
                OPTIONAL DOUBLE heading;
                OPTIONAL DOUBLE velocity_x;
                OPTIONAL DOUBLE velocity_y;
                OPTIONAL BYTE_ARRAY scenario_id (STRING);
                OPTIONAL DOUBLE start_timestamp;
                OPTIONAL DOUBLE end_timestamp;
                OPTIONAL INT64 num_timestamps;
                OPTIONAL BYTE_ARRAY focal_track_id (STRING);
                OPTIONAL BYTE_ARRAY city (STRING);
                OPTIONAL INT64 map_id (INTEGER(64, false));
                OPTIONAL BYTE_ARRAY slice_id (STRING);
            }";
            // A constant of this file: the tests parse it (`the_schema_parses`).
            let root = parquet::schema::parser::parse_message_type(message)
                .expect("the scenario schema is valid parquet schema text");
            Arc::new(SchemaDescriptor::new(Arc::new(root)))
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
    /// A column of a row group could not be decoded.
    #[error(
        "scenario file {path}: row group {row_group}: cannot decode column `{column}`: {source}"
    )]
    Decode {
        /// The file.
        path: PathBuf,
        /// Row group index.
        row_group: usize,
        /// The column.
        column: &'static str,
        /// The cause.
        source: parquet::errors::ParquetError,
    },
    /// A column of a row group has fewer rows than the row group.
    #[error(
        "scenario file {path}: row group {row_group}: column `{column}` ends after {rows} rows, the row group has {expected}"
    )]
    ShortColumn {
        /// The file.
        path: PathBuf,
        /// Row group index.
        row_group: usize,
        /// The column.
        column: &'static str,
        /// Rows the column has.
        rows: usize,
        /// Rows the row group claims.
        expected: usize,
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
        /// The type in the file (physical, and `nested` for a repeated or nested one).
        found: String,
        /// The AV2 type (physical).
        expected: PhysicalType,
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
    /// The file is larger than [`ScenarioBounds::max_file_bytes`].
    #[error("scenario file {path}: {bytes} bytes, more than the {max} a scenario may have")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size.
        bytes: u64,
        /// The bound.
        max: u64,
    },
    /// The file has more rows than [`ScenarioBounds::max_rows`].
    #[error("scenario file {path}: {rows} rows or more, more than {max}")]
    TooManyRows {
        /// The file.
        path: PathBuf,
        /// The rows it has (or claims), at least.
        rows: u64,
        /// The bound.
        max: usize,
    },
    /// The file has more tracks than [`ScenarioBounds::max_tracks`].
    #[error(
        "scenario file {path}: track {track_id} at row {row} is one more than the {max} tracks a scenario may have"
    )]
    TooManyTracks {
        /// The file.
        path: PathBuf,
        /// Row of the first state of the track past the bound.
        row: usize,
        /// That track's id.
        track_id: String,
        /// The bound.
        max: usize,
    },
    /// The footer describes a column chunk outside the file (a negative or too large
    /// offset or size), which the parquet crate would trip over.
    #[error("scenario file {path}: row group {row_group} column {column}: {what}")]
    BadColumnChunk {
        /// The file.
        path: PathBuf,
        /// Row group index.
        row_group: usize,
        /// Column index.
        column: usize,
        /// What is wrong.
        what: String,
    },
    /// The parquet decoder failed on a malformed file in a way it does not report as an
    /// error (it panicked: a page that names a dictionary the column chunk lacks, say);
    /// the panic is caught and reported as this error.
    #[error("scenario file {path}: the parquet decoder failed: {message}")]
    Decoder {
        /// The file.
        path: PathBuf,
        /// What the decoder said.
        message: String,
    },
    /// A track has two rows for one step.
    #[error("scenario file {path}: track {track_id} has step {timestep} twice")]
    RepeatedStep {
        /// The file.
        path: PathBuf,
        /// The track.
        track_id: String,
        /// The repeated step.
        timestep: usize,
    },
}

/// Most bytes of a scenario file read by [`read_scenario`] (AV2's are under 1 MB).
pub const MAX_SCENARIO_FILE_BYTES: u64 = 256 << 20;
/// Most rows of a scenario file (an AV2 scenario has some ten thousand).
pub const MAX_SCENARIO_ROWS: usize = 2_000_000;
/// Most tracks of a scenario (AV2's have a few hundred at most).
pub const MAX_SCENARIO_TRACKS: usize = 20_000;
/// Most steps of a scenario (`num_timestamps`; 110 in AV2).
pub const MAX_SCENARIO_STEPS: usize = 100_000;
/// Longest span from the first step to the last, nanoseconds (one day; AV2's is 10.9 s).
pub const MAX_SCENARIO_SPAN_NS: i64 = 86_400 * 1_000_000_000;
/// Latest time a step may have, nanoseconds (2^62, the year 2116 in Unix time), so a
/// time plus any span still fits an `i64`.
pub const MAX_SCENARIO_TIME_NS: i64 = 1 << 62;

/// The bounds a scenario file is read within; [`read_scenario`] uses the default, the
/// `MAX_SCENARIO_*` constants. Timestamps must lie in `0..=MAX_SCENARIO_TIME_NS` with
/// the end not before the start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScenarioBounds {
    /// Most bytes of the file.
    pub max_file_bytes: u64,
    /// Most rows.
    pub max_rows: usize,
    /// Most tracks.
    pub max_tracks: usize,
    /// Most steps (`num_timestamps`).
    pub max_steps: usize,
    /// Longest span from start to end, nanoseconds.
    pub max_span_ns: i64,
}

impl Default for ScenarioBounds {
    fn default() -> Self {
        ScenarioBounds {
            max_file_bytes: MAX_SCENARIO_FILE_BYTES,
            max_rows: MAX_SCENARIO_ROWS,
            max_tracks: MAX_SCENARIO_TRACKS,
            max_steps: MAX_SCENARIO_STEPS,
            max_span_ns: MAX_SCENARIO_SPAN_NS,
        }
    }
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
    /// A number does not fit the schema's integer columns.
    #[error("scenario {scenario_id}: {what} does not fit an int64 column")]
    Overflow {
        /// The scenario.
        scenario_id: String,
        /// Which number.
        what: &'static str,
    },
}

/// Rows decoded at a time from every column.
const BATCH_ROWS: usize = 8192;

/// Where each column of the AV2 schema is in a file's parquet schema; `map_id` and
/// `slice_id` may be missing (older files).
struct Layout {
    /// Leaf column index of each of [`COLUMNS`], `None` where the file lacks it.
    index: [Option<usize>; COLUMNS.len()],
}

impl Layout {
    /// Finds the columns by name and checks their physical types; nested or repeated
    /// columns are refused.
    fn new(path: &Path, schema: &SchemaDescriptor) -> Result<Layout, ReadScenarioError> {
        let expected = scenario_schema();
        let mut index = [None; COLUMNS.len()];
        for (i, name) in COLUMNS.iter().enumerate() {
            let want = expected.column(i).physical_type();
            let found = schema
                .columns()
                .iter()
                .position(|c| c.path().parts().first().map(String::as_str) == Some(name));
            let Some(j) = found else {
                if matches!(*name, "map_id" | "slice_id") {
                    continue;
                }
                return Err(ReadScenarioError::MissingColumn {
                    path: path.to_path_buf(),
                    column: name,
                });
            };
            let column = schema.column(j);
            let flat = column.path().parts().len() == 1
                && column.max_rep_level() == 0
                && column.max_def_level() <= 1;
            if !flat || column.physical_type() != want {
                return Err(ReadScenarioError::ColumnType {
                    path: path.to_path_buf(),
                    column: name,
                    found: if flat {
                        column.physical_type().to_string()
                    } else {
                        format!("nested {}", column.physical_type())
                    },
                    expected: want,
                });
            }
            index[i] = Some(j);
        }
        Ok(Layout { index })
    }
}

/// One column of a row group, decoded a batch of rows at a time: each row's value, or
/// `None` for a null.
struct ColumnCursor<T: DataType> {
    name: &'static str,
    reader: ColumnReaderImpl<T>,
    defs: Vec<i16>,
    values: Vec<T::T>,
    /// Per row of the batch: the index of its value in `values`, `None` when null.
    rows: Vec<Option<u32>>,
}

impl<T: DataType> ColumnCursor<T> {
    fn open(
        path: &Path,
        group: &dyn RowGroupReader,
        row_group: usize,
        layout: &Layout,
        name: &'static str,
    ) -> Result<Option<ColumnCursor<T>>, ReadScenarioError> {
        let Some(i) = COLUMNS.iter().position(|c| *c == name) else {
            return Ok(None);
        };
        let Some(j) = layout.index[i] else {
            return Ok(None);
        };
        let reader = group
            .get_column_reader(j)
            .map_err(|source| ReadScenarioError::Decode {
                path: path.to_path_buf(),
                row_group,
                column: name,
                source,
            })?;
        // The layout checked the physical type, so this is the reader's own type.
        Ok(Some(ColumnCursor {
            name,
            reader: get_typed_column_reader::<T>(reader),
            defs: Vec::new(),
            values: Vec::new(),
            rows: Vec::new(),
        }))
    }

    /// Like [`ColumnCursor::open`], for a column every file has.
    fn open_required(
        path: &Path,
        group: &dyn RowGroupReader,
        row_group: usize,
        layout: &Layout,
        name: &'static str,
    ) -> Result<ColumnCursor<T>, ReadScenarioError> {
        ColumnCursor::open(path, group, row_group, layout, name)?.ok_or_else(|| {
            ReadScenarioError::MissingColumn {
                path: path.to_path_buf(),
                column: name,
            }
        })
    }

    /// Decodes the next `rows` rows (the previous batch is dropped).
    fn next_batch(
        &mut self,
        path: &Path,
        row_group: usize,
        rows: usize,
        expected: usize,
        before: usize,
    ) -> Result<(), ReadScenarioError> {
        self.defs.clear();
        self.values.clear();
        self.rows.clear();
        let (records, values, levels) = self
            .reader
            .read_records(rows, Some(&mut self.defs), None, &mut self.values)
            .map_err(|source| ReadScenarioError::Decode {
                path: path.to_path_buf(),
                row_group,
                column: self.name,
                source,
            })?;
        let column = self.name;
        let short = |read: usize| ReadScenarioError::ShortColumn {
            path: path.to_path_buf(),
            row_group,
            column,
            rows: before + read,
            expected,
        };
        if records != rows || values > rows {
            return Err(short(records));
        }
        if levels == 0 {
            // A required column: every row has a value.
            self.rows.extend((0..rows as u32).map(Some));
        } else {
            let mut next = 0u32;
            for &d in &self.defs[..levels.min(self.defs.len())] {
                if d > 0 {
                    self.rows.push(Some(next));
                    next += 1;
                } else {
                    self.rows.push(None);
                }
            }
            if self.rows.len() != rows || next as usize != values {
                return Err(short(self.rows.len().min(rows)));
            }
        }
        Ok(())
    }

    /// The value of a row of the batch, `None` for a null.
    fn get(&self, row: usize) -> Option<&T::T> {
        let i = (*self.rows.get(row)?)?;
        self.values.get(i as usize)
    }
}

/// The columns of one row group, typed.
struct Columns {
    observed: ColumnCursor<BoolType>,
    track_id: ColumnCursor<ByteArrayType>,
    object_type: ColumnCursor<ByteArrayType>,
    object_category: ColumnCursor<Int64Type>,
    timestep: ColumnCursor<Int64Type>,
    position_x: ColumnCursor<DoubleType>,
    position_y: ColumnCursor<DoubleType>,
    heading: ColumnCursor<DoubleType>,
    velocity_x: ColumnCursor<DoubleType>,
    velocity_y: ColumnCursor<DoubleType>,
    scenario_id: ColumnCursor<ByteArrayType>,
    start_timestamp: ColumnCursor<DoubleType>,
    end_timestamp: ColumnCursor<DoubleType>,
    num_timestamps: ColumnCursor<Int64Type>,
    focal_track_id: ColumnCursor<ByteArrayType>,
    city: ColumnCursor<ByteArrayType>,
    map_id: Option<ColumnCursor<Int64Type>>,
    slice_id: Option<ColumnCursor<ByteArrayType>>,
}

impl Columns {
    fn open(
        path: &Path,
        group: &dyn RowGroupReader,
        row_group: usize,
        layout: &Layout,
    ) -> Result<Columns, ReadScenarioError> {
        macro_rules! required {
            ($name:literal) => {
                ColumnCursor::open_required(path, group, row_group, layout, $name)?
            };
        }
        Ok(Columns {
            observed: required!("observed"),
            track_id: required!("track_id"),
            object_type: required!("object_type"),
            object_category: required!("object_category"),
            timestep: required!("timestep"),
            position_x: required!("position_x"),
            position_y: required!("position_y"),
            heading: required!("heading"),
            velocity_x: required!("velocity_x"),
            velocity_y: required!("velocity_y"),
            scenario_id: required!("scenario_id"),
            start_timestamp: required!("start_timestamp"),
            end_timestamp: required!("end_timestamp"),
            num_timestamps: required!("num_timestamps"),
            focal_track_id: required!("focal_track_id"),
            city: required!("city"),
            map_id: ColumnCursor::open(path, group, row_group, layout, "map_id")?,
            slice_id: ColumnCursor::open(path, group, row_group, layout, "slice_id")?,
        })
    }

    /// Decodes the next `rows` rows of every column.
    fn next_batch(
        &mut self,
        path: &Path,
        row_group: usize,
        rows: usize,
        expected: usize,
        before: usize,
    ) -> Result<(), ReadScenarioError> {
        macro_rules! each {
            ($($c:ident),*) => {
                $(self.$c.next_batch(path, row_group, rows, expected, before)?;)*
            };
        }
        each!(
            observed,
            track_id,
            object_type,
            object_category,
            timestep,
            position_x,
            position_y,
            heading,
            velocity_x,
            velocity_y,
            scenario_id,
            start_timestamp,
            end_timestamp,
            num_timestamps,
            focal_track_id,
            city
        );
        if let Some(c) = &mut self.map_id {
            c.next_batch(path, row_group, rows, expected, before)?;
        }
        if let Some(c) = &mut self.slice_id {
            c.next_batch(path, row_group, rows, expected, before)?;
        }
        Ok(())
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

    fn value<'c, T: DataType>(
        &self,
        cursor: &'c ColumnCursor<T>,
        row: usize,
    ) -> Result<&'c T::T, ReadScenarioError> {
        cursor.get(row).ok_or_else(|| self.null(cursor.name))
    }

    fn text<'c>(
        &self,
        bytes: &'c ByteArray,
        column: &'static str,
    ) -> Result<&'c str, ReadScenarioError> {
        bytes
            .as_utf8()
            .map_err(|_| self.bad(column, "not UTF-8".to_string()))
    }

    fn string<'c>(
        &self,
        cursor: &'c ColumnCursor<ByteArrayType>,
        row: usize,
    ) -> Result<&'c str, ReadScenarioError> {
        self.text(self.value(cursor, row)?, cursor.name)
    }

    fn int(&self, cursor: &ColumnCursor<Int64Type>, row: usize) -> Result<i64, ReadScenarioError> {
        self.value(cursor, row).copied()
    }

    fn float(
        &self,
        cursor: &ColumnCursor<DoubleType>,
        row: usize,
    ) -> Result<f64, ReadScenarioError> {
        self.value(cursor, row).copied()
    }

    fn timestamp(
        &self,
        cursor: &ColumnCursor<DoubleType>,
        row: usize,
    ) -> Result<i64, ReadScenarioError> {
        let column = cursor.name;
        let value = self.float(cursor, row)?;
        if !value.is_finite() || value.fract() != 0.0 {
            return Err(self.bad(
                column,
                format!("{value} is not a time in integer nanoseconds"),
            ));
        }
        if !(0.0..=MAX_SCENARIO_TIME_NS as f64).contains(&value) {
            return Err(self.bad(
                column,
                format!("{value} ns is outside 0..={MAX_SCENARIO_TIME_NS} ns"),
            ));
        }
        Ok(value as i64)
    }
}

/// Reads an AV2 scenario parquet file.
///
/// Tracks come in the order of their first row, states sorted by step. Values are
/// checked for nulls, known object types and categories, and steps within
/// `num_timestamps`; positions are not checked for finiteness here (that is
/// [`Scenario::to_scene`]'s job), so a file round-trips whatever it holds.
///
/// Within the default [`ScenarioBounds`]; [`ScenarioBounds::read`] takes others.
pub fn read_scenario(path: &Path) -> Result<Scenario, ReadScenarioError> {
    ScenarioBounds::default().read(path)
}

impl ScenarioBounds {
    /// Reads an AV2 scenario parquet file as [`read_scenario`] does, within these bounds.
    pub fn read(&self, path: &Path) -> Result<Scenario, ReadScenarioError> {
        let open = |source| ReadScenarioError::Open {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(open)?;
        let bytes = file.metadata().map_err(open)?.len();
        read_guarded(path, file, bytes, self)
    }

    /// Reads a scenario parquet file's content, held in memory, within these bounds;
    /// `path` names it in errors.
    pub fn read_bytes(&self, path: &Path, data: Bytes) -> Result<Scenario, ReadScenarioError> {
        let bytes = data.len() as u64;
        read_guarded(path, data, bytes, self)
    }
}

/// [`read_bounded`] with the parquet crate's panics on malformed input (it asserts
/// where it should return errors) caught and turned into [`ReadScenarioError::Decoder`].
fn read_guarded<R: parquet::file::reader::ChunkReader + 'static>(
    path: &Path,
    file: R,
    bytes: u64,
    bounds: &ScenarioBounds,
) -> Result<Scenario, ReadScenarioError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        read_bounded(path, file, bytes, bounds)
    }))
    .unwrap_or_else(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".to_string());
        Err(ReadScenarioError::Decoder {
            path: path.to_path_buf(),
            message,
        })
    })
}

/// Every column chunk the footer describes lies within the file: the parquet crate
/// asserts (panics) on a negative start or length when it reads the pages.
fn check_column_chunks(
    path: &Path,
    metadata: &parquet::file::metadata::ParquetMetaData,
    file_bytes: u64,
) -> Result<(), ReadScenarioError> {
    for (g, group) in metadata.row_groups().iter().enumerate() {
        for (c, column) in group.columns().iter().enumerate() {
            let start = column
                .dictionary_page_offset()
                .unwrap_or_else(|| column.data_page_offset());
            let len = column.compressed_size();
            let inside = u64::try_from(start)
                .ok()
                .zip(u64::try_from(len).ok())
                .and_then(|(s, l)| s.checked_add(l))
                .is_some_and(|end| end <= file_bytes);
            if !inside || column.data_page_offset() < 0 {
                return Err(ReadScenarioError::BadColumnChunk {
                    path: path.to_path_buf(),
                    row_group: g,
                    column: c,
                    what: format!(
                        "starts at {start} with {len} bytes, outside the file's {file_bytes} bytes"
                    ),
                });
            }
        }
    }
    Ok(())
}

fn read_bounded<R: parquet::file::reader::ChunkReader + 'static>(
    path: &Path,
    file: R,
    bytes: u64,
    bounds: &ScenarioBounds,
) -> Result<Scenario, ReadScenarioError> {
    if bytes > bounds.max_file_bytes {
        return Err(ReadScenarioError::TooLarge {
            path: path.to_path_buf(),
            bytes,
            max: bounds.max_file_bytes,
        });
    }
    let too_many_rows = |rows: u64| ReadScenarioError::TooManyRows {
        path: path.to_path_buf(),
        rows,
        max: bounds.max_rows,
    };
    let reader = SerializedFileReader::new(file).map_err(|source| ReadScenarioError::Parquet {
        path: path.to_path_buf(),
        source,
    })?;
    // What the footer claims first (nothing decoded yet), what is decoded below.
    let metadata = reader.metadata();
    check_column_chunks(path, metadata, bytes)?;
    let claimed = metadata.file_metadata().num_rows();
    if u64::try_from(claimed).is_ok_and(|n| n > bounds.max_rows as u64) {
        return Err(too_many_rows(claimed as u64));
    }
    let layout = Layout::new(path, metadata.file_metadata().schema_descr())?;
    let mut header: Option<Scenario> = None;
    let mut tracks: Vec<Track> = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    let mut base_row = 0usize;
    for g in 0..reader.num_row_groups() {
        let group_rows = metadata.row_group(g).num_rows();
        let group_rows = usize::try_from(group_rows)
            .ok()
            .filter(|n| base_row + n <= bounds.max_rows)
            .ok_or_else(|| too_many_rows(group_rows.max(0) as u64 + base_row as u64))?;
        let group = reader
            .get_row_group(g)
            .map_err(|source| ReadScenarioError::Parquet {
                path: path.to_path_buf(),
                source,
            })?;
        let mut c = Columns::open(path, group.as_ref(), g, &layout)?;
        let mut done = 0usize;
        while done < group_rows {
            let batch = (group_rows - done).min(BATCH_ROWS);
            c.next_batch(path, g, batch, group_rows, done)?;
            for row in 0..batch {
                let r = RowReader {
                    path,
                    row: base_row + done + row,
                };
                if header.is_none() {
                    header = Some(read_header(&r, &c, row, bounds)?);
                }
                let num_timestamps = header.as_ref().map_or(0, |h| h.num_timestamps);
                let observed = *r.value(&c.observed, row)?;
                let timestep = r.int(&c.timestep, row)?;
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
                    position: [r.float(&c.position_x, row)?, r.float(&c.position_y, row)?],
                    heading: r.float(&c.heading, row)?,
                    velocity: [r.float(&c.velocity_x, row)?, r.float(&c.velocity_y, row)?],
                };
                let track_id = r.string(&c.track_id, row)?;
                match index.get(track_id) {
                    Some(&i) => tracks[i].object_states.push(state),
                    None => {
                        if tracks.len() >= bounds.max_tracks {
                            return Err(ReadScenarioError::TooManyTracks {
                                path: path.to_path_buf(),
                                row: r.row,
                                track_id: track_id.to_string(),
                                max: bounds.max_tracks,
                            });
                        }
                        let type_name = r.string(&c.object_type, row)?;
                        let object_type = ObjectType::parse(type_name).ok_or_else(|| {
                            r.bad(
                                "object_type",
                                format!("`{type_name}` is not an AV2 object type"),
                            )
                        })?;
                        let code = r.int(&c.object_category, row)?;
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
            done += batch;
        }
        base_row += group_rows;
    }
    let Some(mut scenario) = header else {
        return Err(ReadScenarioError::Empty {
            path: path.to_path_buf(),
        });
    };
    for track in &mut tracks {
        track.object_states.sort_by_key(|s| s.timestep);
        if let Some(w) = track
            .object_states
            .windows(2)
            .find(|w| w[0].timestep == w[1].timestep)
        {
            return Err(ReadScenarioError::RepeatedStep {
                path: path.to_path_buf(),
                track_id: track.track_id.clone(),
                timestep: w[0].timestep,
            });
        }
    }
    scenario.tracks = tracks;
    Ok(scenario)
}

/// The scenario's own fields (ids, time span, steps), from its first row.
fn read_header(
    r: &RowReader<'_>,
    c: &Columns,
    row: usize,
    bounds: &ScenarioBounds,
) -> Result<Scenario, ReadScenarioError> {
    let num = r.int(&c.num_timestamps, row)?;
    let num = usize::try_from(num)
        .ok()
        .filter(|n| *n <= bounds.max_steps)
        .ok_or_else(|| {
            r.bad(
                "num_timestamps",
                format!("{num} is outside 0..={}", bounds.max_steps),
            )
        })?;
    let start_timestamp = r.timestamp(&c.start_timestamp, row)?;
    let end_timestamp = r.timestamp(&c.end_timestamp, row)?;
    // Both lie in 0..=2^62: the difference cannot overflow.
    let span = end_timestamp - start_timestamp;
    if !(0..=bounds.max_span_ns).contains(&span) {
        return Err(r.bad(
            "end_timestamp",
            format!(
                "{end_timestamp} ns is {span} ns after start_timestamp, outside 0..={} ns",
                bounds.max_span_ns
            ),
        ));
    }
    let slice_id = match &c.slice_id {
        Some(cursor) => match cursor.get(row) {
            Some(bytes) => Some(r.text(bytes, cursor.name)?.to_string()),
            None => None,
        },
        None => None,
    };
    Ok(Scenario {
        scenario_id: r.string(&c.scenario_id, row)?.to_string(),
        city: r.string(&c.city, row)?.to_string(),
        focal_track_id: r.string(&c.focal_track_id, row)?.to_string(),
        start_timestamp,
        end_timestamp,
        num_timestamps: num,
        // Unsigned int64 is stored as int64's bits.
        map_id: c
            .map_id
            .as_ref()
            .and_then(|cursor| cursor.get(row))
            .map(|v| *v as u64),
        slice_id,
        tracks: Vec::new(),
    })
}

/// Writer settings: no statistics, no compression (the encodings below leave nothing
/// for a codec to find but the noisy state doubles, where snappy finds nothing either).
fn writer_properties() -> Arc<WriterProperties> {
    static PROPERTIES: OnceLock<Arc<WriterProperties>> = OnceLock::new();
    PROPERTIES
        .get_or_init(|| {
            Arc::new(
                WriterProperties::builder()
                    .set_compression(Compression::UNCOMPRESSED)
                    .set_dictionary_enabled(false)
                    .set_statistics_enabled(EnabledStatistics::None)
                    .set_offset_index_disabled(true)
                    .build(),
            )
        })
        .clone()
}

/// Steps beyond which `timestep` is written plain rather than as a dictionary of steps.
const MAX_STEP_DICTIONARY: usize = 1 << 16;

/// Bits needed for the values `0..=max` (0 for a single value).
fn bit_width(max: u64) -> u8 {
    (64 - max.leading_zeros()) as u8
}

/// An unsigned LEB128 varint (the headers of the RLE / bit-packing hybrid).
fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A run of `count` copies of `value` in the RLE / bit-packing hybrid encoding.
fn put_rle_run(out: &mut Vec<u8>, count: usize, value: u64, bit_width: u8) {
    if count == 0 {
        return;
    }
    put_varint(out, (count as u64) << 1);
    out.extend_from_slice(&value.to_le_bytes()[..usize::from(bit_width).div_ceil(8)]);
}

/// Values bit-packed in the RLE / bit-packing hybrid encoding (runs of at most 63
/// groups of 8, the last group padded with zeros).
fn put_bit_packed(out: &mut Vec<u8>, values: &[u64], bit_width: u8) {
    const GROUPS_PER_RUN: usize = 63;
    for run in values.chunks(8 * GROUPS_PER_RUN) {
        let groups = run.len().div_ceil(8);
        put_varint(out, ((groups as u64) << 1) | 1);
        let (mut acc, mut bits) = (0u128, 0u32);
        for k in 0..groups * 8 {
            acc |= u128::from(run.get(k).copied().unwrap_or(0)) << bits;
            bits += u32::from(bit_width);
            while bits >= 8 {
                out.push(acc as u8);
                acc >>= 8;
                bits -= 8;
            }
        }
    }
}

/// The definition levels of a data page of an optional column: every row present
/// (level 1) or every row null (level 0), one RLE run behind its 4-byte length.
fn put_definition_levels(out: &mut Vec<u8>, rows: usize, present: bool) {
    let start = out.len();
    out.extend_from_slice(&[0; 4]);
    put_rle_run(out, rows, u64::from(present), 1);
    let len = (out.len() - start - 4) as u32;
    out[start..start + 4].copy_from_slice(&len.to_le_bytes());
}

/// One encoded column chunk: an optional dictionary page (plain values, count) and
/// one data page (definition levels, then the values in `encoding`).
struct ColumnChunk {
    dictionary: Option<(Vec<u8>, u32)>,
    data: Vec<u8>,
    encoding: Encoding,
}

impl ColumnChunk {
    /// A column of plain values, every row present (`values` already encoded).
    fn plain(rows: usize, values: impl FnOnce(&mut Vec<u8>)) -> ColumnChunk {
        let mut data = Vec::new();
        put_definition_levels(&mut data, rows, true);
        values(&mut data);
        ColumnChunk {
            dictionary: None,
            data,
            encoding: Encoding::PLAIN,
        }
    }

    /// A column of nulls.
    fn null(rows: usize) -> ColumnChunk {
        let mut data = Vec::new();
        put_definition_levels(&mut data, rows, false);
        ColumnChunk {
            dictionary: None,
            data,
            encoding: Encoding::PLAIN,
        }
    }

    /// A dictionary column: `dictionary` holds the `entries` plain values, `runs` the
    /// (rows, entry) runs of the rows in order.
    fn dictionary(
        rows: usize,
        dictionary: Vec<u8>,
        entries: usize,
        runs: impl Iterator<Item = (usize, usize)>,
    ) -> ColumnChunk {
        let mut data = Vec::new();
        put_definition_levels(&mut data, rows, true);
        let width = bit_width(entries.saturating_sub(1) as u64);
        data.push(width);
        for (count, entry) in runs {
            put_rle_run(&mut data, count, entry as u64, width);
        }
        ColumnChunk {
            dictionary: Some((dictionary, entries as u32)),
            data,
            encoding: Encoding::RLE_DICTIONARY,
        }
    }

    /// A column with one value in every row (`value` plainly encoded).
    fn constant(rows: usize, value: &[u8]) -> ColumnChunk {
        ColumnChunk::dictionary(rows, value.to_vec(), 1, std::iter::once((rows, 0)))
    }

    /// Writes the pages and appends the chunk to the row group.
    fn append_to<W: Write + Send>(
        self,
        row_group: &mut SerializedRowGroupWriter<'_, W>,
        column: ColumnDescPtr,
        rows: usize,
    ) -> Result<(), ParquetError> {
        let mut sink = TrackedWrite::new(Vec::new());
        let mut pages = SerializedPageWriter::new(&mut sink);
        let mut dictionary_offset = None;
        let mut encodings = vec![Encoding::RLE, self.encoding];
        if let Some((values, entries)) = self.dictionary {
            let len = values.len();
            let page = Page::DictionaryPage {
                buf: values.into(),
                num_values: entries,
                encoding: Encoding::PLAIN,
                is_sorted: false,
            };
            let spec = pages.write_page(CompressedPage::new(page, len))?;
            dictionary_offset = Some(spec.offset as i64);
            encodings.push(Encoding::PLAIN);
        }
        let len = self.data.len();
        let page = Page::DataPage {
            buf: self.data.into(),
            num_values: rows as u32,
            encoding: self.encoding,
            def_level_encoding: Encoding::RLE,
            rep_level_encoding: Encoding::RLE,
            statistics: None,
        };
        let data_offset = pages.write_page(CompressedPage::new(page, len))?.offset as i64;
        pages.close()?;
        let bytes = Bytes::from(sink.into_inner()?);
        let size = bytes.len() as i64;
        let metadata = ColumnChunkMetaData::builder(column)
            .set_compression(Compression::UNCOMPRESSED)
            .set_encodings(encodings)
            .set_total_compressed_size(size)
            .set_total_uncompressed_size(size)
            .set_num_values(rows as i64)
            .set_data_page_offset(data_offset)
            .set_dictionary_page_offset(dictionary_offset)
            .build()?;
        row_group.append_column(
            &bytes,
            ColumnCloseResult {
                bytes_written: size as u64,
                rows_written: rows as u64,
                metadata,
                bloom_filter: None,
                column_index: None,
                offset_index: None,
            },
        )
    }
}

/// Plain booleans: one bit each, least significant bit first.
fn put_plain_bools(out: &mut Vec<u8>, values: impl Iterator<Item = bool>) {
    let (mut byte, mut bits) = (0u8, 0);
    for v in values {
        byte |= u8::from(v) << bits;
        bits += 1;
        if bits == 8 {
            out.push(byte);
            (byte, bits) = (0, 0);
        }
    }
    if bits > 0 {
        out.push(byte);
    }
}

/// A plain BYTE_ARRAY value.
fn put_plain_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// A constant string column (or a null one).
fn constant_str(rows: usize, value: Option<&str>) -> ColumnChunk {
    match value {
        Some(v) => {
            let mut plain = Vec::with_capacity(4 + v.len());
            put_plain_str(&mut plain, v);
            ColumnChunk::constant(rows, &plain)
        }
        None => ColumnChunk::null(rows),
    }
}

/// The track id column: a dictionary of the track ids, one run per track.
fn track_ids(scenario: &Scenario, rows: usize) -> ColumnChunk {
    let mut dictionary = Vec::new();
    for t in &scenario.tracks {
        put_plain_str(&mut dictionary, &t.track_id);
    }
    let runs = scenario
        .tracks
        .iter()
        .enumerate()
        .map(|(k, t)| (t.object_states.len(), k));
    ColumnChunk::dictionary(rows, dictionary, scenario.tracks.len(), runs)
}

/// A dictionary column with one value per track (`value`; equal values share an
/// entry, there are few: types, categories), one run per track.
fn per_track<T: PartialEq + Copy>(
    scenario: &Scenario,
    rows: usize,
    value: impl Fn(&Track) -> T,
    put: impl Fn(&mut Vec<u8>, T),
) -> ColumnChunk {
    let mut entries: Vec<T> = Vec::new();
    let mut entry_of = Vec::with_capacity(scenario.tracks.len());
    for t in &scenario.tracks {
        let v = value(t);
        let e = match entries.iter().position(|x| *x == v) {
            Some(e) => e,
            None => {
                entries.push(v);
                entries.len() - 1
            }
        };
        entry_of.push(e);
    }
    let mut dictionary = Vec::new();
    for &v in &entries {
        put(&mut dictionary, v);
    }
    let runs = scenario
        .tracks
        .iter()
        .zip(entry_of)
        .map(|(t, e)| (t.object_states.len(), e));
    ColumnChunk::dictionary(rows, dictionary, entries.len(), runs)
}

/// Encodes the columns of a scenario, in [`COLUMNS`] order, and writes the file into
/// `file`: one row group, one data page per column. Strings, integers and the two
/// timestamps are dictionary encoded (tracks are runs of rows, so every column but
/// `timestep` is a handful of RLE runs), the state doubles and `observed` plain.
fn encode_scenario(
    scenario: &Scenario,
    file: &mut Vec<u8>,
    path_for_errors: &Path,
) -> Result<(), WriteScenarioError> {
    let overflow = |what| WriteScenarioError::Overflow {
        scenario_id: scenario.scenario_id.clone(),
        what,
    };
    let rows: usize = scenario.tracks.iter().map(|t| t.object_states.len()).sum();
    let num_timestamps =
        i64::try_from(scenario.num_timestamps).map_err(|_| overflow("num_timestamps"))?;
    let states = || scenario.tracks.iter().flat_map(|t| &t.object_states);
    let last_step = states().map(|s| s.timestep).max().unwrap_or(0);
    i64::try_from(last_step).map_err(|_| overflow("timestep"))?;
    let put_i64 = |out: &mut Vec<u8>, v: i64| out.extend_from_slice(&v.to_le_bytes());
    let doubles = |value: fn(&ObjectState) -> f64| {
        ColumnChunk::plain(rows, |out| {
            out.reserve(8 * rows);
            for s in states() {
                out.extend_from_slice(&value(s).to_le_bytes());
            }
        })
    };
    let timestep = if last_step > MAX_STEP_DICTIONARY {
        ColumnChunk::plain(rows, |out| {
            for s in states() {
                put_i64(out, s.timestep as i64);
            }
        })
    } else {
        // A dictionary of the steps 0..=last_step: the indices are the steps, bit packed.
        let mut dictionary = Vec::with_capacity(8 * (last_step + 1));
        for t in 0..=last_step as i64 {
            put_i64(&mut dictionary, t);
        }
        let mut data = Vec::new();
        put_definition_levels(&mut data, rows, true);
        let width = bit_width(last_step as u64);
        data.push(width);
        if width == 0 {
            put_rle_run(&mut data, rows, 0, 0);
        } else {
            let steps: Vec<u64> = states().map(|s| s.timestep as u64).collect();
            put_bit_packed(&mut data, &steps, width);
        }
        ColumnChunk {
            dictionary: Some((dictionary, last_step as u32 + 1)),
            data,
            encoding: Encoding::RLE_DICTIONARY,
        }
    };
    let columns = [
        ColumnChunk::plain(rows, |out| {
            put_plain_bools(out, states().map(|s| s.observed))
        }),
        track_ids(scenario, rows),
        per_track(scenario, rows, |t| t.object_type.as_str(), put_plain_str),
        per_track(scenario, rows, |t| t.category.code(), put_i64),
        timestep,
        doubles(|s| s.position[0]),
        doubles(|s| s.position[1]),
        doubles(|s| s.heading),
        doubles(|s| s.velocity[0]),
        doubles(|s| s.velocity[1]),
        constant_str(rows, Some(&scenario.scenario_id)),
        ColumnChunk::constant(rows, &(scenario.start_timestamp as f64).to_le_bytes()),
        ColumnChunk::constant(rows, &(scenario.end_timestamp as f64).to_le_bytes()),
        ColumnChunk::constant(rows, &num_timestamps.to_le_bytes()),
        constant_str(rows, Some(&scenario.focal_track_id)),
        constant_str(rows, Some(&scenario.city)),
        match scenario.map_id {
            Some(v) => ColumnChunk::constant(rows, &v.to_le_bytes()),
            None => ColumnChunk::null(rows),
        },
        constant_str(rows, scenario.slice_id.as_deref()),
    ];
    write_file(columns, rows, file).map_err(|source| WriteScenarioError::Parquet {
        path: path_for_errors.to_path_buf(),
        source,
    })
}

/// Writes a file of one row group from its column chunks, in schema order.
fn write_file(
    columns: [ColumnChunk; COLUMNS.len()],
    rows: usize,
    file: &mut Vec<u8>,
) -> Result<(), ParquetError> {
    let schema = scenario_schema();
    let mut writer =
        SerializedFileWriter::new(file, schema.root_schema_ptr(), writer_properties())?;
    let mut row_group = writer.next_row_group()?;
    for (i, chunk) in columns.into_iter().enumerate() {
        chunk.append_to(&mut row_group, schema.column(i), rows)?;
    }
    row_group.close()?;
    writer.close()?;
    Ok(())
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
        self.file.clear();
        encode_scenario(scenario, &mut self.file, path_for_errors)?;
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

    /// Names, physical and logical types and repetition of a file's columns.
    fn columns_of(path: &Path) -> Vec<(String, PhysicalType, String, bool)> {
        let reader = SerializedFileReader::new(File::open(path).unwrap()).unwrap();
        reader
            .metadata()
            .file_metadata()
            .schema_descr()
            .columns()
            .iter()
            .map(|c| {
                (
                    c.name().to_string(),
                    c.physical_type(),
                    format!("{:?}", c.converted_type()),
                    c.self_type().is_optional(),
                )
            })
            .collect()
    }

    #[test]
    fn the_real_schema_is_the_one_written() {
        let expected: Vec<_> = scenario_schema()
            .columns()
            .iter()
            .map(|c| {
                (
                    c.name().to_string(),
                    c.physical_type(),
                    format!("{:?}", c.converted_type()),
                    c.self_type().is_optional(),
                )
            })
            .collect();
        let names: Vec<&str> = expected.iter().map(|c| c.0.as_str()).collect();
        assert_eq!(names, COLUMNS);
        let Some(path) = real_scenario_file() else {
            return;
        };
        assert_eq!(columns_of(&path), expected);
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
        assert_eq!(columns_of(&out), columns_of(&path));
        let rows = |p: &Path| {
            SerializedFileReader::new(File::open(p).unwrap())
                .unwrap()
                .metadata()
                .file_metadata()
                .num_rows()
        };
        assert_eq!(rows(&out), rows(&path));
    }

    #[test]
    fn columns_of_another_type_or_nested_are_refused() {
        let schema = |text: &str| {
            SchemaDescriptor::new(Arc::new(
                parquet::schema::parser::parse_message_type(text).unwrap(),
            ))
        };
        let base = scenario_schema();
        let path = Path::new("t.parquet");
        assert!(Layout::new(path, &base).is_ok());
        // `timestep` as a double.
        let mut text = String::from("message schema {");
        for c in base.columns() {
            let ty = if c.name() == "timestep" {
                "DOUBLE".to_string()
            } else {
                c.physical_type().to_string()
            };
            text.push_str(&format!("OPTIONAL {ty} {};", c.name()));
        }
        text.push('}');
        let err = Layout::new(path, &schema(&text)).err().unwrap();
        assert!(
            matches!(
                err,
                ReadScenarioError::ColumnType {
                    column: "timestep",
                    expected: PhysicalType::INT64,
                    ..
                }
            ),
            "{err}"
        );
        // `city` repeated, and `heading` missing.
        let mut nested = String::from("message schema {");
        let mut missing = String::from("message schema {");
        for c in base.columns() {
            let ty = c.physical_type();
            let rep = if c.name() == "city" {
                "REPEATED"
            } else {
                "OPTIONAL"
            };
            nested.push_str(&format!("{rep} {ty} {};", c.name()));
            if c.name() != "heading" {
                missing.push_str(&format!("OPTIONAL {ty} {};", c.name()));
            }
        }
        nested.push('}');
        missing.push('}');
        let err = Layout::new(path, &schema(&nested)).err().unwrap();
        assert!(err.to_string().contains("nested BYTE_ARRAY"), "{err}");
        let err = Layout::new(path, &schema(&missing)).err().unwrap();
        assert!(
            matches!(
                err,
                ReadScenarioError::MissingColumn {
                    column: "heading",
                    ..
                }
            ),
            "{err}"
        );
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

    #[test]
    fn every_encoding_path_round_trips() {
        let track = |id: &str, object_type, category, steps: &[usize]| Track {
            track_id: id.into(),
            object_type,
            category,
            object_states: steps
                .iter()
                .map(|&t| ObjectState {
                    observed: t % 3 != 0,
                    timestep: t,
                    position: [t as f64 * 0.25, -1.5 - t as f64],
                    heading: -0.5 + t as f64 * 1e-3,
                    velocity: [1.0 / (t as f64 + 1.0), 0.0],
                })
                .collect(),
        };
        let scenario = |num_timestamps, tracks| Scenario {
            scenario_id: "z".into(),
            city: "synthetic".into(),
            focal_track_id: "1".into(),
            start_timestamp: 2_000_000,
            end_timestamp: 3_000_000,
            num_timestamps,
            map_id: Some(u64::MAX),
            slice_id: Some("log".into()),
            tracks,
        };
        let long: Vec<usize> = (0..600).collect();
        let cases = [
            // One state: a one-entry step dictionary (zero-bit indices).
            scenario(
                1,
                vec![track(
                    "1",
                    ObjectType::Vehicle,
                    TrackCategory::FocalTrack,
                    &[0],
                )],
            ),
            // Several bit-packed runs, repeated types and categories, a gap in the steps.
            scenario(
                600,
                vec![
                    track("1", ObjectType::Vehicle, TrackCategory::FocalTrack, &long),
                    track(
                        "2",
                        ObjectType::Pedestrian,
                        TrackCategory::TrackFragment,
                        &[3, 9],
                    ),
                    track(
                        "3",
                        ObjectType::Vehicle,
                        TrackCategory::TrackFragment,
                        &long[..77],
                    ),
                ],
            ),
            // Steps past the step dictionary: plain steps.
            scenario(
                MAX_STEP_DICTIONARY + 10,
                vec![track(
                    "1",
                    ObjectType::Cyclist,
                    TrackCategory::ScoredTrack,
                    &[0, MAX_STEP_DICTIONARY + 1, MAX_STEP_DICTIONARY + 9],
                )],
            ),
        ];
        let dir = tempfile::tempdir().unwrap();
        for (k, s) in cases.iter().enumerate() {
            let p = dir.path().join(format!("{k}.parquet"));
            write_scenario(s, &p).unwrap();
            assert_eq!(&read_scenario(&p).unwrap(), s, "case {k}");
        }
    }
}
