//! Solve time of a fixed 40-variable problem: the size of the two-robot NMPC problem
//! (40 decision variables, 20 one-sided penalty rows).
//!
//! min Σ_i (1 − u_i)² + 100 (u_{i+1} − u_i²)²        (chained Rosenbrock, nonconvex)
//! s.t. u ∈ [−0.5, 2]⁴⁰,
//!      max(0, u_{2k}² + u_{2k+1}² − 2.25) = 0,  k = 0..19   (penalty, F2)
//!
//! from u0 = (1.8, −0.4, 1.8, −0.4, ...), which violates every penalty row; the minimiser
//! (1, ..., 1) satisfies them with slack, as the two-robot distance rows mostly are.
//!
//! Run with `cargo run --release --example bench40 [repeats]`.

use atrgen_runtime::constraints::Rectangle;
use atrgen_runtime::{Dimensions, Optimizer, ProblemFunctions, Settings, SolverError};
use std::time::{Duration, Instant};

const N: usize = 40;
const ROWS: usize = N / 2;

struct ChainedRosenbrock;

fn excess(u: &[f64], k: usize) -> f64 {
    u[2 * k] * u[2 * k] + u[2 * k + 1] * u[2 * k + 1] - 2.25
}

impl ProblemFunctions for ChainedRosenbrock {
    fn dimensions(&self) -> Dimensions {
        Dimensions {
            n_u: N,
            n_p: 1,
            n_f1: 0,
            n_f2: ROWS,
        }
    }
    fn constraints(
        &mut self,
        u: &[f64],
        _p: &[f64],
        _f1: &mut [f64],
        f2: &mut [f64],
    ) -> Result<(), SolverError> {
        for (k, v) in f2.iter_mut().enumerate() {
            *v = excess(u, k).max(0.0);
        }
        Ok(())
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        _w1: &[f64],
        w2: &[f64],
        g: &mut [f64],
    ) -> Result<f64, SolverError> {
        let a = p[0];
        let mut f = 0.0;
        g.fill(0.0);
        for i in 0..N - 1 {
            let (d, e) = (a - u[i], u[i + 1] - u[i] * u[i]);
            f += d * d + 100.0 * e * e;
            g[i] += -2.0 * d - 400.0 * u[i] * e;
            g[i + 1] += 200.0 * e;
        }
        for (k, &w) in w2.iter().enumerate() {
            if excess(u, k) > 0.0 {
                g[2 * k] += 2.0 * u[2 * k] * w;
                g[2 * k + 1] += 2.0 * u[2 * k + 1] * w;
            }
        }
        Ok(f)
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let repeats: usize = match std::env::args().nth(1) {
        Some(s) => s
            .parse()
            .map_err(|e| format!("repeats: got {s:?}, expected a positive integer ({e})"))?,
        None => 2000,
    };
    let u_set = Box::new(Rectangle::new(Some(vec![-0.5; N]), Some(vec![2.0; N]))?);
    let mut opt = Optimizer::new(ChainedRosenbrock, u_set, None, Settings::default())?;
    let p = [1.0];
    let u0: Vec<f64> = (0..N)
        .map(|i| if i % 2 == 0 { 1.8 } else { -0.4 })
        .collect();
    let mut u = u0.clone();
    let mut times = Vec::with_capacity(repeats);
    let mut status = opt.solve(&p, &mut u, None, None)?;
    for _ in 0..repeats.max(1) {
        u.copy_from_slice(&u0);
        let t = Instant::now();
        status = opt.solve(&p, &mut u, None, None)?;
        times.push(t.elapsed());
    }
    times.sort();
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    println!(
        "bench40: {N} variables, {ROWS} penalty rows, box [-0.5, 2], cold start, {} repeats",
        times.len()
    );
    println!(
        "exit {}  outer {}  inner {}  |F2| {:.2e}  fpr {:.2e}  cost {:.6}  penalty {:.3}",
        status.exit_status,
        status.num_outer_iterations,
        status.num_inner_iterations,
        status.f2_norm,
        status.last_problem_norm_fpr,
        status.cost,
        status.penalty
    );
    println!(
        "solve time [us]: median {:.1}  min {:.1}  max {:.1}",
        us(times[times.len() / 2]),
        us(times[0]),
        us(times[times.len() - 1])
    );
    println!(
        "cache: {} floats ({} bytes)",
        opt.cache_size_floats(),
        8 * opt.cache_size_floats()
    );
    Ok(())
}
