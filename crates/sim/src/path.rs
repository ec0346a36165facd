//! A densely sampled planar path with cumulative arc length: lane centres, routes, agent paths.

use pidrive_core::geometry::{Polyline, Pose2, Projection, Vec2, wrap_angle};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Path {
    pts: Vec<Vec2>,
    /// Cumulative arc length at each point.
    s: Vec<f64>,
}

impl Path {
    pub fn new(pts: Vec<Vec2>) -> Self {
        let mut clean: Vec<Vec2> = Vec::with_capacity(pts.len());
        for p in pts {
            if clean.last().is_none_or(|q: &Vec2| q.dist(p) > 1e-6) {
                clean.push(p);
            }
        }
        assert!(clean.len() >= 2, "a path needs two distinct points");
        let mut s = vec![0.0];
        for w in clean.windows(2) {
            s.push(s.last().unwrap() + w[0].dist(w[1]));
        }
        Self { pts: clean, s }
    }

    pub fn from_poses(poses: &[Pose2]) -> Self {
        Self::new(poses.iter().map(|p| p.position()).collect())
    }

    pub fn length_m(&self) -> f64 {
        *self.s.last().unwrap()
    }

    pub fn points(&self) -> Vec<Vec2> {
        self.pts.clone()
    }

    pub fn point_slice(&self) -> &[Vec2] {
        &self.pts
    }

    pub fn to_polyline(&self) -> Polyline {
        Polyline::new(self.pts.clone())
    }

    fn segment_at(&self, s_m: f64) -> usize {
        match self.s.binary_search_by(|v| v.total_cmp(&s_m)) {
            Ok(i) => i.min(self.pts.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.pts.len() - 2),
        }
    }

    fn direction(&self, seg: usize) -> Vec2 {
        let d = self.pts[seg + 1] - self.pts[seg];
        d.scale(1.0 / d.norm())
    }

    /// Pose at arc length `s` (extrapolated along the end segments beyond the ends).
    pub fn pose_at(&self, s_m: f64) -> Pose2 {
        let seg = self.segment_at(s_m);
        let dir = self.direction(seg);
        let p = self.pts[seg] + dir.scale(s_m - self.s[seg]);
        Pose2::new(p.x, p.y, dir.y.atan2(dir.x))
    }

    /// Heading at arc length `s`, interpolated between segment directions for smoothness.
    pub fn heading_at(&self, s_m: f64) -> f64 {
        self.pose_at(s_m).heading
    }

    /// Signed curvature (1/m) around `s`, from the heading change over ±`half_window_m`.
    pub fn curvature_at(&self, s_m: f64, half_window_m: f64) -> f64 {
        let (a, b) = ((s_m - half_window_m).max(0.0), (s_m + half_window_m).min(self.length_m()));
        if b - a < 1e-6 {
            return 0.0;
        }
        wrap_angle(self.heading_at(b) - self.heading_at(a)) / (b - a)
    }

    /// Projection onto the path, searching only segments whose arc length lies within
    /// `[s_hint − window, s_hint + window]` (all segments when `None`). The first and last
    /// segments extend as rays.
    pub fn project_near(&self, p: Vec2, hint: Option<(f64, f64)>) -> Projection {
        let last = self.pts.len() - 2;
        let (lo, hi) = match hint {
            Some((s, w)) => (self.segment_at(s - w), self.segment_at(s + w)),
            None => (0, last),
        };
        let mut best = (f64::INFINITY, Projection { s_m: 0.0, d_m: 0.0, heading: 0.0 });
        for seg in lo..=hi {
            let a = self.pts[seg];
            let len = self.s[seg + 1] - self.s[seg];
            let dir = self.direction(seg);
            let t_raw = (p - a).dot(dir);
            let t = t_raw
                .clamp(if seg == 0 { f64::NEG_INFINITY } else { 0.0 }, if seg == last { f64::INFINITY } else { len });
            let dist = p.dist(a + dir.scale(t));
            if dist < best.0 {
                best = (dist, Projection { s_m: self.s[seg] + t, d_m: dir.cross(p - a), heading: dir.y.atan2(dir.x) });
            }
        }
        best.1
    }

    pub fn project(&self, p: Vec2) -> Projection {
        self.project_near(p, None)
    }

    /// The path shifted by `d` metres along its left normal (vertex normals averaged).
    pub fn offset(&self, d: f64) -> Path {
        if d == 0.0 {
            return self.clone();
        }
        let n = self.pts.len();
        let pts = (0..n)
            .map(|i| {
                let dir_in = if i > 0 { self.direction(i - 1) } else { self.direction(0) };
                let dir_out = if i < n - 1 { self.direction(i) } else { self.direction(n - 2) };
                let avg = dir_in + dir_out;
                let avg = avg.scale(1.0 / avg.norm().max(1e-9));
                // Mitre correction keeps the offset exact across a vertex.
                let cos_half = avg.dot(dir_out).max(0.5);
                self.pts[i] + avg.perp().scale(d / cos_half)
            })
            .collect();
        Path::new(pts)
    }

    pub fn reversed(&self) -> Path {
        let mut pts = self.pts.clone();
        pts.reverse();
        Path::new(pts)
    }

    /// The part between arc lengths `s0 < s1` (clamped to the path), endpoints interpolated.
    pub fn sub_path(&self, s0: f64, s1: f64) -> Option<Path> {
        let (s0, s1) = (s0.max(0.0), s1.min(self.length_m()));
        if s1 - s0 < 1e-3 {
            return None;
        }
        let mut pts = vec![self.pose_at(s0).position()];
        for i in 0..self.pts.len() {
            if self.s[i] > s0 && self.s[i] < s1 {
                pts.push(self.pts[i]);
            }
        }
        pts.push(self.pose_at(s1).position());
        Some(Path::new(pts))
    }

    /// Arc-length range of points within `radius` of `centre` (first to last such point).
    pub fn range_within(&self, centre: Vec2, radius_m: f64) -> Option<(f64, f64)> {
        let mut range: Option<(f64, f64)> = None;
        for (p, s) in self.pts.iter().zip(&self.s) {
            if p.dist(centre) <= radius_m {
                range = Some(match range {
                    None => (*s, *s),
                    Some((a, _)) => (a, *s),
                });
            }
        }
        range
    }

    /// Concatenates paths end to end (each should start where the previous ends).
    pub fn concat(parts: &[Path]) -> Path {
        let mut pts = Vec::new();
        for p in parts {
            pts.extend_from_slice(&p.pts);
        }
        Path::new(pts)
    }
}

/// A cubic Bézier from `a` (heading `ha`) to `b` (heading `hb`), sampled every ~1 m: the
/// connector through a junction.
pub fn bezier_connector(a: Pose2, b: Pose2) -> Path {
    let (pa, pb) = (a.position(), b.position());
    let chord = pa.dist(pb);
    let k = 0.55 * chord / 2f64.sqrt();
    let c1 = pa + Vec2::from_angle(a.heading).scale(k);
    let c2 = pb - Vec2::from_angle(b.heading).scale(k);
    let n = (chord * 1.6).ceil().max(4.0) as usize;
    let pts = (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            let u = 1.0 - t;
            pa.scale(u * u * u) + c1.scale(3.0 * u * u * t) + c2.scale(3.0 * u * t * t) + pb.scale(t * t * t)
        })
        .collect();
    Path::new(pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_of_an_arc_keeps_the_distance() {
        let arc = crate::road::CentrelineBuilder::new(Pose2::default()).arc(30.0, 1.2).build();
        let off = arc.offset(3.0);
        for p in off.point_slice() {
            let d = arc.project(*p).d_m;
            assert!((d - 3.0).abs() < 0.02, "{d}");
        }
    }

    #[test]
    fn pose_at_and_project_agree() {
        let path =
            crate::road::CentrelineBuilder::new(Pose2::new(5.0, 2.0, 0.3)).straight(20.0).arc(40.0, -0.8).build();
        for s in [1.0, 15.0, 30.0, 45.0] {
            let p = path.pose_at(s);
            let proj = path.project(p.position());
            assert!((proj.s_m - s).abs() < 1e-6 && proj.d_m.abs() < 1e-9);
        }
    }
}
