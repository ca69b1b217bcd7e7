//! The set {0}.

use super::Constraint;

/// The single point 0 (of any dimension).
#[derive(Clone, Copy, Debug, Default)]
pub struct Zero;

impl Zero {
    /// The set {0}.
    pub fn new() -> Self {
        Zero
    }
}

impl Constraint for Zero {
    fn project(&self, x: &mut [f64]) {
        x.fill(0.0);
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        true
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
    fn projects_to_origin() {
        check_convex_projection(&Zero::new(), 3, 5.0, &|z| z.iter().all(|&v| v == 0.0), 2);
    }
}
