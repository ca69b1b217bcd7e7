//! Closed sets and their Euclidean projections.
//!
//! `U` (the decision set), `C` (where `F1` must lie) and `Y` (where the multipliers are kept)
//! are all [`Constraint`]s. Projections work in place and allocate nothing. A projection is
//! given a slice of the set's [`dimension`](Constraint::dimension); the optimizer checks that
//! at construction.

mod affine_space;
mod ball1;
mod ball2;
mod ball_inf;
mod cartesian_product;
mod finite_set;
mod halfspace;
mod no_constraints;
mod rate_limited_box;
mod rectangle;
mod second_order_cone;
mod simplex;
mod sphere2;
mod zero;

pub use affine_space::AffineSpace;
pub use ball1::Ball1;
pub use ball2::Ball2;
pub use ball_inf::BallInf;
pub use cartesian_product::CartesianProduct;
pub use finite_set::FiniteSet;
pub use halfspace::Halfspace;
pub use no_constraints::NoConstraints;
pub use rate_limited_box::RateLimitedBox;
pub use rectangle::Rectangle;
pub use second_order_cone::SecondOrderCone;
pub use simplex::Simplex;
pub use sphere2::Sphere2;
pub use zero::Zero;

use crate::SolverError;

/// A closed set onto which points can be projected.
///
/// `Send` so that an optimizer holding boxed sets can move to a server thread.
pub trait Constraint: Send {
    /// Replaces `x` by a closest point of the set (the unique one for convex sets).
    fn project(&self, x: &mut [f64]);
    /// Whether the set is convex (the ALM needs a convex `C`).
    fn is_convex(&self) -> bool;
    /// Whether the set is bounded (the ALM keeps its multipliers in a compact convex `Y`).
    fn is_bounded(&self) -> bool;
    /// The length of the vectors in the set, or `None` when the set takes any length.
    fn dimension(&self) -> Option<usize>;
    /// Whether the set is a product of intervals, so that its projection acts on each entry
    /// alone (then each constraint of `F1 ∈ C` can have its own penalty).
    fn is_separable(&self) -> bool {
        false
    }
    /// Lets a set whose shape depends on the parameter p read it (e.g. [`RateLimitedBox`]'s
    /// previous input). [`Optimizer::solve`](crate::Optimizer::solve) calls it on U with the
    /// solve's p before the first projection; by default it does nothing. Must not allocate
    /// after the first call.
    fn bind_parameter(&mut self, _p: &[f64]) -> Result<(), SolverError> {
        Ok(())
    }
    /// How many leading entries of p [`bind_parameter`](Self::bind_parameter) reads (0: none);
    /// [`Optimizer::new`](crate::Optimizer::new) checks it against the problem's n_p.
    fn parameter_len(&self) -> usize {
        0
    }
}

/// Checks a scalar set parameter: finite and > 0.
pub(crate) fn check_positive(field: &'static str, value: f64) -> Result<f64, SolverError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(SolverError::InvalidSettings {
            field,
            value,
            expected: "a finite number > 0",
        })
    }
}

/// Checks the parameters of a ball or sphere: radius finite and > 0, center (if any) finite and non-empty.
pub(crate) fn check_radius_center(
    fields: [&'static str; 2],
    radius: f64,
    center: Option<&[f64]>,
) -> Result<(), SolverError> {
    check_positive(fields[0], radius)?;
    center.map_or(Ok(()), |c| check_finite_vec(fields[1], c))
}

/// Checks that every entry of a vector parameter is finite and that it is not empty.
pub(crate) fn check_finite_vec(field: &'static str, v: &[f64]) -> Result<(), SolverError> {
    if v.is_empty() {
        return Err(SolverError::InvalidSettings {
            field,
            value: 0.0,
            expected: "a non-empty vector (value is its length)",
        });
    }
    match v.iter().find(|x| !x.is_finite()) {
        Some(&bad) => Err(SolverError::InvalidSettings {
            field,
            value: bad,
            expected: "finite entries",
        }),
        None => Ok(()),
    }
}

/// Euclidean distance squared between `x` and `center` (origin when `None`).
#[inline]
pub(crate) fn dist_sq(x: &[f64], center: Option<&[f64]>) -> f64 {
    match center {
        Some(c) => x.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum(),
        None => x.iter().map(|a| a * a).sum(),
    }
}

#[cfg(test)]
pub(crate) mod testing {
    //! A small deterministic RNG and checks shared by the projection property tests.

    /// xorshift64* — enough randomness for property tests, and reproducible.
    pub struct Rng(u64);

    impl Rng {
        pub fn new(seed: u64) -> Self {
            Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
        }
        pub fn next_u64(&mut self) -> u64 {
            let mut x = self.0;
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            self.0 = x;
            x.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        /// Uniform in [lo, hi).
        pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            let unit = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            lo + (hi - lo) * unit
        }
        pub fn vec(&mut self, n: usize, scale: f64) -> Vec<f64> {
            (0..n).map(|_| self.uniform(-scale, scale)).collect()
        }
    }

    pub fn dot(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    /// Checks a convex set's projection on random points: the result is in the set
    /// (`member`), projecting again changes nothing, and the variational inequality
    /// ⟨x − Πx, z − Πx⟩ ≤ tol holds for random members z.
    pub fn check_convex_projection(
        set: &dyn super::Constraint,
        n: usize,
        scale: f64,
        member: &dyn Fn(&[f64]) -> bool,
        seed: u64,
    ) {
        let mut rng = Rng::new(seed);
        let members: Vec<Vec<f64>> = (0..20)
            .map(|_| {
                let mut z = rng.vec(n, scale);
                set.project(&mut z);
                assert!(member(&z), "projection left the set: {z:?}");
                z
            })
            .collect();
        for _ in 0..200 {
            let x = rng.vec(n, scale);
            let mut px = x.clone();
            set.project(&mut px);
            assert!(member(&px), "projection of {x:?} not in the set: {px:?}");
            let mut ppx = px.clone();
            set.project(&mut ppx);
            for (a, b) in px.iter().zip(&ppx) {
                assert!(
                    (a - b).abs() <= 1e-9 * (1.0 + a.abs()),
                    "not idempotent at {x:?}"
                );
            }
            let r: Vec<f64> = x.iter().zip(&px).map(|(a, b)| a - b).collect();
            for z in &members {
                let d: Vec<f64> = z.iter().zip(&px).map(|(a, b)| a - b).collect();
                let vi = dot(&r, &d);
                assert!(
                    vi <= 1e-9 * (1.0 + scale * scale),
                    "variational inequality {vi} at {x:?}, z = {z:?}"
                );
            }
        }
    }
}
