//! rosbag2 recordings (a folder with `metadata.yaml`, or a lone `.db3`), as a
//! [`MessageContainer`].
//!
//! # The format
//! `ros2 bag record` writes a folder: `metadata.yaml` (`rosbag2_bagfile_information`: the
//! `storage_identifier` `sqlite3` or `mcap`, the data files in `relative_file_paths` order,
//! and `topics_with_message_count` with each topic's `name`, `type` such as
//! `event_camera_msgs/msg/EventPacket`, `serialization_format` (`cdr`) and message count), plus
//! the data files. A recording split by size or duration lists several files, read here as
//! one stream in that order.
//! - **sqlite3** (`.db3`): tables `topics(id, name, type, serialization_format, ...)` and
//!   `messages(id, topic_id, timestamp, data)`; later schema versions add `schema`,
//!   `metadata` and `message_definitions` tables, which nothing here needs. `timestamp` is the
//!   receive time in ns since the epoch.
//! - **mcap**: each file a complete MCAP file, read by the core's [`McapReader`] (same
//!   hardening as single MCAP files).
//!
//! `compression_mode: message` (zstd) compresses each message's bytes: they are decompressed
//! here, into a buffer bounded by the real output and [`MAX_MESSAGE_BYTES`].
//! `compression_mode: file` compresses each file whole (`.mcap.zstd`, `.db3.zstd`): MCAP files
//! are decompressed as a stream; sqlite cannot read a compressed database, so such a file is an
//! error that says to decompress it first (`ros2 bag decompress`).
//!
//! # Design
//! - `metadata.yaml` is parsed with `serde-saphyr` (a maintained, panic-free serde YAML
//!   reader with default budgets against alias bombs; `serde_yaml` is unmaintained), into
//!   structs that keep only the fields read here, so unknown or newer fields pass. A file name
//!   is taken from the last component of its `relative_file_paths` entry, as the `rosbags`
//!   library does: older rosbag2 versions wrote the folder name in front, and no entry can
//!   reach outside the folder.
//! - sqlite files are opened read-only with `immutable=1` (no lock, no journal: a read-only
//!   file in a read-only folder works), unless a `-wal` file beside it holds recent writes.
//!   Messages are streamed in (timestamp, id) order, as `ros2 bag play` plays them, 512 rows a
//!   query with keyset pagination, so memory is one page of rows whatever the file size and
//!   each page costs one index seek. Where the file has no usable `timestamp` index (the
//!   query plan would sort the rest of the table each page), one pass over (id, timestamp)
//!   decides: rows already in timestamp order (the usual case) are paged by id, otherwise the
//!   sorted keys (16 bytes a message) drive row lookups by id.
//! - Ids: channel and schema ids stay the file's own (a topic id, an MCAP channel id) where
//!   they can; across the files of a split recording, the same topic keeps the id it got first
//!   and a different topic whose id is taken gets a free one, so ids never collide.
//!
//! # What it yields
//! For sqlite, each topic becomes a schema (name = the topic `type`, encoding `ros2msg`) and a
//! channel (message encoding = `serialization_format`), yielded before its first message;
//! `log_time` = `publish_time` = `timestamp`; `offset` = the row id. For MCAP files the files'
//! own schema and channel records are passed on (ids mapped as above) with their messages'
//! times and offsets (offsets within the file that holds them).

use std::collections::{HashMap, HashSet, VecDeque};
use std::fs::File;
use std::hash::Hash;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use rusqlite::types::ValueRef;
use rusqlite::{Connection, OpenFlags};
use serde::Deserialize;

use super::MessageContainer;
use crate::events::error::EventsError;
use crate::events::mcap_reader::{
    read_summary, ChannelRecord, FileEnd, McapItem, McapOptions, McapReader, MessageRecord,
    SchemaRecord, Warning,
};
use crate::events::topic::{TopicCandidate, TopicMeta};

/// The metadata file of a rosbag2 folder.
pub const METADATA_FILE: &str = "metadata.yaml";
/// The first 16 bytes of every sqlite database.
pub const SQLITE_MAGIC: &[u8; 16] = b"SQLite format 3\0";
/// Schema encoding given to sqlite topics (the ROS 2 message definition language).
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Largest decompressed message accepted in `compression_mode: message`.
pub const MAX_MESSAGE_BYTES: u64 = 1 << 30;

const FORMAT: &str = "rosbag2";
/// Rows fetched per sqlite query.
const PAGE_ROWS: usize = 512;
/// `metadata.yaml` is a few KiB; a larger one is not a rosbag2 metadata file.
const MAX_METADATA_BYTES: u64 = 16 << 20;

fn format_err(file: &Path, kind: &'static str, offset: u64, message: String) -> EventsError {
    EventsError::Format {
        file: file.to_path_buf(),
        format: FORMAT,
        kind,
        offset,
        message,
    }
}

fn io_err(file: &Path, source: std::io::Error) -> EventsError {
    EventsError::Io {
        file: file.to_path_buf(),
        source,
    }
}

// ---- metadata.yaml ----

#[derive(Debug, serde::Deserialize)]
struct MetadataDoc {
    rosbag2_bagfile_information: BagfileInformation,
}

// Every field may be missing or null (`files:` with nothing after it): both read as empty.
#[derive(Debug, Default, Clone, serde::Deserialize)]
#[serde(default)]
struct BagfileInformation {
    #[serde(deserialize_with = "null_as_default")]
    storage_identifier: String,
    #[serde(deserialize_with = "null_as_default")]
    relative_file_paths: Vec<String>,
    #[serde(deserialize_with = "null_as_default")]
    topics_with_message_count: Vec<TopicWithCount>,
    #[serde(deserialize_with = "null_as_default")]
    compression_format: String,
    #[serde(deserialize_with = "null_as_default")]
    compression_mode: String,
}

#[derive(Debug, Default, Clone, serde::Deserialize)]
#[serde(default)]
struct TopicWithCount {
    topic_metadata: TopicMetadata,
    #[serde(deserialize_with = "null_as_default")]
    message_count: u64,
}

#[derive(Debug, Default, Clone, serde::Deserialize)]
#[serde(default)]
struct TopicMetadata {
    #[serde(deserialize_with = "null_as_default")]
    name: String,
    #[serde(rename = "type", deserialize_with = "null_as_default")]
    msg_type: String,
    #[serde(deserialize_with = "null_as_default")]
    serialization_format: String,
}

fn null_as_default<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de> + Default,
{
    Ok(Option::<T>::deserialize(d)?.unwrap_or_default())
}

fn parse_metadata(file: &Path, text: &[u8]) -> Result<BagfileInformation, EventsError> {
    let bad = |message: String| format_err(file, "bad_metadata", 0, message);
    let text = std::str::from_utf8(text).map_err(|e| bad(format!("not UTF-8: {e}")))?;
    let doc: MetadataDoc = serde_saphyr::from_str(text)
        .map_err(|e| bad(format!("not a rosbag2 metadata file: {e}")))?;
    Ok(doc.rosbag2_bagfile_information)
}

fn read_metadata(file: &Path) -> Result<BagfileInformation, EventsError> {
    let f = File::open(file).map_err(|e| io_err(file, e))?;
    let mut text = Vec::new();
    f.take(MAX_METADATA_BYTES + 1)
        .read_to_end(&mut text)
        .map_err(|e| io_err(file, e))?;
    if text.len() as u64 > MAX_METADATA_BYTES {
        return Err(format_err(
            file,
            "bad_metadata",
            0,
            format!("over {MAX_METADATA_BYTES} bytes: not a rosbag2 metadata file"),
        ));
    }
    parse_metadata(file, &text)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Storage {
    Sqlite3,
    Mcap,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Compression {
    None,
    /// Each message's bytes are a zstd frame.
    Message,
    /// Each file is a zstd stream.
    File,
}

// ---- ids ----

/// Hands out 16-bit ids: an item's own id where it is free, else the lowest free one; the
/// same key always gets the same id.
struct IdMap<K> {
    by_key: HashMap<K, u16>,
    used: HashSet<u16>,
    lowest: u16,
    next: u32,
}

impl<K: Hash + Eq> IdMap<K> {
    /// `lowest`: the smallest id handed out (MCAP schema id 0 means "no schema").
    fn new(lowest: u16) -> Self {
        Self {
            by_key: HashMap::new(),
            used: HashSet::new(),
            lowest,
            next: u32::from(lowest),
        }
    }

    fn assign(&mut self, key: K, preferred: Option<u16>) -> Option<u16> {
        if let Some(&id) = self.by_key.get(&key) {
            return Some(id);
        }
        let id = match preferred {
            Some(p) if p >= self.lowest && !self.used.contains(&p) => p,
            _ => loop {
                let candidate = u16::try_from(self.next).ok()?;
                self.next += 1;
                if !self.used.contains(&candidate) {
                    break candidate;
                }
            },
        };
        self.used.insert(id);
        self.by_key.insert(key, id);
        Some(id)
    }
}

/// Global schema and channel ids of the whole recording, and which were yielded.
struct Ids {
    schemas: IdMap<(String, String)>,
    channels: IdMap<(String, String, String)>,
    emitted_schemas: HashSet<u16>,
    emitted_channels: HashSet<u16>,
}

impl Ids {
    fn new() -> Self {
        Self {
            schemas: IdMap::new(1),
            channels: IdMap::new(0),
            emitted_schemas: HashSet::new(),
            emitted_channels: HashSet::new(),
        }
    }
}

fn too_many(file: &Path) -> EventsError {
    format_err(
        file,
        "too_many_topics",
        0,
        "the recording has more than 65536 distinct topics or schemas".to_string(),
    )
}

// ---- sqlite3 storage ----

struct TopicRow {
    name: String,
    msg_type: String,
    format: String,
}

struct Row {
    id: i64,
    topic_id: i64,
    timestamp: i64,
    data: Vec<u8>,
}

enum Order {
    /// Keyset pages over the `timestamp` index.
    Timestamp,
    /// Rows are in timestamp order by id already: keyset pages over the rowid.
    Id,
    /// Sorted (timestamp, id) keys, rows fetched by id.
    Keys(Vec<(i64, i64)>, usize),
}

const SELECT: &str = "SELECT id, topic_id, timestamp, data FROM messages";

/// One `.db3` file, read page by page.
struct DbFile {
    path: PathBuf,
    db: Connection,
    topics: HashMap<i64, TopicRow>,
    order: Option<Order>,
    /// (timestamp, id) of the last row fetched.
    last: Option<(i64, i64)>,
    page: VecDeque<Row>,
    page_bytes: usize,
    peak_page: usize,
    done: bool,
}

fn sql_err(file: &Path, offset: u64, what: &str, e: rusqlite::Error) -> EventsError {
    let kind = match e.sqlite_error_code() {
        Some(rusqlite::ErrorCode::NotADatabase) => "not_sqlite",
        Some(rusqlite::ErrorCode::DatabaseCorrupt) => "sqlite_corrupt",
        _ => "sqlite_error",
    };
    format_err(file, kind, offset, format!("{what}: {e}"))
}

/// A `file:` URI for sqlite: every byte outside the unreserved set percent-encoded, so `?`,
/// `#` and `%` in a path cannot end it early.
fn sqlite_uri(path: &Path, immutable: bool) -> String {
    #[cfg(unix)]
    let bytes = {
        use std::os::unix::ffi::OsStrExt;
        path.as_os_str().as_bytes().to_vec()
    };
    #[cfg(not(unix))]
    let bytes = path.to_string_lossy().replace('\\', "/").into_bytes();
    let mut uri = String::from("file:");
    for b in bytes {
        if b.is_ascii_alphanumeric() || b"/._-~:".contains(&b) {
            uri.push(char::from(b));
        } else {
            uri.push_str(&format!("%{b:02X}"));
        }
    }
    uri.push_str(if immutable {
        "?immutable=1"
    } else {
        "?mode=ro"
    });
    uri
}

impl DbFile {
    fn open(path: &Path) -> Result<Self, EventsError> {
        let mut head = Vec::with_capacity(SQLITE_MAGIC.len());
        File::open(path)
            .and_then(|f| f.take(SQLITE_MAGIC.len() as u64).read_to_end(&mut head))
            .map_err(|e| io_err(path, e))?;
        if head != SQLITE_MAGIC {
            return Err(format_err(
                path,
                "not_sqlite",
                0,
                "not a sqlite database (no \"SQLite format 3\" header)".to_string(),
            ));
        }
        // Recent writes of a recorder still running (or killed) sit in the write-ahead log,
        // which an immutable open would ignore.
        let mut wal = path.as_os_str().to_owned();
        wal.push("-wal");
        let immutable = !Path::new(&wal).exists();
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_URI
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let db = Connection::open_with_flags(sqlite_uri(path, immutable), flags)
            .map_err(|e| sql_err(path, 0, "cannot open", e))?;
        let tables: HashSet<String> = (|| {
            let mut st = db.prepare("SELECT name FROM sqlite_master WHERE type = 'table'")?;
            let names = st.query_map([], |r| r.get::<_, String>(0))?;
            names.collect::<Result<HashSet<String>, _>>()
        })()
        .map_err(|e| sql_err(path, 0, "cannot list the tables", e))?;
        for t in ["topics", "messages"] {
            if !tables.contains(t) {
                return Err(format_err(
                    path,
                    "missing_table",
                    0,
                    format!("the database has no {t} table: not a rosbag2 .db3"),
                ));
            }
        }
        let topics = (|| {
            let mut st = db.prepare("SELECT id, name, type, serialization_format FROM topics")?;
            let rows = st.query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    TopicRow {
                        name: r.get(1)?,
                        msg_type: r.get(2)?,
                        format: r.get(3)?,
                    },
                ))
            })?;
            rows.collect::<Result<HashMap<i64, TopicRow>, _>>()
        })()
        .map_err(|e| sql_err(path, 0, "cannot read the topics table", e))?;
        Ok(Self {
            path: path.to_path_buf(),
            db,
            topics,
            order: None,
            last: None,
            page: VecDeque::new(),
            page_bytes: 0,
            peak_page: 0,
            done: false,
        })
    }

    /// Message counts per topic id (`SELECT ... GROUP BY`, no payload read).
    fn counts(&self) -> Result<HashMap<i64, u64>, EventsError> {
        (|| {
            let mut st = self
                .db
                .prepare("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id")?;
            let rows = st.query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    u64::try_from(r.get::<_, i64>(1)?).unwrap_or(0),
                ))
            })?;
            rows.collect::<Result<HashMap<i64, u64>, _>>()
        })()
        .map_err(|e| sql_err(&self.path, 0, "cannot count the messages", e))
    }

    /// How to walk the rows in (timestamp, id) order without sorting the table each page.
    fn choose_order(&self) -> Result<Order, EventsError> {
        let plan: Vec<String> = (|| {
            let sql = format!(
                "EXPLAIN QUERY PLAN {SELECT} WHERE (timestamp, id) > (?1, ?2) \
                 ORDER BY timestamp, id LIMIT {PAGE_ROWS}"
            );
            let mut st = self.db.prepare(&sql)?;
            let rows = st.query_map([0i64, 0], |r| r.get::<_, String>(3))?;
            rows.collect::<Result<Vec<String>, _>>()
        })()
        .map_err(|e| sql_err(&self.path, 0, "cannot plan the message query", e))?;
        let uses_index = plan.iter().any(|d| d.contains("INDEX"))
            && !plan.iter().any(|d| d.contains("TEMP B-TREE"));
        if uses_index {
            return Ok(Order::Timestamp);
        }
        let keys: Vec<(i64, i64)> = (|| {
            let mut st = self
                .db
                .prepare("SELECT timestamp, id FROM messages ORDER BY id")?;
            let rows = st.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?)))?;
            rows.collect::<Result<Vec<_>, _>>()
        })()
        .map_err(|e| sql_err(&self.path, 0, "cannot read the message timestamps", e))?;
        if keys.windows(2).all(|w| w[0].0 <= w[1].0) {
            return Ok(Order::Id);
        }
        let mut keys = keys;
        keys.sort_unstable();
        Ok(Order::Keys(keys, 0))
    }

    fn fill_page(&mut self) -> Result<(), EventsError> {
        let order = match self.order.take() {
            Some(o) => o,
            None => self.choose_order()?,
        };
        let at = self
            .last
            .map_or(0, |(_, id)| u64::try_from(id).unwrap_or(0));
        let path = self.path.clone();
        let mut order = order;
        let fetched: Result<Vec<Row>, rusqlite::Error> = (|| {
            let map = |r: &rusqlite::Row<'_>| -> rusqlite::Result<Row> {
                let data = match r.get_ref(3)? {
                    ValueRef::Blob(b) | ValueRef::Text(b) => b.to_vec(),
                    other => {
                        return Err(rusqlite::Error::InvalidColumnType(
                            3,
                            "data".into(),
                            other.data_type(),
                        ))
                    }
                };
                Ok(Row {
                    id: r.get(0)?,
                    topic_id: r.get(1)?,
                    timestamp: r.get(2)?,
                    data,
                })
            };
            match &mut order {
                Order::Timestamp => {
                    let mut rows = Vec::new();
                    match self.last {
                        Some((t, id)) => {
                            let sql = format!(
                                "{SELECT} WHERE (timestamp, id) > (?1, ?2) \
                                 ORDER BY timestamp, id LIMIT {PAGE_ROWS}"
                            );
                            let mut st = self.db.prepare(&sql)?;
                            for r in st.query_map([t, id], map)? {
                                rows.push(r?);
                            }
                        }
                        None => {
                            let sql = format!("{SELECT} ORDER BY timestamp, id LIMIT {PAGE_ROWS}");
                            let mut st = self.db.prepare(&sql)?;
                            for r in st.query_map([], map)? {
                                rows.push(r?);
                            }
                        }
                    }
                    Ok(rows)
                }
                Order::Id => {
                    let (cmp, from) = match self.last {
                        Some((_, id)) => (">", id),
                        None => (">=", i64::MIN),
                    };
                    let sql = format!("{SELECT} WHERE id {cmp} ?1 ORDER BY id LIMIT {PAGE_ROWS}");
                    let mut st = self.db.prepare(&sql)?;
                    let rows = st.query_map([from], map)?;
                    rows.collect()
                }
                Order::Keys(keys, next) => {
                    let mut st = self.db.prepare(&format!("{SELECT} WHERE id = ?1"))?;
                    let end = (*next + PAGE_ROWS).min(keys.len());
                    let mut rows = Vec::new();
                    for &(_, id) in keys.get(*next..end).unwrap_or_default() {
                        if let Some(r) = st.query_map([id], map)?.next() {
                            rows.push(r?);
                        }
                    }
                    *next = end;
                    Ok(rows)
                }
            }
        })();
        self.order = Some(order);
        let rows = fetched.map_err(|e| sql_err(&path, at, "cannot read the messages", e))?;
        self.done = match &self.order {
            Some(Order::Keys(keys, next)) => *next >= keys.len(),
            _ => rows.len() < PAGE_ROWS,
        };
        if let Some(r) = rows.last() {
            self.last = Some((r.timestamp, r.id));
        }
        self.page_bytes = rows.iter().map(|r| r.data.len()).sum();
        self.peak_page = self.peak_page.max(self.page_bytes);
        self.page = rows.into();
        Ok(())
    }

    fn next_row(&mut self) -> Result<Option<Row>, EventsError> {
        if self.page.is_empty() && !self.done {
            self.fill_page()?;
        }
        let row = self.page.pop_front();
        if let Some(r) = &row {
            self.page_bytes = self.page_bytes.saturating_sub(r.data.len());
        }
        Ok(row)
    }
}

// ---- mcap storage ----

/// One MCAP file of a split recording, with its ids mapped to the recording's.
struct McapPart {
    reader: McapReader<Box<dyn Read + Send>>,
    schemas: HashMap<u16, SchemaRecord>,
    channels: HashMap<u16, u16>,
    dropped: u64,
}

fn open_mcap_part(path: &Path, lenient: bool, compressed: bool) -> Result<McapPart, EventsError> {
    let opts = McapOptions {
        lenient,
        ..Default::default()
    };
    let f = File::open(path).map_err(|e| io_err(path, e))?;
    let reader = if compressed {
        // A zstd stream has no end to probe: the MCAP reader then tells a cut-off file by
        // its missing end magic.
        let dec = zstd::stream::read::Decoder::new(f).map_err(|e| io_err(path, e))?;
        McapReader::with_end(
            Box::new(dec) as Box<dyn Read + Send>,
            path,
            FileEnd::default(),
            opts,
        )
    } else {
        let mut r = BufReader::with_capacity(1 << 16, f);
        let end = FileEnd::probe(&mut r).map_err(|e| io_err(path, e))?;
        McapReader::with_end(Box::new(r) as Box<dyn Read + Send>, path, end, opts)
    };
    Ok(McapPart {
        reader,
        schemas: HashMap::new(),
        channels: HashMap::new(),
        dropped: 0,
    })
}

enum Current {
    Sqlite(Box<DbFile>),
    Mcap(Box<McapPart>),
}

/// A rosbag2 recording read front to back as one stream of [`McapItem`]s.
///
/// ```
/// use ereformer_core::events::containers::{rosbag2::Rosbag2, MessageContainer};
/// # let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/fixtures/formats/libcaer_rollover_db3"));
/// # if !path.exists() { return Ok(()); }
/// let mut bag = Rosbag2::open(path, false)?;
/// let topics = bag.topics()?;
/// assert_eq!(topics[0].meta.schema, "event_camera_msgs/msg/EventPacket");
/// assert_eq!(topics[0].messages, Some(201));
/// # Ok::<(), ereformer_core::events::EventsError>(())
/// ```
pub struct Rosbag2 {
    path: PathBuf,
    lenient: bool,
    storage: Storage,
    compression: Compression,
    metadata: Option<BagfileInformation>,
    files: Vec<PathBuf>,
    /// Index in `files` of the next file to open.
    next_file: usize,
    current: Option<Current>,
    ids: Ids,
    pending: VecDeque<McapItem>,
    warnings: Vec<Warning>,
    topics: Option<Vec<TopicCandidate>>,
    skipped_chunks: u64,
    peak: usize,
    /// A decompressed file opened for `topics()` that the stream reuses.
    first_db: Option<Box<DbFile>>,
}

impl Rosbag2 {
    /// Whether `head` (a file's first bytes) starts a sqlite database.
    pub fn sniff_db3(head: &[u8]) -> bool {
        head.starts_with(SQLITE_MAGIC)
    }

    /// Whether `path` is a folder with a rosbag2 `metadata.yaml`.
    pub fn sniff_folder(path: &Path) -> bool {
        path.is_dir() && path.join(METADATA_FILE).is_file()
    }

    /// Opens a rosbag2 folder (or its `metadata.yaml`), or a lone `.db3` file. Checks that
    /// every listed file exists and opens the first sqlite file. `lenient` skips (and counts)
    /// damaged MCAP chunks.
    pub fn open(path: &Path, lenient: bool) -> Result<Self, EventsError> {
        let meta = std::fs::metadata(path).map_err(|e| io_err(path, e))?;
        let is_metadata_file =
            meta.is_file() && path.file_name().is_some_and(|n| n == METADATA_FILE);
        if meta.is_file() && !is_metadata_file {
            // A lone database: no metadata, topics and counts from its tables.
            let db = DbFile::open(path)?;
            let mut bag = Self::new(
                path,
                lenient,
                Storage::Sqlite3,
                Compression::None,
                None,
                vec![path.to_path_buf()],
            );
            bag.first_db = Some(Box::new(db));
            return Ok(bag);
        }
        let folder = if is_metadata_file {
            path.parent().unwrap_or(Path::new(".")).to_path_buf()
        } else {
            path.to_path_buf()
        };
        let metadata_path = folder.join(METADATA_FILE);
        if !metadata_path.is_file() {
            return Err(format_err(
                path,
                "missing_metadata",
                0,
                format!("the folder has no {METADATA_FILE}: not a rosbag2 recording"),
            ));
        }
        let info = read_metadata(&metadata_path)?;
        let mut files = Vec::new();
        for rel in &info.relative_file_paths {
            let name = Path::new(rel).file_name().filter(|n| !n.is_empty());
            let Some(name) = name else {
                return Err(format_err(
                    &metadata_path,
                    "bad_metadata",
                    0,
                    format!("relative_file_paths entry {rel:?} names no file"),
                ));
            };
            let file = folder.join(name);
            if !file.is_file() {
                return Err(format_err(
                    &file,
                    "missing_file",
                    0,
                    format!(
                        "{METADATA_FILE} lists {rel:?}, but {} is not in the folder",
                        file.display()
                    ),
                ));
            }
            files.push(file);
        }
        if files.is_empty() {
            return Err(format_err(
                &metadata_path,
                "bad_metadata",
                0,
                "relative_file_paths lists no file".to_string(),
            ));
        }
        let storage = match info.storage_identifier.as_str() {
            "sqlite3" => Storage::Sqlite3,
            "mcap" => Storage::Mcap,
            // Some writers leave it empty: the file names tell.
            "" => {
                let name = files[0].to_string_lossy().to_ascii_lowercase();
                let name = name.strip_suffix(".zstd").unwrap_or(&name);
                if name.ends_with(".db3") {
                    Storage::Sqlite3
                } else if name.ends_with(".mcap") {
                    Storage::Mcap
                } else {
                    return Err(format_err(
                        &metadata_path,
                        "unsupported_storage",
                        0,
                        format!(
                            "storage_identifier is empty and {} is neither .db3 nor .mcap",
                            files[0].display()
                        ),
                    ));
                }
            }
            other => {
                return Err(format_err(
                    &metadata_path,
                    "unsupported_storage",
                    0,
                    format!("storage_identifier {other:?} is not supported (sqlite3, mcap)"),
                ))
            }
        };
        let mode = info.compression_mode.to_ascii_lowercase();
        let compression = match (mode.as_str(), info.compression_format.as_str()) {
            ("" | "none", _) => Compression::None,
            ("message", "zstd") => Compression::Message,
            ("file", "zstd") if storage == Storage::Mcap => Compression::File,
            ("file", "zstd") => {
                return Err(format_err(
                    &metadata_path,
                    "unsupported_compression",
                    0,
                    "the .db3 files are zstd-compressed whole, which sqlite cannot read; \
                     decompress them first (ros2 bag decompress)"
                        .to_string(),
                ))
            }
            (m, f) => {
                return Err(format_err(
                    &metadata_path,
                    "unsupported_compression",
                    0,
                    format!("compression_mode {m:?} with compression_format {f:?} is not supported (message or file mode, zstd)"),
                ))
            }
        };
        let first_db = match storage {
            Storage::Sqlite3 => Some(Box::new(DbFile::open(&files[0])?)),
            Storage::Mcap => None,
        };
        let mut bag = Self::new(&folder, lenient, storage, compression, Some(info), files);
        bag.path = path.to_path_buf();
        bag.first_db = first_db;
        Ok(bag)
    }

    fn new(
        path: &Path,
        lenient: bool,
        storage: Storage,
        compression: Compression,
        metadata: Option<BagfileInformation>,
        files: Vec<PathBuf>,
    ) -> Self {
        Self {
            path: path.to_path_buf(),
            lenient,
            storage,
            compression,
            metadata,
            files,
            next_file: 0,
            current: None,
            ids: Ids::new(),
            pending: VecDeque::new(),
            warnings: Vec::new(),
            topics: None,
            skipped_chunks: 0,
            peak: 0,
            first_db: None,
        }
    }

    /// The data files in reading order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Opens the next file; `false` after the last.
    fn advance(&mut self) -> Result<bool, EventsError> {
        if let Some(Current::Mcap(part)) = self.current.take() {
            self.finish_part(*part);
        }
        let Some(path) = self.files.get(self.next_file).cloned() else {
            return Ok(false);
        };
        let first = self.next_file == 0;
        self.next_file += 1;
        self.current = Some(match self.storage {
            Storage::Sqlite3 => match self.first_db.take().filter(|_| first) {
                Some(db) => Current::Sqlite(db),
                None => Current::Sqlite(Box::new(DbFile::open(&path)?)),
            },
            Storage::Mcap => Current::Mcap(Box::new(open_mcap_part(
                &path,
                self.lenient,
                self.compression == Compression::File,
            )?)),
        });
        Ok(true)
    }

    fn finish_part(&mut self, mut part: McapPart) {
        self.warnings.extend(part.reader.take_warnings());
        self.skipped_chunks += part.reader.skipped_chunks();
        self.peak = self.peak.max(part.reader.peak_buffered_bytes());
        if part.dropped > 0 {
            self.warnings.push(Warning::Other(format!(
                "{}: {} messages name a channel the file does not define; skipped",
                part.reader.file().display(),
                part.dropped
            )));
        }
    }

    fn message_data(
        &self,
        file: &Path,
        offset: u64,
        data: Vec<u8>,
    ) -> Result<Vec<u8>, EventsError> {
        if self.compression != Compression::Message {
            return Ok(data);
        }
        let mut out = Vec::new();
        let res = zstd::stream::read::Decoder::with_buffer(&data[..])
            .and_then(|d| d.take(MAX_MESSAGE_BYTES + 1).read_to_end(&mut out));
        match res {
            Ok(n) if n as u64 <= MAX_MESSAGE_BYTES => Ok(out),
            Ok(_) => Err(format_err(
                file,
                "message_too_large",
                offset,
                format!(
                    "message at offset {offset} decompresses to over {MAX_MESSAGE_BYTES} bytes"
                ),
            )),
            Err(e) => Err(format_err(
                file,
                "message_decompression_failed",
                offset,
                format!("message at offset {offset} cannot be decompressed (zstd): {e}"),
            )),
        }
    }

    /// A sqlite row as a message, with its schema and channel before it the first time.
    fn sqlite_item(
        &mut self,
        db_path: &Path,
        topic: Option<(String, String, String)>,
        row: Row,
    ) -> Result<McapItem, EventsError> {
        let offset = u64::try_from(row.id).unwrap_or(0);
        let Some((name, msg_type, format)) = topic else {
            return Err(format_err(
                db_path,
                "unknown_topic",
                offset,
                format!(
                    "message row {} names topic id {}, which the topics table does not hold",
                    row.id, row.topic_id
                ),
            ));
        };
        let timestamp = u64::try_from(row.timestamp).map_err(|_| {
            format_err(
                db_path,
                "negative_timestamp",
                offset,
                format!(
                    "message row {} has timestamp {} ns, before 1970",
                    row.id, row.timestamp
                ),
            )
        })?;
        let preferred = u16::try_from(row.topic_id).ok();
        let schema_id = self
            .ids
            .schemas
            .assign((msg_type.clone(), SCHEMA_ENCODING.to_string()), preferred)
            .ok_or_else(|| too_many(db_path))?;
        let id = self
            .ids
            .channels
            .assign((name.clone(), msg_type.clone(), format.clone()), preferred)
            .ok_or_else(|| too_many(db_path))?;
        if self.ids.emitted_schemas.insert(schema_id) {
            self.pending.push_back(McapItem::Schema(SchemaRecord {
                id: schema_id,
                name: msg_type,
                encoding: SCHEMA_ENCODING.to_string(),
            }));
        }
        if self.ids.emitted_channels.insert(id) {
            self.pending.push_back(McapItem::Channel(ChannelRecord {
                id,
                schema_id,
                topic: name,
                message_encoding: format,
            }));
        }
        let data = self.message_data(db_path, offset, row.data)?;
        Ok(McapItem::Message(MessageRecord {
            channel_id: id,
            sequence: 0,
            log_time: timestamp,
            publish_time: timestamp,
            data,
            offset,
        }))
    }

    /// One item of an MCAP part, ids mapped; `None` for items consumed here.
    fn mcap_item(
        &mut self,
        part: &mut McapPart,
        item: McapItem,
    ) -> Result<Option<McapItem>, EventsError> {
        let file = part.reader.file().to_path_buf();
        match item {
            McapItem::Schema(s) => {
                part.schemas.insert(s.id, s);
                Ok(None)
            }
            McapItem::Channel(c) => {
                let (schema_id, schema_name) = match part.schemas.get(&c.schema_id) {
                    Some(s) if c.schema_id != 0 => {
                        let key = (s.name.clone(), s.encoding.clone());
                        let g = self
                            .ids
                            .schemas
                            .assign(key, Some(s.id))
                            .ok_or_else(|| too_many(&file))?;
                        if self.ids.emitted_schemas.insert(g) {
                            self.pending
                                .push_back(McapItem::Schema(SchemaRecord { id: g, ..s.clone() }));
                        }
                        (g, s.name.clone())
                    }
                    _ => (0, String::new()),
                };
                let key = (c.topic.clone(), schema_name, c.message_encoding.clone());
                let id = self
                    .ids
                    .channels
                    .assign(key, Some(c.id))
                    .ok_or_else(|| too_many(&file))?;
                part.channels.insert(c.id, id);
                if self.ids.emitted_channels.insert(id) {
                    self.pending
                        .push_back(McapItem::Channel(ChannelRecord { id, schema_id, ..c }));
                }
                Ok(self.pending.pop_front())
            }
            McapItem::Message(mut m) => {
                let Some(&id) = part.channels.get(&m.channel_id) else {
                    part.dropped += 1;
                    return Ok(None);
                };
                m.channel_id = id;
                m.data = self.message_data(&file, m.offset, std::mem::take(&mut m.data))?;
                Ok(Some(McapItem::Message(m)))
            }
        }
    }

    fn next_inner(&mut self) -> Result<Option<McapItem>, EventsError> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                return Ok(Some(item));
            }
            match self.current.take() {
                None => {
                    if !self.advance()? {
                        return Ok(None);
                    }
                }
                Some(Current::Sqlite(mut db)) => {
                    let row = db.next_row();
                    self.peak = self.peak.max(db.peak_page);
                    match row? {
                        Some(row) => {
                            let topic = db
                                .topics
                                .get(&row.topic_id)
                                .map(|t| (t.name.clone(), t.msg_type.clone(), t.format.clone()));
                            let path = db.path.clone();
                            self.current = Some(Current::Sqlite(db));
                            let msg = self.sqlite_item(&path, topic, row)?;
                            if self.pending.is_empty() {
                                return Ok(Some(msg));
                            }
                            self.pending.push_back(msg);
                        }
                        None => {
                            if !self.advance()? {
                                return Ok(None);
                            }
                        }
                    }
                }
                Some(Current::Mcap(mut part)) => {
                    let next = part.reader.next_item();
                    self.peak = self.peak.max(part.reader.peak_buffered_bytes());
                    match next? {
                        Some(item) => {
                            let out = self.mcap_item(&mut part, item);
                            self.current = Some(Current::Mcap(part));
                            if let Some(item) = out? {
                                return Ok(Some(item));
                            }
                        }
                        None => {
                            self.current = Some(Current::Mcap(part));
                            if !self.advance()? {
                                return Ok(None);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Topics from `metadata.yaml`; for MCAP storage the schema encodings from the first
    /// files' summaries.
    fn metadata_topics(&self, info: &BagfileInformation) -> Vec<TopicCandidate> {
        let mut schema_encodings: HashMap<String, String> = HashMap::new();
        if self.storage == Storage::Mcap && self.compression != Compression::File {
            for file in &self.files {
                if let Some(s) = summary_of(file) {
                    for schema in s.schemas.values() {
                        schema_encodings
                            .entry(schema.name.clone())
                            .or_insert_with(|| schema.encoding.clone());
                    }
                }
                if info
                    .topics_with_message_count
                    .iter()
                    .all(|t| schema_encodings.contains_key(&t.topic_metadata.msg_type))
                {
                    break;
                }
            }
        }
        let mut out: Vec<TopicCandidate> = Vec::new();
        for t in &info.topics_with_message_count {
            let m = &t.topic_metadata;
            if let Some(existing) = out.iter_mut().find(|c| c.meta.topic == m.name) {
                existing.messages = existing.messages.map(|n| n + t.message_count);
                continue;
            }
            out.push(TopicCandidate {
                meta: TopicMeta {
                    topic: m.name.clone(),
                    schema: m.msg_type.clone(),
                    schema_encoding: schema_encodings
                        .get(&m.msg_type)
                        .cloned()
                        .unwrap_or_else(|| SCHEMA_ENCODING.to_string()),
                    message_encoding: m.serialization_format.clone(),
                },
                messages: Some(t.message_count),
            });
        }
        out
    }

    /// Topics from the files themselves: sqlite tables and counts, MCAP summaries (or a scan
    /// of a file without one).
    fn file_topics(&mut self) -> Result<Vec<TopicCandidate>, EventsError> {
        let mut out: Vec<TopicCandidate> = Vec::new();
        let mut add = |meta: TopicMeta, n: Option<u64>| {
            if let Some(existing) = out.iter_mut().find(|c| c.meta.topic == meta.topic) {
                existing.messages = existing.messages.zip(n).map(|(a, b)| a + b);
            } else {
                out.push(TopicCandidate { meta, messages: n });
            }
        };
        for (i, file) in self.files.clone().iter().enumerate() {
            match self.storage {
                Storage::Sqlite3 => {
                    let opened;
                    let db = match (&self.first_db, i) {
                        (Some(db), 0) => db.as_ref(),
                        _ => {
                            opened = DbFile::open(file)?;
                            &opened
                        }
                    };
                    let counts = db.counts()?;
                    let mut ids: Vec<&i64> = db.topics.keys().collect();
                    ids.sort();
                    for id in ids {
                        let t = &db.topics[id];
                        let meta = TopicMeta {
                            topic: t.name.clone(),
                            schema: t.msg_type.clone(),
                            schema_encoding: SCHEMA_ENCODING.to_string(),
                            message_encoding: t.format.clone(),
                        };
                        add(meta, Some(counts.get(id).copied().unwrap_or(0)));
                    }
                }
                Storage::Mcap => {
                    let compressed = self.compression == Compression::File;
                    for (meta, n) in mcap_file_topics(file, self.lenient, compressed)? {
                        add(meta, n);
                    }
                }
            }
        }
        Ok(out)
    }
}

fn summary_of(file: &Path) -> Option<mcap::Summary> {
    let mut r = BufReader::new(File::open(file).ok()?);
    let end = FileEnd::probe(&mut r).ok()?;
    read_summary(&mut r, &end)
}

/// The topics of one MCAP file: from its summary, else by reading it.
fn mcap_file_topics(
    file: &Path,
    lenient: bool,
    compressed: bool,
) -> Result<Vec<(TopicMeta, Option<u64>)>, EventsError> {
    let mut out = Vec::new();
    if !compressed {
        if let Some(s) = summary_of(file) {
            if let Some(stats) = &s.stats {
                let mut ids: Vec<&u16> = s.channels.keys().collect();
                ids.sort();
                for id in ids {
                    let c = &s.channels[id];
                    let meta = TopicMeta {
                        topic: c.topic.clone(),
                        schema: c
                            .schema
                            .as_ref()
                            .map(|s| s.name.clone())
                            .unwrap_or_default(),
                        schema_encoding: c
                            .schema
                            .as_ref()
                            .map(|s| s.encoding.clone())
                            .unwrap_or_default(),
                        message_encoding: c.message_encoding.clone(),
                    };
                    out.push((
                        meta,
                        Some(stats.channel_message_counts.get(id).copied().unwrap_or(0)),
                    ));
                }
                return Ok(out);
            }
        }
    }
    let mut part = open_mcap_part(file, lenient, compressed)?;
    let mut channels: Vec<ChannelRecord> = Vec::new();
    let mut counts: HashMap<u16, u64> = HashMap::new();
    while let Some(item) = part.reader.next_item()? {
        match item {
            McapItem::Schema(s) => {
                part.schemas.insert(s.id, s);
            }
            McapItem::Channel(c) => channels.push(c),
            McapItem::Message(m) => *counts.entry(m.channel_id).or_default() += 1,
        }
    }
    for c in channels {
        let s = part.schemas.get(&c.schema_id);
        let meta = TopicMeta {
            topic: c.topic.clone(),
            schema: s.map(|s| s.name.clone()).unwrap_or_default(),
            schema_encoding: s.map(|s| s.encoding.clone()).unwrap_or_default(),
            message_encoding: c.message_encoding.clone(),
        };
        out.push((meta, Some(counts.get(&c.id).copied().unwrap_or(0))));
    }
    Ok(out)
}

impl MessageContainer for Rosbag2 {
    fn next_item(&mut self) -> Result<Option<McapItem>, EventsError> {
        let item = self.next_inner();
        if item.is_err() {
            // After an error the stream is over, as with the other readers.
            if let Some(Current::Mcap(part)) = self.current.take() {
                self.finish_part(*part);
            }
            self.current = None;
            self.next_file = self.files.len();
            self.pending.clear();
        }
        item
    }

    fn topics(&mut self) -> Result<Vec<TopicCandidate>, EventsError> {
        if let Some(t) = &self.topics {
            return Ok(t.clone());
        }
        let from_metadata = self
            .metadata
            .as_ref()
            .filter(|m| !m.topics_with_message_count.is_empty())
            .map(|m| self.metadata_topics(m));
        let t = match from_metadata {
            Some(t) => t,
            None => self.file_topics()?,
        };
        self.topics = Some(t.clone());
        Ok(t)
    }

    fn file(&self) -> &Path {
        &self.path
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        if let Some(Current::Mcap(part)) = &mut self.current {
            self.warnings.extend(part.reader.take_warnings());
        }
        std::mem::take(&mut self.warnings)
    }

    fn skipped_chunks(&self) -> u64 {
        let current = match &self.current {
            Some(Current::Mcap(part)) => part.reader.skipped_chunks(),
            _ => 0,
        };
        self.skipped_chunks + current
    }

    fn buffered_bytes(&self) -> usize {
        match &self.current {
            Some(Current::Mcap(part)) => part.reader.buffered_bytes(),
            Some(Current::Sqlite(db)) => db.page_bytes,
            None => 0,
        }
    }

    fn peak_buffered_bytes(&self) -> usize {
        self.peak.max(self.buffered_bytes())
    }
}

/// Fuzz entry point: parses a `metadata.yaml` held in memory.
pub fn fuzz_metadata(yaml: &[u8]) -> Result<(), EventsError> {
    parse_metadata(Path::new("metadata.yaml"), yaml).map(|_| ())
}

/// Fuzz entry point: reads a `.db3` held in memory (written to a temporary file, since sqlite
/// reads files): topics, every item, and the events of every event topic. Returns the number
/// of messages.
pub fn fuzz_db3(bytes: &[u8]) -> Result<u64, EventsError> {
    let tmp = Path::new("fuzz.db3");
    let mut f = tempfile::NamedTempFile::new().map_err(|e| io_err(tmp, e))?;
    std::io::Write::write_all(&mut f, bytes).map_err(|e| io_err(tmp, e))?;
    let mut bag = Rosbag2::open(f.path(), false)?;
    bag.topics()?;
    super::ros1_bag::decode_all(&mut bag)
}

#[cfg(test)]
mod tests {
    use super::super::ros1_bag::tests::{count_events, decode_topic, expected, fixture, Stats};
    use super::*;
    use std::collections::BTreeMap;
    use std::io::Write;

    const TOPIC: &str = "/event_camera/events";

    fn check_fixture(path: &Path, exp: &serde_json::Value) -> (Stats, Rosbag2) {
        let mut bag = Rosbag2::open(path, false).unwrap();
        let t = bag.topics().unwrap();
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].meta.topic, TOPIC);
        assert_eq!(t[0].meta.schema, exp["type"].as_str().unwrap());
        assert_eq!(t[0].meta.message_encoding, "cdr");
        assert_eq!(t[0].messages, exp["messages"].as_u64());
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        stats.check(exp);
        (stats, bag)
    }

    fn topic_record(name: &str) -> Option<serde_json::Value> {
        Some(expected(name, false)?["topics"][0].clone())
    }

    #[test]
    fn evt3_db3_folder_and_lone_db3_match_the_bag() {
        let (Some(dir), Some(exp)) = (
            fixture("prophesee_evt3_db3"),
            topic_record("prophesee_evt3_db3"),
        ) else {
            return;
        };
        let (stats, bag) = check_fixture(&dir, &exp);
        assert_eq!(stats.events, 343_474);
        assert_eq!(bag.files(), [dir.join("test_events_1.db3")]);
        // The same 517 messages as the ROS 1 bag: identical events.
        let bag_exp = topic_record("prophesee_evt3_ros1.bag").unwrap();
        assert_eq!(exp["sha256"], bag_exp["sha256"]);
        // A lone .db3: topics and counts from its tables.
        let (lone, _) = check_fixture(&dir.join("test_events_1.db3"), &exp);
        assert_eq!(lone.events, stats.events);
        // Or its metadata.yaml.
        check_fixture(&dir.join("metadata.yaml"), &exp);
    }

    #[test]
    fn libcaer_rollover_db3() {
        let (Some(dir), Some(exp)) = (
            fixture("libcaer_rollover_db3"),
            topic_record("libcaer_rollover_db3"),
        ) else {
            return;
        };
        let (stats, _) = check_fixture(&dir, &exp);
        assert_eq!(stats.events, 334_331);
        check_fixture(&dir.join("libcaer_rollover_0.db3"), &exp);
    }

    #[test]
    fn sqlite_items_carry_row_ids_and_timestamps() {
        let Some(dir) = fixture("prophesee_evt3_db3") else {
            return;
        };
        let mut bag = Rosbag2::open(&dir, false).unwrap();
        let mut items = Vec::new();
        while let Some(i) = bag.next_item().unwrap() {
            items.push(i);
        }
        let McapItem::Schema(s) = &items[0] else {
            panic!()
        };
        assert_eq!(
            (s.id, s.name.as_str(), s.encoding.as_str()),
            (1, "event_camera_msgs/msg/EventPacket", "ros2msg")
        );
        let McapItem::Channel(c) = &items[1] else {
            panic!()
        };
        assert_eq!(
            (
                c.id,
                c.schema_id,
                c.topic.as_str(),
                c.message_encoding.as_str()
            ),
            (1, 1, TOPIC, "cdr")
        );
        let msgs: Vec<&MessageRecord> = items[2..]
            .iter()
            .map(|i| match i {
                McapItem::Message(m) => m,
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(msgs.len(), 517);
        assert_eq!(
            msgs.iter().map(|m| m.offset).collect::<Vec<_>>(),
            (1..=517).collect::<Vec<u64>>()
        );
        assert_eq!(msgs[0].log_time, 1_675_956_550_318_916_461);
        assert_eq!(msgs[516].log_time, 1_675_956_552_394_989_293);
        // One page of rows at a time.
        assert!(
            bag.peak_buffered_bytes() < 3 << 20,
            "{}",
            bag.peak_buffered_bytes()
        );
    }

    #[test]
    fn split_mcap_reads_as_one_stream() {
        let (Some(dir), Some(exp)) = (
            fixture("davis346_mcap_split"),
            topic_record("davis346_mcap_split"),
        ) else {
            return;
        };
        let (stats, mut bag) = check_fixture(&dir, &exp);
        assert_eq!(stats.events, 571_266);
        assert_eq!(bag.topics().unwrap()[0].meta.schema_encoding, "ros2idl");
        // The same 100 messages as the single-file MCAP of ../EXPECTED.json.
        let single = expected("davis346_libcaer_cmp_ros2bag.mcap", true).unwrap();
        stats.check(&single["topics"][0]);
        // One channel and one schema for the whole stream.
        let mut bag = Rosbag2::open(&dir, false).unwrap();
        let (mut schemas, mut channels, mut messages) = (0, 0, 0);
        while let Some(i) = bag.next_item().unwrap() {
            match i {
                McapItem::Schema(_) => schemas += 1,
                McapItem::Channel(_) => channels += 1,
                McapItem::Message(_) => messages += 1,
            }
        }
        assert_eq!((schemas, channels, messages), (1, 1, 100));
    }

    fn copy_dir(from: &Path, to: &Path) {
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }

    #[test]
    fn metadata_naming_a_missing_file_is_an_error_naming_it() {
        let Some(dir) = fixture("davis346_mcap_split") else {
            return;
        };
        let tmp = tempfile::tempdir().unwrap();
        copy_dir(&dir, tmp.path());
        std::fs::remove_file(tmp.path().join("davis346_mcap_split_1.mcap")).unwrap();
        let e = Rosbag2::open(tmp.path(), false).err().unwrap();
        assert_eq!(e.kind(), "missing_file");
        assert!(e.to_string().contains("davis346_mcap_split_1.mcap"), "{e}");
        // A folder without metadata.yaml.
        let empty = tempfile::tempdir().unwrap();
        assert_eq!(
            Rosbag2::open(empty.path(), false).err().unwrap().kind(),
            "missing_metadata"
        );
        assert!(!Rosbag2::sniff_folder(empty.path()));
        assert!(Rosbag2::sniff_folder(&dir));
    }

    #[test]
    fn not_sqlite_or_not_rosbag2_is_a_format_error() {
        let tmp = tempfile::tempdir().unwrap();
        let junk = tmp.path().join("junk.db3");
        std::fs::write(&junk, b"this is not a database at all").unwrap();
        let e = Rosbag2::open(&junk, false).err().unwrap();
        assert_eq!((e.kind(), e.offset()), ("not_sqlite", Some(0)));
        // The sqlite header, then garbage.
        let mut b = SQLITE_MAGIC.to_vec();
        b.extend(std::iter::repeat_n(0xa5u8, 8192));
        std::fs::write(&junk, &b).unwrap();
        let e = Rosbag2::open(&junk, false).err().unwrap();
        assert!(
            matches!(e.kind(), "not_sqlite" | "sqlite_corrupt" | "sqlite_error"),
            "{e}"
        );
        // A valid database without the rosbag2 tables.
        let other = tmp.path().join("other.db3");
        Connection::open(&other)
            .unwrap()
            .execute_batch("CREATE TABLE t(x)")
            .unwrap();
        let e = Rosbag2::open(&other, false).err().unwrap();
        assert_eq!(e.kind(), "missing_table");
        assert!(e.to_string().contains("topics"), "{e}");
        assert!(Rosbag2::sniff_db3(&std::fs::read(&other).unwrap()));
        // A damaged metadata.yaml.
        let folder = tmp.path().join("bag");
        std::fs::create_dir(&folder).unwrap();
        std::fs::write(
            folder.join(METADATA_FILE),
            "rosbag2_bagfile_information: [1, 2\n",
        )
        .unwrap();
        assert_eq!(
            Rosbag2::open(&folder, false).err().unwrap().kind(),
            "bad_metadata"
        );
        std::fs::write(folder.join(METADATA_FILE), "other: 1\n").unwrap();
        assert_eq!(
            Rosbag2::open(&folder, false).err().unwrap().kind(),
            "bad_metadata"
        );
    }

    /// A rosbag2 sqlite database written the way `ros2 bag` lays it out.
    fn write_db3(
        path: &Path,
        index: bool,
        topics: &[(i64, &str, &str)],
        rows: &[(i64, i64, i64, Vec<u8>)],
    ) {
        let db = Connection::open(path).unwrap();
        db.execute_batch(
            "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
             INSERT INTO schema VALUES (3, 'humble');
             CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                 serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
             CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
                 timestamp INTEGER NOT NULL, data BLOB NOT NULL);",
        )
        .unwrap();
        if index {
            db.execute_batch("CREATE INDEX timestamp_idx ON messages (timestamp ASC);")
                .unwrap();
        }
        for (id, name, ty) in topics {
            db.execute(
                "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')",
                rusqlite::params![id, name, ty],
            )
            .unwrap();
        }
        let tx = db.unchecked_transaction().unwrap();
        for (id, topic, t, data) in rows {
            tx.execute(
                "INSERT INTO messages VALUES (?1, ?2, ?3, ?4)",
                rusqlite::params![id, topic, t, data],
            )
            .unwrap();
        }
        tx.commit().unwrap();
    }

    fn metadata_yaml(
        storage: &str,
        files: &[&str],
        topics: &[(&str, &str, u64)],
        compression: (&str, &str),
    ) -> String {
        let mut s = format!(
            "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: {storage}\n  \
             compression_format: \"{}\"\n  compression_mode: \"{}\"\n  relative_file_paths:\n",
            compression.0, compression.1
        );
        for f in files {
            s.push_str(&format!("    - {f}\n"));
        }
        s.push_str("  topics_with_message_count:\n");
        for (name, ty, n) in topics {
            s.push_str(&format!(
                "    - topic_metadata:\n        name: {name}\n        type: {ty}\n        \
                 serialization_format: cdr\n        offered_qos_profiles: \"\"\n      \
                 message_count: {n}\n"
            ));
        }
        s
    }

    fn messages(bag: &mut Rosbag2) -> Vec<(String, u64, Vec<u8>)> {
        let mut topics = HashMap::new();
        let mut out = Vec::new();
        while let Some(i) = bag.next_item().unwrap() {
            match i {
                McapItem::Channel(c) => {
                    assert!(
                        topics.insert(c.id, c.topic).is_none(),
                        "channel yielded twice"
                    );
                }
                McapItem::Message(m) => {
                    out.push((topics[&m.channel_id].clone(), m.log_time, m.data))
                }
                McapItem::Schema(_) => {}
            }
        }
        out
    }

    #[test]
    fn sqlite_rows_stream_in_timestamp_order_with_or_without_index() {
        let tmp = tempfile::tempdir().unwrap();
        let topics = [
            (1, "/a", "std_msgs/msg/String"),
            (2, "/b", "std_msgs/msg/Empty"),
        ];
        // 2,000 rows (4 pages), ids out of timestamp order, equal timestamps ordered by id.
        let rows: Vec<(i64, i64, i64, Vec<u8>)> = (0..2000i64)
            .map(|i| {
                (
                    i + 1,
                    1 + i % 2,
                    ((i * 7919) % 2000) / 2 * 10,
                    (i as u32).to_le_bytes().to_vec(),
                )
            })
            .collect();
        let mut want: Vec<(i64, i64)> = rows.iter().map(|r| (r.2, r.0)).collect();
        want.sort_unstable();
        for index in [true, false] {
            let path = tmp.path().join(format!("x{index}.db3"));
            write_db3(&path, index, &topics, &rows);
            let order = DbFile::open(&path).unwrap().choose_order().unwrap();
            assert_eq!(matches!(order, Order::Timestamp), index);
            assert_eq!(matches!(order, Order::Keys(..)), !index);
            let mut bag = Rosbag2::open(&path, false).unwrap();
            let t = bag.topics().unwrap();
            assert_eq!(
                t.iter()
                    .map(|c| (c.meta.topic.as_str(), c.messages))
                    .collect::<Vec<_>>(),
                [("/a", Some(1000)), ("/b", Some(1000))]
            );
            let got: Vec<(i64, i64)> = messages(&mut bag)
                .iter()
                .map(|(_, t, d)| {
                    (
                        *t as i64,
                        i64::from(u32::from_le_bytes(d[..4].try_into().unwrap())) + 1,
                    )
                })
                .collect();
            assert_eq!(got, want, "index {index}");
        }
        // Already in order, no index: paged by id.
        let ordered: Vec<_> = (0..1500i64).map(|i| (i + 1, 1, i * 3, vec![1u8])).collect();
        let path = tmp.path().join("ordered.db3");
        write_db3(&path, false, &topics[..1], &ordered);
        assert!(matches!(
            DbFile::open(&path).unwrap().choose_order().unwrap(),
            Order::Id
        ));
        let mut bag = Rosbag2::open(&path, false).unwrap();
        let got = messages(&mut bag);
        assert_eq!(got.len(), 1500);
        assert!(got.windows(2).all(|w| w[0].1 < w[1].1));
    }

    #[test]
    fn split_sqlite_keeps_one_id_per_topic() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        // File 0 numbers /a as 1; file 1 numbers /b as 1 and /a as 2.
        write_db3(
            &dir.join("s_0.db3"),
            true,
            &[(1, "/a", "p/msg/A")],
            &[(1, 1, 10, b"a0".to_vec())],
        );
        write_db3(
            &dir.join("s_1.db3"),
            true,
            &[(1, "/b", "p/msg/B"), (2, "/a", "p/msg/A")],
            &[(1, 1, 20, b"b1".to_vec()), (2, 2, 30, b"a1".to_vec())],
        );
        let yaml = metadata_yaml(
            "sqlite3",
            &["s/s_0.db3", "s_1.db3"],
            &[("/a", "p/msg/A", 2), ("/b", "p/msg/B", 1)],
            ("", ""),
        );
        std::fs::write(dir.join(METADATA_FILE), yaml).unwrap();
        let mut bag = Rosbag2::open(dir, false).unwrap();
        let t = bag.topics().unwrap();
        assert_eq!(
            t.iter()
                .map(|c| (c.meta.topic.as_str(), c.messages))
                .collect::<Vec<_>>(),
            [("/a", Some(2)), ("/b", Some(1))]
        );
        let got = messages(&mut bag);
        let want: Vec<(String, u64, Vec<u8>)> = vec![
            ("/a".into(), 10, b"a0".to_vec()),
            ("/b".into(), 20, b"b1".to_vec()),
            ("/a".into(), 30, b"a1".to_vec()),
        ];
        assert_eq!(got, want);
        // A message row naming a topic id the table lacks.
        let bad = dir.join("bad.db3");
        write_db3(&bad, true, &[(1, "/a", "p/msg/A")], &[(7, 5, 10, vec![])]);
        let mut bag = Rosbag2::open(&bad, false).unwrap();
        let e = bag.next_item().err().unwrap();
        assert_eq!((e.kind(), e.offset()), ("unknown_topic", Some(7)));
        assert!(bag.next_item().unwrap().is_none());
    }

    /// MCAP parts written with the mcap crate: `(channel id, topic)` per file, one message each.
    fn write_mcap(path: &Path, channels: &[(u16, &str)], t0: u64) {
        let mut w =
            mcap::Writer::new(std::io::BufWriter::new(File::create(path).unwrap())).unwrap();
        let schema = w
            .add_schema("std_msgs/msg/String", "ros2msg", b"string data")
            .unwrap();
        for (i, (id, topic)) in channels.iter().enumerate() {
            w.add_channel_with_id(*id, schema, topic, "cdr", &BTreeMap::new())
                .unwrap();
            let header = mcap::records::MessageHeader {
                channel_id: *id,
                sequence: 0,
                log_time: t0 + i as u64,
                publish_time: t0 + i as u64,
            };
            w.write_to_known_channel(&header, topic.as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn split_mcap_maps_colliding_channel_ids() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        write_mcap(&dir.join("m_0.mcap"), &[(1, "/a")], 100);
        write_mcap(&dir.join("m_1.mcap"), &[(1, "/b"), (2, "/a")], 200);
        let yaml = metadata_yaml("mcap", &["m_0.mcap", "m_1.mcap"], &[], ("", ""));
        std::fs::write(dir.join(METADATA_FILE), yaml).unwrap();
        let mut bag = Rosbag2::open(dir, false).unwrap();
        // No topics in metadata.yaml: from the files' summaries.
        let t = bag.topics().unwrap();
        assert_eq!(
            t.iter()
                .map(|c| (c.meta.topic.as_str(), c.messages))
                .collect::<Vec<_>>(),
            [("/a", Some(2)), ("/b", Some(1))]
        );
        let got = messages(&mut bag);
        let want: Vec<(String, u64, Vec<u8>)> = vec![
            ("/a".into(), 100, b"/a".to_vec()),
            ("/b".into(), 200, b"/b".to_vec()),
            ("/a".into(), 201, b"/a".to_vec()),
        ];
        assert_eq!(got, want);
    }

    fn zstd_bytes(b: &[u8]) -> Vec<u8> {
        zstd::stream::encode_all(b, 3).unwrap()
    }

    #[test]
    fn zstd_message_and_file_compression() {
        let tmp = tempfile::tempdir().unwrap();
        // Message mode over sqlite.
        let dir = tmp.path().join("msg");
        std::fs::create_dir(&dir).unwrap();
        let rows: Vec<_> = (0..3i64)
            .map(|i| (i + 1, 1, i, zstd_bytes(&vec![i as u8; 1000])))
            .collect();
        write_db3(&dir.join("c_0.db3"), true, &[(1, "/a", "p/msg/A")], &rows);
        std::fs::write(
            dir.join(METADATA_FILE),
            metadata_yaml(
                "sqlite3",
                &["c_0.db3"],
                &[("/a", "p/msg/A", 3)],
                ("zstd", "message"),
            ),
        )
        .unwrap();
        let mut bag = Rosbag2::open(&dir, false).unwrap();
        let got = messages(&mut bag);
        assert_eq!(
            got.iter().map(|m| m.2.clone()).collect::<Vec<_>>(),
            (0..3u8).map(|i| vec![i; 1000]).collect::<Vec<_>>()
        );
        // Not zstd: an error with the row id.
        write_db3(
            &dir.join("c_0.db3.tmp"),
            true,
            &[(1, "/a", "p/msg/A")],
            &[(4, 1, 0, b"plain".to_vec())],
        );
        std::fs::rename(dir.join("c_0.db3.tmp"), dir.join("c_0.db3")).unwrap();
        let mut bag = Rosbag2::open(&dir, false).unwrap();
        let e = bag.next_item().err().unwrap();
        assert_eq!(
            (e.kind(), e.offset()),
            ("message_decompression_failed", Some(4))
        );
        // File mode over a split MCAP recording.
        let Some(split) = fixture("davis346_mcap_split") else {
            return;
        };
        let exp = topic_record("davis346_mcap_split").unwrap();
        let fdir = tmp.path().join("file");
        std::fs::create_dir(&fdir).unwrap();
        for i in 0..2 {
            let name = format!("davis346_mcap_split_{i}.mcap");
            let raw = std::fs::read(split.join(&name)).unwrap();
            std::fs::write(fdir.join(format!("{name}.zstd")), zstd_bytes(&raw)).unwrap();
        }
        let yaml = metadata_yaml(
            "mcap",
            &[
                "davis346_mcap_split_0.mcap.zstd",
                "davis346_mcap_split_1.mcap.zstd",
            ],
            &[(TOPIC, "event_camera_msgs/msg/EventPacket", 100)],
            ("zstd", "file"),
        );
        std::fs::write(fdir.join(METADATA_FILE), yaml).unwrap();
        check_fixture(&fdir, &exp);
        // File mode over sqlite is refused with the way out.
        let sdir = tmp.path().join("sfile");
        std::fs::create_dir(&sdir).unwrap();
        std::fs::write(sdir.join("x.db3.zstd"), b"").unwrap();
        std::fs::write(
            sdir.join(METADATA_FILE),
            metadata_yaml("sqlite3", &["x.db3.zstd"], &[], ("zstd", "file")),
        )
        .unwrap();
        let e = Rosbag2::open(&sdir, false).err().unwrap();
        assert_eq!(e.kind(), "unsupported_compression");
        assert!(e.to_string().contains("ros2 bag decompress"), "{e}");
    }

    #[test]
    fn paths_with_uri_characters_open() {
        let Some(dir) = fixture("libcaer_rollover_db3") else {
            return;
        };
        let tmp = tempfile::tempdir().unwrap();
        let odd = tmp.path().join("a ?b#c%d");
        std::fs::create_dir(&odd).unwrap();
        copy_dir(&dir, &odd);
        let mut bag = Rosbag2::open(&odd, false).unwrap();
        assert_eq!(messages(&mut bag).len(), 201);
    }

    #[test]
    fn yaml_bombs_and_odd_metadata_are_bounded() {
        // Nine levels of aliases, each nine times the last: ~387 million nodes if expanded.
        let mut y = String::from("a0: &a0 [x, x, x, x, x, x, x, x, x]\n");
        for i in 1..9 {
            let p = i - 1;
            y.push_str(&format!(
                "a{i}: &a{i} [*a{p}, *a{p}, *a{p}, *a{p}, *a{p}, *a{p}, *a{p}, *a{p}, *a{p}]\n"
            ));
        }
        // In a field that is skipped (so a type mismatch cannot stop it early) and in one read.
        for field in ["custom_data", "relative_file_paths"] {
            let doc = format!(
                "{y}rosbag2_bagfile_information:\n  {field}: *a8\n  storage_identifier: mcap\n"
            );
            let t0 = std::time::Instant::now();
            let e = fuzz_metadata(doc.as_bytes()).err().unwrap();
            assert_eq!(e.kind(), "bad_metadata");
            assert!(t0.elapsed().as_secs() < 2, "{field}: {:?}", t0.elapsed());
        }
        // Unknown and newer fields (version 9 lists QoS profiles as a sequence) pass.
        let v9 = "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  \
                  relative_file_paths: [a.mcap]\n  topics_with_message_count:\n  - message_count: 3\n    \
                  topic_metadata:\n      name: /e\n      type: t/msg/T\n      serialization_format: cdr\n      \
                  offered_qos_profiles:\n      - history: keep_last\n        depth: 10\n  custom_data: {k: v}\n";
        let info = parse_metadata(Path::new("m"), v9.as_bytes()).unwrap();
        assert_eq!(info.relative_file_paths, ["a.mcap"]);
        assert_eq!(info.topics_with_message_count[0].message_count, 3);
    }

    #[test]
    fn fuzz_entries_read_the_fixtures() {
        let Some(db) = fixture("libcaer_rollover_db3/libcaer_rollover_0.db3") else {
            return;
        };
        let bytes = std::fs::read(db).unwrap();
        assert_eq!(fuzz_db3(&bytes).unwrap(), 201);
        assert!(fuzz_db3(&bytes[..bytes.len() / 2]).is_err());
        let meta = std::fs::read(fixture("davis346_mcap_split/metadata.yaml").unwrap()).unwrap();
        assert!(fuzz_metadata(&meta).is_ok());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        #[test]
        fn arbitrary_metadata_never_panics(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..2048)) {
            let _ = fuzz_metadata(&bytes);
        }

        #[test]
        fn mutated_metadata_never_panics(edits in proptest::collection::vec((proptest::prelude::any::<proptest::sample::Index>(), proptest::prelude::any::<u8>()), 1..6)) {
            let mut y = metadata_yaml("mcap", &["a.mcap", "b.mcap"], &[("/a", "p/msg/A", 3)], ("", "")).into_bytes();
            for (at, v) in edits {
                let i = at.index(y.len());
                y[i] = v;
            }
            let _ = fuzz_metadata(&y);
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]

        #[test]
        fn mutated_db3_never_panics(edits in proptest::collection::vec((proptest::prelude::any::<proptest::sample::Index>(), proptest::prelude::any::<u8>()), 1..16)) {
            static DB: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
            let db = DB.get_or_init(|| {
                let tmp = tempfile::tempdir().unwrap();
                let p = tmp.path().join("m.db3");
                let rows: Vec<_> = (0..40i64).map(|i| (i + 1, 1 + i % 2, 40 - i, vec![i as u8; 300])).collect();
                write_db3(&p, true, &[(1, "/a", "event_camera_msgs/msg/EventPacket"), (2, "/b", "p/msg/B")], &rows);
                std::fs::read(p).unwrap()
            });
            let mut bytes = db.clone();
            for (at, v) in edits {
                let i = at.index(bytes.len());
                bytes[i] = v;
            }
            let _ = fuzz_db3(&bytes);
        }
    }

    /// `cargo test --release -- --ignored --nocapture bench_rosbag2`: messages/s and events/s
    /// (best of 20 passes), reading only and reading + decoding every event.
    #[test]
    #[ignore]
    fn bench_rosbag2() {
        for name in [
            "prophesee_evt3_db3",
            "libcaer_rollover_db3",
            "davis346_mcap_split",
        ] {
            let (Some(path), Some(exp)) = (fixture(name), topic_record(name)) else {
                continue;
            };
            for decode in [false, true] {
                let reps = 20;
                let mut best = f64::INFINITY;
                for _ in 0..reps {
                    let t0 = std::time::Instant::now();
                    let mut bag = Rosbag2::open(&path, false).unwrap();
                    if decode {
                        std::hint::black_box(count_events(&mut bag));
                    } else {
                        while let Some(i) = bag.next_item().unwrap() {
                            std::hint::black_box(i);
                        }
                    }
                    best = best.min(t0.elapsed().as_secs_f64());
                }
                let s = best;
                let n = exp["messages"].as_u64().unwrap() as f64;
                let ev = exp["events"].as_u64().unwrap() as f64;
                println!(
                    "{name:34} {:16} {:8.2} ms  {:10.0} msg/s  {:8.1} Mev/s",
                    if decode { "read+decode" } else { "read" },
                    s * 1e3,
                    n / s,
                    ev / s / 1e6,
                );
            }
        }
        let _ = std::io::stdout().flush();
    }
}
