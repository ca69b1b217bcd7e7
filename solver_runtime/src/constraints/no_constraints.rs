//! The whole space.

use super::Constraint;

/// ℝⁿ: projection does nothing.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoConstraints;

impl NoConstraints {
    /// The whole space, of any dimension.
    pub fn new() -> Self {
        NoConstraints
    }
}

impl Constraint for NoConstraints {
    fn project(&self, _x: &mut [f64]) {}
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        false
    }
    fn dimension(&self) -> Option<usize> {
        None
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
    fn projection_is_identity() {
        let mut x = [1.0, -2.0, 3.5];
        NoConstraints::new().project(&mut x);
        assert_eq!(x, [1.0, -2.0, 3.5]);
        check_convex_projection(&NoConstraints::new(), 4, 10.0, &|_| true, 1);
    }
}
