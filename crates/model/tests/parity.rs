//! Parity with LeRobot 0.4.4's PyTorch PI05 on a committed golden fixture
//! (scripts/gen_parity_fixture.py: every weight randomised, one masked image, padded tokens).

use burn::prelude::*;
use pidrive_model::parity::{max_relative_error, run};
use pidrive_model::weights::read_safetensors;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(manifest_dir()).join("tests/fixtures/parity_tiny").join(name)
}

#[test]
fn loss_and_sampled_actions_match_lerobot_within_1e_4() {
    let device = Device::flex();
    let (loss, sampled) =
        run(&fixture("config.json"), &fixture("weights.safetensors"), &fixture("inputs.safetensors"), &device).unwrap();
    let golden = read_safetensors(&fixture("outputs.safetensors")).unwrap();
    let (loss_shape, loss_ref) = &golden["loss"];
    let (sample_shape, sample_ref) = &golden["sampled_actions"];
    assert_eq!(&loss.dims().to_vec(), loss_shape);
    assert_eq!(&sampled.dims().to_vec(), sample_shape);
    let loss: Vec<f32> = loss.try_into_vec_as().unwrap();
    let sampled: Vec<f32> = sampled.try_into_vec_as().unwrap();
    let (e_loss, e_sample) = (max_relative_error(&loss, loss_ref), max_relative_error(&sampled, sample_ref));
    println!("parity: loss rel err {e_loss:.2e}, sampled rel err {e_sample:.2e}");
    assert!(e_loss < 1e-4, "loss relative error {e_loss}");
    assert!(e_sample < 1e-4, "sampled actions relative error {e_sample}");
}

/// This crate's directory, read when the test runs (cargo sets it for `cargo test`), not baked
/// in at compile time: a build cache shared between checkouts at other paths keeps test
/// binaries whose compile-time path points into another checkout.
fn manifest_dir() -> String {
    std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())
}

/// The GPU check's fixtures (scripts/gpu-check.sh compares a GPU's outputs with them): the CPU
/// still computes them, so a change to the model that moves them is caught here, not on a GPU.
#[test]
fn the_device_check_reproduces_its_committed_cpu_fixtures() {
    let device = Device::flex();
    for preset in ["tiny", "small"] {
        let cfg = pidrive_model::Pi05Config::preset(preset).unwrap();
        let (loss, sampled) = pidrive_model::parity::run_seeded(&cfg, 0, &device).unwrap();
        let path =
            PathBuf::from(manifest_dir()).join(format!("tests/fixtures/device_check/{preset}-seed0.safetensors"));
        let golden = read_safetensors(&path).unwrap();
        let loss: Vec<f32> = loss.try_into_vec_as().unwrap();
        let sampled: Vec<f32> = sampled.try_into_vec_as().unwrap();
        let e_loss = max_relative_error(&loss, &golden["loss"].1);
        let e_sample = max_relative_error(&sampled, &golden["sampled_actions"].1);
        assert!(e_loss < 1e-4 && e_sample < 1e-4, "{preset}: loss {e_loss:.2e}, sampled {e_sample:.2e}");
        // Not a degenerate function: the outputs vary.
        assert!(sampled.iter().any(|v| (v - sampled[0]).abs() > 1e-3), "{preset}: constant sampled actions");
    }
}
