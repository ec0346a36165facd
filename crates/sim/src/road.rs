//! The road network: multi-lane roads built from straights and arcs, and junctions.
//!
//! Right-hand traffic. A road's centreline separates its two directions: forward lanes (the
//! centreline's direction) lie to its right at offsets −(i + ½)·w, backward lanes to its left at
//! +(i + ½)·w, lane 0 next to the centre. Offsets are measured along the centreline's left normal.

use crate::path::Path;
use pidrive_core::geometry::{Polygon, Pose2, Vec2};
use serde::{Deserialize, Serialize};

/// Centreline sample spacing, metres: exact enough for 25 m radii, small enough for the shards.
pub const SAMPLE_SPACING_M: f64 = 2.0;

/// Builds a centreline from straights and arcs.
#[derive(Clone, Debug)]
pub struct CentrelineBuilder {
    poses: Vec<Pose2>,
}

impl CentrelineBuilder {
    pub fn new(start: Pose2) -> Self {
        Self { poses: vec![start] }
    }

    fn last(&self) -> Pose2 {
        *self.poses.last().unwrap()
    }

    pub fn straight(mut self, length_m: f64) -> Self {
        let start = self.last();
        let n = (length_m / SAMPLE_SPACING_M).ceil().max(1.0) as usize;
        for i in 1..=n {
            let s = length_m * i as f64 / n as f64;
            self.poses.push(start.compose(Pose2::new(s, 0.0, 0.0)));
        }
        self
    }

    /// An arc of `radius_m` turning by `angle_rad` (positive: left).
    pub fn arc(mut self, radius_m: f64, angle_rad: f64) -> Self {
        let start = self.last();
        let length = radius_m * angle_rad.abs();
        let n = (length / SAMPLE_SPACING_M).ceil().max(1.0) as usize;
        let sign = angle_rad.signum();
        for i in 1..=n {
            let phi = angle_rad * i as f64 / n as f64;
            let local = Pose2::new(radius_m * phi.abs().sin(), sign * radius_m * (1.0 - phi.cos()), phi);
            self.poses.push(start.compose(local));
        }
        self
    }

    pub fn end(&self) -> Pose2 {
        self.last()
    }

    pub fn build(self) -> Path {
        Path::from_poses(&self.poses)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Road {
    pub id: usize,
    pub centreline: Path,
    pub lanes_forward: usize,
    pub lanes_backward: usize,
    pub lane_width_m: f64,
    pub shoulder_m: f64,
    /// The road's start (end) touches a junction: markings stop and a stop line is drawn for
    /// the lanes entering it.
    pub junction_at_start: bool,
    pub junction_at_end: bool,
}

/// A lane: which road, which direction, which index from the centre.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LaneId {
    pub road: usize,
    pub forward: bool,
    pub index: usize,
}

impl Road {
    pub fn lane_offset_m(&self, forward: bool, index: usize) -> f64 {
        let d = (index as f64 + 0.5) * self.lane_width_m;
        if forward { -d } else { d }
    }

    /// Whether `p`, driven with `heading`, is on this carriageway's half whose lanes run the other
    /// way (right-hand traffic: the forward lanes lie right of the centreline).
    pub fn oncoming_at(&self, p: Vec2, heading: f64) -> bool {
        let proj = self.centreline.project(p);
        let (left, right) = self.edge_offsets_m();
        if proj.s_m < 0.0 || proj.s_m > self.centreline.length_m() || proj.d_m > left || proj.d_m < right {
            return false;
        }
        let forward = (heading - proj.heading).cos() >= 0.0;
        if forward { proj.d_m > 0.0 } else { proj.d_m < 0.0 }
    }

    /// Left edge offset (backward side) and right edge offset (forward side) of the carriageway.
    pub fn edge_offsets_m(&self) -> (f64, f64) {
        (
            self.lanes_backward as f64 * self.lane_width_m + self.shoulder_m,
            -(self.lanes_forward as f64 * self.lane_width_m + self.shoulder_m),
        )
    }

    /// The centre path of a lane in its driving direction.
    pub fn lane_path(&self, forward: bool, index: usize) -> Path {
        let p = self.centreline.offset(self.lane_offset_m(forward, index));
        if forward { p } else { p.reversed() }
    }

    /// The carriageway outline between arc lengths `s0..s1` of the centreline.
    pub fn outline_between(&self, s0: f64, s1: f64) -> Option<Polygon> {
        let (left, right) = self.edge_offsets_m();
        let sub = self.centreline.sub_path(s0, s1)?;
        let mut pts = sub.offset(left).points();
        let mut r = sub.offset(right).points();
        r.reverse();
        pts.extend(r);
        Some(Polygon::new(pts))
    }

    pub fn outline(&self) -> Polygon {
        self.outline_between(0.0, self.centreline.length_m()).expect("a road has length")
    }

    pub fn contains(&self, p: Vec2) -> bool {
        let proj = self.centreline.project(p);
        let (left, right) = self.edge_offsets_m();
        proj.s_m >= 0.0 && proj.s_m <= self.centreline.length_m() && proj.d_m <= left && proj.d_m >= right
    }
}

/// A square junction; roads touch its edges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Junction {
    pub centre: Pose2,
    pub half_size_m: f64,
}

impl Junction {
    pub fn polygon(&self) -> Polygon {
        let h = self.half_size_m;
        Polygon::new(
            [(h, h), (-h, h), (-h, -h), (h, -h)]
                .iter()
                .map(|&(x, y)| self.centre.transform_point(Vec2::new(x, y)))
                .collect(),
        )
    }

    pub fn contains(&self, p: Vec2) -> bool {
        let l = self.centre.inverse_transform_point(p);
        l.x.abs() <= self.half_size_m && l.y.abs() <= self.half_size_m
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoadNetwork {
    pub roads: Vec<Road>,
    pub junctions: Vec<Junction>,
}

impl RoadNetwork {
    /// The wrong-lane test: `p`, driven with `heading`, on a carriageway's oncoming half, outside
    /// every junction (where turning across the oncoming lanes is the manoeuvre).
    pub fn in_oncoming_lane(&self, p: Vec2, heading: f64) -> bool {
        !self.junctions.iter().any(|j| j.contains(p)) && self.roads.iter().any(|r| r.oncoming_at(p, heading))
    }

    /// Exact drivable-area test: on a carriageway or inside a junction.
    pub fn contains(&self, p: Vec2) -> bool {
        self.junctions.iter().any(|j| j.contains(p)) || self.roads.iter().any(|r| r.contains(p))
    }

    /// Drivable polygons within `radius_m` of `centre` (roads cropped by centreline range).
    pub fn polygons_near(&self, centre: Vec2, radius_m: f64) -> Vec<Polygon> {
        let mut out: Vec<Polygon> = self
            .junctions
            .iter()
            .filter(|j| j.centre.position().dist(centre) < radius_m + 2.0 * j.half_size_m)
            .map(Junction::polygon)
            .collect();
        for road in &self.roads {
            if let Some((s0, s1)) = road.centreline.range_within(centre, radius_m)
                && let Some(poly) = road.outline_between(s0, s1)
            {
                out.push(poly);
            }
        }
        out
    }
}
