//! Inputs the `shard` fuzz target found (fuzz/, scripts/fuzz.sh), kept as regression tests.

use pidrive_data::shard::ShardFile;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    let dir = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    PathBuf::from(dir).join("tests/fixtures").join(name)
}

/// A shard whose column chunk metadata says a negative offset: the parquet crate panics on it
/// (`column start and length should not be negative`); the reader answers an error naming the file.
#[test]
fn a_negative_column_offset_is_an_error_naming_the_file_not_a_panic() {
    let path = fixture("negative-column-offset.parquet");
    let read = ShardFile::open(&path).and_then(|f| (0..f.groups()).try_for_each(|g| f.read_group(g).map(|_| ())));
    let err = read.expect_err("the corrupt shard was read").to_string();
    assert!(err.contains("negative-column-offset.parquet") && err.contains("corrupt Parquet"), "{err}");
}
