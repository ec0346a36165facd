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

/// A shard whose dictionary page header claims about 900 million values: parquet 60.2 reserves
/// their offsets (3.6 GB of address space, untouched) before it finds the page short. The reader
/// answers an error naming the file. (Inside a checksummed data set the manifest's SHA-256 refuses
/// such a file before any decoding.)
#[test]
fn a_forged_dictionary_page_is_an_error_naming_the_file() {
    let path = fixture("huge-dictionary-page.parquet");
    let read = ShardFile::open(&path).and_then(|f| (0..f.groups()).try_for_each(|g| f.read_group(g).map(|_| ())));
    let err = read.expect_err("the corrupt shard was read").to_string();
    assert!(err.contains("huge-dictionary-page.parquet"), "{err}");
}
