//! The parquet side: rows read into plain [`Cell`]s, and the three tables a LeRobot v3
//! dataset writes (tasks, episodes, frames), each written column by column with the
//! definition and repetition levels pyarrow uses for its lists and structs.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use parquet::basic::{Compression, LogicalType, Repetition, Type as Physical};
use parquet::data_type::{ByteArray, ByteArrayType, DoubleType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::record::Field;
use parquet::schema::types::Type;

use crate::{DataError, Dataset, Episode, ExtraKind, ExtraValue, Result};

/// One row of the episodes table: where an episode's frames are.
#[derive(Debug, Clone)]
pub(crate) struct EpisodeRow {
    pub index: usize,
    pub task: String,
    pub length: usize,
    /// Its data file (and video file) number.
    pub file: usize,
    /// Its first frame's global `index`.
    pub from: usize,
    /// Its first frame's position in its file (for a video file: the frame number).
    pub first_in_file: usize,
}

/// One value of a row, converted from parquet's record API.
#[derive(Debug, Clone, PartialEq)]
pub enum Cell {
    Null,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Cell>),
    Group(BTreeMap<String, Cell>),
}

impl Cell {
    fn from_field(f: &Field) -> Self {
        match f {
            Field::Null => Self::Null,
            Field::Bool(b) => Self::Bool(*b),
            Field::Byte(v) => Self::Int(*v as i64),
            Field::Short(v) => Self::Int(*v as i64),
            Field::Int(v) => Self::Int(*v as i64),
            Field::Long(v) => Self::Int(*v),
            Field::UByte(v) => Self::Int(*v as i64),
            Field::UShort(v) => Self::Int(*v as i64),
            Field::UInt(v) => Self::Int(*v as i64),
            Field::ULong(v) => Self::Int(*v as i64),
            Field::Float(v) => Self::Float(*v as f64),
            Field::Double(v) => Self::Float(*v),
            Field::Str(s) => Self::Str(s.clone()),
            Field::Bytes(b) => Self::Bytes(b.data().to_vec()),
            Field::Group(row) => {
                Self::Group(row.get_column_iter().map(|(n, f)| (n.clone(), Self::from_field(f))).collect())
            }
            Field::ListInternal(list) => Self::List(list.elements().iter().map(Self::from_field).collect()),
            // Dates, times, decimals and maps appear in no column lmoe reads.
            _ => Self::Null,
        }
    }

    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Self::Int(v) => Some(*v),
            // LeRobot's index columns are int64, but a list of one is what some writers emit.
            Self::List(v) if v.len() == 1 => v[0].as_i64(),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Self::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A scalar number.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Self::Float(x) => Some(*x),
            Self::Int(x) => Some(*x as f64),
            _ => None,
        }
    }

    /// A list of integers, or one integer (nulls refused).
    pub fn as_i64s(&self) -> Option<Vec<i64>> {
        match self {
            Self::Int(v) => Some(vec![*v]),
            Self::List(v) => v.iter().map(|c| if let Self::Int(x) = c { Some(*x) } else { None }).collect(),
            _ => None,
        }
    }

    /// A list of numbers (nulls refused) as f32.
    pub fn as_f32s(&self) -> Option<Vec<f32>> {
        match self {
            Self::List(v) => v
                .iter()
                .map(|c| match c {
                    Self::Float(x) => Some(*x as f32),
                    Self::Int(x) => Some(*x as f32),
                    _ => None,
                })
                .collect(),
            _ => None,
        }
    }

    /// The bytes of an image feature: Hugging Face's `{bytes, path}` struct, or bare bytes.
    pub fn image_bytes(&self) -> Option<&[u8]> {
        match self {
            Self::Bytes(b) => Some(b),
            Self::Group(g) => match g.get("bytes") {
                Some(Self::Bytes(b)) => Some(b),
                _ => None,
            },
            _ => None,
        }
    }
}

/// Every row of a parquet file, columns by name.
pub fn read_rows(path: &Path) -> Result<Vec<BTreeMap<String, Cell>>> {
    let file = File::open(path).map_err(|e| DataError::file(path, e))?;
    let reader = SerializedFileReader::new(file).map_err(|e| DataError::file(path, format!("not parquet: {e}")))?;
    let rows = reader.get_row_iter(None).map_err(|e| DataError::file(path, e))?;
    let mut out = Vec::new();
    for (r, row) in rows.enumerate() {
        let row = row.map_err(|e| DataError::file(path, format!("row {r}: {e}")))?;
        out.push(row.get_column_iter().map(|(n, f)| (n.clone(), Cell::from_field(f))).collect());
    }
    Ok(out)
}

fn optional(name: &str, physical: Physical, logical: Option<LogicalType>) -> Result<Arc<Type>> {
    Type::primitive_type_builder(name, physical)
        .with_repetition(Repetition::OPTIONAL)
        .with_logical_type(logical)
        .build()
        .map(Arc::new)
        .map_err(|e| DataError::file(name, e))
}

/// pyarrow's list layout: `optional group NAME (LIST) { repeated group list { optional T element } }`.
fn list_of(name: &str, physical: Physical, logical: Option<LogicalType>) -> Result<Arc<Type>> {
    let element = optional("element", physical, logical)?;
    let list = Type::group_type_builder("list")
        .with_repetition(Repetition::REPEATED)
        .with_fields(vec![element])
        .build()
        .map_err(|e| DataError::file(name, e))?;
    Type::group_type_builder(name)
        .with_repetition(Repetition::OPTIONAL)
        .with_logical_type(Some(LogicalType::List))
        .with_fields(vec![Arc::new(list)])
        .build()
        .map(Arc::new)
        .map_err(|e| DataError::file(name, e))
}

fn string() -> Option<LogicalType> {
    Some(LogicalType::String)
}

/// Levels of non-null lists of non-null values (3-level lists: def 3, rep 0 then 1).
fn list_levels(lens: impl Iterator<Item = usize>) -> (Vec<i16>, Vec<i16>) {
    let (mut def, mut rep) = (Vec::new(), Vec::new());
    for n in lens {
        if n == 0 {
            def.push(1);
            rep.push(0);
        }
        for i in 0..n {
            def.push(3);
            rep.push(if i == 0 { 0 } else { 1 });
        }
    }
    (def, rep)
}

/// The values of one leaf column, with their levels.
enum Leaf {
    Int(Vec<i64>, Vec<i16>),
    IntList(Vec<i64>, Vec<i16>, Vec<i16>),
    Float(Vec<f32>, Vec<i16>, Option<Vec<i16>>),
    ByteList(Vec<ByteArray>, Vec<i16>, Vec<i16>),
    Bytes(Vec<ByteArray>, Vec<i16>),
    Double(Vec<f64>, Vec<i16>),
}

fn ints(v: Vec<i64>) -> Leaf {
    let d = vec![1; v.len()];
    Leaf::Int(v, d)
}

/// Write one row group of `leaves` (in schema leaf order) under `fields`.
fn write_table(path: &Path, fields: Vec<Arc<Type>>, leaves: Vec<Leaf>, meta: Option<Vec<KeyValue>>) -> Result<()> {
    let e = |e: parquet::errors::ParquetError| DataError::file(path, e);
    let schema = Type::group_type_builder("schema").with_fields(fields).build().map_err(e)?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).set_key_value_metadata(meta).build();
    // Through a temporary name: a table rewritten by an append is never seen half written.
    let tmp = path.with_extension("parquet.tmp");
    let file = File::create(&tmp).map_err(|err| DataError::file(&tmp, err))?;
    let mut w = SerializedFileWriter::new(file, Arc::new(schema), Arc::new(props)).map_err(e)?;
    let mut rg = w.next_row_group().map_err(e)?;
    let mut leaves = leaves.into_iter();
    while let Some(mut col) = rg.next_column().map_err(e)? {
        let leaf = leaves.next().ok_or_else(|| DataError::file(path, "more columns than values (a writer bug)"))?;
        match leaf {
            Leaf::Int(v, d) => col.typed::<Int64Type>().write_batch(&v, Some(&d), None),
            Leaf::IntList(v, d, r) => col.typed::<Int64Type>().write_batch(&v, Some(&d), Some(&r)),
            Leaf::Float(v, d, r) => col.typed::<FloatType>().write_batch(&v, Some(&d), r.as_deref()),
            Leaf::ByteList(v, d, r) => col.typed::<ByteArrayType>().write_batch(&v, Some(&d), Some(&r)),
            Leaf::Bytes(v, d) => col.typed::<ByteArrayType>().write_batch(&v, Some(&d), None),
            Leaf::Double(v, d) => col.typed::<DoubleType>().write_batch(&v, Some(&d), None),
        }
        .map_err(e)?;
        col.close().map_err(e)?;
    }
    rg.close().map_err(e)?;
    w.close().map_err(e)?;
    std::fs::rename(&tmp, path).map_err(|err| DataError::file(path, err))
}

/// `meta/tasks.parquet`: `task_index` and `task`, with pandas metadata naming `task` the
/// index, as LeRobot's `pd.read_parquet` expects.
pub(crate) fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let fields =
        vec![optional("task_index", Physical::INT64, None)?, optional("task", Physical::BYTE_ARRAY, string())?];
    let leaves = vec![
        ints((0..tasks.len() as i64).collect()),
        Leaf::Bytes(tasks.iter().map(|t| ByteArray::from(t.as_bytes().to_vec())).collect(), vec![1; tasks.len()]),
    ];
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "lmoe", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    write_table(path, fields, leaves, Some(vec![KeyValue::new("pandas".into(), pandas.to_string())]))
}

/// `meta/episodes/chunk-000/file-000.parquet`: one row per episode, naming its data file
/// (and with `video`, the camera's video file of the same number and its time span there).
pub(crate) fn write_episodes(path: &Path, rows: &[EpisodeRow], fps: f64, video: Option<&str>) -> Result<()> {
    let int_cols = [
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
    ];
    let mut fields =
        vec![optional("episode_index", Physical::INT64, None)?, list_of("tasks", Physical::BYTE_ARRAY, string())?];
    for c in int_cols {
        fields.push(optional(c, Physical::INT64, None)?);
    }
    let n = rows.len();
    let col = |f: &dyn Fn(&EpisodeRow) -> usize| ints(rows.iter().map(|r| f(r) as i64).collect());
    let (def, rep) = list_levels(std::iter::repeat_n(1, n));
    let mut leaves = vec![
        col(&|r| r.index),
        Leaf::ByteList(rows.iter().map(|r| ByteArray::from(r.task.as_bytes().to_vec())).collect(), def, rep),
        col(&|r| r.length),
        ints(vec![0; n]),
        col(&|r| r.file),
        col(&|r| r.from),
        col(&|r| r.from + r.length),
        ints(vec![0; n]),
        ints(vec![0; n]),
    ];
    if let Some(cam) = video {
        for (c, get) in [("chunk_index", (|_: &EpisodeRow| 0) as fn(&EpisodeRow) -> usize), ("file_index", |r| r.file)]
        {
            fields.push(optional(&format!("videos/{cam}/{c}"), Physical::INT64, None)?);
            leaves.push(col(&get));
        }
        let fps = fps.max(1e-9);
        for (c, end) in [("from_timestamp", false), ("to_timestamp", true)] {
            let t = rows.iter().map(|r| (r.first_in_file + if end { r.length } else { 0 }) as f64 / fps).collect();
            fields.push(optional(&format!("videos/{cam}/{c}"), Physical::DOUBLE, None)?);
            leaves.push(Leaf::Double(t, vec![1; n]));
        }
    }
    write_table(path, fields, leaves, None)
}

/// A data file: one row per frame of `episodes`, whose first frame has the global index
/// `first` (a video camera's frames are not in it).
pub(crate) fn write_data(
    path: &Path,
    shape: &Dataset,
    episodes: &[Episode],
    first: usize,
    task_index: &dyn Fn(&str) -> i64,
    video: bool,
) -> Result<()> {
    let (fields, leaves): (Vec<_>, Vec<_>) = data_columns(path, shape, episodes, first, task_index)?
        .into_iter()
        .filter(|(f, _)| !video || f.name() != shape.camera)
        .unzip();
    write_table(path, fields, leaves.into_iter().flatten().collect(), None)
}

/// The data table's top-level fields, each with its leaf columns' values.
fn data_columns(
    path: &Path,
    ds: &Dataset,
    episodes: &[Episode],
    first: usize,
    task_index: &dyn Fn(&str) -> i64,
) -> Result<Vec<(Arc<Type>, Vec<Leaf>)>> {
    // Hugging Face's image struct `{bytes, path}`.
    let image_struct = |name: &str| -> Result<Arc<Type>> {
        Type::group_type_builder(name)
            .with_repetition(Repetition::OPTIONAL)
            .with_fields(vec![
                optional("bytes", Physical::BYTE_ARRAY, None)?,
                optional("path", Physical::BYTE_ARRAY, string())?,
            ])
            .build()
            .map(Arc::new)
            .map_err(|e| DataError::file(path, e))
    };
    let frames: Vec<(usize, usize, i64, &crate::Frame)> = episodes
        .iter()
        .flat_map(|e| e.frames.iter().enumerate().map(move |(i, f)| (e.index, i, task_index(&e.task), f)))
        .collect();
    let n = frames.len();
    let vectors = |get: &dyn Fn(&crate::Frame) -> &Vec<f32>| {
        let (def, rep) = list_levels(frames.iter().map(|f| get(f.3).len()));
        Leaf::Float(frames.iter().flat_map(|f| get(f.3).iter().copied()).collect(), def, Some(rep))
    };
    let int = |name: &str, v: Vec<i64>| -> Result<(Arc<Type>, Vec<Leaf>)> {
        Ok((optional(name, Physical::INT64, None)?, vec![ints(v)]))
    };
    let mut extra = Vec::new();
    for (k, x) in ds.extras.iter().enumerate() {
        let values = frames.iter().map(|f| &f.3.extra[k]);
        let col = match x.kind {
            ExtraKind::F32 => {
                let v: Vec<f32> =
                    values.flat_map(|v| if let ExtraValue::F32(v) = v { v.clone() } else { Vec::new() }).collect();
                if x.dim == 1 {
                    (optional(&x.name, Physical::FLOAT, None)?, Leaf::Float(v, vec![1; n], None))
                } else {
                    let (def, rep) = list_levels(std::iter::repeat_n(x.dim, n));
                    (list_of(&x.name, Physical::FLOAT, None)?, Leaf::Float(v, def, Some(rep)))
                }
            }
            ExtraKind::I64 => {
                let v: Vec<i64> =
                    values.flat_map(|v| if let ExtraValue::I64(v) = v { v.clone() } else { Vec::new() }).collect();
                if x.dim == 1 {
                    (optional(&x.name, Physical::INT64, None)?, ints(v))
                } else {
                    let (def, rep) = list_levels(std::iter::repeat_n(x.dim, n));
                    (list_of(&x.name, Physical::INT64, None)?, Leaf::IntList(v, def, rep))
                }
            }
        };
        extra.push((col.0, vec![col.1]));
    }
    let mut cols = vec![
        (list_of(crate::STATE, Physical::FLOAT, None)?, vec![vectors(&|f| &f.state)]),
        (list_of(crate::ACTION, Physical::FLOAT, None)?, vec![vectors(&|f| &f.action)]),
        // Image struct present (def 1), bytes set (def 2), path null (def 1).
        (
            image_struct(&ds.camera)?,
            vec![
                Leaf::Bytes(
                    frames
                        .iter()
                        .map(|f| match &f.3.image {
                            crate::FrameImage::Png(b) => ByteArray::from(b.clone()),
                            crate::FrameImage::Video { .. } => ByteArray::from(Vec::new()),
                        })
                        .collect(),
                    vec![2; n],
                ),
                Leaf::Bytes(Vec::new(), vec![1; n]),
            ],
        ),
        (
            optional("timestamp", Physical::FLOAT, None)?,
            vec![Leaf::Float(
                frames.iter().map(|f| (f.1 as f64 / ds.fps.max(1e-9)) as f32).collect(),
                vec![1; n],
                None,
            )],
        ),
        int("frame_index", frames.iter().map(|f| f.1 as i64).collect())?,
        int("episode_index", frames.iter().map(|f| f.0 as i64).collect())?,
        int("index", (first as i64..(first + n) as i64).collect())?,
        int("task_index", frames.iter().map(|f| f.2).collect())?,
    ];
    // Other cameras: a struct with bytes (def 2, path null at def 1), or a null struct (def 0).
    for (k, c) in ds.other_cameras.iter().enumerate() {
        let pngs: Vec<Option<&Vec<u8>>> =
            frames.iter().map(|f| f.3.other_images.get(k).and_then(|o| o.as_ref())).collect();
        let bytes = pngs.iter().flatten().map(|b| ByteArray::from(b.to_vec())).collect();
        let def_bytes = pngs.iter().map(|b| if b.is_some() { 2 } else { 0 }).collect();
        let def_path = pngs.iter().map(|b| if b.is_some() { 1 } else { 0 }).collect();
        cols.push((image_struct(&c.key)?, vec![Leaf::Bytes(bytes, def_bytes), Leaf::Bytes(Vec::new(), def_path)]));
    }
    cols.extend(extra);
    Ok(cols)
}

/// The data table without column `skip` (tests of a missing column).
#[cfg(test)]
pub(crate) fn write_without(path: &Path, ds: &Dataset, skip: &str) -> Result<()> {
    let (fields, leaves): (Vec<_>, Vec<_>) =
        data_columns(path, ds, &ds.episodes, 0, &|_| 0)?.into_iter().filter(|(f, _)| f.name() != skip).unzip();
    write_table(path, fields, leaves.into_iter().flatten().collect(), None)
}
