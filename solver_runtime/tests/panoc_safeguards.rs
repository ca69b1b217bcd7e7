//! PANOC's safeguards checked iterate by iterate against the paper's definitions (Stella,
//! Themelis, Sopasakis, Patrinos, CDC 2017), on problems where the plain forward-backward step
//! is not enough: Rosenbrock-type valleys, an ill-conditioned QP, a start next to a saddle, and
//! a unicycle OCP (single shooting, RK4) written here by hand.
//!
//! For every iterate u_k the observer of `Optimizer::solve_observed` reports, the test computes
//! with its own projection and the problem's gradient, at the reported step γ_k:
//!
//! * ū_k = Π_U(u_k − γ_k∇ψ(u_k)) and R_k = (u_k − ū_k)/γ_k;
//! * the forward-backward envelope φ_γ(u) = ψ(u) + ⟨∇ψ(u), ū − u⟩ + ‖ū − u‖²/(2γ);
//! * the AKKT residual R_k − ∇ψ(u_k) + ∇ψ(ū_k): since ū is the projection of u − γ∇ψ(u),
//!   R − ∇ψ(u) lies in the normal cone N_U(ū), so this vector is an element of
//!   ∇ψ(ū) + N_U(ū), whose size measures how far ū is from stationarity;
//!
//! and asserts: the reported ‖R‖∞ and AKKT are these; L_k satisfies the quadratic upper bound
//! along the step and γ_k L_k < 1; every step decreases the FBE by at least
//! σ γ²‖R‖² with σ = (1 − γL)/(4γ) (the paper's sufficient decrease); the solve stops at the
//! first iterate whose max(‖R‖∞, AKKT) is within the tolerance and not before.

use atrgen_runtime::constraints::{NoConstraints, Rectangle};
use atrgen_runtime::{
    AlmSets, Constraint, Dimensions, ExitStatus, Optimizer, PanocIterate, ProblemFunctions,
    Settings, SolverError, SolverStatus,
};
use std::time::Duration;

/// A smooth cost on ℝⁿ: writes ∇f into the slice and returns f.
type Cost = fn(&[f64], &mut [f64]) -> f64;

/// An unconstrained-in-F problem (no F1, no F2): ψ = f, so the test can evaluate ψ itself.
struct Smooth {
    n: usize,
    cost: Cost,
}

impl ProblemFunctions for Smooth {
    fn dimensions(&self) -> Dimensions {
        Dimensions {
            n_u: self.n,
            n_p: 0,
            n_f1: 0,
            n_f2: 0,
        }
    }
    fn constraints(
        &mut self,
        _: &[f64],
        _: &[f64],
        _: &mut [f64],
        _: &mut [f64],
    ) -> Result<(), SolverError> {
        Ok(())
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        _: &[f64],
        _: &[f64],
        _: &[f64],
        g: &mut [f64],
    ) -> Result<f64, SolverError> {
        Ok((self.cost)(u, g))
    }
}

/// A box given to the optimizer as a `Rectangle` and projected here by clamping, independently.
#[derive(Clone)]
struct Bounds {
    lo: Vec<f64>,
    hi: Vec<f64>,
}

impl Bounds {
    fn free(n: usize) -> Self {
        Bounds {
            lo: vec![f64::NEG_INFINITY; n],
            hi: vec![f64::INFINITY; n],
        }
    }
    fn project(&self, x: &mut [f64]) {
        for ((xi, &l), &h) in x.iter_mut().zip(&self.lo).zip(&self.hi) {
            *xi = xi.clamp(l, h);
        }
    }
    fn set(&self) -> Box<dyn Constraint> {
        if self.lo.iter().all(|l| l.is_infinite()) && self.hi.iter().all(|h| h.is_infinite()) {
            Box::new(NoConstraints::new())
        } else {
            Box::new(Rectangle::new(Some(self.lo.clone()), Some(self.hi.clone())).unwrap())
        }
    }
}

/// What the paper's formulas give at u for step γ.
struct ForwardBackward {
    psi: f64,
    grad: Vec<f64>,
    u_bar: Vec<f64>,
    r: Vec<f64>,
    fbe: f64,
    akkt: f64,
    psi_bar: f64,
}

fn inf_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn forward_backward(cost: Cost, bounds: &Bounds, u: &[f64], gamma: f64) -> ForwardBackward {
    let n = u.len();
    let mut grad = vec![0.0; n];
    let psi = cost(u, &mut grad);
    let mut u_bar: Vec<f64> = u.iter().zip(&grad).map(|(x, g)| x - gamma * g).collect();
    bounds.project(&mut u_bar);
    let r: Vec<f64> = u.iter().zip(&u_bar).map(|(x, b)| (x - b) / gamma).collect();
    let step: Vec<f64> = u_bar.iter().zip(u).map(|(b, x)| b - x).collect();
    let fbe = psi
        + step.iter().zip(&grad).map(|(d, g)| d * g).sum::<f64>()
        + step.iter().map(|d| d * d).sum::<f64>() / (2.0 * gamma);
    let mut grad_bar = vec![0.0; n];
    let psi_bar = cost(&u_bar, &mut grad_bar);
    let residual: Vec<f64> = (0..n).map(|i| r[i] - grad[i] + grad_bar[i]).collect();
    ForwardBackward {
        psi,
        grad,
        u_bar,
        r,
        fbe,
        akkt: inf_norm(&residual),
        psi_bar,
    }
}

/// One reported iterate, copied out of the observer.
#[derive(Clone, Debug)]
struct Iterate {
    outer: usize,
    k: usize,
    u: Vec<f64>,
    u_bar: Vec<f64>,
    gamma: f64,
    lip: f64,
    fpr: f64,
    akkt: f64,
}

struct Run {
    status: SolverStatus,
    u: Vec<f64>,
    iterates: Vec<Iterate>,
    /// How many steps took the L-BFGS direction (u_{k+1} ≠ ū_k).
    quasi_newton_steps: usize,
    /// Smallest relative FBE decrease margin seen (≥ 0 when every step passed).
    fbe_margin: f64,
}

/// No time budget in effect: a loaded machine must not turn a result into `NotConvergedOutOfTime`.
const NO_DEADLINE: Duration = Duration::from_secs(3600);

fn settings(tolerance: f64, max_inner: usize) -> Settings {
    Settings {
        max_duration: NO_DEADLINE,
        tolerance,
        initial_tolerance: tolerance,
        max_inner_iterations: max_inner,
        max_outer_iterations: 1,
        ..Settings::default()
    }
}

/// Solves and checks every iterate against the formulas in the module comment.
fn checked_solve(cost: Cost, bounds: &Bounds, u0: &[f64], s: Settings) -> Run {
    let n = u0.len();
    let mut opt = Optimizer::new(Smooth { n, cost }, bounds.set(), None, s).unwrap();
    let mut iterates = Vec::new();
    let mut u = u0.to_vec();
    let status = opt
        .solve_observed(&[], &mut u, None, None, |it: &PanocIterate<'_>| {
            iterates.push(Iterate {
                outer: it.outer_iteration,
                k: it.iteration,
                u: it.u.to_vec(),
                u_bar: it.u_bar.to_vec(),
                gamma: it.gamma,
                lip: it.lipschitz,
                fpr: it.fpr_norm,
                akkt: it.akkt,
            })
        })
        .unwrap();
    assert!(!iterates.is_empty());
    // No curvature pair exists before the first step, so it is the forward-backward step.
    if let [first, second, ..] = iterates.as_slice() {
        assert_eq!(second.u, first.u_bar, "the first step is u₁ = ū₀");
    }

    let close = |a: f64, b: f64, what: &str, k: usize| {
        assert!(
            (a - b).abs() <= 1e-9 * b.abs().max(1e-12),
            "iterate {k}: {what} reported {a:e}, the definition gives {b:e}"
        );
    };
    let mut quasi_newton_steps = 0;
    let mut fbe_margin = f64::INFINITY;
    for (j, it) in iterates.iter().enumerate() {
        assert_eq!(it.outer, 0);
        assert_eq!(it.k, j, "iterations are reported in order, once each");
        let fb = forward_backward(cost, bounds, &it.u, it.gamma);
        for (a, b) in it.u_bar.iter().zip(&fb.u_bar) {
            assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "iterate {j}: ū");
        }
        close(it.fpr, inf_norm(&fb.r), "‖R‖∞", j);
        close(it.akkt, fb.akkt, "AKKT", j);
        // L is a valid curvature bound along the step: γL < 1 and the quadratic upper bound.
        assert!(it.gamma * it.lip < 1.0 && it.gamma > 0.0, "iterate {j}");
        let r_sq: f64 = fb.r.iter().map(|x| x * x).sum();
        let g_dot_r: f64 = fb.grad.iter().zip(&fb.r).map(|(g, r)| g * r).sum();
        let bound = fb.psi - it.gamma * g_dot_r + 0.5 * it.lip * it.gamma.powi(2) * r_sq;
        assert!(
            fb.psi_bar <= bound + 1e-6 * fb.psi.abs() + 1e-14,
            "iterate {j}: ψ(ū) = {} above the quadratic bound {bound}",
            fb.psi_bar
        );
        // The step to u_{k+1} decreases the FBE (at the same γ) by σγ²‖R‖².
        if let Some(next) = iterates.get(j + 1) {
            if next.u != it.u_bar {
                quasi_newton_steps += 1;
            }
            let sigma = (1.0 - it.gamma * it.lip) / (4.0 * it.gamma);
            let required = fb.fbe - sigma * it.gamma.powi(2) * r_sq;
            let fbe_next = forward_backward(cost, bounds, &next.u, it.gamma).fbe;
            // The fallback ū only meets the decrease through L's bound, which has a 1e-6|ψ| slack.
            let slack = 1e-6 * fb.psi.abs() + 1e-12 * fb.fbe.abs() + 1e-15;
            assert!(
                fbe_next <= required + slack,
                "iterate {j}: FBE {} → {fbe_next}, the sufficient decrease needs ≤ {required}",
                fb.fbe
            );
            let scale = sigma * it.gamma.powi(2) * r_sq;
            if scale > 0.0 {
                fbe_margin = fbe_margin.min((required - fbe_next) / scale);
            }
        }
    }

    // The stopping rule: stop at the first iterate with max(‖R‖∞, AKKT) ≤ tolerance.
    let criterion = |it: &Iterate| {
        let fb = forward_backward(cost, bounds, &it.u, it.gamma);
        inf_norm(&fb.r).max(fb.akkt)
    };
    let (last, earlier) = iterates.split_last().unwrap();
    for it in earlier {
        let c = criterion(it);
        assert!(
            c > s.tolerance,
            "iterate {}: criterion {c:e} ≤ tolerance, yet the solve went on",
            it.k
        );
    }
    let c_last = criterion(last);
    if status.exit_status == ExitStatus::Converged {
        assert!(
            c_last <= s.tolerance,
            "stopped as converged at iterate {} with max(‖R‖∞, AKKT) = {c_last:e} > {:e}",
            last.k,
            s.tolerance
        );
        // The solution is ū of the last iterate.
        assert_eq!(u, last.u_bar);
    } else {
        assert!(c_last > s.tolerance);
        assert_eq!(last.k, s.max_inner_iterations);
    }
    Run {
        status,
        u,
        iterates,
        quasi_newton_steps,
        fbe_margin,
    }
}

/// The plain forward-backward (projected gradient) iteration at a fixed step γ, stopped by the
/// same criterion: the reference PANOC's L-BFGS directions must beat. Returns its iterations.
fn projected_gradient_iterations(
    cost: Cost,
    bounds: &Bounds,
    u0: &[f64],
    gamma: f64,
    tolerance: f64,
    cap: usize,
) -> usize {
    let mut u = u0.to_vec();
    bounds.project(&mut u);
    for k in 0..cap {
        let fb = forward_backward(cost, bounds, &u, gamma);
        if inf_norm(&fb.r).max(fb.akkt) <= tolerance {
            return k;
        }
        u = fb.u_bar;
    }
    cap
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
}

/// Rosenbrock (1 − x)² + 100 (y − x²)², minimum 0 at (1, 1).
fn rosenbrock(u: &[f64], g: &mut [f64]) -> f64 {
    let (x, y) = (u[0], u[1]);
    g[0] = -2.0 * (1.0 - x) - 400.0 * x * (y - x * x);
    g[1] = 200.0 * (y - x * x);
    (1.0 - x).powi(2) + 100.0 * (y - x * x).powi(2)
}

/// The chained Rosenbrock function in 10 variables, Σ (1 − x_i)² + 100 (x_{i+1} − x_i²)²,
/// minimum 0 at (1, …, 1).
fn chained_rosenbrock(u: &[f64], g: &mut [f64]) -> f64 {
    g.fill(0.0);
    let mut f = 0.0;
    for i in 0..u.len() - 1 {
        let (x, y) = (u[i], u[i + 1]);
        let e = y - x * x;
        f += (1.0 - x).powi(2) + 100.0 * e * e;
        g[i] += -2.0 * (1.0 - x) - 400.0 * x * e;
        g[i + 1] += 200.0 * e;
    }
    f
}

#[test]
fn rosenbrock_from_the_classic_start_decreases_the_fbe_and_stops_by_the_rule() {
    let bounds = Bounds::free(2);
    let run = checked_solve(rosenbrock, &bounds, &[-1.2, 1.0], settings(1e-8, 1000));
    assert_eq!(run.status.exit_status, ExitStatus::Converged);
    assert!(max_abs_diff(&run.u, &[1.0, 1.0]) < 1e-6, "{:?}", run.u);
    // The valley makes plain gradient steps crawl: at the first step γ the projected
    // gradient needs more than 2000 iterations, PANOC (measured: 49) fewer than 100.
    let gamma0 = run.iterates[0].gamma;
    let reference =
        projected_gradient_iterations(rosenbrock, &bounds, &[-1.2, 1.0], gamma0, 1e-8, 2000);
    assert_eq!(reference, 2000);
    assert!(
        run.iterates.len() < 100,
        "{} iterations",
        run.iterates.len()
    );
    assert!(run.quasi_newton_steps > run.iterates.len() / 2);
    println!(
        "rosenbrock: {} iterations, {} quasi-Newton steps, least FBE margin {}",
        run.iterates.len(),
        run.quasi_newton_steps,
        run.fbe_margin
    );
}

#[test]
fn rosenbrock_from_several_starts_and_with_an_active_bound() {
    // Box [-2, 2] × [-2, 0.5]: the bound y ≤ 0.5 is active at the solution, which is the
    // minimiser of (1 − x)² + 100 (0.5 − x²)² over x (KKT: ∂f/∂y = 200 (0.5 − x²) ≤ 0).
    let boxed = Bounds {
        lo: vec![-2.0, -2.0],
        hi: vec![2.0, 0.5],
    };
    let free = Bounds::free(2);
    for u0 in [
        [-1.2, 1.0],
        [2.0, -2.0],
        [-1.9, -1.9],
        [0.0, 2.0],
        [1.5, 0.3],
    ] {
        let run = checked_solve(rosenbrock, &free, &u0, settings(1e-9, 1000));
        assert_eq!(run.status.exit_status, ExitStatus::Converged, "{u0:?}");
        assert!(
            max_abs_diff(&run.u, &[1.0, 1.0]) < 1e-6,
            "{u0:?}: {:?}",
            run.u
        );

        let run = checked_solve(rosenbrock, &boxed, &u0, settings(1e-9, 1000));
        assert_eq!(run.status.exit_status, ExitStatus::Converged, "{u0:?}");
        // Stationarity in x on y = 0.5: −2(1 − x) − 400 x (0.5 − x²) = 0, x ≈ 0.7102.
        let (x, y) = (run.u[0], run.u[1]);
        assert_eq!(y, 0.5, "{u0:?}");
        assert!((-2.0 * (1.0 - x) - 400.0 * x * (0.5 - x * x)).abs() < 1e-8);
        assert!(x > 0.0 && 200.0 * (0.5 - x * x) < 0.0);
    }
}

#[test]
fn chained_rosenbrock_needs_the_lbfgs_directions() {
    let bounds = Bounds::free(10);
    let u0: Vec<f64> = (0..10)
        .map(|i| if i % 2 == 0 { -1.2 } else { 1.0 })
        .collect();
    let run = checked_solve(chained_rosenbrock, &bounds, &u0, settings(1e-8, 2000));
    assert_eq!(run.status.exit_status, ExitStatus::Converged);
    assert!(max_abs_diff(&run.u, &[1.0; 10]) < 1e-6, "{:?}", run.u);
    let gamma0 = run.iterates[0].gamma;
    let reference =
        projected_gradient_iterations(chained_rosenbrock, &bounds, &u0, gamma0, 1e-8, 5000);
    assert_eq!(reference, 5000);
    assert!(
        run.iterates.len() < 200,
        "{} iterations",
        run.iterates.len()
    );
    println!(
        "chained rosenbrock: {} iterations, {} quasi-Newton steps, least FBE margin {}",
        run.iterates.len(),
        run.quasi_newton_steps,
        run.fbe_margin
    );
}

/// ½ Σ λ_i (u_i − z_i)² with λ from 1 to 10⁴ over a box that cuts off some z_i: the solution
/// is Π_box(z) (separable), the condition number 10⁴.
fn ill_conditioned(u: &[f64], g: &mut [f64]) -> f64 {
    let mut f = 0.0;
    for i in 0..u.len() {
        let lambda = 10f64.powf(4.0 * i as f64 / (u.len() - 1) as f64);
        // A rotation-free but coupled variant would hide the closed form; the L-BFGS pairs
        // still have to learn four decades of curvature.
        let z = 1.5 - 0.4 * i as f64;
        g[i] = lambda * (u[i] - z);
        f += 0.5 * lambda * (u[i] - z).powi(2);
    }
    f
}

#[test]
fn ill_conditioned_box_qp_reaches_the_projection_of_its_centre() {
    let n = 8;
    let bounds = Bounds {
        lo: vec![-1.0; n],
        hi: vec![1.0; n],
    };
    let run = checked_solve(ill_conditioned, &bounds, &[0.0; 8], settings(1e-9, 5000));
    assert_eq!(run.status.exit_status, ExitStatus::Converged);
    let mut expected: Vec<f64> = (0..n).map(|i| 1.5 - 0.4 * i as f64).collect();
    bounds.project(&mut expected);
    // Gradient ≤ 1e-9 with curvature ≥ 1: |u − u*| ≤ 1e-9 (plus the AKKT part).
    assert!(max_abs_diff(&run.u, &expected) < 1e-8, "{:?}", run.u);
    let gamma0 = run.iterates[0].gamma;
    let reference =
        projected_gradient_iterations(ill_conditioned, &bounds, &[0.0; 8], gamma0, 1e-9, 100_000);
    assert!(
        reference > 10 * run.iterates.len(),
        "{reference} vs {}",
        run.iterates.len()
    );
}

/// ½x² + ¼y⁴ − ½y²: a saddle at the origin, minima at (0, ±1) with value −¼.
fn double_well(u: &[f64], g: &mut [f64]) -> f64 {
    let (x, y) = (u[0], u[1]);
    g[0] = x;
    g[1] = y * y * y - y;
    0.5 * x * x + 0.25 * y.powi(4) - 0.5 * y * y
}

/// Next to the saddle the gradient is small, ‖R‖∞ already below the tolerance, but the
/// negative curvature makes ∇ψ(ū) larger than ∇ψ(u): AKKT ≈ (1 + γ)‖R‖ is above it. Only the
/// AKKT half of the stopping test keeps PANOC going to the minimum.
#[test]
fn a_start_next_to_a_saddle_is_not_taken_for_a_solution() {
    let tolerance = 1e-4;
    let bounds = Bounds::free(2);
    let u0 = [0.0, 0.7e-4];
    let fb0 = forward_backward(double_well, &bounds, &u0, 0.95);
    assert!(
        inf_norm(&fb0.r) < tolerance && fb0.akkt > tolerance,
        "test premise"
    );
    let run = checked_solve(double_well, &bounds, &u0, settings(tolerance, 500));
    assert_eq!(run.status.exit_status, ExitStatus::Converged);
    assert!(run.iterates.len() > 5);
    assert!(max_abs_diff(&run.u, &[0.0, 1.0]) < 1e-4, "{:?}", run.u);
    assert!((run.status.cost + 0.25).abs() < 1e-8, "{}", run.status.cost);
}

/// A forward-mode dual number carrying the derivative with respect to all N inputs.
#[derive(Clone, Copy)]
struct Dual<const N: usize> {
    v: f64,
    d: [f64; N],
}

impl<const N: usize> Dual<N> {
    fn constant(v: f64) -> Self {
        Dual { v, d: [0.0; N] }
    }
    fn variable(v: f64, i: usize) -> Self {
        let mut d = [0.0; N];
        d[i] = 1.0;
        Dual { v, d }
    }
    fn map(self, v: f64, dv: f64) -> Self {
        let mut d = self.d;
        d.iter_mut().for_each(|x| *x *= dv);
        Dual { v, d }
    }
    fn sin(self) -> Self {
        self.map(self.v.sin(), self.v.cos())
    }
    fn cos(self) -> Self {
        self.map(self.v.cos(), -self.v.sin())
    }
    fn scale(self, a: f64) -> Self {
        self.map(a * self.v, a)
    }
}

impl<const N: usize> std::ops::Add for Dual<N> {
    type Output = Self;
    fn add(mut self, o: Self) -> Self {
        self.v += o.v;
        self.d.iter_mut().zip(o.d).for_each(|(a, b)| *a += b);
        self
    }
}

impl<const N: usize> std::ops::Sub for Dual<N> {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        self + o.scale(-1.0)
    }
}

impl<const N: usize> std::ops::Mul for Dual<N> {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        let mut d = [0.0; N];
        for (i, di) in d.iter_mut().enumerate() {
            *di = self.d[i] * o.v + self.v * o.d[i];
        }
        Dual { v: self.v * o.v, d }
    }
}

/// Unicycle OCP: N = 10 stages of dt = 0.2 s, state (x, y, θ) from the origin, inputs
/// u = (v_0, ω_0, …) with |v| ≤ 0.6, |ω| ≤ 1.5, RK4 per stage;
/// cost Σ_k 10‖(x, y)_k − g‖² + 0.1 v_k² + 0.01 ω_k² + 50‖(x, y)_N − g‖², goal g = (0.4, 0.6):
/// the robot must turn left while driving, so the cost is nonconvex in the inputs.
const STAGES: usize = 10;
const N_U: usize = 2 * STAGES;

fn unicycle(u: &[f64], g: &mut [f64]) -> f64 {
    type D = Dual<N_U>;
    const DT: f64 = 0.2;
    let goal = [0.4, 0.6];
    let f = |s: [D; 3], v: D, w: D| [v * s[2].cos(), v * s[2].sin(), w];
    let add = |s: [D; 3], k: [D; 3], h: f64| {
        [
            s[0] + k[0].scale(h),
            s[1] + k[1].scale(h),
            s[2] + k[2].scale(h),
        ]
    };
    let mut s = [D::constant(0.0); 3];
    let mut cost = D::constant(0.0);
    let position_cost = |s: &[D; 3], w: f64| {
        let ex = s[0] - D::constant(goal[0]);
        let ey = s[1] - D::constant(goal[1]);
        (ex * ex + ey * ey).scale(w)
    };
    for k in 0..STAGES {
        let v = D::variable(u[2 * k], 2 * k);
        let w = D::variable(u[2 * k + 1], 2 * k + 1);
        cost = cost + position_cost(&s, 10.0) + (v * v).scale(0.1) + (w * w).scale(0.01);
        let k1 = f(s, v, w);
        let k2 = f(add(s, k1, DT / 2.0), v, w);
        let k3 = f(add(s, k2, DT / 2.0), v, w);
        let k4 = f(add(s, k3, DT), v, w);
        for i in 0..3 {
            s[i] = s[i] + (k1[i] + k2[i].scale(2.0) + k3[i].scale(2.0) + k4[i]).scale(DT / 6.0);
        }
    }
    cost = cost + position_cost(&s, 50.0);
    g.copy_from_slice(&cost.d);
    cost.v
}

#[test]
fn unicycle_ocp_decreases_the_fbe_and_reaches_a_kkt_point() {
    let bounds = Bounds {
        lo: (0..N_U)
            .map(|i| if i % 2 == 0 { -0.6 } else { -1.5 })
            .collect(),
        hi: (0..N_U)
            .map(|i| if i % 2 == 0 { 0.6 } else { 1.5 })
            .collect(),
    };
    // From here PANOC needs 276 iterations; starts at the bounds (all v = 0.6) take thousands.
    for u0 in [vec![0.3; N_U]] {
        let run = checked_solve(unicycle, &bounds, &u0, settings(1e-7, 2000));
        assert_eq!(run.status.exit_status, ExitStatus::Converged, "{u0:?}");
        // The KKT conditions of the box, from the gradient: zero where a bound is inactive,
        // pointing outwards where one is active.
        let mut g = vec![0.0; N_U];
        unicycle(&run.u, &mut g);
        for (i, &gi) in g.iter().enumerate() {
            let (x, lo, hi) = (run.u[i], bounds.lo[i], bounds.hi[i]);
            if x == hi {
                assert!(gi <= 1e-7, "{i}: {gi}");
            } else if x == lo {
                assert!(gi >= -1e-7, "{i}: {gi}");
            } else {
                assert!(gi.abs() <= 2e-7, "{i}: {gi}");
            }
        }
        let gamma0 = run.iterates[0].gamma;
        let cap = 5 * run.iterates.len();
        let reference = projected_gradient_iterations(unicycle, &bounds, &u0, gamma0, 1e-7, cap);
        assert_eq!(
            reference, cap,
            "projected gradient converged in {reference}"
        );
        println!(
            "unicycle: {} iterations (projected gradient {reference}), {} quasi-Newton steps, least FBE margin {}",
            run.iterates.len(),
            run.quasi_newton_steps,
            run.fbe_margin
        );
    }
}

/// Pseudo-Huber h(t) = √(1 + t²) − 1 along two rotated axes, one scaled by 30:
/// h(a) + h(30 b)/30² around (1, 1). The curvature falls off away from the minimum, so secant
/// (L-BFGS) steps overshoot. h is computed as t²/(1 + √(1 + t²)), accurate near 0 (a cost
/// whose rounding noise exceeds the 1e-6 relative slack of L's bound sends L up by doublings).
fn pseudo_huber(u: &[f64], g: &mut [f64]) -> f64 {
    let (c, s, lambda) = (0.8f64, 0.6f64, 30.0);
    let a = c * (u[0] - 1.0) + s * (u[1] - 1.0);
    let b = lambda * (-s * (u[0] - 1.0) + c * (u[1] - 1.0));
    let h = |t: f64| t * t / (1.0 + (1.0 + t * t).sqrt());
    let dh = |t: f64| t / (1.0 + t * t).sqrt();
    let (ga, gb) = (dh(a), dh(b) / lambda);
    g[0] = c * ga - s * gb;
    g[1] = s * ga + c * gb;
    h(a) + h(b) / (lambda * lambda)
}

/// Starts on a 15 × 15 grid over [-1.5, 1.5]²: along some paths the L-BFGS step only just
/// decreases the FBE, and there the sufficient-decrease threshold (not mere decrease, not a
/// threshold with σ of the wrong sign) decides what is accepted.
#[test]
fn grids_of_starts_on_rosenbrock_and_a_rotated_pseudo_huber() {
    let problems: [(&str, Cost); 2] = [("rosenbrock", rosenbrock), ("pseudo-Huber", pseudo_huber)];
    for (name, cost) in problems {
        for i in 0..15 {
            for j in 0..15 {
                let u0 = [-1.5 + 3.0 * i as f64 / 14.0, -1.5 + 3.0 * j as f64 / 14.0];
                let run = checked_solve(cost, &Bounds::free(2), &u0, settings(1e-7, 1000));
                assert_eq!(
                    run.status.exit_status,
                    ExitStatus::Converged,
                    "{name} {u0:?}"
                );
                assert!(
                    max_abs_diff(&run.u, &[1.0, 1.0]) < 1e-5,
                    "{name} from {u0:?}: {:?}",
                    run.u
                );
            }
        }
    }
}

/// One observed iterate with its outer-loop fields.
#[derive(Clone, Debug)]
struct OuterIterate {
    outer: usize,
    c: f64,
    k: usize,
    u: Vec<f64>,
    u_bar: Vec<f64>,
    gamma: f64,
    fpr: f64,
    akkt: f64,
}

fn observe_outer<P: ProblemFunctions>(
    opt: &mut Optimizer<P>,
    u: &mut [f64],
) -> (SolverStatus, Vec<OuterIterate>) {
    let mut seen = Vec::new();
    let status = opt
        .solve_observed(&[], u, None, None, |it: &PanocIterate<'_>| {
            seen.push(OuterIterate {
                outer: it.outer_iteration,
                c: it.penalty,
                k: it.iteration,
                u: it.u.to_vec(),
                u_bar: it.u_bar.to_vec(),
                gamma: it.gamma,
                fpr: it.fpr_norm,
                akkt: it.akkt,
            })
        })
        .unwrap();
    (status, seen)
}

/// The outer loop's fields of the observed iterates: outer indices 0, 1, … each starting at
/// k = 0, the penalty as the status reports it at the end.
fn check_outer_fields(status: &SolverStatus, seen: &[OuterIterate], initial_penalty: f64) {
    assert_eq!(seen[0].outer, 0);
    assert_eq!(seen[0].c, initial_penalty);
    for w in seen.windows(2) {
        if w[1].outer == w[0].outer {
            assert_eq!(w[1].k, w[0].k + 1);
            assert_eq!(w[1].c, w[0].c);
        } else {
            assert_eq!((w[1].outer, w[1].k), (w[0].outer + 1, 0));
            assert!(w[1].c >= w[0].c);
        }
    }
    let last = seen.last().unwrap();
    assert_eq!(last.outer + 1, status.num_outer_iterations);
    assert_eq!(last.c, status.penalty);
}

/// Penalty method on min ‖u‖² s.t. a·u = b (F2): ψ_c = ‖u‖² + (c/2)(a·u − b)². Every ū is
/// checked against ψ_c with the reported c; a large initial c holds ‖F2‖ within tolerance from
/// the start, so c never grows and each inner solve resumes the previous one (same ψ): its first
/// iterate is the previous solution with the previous step γ.
#[test]
fn penalty_outer_loop_reports_its_iterates_and_resumes_when_psi_is_unchanged() {
    const A: [f64; 3] = [1.0, 2.0, -1.0];
    const B: f64 = 3.0;
    struct Penalised;
    impl ProblemFunctions for Penalised {
        fn dimensions(&self) -> Dimensions {
            Dimensions {
                n_u: 3,
                n_p: 0,
                n_f1: 0,
                n_f2: 1,
            }
        }
        fn constraints(
            &mut self,
            u: &[f64],
            _: &[f64],
            _: &mut [f64],
            f2: &mut [f64],
        ) -> Result<(), SolverError> {
            f2[0] = A.iter().zip(u).map(|(a, x)| a * x).sum::<f64>() - B;
            Ok(())
        }
        fn cost_gradient(
            &mut self,
            u: &[f64],
            _: &[f64],
            _: &[f64],
            w2: &[f64],
            g: &mut [f64],
        ) -> Result<f64, SolverError> {
            for ((gi, &ui), &ai) in g.iter_mut().zip(u).zip(&A) {
                *gi = 2.0 * ui + ai * w2[0];
            }
            Ok(u.iter().map(|x| x * x).sum())
        }
    }
    let grad_psi = |u: &[f64], c: f64| -> Vec<f64> {
        let f2 = A.iter().zip(u).map(|(a, x)| a * x).sum::<f64>() - B;
        (0..3).map(|i| 2.0 * u[i] + c * A[i] * f2).collect()
    };
    let s = Settings {
        max_duration: NO_DEADLINE,
        initial_penalty: 1e6,
        initial_tolerance: 1e-2,
        tolerance: 1e-8,
        max_outer_iterations: 20,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(Penalised, Box::new(NoConstraints::new()), None, s).unwrap();
    assert_eq!(opt.settings(), &s);
    let mut u = [0.0; 3];
    let (status, seen) = observe_outer(&mut opt, &mut u);
    assert_eq!(status.exit_status, ExitStatus::Converged);
    check_outer_fields(&status, &seen, 1e6);
    for it in &seen {
        let g = grad_psi(&it.u, it.c);
        for ((&bar, &ui), gi) in it.u_bar.iter().zip(&it.u).zip(g) {
            let expected = ui - it.gamma * gi;
            assert!((bar - expected).abs() <= 1e-12 * expected.abs().max(1.0));
        }
    }
    let mut resumed = 0;
    for w in seen.windows(2) {
        if w[1].outer != w[0].outer && w[1].c == w[0].c {
            assert_eq!(
                w[1].u, w[0].u_bar,
                "outer {}: resumes at the solution",
                w[1].outer
            );
            assert_eq!(
                w[1].gamma, w[0].gamma,
                "outer {}: with the same step",
                w[1].outer
            );
            resumed += 1;
        }
    }
    // Tolerance 1e-2 → 1e-8 in factors of 0.1: seven inner solves, the last six resumed.
    assert_eq!(status.num_outer_iterations, 7);
    assert_eq!(resumed, 6);
    // u* = b a/‖a‖² = (0.5, 1, −0.5), off by |F2|/‖a‖ ≈ b/(c‖a‖²) for the quadratic penalty.
    assert!(max_abs_diff(&u, &[0.5, 1.0, -0.5]) < 1e-5, "{u:?}");
}

/// Augmented Lagrangian on min ½‖u − z‖² s.t. u0 + u1 ≤ 1 (F1 = u0 + u1 ∈ C = (−∞, 1]),
/// z = (2, 2): u* = (0.5, 0.5), y* = 1.5. The test runs the multiplier update itself from the
/// reported inner solutions, y⁺ = Π_Y(c (t − Π_C t)), t = F1(u) + y/c, and checks every ū against
/// ψ(u) = f(u) + (c/2) dist²_C(F1(u) + y/c) with that y: ψ changes with y, so no inner solve may
/// carry the previous one's ψ or gradient over.
#[test]
fn alm_outer_loop_iterates_follow_the_multiplier_update() {
    const Z: [f64; 2] = [2.0, 2.0];
    struct Projection;
    impl ProblemFunctions for Projection {
        fn dimensions(&self) -> Dimensions {
            Dimensions {
                n_u: 2,
                n_p: 0,
                n_f1: 1,
                n_f2: 0,
            }
        }
        fn constraints(
            &mut self,
            u: &[f64],
            _: &[f64],
            f1: &mut [f64],
            _: &mut [f64],
        ) -> Result<(), SolverError> {
            f1[0] = u[0] + u[1];
            Ok(())
        }
        fn cost_gradient(
            &mut self,
            u: &[f64],
            _: &[f64],
            w1: &[f64],
            _: &[f64],
            g: &mut [f64],
        ) -> Result<f64, SolverError> {
            g[0] = u[0] - Z[0] + w1[0];
            g[1] = u[1] - Z[1] + w1[0];
            Ok(0.5 * ((u[0] - Z[0]).powi(2) + (u[1] - Z[1]).powi(2)))
        }
    }
    // w1 = c (t − Π_C t), t = F1(u) + y/c, C = (−∞, 1].
    let weight = |u: &[f64], y: f64, c: f64| {
        let t = u[0] + u[1] + y / c;
        c * (t - t.min(1.0))
    };
    let sets = AlmSets {
        c: Box::new(Rectangle::new(None, Some(vec![1.0])).unwrap()),
        y: Box::new(Rectangle::new(Some(vec![-100.0]), Some(vec![100.0])).unwrap()),
    };
    let s = Settings {
        max_duration: NO_DEADLINE,
        initial_tolerance: 1e-3,
        tolerance: 1e-8,
        delta_tolerance: 1e-7,
        max_outer_iterations: 30,
        ..Settings::default()
    };
    let mut opt =
        Optimizer::new(Projection, Box::new(NoConstraints::new()), Some(sets), s).unwrap();
    let mut u = [0.0; 2];
    let (status, seen) = observe_outer(&mut opt, &mut u);
    assert_eq!(status.exit_status, ExitStatus::Converged, "{status:?}");
    check_outer_fields(&status, &seen, 1.0);
    let (mut y, mut prev_dy, mut raised) = (0.0, 0.0, 0);
    for (j, it) in seen.iter().enumerate() {
        let w1 = weight(&it.u, y, it.c);
        for (i, &zi) in Z.iter().enumerate() {
            let expected = it.u[i] - it.gamma * (it.u[i] - zi + w1);
            assert!(
                (it.u_bar[i] - expected).abs() <= 1e-12 * expected.abs().max(1.0),
                "outer {} iterate {}: ū {:?}, expected component {i} = {expected}",
                it.outer,
                it.k,
                it.u_bar
            );
        }
        // The inner solution (ū of the last iterate of an outer iteration) updates y, and c grows
        // by the factor 1.75 exactly when ‖Δy‖/c is above tolerance and ‖Δy‖ did not shrink by
        // the sufficient-decrease factor 0.1 (no F2 here).
        if seen.get(j + 1).map_or(true, |next| next.outer != it.outer) {
            assert!(it.fpr.max(it.akkt) <= 1e-3, "outer {} converged", it.outer);
            let w = weight(&it.u_bar, y, it.c);
            let dy = (w - y).abs();
            y = w.clamp(-100.0, 100.0);
            if let Some(next) = seen.get(j + 1) {
                let stalled = dy / it.c > 1e-7 && dy > 0.1 * prev_dy;
                let expected = if stalled { it.c * 1.75 } else { it.c };
                assert_eq!(next.c, expected, "outer {}: ‖Δy‖ = {dy}", next.outer);
                raised += usize::from(stalled);
            }
            prev_dy = dy;
        }
    }
    assert!(status.num_outer_iterations > 2);
    println!(
        "ALM: {} outer iterations, c raised {raised} times",
        status.num_outer_iterations
    );
    assert!(
        (y - 1.5).abs() < 1e-6 && (opt.multipliers()[0] - y).abs() < 1e-12,
        "{y}"
    );
    assert!(max_abs_diff(&u, &[0.5, 0.5]) < 1e-6, "{u:?}");
}

fn quartic(u: &[f64], g: &mut [f64]) -> f64 {
    g[0] = u[0].powi(3);
    0.25 * u[0].powi(4)
}

/// The first L is the finite difference ‖∇ψ(u + h) − ∇ψ(u)‖/‖h‖ with h_i = max(10⁻⁶|u_i|, 10⁻⁸)
/// (the runtime's README). For u⁴/4 from u = 1 that is ≈ 3, the curvature at 1, and it already
/// satisfies the quadratic bound, so iterate 0 reports it unchanged.
#[test]
fn the_first_lipschitz_estimate_is_the_finite_difference_at_the_start() {
    let run = checked_solve(quartic, &Bounds::free(1), &[1.0], settings(1e-6, 1000));
    let h = (1e-6f64 * 1.0).max(1e-8);
    let (mut g0, mut g1) = ([0.0], [0.0]);
    quartic(&[1.0], &mut g0);
    quartic(&[1.0 + h], &mut g1);
    let expected = (g1[0] - g0[0]).abs() / ((1.0 + h) - 1.0);
    let first = &run.iterates[0];
    assert!(
        (first.lip - expected).abs() <= 1e-12 * expected,
        "L₀ = {}, expected {expected}",
        first.lip
    );
    assert!((first.gamma - 0.95 / expected).abs() <= 1e-12 / expected);
    assert_eq!(run.status.exit_status, ExitStatus::Converged);
}
