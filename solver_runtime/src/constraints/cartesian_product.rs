//! Cartesian products of sets.

use super::Constraint;
use crate::SolverError;

/// A product of sets, part k acting on `x[end_{k-1}..end_k]` (segment end indices, increasing).
///
/// ```
/// use atrgen_runtime::constraints::{Ball2, CartesianProduct, Constraint, Rectangle};
/// # fn main() -> Result<(), atrgen_runtime::SolverError> {
/// let set = CartesianProduct::new()
///     .add(2, Box::new(Rectangle::new(Some(vec![0.0, 0.0]), Some(vec![1.0, 1.0]))?))?
///     .add(5, Box::new(Ball2::new(None, 1.0)?))?;
/// assert_eq!(set.dimension(), Some(5));
/// # Ok(()) }
/// ```
#[derive(Default)]
pub struct CartesianProduct {
    ends: Vec<usize>,
    parts: Vec<Box<dyn Constraint>>,
}

impl CartesianProduct {
    /// The empty product; add parts with [`add`](Self::add).
    pub fn new() -> Self {
        CartesianProduct::default()
    }

    /// Appends `set` acting on the entries from the previous end index up to `end` (exclusive).
    pub fn add(mut self, end: usize, set: Box<dyn Constraint>) -> Result<Self, SolverError> {
        let start = self.ends.last().copied().unwrap_or(0);
        if end <= start {
            return Err(SolverError::InvalidSettings {
                field: "CartesianProduct end index",
                value: end as f64,
                expected: "an index greater than the previous end index (or > 0 for the first)",
            });
        }
        if let Some(d) = set.dimension() {
            if d != end - start {
                return Err(SolverError::DimensionMismatch {
                    what: "CartesianProduct part",
                    expected: end - start,
                    got: d,
                });
            }
        }
        self.ends.push(end);
        self.parts.push(set);
        Ok(self)
    }
}

impl Constraint for CartesianProduct {
    fn project(&self, x: &mut [f64]) {
        let mut start = 0;
        for (&end, part) in self.ends.iter().zip(&self.parts) {
            let end = end.min(x.len());
            if start >= end {
                return;
            }
            part.project(&mut x[start..end]);
            start = end;
        }
    }
    fn is_convex(&self) -> bool {
        self.parts.iter().all(|p| p.is_convex())
    }
    fn is_bounded(&self) -> bool {
        self.parts.iter().all(|p| p.is_bounded())
    }
    fn dimension(&self) -> Option<usize> {
        Some(self.ends.last().copied().unwrap_or(0))
    }
    fn is_separable(&self) -> bool {
        self.parts.iter().all(|p| p.is_separable())
    }
    fn bind_parameter(&mut self, p: &[f64]) -> Result<(), SolverError> {
        self.parts
            .iter_mut()
            .try_for_each(|part| part.bind_parameter(p))
    }
    fn parameter_len(&self) -> usize {
        self.parts
            .iter()
            .map(|p| p.parameter_len())
            .max()
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::check_convex_projection;
    use crate::constraints::{Ball2, FiniteSet, NoConstraints, Rectangle};

    #[test]
    fn projection_acts_per_segment() {
        let set = CartesianProduct::new()
            .add(
                2,
                Box::new(Rectangle::new(Some(vec![0.0, 0.0]), Some(vec![1.0, 1.0])).unwrap()),
            )
            .unwrap()
            .add(4, Box::new(Ball2::new(None, 1.0).unwrap()))
            .unwrap()
            .add(5, Box::new(NoConstraints::new()))
            .unwrap();
        let member = |z: &[f64]| {
            z[..2].iter().all(|v| (0.0..=1.0).contains(v))
                && (z[2] * z[2] + z[3] * z[3]).sqrt() <= 1.0 + 1e-12
        };
        check_convex_projection(&set, 5, 3.0, &member, 18);
        let mut x = [2.0, -1.0, 3.0, 4.0, 7.0];
        set.project(&mut x);
        let expected = [1.0, 0.0, 0.6, 0.8, 7.0];
        assert!(
            x.iter().zip(&expected).all(|(a, b)| (a - b).abs() < 1e-15),
            "{x:?}"
        );
        assert!(set.is_convex());
        let nonconvex = CartesianProduct::new()
            .add(
                1,
                Box::new(FiniteSet::new(vec![vec![0.0], vec![1.0]]).unwrap()),
            )
            .unwrap();
        assert!(!nonconvex.is_convex());
    }

    #[test]
    fn bad_segments_are_rejected() {
        let r = CartesianProduct::new()
            .add(2, Box::new(NoConstraints::new()))
            .unwrap()
            .add(2, Box::new(NoConstraints::new()));
        assert!(matches!(
            r,
            Err(SolverError::InvalidSettings {
                field: "CartesianProduct end index",
                ..
            })
        ));
        let r =
            CartesianProduct::new().add(3, Box::new(Ball2::new(Some(vec![0.0; 2]), 1.0).unwrap()));
        assert!(matches!(
            r,
            Err(SolverError::DimensionMismatch {
                expected: 3,
                got: 2,
                ..
            })
        ));
    }
}
