//! PANOC (Stella, Themelis, Sopasakis, Patrinos, CDC 2017): projected gradient steps
//! accelerated by L-BFGS directions, or by the Gauss–Newton direction of a staged problem
//! (`gauss_newton`, `riccati`), globalised by a line search on the forward-backward envelope.

pub(crate) mod cache;
pub(crate) mod engine;
pub(crate) mod gauss_newton;
pub(crate) mod riccati;
mod riccati_sized;
