//! The learning-rate schedule of paper Table 3: linear warm-up, then cosine decay. A pure
//! function of the step, so a resumed run needs no schedule state.

/// Learning rate at optimiser step `step` (0-based) of `total` steps, warming up linearly over
/// the first `warmup` steps from 0 to `lr`, then decaying along a cosine to `min_lr`.
pub fn lr_at(step: u64, total: u64, warmup: u64, lr: f64, min_lr: f64) -> f64 {
    if warmup > 0 && step < warmup {
        return lr * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1);
    let progress = ((step - warmup.min(step)) as f64 / span as f64).min(1.0);
    min_lr + 0.5 * (lr - min_lr) * (1.0 + (std::f64::consts::PI * progress).cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warms_up_then_decays_to_the_floor() {
        assert!((lr_at(0, 100, 10, 1.0, 0.0) - 0.1).abs() < 1e-12);
        assert!((lr_at(9, 100, 10, 1.0, 0.0) - 1.0).abs() < 1e-12);
        assert!((lr_at(10, 100, 10, 1.0, 0.0) - 1.0).abs() < 1e-12);
        assert!((lr_at(55, 100, 10, 1.0, 0.0) - 0.5).abs() < 1e-12);
        assert!(lr_at(100, 100, 10, 1.0, 0.1) - 0.1 < 1e-12);
        assert!(lr_at(60, 100, 10, 1.0, 0.0) < lr_at(40, 100, 10, 1.0, 0.0));
        assert_eq!(lr_at(3, 10, 0, 2.0, 2.0), 2.0);
    }
}
