//! Halfspaces {x : ⟨normal, x⟩ ≤ offset}.

use super::{check_finite_vec, Constraint};
use crate::SolverError;

/// The halfspace {x : ⟨normal, x⟩ ≤ offset}.
#[derive(Clone, Debug)]
pub struct Halfspace {
    normal: Vec<f64>,
    offset: f64,
    normal_sq: f64,
}

impl Halfspace {
    /// A halfspace; the normal must be finite and nonzero, the offset finite.
    pub fn new(normal: Vec<f64>, offset: f64) -> Result<Self, SolverError> {
        check_finite_vec("Halfspace.normal", &normal)?;
        let normal_sq: f64 = normal.iter().map(|a| a * a).sum();
        if normal_sq == 0.0 || !normal_sq.is_finite() {
            return Err(SolverError::InvalidSettings {
                field: "Halfspace.normal",
                value: normal_sq,
                expected: "a nonzero vector of moderate size (value is its squared norm)",
            });
        }
        if !offset.is_finite() {
            return Err(SolverError::InvalidSettings {
                field: "Halfspace.offset",
                value: offset,
                expected: "a finite number",
            });
        }
        Ok(Halfspace {
            normal,
            offset,
            normal_sq,
        })
    }
}

impl Constraint for Halfspace {
    fn project(&self, x: &mut [f64]) {
        let excess: f64 = x.iter().zip(&self.normal).map(|(a, b)| a * b).sum::<f64>() - self.offset;
        if excess > 0.0 {
            let s = excess / self.normal_sq;
            x.iter_mut()
                .zip(&self.normal)
                .for_each(|(v, a)| *v -= s * a);
        }
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        false
    }
    fn dimension(&self) -> Option<usize> {
        Some(self.normal.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::{check_convex_projection, dot};

    #[test]
    fn projection_properties() {
        let a = vec![1.0, -2.0, 0.5];
        let h = Halfspace::new(a.clone(), 0.7).unwrap();
        check_convex_projection(&h, 3, 5.0, &|z| dot(z, &a) <= 0.7 + 1e-12, 11);
        let mut x = [2.0, 0.0, 0.0];
        Halfspace::new(vec![1.0, 0.0, 0.0], 1.0)
            .unwrap()
            .project(&mut x);
        assert_eq!(x, [1.0, 0.0, 0.0]);
    }

    #[test]
    fn zero_normal_is_rejected() {
        assert!(matches!(
            Halfspace::new(vec![0.0, 0.0], 1.0),
            Err(SolverError::InvalidSettings {
                field: "Halfspace.normal",
                ..
            })
        ));
        assert!(matches!(
            Halfspace::new(vec![1.0], f64::NAN),
            Err(SolverError::InvalidSettings {
                field: "Halfspace.offset",
                ..
            })
        ));
    }
}
