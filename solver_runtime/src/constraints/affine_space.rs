//! Affine spaces {x : A x = b}.

use super::{check_finite_vec, Constraint};
use crate::SolverError;

/// The affine space {x : A x = b}, A of full row rank.
///
/// At construction the rows of A are orthonormalised (Gram–Schmidt, twice for accuracy) into
/// Q with the same row space, and b transformed to d so that {Ax = b} = {Qx = d}. The
/// projection x ← x − Qᵀ(Qx − d) can then be applied row by row, in place, without scratch.
#[derive(Clone, Debug)]
pub struct AffineSpace {
    q: Vec<f64>,
    d: Vec<f64>,
    n: usize,
}

impl AffineSpace {
    /// `a` is A row-major with `b.len()` rows; A must have full row rank.
    pub fn new(a: Vec<f64>, b: Vec<f64>) -> Result<Self, SolverError> {
        check_finite_vec("AffineSpace.b", &b)?;
        check_finite_vec("AffineSpace.a", &a)?;
        let m = b.len();
        let n = a.len() / m;
        if n * m != a.len() || n < m {
            return Err(SolverError::DimensionMismatch {
                what: "AffineSpace.a (row-major, b.len() rows of at least b.len() columns)",
                expected: m * n.max(m),
                got: a.len(),
            });
        }
        let mut q = a;
        let mut d = b;
        for i in 0..m {
            let row_norm = q[i * n..(i + 1) * n]
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt();
            for _pass in 0..2 {
                for j in 0..i {
                    let (done, rest) = q.split_at_mut(i * n);
                    let qj = &done[j * n..(j + 1) * n];
                    let qi = &mut rest[..n];
                    let r: f64 = qi.iter().zip(qj).map(|(x, y)| x * y).sum();
                    qi.iter_mut().zip(qj).for_each(|(x, y)| *x -= r * y);
                    d[i] -= r * d[j];
                }
            }
            let qi = &mut q[i * n..(i + 1) * n];
            let nu = qi.iter().map(|v| v * v).sum::<f64>().sqrt();
            if nu <= 1e-10 * row_norm {
                return Err(SolverError::InvalidSettings {
                    field: "AffineSpace.a",
                    value: i as f64,
                    expected: "linearly independent rows (value is the first dependent row)",
                });
            }
            qi.iter_mut().for_each(|v| *v /= nu);
            d[i] /= nu;
        }
        Ok(AffineSpace { q, d, n })
    }
}

impl Constraint for AffineSpace {
    fn project(&self, x: &mut [f64]) {
        // Rows of Q are orthonormal, so removing one component leaves the others unchanged.
        for (qi, &di) in self.q.chunks_exact(self.n).zip(&self.d) {
            let s = x.iter().zip(qi).map(|(a, b)| a * b).sum::<f64>() - di;
            x.iter_mut().zip(qi).for_each(|(v, a)| *v -= s * a);
        }
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        false
    }
    fn dimension(&self) -> Option<usize> {
        Some(self.n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::testing::{check_convex_projection, dot};

    #[test]
    fn projection_properties() {
        let a = vec![1.0, 2.0, 0.0, -1.0, 0.5, 1.0, 1.0, 0.0, 3.0, 1.0, -1.0, 2.0];
        let b = vec![1.0, -2.0, 0.5];
        let set = AffineSpace::new(a.clone(), b.clone()).unwrap();
        let member = |x: &[f64]| {
            a.chunks(4)
                .zip(&b)
                .all(|(row, bi)| (dot(row, x) - bi).abs() <= 1e-10)
        };
        check_convex_projection(&set, 4, 5.0, &member, 17);
    }

    #[test]
    fn projection_of_a_point_onto_a_line() {
        // x + y = 2: the projection of the origin is (1, 1).
        let set = AffineSpace::new(vec![1.0, 1.0], vec![2.0]).unwrap();
        let mut x = [0.0, 0.0];
        set.project(&mut x);
        assert!((x[0] - 1.0).abs() < 1e-15 && (x[1] - 1.0).abs() < 1e-15);
    }

    #[test]
    fn invalid_matrices_are_rejected() {
        assert!(matches!(
            AffineSpace::new(vec![1.0, 2.0, 2.0, 4.0], vec![1.0, 2.0]),
            Err(SolverError::InvalidSettings {
                field: "AffineSpace.a",
                ..
            })
        ));
        assert!(matches!(
            AffineSpace::new(vec![1.0, 2.0, 3.0], vec![1.0, 2.0]),
            Err(SolverError::DimensionMismatch { .. })
        ));
    }
}
