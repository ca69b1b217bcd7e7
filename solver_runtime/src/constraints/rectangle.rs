//! Boxes {x : xmin ≤ x ≤ xmax}.

use super::Constraint;
use crate::SolverError;

/// The box {x : xmin ≤ x ≤ xmax}; bounds may be ±∞ and either side may be absent.
#[derive(Clone, Debug)]
pub struct Rectangle {
    xmin: Option<Vec<f64>>,
    xmax: Option<Vec<f64>>,
}

impl Rectangle {
    /// A box; `xmin[i]` may be −∞ and `xmax[i]` +∞, but `xmin[i] ≤ xmax[i]` and no NaN.
    pub fn new(xmin: Option<Vec<f64>>, xmax: Option<Vec<f64>>) -> Result<Self, SolverError> {
        if let (Some(lo), Some(hi)) = (&xmin, &xmax) {
            if lo.len() != hi.len() {
                return Err(SolverError::DimensionMismatch {
                    what: "Rectangle.xmax (must match xmin)",
                    expected: lo.len(),
                    got: hi.len(),
                });
            }
            if let Some((&l, _)) = lo.iter().zip(hi).find(|(l, h)| l > h) {
                return Err(SolverError::InvalidSettings {
                    field: "Rectangle.xmin",
                    value: l,
                    expected: "xmin[i] <= xmax[i] for every i",
                });
            }
        }
        if let Some(&l) = xmin
            .iter()
            .flatten()
            .find(|l| l.is_nan() || **l == f64::INFINITY)
        {
            return Err(SolverError::InvalidSettings {
                field: "Rectangle.xmin",
                value: l,
                expected: "numbers < +inf (-inf allowed)",
            });
        }
        if let Some(&h) = xmax
            .iter()
            .flatten()
            .find(|h| h.is_nan() || **h == f64::NEG_INFINITY)
        {
            return Err(SolverError::InvalidSettings {
                field: "Rectangle.xmax",
                value: h,
                expected: "numbers > -inf (+inf allowed)",
            });
        }
        Ok(Rectangle { xmin, xmax })
    }
}

impl Constraint for Rectangle {
    fn project(&self, x: &mut [f64]) {
        match (&self.xmin, &self.xmax) {
            (Some(lo), Some(hi)) => {
                for ((v, &l), &h) in x.iter_mut().zip(lo).zip(hi) {
                    *v = v.max(l).min(h);
                }
            }
            (Some(lo), None) => {
                for (v, &l) in x.iter_mut().zip(lo) {
                    *v = v.max(l);
                }
            }
            (None, Some(hi)) => {
                for (v, &h) in x.iter_mut().zip(hi) {
                    *v = v.min(h);
                }
            }
            (None, None) => {}
        }
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        [&self.xmin, &self.xmax]
            .iter()
            .all(|b| b.as_ref().is_some_and(|b| b.iter().all(|v| v.is_finite())))
    }
    fn dimension(&self) -> Option<usize> {
        self.xmin.as_ref().or(self.xmax.as_ref()).map(Vec::len)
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
    fn projection_properties_with_infinite_bounds() {
        let lo = vec![-1.0, f64::NEG_INFINITY, 0.5, -2.0];
        let hi = vec![1.0, 3.0, f64::INFINITY, -2.0];
        let r = Rectangle::new(Some(lo.clone()), Some(hi.clone())).unwrap();
        let member = |z: &[f64]| {
            z.iter()
                .zip(&lo)
                .zip(&hi)
                .all(|((v, l), h)| l <= v && v <= h)
        };
        check_convex_projection(&r, 4, 5.0, &member, 3);
        let mut x = [2.0, 7.0, -1.0, 0.0];
        r.project(&mut x);
        assert_eq!(x, [1.0, 3.0, 0.5, -2.0]);
        assert_eq!(r.dimension(), Some(4));
    }

    #[test]
    fn one_sided() {
        let r = Rectangle::new(None, Some(vec![0.0, 1.0])).unwrap();
        let mut x = [0.5, -4.0];
        r.project(&mut x);
        assert_eq!(x, [0.0, -4.0]);
        let r = Rectangle::new(Some(vec![0.0, 1.0]), None).unwrap();
        let mut x = [0.5, -4.0];
        r.project(&mut x);
        assert_eq!(x, [0.5, 1.0]);
    }

    #[test]
    fn invalid_bounds_are_rejected() {
        assert!(matches!(
            Rectangle::new(Some(vec![0.0]), Some(vec![1.0, 2.0])),
            Err(SolverError::DimensionMismatch {
                expected: 1,
                got: 2,
                ..
            })
        ));
        assert!(matches!(
            Rectangle::new(Some(vec![3.0]), Some(vec![1.0])),
            Err(SolverError::InvalidSettings {
                field: "Rectangle.xmin",
                ..
            })
        ));
        assert!(matches!(
            Rectangle::new(Some(vec![f64::NAN]), None),
            Err(SolverError::InvalidSettings {
                field: "Rectangle.xmin",
                ..
            })
        ));
        assert!(matches!(
            Rectangle::new(None, Some(vec![f64::NEG_INFINITY])),
            Err(SolverError::InvalidSettings {
                field: "Rectangle.xmax",
                ..
            })
        ));
    }
}
