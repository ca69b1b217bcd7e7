//! Euclidean balls.

use super::{check_radius_center, dist_sq, Constraint};
use crate::SolverError;

/// The ball {x : ‖x − center‖₂ ≤ radius} (center `None` = origin, any dimension).
#[derive(Clone, Debug)]
pub struct Ball2 {
    center: Option<Vec<f64>>,
    radius: f64,
}

impl Ball2 {
    /// A Euclidean ball; the radius must be finite and > 0, the center finite.
    pub fn new(center: Option<Vec<f64>>, radius: f64) -> Result<Self, SolverError> {
        check_radius_center(["Ball2.radius", "Ball2.center"], radius, center.as_deref())?;
        Ok(Ball2 { center, radius })
    }
}

impl Constraint for Ball2 {
    fn project(&self, x: &mut [f64]) {
        let d = dist_sq(x, self.center.as_deref()).sqrt();
        if d <= self.radius {
            return;
        }
        let s = self.radius / d;
        match &self.center {
            Some(c) => {
                for (v, &ci) in x.iter_mut().zip(c) {
                    *v = ci + s * (*v - ci);
                }
            }
            None => x.iter_mut().for_each(|v| *v *= s),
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::check_convex_projection;

    #[test]
    fn projection_properties() {
        let c = vec![1.0, -2.0, 0.5];
        let b = Ball2::new(Some(c.clone()), 1.5).unwrap();
        let member = |z: &[f64]| dist_sq(z, Some(&c)).sqrt() <= 1.5 + 1e-12;
        check_convex_projection(&b, 3, 5.0, &member, 4);
        let b0 = Ball2::new(None, 0.7).unwrap();
        check_convex_projection(&b0, 5, 3.0, &|z| dist_sq(z, None).sqrt() <= 0.7 + 1e-12, 5);
        let mut x = [3.0, 4.0];
        Ball2::new(None, 1.0).unwrap().project(&mut x);
        assert!((x[0] - 0.6).abs() < 1e-15 && (x[1] - 0.8).abs() < 1e-15);
    }

    #[test]
    fn invalid_parameters_are_rejected() {
        assert!(matches!(
            Ball2::new(None, 0.0),
            Err(SolverError::InvalidSettings {
                field: "Ball2.radius",
                ..
            })
        ));
        assert!(matches!(
            Ball2::new(Some(vec![f64::NAN]), 1.0),
            Err(SolverError::InvalidSettings {
                field: "Ball2.center",
                ..
            })
        ));
    }
}
