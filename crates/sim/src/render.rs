//! The front-camera renderer: a pinhole camera over the road network and the vehicles, drawn
//! with tiny-skia (anti-aliased path fills) in painter's order: sky and ground, road surface,
//! kerbs and markings, night lighting, then vehicles far to near as shaded 3-D boxes.

use crate::road::{Road, RoadNetwork};
use crate::world::{EgoState, Vehicle};
use pidrive_core::geometry::{Pose2, Vec2};
use serde::{Deserialize, Serialize};
use tiny_skia::{
    Color, FillRule, GradientStop, LinearGradient, Paint, PathBuilder, Pixmap, Point, SpreadMode, Transform,
};

/// A pinhole camera rigidly mounted on the ego.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub hfov_deg: f64,
    /// Mount point: forward of the rear axle, and height above the ground.
    pub forward_m: f64,
    pub height_m: f64,
    /// Downward pitch of the optical axis.
    pub pitch_rad: f64,
}

impl Camera {
    pub fn new(width: u32, height: u32, hfov_deg: f64) -> Self {
        Self { width, height, hfov_deg, forward_m: 1.6, height_m: 1.45, pitch_rad: 0.1 }
    }

    /// Focal length in pixels (square pixels, principal point at the centre).
    pub fn focal_px(&self) -> f64 {
        (self.width as f64 / 2.0) / (self.hfov_deg.to_radians() / 2.0).tan()
    }

    /// OpenCV-style camera coordinates (x right, y down, z forward) of a world point.
    fn to_camera(&self, mount: Pose2, p: Vec2, z: f64) -> [f64; 3] {
        let rel = mount.inverse_transform_point(p);
        let (fwd, left, up) = (rel.x, rel.y, z - self.height_m);
        let (sp, cp) = self.pitch_rad.sin_cos();
        [-left, -(fwd * sp + up * cp), fwd * cp - up * sp]
    }

    fn project(&self, c: [f64; 3]) -> Point {
        let f = self.focal_px();
        Point::from_xy(
            (self.width as f64 / 2.0 + f * c[0] / c[2]) as f32,
            (self.height as f64 / 2.0 + f * c[1] / c[2]) as f32,
        )
    }

    /// Image row of the horizon.
    pub fn horizon_row(&self) -> f64 {
        self.height as f64 / 2.0 - self.focal_px() * self.pitch_rad.tan()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lighting {
    Day,
    Night,
}

/// An RGB8 image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn encode_png(&self) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().expect("png header");
            w.write_image_data(&self.data).expect("png data");
        }
        out
    }
}

/// Colours of a rendered scene (varied per clip by the scenario).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Palette {
    pub asphalt: [f32; 3],
    pub ground: [f32; 3],
    pub sky_top: [f32; 3],
    pub sky_horizon: [f32; 3],
}

impl Palette {
    pub fn for_lighting(lighting: Lighting, tint: f32) -> Self {
        match lighting {
            Lighting::Day => Self {
                asphalt: [0.36 + 0.05 * tint, 0.36 + 0.05 * tint, 0.38 + 0.04 * tint],
                ground: [0.33 + 0.08 * tint, 0.45 - 0.05 * tint, 0.24],
                sky_top: [0.35, 0.55, 0.85],
                sky_horizon: [0.75, 0.83, 0.92],
            },
            Lighting::Night => Self {
                asphalt: [0.16, 0.16, 0.18],
                ground: [0.06, 0.08, 0.06],
                sky_top: [0.01, 0.01, 0.04],
                sky_horizon: [0.05, 0.05, 0.1],
            },
        }
    }
}

const NEAR_M: f64 = 0.3;
const DRAW_RADIUS_M: f64 = 160.0;

fn color(c: [f32; 3]) -> Color {
    Color::from_rgba(c[0].clamp(0.0, 1.0), c[1].clamp(0.0, 1.0), c[2].clamp(0.0, 1.0), 1.0).unwrap()
}

fn paint(c: [f32; 3]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(color(c));
    p.anti_alias = true;
    p
}

struct Canvas<'a> {
    pixmap: Pixmap,
    camera: &'a Camera,
    mount: Pose2,
}

impl Canvas<'_> {
    /// Fills a planar 3-D polygon (world XY + height), clipped at the near plane.
    fn fill(&mut self, pts: &[(Vec2, f64)], c: [f32; 3]) {
        let cam: Vec<[f64; 3]> = pts.iter().map(|(p, z)| self.camera.to_camera(self.mount, *p, *z)).collect();
        let clipped = clip_near(&cam);
        if clipped.len() < 3 {
            return;
        }
        let mut pb = PathBuilder::new();
        let first = self.camera.project(clipped[0]);
        pb.move_to(first.x, first.y);
        for c3 in &clipped[1..] {
            let p = self.camera.project(*c3);
            pb.line_to(p.x, p.y);
        }
        pb.close();
        if let Some(path) = pb.finish() {
            self.pixmap.fill_path(&path, &paint(c), FillRule::Winding, Transform::identity(), None);
        }
    }

    fn ground(&mut self, pts: &[Vec2], c: [f32; 3]) {
        let p: Vec<(Vec2, f64)> = pts.iter().map(|p| (*p, 0.0)).collect();
        self.fill(&p, c);
    }
}

/// Sutherland–Hodgman against the plane z = NEAR_M (works for concave polygons too).
fn clip_near(poly: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(poly.len() + 2);
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let (ina, inb) = (a[2] >= NEAR_M, b[2] >= NEAR_M);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let t = (NEAR_M - a[2]) / (b[2] - a[2]);
            out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), NEAR_M]);
        }
    }
    out
}

/// A ribbon along the road centreline between arc lengths at lateral offsets `d0..d1`.
fn ribbon(road: &Road, s0: f64, s1: f64, d0: f64, d1: f64) -> Option<Vec<Vec2>> {
    let sub = road.centreline.sub_path(s0, s1)?;
    let mut pts = sub.offset(d0).points();
    let mut back = sub.offset(d1).points();
    back.reverse();
    pts.extend(back);
    Some(pts)
}

fn draw_road_markings(canvas: &mut Canvas, road: &Road, range: (f64, f64), night: bool) {
    let (s0, s1) = range;
    let white: [f32; 3] = if night { [0.75, 0.75, 0.7] } else { [0.92, 0.92, 0.9] };
    let yellow: [f32; 3] = if night { [0.7, 0.6, 0.2] } else { [0.9, 0.75, 0.2] };
    let kerb: [f32; 3] = if night { [0.3, 0.3, 0.3] } else { [0.7, 0.7, 0.68] };
    let w = road.lane_width_m;
    let line_w = 0.15;
    let (left, right) = road.edge_offsets_m();
    // Kerbs at the carriageway edges.
    for (a, b) in [(left - 0.3, left), (right, right + 0.3)] {
        if let Some(r) = ribbon(road, s0, s1, a, b) {
            canvas.ground(&r, kerb);
        }
    }
    // Solid edge lines at the outer lane boundaries.
    for d in [road.lanes_backward as f64 * w, -(road.lanes_forward as f64 * w)] {
        if let Some(r) = ribbon(road, s0, s1, d - line_w / 2.0, d + line_w / 2.0) {
            canvas.ground(&r, white);
        }
    }
    // Centre: double yellow where both directions exist.
    if road.lanes_backward > 0 && road.lanes_forward > 0 {
        for d in [-0.12, 0.12] {
            if let Some(r) = ribbon(road, s0, s1, d - 0.06, d + 0.06) {
                canvas.ground(&r, yellow);
            }
        }
    }
    // Dashed lane separators: 3 m dash, 6 m gap, phase-locked to the road's arc length.
    let mut separators = Vec::new();
    for k in 1..road.lanes_forward {
        separators.push(-(k as f64) * w);
    }
    for k in 1..road.lanes_backward {
        separators.push(k as f64 * w);
    }
    for d in separators {
        let mut s = (s0 / 9.0).floor() * 9.0;
        while s < s1 {
            if s + 3.0 > s0 {
                let pa = road.centreline.pose_at(s.max(s0));
                let pb = road.centreline.pose_at((s + 3.0).min(s1));
                let n = |p: Pose2, o: f64| p.position() + Vec2::from_angle(p.heading).perp().scale(o);
                let q = [
                    n(pa, d - line_w / 2.0),
                    n(pb, d - line_w / 2.0),
                    n(pb, d + line_w / 2.0),
                    n(pa, d + line_w / 2.0),
                ];
                canvas.ground(&q, white);
            }
            s += 9.0;
        }
    }
    // Stop lines across the lanes that enter a junction.
    let len = road.centreline.length_m();
    if road.junction_at_end
        && len <= s1 + 1.0
        && let Some(r) = ribbon(road, len - 2.0, len - 1.5, -(road.lanes_forward as f64 * w), 0.0)
    {
        canvas.ground(&r, white);
    }
    if road.junction_at_start
        && s0 <= 2.0
        && let Some(r) = ribbon(road, 1.5, 2.0, 0.0, road.lanes_backward as f64 * w)
    {
        canvas.ground(&r, white);
    }
}

fn draw_vehicle(canvas: &mut Canvas, v: &Vehicle, camera_pos: Vec2, night: bool) {
    let fp = v.footprint();
    let c = fp.corners(); // front-left, rear-left, rear-right, front-right
    let h = v.height_m;
    let dir = Vec2::from_angle(fp.heading);
    let body = if night { v.colour.map(|x| x * 0.22) } else { v.colour };
    // Sides: (corner a, corner b, outward normal, shade).
    let sides = [
        (c[3], c[0], dir, 0.85f32, "front"),
        (c[1], c[2], dir.scale(-1.0), 0.8, "rear"),
        (c[0], c[1], dir.perp(), 0.7, "left"),
        (c[2], c[3], dir.perp().scale(-1.0), 0.6, "right"),
    ];
    for (a, b, normal, shade, which) in sides {
        let mid = (a + b).scale(0.5);
        if normal.dot(camera_pos - mid) <= 0.0 {
            continue;
        }
        canvas.fill(&[(a, 0.25), (b, 0.25), (b, h), (a, h)], body.map(|x| x * shade));
        // Dark glass band in the upper part.
        let glass = if night { [0.02, 0.02, 0.03] } else { [0.12, 0.14, 0.18] };
        canvas.fill(&[(a, h * 0.62), (b, h * 0.62), (b, h * 0.9), (a, h * 0.9)], glass);
        // Lamps: two rectangles near the corners at 0.42–0.55 of the body height; lit brake
        // lights are brighter and larger, with a high-mounted third lamp, so that a braking car
        // still shows at a few pixels wide.
        let lerp = |t: f64| a + (b - a).scale(t);
        let braking = which == "rear" && v.brake_lights;
        let lamp = match (which, night) {
            _ if braking => Some([1.0, 0.12, 0.08]),
            ("rear", true) => Some([0.7, 0.06, 0.03]),
            ("rear", false) => Some([0.42, 0.04, 0.04]),
            ("front", true) => Some([1.0, 1.0, 0.85]),
            ("front", false) => Some([0.85, 0.85, 0.8]),
            _ => None,
        };
        if let Some(lc) = lamp {
            let (spans, z) = if braking {
                ([(0.03, 0.3), (0.7, 0.97)], (0.36, 0.6))
            } else {
                ([(0.05, 0.22), (0.78, 0.95)], (0.42, 0.55))
            };
            for (t0, t1) in spans {
                canvas.fill(&[(lerp(t0), h * z.0), (lerp(t1), h * z.0), (lerp(t1), h * z.1), (lerp(t0), h * z.1)], lc);
            }
            if braking {
                canvas.fill(
                    &[(lerp(0.3), h * 0.82), (lerp(0.7), h * 0.82), (lerp(0.7), h * 0.9), (lerp(0.3), h * 0.9)],
                    lc,
                );
            }
        }
    }
    // Wheels' shadow strip under the body.
    canvas.fill(&[(c[0], 0.0), (c[1], 0.0), (c[2], 0.0), (c[3], 0.0)], [0.05, 0.05, 0.05]);
    canvas.fill(&[(c[0], h), (c[1], h), (c[2], h), (c[3], h)], body.map(|x| x * 0.95));
}

/// A box-shaped prism standing on the ground: `centre`, half extents, height range, colour.
fn draw_prism(
    canvas: &mut Canvas,
    centre: Vec2,
    heading: f64,
    half: (f64, f64),
    z: (f64, f64),
    c: [f32; 3],
    cam_pos: Vec2,
) {
    let (fx, lx) = (Vec2::from_angle(heading).scale(half.0), Vec2::from_angle(heading).perp().scale(half.1));
    let k = [centre + fx + lx, centre - fx + lx, centre - fx - lx, centre + fx - lx];
    for i in 0..4 {
        let (a, b) = (k[i], k[(i + 1) % 4]);
        let normal = (b - a).perp().scale(-1.0);
        if normal.dot(cam_pos - (a + b).scale(0.5)) > 0.0 {
            let shade = 0.7 + 0.3 * (i % 2) as f32;
            canvas.fill(&[(a, z.0), (b, z.0), (b, z.1), (a, z.1)], c.map(|x| x * shade));
        }
    }
}

fn draw_pole(canvas: &mut Canvas, p: Vec2, heading: f64, cam_pos: Vec2, night: bool) {
    let grey = if night { [0.08, 0.08, 0.08] } else { [0.3, 0.3, 0.32] };
    draw_prism(canvas, p, heading, (0.1, 0.1), (0.0, 4.2), grey, cam_pos);
    draw_prism(canvas, p, heading, (0.25, 0.25), (3.2, 4.4), [0.05, 0.05, 0.05], cam_pos);
    let lamp = if night { [1.0, 0.2, 0.1] } else { [0.8, 0.15, 0.1] };
    draw_prism(canvas, p, heading, (0.27, 0.27), (3.95, 4.25), lamp, cam_pos);
}

/// Renders the front camera of the ego.
pub fn render(
    camera: &Camera,
    network: &RoadNetwork,
    vehicles: &[Vehicle],
    ego: &EgoState,
    lighting: Lighting,
    palette: &Palette,
) -> RgbImage {
    let night = lighting == Lighting::Night;
    let mount = ego.pose.compose(Pose2::new(camera.forward_m, 0.0, 0.0));
    let mut canvas =
        Canvas { pixmap: Pixmap::new(camera.width, camera.height).expect("image size > 0"), camera, mount };
    let (w, h) = (camera.width as f32, camera.height as f32);
    let horizon = camera.horizon_row() as f32;

    // Sky gradient and ground.
    let sky = LinearGradient::new(
        Point::from_xy(0.0, 0.0),
        Point::from_xy(0.0, horizon.max(1.0)),
        vec![GradientStop::new(0.0, color(palette.sky_top)), GradientStop::new(1.0, color(palette.sky_horizon))],
        SpreadMode::Pad,
        Transform::identity(),
    );
    let full = tiny_skia::Rect::from_xywh(0.0, 0.0, w, h).unwrap();
    let mut sky_paint = Paint::default();
    if let Some(s) = sky {
        sky_paint.shader = s;
    }
    canvas.pixmap.fill_rect(full, &sky_paint, Transform::identity(), None);
    if horizon < h
        && let Some(r) = tiny_skia::Rect::from_xywh(0.0, horizon.max(0.0), w, h - horizon.max(0.0))
    {
        canvas.pixmap.fill_rect(r, &paint(palette.ground), Transform::identity(), None);
    }

    let cam_pos = mount.position();
    // Road surfaces, then junction squares, then markings on top.
    let mut ranges = Vec::new();
    for road in &network.roads {
        let range = road.centreline.range_within(cam_pos, DRAW_RADIUS_M);
        if let Some((s0, s1)) = range
            && let Some(poly) = road.outline_between((s0 - 2.0).max(0.0), s1 + 2.0)
        {
            canvas.ground(&poly.points, palette.asphalt);
        }
        ranges.push(range);
    }
    for j in &network.junctions {
        if j.centre.position().dist(cam_pos) < DRAW_RADIUS_M + j.half_size_m * 2.0 {
            canvas.ground(&j.polygon().points, palette.asphalt.map(|x| x * 0.97));
        }
    }
    for (road, range) in network.roads.iter().zip(ranges) {
        if let Some(r) = range {
            draw_road_markings(&mut canvas, road, r, night);
        }
    }

    // Night: the headlights light the near road; the far ground fades to black.
    if night {
        let fade = LinearGradient::new(
            Point::from_xy(0.0, horizon),
            Point::from_xy(0.0, h),
            vec![
                GradientStop::new(0.0, Color::from_rgba(0.0, 0.0, 0.0, 0.9).unwrap()),
                GradientStop::new(1.0, Color::from_rgba(0.0, 0.0, 0.0, 0.05).unwrap()),
            ],
            SpreadMode::Pad,
            Transform::identity(),
        );
        if let (Some(shader), Some(r)) =
            (fade, tiny_skia::Rect::from_xywh(0.0, horizon.max(0.0), w, (h - horizon).max(1.0)))
        {
            let p = Paint { shader, ..Default::default() };
            canvas.pixmap.fill_rect(r, &p, Transform::identity(), None);
        }
    }

    // Traffic-light poles at the junction corners: the cue that tells a junction from a bend.
    let mut props: Vec<(Vec2, f64)> = Vec::new();
    for j in &network.junctions {
        let h = j.half_size_m + 1.2;
        for (x, y) in [(h, h), (-h, h), (-h, -h), (h, -h)] {
            props.push((j.centre.transform_point(Vec2::new(x, y)), j.centre.heading));
        }
    }
    props.sort_by(|a, b| b.0.dist(cam_pos).total_cmp(&a.0.dist(cam_pos)));
    for (p, heading) in props {
        if p.dist(cam_pos) < DRAW_RADIUS_M {
            draw_pole(&mut canvas, p, heading, cam_pos, night);
        }
    }

    // Vehicles far to near.
    let mut order: Vec<&Vehicle> =
        vehicles.iter().filter(|v| v.pose().position().dist(cam_pos) < DRAW_RADIUS_M).collect();
    order.sort_by(|a, b| b.pose().position().dist(cam_pos).total_cmp(&a.pose().position().dist(cam_pos)));
    for v in order {
        draw_vehicle(&mut canvas, v, cam_pos, night);
    }

    // Premultiplied RGBA → RGB (every pixel is opaque: the sky covers the frame).
    let data = canvas.pixmap.data().chunks_exact(4).flat_map(|px| [px[0], px[1], px[2]]).collect();
    RgbImage { width: camera.width, height: camera.height, data }
}
