//! Second-order cones {(z, t) : ‖z‖₂ ≤ α t}.

use super::{check_positive, Constraint};
use crate::SolverError;

/// The cone {(z, t) : ‖z‖₂ ≤ alpha·t}, `t` being the last entry (any dimension ≥ 1).
#[derive(Clone, Copy, Debug)]
pub struct SecondOrderCone {
    alpha: f64,
}

impl SecondOrderCone {
    /// A second-order cone with slope `alpha`, finite and > 0.
    pub fn new(alpha: f64) -> Result<Self, SolverError> {
        Ok(SecondOrderCone {
            alpha: check_positive("SecondOrderCone.alpha", alpha)?,
        })
    }
}

impl Constraint for SecondOrderCone {
    fn project(&self, x: &mut [f64]) {
        let Some((t, z)) = x.split_last_mut() else {
            return;
        };
        let a = self.alpha;
        let nz = z.iter().map(|v| v * v).sum::<f64>().sqrt();
        if nz <= a * *t {
            return;
        }
        if a * nz <= -*t {
            // In the polar cone: the apex is closest.
            z.fill(0.0);
            *t = 0.0;
            return;
        }
        // Onto the boundary ray through (α z/‖z‖, 1).
        let beta = (a * nz + *t) / (a * a + 1.0);
        let s = a * beta / nz;
        z.iter_mut().for_each(|v| *v *= s);
        *t = beta;
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        false
    }
    fn dimension(&self) -> Option<usize> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::check_convex_projection;

    #[test]
    fn projection_properties() {
        for (alpha, seed) in [(1.0, 14), (0.3, 15), (2.5, 16)] {
            let k = SecondOrderCone::new(alpha).unwrap();
            let member = |x: &[f64]| {
                let (t, z) = x.split_last().unwrap();
                z.iter().map(|v| v * v).sum::<f64>().sqrt() <= alpha * t + 1e-12
            };
            check_convex_projection(&k, 4, 3.0, &member, seed);
        }
        let mut x = [0.0, -1.0];
        SecondOrderCone::new(1.0).unwrap().project(&mut x);
        assert_eq!(x, [0.0, 0.0]);
    }

    #[test]
    fn invalid_alpha_is_rejected() {
        assert!(matches!(
            SecondOrderCone::new(f64::NAN),
            Err(SolverError::InvalidSettings {
                field: "SecondOrderCone.alpha",
                ..
            })
        ));
    }
}
