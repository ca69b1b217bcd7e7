//! Infinity-norm balls.

use super::{check_radius_center, Constraint};
use crate::SolverError;

/// The ball {x : ‖x − center‖∞ ≤ radius} (center `None` = origin, any dimension).
#[derive(Clone, Debug)]
pub struct BallInf {
    center: Option<Vec<f64>>,
    radius: f64,
}

impl BallInf {
    /// An infinity-norm ball; the radius must be finite and > 0, the center finite.
    pub fn new(center: Option<Vec<f64>>, radius: f64) -> Result<Self, SolverError> {
        check_radius_center(
            ["BallInf.radius", "BallInf.center"],
            radius,
            center.as_deref(),
        )?;
        Ok(BallInf { center, radius })
    }
}

impl Constraint for BallInf {
    fn project(&self, x: &mut [f64]) {
        let r = self.radius;
        match &self.center {
            Some(c) => {
                for (v, &ci) in x.iter_mut().zip(c) {
                    *v = v.max(ci - r).min(ci + r);
                }
            }
            None => x.iter_mut().for_each(|v| *v = v.max(-r).min(r)),
        }
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        true
    }
    fn dimension(&self) -> Option<usize> {
        self.center.as_ref().map(Vec::len)
    }
    fn is_separable(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::check_convex_projection;

    #[test]
    fn projection_properties() {
        let c = vec![1.0, -2.0, 0.5, 0.0];
        let b = BallInf::new(Some(c.clone()), 0.5).unwrap();
        let member = |z: &[f64]| {
            z.iter()
                .zip(&c)
                .all(|(v, ci)| (v - ci).abs() <= 0.5 + 1e-12)
        };
        check_convex_projection(&b, 4, 3.0, &member, 6);
        let b0 = BallInf::new(None, 2.0).unwrap();
        check_convex_projection(&b0, 3, 5.0, &|z| z.iter().all(|v| v.abs() <= 2.0), 7);
    }

    #[test]
    fn invalid_parameters_are_rejected() {
        assert!(matches!(
            BallInf::new(None, f64::INFINITY),
            Err(SolverError::InvalidSettings {
                field: "BallInf.radius",
                ..
            })
        ));
    }
}
