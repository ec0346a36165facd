//! Pictures: the clip preview (camera frame beside a top-down view). The font is DejaVu Sans,
//! embedded by the `dejavu` crate and registered once for plotters' `ab_glyph`.

use pidrive_core::geometry::{Pose2, Vec2};
use pidrive_core::sample::Sample;
use pidrive_core::scene::DrivableArea;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("no font: {0} (unset PIDRIVE_FONT to use the embedded DejaVu Sans)")]
    Font(String),
    #[error("decoding the camera frame: {0}")]
    Png(String),
    #[error("drawing {path}: {message}")]
    Draw { path: String, message: String },
    #[error("{path}: no data for {keys}")]
    NoData { path: String, keys: String },
}

/// Registers the sans-serif font once: DejaVu Sans, embedded in the binary by the `dejavu` crate
/// (no system font is read). `PIDRIVE_FONT` names a .ttf file to use instead.
pub fn ensure_font() -> Result<(), VizError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let (bytes, name): (&'static [u8], String) = match std::env::var("PIDRIVE_FONT") {
            Ok(path) => {
                let bytes = std::fs::read(&path).map_err(|e| format!("PIDRIVE_FONT={path}: {e}"))?;
                (Box::leak(bytes.into_boxed_slice()), path)
            }
            Err(_) => (dejavu::sans::regular(), "the embedded DejaVu Sans".to_string()),
        };
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{name} is not a usable font"))
    })
    .clone()
    .map_err(VizError::Font)
}

/// Decodes an RGB8 PNG into (width, height, pixels).
pub fn decode_png(bytes: &[u8]) -> Result<(u32, u32, Vec<u8>), VizError> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().map_err(|e| VizError::Png(e.to_string()))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| VizError::Png(e.to_string()))?;
    buf.truncate(info.buffer_size());
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        other => return Err(VizError::Png(format!("unsupported colour type {other:?}"))),
    };
    Ok((info.width, info.height, rgb))
}

/// Nearest-neighbour upscale to `size × size`.
fn upscale(w: u32, h: u32, rgb: &[u8], size: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity((size * size * 3) as usize);
    for y in 0..size {
        for x in 0..size {
            let (sx, sy) = ((x * w / size) as usize, (y * h / size) as usize);
            let i = (sy * w as usize + sx) * 3;
            out.extend_from_slice(&rgb[i..i + 3]);
        }
    }
    out
}

/// A square plot window around the finite points with `margin`, at least `min` (x0, x1, y0, y1).
fn square_extent(
    pts: &[(f64, f64)],
    margin: f64,
    min: (f64, f64, f64, f64),
) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let (mut x0, mut x1, mut y0, mut y1) = min;
    for (x, y) in pts.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
        x0 = x0.min(x - margin);
        x1 = x1.max(x + margin);
        y0 = y0.min(y - margin);
        y1 = y1.max(y + margin);
    }
    let span = (x1 - x0).max(y1 - y0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    (cx - span / 2.0..cx + span / 2.0, cy - span / 2.0..cy + span / 2.0)
}

/// Top-down coordinates: lateral to the right of the picture is −y; forward is up.
fn top_down(p: Vec2) -> (f64, f64) {
    (-p.y, p.x)
}

/// Draws a sample's camera frame beside a top-down view of its scene, history and future.
pub fn preview(sample: &Sample, out: &Path) -> Result<(), VizError> {
    ensure_font()?;
    let draw_err = |e: String| VizError::Draw { path: out.display().to_string(), message: e };
    let panel = 512u32;
    let root = BitMapBackend::new(out, (panel * 2, panel + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
    let title = format!(
        "{}  ·  command: {}  ·  {}  ·  {}  ·  v0 {:.1} m/s",
        sample.clip_id,
        sample.command,
        sample.scenario,
        if sample.is_night { "night" } else { "day" },
        sample.v0_mps
    );
    root.draw(&Text::new(title, (10, 10), ("sans-serif", 20).into_font())).map_err(|e| draw_err(e.to_string()))?;
    let (left, right) = root.margin(40, 0, 0, 0).split_horizontally(panel);

    let (w, h, rgb) = decode_png(&sample.image_png)?;
    let big = upscale(w, h, &rgb, panel);
    let element: BitMapElement<_> = BitMapElement::with_owned_buffer((0, 0), (panel, panel), big)
        .ok_or_else(|| draw_err("camera buffer size".into()))?;
    left.draw(&element).map_err(|e| draw_err(e.to_string()))?;

    // Extent: the future and history, with margins.
    let pts: Vec<(f64, f64)> = sample.history.iter().chain(&sample.future).map(|p| top_down(p.position())).collect();
    let (xr, yr) = square_extent(&pts, 15.0, (-20.0, 20.0, -25.0, 30.0));
    let xr_span = xr.end - xr.start;
    let mut chart = ChartBuilder::on(&right)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(xr, yr)
        .map_err(|e| draw_err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("← left   lateral (m)   right →")
        .y_desc("forward (m)")
        .light_line_style(WHITE)
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;

    let road = RGBColor(200, 200, 200);
    match &sample.scene.drivable_area {
        DrivableArea::Polygons { polygons } => {
            for poly in polygons {
                let p: Vec<(f64, f64)> = poly.points.iter().map(|v| top_down(*v)).collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(p, road.filled())))
                    .map_err(|e| draw_err(e.to_string()))?;
            }
        }
        DrivableArea::Corridor { centreline, half_width_m, .. } => {
            let p: Vec<(f64, f64)> = centreline.points.iter().map(|v| top_down(*v)).collect();
            let stroke = ((*half_width_m * 2.0) * panel as f64 / xr_span) as u32;
            chart
                .draw_series(std::iter::once(PathElement::new(p, road.stroke_width(stroke.max(1)))))
                .map_err(|e| draw_err(e.to_string()))?;
        }
    }
    if let Some(lane) = &sample.scene.lane_reference {
        let p: Vec<(f64, f64)> = lane.points.iter().map(|v| top_down(*v)).collect();
        chart
            .draw_series(std::iter::once(PathElement::new(p, RGBColor(150, 150, 150).stroke_width(1))))
            .map_err(|e| draw_err(e.to_string()))?
            .label("lane reference");
    }
    let route: Vec<(f64, f64)> = sample.scene.route.points.iter().map(|v| top_down(*v)).collect();
    chart
        .draw_series(std::iter::once(PathElement::new(route, RGBColor(120, 120, 220).stroke_width(2))))
        .map_err(|e| draw_err(e.to_string()))?
        .label("route")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(120, 120, 220)));
    let footprint = |pose: Pose2, l: f64, w: f64| -> Vec<(f64, f64)> {
        let b = pidrive_core::geometry::OrientedBox {
            centre: pose.position(),
            heading: pose.heading,
            length_m: l,
            width_m: w,
        };
        b.corners().iter().map(|c| top_down(*c)).collect()
    };
    for agent in &sample.scene.agents {
        let trail: Vec<(f64, f64)> = agent.poses.iter().map(|p| top_down(p.position())).collect();
        chart
            .draw_series(std::iter::once(PathElement::new(trail, RGBColor(230, 150, 120).stroke_width(1))))
            .map_err(|e| draw_err(e.to_string()))?;
        chart
            .draw_series(std::iter::once(Polygon::new(
                footprint(agent.poses[0], agent.length_m, agent.width_m),
                RGBColor(220, 80, 60).filled(),
            )))
            .map_err(|e| draw_err(e.to_string()))?;
    }
    let ego = sample.scene.ego.footprint(Pose2::default());
    let ego_box: Vec<(f64, f64)> = ego.corners().iter().map(|c| top_down(*c)).collect();
    chart
        .draw_series(std::iter::once(Polygon::new(ego_box, RGBColor(40, 40, 40).filled())))
        .map_err(|e| draw_err(e.to_string()))?;
    let history: Vec<(f64, f64)> = sample.history.iter().map(|p| top_down(p.position())).collect();
    chart
        .draw_series(std::iter::once(PathElement::new(history, BLUE.stroke_width(3))))
        .map_err(|e| draw_err(e.to_string()))?
        .label("history 1.6 s")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    let mut future: Vec<(f64, f64)> = vec![(0.0, 0.0)];
    future.extend(sample.future.iter().map(|p| top_down(p.position())));
    chart
        .draw_series(std::iter::once(PathElement::new(future, GREEN.stroke_width(3))))
        .map_err(|e| draw_err(e.to_string()))?
        .label("future 6.4 s")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;
    root.present().map_err(|e| draw_err(e.to_string()))?;
    Ok(())
}

/// Figure 1: train and eval flow loss over steps from a run's `metrics.jsonl`, linear and log
/// scale (`loss_linear.png`, `loss_log.png` in `out`).
pub fn plot_losses(metrics: &Path, out: &Path) -> Result<Vec<std::path::PathBuf>, VizError> {
    ensure_font()?;
    let err = |m: String| VizError::Draw { path: metrics.display().to_string(), message: m };
    let text = std::fs::read_to_string(metrics).map_err(|e| err(e.to_string()))?;
    let (mut train, mut eval) = (Vec::new(), Vec::new());
    for line in text.lines() {
        let Some((step, key, value)) = parse_metric(line) else { continue };
        match key {
            "train/loss" => train.push((step, value)),
            "eval/loss" => eval.push((step, value)),
            _ => {}
        }
    }
    if train.is_empty() {
        return Err(err("no train/loss entries".into()));
    }
    // A moving average keeps the train curve readable; the raw points are drawn faintly.
    let window = (train.len() / 50).max(1);
    let smooth: Vec<(f64, f64)> = train
        .iter()
        .enumerate()
        .map(|(i, (s, _))| {
            let lo = i.saturating_sub(window - 1);
            (*s, train[lo..=i].iter().map(|p| p.1).sum::<f64>() / (i - lo + 1) as f64)
        })
        .collect();
    let max_step = train.iter().chain(&eval).map(|p| p.0).fold(1.0, f64::max);
    let mut written = Vec::new();
    for log in [false, true] {
        let path = out.join(if log { "loss_log.png" } else { "loss_linear.png" });
        let shown = path.display().to_string();
        let draw_err = |e: String| VizError::Draw { path: shown.clone(), message: e };
        let root = BitMapBackend::new(&path, (900, 540)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
        let values = train.iter().chain(&eval).map(|p| p.1).filter(|v| v.is_finite() && *v > 0.0);
        let (lo, hi) = values.fold((f64::INFINITY, 0f64), |(a, b), v| (a.min(v), b.max(v)));
        let title = format!("BC flow-matching loss ({})", if log { "log scale" } else { "linear scale" });
        let mut builder = ChartBuilder::on(&root);
        builder.caption(title, ("sans-serif", 22)).margin(12).x_label_area_size(40).y_label_area_size(60);
        macro_rules! series {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .x_desc("step")
                    .y_desc("loss")
                    .y_label_formatter(&|v| format!("{v:.3}"))
                    .draw()
                    .map_err(|e| draw_err(e.to_string()))?;
                chart
                    .draw_series(train.iter().map(|p| Circle::new(*p, 1, RGBColor(120, 160, 230).filled())))
                    .map_err(|e| draw_err(e.to_string()))?;
                chart
                    .draw_series(LineSeries::new(smooth.clone(), BLUE.stroke_width(2)))
                    .map_err(|e| draw_err(e.to_string()))?
                    .label("train")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
                chart
                    .draw_series(LineSeries::new(eval.clone(), RED.stroke_width(2)))
                    .map_err(|e| draw_err(e.to_string()))?
                    .label("eval")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
                chart
                    .draw_series(eval.iter().map(|p| Circle::new(*p, 3, RED.filled())))
                    .map_err(|e| draw_err(e.to_string()))?;
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .draw()
                    .map_err(|e| draw_err(e.to_string()))?;
            }};
        }
        if log {
            series!(
                builder
                    .build_cartesian_2d(0f64..max_step, (lo * 0.9..hi * 1.1).log_scale())
                    .map_err(|e| draw_err(e.to_string()))?
            );
        } else {
            series!(builder.build_cartesian_2d(0f64..max_step, 0f64..hi * 1.05).map_err(|e| draw_err(e.to_string()))?);
        }
        root.present().map_err(|e| draw_err(e.to_string()))?;
        drop(root);
        written.push(path.clone());
    }
    Ok(written)
}

/// `(step, key, value)` of a metrics line with one numeric metric besides `step` that we plot.
fn parse_metric(line: &str) -> Option<(f64, &'static str, f64)> {
    for key in ["eval/loss", "train/loss"] {
        if let Some(pos) = line.find(&format!("\"{key}\":")) {
            let rest = &line[pos + key.len() + 3..];
            let end = rest.find([',', '}']).unwrap_or(rest.len());
            let value: f64 = rest[..end].trim().parse().ok()?;
            let spos = line.find("\"step\":")?;
            let srest = &line[spos + 7..];
            let send = srest.find([',', '}']).unwrap_or(srest.len());
            let step: f64 = srest[..send].trim().parse().ok()?;
            return Some((step, key, value));
        }
    }
    None
}

/// Figure 2: top-down predicted paths against the ground truth on one clip, one line per model,
/// per-clip ADE in the legend.
pub fn plot_paths(
    sample: &Sample,
    title: &str,
    preds: &[(String, Vec<Pose2>, f64)],
    out: &Path,
) -> Result<(), VizError> {
    ensure_font()?;
    let shown = out.display().to_string();
    let draw_err = |e: String| VizError::Draw { path: shown.clone(), message: e };
    let root = BitMapBackend::new(out, (720, 720)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
    let mut pts: Vec<(f64, f64)> = sample.future.iter().map(|p| top_down(p.position())).collect();
    for (_, t, _) in preds {
        pts.extend(t.iter().map(|p| top_down(p.position())));
    }
    let (xr, yr) = square_extent(&pts, 8.0, (-10.0, 10.0, -10.0, 20.0));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(xr, yr)
        .map_err(|e| draw_err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("lateral (m, right →)")
        .y_desc("forward (m)")
        .light_line_style(WHITE)
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;
    if let DrivableArea::Polygons { polygons } = &sample.scene.drivable_area {
        for poly in polygons {
            let p: Vec<(f64, f64)> = poly.points.iter().map(|v| top_down(*v)).collect();
            chart
                .draw_series(std::iter::once(Polygon::new(p, RGBColor(215, 215, 215).filled())))
                .map_err(|e| draw_err(e.to_string()))?;
        }
    }
    let mut gt = vec![(0.0, 0.0)];
    gt.extend(sample.future.iter().map(|p| top_down(p.position())));
    chart
        .draw_series(std::iter::once(PathElement::new(gt, BLACK.stroke_width(4))))
        .map_err(|e| draw_err(e.to_string()))?
        .label("GT")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(3)));
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
    ];
    for (i, (name, traj, ade)) in preds.iter().enumerate() {
        let c = palette[i % palette.len()];
        let mut line = vec![(0.0, 0.0)];
        line.extend(traj.iter().map(|p| top_down(p.position())));
        chart
            .draw_series(std::iter::once(PathElement::new(line, c.stroke_width(2))))
            .map_err(|e| draw_err(e.to_string()))?
            .label(format!("{name} (ADE {ade:.2} m)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;
    root.present().map_err(|e| draw_err(e.to_string()))?;
    Ok(())
}

/// Metric keys as trainers write them, beside the bare names older runs' `metrics.jsonl` used:
/// a figure asked for the new key reads the old one where the new one is absent.
pub const LEGACY_METRIC_KEYS: [(&str, &str); 9] = [
    ("train/lr", "lr"),
    ("train/grad_norm", "grad_norm"),
    ("train/samples_per_s", "samples_per_s"),
    ("train/loss", "loss"),
    ("train/rollout_scenes_per_s", "rollout_scenes_per_s"),
    ("train/update_scenes_per_s", "update_scenes_per_s"),
    ("grpo/kl", "kl"),
    ("grpo/clip_frac", "clip_frac"),
    ("grpo/max_abs_log_ratio", "max_abs_log_ratio"),
];

/// The value of `key` (or of its legacy name) in a metrics JSON line, and the line's step.
fn metric_value(line: &str, key: &str) -> Option<(f64, f64)> {
    let legacy = LEGACY_METRIC_KEYS.iter().find(|(new, _)| *new == key).map(|(_, old)| *old);
    metric_value_exact(line, key).or_else(|| legacy.and_then(|old| metric_value_exact(line, old)))
}

fn metric_value_exact(line: &str, key: &str) -> Option<(f64, f64)> {
    let field = |name: &str| -> Option<f64> {
        let pos = line.find(&format!("\"{name}\":"))?;
        let rest = &line[pos + name.len() + 3..];
        let end = rest.find([',', '}']).unwrap_or(rest.len());
        rest[..end].trim().parse().ok()
    };
    Some((field("step")?, field(key)?))
}

/// One small panel per metric key over steps, from a run's `metrics.jsonl` (GRPO's reward terms,
/// KL and clip fraction; DPO's surrogate losses). Keys with no finite entries are left out; at
/// least one must have data.
pub fn plot_series(metrics: &Path, out: &Path, title: &str, keys: &[&str]) -> Result<std::path::PathBuf, VizError> {
    let text = std::fs::read_to_string(metrics).map_err(|e| VizError::Draw {
        path: out.display().to_string(),
        message: format!("{}: {e}", metrics.display()),
    })?;
    let series: Vec<(String, Vec<(f64, f64)>)> = keys
        .iter()
        .map(|k| {
            (
                k.to_string(),
                text.lines().filter_map(|l| metric_value(l, k)).filter(|p| p.1.is_finite()).collect::<Vec<_>>(),
            )
        })
        .filter(|(_, pts)| !pts.is_empty())
        .collect();
    if series.is_empty() {
        return Err(VizError::NoData { path: metrics.display().to_string(), keys: keys.join(", ") });
    }
    plot_points(out, title, &series)
}

/// One small panel per named series of (step, value) points.
pub fn plot_points(
    out: &Path,
    title: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<std::path::PathBuf, VizError> {
    ensure_font()?;
    let shown = out.display().to_string();
    let err = |m: String| VizError::Draw { path: shown.clone(), message: m };
    let series: Vec<&(String, Vec<(f64, f64)>)> = series.iter().filter(|(_, p)| !p.is_empty()).collect();
    if series.is_empty() {
        return Err(VizError::NoData { path: shown.clone(), keys: title.into() });
    }
    let cols = if series.len() > 2 { 2 } else { series.len() };
    let rows = series.len().div_ceil(cols);
    let root = BitMapBackend::new(out, (520 * cols as u32, 60 + 260 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| err(e.to_string()))?;
    let palette = [BLUE, RED, RGBColor(0, 140, 70), RGBColor(200, 120, 0), MAGENTA, CYAN, BLACK];
    for (i, (panel, (key, pts))) in root.split_evenly((rows, cols)).iter().zip(&series).enumerate() {
        let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (y0, y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let pad = ((y1 - y0) * 0.08).max(1e-6 * y1.abs().max(1.0));
        let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
        let mut chart = ChartBuilder::on(panel)
            .caption(key.as_str(), ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_label_formatter(&|v| format!("{v:.3}"))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        let colour = palette[i % palette.len()];
        chart.draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2))).map_err(|e| err(e.to_string()))?;
        if pts.len() < 60 {
            chart
                .draw_series(pts.iter().map(|p| Circle::new(*p, 2, colour.filled())))
                .map_err(|e| err(e.to_string()))?;
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(out.to_path_buf())
}

/// Image coordinates (scaled to a `panel`-pixel square) of a ground point in the t0 ego frame,
/// through the sample's pinhole camera; `None` behind or too near the camera.
fn project_ground(cam: &pidrive_core::sample::CameraInfo, p: Vec2, panel: u32) -> Option<(i32, i32)> {
    let (fwd, left, up) = (p.x - cam.forward_m, p.y, -cam.height_m);
    let (sp, cp) = cam.pitch_rad.sin_cos();
    let c = [-left, -(fwd * sp + up * cp), fwd * cp - up * sp];
    if c[2] < 0.5 {
        return None;
    }
    let u = cam.cx_px + cam.fx_px * c[0] / c[2];
    let v = cam.cy_px + cam.fy_px * c[1] / c[2];
    let (sx, sy) = (panel as f64 / cam.width as f64, panel as f64 / cam.height as f64);
    let (x, y) = (u * sx, v * sy);
    (x.abs() < 4.0 * panel as f64 && y.abs() < 4.0 * panel as f64).then_some((x as i32, y as i32))
}

/// Colours of candidates 1, 2, … in judge renders.
pub const CANDIDATE_COLOURS: [RGBColor; 8] = [
    RGBColor(230, 25, 75),
    RGBColor(60, 180, 75),
    RGBColor(0, 130, 200),
    RGBColor(245, 130, 48),
    RGBColor(145, 30, 180),
    RGBColor(70, 240, 240),
    RGBColor(240, 50, 230),
    RGBColor(128, 128, 0),
];

/// What a preference judge sees: the camera frame with the candidate paths projected onto the
/// road (left) beside a top-down view of the scene with the same paths (right), numbered 1…n in
/// matching colours. No ground truth is drawn.
pub fn render_candidates(sample: &Sample, candidates: &[Vec<Pose2>], out: &Path) -> Result<(), VizError> {
    ensure_font()?;
    let draw_err = |e: String| VizError::Draw { path: out.display().to_string(), message: e };
    let panel = 384u32;
    let root = BitMapBackend::new(out, (panel * 2, panel + 30)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
    let title =
        format!("command: {}  ·  v0 {:.1} m/s  ·  {} candidates", sample.command, sample.v0_mps, candidates.len());
    root.draw(&Text::new(title, (8, 6), ("sans-serif", 18).into_font())).map_err(|e| draw_err(e.to_string()))?;
    let (left, right) = root.margin(30, 0, 0, 0).split_horizontally(panel);
    let (w, h, rgb) = decode_png(&sample.image_png)?;
    let big = upscale(w, h, &rgb, panel);
    let element: BitMapElement<_> = BitMapElement::with_owned_buffer((0, 0), (panel, panel), big)
        .ok_or_else(|| draw_err("camera buffer size".into()))?;
    left.draw(&element).map_err(|e| draw_err(e.to_string()))?;
    for (i, traj) in candidates.iter().enumerate() {
        let colour = CANDIDATE_COLOURS[i % CANDIDATE_COLOURS.len()];
        let pts: Vec<(i32, i32)> =
            traj.iter().filter_map(|p| project_ground(&sample.camera, p.position(), panel)).collect();
        left.draw(&PathElement::new(pts.clone(), colour.stroke_width(2))).map_err(|e| draw_err(e.to_string()))?;
        if let Some(&(x, y)) = pts.last() {
            let label = format!("{}", i + 1);
            left.draw(&Text::new(
                label,
                (x.clamp(0, panel as i32 - 12), y.clamp(0, panel as i32 - 16)),
                ("sans-serif", 16).into_font().color(&colour),
            ))
            .map_err(|e| draw_err(e.to_string()))?;
        }
    }

    let pts: Vec<(f64, f64)> = candidates.iter().flatten().map(|p| top_down(p.position())).collect();
    let (xr, yr) = square_extent(&pts, 10.0, (-20.0, 20.0, -10.0, 40.0));
    let mut chart = ChartBuilder::on(&right)
        .margin(8)
        .x_label_area_size(24)
        .y_label_area_size(34)
        .build_cartesian_2d(xr, yr)
        .map_err(|e| draw_err(e.to_string()))?;
    chart.configure_mesh().light_line_style(WHITE).draw().map_err(|e| draw_err(e.to_string()))?;
    if let DrivableArea::Polygons { polygons } = &sample.scene.drivable_area {
        for poly in polygons {
            let p: Vec<(f64, f64)> = poly.points.iter().map(|v| top_down(*v)).collect();
            chart
                .draw_series(std::iter::once(Polygon::new(p, RGBColor(205, 205, 205).filled())))
                .map_err(|e| draw_err(e.to_string()))?;
        }
    }
    for agent in &sample.scene.agents {
        let b = pidrive_core::geometry::OrientedBox {
            centre: agent.poses[0].position(),
            heading: agent.poses[0].heading,
            length_m: agent.length_m,
            width_m: agent.width_m,
        };
        let corners: Vec<(f64, f64)> = b.corners().iter().map(|c| top_down(*c)).collect();
        chart
            .draw_series(std::iter::once(Polygon::new(corners, RGBColor(90, 90, 90).filled())))
            .map_err(|e| draw_err(e.to_string()))?;
    }
    for (i, traj) in candidates.iter().enumerate() {
        let colour = CANDIDATE_COLOURS[i % CANDIDATE_COLOURS.len()];
        let mut p: Vec<(f64, f64)> = vec![(0.0, 0.0)];
        p.extend(traj.iter().map(|q| top_down(q.position())));
        let end = *p.last().expect("non-empty");
        chart
            .draw_series(std::iter::once(PathElement::new(p, colour.stroke_width(2))))
            .map_err(|e| draw_err(e.to_string()))?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("{}", i + 1),
                end,
                ("sans-serif", 16).into_font().color(&colour),
            )))
            .map_err(|e| draw_err(e.to_string()))?;
    }
    root.present().map_err(|e| draw_err(e.to_string()))?;
    Ok(())
}

/// One frame of a closed-loop animation.
pub struct AnimFrame {
    /// The front camera, RGB8.
    pub camera: (u32, u32, Vec<u8>),
    pub ego: pidrive_core::geometry::OrientedBox,
    pub vehicles: Vec<pidrive_core::geometry::OrientedBox>,
    /// The current plan, world frame.
    pub plan: Vec<Vec2>,
    pub title: String,
}

/// An animated GIF: the camera beside a top-down view (world frame, 70 m around the ego) of the
/// roads, traffic, the ego and its current plan.
pub fn animate(
    frames: &[AnimFrame],
    roads: &[pidrive_core::geometry::Polygon],
    out: &Path,
    delay_ms: u32,
) -> Result<(), VizError> {
    ensure_font()?;
    let draw_err = |e: String| VizError::Draw { path: out.display().to_string(), message: e };
    if frames.is_empty() {
        return Err(VizError::NoData { path: out.display().to_string(), keys: "frames".into() });
    }
    let panel = 320u32;
    let root = BitMapBackend::gif(out, (panel * 2, panel + 28), delay_ms)
        .map_err(|e| draw_err(e.to_string()))?
        .into_drawing_area();
    for f in frames {
        root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
        root.draw(&Text::new(f.title.clone(), (8, 5), ("sans-serif", 16).into_font()))
            .map_err(|e| draw_err(e.to_string()))?;
        let (left, right) = root.margin(28, 0, 0, 0).split_horizontally(panel);
        let (w, h, rgb) = &f.camera;
        let big = upscale(*w, *h, rgb, panel);
        let element: BitMapElement<_> = BitMapElement::with_owned_buffer((0, 0), (panel, panel), big)
            .ok_or_else(|| draw_err("camera buffer size".into()))?;
        left.draw(&element).map_err(|e| draw_err(e.to_string()))?;
        // Top-down, heading up: coordinates relative to the ego, rotated so it drives up.
        let origin = Pose2::new(f.ego.centre.x, f.ego.centre.y, f.ego.heading);
        let local = |p: Vec2| top_down(origin.inverse_transform_point(p));
        let mut chart = ChartBuilder::on(&right)
            .margin(6)
            .build_cartesian_2d(-35.0..35.0, -20.0..50.0)
            .map_err(|e| draw_err(e.to_string()))?;
        for poly in roads {
            if poly.points.iter().all(|p| p.dist(f.ego.centre) > 120.0) {
                continue;
            }
            let p: Vec<(f64, f64)> = poly.points.iter().map(|v| local(*v)).collect();
            chart
                .draw_series(std::iter::once(Polygon::new(p, RGBColor(205, 205, 205).filled())))
                .map_err(|e| draw_err(e.to_string()))?;
        }
        for v in &f.vehicles {
            let p: Vec<(f64, f64)> = v.corners().iter().map(|c| local(*c)).collect();
            chart
                .draw_series(std::iter::once(Polygon::new(p, RGBColor(200, 70, 50).filled())))
                .map_err(|e| draw_err(e.to_string()))?;
        }
        let plan: Vec<(f64, f64)> = f.plan.iter().map(|p| local(*p)).collect();
        chart
            .draw_series(std::iter::once(PathElement::new(plan, BLUE.stroke_width(2))))
            .map_err(|e| draw_err(e.to_string()))?;
        let ego: Vec<(f64, f64)> = f.ego.corners().iter().map(|c| local(*c)).collect();
        chart
            .draw_series(std::iter::once(Polygon::new(ego, RGBColor(30, 30, 30).filled())))
            .map_err(|e| draw_err(e.to_string()))?;
        root.present().map_err(|e| draw_err(e.to_string()))?;
    }
    Ok(())
}
