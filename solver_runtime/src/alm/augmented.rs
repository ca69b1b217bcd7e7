//! The augmented cost ψ and its gradient: one `penalty_cost_gradient` call for a penalty-only
//! problem (n_f1 = 0); otherwise one `augmented_cost_gradient` call where the problem provides
//! it, else one `constraints` and one `cost_gradient` call. ψ's value alone: one
//! `cost_constraints` call where the problem provides it.

use crate::constraints::Constraint;
use crate::panoc::engine::Oracle;
use crate::panoc::gauss_newton::GaussNewton;
use crate::problem::{scale_penalty_weights, AugmentedWeights};
use crate::{ProblemFunctions, SolverError};

/// Buffers of the outer loop: F1 values, the F1 weights w1, the multipliers y, and F2.
#[derive(Debug)]
pub(crate) struct AlmCache {
    pub(crate) f1: Vec<f64>,
    pub(crate) w1: Vec<f64>,
    pub(crate) y: Vec<f64>,
    /// Per-constraint penalties of F1 (used when `per_constraint`), and each constraint's
    /// residual |F1 − Π_C(F1 + y/c)| after the previous outer iteration.
    pub(crate) c1: Vec<f64>,
    pub(crate) prev_r1: Vec<f64>,
    /// F2(u), scaled in place to the weights w2 = c F2 once its norm is taken.
    pub(crate) f2: Vec<f64>,
}

impl AlmCache {
    pub(crate) fn new(n_f1: usize, n_f2: usize) -> Self {
        AlmCache {
            f1: vec![0.0; n_f1],
            w1: vec![0.0; n_f1],
            y: vec![0.0; n_f1],
            c1: vec![0.0; n_f1],
            prev_r1: vec![0.0; n_f1],
            f2: vec![0.0; n_f2],
        }
    }

    pub(crate) fn floats(&self) -> usize {
        5 * self.f1.len() + self.f2.len()
    }
}

/// ψ for fixed (p, y, c).
pub(crate) struct AugmentedCost<'a, P> {
    pub(crate) problem: &'a mut P,
    pub(crate) p: &'a [f64],
    pub(crate) set_c: Option<&'a dyn Constraint>,
    /// Y when it is an exact-penalty weight (`Settings::exact_penalty`), else None.
    pub(crate) soft_y: Option<&'a dyn Constraint>,
    pub(crate) c: f64,
    /// Each F1 constraint's own penalty instead of `c` (separable C and Y only).
    pub(crate) c1: Option<&'a [f64]>,
    /// Each F1 constraint's penalty as used: `c1` when given, else n_f1 copies of `c` (for
    /// the fused evaluation, which takes one penalty per constraint).
    pub(crate) c1_all: &'a [f64],
    pub(crate) f1: &'a mut [f64],
    pub(crate) w1: &'a mut [f64],
    pub(crate) y: &'a [f64],
    pub(crate) f2: &'a mut [f64],
    /// (dist²_C(t), ‖F2‖²) of the last successful evaluation, whose weights are still in
    /// `w1` and `f2`: the outer loop reuses them when the inner solution was that point.
    pub(crate) last_terms: (f64, f64),
    /// The Gauss–Newton direction's buffers (`Settings::gauss_newton`), else None (L-BFGS).
    pub(crate) gauss_newton: Option<&'a mut GaussNewton>,
}

impl<P: ProblemFunctions> AugmentedCost<'_, P> {
    /// Evaluates the constraints at u and leaves the gradient weights in `w1` and `f2`:
    /// w1 = c (t − Π_C t) with t = F1 + y/c (which is also y + c(F1 − Π_C(F1 + y/c)), the
    /// multiplier update before Π_Y), and f2 = c F2. Returns (dist²_C(t), ‖F2‖²). `f1` is left
    /// holding t − Π_C t. With `soft_y`, w1 is projected onto Y and the first value is the one
    /// that makes c/2 · value the exact-penalty envelope.
    pub(crate) fn penalty_terms(&mut self, u: &[f64]) -> Result<(f64, f64), SolverError> {
        if self.f1.is_empty() && self.f2.is_empty() {
            return Ok((0.0, 0.0));
        }
        self.problem.constraints(u, self.p, self.f1, self.f2)?;
        self.terms_from_values()
    }

    /// The problem's stage model at u, with its rows' weights; false if it gives none or the
    /// model is incomplete there (`gauss_newton_weights`).
    fn fill_model(&mut self, gn: &mut GaussNewton, u: &[f64]) -> Result<bool, SolverError> {
        if !self.problem.stage_model(u, self.p, &mut gn.model)? {
            return Ok(false);
        }
        if !self.gauss_newton_weights(&gn.model.f1, &mut gn.t, &mut gn.w, &mut gn.weights1) {
            return Ok(false);
        }
        // F2's term c/2 ‖F2‖²: every row weighs c (an inactive max(0, ·) row has ∇F2 = 0).
        gn.weights2.fill(self.c);
        Ok(true)
    }

    /// `penalty_terms` once F1 and F2 at u are in `f1` and `f2`.
    fn terms_from_values(&mut self) -> Result<(f64, f64), SolverError> {
        let c = self.c;
        let mut dist_sq = 0.0;
        if let Some(set_c) = self.set_c {
            match self.c1 {
                Some(c1) => {
                    for ((t, &y), &ci) in self.f1.iter_mut().zip(self.y).zip(c1) {
                        *t += y / ci;
                    }
                }
                None => {
                    for (t, &y) in self.f1.iter_mut().zip(self.y) {
                        *t += y / c;
                    }
                }
            }
            self.w1.copy_from_slice(self.f1);
            set_c.project(self.w1);
            for (k, (w, t)) in self.w1.iter_mut().zip(self.f1.iter_mut()).enumerate() {
                let s = *t - *w;
                let ck = self.c1.map_or(c, |c1| c1[k]);
                dist_sq += ck / c * s * s;
                *w = ck * s;
                *t = s;
            }
            if let Some(set_y) = self.soft_y {
                // Soft F1 ∈ C: ψ's term is the Moreau envelope of the exact penalty σ_Y, whose
                // gradient weight is Π_Y(c s) and whose value is Σ w s − w²/(2c) (c/2 s²
                // wherever Π_Y leaves c s unchanged). Returned as the `dist_sq` with that value.
                set_y.project(self.w1);
                let mut term = 0.0;
                for (k, (&w, &s)) in self.w1.iter().zip(self.f1.iter()).enumerate() {
                    let ck = self.c1.map_or(c, |c1| c1[k]);
                    term += w * s - w * w / (2.0 * ck);
                }
                dist_sq = 2.0 * term / c;
            }
        }
        let f2_sq = scale_penalty_weights(c, self.f2);
        check_terms(dist_sq, f2_sq)?;
        self.last_terms = (dist_sq, f2_sq);
        Ok((dist_sq, f2_sq))
    }
}

impl<P> AugmentedCost<'_, P> {
    /// For the Gauss–Newton direction's reuse test: the rows' weights at the point just
    /// evaluated (`f1` holds s = t − Π_C t, `w1` the weights, clipped to Y with the exact penalty).
    fn note_weights(&mut self) {
        let Some(gn) = self.gauss_newton.as_deref_mut() else {
            return;
        };
        let mut complete = true;
        let rows = gn
            .noted_weights1
            .iter_mut()
            .zip(self.f1.iter())
            .zip(self.w1.iter());
        for (((omega, &s), &w), &c) in rows.zip(self.c1_all) {
            *omega = if s == 0.0 { 0.0 } else { c };
            complete &= self.soft_y.is_none() || w == c * s;
        }
        gn.noted_complete = complete;
        // f2 holds c·F2 here: nonzero exactly where F2 is.
        for (active, &f2) in gn.noted_active2.iter_mut().zip(self.f2.iter()) {
            *active = f2 != 0.0;
        }
    }

    /// The weight of every F1 row in the Gauss–Newton model, from F1 at the model's point
    /// (`f1`): c_k where the row's penalty term c_k/2 · dist²(t, C) is curved (t = F1 + y/c_k
    /// outside C), 0 where it is flat (t in C). C and Y are boxes (checked by `Optimizer::new`).
    ///
    /// Returns false where the model would miss curvature: with the exact penalty, a row whose
    /// weight c_k·s Y clips has the term σ·F1, linear in F1 but with σ up to the penalty weight
    /// (1e5 on the band) times F1's own curvature, which Gauss–Newton drops. There the
    /// direction is L-BFGS's, which learns that curvature (on the binding instances the model
    /// without it led one unreachable start in 240 to another local solution, 0.9 mm above
    /// the least violation).
    fn gauss_newton_weights(
        &self,
        f1: &[f64],
        t: &mut [f64],
        w: &mut [f64],
        weights: &mut [f64],
    ) -> bool {
        let Some(set_c) = self.set_c else {
            weights.fill(0.0);
            return true;
        };
        for (((ti, &fi), &yi), &ci) in t.iter_mut().zip(f1).zip(self.y).zip(self.c1_all) {
            *ti = fi + yi / ci;
        }
        w.copy_from_slice(t);
        set_c.project(w);
        for (((wi, &ti), &ci), omega) in w
            .iter_mut()
            .zip(t.iter())
            .zip(self.c1_all)
            .zip(weights.iter_mut())
        {
            let s = ti - *wi;
            *omega = if s == 0.0 { 0.0 } else { ci };
            *wi = ci * s;
        }
        if let Some(set_y) = self.soft_y {
            t.copy_from_slice(w);
            set_y.project(w);
            if w != t {
                return false;
            }
        }
        true
    }
}

fn check_terms(dist_sq: f64, f2_sq: f64) -> Result<(), SolverError> {
    if dist_sq.is_finite() && f2_sq.is_finite() {
        Ok(())
    } else {
        Err(SolverError::NotFiniteComputation {
            what: "constraints",
        })
    }
}

impl<P: ProblemFunctions> Oracle for AugmentedCost<'_, P> {
    fn has_newton_direction(&self) -> bool {
        self.gauss_newton.is_some()
    }

    fn newton_direction(
        &mut self,
        u: &[f64],
        grad: &[f64],
        u_bar: &[f64],
        gamma: f64,
        d: &mut [f64],
    ) -> Result<bool, SolverError> {
        let Some(gn) = self.gauss_newton.take() else {
            return Ok(false);
        };
        gn.fix_inputs(u, grad, u_bar, gamma);
        let found = if gn.resting() || !gn.noted_complete {
            // A row at its exact-penalty bound at u (noted when ∇ψ(u) was evaluated): the model
            // would be incomplete, so it is not computed at all (L-BFGS's direction instead).
            Ok(false)
        } else if gn.direction_reusing(grad, self.c, d) {
            Ok(true)
        } else {
            self.fill_model(gn, u)
                .map(|provided| provided && gn.direction(grad, self.c, d))
        };
        self.gauss_newton = Some(gn);
        found
    }

    fn newton_step_taken(&mut self, newton: bool, whole: bool) {
        if let Some(gn) = self.gauss_newton.as_deref_mut() {
            gn.step_taken(newton, whole);
        }
    }

    fn value(&mut self, u: &[f64]) -> Result<Option<(f64, f64)>, SolverError> {
        // The same f, F1 and F2 as the gradient evaluations, and ψ from them by the same
        // arithmetic (`terms_from_values`, `scale_penalty_weights`), so ψ(ū) does not depend on
        // which call computed it.
        let Some(f) = self.problem.cost_constraints(u, self.p, self.f1, self.f2)? else {
            return Ok(None);
        };
        // Without F1 (no C) this is the penalty form's c·F2 and ‖F2‖² alone.
        let (dist_sq, f2_sq) = self.terms_from_values()?;
        Ok(Some((f + 0.5 * self.c * (dist_sq + f2_sq), f)))
    }

    fn eval(&mut self, u: &[f64], grad: &mut [f64]) -> Result<(f64, f64), SolverError> {
        if self.f1.is_empty() && !self.f2.is_empty() {
            // Penalty only: one fused call (the rollout is computed once for f, F2 and ∇ψ).
            let (f, f2_sq) = self
                .problem
                .penalty_cost_gradient(u, self.p, self.c, self.f2, grad)?;
            check_terms(0.0, f2_sq)?;
            self.last_terms = (0.0, f2_sq);
            self.note_weights();
            return Ok((f + 0.5 * self.c * f2_sq, f));
        }
        if !self.f1.is_empty() {
            // One call for F1, F2, f and ∇ψ where the problem has it (box C and Y); the weights
            // it used are derived here again from F1, as the two-call path derives them.
            let weights = AugmentedWeights {
                y: self.y,
                c1: self.c1_all,
                c2: self.c,
                soft: self.soft_y.is_some(),
            };
            let fused = self
                .problem
                .augmented_cost_gradient(u, self.p, weights, self.f1, self.f2, grad)?;
            if let Some(f) = fused {
                let (dist_sq, f2_sq) = self.terms_from_values()?;
                self.note_weights();
                return Ok((f + 0.5 * self.c * (dist_sq + f2_sq), f));
            }
        }
        let (dist_sq, f2_sq) = self.penalty_terms(u)?;
        self.note_weights();
        let f = self
            .problem
            .cost_gradient(u, self.p, self.w1, self.f2, grad)?;
        Ok((f + 0.5 * self.c * (dist_sq + f2_sq), f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::{BallInf, Rectangle};
    use crate::problem::{StageLayout, StageModel};

    /// Three F1 rows, C = {F1 ≤ 1} (a box), per-row penalties, multipliers y.
    const Y: [f64; 3] = [0.0, 2.0, 0.0];
    const C1: [f64; 3] = [10.0, 4.0, 100.0];

    fn gauss_newton() -> GaussNewton {
        GaussNewton::new(StageLayout {
            stages: 1,
            nx: 1,
            nu: 1,
            f1_stages: vec![1, 1, 1],
            f2_stages: vec![1],
        })
    }

    fn cost<'a, P>(
        problem: &'a mut P,
        set_c: &'a Rectangle,
        soft_y: Option<&'a BallInf>,
        bufs: &'a mut ([f64; 3], [f64; 3], [f64; 1]),
        gn: Option<&'a mut GaussNewton>,
    ) -> AugmentedCost<'a, P> {
        let (f1, w1, f2) = bufs;
        AugmentedCost {
            problem,
            p: &[],
            set_c: Some(set_c),
            soft_y: soft_y.map(|y| y as &dyn Constraint),
            c: 10.0,
            c1: Some(&C1),
            c1_all: &C1,
            f1,
            w1,
            y: &Y,
            f2,
            last_terms: (0.0, 0.0),
            gauss_newton: gn,
        }
    }

    #[test]
    fn a_row_weighs_its_own_penalty_where_its_term_is_curved_and_nothing_where_flat() {
        let c_box = Rectangle::new(None, Some(vec![1.0; 3])).unwrap();
        let (mut unit, mut bufs) = ((), ([0.0; 3], [0.0; 3], [0.0]));
        let ac = cost(&mut unit, &c_box, None, &mut bufs, None);
        // t = F1 + y/c_k = (1.5, 0.5 + 0.5, 0.9): outside C, on its edge, inside.
        let f1 = [1.5, 0.5, 0.9];
        let (mut t, mut w, mut weights) = ([0.0; 3], [0.0; 3], [7.0; 3]);
        assert!(ac.gauss_newton_weights(&f1, &mut t, &mut w, &mut weights));
        assert_eq!(t, [1.5, 1.0, 0.9]);
        assert_eq!(weights, [10.0, 0.0, 0.0]);
        // w = c_k (t − Π_C t), ψ's gradient weight of each row.
        assert_eq!(w, [10.0 * 0.5, 0.0, 0.0]);

        // With the exact penalty Y = [−5, 5]: row 0's weight c s = 5 is Y's bound, kept; at
        // F1 = 2 it is 10, clipped, and the model (which lacks that term's curvature) is refused.
        let y_box = BallInf::new(None, 5.0).unwrap();
        let ac = cost(&mut unit, &c_box, Some(&y_box), &mut bufs, None);
        assert!(ac.gauss_newton_weights(&f1, &mut t, &mut w, &mut weights));
        assert!(!ac.gauss_newton_weights(&[2.0, 0.5, 0.9], &mut t, &mut w, &mut weights));
    }

    #[test]
    fn the_weights_noted_at_an_evaluation_are_the_rows_penalties_where_active() {
        let c_box = Rectangle::new(None, Some(vec![1.0; 3])).unwrap();
        let y_box = BallInf::new(None, 5.0).unwrap();
        let mut gn = gauss_newton();
        // After an evaluation f1 holds s = t − Π_C t and w1 the weights c_k s, clipped to Y.
        let mut bufs = ([0.5, 0.0, 0.1], [5.0, 0.0, 5.0], [0.0]);
        let mut unit = ();
        cost(&mut unit, &c_box, Some(&y_box), &mut bufs, Some(&mut gn)).note_weights();
        assert_eq!(gn.noted_weights1, [10.0, 0.0, 100.0]);
        // Row 2's c s = 10 was clipped to 5: the model there is incomplete.
        assert!(!gn.noted_complete);
        assert_eq!(gn.noted_active2, [false]);

        let mut bufs = ([0.5, 0.0, 0.0], [5.0, 0.0, 0.0], [3.0]);
        cost(&mut unit, &c_box, Some(&y_box), &mut bufs, Some(&mut gn)).note_weights();
        assert_eq!(gn.noted_weights1, [10.0, 0.0, 0.0]);
        assert!(gn.noted_complete);
        assert_eq!(gn.noted_active2, [true]);
    }

    /// A problem whose functions the test expects never to be called.
    struct Untouched;

    impl ProblemFunctions for Untouched {
        fn dimensions(&self) -> crate::Dimensions {
            crate::Dimensions {
                n_u: 1,
                n_p: 0,
                n_f1: 3,
                n_f2: 1,
            }
        }
        fn constraints(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &mut [f64],
            _: &mut [f64],
        ) -> Result<(), SolverError> {
            panic!("the problem was evaluated")
        }
        fn cost_gradient(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &[f64],
            _: &[f64],
            _: &mut [f64],
        ) -> Result<f64, SolverError> {
            panic!("the problem was evaluated")
        }
        fn stage_model(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &mut StageModel,
        ) -> Result<bool, SolverError> {
            panic!("the stage model was computed")
        }
    }

    #[test]
    fn no_model_is_computed_while_resting_or_where_a_row_is_at_its_bound() {
        let c_box = Rectangle::new(None, Some(vec![1.0; 3])).unwrap();
        let mut bufs = ([0.0; 3], [0.0; 3], [0.0]);
        let mut problem = Untouched;
        let (u, grad, u_bar) = ([0.0], [1.0], [-0.1]);
        let mut d = [0.0];
        // Without the Gauss–Newton buffers there is no such direction at all.
        let plain = cost(&mut problem, &c_box, None, &mut bufs, None);
        assert!(!plain.has_newton_direction());
        // After a Newton step the line search cut short: one iteration on L-BFGS's direction.
        let mut gn = gauss_newton();
        gn.noted_complete = true;
        gn.step_taken(true, false);
        let mut ac = cost(&mut problem, &c_box, None, &mut bufs, Some(&mut gn));
        assert!(ac.has_newton_direction());
        assert_eq!(
            ac.newton_direction(&u, &grad, &u_bar, 0.1, &mut d),
            Ok(false)
        );
        // A row at its exact-penalty bound at u: the model would miss its curvature.
        let mut gn = gauss_newton();
        gn.noted_complete = false;
        let mut ac = cost(&mut problem, &c_box, None, &mut bufs, Some(&mut gn));
        assert_eq!(
            ac.newton_direction(&u, &grad, &u_bar, 0.1, &mut d),
            Ok(false)
        );
    }
}
