//! Simplices {x : x ≥ 0, Σx = α}.

use super::{check_positive, Constraint};
use crate::SolverError;

/// The simplex {x : x ≥ 0, Σ x_i = alpha} (any dimension ≥ 1).
#[derive(Clone, Copy, Debug)]
pub struct Simplex {
    alpha: f64,
}

impl Simplex {
    /// A simplex of size `alpha`, finite and > 0.
    pub fn new(alpha: f64) -> Result<Self, SolverError> {
        Ok(Simplex {
            alpha: check_positive("Simplex.alpha", alpha)?,
        })
    }
}

/// θ with Σ max(v_i − θ, 0) = alpha, by Michelot's algorithm (no sorting, no scratch); it
/// stops once the active set does not shrink, as the 1-norm ball's threshold does, so that a
/// tie rounded both ways cannot make it cycle (it did for (0.1, 0.1, 0.6) and alpha = 0.5).
fn simplex_threshold(v: &[f64], alpha: f64) -> f64 {
    let mut count = v.len();
    let mut theta = (v.iter().sum::<f64>() - alpha) / count as f64;
    loop {
        let (mut sum, mut active) = (0.0, 0usize);
        for &a in v.iter().filter(|&&a| a > theta) {
            sum += a;
            active += 1;
        }
        if active >= count || active == 0 {
            return theta;
        }
        count = active;
        theta = (sum - alpha) / count as f64;
    }
}

impl Constraint for Simplex {
    fn project(&self, x: &mut [f64]) {
        if x.is_empty() {
            return;
        }
        let theta = simplex_threshold(x, self.alpha);
        x.iter_mut().for_each(|v| *v = (*v - theta).max(0.0));
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        true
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
        let s = Simplex::new(2.5).unwrap();
        let member =
            |z: &[f64]| z.iter().all(|&v| v >= 0.0) && (z.iter().sum::<f64>() - 2.5).abs() <= 1e-12;
        check_convex_projection(&s, 6, 4.0, &member, 12);
        let mut x = [0.2, 0.3];
        Simplex::new(1.0).unwrap().project(&mut x);
        assert!((x[0] - 0.45).abs() < 1e-15 && (x[1] - 0.55).abs() < 1e-15);
    }

    #[test]
    fn invalid_alpha_is_rejected() {
        assert!(matches!(
            Simplex::new(0.0),
            Err(SolverError::InvalidSettings {
                field: "Simplex.alpha",
                ..
            })
        ));
    }
}
