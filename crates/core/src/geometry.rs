//! Planar geometry: poses, polylines, polygons and oriented boxes.
//!
//! Frames: every sample lives in the ego frame at t0 (x forward, y left, heading counter-clockwise
//! from +x, metres and radians), the rear axle at the origin.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec2 {
    pub x: f64,
    pub y: f64,
}

impl Vec2 {
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
    pub fn from_angle(theta: f64) -> Self {
        Self::new(theta.cos(), theta.sin())
    }
    pub fn dot(self, o: Self) -> f64 {
        self.x * o.x + self.y * o.y
    }
    pub fn cross(self, o: Self) -> f64 {
        self.x * o.y - self.y * o.x
    }
    pub fn norm(self) -> f64 {
        self.x.hypot(self.y)
    }
    pub fn dist(self, o: Self) -> f64 {
        (self - o).norm()
    }
    pub fn scale(self, k: f64) -> Self {
        Self::new(self.x * k, self.y * k)
    }
    /// Rotated by +90° (the left normal of a direction).
    pub fn perp(self) -> Self {
        Self::new(-self.y, self.x)
    }
    pub fn rotate(self, theta: f64) -> Self {
        let (s, c) = theta.sin_cos();
        Self::new(c * self.x - s * self.y, s * self.x + c * self.y)
    }
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

impl std::ops::Add for Vec2 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}
impl std::ops::Sub for Vec2 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}

/// A planar pose: position and heading (yaw, radians).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

impl Pose2 {
    pub const fn new(x: f64, y: f64, heading: f64) -> Self {
        Self { x, y, heading }
    }
    pub fn position(self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.heading.is_finite()
    }
    /// `self ∘ local`: a pose given in this pose's frame, expressed in the parent frame.
    pub fn compose(self, local: Pose2) -> Pose2 {
        let p = self.position() + local.position().rotate(self.heading);
        Pose2::new(p.x, p.y, self.heading + local.heading)
    }
    /// `self⁻¹ ∘ world`: a parent-frame pose expressed in this pose's frame.
    pub fn relative(self, world: Pose2) -> Pose2 {
        let p = (world.position() - self.position()).rotate(-self.heading);
        Pose2::new(p.x, p.y, wrap_angle(world.heading - self.heading))
    }
    pub fn transform_point(self, local: Vec2) -> Vec2 {
        self.position() + local.rotate(self.heading)
    }
    pub fn inverse_transform_point(self, world: Vec2) -> Vec2 {
        (world - self.position()).rotate(-self.heading)
    }
}

/// Wraps an angle into [−π, π).
pub fn wrap_angle(theta: f64) -> f64 {
    (theta + PI).rem_euclid(2.0 * PI) - PI
}

/// Makes consecutive differences lie in (−π, π] (Alpamayo `unwrap_angle`).
pub fn unwrap_angles(theta: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(theta.len());
    if let Some(&first) = theta.first() {
        out.push(first);
        for w in theta.windows(2) {
            let last = *out.last().unwrap();
            out.push(last + wrap_angle(w[1] - w[0]));
        }
    }
    out
}

/// An open polyline with cumulative arc length.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Polyline {
    pub points: Vec<Vec2>,
}

/// A point's coordinates along a polyline (Frenet-like): arc length `s`, signed lateral offset `d`
/// (positive to the left), and the polyline's direction at the foot point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub s_m: f64,
    pub d_m: f64,
    pub heading: f64,
}

impl Polyline {
    pub fn new(points: Vec<Vec2>) -> Self {
        Self { points }
    }

    pub fn length_m(&self) -> f64 {
        self.points.windows(2).map(|w| w[0].dist(w[1])).sum()
    }

    /// Projects a point onto the polyline, extending the first and last segments as rays so a
    /// point beyond either end gets a negative `s` or an `s` beyond the length.
    ///
    /// Panics if the polyline has fewer than two points.
    pub fn project(&self, p: Vec2) -> Projection {
        assert!(self.points.len() >= 2, "a polyline needs two points to project onto");
        let last_seg = self.points.len() - 2;
        let mut best = (f64::INFINITY, Projection { s_m: 0.0, d_m: 0.0, heading: 0.0 });
        let mut s0 = 0.0;
        for (i, w) in self.points.windows(2).enumerate() {
            let (a, b) = (w[0], w[1]);
            let seg = b - a;
            let len = seg.norm();
            if len < 1e-12 {
                continue;
            }
            let dir = seg.scale(1.0 / len);
            let mut t = (p - a).dot(dir);
            let lo = if i == 0 { f64::NEG_INFINITY } else { 0.0 };
            let hi = if i == last_seg { f64::INFINITY } else { len };
            t = t.clamp(lo, hi);
            let foot = a + dir.scale(t);
            let dist = p.dist(foot);
            if dist < best.0 {
                let d = dir.cross(p - a);
                best = (dist, Projection { s_m: s0 + t, d_m: d, heading: dir.y.atan2(dir.x) });
            }
            s0 += len;
        }
        best.1
    }

    /// The point at arc length `s` (clamped to the polyline) and the direction there.
    pub fn point_at(&self, s_m: f64) -> (Vec2, f64) {
        let mut s0 = 0.0;
        let n = self.points.len();
        for (i, w) in self.points.windows(2).enumerate() {
            let len = w[0].dist(w[1]);
            if s0 + len >= s_m || i == n - 2 {
                let dir = if len > 1e-12 { (w[1] - w[0]).scale(1.0 / len) } else { Vec2::new(1.0, 0.0) };
                let t = (s_m - s0).clamp(0.0, len);
                return (w[0] + dir.scale(t), dir.y.atan2(dir.x));
            }
            s0 += len;
        }
        (self.points.first().copied().unwrap_or_default(), 0.0)
    }

    /// Unsigned distance from `p` to the polyline (segments only, no ray extension).
    pub fn distance_to(&self, p: Vec2) -> f64 {
        self.points.windows(2).map(|w| point_segment_distance(p, w[0], w[1])).fold(f64::INFINITY, f64::min)
    }
}

pub fn point_segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let len2 = ab.dot(ab);
    if len2 < 1e-24 {
        return p.dist(a);
    }
    let t = ((p - a).dot(ab) / len2).clamp(0.0, 1.0);
    p.dist(a + ab.scale(t))
}

/// A simple polygon (either winding); points inside by the even-odd rule.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Polygon {
    pub points: Vec<Vec2>,
}

impl Polygon {
    pub fn new(points: Vec<Vec2>) -> Self {
        Self { points }
    }

    pub fn contains(&self, p: Vec2) -> bool {
        let n = self.points.len();
        let mut inside = false;
        let mut j = n.wrapping_sub(1);
        for i in 0..n {
            let (a, b) = (self.points[i], self.points[j]);
            if (a.y > p.y) != (b.y > p.y) {
                let x_cross = (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x;
                if p.x < x_cross {
                    inside = !inside;
                }
            }
            j = i;
        }
        inside
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Vec2, Vec2) {
        let mut lo = Vec2::new(f64::INFINITY, f64::INFINITY);
        let mut hi = Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in &self.points {
            lo = Vec2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Vec2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        (lo, hi)
    }
}

/// A vehicle footprint: centre, heading, length (along heading) and width.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub centre: Vec2,
    pub heading: f64,
    pub length_m: f64,
    pub width_m: f64,
}

impl OrientedBox {
    /// Corners counter-clockwise from front-left.
    pub fn corners(&self) -> [Vec2; 4] {
        let f = Vec2::from_angle(self.heading).scale(self.length_m / 2.0);
        let l = Vec2::from_angle(self.heading).perp().scale(self.width_m / 2.0);
        let c = self.centre;
        [c + f + l, c - f + l, c - f - l, c + f - l]
    }

    /// Separating-axis test for two oriented rectangles.
    pub fn intersects(&self, other: &OrientedBox) -> bool {
        let reach = (self.length_m.hypot(self.width_m) + other.length_m.hypot(other.width_m)) / 2.0;
        if self.centre.dist(other.centre) > reach {
            return false;
        }
        let (ca, cb) = (self.corners(), other.corners());
        let axes = [
            Vec2::from_angle(self.heading),
            Vec2::from_angle(self.heading).perp(),
            Vec2::from_angle(other.heading),
            Vec2::from_angle(other.heading).perp(),
        ];
        for axis in axes {
            let (amin, amax) = project_extent(&ca, axis);
            let (bmin, bmax) = project_extent(&cb, axis);
            if amax < bmin || bmax < amin {
                return false;
            }
        }
        true
    }
}

fn project_extent(corners: &[Vec2; 4], axis: Vec2) -> (f64, f64) {
    corners.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), c| {
        let v = c.dot(axis);
        (lo.min(v), hi.max(v))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_and_relative_are_inverse() {
        let a = Pose2::new(3.0, -2.0, 0.7);
        let w = Pose2::new(-1.0, 5.0, -2.9);
        let back = a.compose(a.relative(w));
        assert!((back.x - w.x).abs() < 1e-12 && (back.y - w.y).abs() < 1e-12);
        assert!(wrap_angle(back.heading - w.heading).abs() < 1e-12);
    }

    #[test]
    fn unwrap_removes_jumps() {
        let u = unwrap_angles(&[3.0, -3.1, -2.9]);
        assert!(u.windows(2).all(|w| (w[1] - w[0]).abs() < PI));
        assert!(u[1] > 3.0);
    }

    #[test]
    fn projection_is_signed_and_extends_past_the_ends() {
        let line = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0), Vec2::new(10.0, 10.0)]);
        let p = line.project(Vec2::new(5.0, 1.0));
        assert!((p.s_m - 5.0).abs() < 1e-12 && (p.d_m - 1.0).abs() < 1e-12);
        let beyond = line.project(Vec2::new(10.0, 15.0));
        assert!((beyond.s_m - 25.0).abs() < 1e-12);
        let before = line.project(Vec2::new(-3.0, -2.0));
        assert!((before.s_m + 3.0).abs() < 1e-12 && (before.d_m + 2.0).abs() < 1e-12);
    }

    #[test]
    fn polygon_contains_even_odd() {
        let sq = Polygon::new(vec![Vec2::new(0.0, 0.0), Vec2::new(2.0, 0.0), Vec2::new(2.0, 2.0), Vec2::new(0.0, 2.0)]);
        assert!(sq.contains(Vec2::new(1.0, 1.0)));
        assert!(!sq.contains(Vec2::new(3.0, 1.0)));
    }

    #[test]
    fn boxes_intersect_only_when_overlapping() {
        let a = OrientedBox { centre: Vec2::new(0.0, 0.0), heading: 0.0, length_m: 4.0, width_m: 2.0 };
        let mut b = OrientedBox { centre: Vec2::new(3.9, 0.0), heading: 0.0, length_m: 4.0, width_m: 2.0 };
        assert!(a.intersects(&b));
        b.centre.x = 4.1;
        assert!(!a.intersects(&b));
        // Rotated 45°: the corner reaches further.
        b.heading = PI / 4.0;
        b.centre.x = 3.5;
        assert!(a.intersects(&b));
    }
}
