//! One validation layer for numbers from configs and command lines: every numeric key has a
//! stated range, and a value outside it (or not finite) is rejected before anything runs, with
//! a message naming the key, the value and the range.

use std::fmt;

/// An interval of the real line; each end open or closed, possibly infinite (then open).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    pub lo: f64,
    pub lo_open: bool,
    pub hi: f64,
    pub hi_open: bool,
}

impl Range {
    /// (0, ∞): learning rates, clip norms, loss weights, durations.
    pub const POSITIVE: Range = Range { lo: 0.0, lo_open: true, hi: f64::INFINITY, hi_open: true };
    /// [0, ∞): weight decay, penalties, λs.
    pub const NON_NEGATIVE: Range = Range { lo: 0.0, lo_open: false, hi: f64::INFINITY, hi_open: true };
    /// [0, 1]: fractions and probabilities.
    pub const UNIT: Range = Range { lo: 0.0, lo_open: false, hi: 1.0, hi_open: false };
    /// [0, 1): Adam's β's, decays of a moving average.
    pub const UNIT_HALF_OPEN: Range = Range { lo: 0.0, lo_open: false, hi: 1.0, hi_open: true };

    pub const fn closed(lo: f64, hi: f64) -> Self {
        Range { lo, lo_open: false, hi, hi_open: false }
    }

    pub const fn open(lo: f64, hi: f64) -> Self {
        Range { lo, lo_open: true, hi, hi_open: true }
    }

    /// Finite and inside.
    pub fn contains(&self, v: f64) -> bool {
        v.is_finite()
            && (if self.lo_open { v > self.lo } else { v >= self.lo })
            && (if self.hi_open { v < self.hi } else { v <= self.hi })
    }

    /// `Ok` when `v` is inside, else "`key` = v: must be in (lo, hi)".
    pub fn check(&self, key: &str, v: f64) -> Result<(), String> {
        if self.contains(v) { Ok(()) } else { Err(format!("{key} = {}: must be a finite number in {self}", short(v))) }
    }
}

impl fmt::Display for Range {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let end = |x: f64| {
            if x.is_infinite() { if x > 0.0 { "∞".to_string() } else { "−∞".to_string() } } else { x.to_string() }
        };
        write!(
            f,
            "{}{}, {}{}",
            if self.lo_open { '(' } else { '[' },
            end(self.lo),
            end(self.hi),
            if self.hi_open { ')' } else { ']' }
        )
    }
}

/// A value as a person reads it: 1e300, not three hundred digits.
fn short(v: f64) -> String {
    if v.is_finite() && v != 0.0 && !(1e-4..1e6).contains(&v.abs()) { format!("{v:e}") } else { v.to_string() }
}

/// Checks every (key, value, range) row; the first failure's message.
pub fn check_all(rows: &[(&str, f64, Range)]) -> Result<(), String> {
    rows.iter().try_for_each(|(key, v, r)| r.check(key, *v))
}

/// A count within [min, max] (batch sizes, steps, image sizes).
pub fn check_count(key: &str, v: usize, min: usize, max: usize) -> Result<(), String> {
    if (min..=max).contains(&v) { Ok(()) } else { Err(format!("{key} = {v}: must be an integer in [{min}, {max}]")) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_nan_and_infinity_are_checked_and_named() {
        assert!(Range::UNIT_HALF_OPEN.contains(0.0) && !Range::UNIT_HALF_OPEN.contains(1.0));
        assert!(!Range::POSITIVE.contains(0.0) && Range::POSITIVE.contains(1e-9));
        assert!(!Range::POSITIVE.contains(f64::INFINITY) && !Range::NON_NEGATIVE.contains(f64::NAN));
        let e = Range::UNIT_HALF_OPEN.check("beta1", f64::NAN).unwrap_err();
        assert_eq!(e, "beta1 = NaN: must be a finite number in [0, 1)");
        assert_eq!(Range::POSITIVE.check("lr", -1.0).unwrap_err(), "lr = -1: must be a finite number in (0, ∞)");
        assert!(check_all(&[("a", 0.5, Range::UNIT), ("b", 2.0, Range::UNIT)]).unwrap_err().starts_with("b = 2"));
        assert!(Range::UNIT.check("w", 1e300).unwrap_err().starts_with("w = 1e300: "));
        assert_eq!(check_count("batch", 0, 1, 4096).unwrap_err(), "batch = 0: must be an integer in [1, 4096]");
    }
}
