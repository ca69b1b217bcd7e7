//! Time of one channel's projection onto a `RateLimitedBox`, for horizons N = 10, 30 and 60:
//! random points in [−0.2, 0.4]^N, box [−1, 1], rate 0.025 (at most 0.6/0.025 stages apart, so
//! the rate limits bind nearly everywhere: the dynamic programming's worst case, O(N²)), and one
//! feasible point (the O(N) check that the box's closest point keeps the rates).
//!
//! Run with `cargo run --release --example rate_box_projection`.

use atrgen_runtime::constraints::{Constraint, RateLimitedBox};
use std::time::Instant;

fn main() -> Result<(), atrgen_runtime::SolverError> {
    let points = 2000;
    for n in [10usize, 30, 60] {
        let mut set = RateLimitedBox::new(n, vec![-1.0], vec![1.0], vec![0.025], Some(0))?;
        set.bind_parameter(&[0.1])?;
        let mut seed = 1u64;
        let mut uniform = || {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let ys: Vec<Vec<f64>> = (0..points)
            .map(|_| (0..n).map(|_| 0.6 * uniform() - 0.2).collect())
            .collect();
        let mut x = vec![0.0; n];
        let mut checksum = 0.0;
        let t = Instant::now();
        for y in &ys {
            x.copy_from_slice(y);
            set.project(&mut x);
            checksum += x[n - 1];
        }
        let random = t.elapsed().as_secs_f64() * 1e6 / points as f64;
        let t = Instant::now();
        for _ in 0..points {
            x.fill(0.1);
            set.project(&mut x);
            checksum += x[0];
        }
        let feasible = t.elapsed().as_secs_f64() * 1e6 / points as f64;
        println!("N = {n}: {random:.3} µs (rates binding), {feasible:.3} µs (feasible) per projection [{checksum:.3}]");
    }
    Ok(())
}
