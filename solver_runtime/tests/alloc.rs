//! `solve` performs no heap allocation: a counting global allocator watches this thread.

mod common;

use atrgen_runtime::constraints::{Ball2, BallInf, CartesianProduct, RateLimitedBox, Rectangle};
use atrgen_runtime::{AlmSets, Optimizer, Settings};
use common::Fns;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Duration;

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

fn note() {
    // `try_with`: the allocator may run while thread-locals are being torn down.
    let _ = ARMED.try_with(|a| {
        if a.get() {
            let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        }
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made on this thread while running `f`.
fn allocations<R>(f: impl FnOnce() -> R) -> (usize, R) {
    COUNT.with(|c| c.set(0));
    ARMED.with(|a| a.set(true));
    let r = f();
    ARMED.with(|a| a.set(false));
    (COUNT.with(|c| c.get()), r)
}

const N: usize = 6;

/// Chained Rosenbrock with F1 = (u0, u1) ∈ Ball2 and F2 = Σu − 1 (penalty).
fn cost(u: &[f64], p: &[f64], w1: &[f64], w2: &[f64], g: &mut [f64]) -> f64 {
    let mut f = 0.0;
    g.fill(0.0);
    for i in 0..N - 1 {
        let (a, b) = (p[0] - u[i], u[i + 1] - u[i] * u[i]);
        f += a * a + 100.0 * b * b;
        g[i] += -2.0 * a - 400.0 * u[i] * b;
        g[i + 1] += 200.0 * b;
    }
    for (gi, wi) in g.iter_mut().zip(w1) {
        *gi += wi;
    }
    for gi in g.iter_mut() {
        *gi += w2[0];
    }
    f
}

fn cons(u: &[f64], _: &[f64], f1: &mut [f64], f2: &mut [f64]) {
    for (fi, ui) in f1.iter_mut().zip(u) {
        *fi = *ui;
    }
    f2[0] = u.iter().sum::<f64>() - 1.0;
}

#[test]
fn solve_allocates_nothing() {
    let u_set = CartesianProduct::new()
        .add(
            3,
            Box::new(Rectangle::new(Some(vec![-1.0; 3]), Some(vec![1.0; 3])).unwrap()),
        )
        .unwrap()
        .add(N, Box::new(BallInf::new(None, 2.0).unwrap()))
        .unwrap();
    let sets = AlmSets {
        c: Box::new(Ball2::new(None, 0.5).unwrap()),
        y: Box::new(BallInf::new(None, 1e3).unwrap()),
    };
    let settings = Settings {
        max_outer_iterations: 20,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(N, 1, 2, 1, cost, cons),
        Box::new(u_set),
        Some(sets),
        settings,
    )
    .unwrap();
    assert_eq!(
        opt.cache_size_floats(),
        (13 + 2 * 10) * N + 2 * 10 + 5 * 2 + 1
    );

    let p = [1.0];
    let mut u = [0.0; N];
    let (count, status) = allocations(|| opt.solve(&p, &mut u, None, None));
    let status = status.unwrap();
    assert!(status.num_inner_iterations > 10, "{status:?}");
    assert_eq!(count, 0, "cold solve allocated {count} times");

    let y = [0.1, -0.1];
    let (count, status) = allocations(|| opt.solve(&p, &mut u, Some(&y), Some(status.penalty)));
    let status = status.unwrap();
    assert_eq!(count, 0, "warm solve allocated {count} times");

    // A continued solve (the server's warm start) after one that converged in one outer iteration
    // (the same problem again, from its solution and multipliers).
    let y: Vec<f64> = opt.multipliers().to_vec();
    let status = opt
        .solve(&p, &mut u, Some(&y), Some(status.penalty))
        .unwrap();
    assert_eq!(status.num_outer_iterations, 1, "{status:?}");
    let y: Vec<f64> = opt.multipliers().to_vec();
    let (count, status) =
        allocations(|| opt.solve_continued(&[1.01], &mut u, Some(&y), Some(status.penalty)));
    status.unwrap();
    assert_eq!(count, 0, "continued solve allocated {count} times");

    // Error paths allocate nothing either.
    let (count, r) = allocations(|| opt.solve(&[], &mut u, None, None));
    assert!(r.is_err());
    assert_eq!(count, 0);

    // Nor does the penalty-only path (one `penalty_cost_gradient` call per point), cold or warm,
    // including inner solves that resume the previous one (the tolerance tightens at a fixed c).
    let mut penalty_only = Optimizer::new(
        Fns::new(N, 1, 0, 1, cost, cons),
        Box::new(BallInf::new(None, 2.0).unwrap()),
        None,
        Settings {
            initial_tolerance: 1e-2,
            tolerance: 1e-6,
            ..Settings::default()
        },
    )
    .unwrap();
    let mut u = [0.0; N];
    let (count, status) = allocations(|| penalty_only.solve(&p, &mut u, None, None));
    let status = status.unwrap();
    assert!(status.num_inner_iterations > 10, "{status:?}");
    assert_eq!(count, 0, "penalty-only cold solve allocated {count} times");
    let (count, r) = allocations(|| penalty_only.solve(&p, &mut u, None, Some(1e6)));
    let warm = r.unwrap();
    assert!(warm.num_outer_iterations > 1, "{warm:?}");
    assert_eq!(warm.penalty, 1e6, "{warm:?}");
    assert_eq!(count, 0, "penalty-only warm solve allocated {count} times");

    // Nor a U that reads the parameter (the previous input of a rate-limited box), bound and
    // projected with the memory it allocated at construction, the first solve included.
    let rate_box =
        RateLimitedBox::new(3, vec![-1.0; 2], vec![1.0; 2], vec![0.3, 0.2], Some(1)).unwrap();
    let mut rate_limited = Optimizer::new(
        Fns::unconstrained(N, 3, |u, p, _, _, g| cost(u, p, &[0.0; N], &[0.0], g)),
        Box::new(CartesianProduct::new().add(N, Box::new(rate_box)).unwrap()),
        None,
        Settings::default(),
    )
    .unwrap();
    for p in [[1.0, 0.5, -0.5], [1.0, -0.9, 0.9]] {
        let mut u = [0.0; N];
        let (count, status) = allocations(|| rate_limited.solve(&p, &mut u, None, None));
        status.unwrap();
        assert!((u[0] - p[1]).abs() <= 0.3 + 1e-12, "{u:?}");
        assert_eq!(count, 0, "rate-limited solve allocated {count} times");
    }

    // Neither do early exits.
    let mut fast = Optimizer::new(
        Fns::new(N, 1, 0, 1, cost, cons),
        Box::new(BallInf::new(None, 2.0).unwrap()),
        None,
        Settings {
            max_duration: Duration::from_nanos(1),
            ..Settings::default()
        },
    )
    .unwrap();
    let mut u = [0.0; N];
    let (count, r) = allocations(|| fast.solve(&p, &mut u, None, None));
    r.unwrap();
    assert_eq!(count, 0);

    // The counter itself works.
    let (count, v) = allocations(|| vec![1.0f64; 8]);
    assert_eq!(v.len(), 8);
    assert!(count >= 1);
}

#[test]
fn gauss_newton_solves_allocate_nothing() {
    use common::staged::{DoubleIntegrator, N_U, P_MAX, STAGES};
    let u_set = Rectangle::new(Some(vec![-5.0; N_U]), Some(vec![5.0; N_U])).unwrap();
    let sets = AlmSets {
        c: Box::new(Rectangle::new(None, Some(vec![P_MAX; STAGES])).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    };
    let settings = Settings {
        gauss_newton: true,
        max_outer_iterations: 30,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        DoubleIntegrator::new(true),
        Box::new(u_set),
        Some(sets),
        settings,
    )
    .unwrap();
    // the position and speed limits bind, so the model's rows and several outer iterations run
    let p = [0.0, 0.6, 0.0, 1.0, 1.0, 0.0];
    let mut u = [0.0; N_U];
    let (count, status) = allocations(|| opt.solve(&p, &mut u, None, None));
    let status = status.unwrap();
    assert!(status.num_outer_iterations > 1, "{status:?}");
    assert_eq!(count, 0, "allocations during a Gauss–Newton solve");
    let (count, _) = allocations(|| opt.solve_continued(&p, &mut u, None, None));
    assert_eq!(
        count, 0,
        "allocations during a continued Gauss–Newton solve"
    );
}
