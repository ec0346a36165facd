//! The small dense linear algebra the inverse kinematics needs: Tikhonov-regularised least
//! squares solved by Cholesky on the normal equations (as Alpamayo's `action_space/utils.py`).
//!
//! Problems here are ≤ ~100 unknowns, so dense `O(n³)` Cholesky is microseconds; a banded
//! solver would be faster but harder to check against the reference.

/// Row-major dense square matrix.
#[derive(Clone, Debug, PartialEq)]
pub struct SquareMatrix {
    pub n: usize,
    pub data: Vec<f64>,
}

impl SquareMatrix {
    pub fn zeros(n: usize) -> Self {
        Self { n, data: vec![0.0; n * n] }
    }

    #[inline]
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.data[i * self.n + j]
    }

    #[inline]
    pub fn add(&mut self, i: usize, j: usize, value: f64) {
        self.data[i * self.n + j] += value;
    }

    pub fn add_ridge(&mut self, ridge: f64) {
        for i in 0..self.n {
            self.add(i, i, ridge);
        }
    }

    /// The principal sub-matrix without the first row and column (strips a fixed `x_0`).
    pub fn without_first(&self) -> Self {
        let n = self.n - 1;
        let mut out = Self::zeros(n);
        for i in 0..n {
            for j in 0..n {
                out.data[i * n + j] = self.get(i + 1, j + 1);
            }
        }
        out
    }
}

/// Coefficients of a forward difference of order `k` (1: [-1, 1], 2: [-1, 2, -1], 3: [-1, 3, -3, 1]).
///
/// Alpamayo's `second_order_D` uses [-1, 2, -1], the negated textbook stencil; only DᵀD matters.
fn difference_stencil(order: usize) -> &'static [f64] {
    match order {
        1 => &[-1.0, 1.0],
        2 => &[-1.0, 2.0, -1.0],
        3 => &[-1.0, 3.0, -3.0, 1.0],
        _ => panic!("difference order {order} is not supported (1, 2 or 3)"),
    }
}

/// `lam / dt^(2k) · DₖᵀDₖ` for an `n`-vector: the smoothness term of Alpamayo's `construct_DTD`.
pub fn smoothness_gram(n: usize, order: usize, lam: f64, dt_s: f64) -> SquareMatrix {
    let stencil = difference_stencil(order);
    let scale = lam / dt_s.powi(2 * order as i32);
    let mut gram = SquareMatrix::zeros(n);
    if n < stencil.len() {
        return gram;
    }
    for row in 0..=(n - stencil.len()) {
        for (a, ca) in stencil.iter().enumerate() {
            for (b, cb) in stencil.iter().enumerate() {
                gram.add(row + a, row + b, scale * ca * cb);
            }
        }
    }
    gram
}

/// The matrix was not positive definite (a pivot ≤ 0 at `pivot`).
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("matrix is not positive definite (pivot {pivot})")]
pub struct NotPositiveDefinite {
    pub pivot: usize,
}

/// Solves `A x = b` for symmetric positive definite `A` by Cholesky (`A = L Lᵀ`).
pub fn cholesky_solve(a: &SquareMatrix, b: &[f64]) -> Result<Vec<f64>, NotPositiveDefinite> {
    let n = a.n;
    assert_eq!(b.len(), n, "right-hand side has the wrong length");
    let mut l = vec![0.0; n * n];
    for j in 0..n {
        let mut diag = a.get(j, j);
        for k in 0..j {
            diag -= l[j * n + k] * l[j * n + k];
        }
        if diag <= 0.0 || !diag.is_finite() {
            return Err(NotPositiveDefinite { pivot: j });
        }
        let ljj = diag.sqrt();
        l[j * n + j] = ljj;
        for i in (j + 1)..n {
            let mut sum = a.get(i, j);
            for k in 0..j {
                sum -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = sum / ljj;
        }
    }
    // Forward substitution L y = b, then back substitution Lᵀ x = y.
    let mut y = b.to_vec();
    for i in 0..n {
        let mut sum = y[i];
        for k in 0..i {
            sum -= l[i * n + k] * y[k];
        }
        y[i] = sum / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut sum = y[i];
        for k in (i + 1)..n {
            sum -= l[k * n + i] * y[k];
        }
        y[i] = sum / l[i * n + i];
    }
    Ok(y)
}

/// `min_x Σ (xᵢ − targetᵢ)² + smoothness(order) + ridge·|x|²` subject to `x₀ = x_init`.
///
/// Returns all `N + 1` values, `x_init` first (Alpamayo `solve_single_constraint`).
pub fn solve_single_constraint(
    x_init: f64,
    target: &[f64],
    order: usize,
    lam: f64,
    ridge: f64,
    dt_s: f64,
) -> Result<Vec<f64>, NotPositiveDefinite> {
    let n = target.len();
    let full = smoothness_gram(n + 1, order, lam, dt_s);
    let mut lhs = full.without_first();
    let mut rhs = target.to_vec();
    for i in 0..n {
        lhs.add(i, i, 1.0);
        rhs[i] -= full.get(i + 1, 0) * x_init;
    }
    lhs.add_ridge(ridge);
    let solved = cholesky_solve(&lhs, &rhs)?;
    let mut out = Vec::with_capacity(n + 1);
    out.push(x_init);
    out.extend(solved);
    Ok(out)
}

/// `min_x Σ (xᵢ sᵢ − yᵢ)² + smoothness(order) + ridge·|x|²` (Alpamayo `solve_xs_eq_y`).
///
/// With no fixed end the system can be singular (e.g. `s = 0` at standstill); as the reference,
/// on Cholesky failure the ridge is multiplied by 10 and the solve retried.
pub fn solve_xs_eq_y(s: &[f64], y: &[f64], order: usize, lam: f64, ridge: f64, dt_s: f64) -> Vec<f64> {
    let n = y.len();
    assert_eq!(s.len(), n, "slope and target lengths differ");
    let mut base = smoothness_gram(n, order, lam, dt_s);
    let mut rhs = vec![0.0; n];
    for i in 0..n {
        base.add(i, i, s[i] * s[i]);
        rhs[i] = s[i] * y[i];
    }
    let mut ridge = ridge.max(f64::MIN_POSITIVE);
    loop {
        let mut lhs = base.clone();
        lhs.add_ridge(ridge);
        match cholesky_solve(&lhs, &rhs) {
            Ok(x) => return x,
            Err(_) if ridge < 1e12 => ridge *= 10.0,
            // Unreachable for finite inputs: a ridge of 1e12 dominates any finite Gram matrix.
            Err(_) => return vec![0.0; n],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_a_known_system() {
        let a = SquareMatrix { n: 3, data: vec![4.0, 12.0, -16.0, 12.0, 37.0, -43.0, -16.0, -43.0, 98.0] };
        let x = cholesky_solve(&a, &[1.0, 2.0, 3.0]).unwrap();
        // Residual check instead of a hand-solved vector.
        for i in 0..3 {
            let r: f64 = (0..3).map(|j| a.get(i, j) * x[j]).sum();
            assert!((r - [1.0, 2.0, 3.0][i]).abs() < 1e-9);
        }
    }

    #[test]
    fn cholesky_rejects_indefinite() {
        let a = SquareMatrix { n: 2, data: vec![1.0, 2.0, 2.0, 1.0] };
        assert_eq!(cholesky_solve(&a, &[0.0, 0.0]), Err(NotPositiveDefinite { pivot: 1 }));
    }

    #[test]
    fn third_order_gram_annihilates_quadratics() {
        let g = smoothness_gram(8, 3, 1.0, 1.0);
        let quad: Vec<f64> = (0..8).map(|i| 0.5 * (i * i) as f64 - i as f64 + 2.0).collect();
        for i in 0..8 {
            let r: f64 = (0..8).map(|j| g.get(i, j) * quad[j]).sum();
            assert!(r.abs() < 1e-9, "row {i}: {r}");
        }
    }

    #[test]
    fn xs_eq_y_recovers_exact_solution_with_tiny_regularisation() {
        let s = [1.0, 2.0, 0.5, 3.0];
        let x_true = [0.3, -0.1, 0.2, 0.25];
        let y: Vec<f64> = s.iter().zip(x_true).map(|(s, x)| s * x).collect();
        let x = solve_xs_eq_y(&s, &y, 2, 1e-12, 1e-12, 0.1);
        for (a, b) in x.iter().zip(x_true) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn xs_eq_y_survives_an_all_zero_slope() {
        let x = solve_xs_eq_y(&[0.0; 5], &[0.0; 5], 2, 1e-4, 0.0, 0.1);
        assert!(x.iter().all(|v| v.is_finite()));
    }
}
