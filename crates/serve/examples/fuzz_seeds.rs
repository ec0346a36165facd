//! Writes the request fuzz target's starting corpus: good requests (several image sizes, every
//! prompt form, with and without a noise seed) and every binary kind of `abuse`.
//! Usage: `cargo run -p pidrive-serve --example fuzz_seeds -- DIR`.

use pidrive_serve::abuse::{ABUSE_KINDS, abusive_message};
use pidrive_serve::client::{Message, observation};

fn main() -> std::io::Result<()> {
    let dir = std::path::PathBuf::from(std::env::args().nth(1).expect("usage: fuzz_seeds DIR"));
    std::fs::create_dir_all(&dir)?;
    let good = [
        (16, 16, "follow lane", Some(7)),
        (4, 6, "turn left", None),
        (24, 12, "change lane right", Some(0)),
        (1, 1, "drive", None),
    ];
    for (i, (h, w, prompt, seed)) in good.into_iter().enumerate() {
        let rgb = (0..h * w * 3).map(|p| (p * 37 % 256) as u8).collect();
        let bytes = observation(h, w, rgb, [8.0 + i as f32, 0.3, 0.01, -0.02], prompt, seed);
        std::fs::write(dir.join(format!("good-{i}.msgpack")), bytes)?;
    }
    for kind in ABUSE_KINDS {
        if let Message::Binary(b) = abusive_message(kind, 1) {
            // The million nils stay a seed, cut to 64 KiB (libFuzzer's inputs are small).
            std::fs::write(dir.join(format!("bad-{kind}.msgpack")), &b[..b.len().min(64 << 10)])?;
        }
    }
    Ok(())
}
