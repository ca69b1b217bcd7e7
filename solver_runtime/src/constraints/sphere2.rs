//! Euclidean spheres (not convex).

use super::{check_radius_center, dist_sq, Constraint};
use crate::SolverError;

/// The sphere {x : ‖x − center‖₂ = radius} (center `None` = origin, any dimension).
#[derive(Clone, Debug)]
pub struct Sphere2 {
    center: Option<Vec<f64>>,
    radius: f64,
}

impl Sphere2 {
    /// A Euclidean sphere; the radius must be finite and > 0, the center finite.
    pub fn new(center: Option<Vec<f64>>, radius: f64) -> Result<Self, SolverError> {
        check_radius_center(
            ["Sphere2.radius", "Sphere2.center"],
            radius,
            center.as_deref(),
        )?;
        Ok(Sphere2 { center, radius })
    }
}

impl Constraint for Sphere2 {
    /// Radial projection; at the center every point of the sphere is closest, and the one
    /// along the first axis is returned.
    fn project(&self, x: &mut [f64]) {
        let c = self.center.as_deref();
        let d = dist_sq(x, c).sqrt();
        if d > 0.0 {
            let s = self.radius / d;
            match c {
                Some(c) => x
                    .iter_mut()
                    .zip(c)
                    .for_each(|(v, &ci)| *v = ci + s * (*v - ci)),
                None => x.iter_mut().for_each(|v| *v *= s),
            }
        } else {
            match c {
                Some(c) => x.iter_mut().zip(c).for_each(|(v, &ci)| *v = ci),
                None => x.fill(0.0),
            }
            if let Some(first) = x.first_mut() {
                *first += self.radius;
            }
        }
    }
    fn is_convex(&self) -> bool {
        false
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
    use crate::constraints::testing::Rng;

    #[test]
    fn projection_is_a_closest_point_of_the_sphere() {
        let c = vec![0.5, -1.0, 2.0];
        let s = Sphere2::new(Some(c.clone()), 2.0).unwrap();
        let mut rng = Rng::new(10);
        // Random points of the sphere, built independently of `project`.
        let members: Vec<Vec<f64>> = (0..300)
            .map(|_| {
                let d = rng.vec(3, 1.0);
                let n = dist_sq(&d, None).sqrt();
                d.iter().zip(&c).map(|(di, ci)| ci + 2.0 * di / n).collect()
            })
            .collect();
        for _ in 0..200 {
            let x = rng.vec(3, 5.0);
            let mut px = x.clone();
            s.project(&mut px);
            assert!((dist_sq(&px, Some(&c)).sqrt() - 2.0).abs() < 1e-12);
            let mut ppx = px.clone();
            s.project(&mut ppx);
            assert!(px.iter().zip(&ppx).all(|(a, b)| (a - b).abs() < 1e-12));
            let best = dist_sq(&x, Some(&px));
            for z in &members {
                assert!(best <= dist_sq(&x, Some(z)) + 1e-12);
            }
        }
        let mut at_center = c.clone();
        s.project(&mut at_center);
        assert_eq!(at_center, vec![2.5, -1.0, 2.0]);
        assert!(!s.is_convex());
    }
}
