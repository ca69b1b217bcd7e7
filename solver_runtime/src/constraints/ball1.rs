//! 1-norm balls.

use super::{check_radius_center, Constraint};
use crate::SolverError;

/// The ball {x : ‖x − center‖₁ ≤ radius} (center `None` = origin, any dimension).
#[derive(Clone, Debug)]
pub struct Ball1 {
    center: Option<Vec<f64>>,
    radius: f64,
}

impl Ball1 {
    /// A 1-norm ball; the radius must be finite and > 0, the center finite.
    pub fn new(center: Option<Vec<f64>>, radius: f64) -> Result<Self, SolverError> {
        check_radius_center(["Ball1.radius", "Ball1.center"], radius, center.as_deref())?;
        Ok(Ball1 { center, radius })
    }
}

/// Soft threshold θ ≥ 0 with Σ max(|v_i| − θ, 0) = r, for Σ|v_i| > r.
///
/// Michelot's algorithm: θ only grows and the active set only shrinks, so it ends in at most
/// n passes and needs no sorting and no scratch memory. In floating point θ can come out one
/// ulp lower when an entry ties with it, re-admitting that entry: the loop stops as soon as
/// the active set does not shrink (`>=`, not `==`), else it could alternate between two sets
/// for ever (it did, e.g. for (−0.7, −0.5, −0.1) and r = 1).
pub(crate) fn l1_threshold(v: &[f64], r: f64) -> f64 {
    let mut count = v.len();
    let mut theta = (v.iter().map(|a| a.abs()).sum::<f64>() - r) / count as f64;
    loop {
        let (mut sum, mut active) = (0.0, 0usize);
        for a in v.iter().map(|a| a.abs()).filter(|&a| a > theta) {
            sum += a;
            active += 1;
        }
        if active >= count || active == 0 {
            return theta;
        }
        count = active;
        theta = (sum - r) / count as f64;
    }
}

impl Constraint for Ball1 {
    fn project(&self, x: &mut [f64]) {
        if x.is_empty() {
            return;
        }
        if let Some(c) = &self.center {
            x.iter_mut().zip(c).for_each(|(v, ci)| *v -= ci);
        }
        if x.iter().map(|a| a.abs()).sum::<f64>() > self.radius {
            let theta = l1_threshold(x, self.radius);
            for v in x.iter_mut() {
                *v = v.signum() * (v.abs() - theta).max(0.0);
            }
        }
        if let Some(c) = &self.center {
            x.iter_mut().zip(c).for_each(|(v, ci)| *v += ci);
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
        let c = vec![1.0, -2.0, 0.5, 0.0, 3.0];
        let b = Ball1::new(Some(c.clone()), 1.3).unwrap();
        let member =
            |z: &[f64]| z.iter().zip(&c).map(|(v, ci)| (v - ci).abs()).sum::<f64>() <= 1.3 + 1e-12;
        check_convex_projection(&b, 5, 4.0, &member, 8);
        let b0 = Ball1::new(None, 1.0).unwrap();
        check_convex_projection(
            &b0,
            7,
            2.0,
            &|z| z.iter().map(|v| v.abs()).sum::<f64>() <= 1.0 + 1e-12,
            9,
        );
        let mut x = [2.0, 0.0];
        b0.project(&mut x);
        assert_eq!(x, [1.0, 0.0]);
    }

    #[test]
    fn invalid_parameters_are_rejected() {
        assert!(matches!(
            Ball1::new(None, -1.0),
            Err(SolverError::InvalidSettings {
                field: "Ball1.radius",
                ..
            })
        ));
    }
}
