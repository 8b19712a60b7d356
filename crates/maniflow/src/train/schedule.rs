//! Learning-rate schedule: linear warm-up then cosine decay to zero (diffusers'
//! `get_cosine_schedule_with_warmup`, used by the reference). Step `k` (0-based) trains with
//! `lr(k)`, so the very first step has learning rate 0, as in the reference.

/// Learning rate of optimiser step `step` for a run of `total` steps.
pub fn cosine_with_warmup(base_lr: f64, step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return base_lr * step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base_lr * (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine() {
        assert_eq!(cosine_with_warmup(1.0, 0, 10, 110), 0.0);
        assert!((cosine_with_warmup(1.0, 5, 10, 110) - 0.5).abs() < 1e-12);
        assert!((cosine_with_warmup(1.0, 10, 10, 110) - 1.0).abs() < 1e-12);
        assert!((cosine_with_warmup(1.0, 60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(cosine_with_warmup(1.0, 110, 10, 110).abs() < 1e-12);
    }
}
