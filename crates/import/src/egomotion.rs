//! Egomotion: the `<clip>.egomotion.parquet` table and its interpolator.
//!
//! Columns (DESIGN.md §9): `timestamp` (int64 µs, relative to the clip start; negative values before 0
//! are normal), `qx qy qz qw`, `x y z`, `vx vy vz`, `ax ay az`, `curvature` (float64). Poses are
//! the rig (rear axle; x forward, y left, z up) in the clip's anchor frame.
//!
//! The interpolator is the devkit's (`EgomotionState.create_interpolator`): translations by a
//! cubic spline with not-a-knot ends (`scipy.interpolate.CubicSpline`'s default), rotations by
//! piecewise slerp along the shortest arc (`scipy.spatial.transform.Slerp`), on timestamps
//! relative to the first row; no extrapolation. `PositionInterpolation::Linear` is offered
//! beside the spline.

use crate::ImportError;
use crate::table::Table;
use pidrive_core::geometry::{Pose2, wrap_angle};

/// A unit quaternion, scalar last (scipy's `from_quat` order).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quat {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Quat {
    pub const IDENTITY: Quat = Quat { x: 0.0, y: 0.0, z: 0.0, w: 1.0 };

    pub fn normalised(self) -> Quat {
        let n = (self.x * self.x + self.y * self.y + self.z * self.z + self.w * self.w).sqrt();
        Quat { x: self.x / n, y: self.y / n, z: self.z / n, w: self.w / n }
    }

    pub fn conj(self) -> Quat {
        Quat { x: -self.x, y: -self.y, z: -self.z, w: self.w }
    }

    /// Hamilton product: `self ∘ o` rotates by `o` first, then by `self`.
    pub fn compose(self, o: Quat) -> Quat {
        Quat {
            w: self.w * o.w - self.x * o.x - self.y * o.y - self.z * o.z,
            x: self.w * o.x + self.x * o.w + self.y * o.z - self.z * o.y,
            y: self.w * o.y - self.x * o.z + self.y * o.w + self.z * o.x,
            z: self.w * o.z + self.x * o.y - self.y * o.x + self.z * o.w,
        }
    }

    /// The rotation vector (axis · angle, angle in [0, π]).
    pub fn to_rotvec(self) -> [f64; 3] {
        let q = if self.w < 0.0 { Quat { x: -self.x, y: -self.y, z: -self.z, w: -self.w } } else { self };
        let s = (q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
        let angle = 2.0 * s.atan2(q.w);
        // angle / sin(angle / 2), with its series near 0 (as scipy).
        let k = if angle < 1e-3 { 2.0 + angle * angle / 12.0 + 7.0 * angle.powi(4) / 2880.0 } else { angle / s };
        [q.x * k, q.y * k, q.z * k]
    }

    pub fn from_rotvec(v: [f64; 3]) -> Quat {
        let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let k = if angle < 1e-3 {
            0.5 - angle * angle / 48.0 + angle.powi(4) / 3840.0
        } else {
            (angle / 2.0).sin() / angle
        };
        Quat { x: v[0] * k, y: v[1] * k, z: v[2] * k, w: (angle / 2.0).cos() }
    }

    /// Rotates a vector.
    pub fn apply(self, v: [f64; 3]) -> [f64; 3] {
        let p = Quat { x: v[0], y: v[1], z: v[2], w: 0.0 };
        let r = self.compose(p).compose(self.conj());
        [r.x, r.y, r.z]
    }

    /// Yaw of the rotated x axis in the xy plane.
    pub fn yaw(self) -> f64 {
        let fwd = self.apply([1.0, 0.0, 0.0]);
        fwd[1].atan2(fwd[0])
    }
}

/// A rig pose in the anchor frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose3 {
    pub rotation: Quat,
    pub translation: [f64; 3],
}

impl Pose3 {
    /// `other` in the frame of `self`, projected on the ground plane (x, y, yaw).
    pub fn relative_2d(&self, other: &Pose3) -> Pose2 {
        let inv = self.rotation.conj();
        let d = [
            other.translation[0] - self.translation[0],
            other.translation[1] - self.translation[1],
            other.translation[2] - self.translation[2],
        ];
        let p = inv.apply(d);
        Pose2::new(p[0], p[1], wrap_angle(inv.compose(other.rotation).yaw()))
    }
}

/// One clip's egomotion table.
#[derive(Clone, Debug, PartialEq)]
pub struct Egomotion {
    pub timestamps_us: Vec<i64>,
    pub rotations: Vec<Quat>,
    pub translations: Vec<[f64; 3]>,
    pub velocities: Vec<[f64; 3]>,
    pub accelerations: Vec<[f64; 3]>,
    pub curvature: Vec<f64>,
}

impl Egomotion {
    pub const COLUMNS: [&'static str; 14] =
        ["timestamp", "qx", "qy", "qz", "qw", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az"];

    pub fn from_table(t: &Table) -> Result<Self, ImportError> {
        let ts = t.i64s("timestamp")?;
        let col = |n: &str| t.f64s(n);
        let (qx, qy, qz, qw) = (col("qx")?, col("qy")?, col("qz")?, col("qw")?);
        let (x, y, z) = (col("x")?, col("y")?, col("z")?);
        let (vx, vy, vz) = (col("vx")?, col("vy")?, col("vz")?);
        let (ax, ay, az) = (col("ax")?, col("ay")?, col("az")?);
        let curvature = if t.has_column("curvature") { col("curvature")? } else { vec![0.0; ts.len()] };
        let n = ts.len();
        if n < 4 {
            return Err(ImportError::file(&t.name, format!("egomotion has {n} rows; the spline needs at least 4")));
        }
        for i in 1..n {
            if ts[i] <= ts[i - 1] {
                return Err(ImportError::file(
                    &t.name,
                    format!("timestamps not strictly increasing at row {i} ({} then {})", ts[i - 1], ts[i]),
                ));
            }
        }
        let mut rotations = Vec::with_capacity(n);
        for i in 0..n {
            let vals = [qx[i], qy[i], qz[i], qw[i], x[i], y[i], z[i]];
            if vals.iter().any(|v| !v.is_finite()) {
                return Err(ImportError::file(&t.name, format!("row {i}: non-finite pose")));
            }
            let q = Quat { x: qx[i], y: qy[i], z: qz[i], w: qw[i] };
            let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
            if norm < 1e-6 {
                return Err(ImportError::file(&t.name, format!("row {i}: zero quaternion")));
            }
            rotations.push(q.normalised());
        }
        let tri = |a: &[f64], b: &[f64], c: &[f64]| (0..n).map(|i| [a[i], b[i], c[i]]).collect::<Vec<_>>();
        Ok(Self {
            timestamps_us: ts,
            rotations,
            translations: tri(&x, &y, &z),
            velocities: tri(&vx, &vy, &vz),
            accelerations: tri(&ax, &ay, &az),
            curvature,
        })
    }

    pub fn time_range_us(&self) -> (i64, i64) {
        (self.timestamps_us[0], *self.timestamps_us.last().unwrap())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionInterpolation {
    /// Not-a-knot cubic spline (the devkit's default).
    CubicSpline,
    Linear,
}

/// Cubic spline with not-a-knot end conditions over `x` (strictly increasing), one per column:
/// the derivatives at the knots solve scipy's tridiagonal system; pieces are cubic Hermite.
struct CubicSpline {
    x: Vec<f64>,
    y: Vec<[f64; 3]>,
    slopes: Vec<[f64; 3]>,
}

impl CubicSpline {
    fn new(x: Vec<f64>, y: Vec<[f64; 3]>) -> Self {
        let n = x.len();
        assert!(n >= 4, "spline needs ≥ 4 knots");
        let dx: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
        let slope: Vec<[f64; 3]> =
            (0..n - 1).map(|i| std::array::from_fn(|k| (y[i + 1][k] - y[i][k]) / dx[i])).collect();
        // Tridiagonal rows: lower[i]·s[i−1] + diag[i]·s[i] + upper[i]·s[i+1] = b[i].
        let (mut lower, mut diag, mut upper) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let mut b = vec![[0.0; 3]; n];
        for i in 1..n - 1 {
            lower[i] = dx[i];
            diag[i] = 2.0 * (dx[i - 1] + dx[i]);
            upper[i] = dx[i - 1];
            for k in 0..3 {
                b[i][k] = 3.0 * (dx[i] * slope[i - 1][k] + dx[i - 1] * slope[i][k]);
            }
        }
        let d0 = x[2] - x[0];
        diag[0] = dx[1];
        upper[0] = d0;
        let dn = x[n - 1] - x[n - 3];
        diag[n - 1] = dx[n - 3];
        lower[n - 1] = dn;
        for k in 0..3 {
            b[0][k] = ((dx[0] + 2.0 * d0) * dx[1] * slope[0][k] + dx[0] * dx[0] * slope[1][k]) / d0;
            b[n - 1][k] =
                (dx[n - 2] * dx[n - 2] * slope[n - 3][k] + (2.0 * dn + dx[n - 2]) * dx[n - 3] * slope[n - 2][k]) / dn;
        }
        // Thomas algorithm (the system is diagonally dominant apart from the end rows, which one
        // elimination step makes so).
        for i in 1..n {
            let m = lower[i] / diag[i - 1];
            diag[i] -= m * upper[i - 1];
            for k in 0..3 {
                b[i][k] -= m * b[i - 1][k];
            }
        }
        let mut s = vec![[0.0; 3]; n];
        for k in 0..3 {
            s[n - 1][k] = b[n - 1][k] / diag[n - 1];
        }
        for i in (0..n - 1).rev() {
            for k in 0..3 {
                s[i][k] = (b[i][k] - upper[i] * s[i + 1][k]) / diag[i];
            }
        }
        Self { x, y, slopes: s }
    }

    fn eval(&self, t: f64, i: usize) -> [f64; 3] {
        let h = self.x[i + 1] - self.x[i];
        let u = t - self.x[i];
        std::array::from_fn(|k| {
            let m = (self.y[i + 1][k] - self.y[i][k]) / h;
            let (s0, s1) = (self.slopes[i][k], self.slopes[i + 1][k]);
            let c0 = (s0 + s1 - 2.0 * m) / (h * h);
            let c1 = (3.0 * m - 2.0 * s0 - s1) / h;
            ((c0 * u + c1) * u + s0) * u + self.y[i][k]
        })
    }
}

/// Poses at arbitrary times inside the egomotion's time range.
pub struct EgoInterpolator {
    t0_us: i64,
    x: Vec<f64>,
    rotations: Vec<Quat>,
    /// Shortest-arc rotation vectors between consecutive rotations.
    rotvecs: Vec<[f64; 3]>,
    translations: Vec<[f64; 3]>,
    spline: Option<CubicSpline>,
}

impl EgoInterpolator {
    pub fn new(ego: &Egomotion, method: PositionInterpolation) -> Self {
        let t0_us = ego.timestamps_us[0];
        let x: Vec<f64> = ego.timestamps_us.iter().map(|t| (t - t0_us) as f64).collect();
        let rotvecs = ego.rotations.windows(2).map(|w| w[0].conj().compose(w[1]).to_rotvec()).collect();
        let spline = match method {
            PositionInterpolation::CubicSpline => Some(CubicSpline::new(x.clone(), ego.translations.clone())),
            PositionInterpolation::Linear => None,
        };
        Self { t0_us, x, rotations: ego.rotations.clone(), rotvecs, translations: ego.translations.clone(), spline }
    }

    /// The pose at `t_us`; `None` outside the recorded range (no extrapolation, as the devkit).
    pub fn pose(&self, t_us: i64) -> Option<Pose3> {
        let t = (t_us - self.t0_us) as f64;
        let n = self.x.len();
        if !(t >= self.x[0] && t <= self.x[n - 1]) {
            return None;
        }
        // Interval i with x[i] ≤ t ≤ x[i+1].
        let i = match self.x.binary_search_by(|v| v.total_cmp(&t)) {
            Ok(j) => j.min(n - 2),
            Err(j) => j - 1,
        };
        let alpha = (t - self.x[i]) / (self.x[i + 1] - self.x[i]);
        let rv = self.rotvecs[i];
        let rotation = self.rotations[i].compose(Quat::from_rotvec([rv[0] * alpha, rv[1] * alpha, rv[2] * alpha]));
        let translation = match &self.spline {
            Some(s) => s.eval(t, i),
            None => {
                let (a, b) = (self.translations[i], self.translations[i + 1]);
                std::array::from_fn(|k| a[k] + (b[k] - a[k]) * alpha)
            }
        };
        Some(Pose3 { rotation, translation })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spline_reproduces_a_cubic_exactly() {
        // Not-a-knot end conditions make the spline exact on any cubic.
        let x: Vec<f64> = (0..12).map(|i| (i as f64) * 0.7 + ((i * 7) % 3) as f64 * 0.1).collect();
        let f = |t: f64| [t * t * t - 2.0 * t + 1.0, 0.5 * t * t, -t];
        let s = CubicSpline::new(x.clone(), x.iter().map(|&t| f(t)).collect());
        for k in 0..100 {
            let t = x[0] + (x[11] - x[0]) * k as f64 / 99.0;
            let i = x.partition_point(|v| *v <= t).clamp(1, 11) - 1;
            let (got, want) = (s.eval(t, i), f(t));
            for c in 0..3 {
                assert!((got[c] - want[c]).abs() < 1e-9, "t {t}: {got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn slerp_halfway_about_z() {
        let q = |yaw: f64| Quat::from_rotvec([0.0, 0.0, yaw]);
        let ego = Egomotion {
            timestamps_us: vec![0, 100, 200, 300],
            rotations: vec![q(0.0), q(0.4), q(0.8), q(-3.0)],
            translations: vec![[0.0; 3]; 4],
            velocities: vec![[0.0; 3]; 4],
            accelerations: vec![[0.0; 3]; 4],
            curvature: vec![0.0; 4],
        };
        let it = EgoInterpolator::new(&ego, PositionInterpolation::Linear);
        assert!((it.pose(150).unwrap().rotation.yaw() - 0.6).abs() < 1e-12);
        // 0.8 → −3.0 rad goes the short way round (through π).
        let mid = wrap_angle(0.8 + (wrap_angle(-3.0 - 0.8)) / 2.0);
        assert!((it.pose(250).unwrap().rotation.yaw() - mid).abs() < 1e-12);
        assert!(it.pose(301).is_none() && it.pose(-1).is_none());
    }
}
