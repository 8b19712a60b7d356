//! Small checks shared by every config section's `validate`: each names the dotted key it
//! checks (`train.lr`, `objective.sigma_min`) in the error, so a bad value is never blamed on
//! another key.

use crate::error::{Error, Result};

/// True for zero, negative, NaN and infinite values.
pub fn not_positive(x: f64) -> bool {
    !(x.is_finite() && x > 0.0)
}

/// `key` must be a finite number.
pub fn finite(key: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!("must be a finite number, got {v}"),
        ))
    }
}

/// Every `(key, value)` must be a finite number (the first that is not is named).
pub fn all_finite<K: AsRef<str>>(values: impl IntoIterator<Item = (K, f64)>) -> Result<()> {
    values
        .into_iter()
        .try_for_each(|(key, v)| finite(key.as_ref(), v))
}

/// `key` must be at least 1.
pub fn positive(key: &str, v: usize) -> Result<()> {
    if v == 0 {
        Err(Error::config(key, "must be at least 1"))
    } else {
        Ok(())
    }
}

/// `key` must be a positive, finite number.
pub fn positive_f64(key: &str, v: f64) -> Result<()> {
    if not_positive(v) {
        Err(Error::config(key, "must be positive"))
    } else {
        Ok(())
    }
}

/// `key` must not exceed `max` (sizes are bounded before anything is allocated).
pub fn bounded(key: &str, v: usize, max: usize) -> Result<()> {
    if v > max {
        Err(Error::config(
            key,
            format!("{v} exceeds the limit of {max}"),
        ))
    } else {
        Ok(())
    }
}

/// `key` must lie in [0, 1] (or [0, 1)).
pub fn unit_interval(key: &str, v: f64, inclusive_one: bool) -> Result<()> {
    let ok = v >= 0.0 && if inclusive_one { v <= 1.0 } else { v < 1.0 };
    if ok {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!(
                "must be in [0, 1{}, got {v}",
                if inclusive_one { "]" } else { ")" }
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_check_names_its_key_and_passes_good_values() {
        assert!(finite("a.b", 1.0).is_ok());
        assert!(finite("a.b", f64::NAN)
            .unwrap_err()
            .to_string()
            .contains("a.b"));
        assert!(positive("a.n", 1).is_ok());
        assert!(positive("a.n", 0).unwrap_err().to_string().contains("a.n"));
        assert!(positive_f64("a.lr", 0.1).is_ok());
        assert!(
            positive_f64("a.lr", -1.0).is_err() && positive_f64("a.lr", f64::INFINITY).is_err()
        );
        assert!(bounded("a.k", 4, 4).is_ok() && bounded("a.k", 5, 4).is_err());
        assert!(unit_interval("a.p", 1.0, true).is_ok());
        assert!(unit_interval("a.p", 1.0, false).is_err());
        assert!(unit_interval("a.p", -0.1, true).is_err());
        let e = all_finite([("x.a", 1.0), ("x.b", f64::NAN)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.b"), "{e}");
        assert!(not_positive(0.0) && not_positive(f64::NAN) && !not_positive(2.0));
    }
}
