//! Synthesises a few clips and writes their camera frames: `cargo run --release -p pidrive-sim --example peek -- OUT_DIR N`.
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = std::path::PathBuf::from(args.get(1).cloned().unwrap_or_else(|| "/tmp/peek".into()));
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(12);
    std::fs::create_dir_all(&out).unwrap();
    let cfg = pidrive_sim::SynthConfig::default();
    let t = std::time::Instant::now();
    for i in 0..n {
        let (s, st) = pidrive_sim::synthesize(i, &format!("c{i}"), "train", &cfg).unwrap();
        std::fs::write(
            out.join(format!("{i:03}-{}-{}.png", st.scenario, s.command.as_str().replace(' ', "_"))),
            &s.image_png,
        )
        .unwrap();
        println!(
            "{i}: {} {} night={} attempts={} coll={} off={} fit_ade={:.4} v0={:.1} end=({:.1},{:.1}) agents={}",
            st.scenario,
            st.command,
            st.is_night,
            st.attempts,
            st.rejected_collision,
            st.rejected_off_road,
            st.fit_ade_m,
            s.v0_mps,
            s.future[63].x,
            s.future[63].y,
            s.scene.agents.len()
        );
    }
    println!("{:.1} ms/clip", t.elapsed().as_secs_f64() * 1000.0 / n as f64);
}
