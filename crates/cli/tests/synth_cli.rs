//! `pidrive synth` / `pidrive preview` end to end, and the shard reader's failure modes.

use pidrive_data::{Manifest, SplitReader};
use std::io::Write;
use std::path::Path;
use std::process::Command;

fn pidrive() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pidrive"))
}

/// Whether `python3` reads parquet with pandas. Outside CI a missing pandas is a skip, said on
/// the test's stderr; in CI (`CI` set, as .ci/run does) it is a failure.
fn pandas_available() -> bool {
    let ok = Command::new("python3").args(["-c", "import pandas, pyarrow"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        assert!(std::env::var_os("CI").is_none(), "CI must read the shard with pandas (.ci/run installs it)");
        // Written to the stream itself, not through `eprintln!`, which the test harness captures.
        let _ = writeln!(
            std::io::stderr(),
            "skipped: reading a shard with pandas: python3 cannot import pandas and pyarrow (install them: \
             python3 -m pip install pandas pyarrow; or run .ci/run)"
        );
    }
    ok
}

fn synth(out: &Path, seed: u64) {
    let status = pidrive()
        .args(["synth", "--out", out.to_str().unwrap(), "--train", "40", "--val", "8", "--test", "12"])
        .args(["--seed", &seed.to_string(), "--width", "32", "--height", "32", "--threads", "2"])
        .status()
        .unwrap();
    assert!(status.success());
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for split in ["train", "val", "test"] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(split)).unwrap().map(|e| e.unwrap().path()).collect();
        names.sort();
        for p in names {
            out.push((p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()));
        }
    }
    out.push(("manifest.json".into(), std::fs::read(dir.join("manifest.json")).unwrap()));
    out
}

#[test]
fn same_seed_gives_byte_identical_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    synth(&a, 5);
    synth(&b, 5);
    synth(&c, 6);
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.len(), 4);
    assert!(fa == fb, "same seed, different bytes");
    assert!(fa[0].1 != fc[0].1, "different seeds, same shard");

    // Random access agrees with the streaming iterator; splits are fixed and sized as asked.
    let manifest = Manifest::load(&a).unwrap();
    assert_eq!(manifest.splits["test"].rows, 12);
    let mut reader = SplitReader::open(&a, "train").unwrap();
    let streamed: Vec<_> = reader.iter().map(|s| s.unwrap()).collect();
    assert_eq!(streamed.len(), 40);
    for i in [0, 17, 31, 39, 3] {
        assert_eq!(reader.get(i).unwrap(), streamed[i]);
    }
    assert_eq!(streamed[17].clip_id, "synth-train-000017");
    assert!(reader.get(40).is_err());

    // Readable from Python with pyarrow/pandas (installed by .ci/run).
    if pandas_available() {
        read_with_pandas(&a.join("train/shard-00000.parquet"));
    }

    // A preview of a clip.
    let png = tmp.path().join("preview.png");
    let status = pidrive()
        .args(["preview", a.to_str().unwrap(), "--clip", "synth-test-000003", "--out", png.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
}

#[test]
fn a_truncated_shard_is_a_clear_error_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    synth(&dir, 1);
    let shard = dir.join("val/shard-00000.parquet");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
    let err = SplitReader::open(&dir, "val").err().expect("truncated shard must not open").to_string();
    assert!(err.contains("val/shard-00000.parquet") && err.contains("checksum mismatch"), "{err}");
    // Without a checksum (a data set written before them), the Parquet reader's own error.
    let mut m = Manifest::load(&dir).unwrap();
    m.splits.get_mut("val").unwrap().shards[0].sha256 = None;
    m.save(&dir).unwrap();
    let err = SplitReader::open(&dir, "val").err().expect("truncated shard must not open").to_string();
    assert!(err.contains("val/shard-00000.parquet") && err.contains("truncated or corrupt"), "{err}");
}

#[test]
fn a_corrupt_row_is_a_clear_error_naming_file_and_row() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    synth(&dir, 2);
    let reader = SplitReader::open(&dir, "test").unwrap();
    let mut samples: Vec<_> = reader.iter().map(|s| s.unwrap()).collect();
    samples[7].image_png = b"not a png".to_vec();
    let shard = dir.join("test/shard-00000.parquet");
    pidrive_data::shard::write_shard(&shard, &samples).unwrap();
    rechecksum(&dir);
    let mut reader = SplitReader::open(&dir, "test").unwrap();
    assert!(reader.get(2).is_err(), "row 2 shares row group 0 with the bad row, so the group fails");
    let err = reader.iter().find_map(|s| s.err()).expect("the stream reports the bad row").to_string();
    assert!(err.contains("test/shard-00000.parquet") && err.contains("row 7") && err.contains("not a PNG"), "{err}");

    // A shard replaced by one with fewer rows than the manifest records.
    pidrive_data::shard::write_shard(&shard, &samples[..5]).unwrap();
    rechecksum(&dir);
    let err = SplitReader::open(&dir, "test").err().unwrap().to_string();
    assert!(err.contains("has 5 rows but the manifest says 12"), "{err}");
}

/// Recomputes every shard's checksum in the manifest (a data set rewritten consistently), so
/// that the checks behind the checksum are reached.
fn rechecksum(dir: &Path) {
    let mut m = Manifest::load(dir).unwrap();
    for entry in m.splits.values_mut() {
        for s in &mut entry.shards {
            s.sha256 = Some(pidrive_data::shard::file_sha256(&dir.join(&s.file)).unwrap());
        }
    }
    m.save(dir).unwrap();
}

#[test]
fn one_flipped_byte_is_a_checksum_error_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    synth(&dir, 3);
    let shard = dir.join("train/shard-00000.parquet");
    let mut bytes = std::fs::read(&shard).unwrap();
    let k = bytes.len() / 3;
    bytes[k] ^= 0x01;
    std::fs::write(&shard, &bytes).unwrap();
    let err = SplitReader::open(&dir, "train").err().expect("a flipped byte must not open").to_string();
    assert!(err.contains("train/shard-00000.parquet") && err.contains("checksum mismatch"), "{err}");
}

#[test]
fn the_manifest_and_the_split_column_are_cross_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    synth(&dir, 4);
    let original = Manifest::load(&dir).unwrap();
    // A shard listed twice.
    let mut m = original.clone();
    let first = m.splits["test"].shards[0].clone();
    let test = m.splits.get_mut("test").unwrap();
    test.shards.push(first);
    test.rows *= 2;
    m.save(&dir).unwrap();
    let err = SplitReader::open(&dir, "test").err().unwrap().to_string();
    assert!(err.contains("test/shard-00000.parquet is listed twice"), "{err}");
    original.save(&dir).unwrap();
    // A shard the manifest does not list.
    std::fs::copy(dir.join("test/shard-00000.parquet"), dir.join("test/shard-00009.parquet")).unwrap();
    let err = SplitReader::open(&dir, "val").err().unwrap().to_string();
    assert!(err.contains("test/shard-00009.parquet is in the data set but not in the manifest"), "{err}");
    std::fs::remove_file(dir.join("test/shard-00009.parquet")).unwrap();
    // A train shard copied over the test shard, checksums rewritten to match: the split column.
    let train: Vec<_> = SplitReader::open(&dir, "train").unwrap().iter().map(|s| s.unwrap()).collect();
    pidrive_data::shard::write_shard(&dir.join("test/shard-00000.parquet"), &train[..12]).unwrap();
    rechecksum(&dir);
    let err = SplitReader::open(&dir, "test").unwrap().iter().find_map(|s| s.err()).unwrap().to_string();
    assert!(err.contains("the split column says \"train\" but the file is read as split \"test\""), "{err}");
}

#[test]
fn implausible_values_are_errors_naming_file_and_row() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    synth(&dir, 5);
    let good: Vec<_> = SplitReader::open(&dir, "val").unwrap().iter().map(|s| s.unwrap()).collect();
    let shard = dir.join("val/shard-00000.parquet");
    type Edit = fn(&mut pidrive_core::sample::Sample);
    let edits: [(Edit, &str); 4] = [
        (|s| s.v0_mps = f64::NAN, "v0_mps = NaN"),
        (|s| s.ego_state.speed_mps = 1e300, "ego state"),
        (|s| s.future[3].x = 20815.9, "future_x holds 20815.9"),
        (
            |s| {
                s.future.truncate(10);
                s.actions.truncate(10);
            },
            "16 history and 10 future poses",
        ),
    ];
    for (edit, expect) in edits {
        let mut samples = good.clone();
        edit(&mut samples[3]);
        pidrive_data::shard::write_shard(&shard, &samples).unwrap();
        rechecksum(&dir);
        let err = SplitReader::open(&dir, "val").unwrap().iter().find_map(|s| s.err()).unwrap().to_string();
        assert!(err.contains("val/shard-00000.parquet") && err.contains("row 3") && err.contains(expect), "{err}");
    }
}

/// Reads a shard with pandas and checks its columns.
fn read_with_pandas(shard: &Path) {
    let script = format!(
        "import pandas as pd, json\n\
         df = pd.read_parquet('{}')\n\
         assert len(df) == 40, len(df)\n\
         assert all(len(x) == 64 for x in df.future_x) and all(len(x) == 16 for x in df.history_y)\n\
         assert df.image_png[0][:4] == b'\\x89PNG'\n\
         scene = json.loads(df.scene_json[0]); assert 'drivable_area' in scene and 'agents' in scene\n\
         print(df.command.value_counts().to_dict())",
        shard.display()
    );
    let py = Command::new("python3").args(["-c", &script]).output().expect("python3 runs");
    assert!(py.status.success(), "pandas could not read the shard: {}", String::from_utf8_lossy(&py.stderr));
}

#[test]
fn the_earlier_frame_is_stored_and_a_shard_without_its_column_reads_as_one_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let status = pidrive()
        .args(["synth", "--out", dir.to_str().unwrap(), "--train", "16", "--val", "0", "--test", "0"])
        .args(["--width", "32", "--height", "32", "--threads", "2", "--prev-frame"])
        .status()
        .unwrap();
    assert!(status.success());
    let read = || -> Vec<pidrive_core::sample::Sample> {
        SplitReader::open(&dir, "train").unwrap().iter().map(|s| s.unwrap()).collect()
    };
    let two = read();
    assert_eq!(two.len(), 16);
    for s in &two {
        let (now, prev) = pidrive_model::policy::sample_frames(s, 32).unwrap();
        assert_eq!(prev.as_ref().map(Vec::len), Some(now.len()), "{}", s.clip_id);
        assert_ne!(prev.unwrap(), now, "{}: the scene moved in 1 s", s.clip_id);
    }
    if !pandas_available() {
        return;
    }
    // The layout before the column existed: the same shard without it.
    let shard = dir.join("train/shard-00000.parquet");
    let script = format!(
        "import pyarrow.parquet as pq\n\
         t = pq.read_table('{0}')\n\
         assert all(x[:4] == b'\\x89PNG' for x in t.column('prev_image_png').to_pylist())\n\
         pq.write_table(t.drop_columns(['prev_image_png']), '{0}')",
        shard.display()
    );
    let py = Command::new("python3").args(["-c", &script]).output().expect("python3 runs");
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    rechecksum(&dir);
    for (old, new) in read().iter().zip(&two) {
        assert!(old.prev_image_png.is_empty());
        assert_eq!(old.image_png, new.image_png);
    }
}
