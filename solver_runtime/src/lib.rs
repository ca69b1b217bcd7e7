//! # atrgen_runtime
//!
//! The optimizer every atrgen-generated NMPC solver runs on: PANOC (Stella et al., CDC 2017)
//! inside a penalty / augmented Lagrangian outer loop (Sopasakis et al., "OpEn", IFAC 2020),
//! for
//!
//! ```text
//! min f(u, p)   s.t.   u ∈ U,   F1(u, p) ∈ C,   F2(u, p) = 0
//! ```
//!
//! with U any [`constraints::Constraint`] (nonconvex sets such as a sphere allowed), C convex.
//! The problem is given through [`ProblemFunctions`]; [`Optimizer::new`] validates the
//! [`Settings`] and the sets and allocates all memory once ([`Optimizer::cache_size_floats`]);
//! [`Optimizer::solve`] allocates nothing and never panics on bad numbers: it returns a
//! [`SolverError`], or a [`SolverStatus`] saying whether it converged. Only `std` is used.
//!
//! ```
//! use atrgen_runtime::constraints::Rectangle;
//! use atrgen_runtime::{Dimensions, ExitStatus, Optimizer, ProblemFunctions, Settings, SolverError};
//!
//! /// f(u) = (u0 - p0)² + (u1 - p1)², no F1 or F2.
//! struct Shift;
//! impl ProblemFunctions for Shift {
//!     fn dimensions(&self) -> Dimensions {
//!         Dimensions { n_u: 2, n_p: 2, n_f1: 0, n_f2: 0 }
//!     }
//!     fn constraints(&mut self, _: &[f64], _: &[f64], _: &mut [f64], _: &mut [f64]) -> Result<(), SolverError> {
//!         Ok(())
//!     }
//!     fn cost_gradient(&mut self, u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> Result<f64, SolverError> {
//!         g[0] = 2.0 * (u[0] - p[0]);
//!         g[1] = 2.0 * (u[1] - p[1]);
//!         Ok((u[0] - p[0]).powi(2) + (u[1] - p[1]).powi(2))
//!     }
//! }
//!
//! # fn main() -> Result<(), SolverError> {
//! let u_set = Box::new(Rectangle::new(Some(vec![-1.0, -1.0]), Some(vec![1.0, 1.0]))?);
//! let mut opt = Optimizer::new(Shift, u_set, None, Settings::default())?;
//! let mut u = [0.0, 0.0];
//! let status = opt.solve(&[3.0, 0.5], &mut u, None, None)?;
//! assert_eq!(status.exit_status, ExitStatus::Converged);
//! assert!((u[0] - 1.0).abs() < 1e-6 && (u[1] - 0.5).abs() < 1e-4);
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

mod alm;
pub mod constraints;
mod error;
mod lbfgs;
mod panoc;
mod problem;
mod settings;
mod status;

pub use alm::{AlmSets, Optimizer};
pub use constraints::Constraint;
pub use error::{check_len, SolverError};
pub use panoc::engine::PanocIterate;
pub use problem::{
    scale_penalty_weights, AugmentedWeights, Dimensions, ProblemFunctions, StageLayout, StageModel,
};
pub use settings::Settings;
pub use status::{ExitStatus, SolverStatus};
