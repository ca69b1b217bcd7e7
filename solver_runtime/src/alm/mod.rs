//! The penalty / augmented Lagrangian outer loop (Sopasakis, Fresk, Patrinos, IFAC 2020).
//!
//! Each outer iteration minimises, with PANOC over U, the augmented cost
//! ψ(u) = f(u) + c/2 · dist²_C(F1(u) + y/c) + c/2 · ‖F2(u)‖²,
//! then updates the multipliers y⁺ = Π_Y(y + c (F1(u) − Π_C(F1(u) + y/c))) and, when the
//! constraint violation did not decrease enough, the penalty c.

mod augmented;
mod optimizer;

pub use optimizer::{AlmSets, Optimizer};
