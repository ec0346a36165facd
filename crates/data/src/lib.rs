//! π-Drive's samples on disk (DESIGN.md §2): Parquet shards plus a manifest, a writer that is
//! atomic per shard, and a reader with random access and a streaming iterator. Bad files give
//! errors that name the file and row; nothing is skipped silently.
pub mod dataset;
pub mod shard;

pub use dataset::{DatasetError, Manifest, ShardEntry, SplitEntry, SplitReader, SplitWriter};
pub use shard::{ROWS_PER_GROUP, ROWS_PER_SHARD, SCHEMA_VERSION, ShardError};
