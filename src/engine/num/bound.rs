//! A sound upper bound as a type of its own.
//!
//! An undefined value (NaN, as from an expression outside its domain or
//! `∞ − ∞`) must count as unbounded: `f64::max` drops a NaN and every
//! comparison with one is false, so a NaN that reached a maximum or a test
//! `bound < η` as a plain `f64` would read as "small". A `Bound` turns NaN
//! into +∞ when it is built, so nothing after that can lose it.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize};

/// An upper bound of some quantity; never NaN. The default is 0, the
/// supremum of no non-negative bounds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
#[serde(transparent)]
pub struct Bound(f64);

impl Bound {
    pub const ZERO: Bound = Bound(0.0);
    pub const INFINITY: Bound = Bound(f64::INFINITY);
    /// The neutral element of [`Bound::max`] for signed quantities.
    pub const NEG_INFINITY: Bound = Bound(f64::NEG_INFINITY);

    pub fn new(value: f64) -> Bound {
        if value.is_nan() {
            Bound::INFINITY
        } else {
            Bound(value)
        }
    }

    pub fn get(self) -> f64 {
        self.0
    }

    pub fn max(self, other: Bound) -> Bound {
        // Neither is NaN, so `f64::max` is exact here.
        Bound(self.0.max(other.0))
    }

    /// Where both hold, so does the smaller.
    pub fn min(self, other: Bound) -> Bound {
        Bound(self.0.min(other.0))
    }

    /// The largest of non-negative bounds (0 for none).
    pub fn sup(values: impl IntoIterator<Item = f64>) -> Bound {
        values
            .into_iter()
            .fold(Bound::ZERO, |acc, v| acc.max(Bound::new(v)))
    }

    pub fn is_finite(self) -> bool {
        self.0.is_finite()
    }

    /// Strictly below `limit` (false for an unbounded bound and a NaN limit).
    pub fn is_below(self, limit: f64) -> bool {
        self.0 < limit
    }
}

// Never NaN, so the order is total and agrees with `PartialEq`.
impl Eq for Bound {}

impl Ord for Bound {
    fn cmp(&self, other: &Bound) -> std::cmp::Ordering {
        self.0.partial_cmp(&other.0).expect("a Bound is never NaN")
    }
}

impl PartialOrd for Bound {
    fn partial_cmp(&self, other: &Bound) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl fmt::Display for Bound {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.0, f)
    }
}

/// Certificates written before this type existed hold plain numbers; a NaN
/// cannot be written in JSON, but the rule holds on the way in as well.
impl<'de> Deserialize<'de> for Bound {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Bound, D::Error> {
        f64::deserialize(d).map(Bound::new)
    }
}

#[cfg(test)]
mod tests {
    use super::Bound;

    #[test]
    fn an_undefined_value_is_unbounded_and_stays_so() {
        assert_eq!(Bound::new(f64::NAN), Bound::INFINITY);
        assert_eq!(Bound::new(f64::NAN).max(Bound::new(1.0)), Bound::INFINITY);
        assert_eq!(Bound::new(1.0).max(Bound::new(f64::NAN)), Bound::INFINITY);
        assert!(!Bound::new(f64::NAN).is_below(1e300));
    }

    #[test]
    fn the_supremum_counts_a_nan_as_unbounded() {
        assert_eq!(Bound::sup([0.5, 2.0, 1.0]), Bound::new(2.0));
        assert_eq!(Bound::sup([0.5, f64::NAN, 1.0]), Bound::INFINITY);
        assert_eq!(Bound::sup([]), Bound::ZERO);
    }

    #[test]
    fn it_serialises_as_the_plain_number() {
        let json = serde_json::to_string(&Bound::new(0.25)).unwrap();
        assert_eq!(json, "0.25");
        assert_eq!(
            serde_json::from_str::<Bound>(&json).unwrap(),
            Bound::new(0.25)
        );
    }
}
