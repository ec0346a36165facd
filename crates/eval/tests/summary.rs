//! The report's aggregation against hand-computed values.

use pidrive_core::geometry::Pose2;
use pidrive_eval::{ClipResult, Report, markdown, summarise};

fn clip(id: &str, command: &str, meta: &str, ade: f64, jerk: Option<f64>) -> ClipResult {
    ClipResult {
        clip_id: id.into(),
        scenario: "x".into(),
        command: command.into(),
        is_night: false,
        ade,
        fde: 2.0 * ade,
        l2_1s: 0.1,
        l2_2s: 0.2,
        l2_3s: 0.3,
        jerk_rms_ratio: jerk,
        jerk_peak_ratio: jerk.map(|j| j * 2.0),
        dac: 1.0,
        ttc: 0.5,
        comfort: 1.0,
        progress: 0.75,
        cmd: 1.0,
        reward: 0.25,
        collision: id == "c",
        meta_action: meta.into(),
        trajectory: vec![Pose2::default()],
    }
}

#[test]
fn summary_by_hand() {
    let rows = vec![
        clip("a", "turn left", "turn left", 1.0, Some(0.5)),
        clip("b", "turn right", "follow lane", 2.0, None),
        clip("c", "follow lane", "follow lane", 6.0, Some(1.5)),
        clip("d", "turn right", "turn right", 3.0, Some(1.0)),
    ];
    let s = summarise(&rows, 40.0, None);
    assert_eq!((s.ade_mean, s.ade_median), (3.0, 2.5));
    assert_eq!((s.fde_mean, s.fde_median), (6.0, 5.0));
    // Jerk ratios over the three clips that have one: mean 1.0, median 1.0; peaks doubled.
    assert_eq!((s.jerk_rms_ratio_mean, s.jerk_rms_ratio_median, s.jerk_ratio_clips), (1.0, 1.0, 3));
    assert_eq!((s.jerk_peak_ratio_mean, s.jerk_peak_ratio_median), (2.0, 2.0));
    // Two of three turn clips turned the commanded way.
    assert_eq!(s.turn_clips, 3);
    assert!((s.turn_command_accuracy - 2.0 / 3.0).abs() < 1e-12);
    assert_eq!((s.collision_rate, s.infer_hz), (0.25, 25.0));
    let report = Report {
        n_clips: 4,
        seed: 0,
        split: "test".into(),
        samples: 1,
        noise_scale: 1.0,
        models: [("m".to_string(), s)].into(),
    };
    let md = markdown(&report, &["m".to_string()]);
    assert!(md.contains("| m | 3.00 | 2.50 | 6.00 | 5.00 | 0.10 | 0.20 | 0.30 |"), "{md}");
    assert!(md.contains("66.7%"));
}
