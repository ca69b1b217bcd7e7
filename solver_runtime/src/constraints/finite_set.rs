//! Finite sets of points (not convex unless a single point).

use super::{check_finite_vec, Constraint};
use crate::SolverError;

/// A finite set of points of one dimension; projection picks the nearest (the first on ties).
#[derive(Clone, Debug)]
pub struct FiniteSet {
    points: Vec<f64>,
    dim: usize,
}

impl FiniteSet {
    /// The set of the given points; at least one, all finite and of one length ≥ 1.
    pub fn new(points: Vec<Vec<f64>>) -> Result<Self, SolverError> {
        let first = points.first().ok_or(SolverError::InvalidSettings {
            field: "FiniteSet.points",
            value: 0.0,
            expected: "at least one point (value is the number given)",
        })?;
        let dim = first.len();
        let mut flat = Vec::with_capacity(dim * points.len());
        for p in &points {
            if p.len() != dim {
                return Err(SolverError::DimensionMismatch {
                    what: "FiniteSet point (must match the first point)",
                    expected: dim,
                    got: p.len(),
                });
            }
            check_finite_vec("FiniteSet.points", p)?;
            flat.extend_from_slice(p);
        }
        Ok(FiniteSet { points: flat, dim })
    }
}

impl Constraint for FiniteSet {
    fn project(&self, x: &mut [f64]) {
        let mut best: Option<(f64, &[f64])> = None;
        for p in self.points.chunks_exact(self.dim) {
            let d: f64 = x.iter().zip(p).map(|(a, b)| (a - b) * (a - b)).sum();
            if best.map_or(true, |(bd, _)| d < bd) {
                best = Some((d, p));
            }
        }
        if let Some((_, p)) = best {
            x.iter_mut().zip(p).for_each(|(v, &pi)| *v = pi);
        }
    }
    fn is_convex(&self) -> bool {
        self.points.len() == self.dim
    }
    fn is_bounded(&self) -> bool {
        true
    }
    fn dimension(&self) -> Option<usize> {
        Some(self.dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::Rng;

    #[test]
    fn projection_matches_brute_force() {
        let mut rng = Rng::new(13);
        let pts: Vec<Vec<f64>> = (0..15).map(|_| rng.vec(3, 2.0)).collect();
        let set = FiniteSet::new(pts.clone()).unwrap();
        for _ in 0..500 {
            let x = rng.vec(3, 3.0);
            let mut px = x.clone();
            set.project(&mut px);
            let d = |p: &[f64]| -> f64 { x.iter().zip(p).map(|(a, b)| (a - b) * (a - b)).sum() };
            let brute = pts.iter().min_by(|a, b| d(a).total_cmp(&d(b))).unwrap();
            assert_eq!(&px, brute);
            let mut ppx = px.clone();
            set.project(&mut ppx);
            assert_eq!(px, ppx);
        }
        assert!(!set.is_convex());
        assert!(FiniteSet::new(vec![vec![1.0, 2.0]]).unwrap().is_convex());
    }

    #[test]
    fn invalid_points_are_rejected() {
        assert!(matches!(
            FiniteSet::new(vec![]),
            Err(SolverError::InvalidSettings {
                field: "FiniteSet.points",
                ..
            })
        ));
        assert!(matches!(
            FiniteSet::new(vec![vec![1.0], vec![1.0, 2.0]]),
            Err(SolverError::DimensionMismatch {
                expected: 1,
                got: 2,
                ..
            })
        ));
        assert!(matches!(
            FiniteSet::new(vec![vec![]]),
            Err(SolverError::InvalidSettings {
                field: "FiniteSet.points",
                ..
            })
        ));
    }
}
