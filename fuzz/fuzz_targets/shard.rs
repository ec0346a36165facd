//! Any bytes as a shard file: opening it and reading every row group either gives samples that
//! passed the reader's range checks or an error naming the file, never a panic that escapes the
//! reader or an abort. (The
//! manifest's checksum sits in front of this in a data set; the fuzzer goes past it on purpose.)
#![no_main]

use libfuzzer_sys::fuzz_target;
use pidrive_data::shard::ShardFile;
use std::path::PathBuf;
use std::sync::OnceLock;

fn scratch() -> &'static PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| std::env::temp_dir().join(format!("pidrive-fuzz-shard-{}.parquet", std::process::id())))
}

/// libFuzzer's panic hook aborts on every panic, also on those the reader catches: the parquet
/// crate's own panics (on corrupt metadata) are the reader's to turn into errors, so they are let
/// through; any other panic still aborts, which the fuzzer reports as a crash.
fn let_parquet_panics_through() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let libfuzzer_hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let file = info.location().map_or("", |l| l.file());
            if !(file.contains("/parquet-") || file.contains("/arrow-")) {
                libfuzzer_hook(info);
            }
        }));
    });
}

fuzz_target!(|data: &[u8]| {
    let_parquet_panics_through();
    let path = scratch();
    std::fs::write(path, data).expect("writing the scratch shard");
    let Ok(shard) = ShardFile::open(path) else { return };
    for group in 0..shard.groups() {
        match shard.read_group(group) {
            Ok(samples) => {
                for s in samples {
                    assert!(s.ego_state.speed_mps.is_finite(), "a non-finite speed passed the checks");
                }
            }
            Err(e) => assert!(e.to_string().contains("pidrive-fuzz-shard"), "error without the file: {e}"),
        }
    }
});
