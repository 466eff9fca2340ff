//! The poly learning-rate policy, stepped per iteration as the official code does.

/// lr = base * (1 - iter / max_iter)^power with iter counted from 1 (semseg's
/// `poly_learning_rate(base_lr, current_iter, max_iter)` with current_iter = epoch*len + i + 1).
pub fn poly_lr(base: f64, iteration: usize, max_iterations: usize, power: f64) -> f64 {
    let current = (iteration + 1) as f64;
    let frac = (1.0 - current / max_iterations.max(1) as f64).max(0.0);
    base * frac.powf(power)
}
