//! The Gauss–Newton direction of a staged single-shooting problem (`Settings::gauss_newton`).
//!
//! ψ(u) = f(u) + (penalty terms of F1 and F2), and u ↦ x(u) is the rollout. Linearising the
//! dynamics and each constraint row around u and keeping the exact Hessians of the stage costs
//! gives the model ½ Δuᵀ H Δu + ∇ψ(u)ᵀ Δu with H = Jᵀ W J (J the sensitivity of (x, u) to u, W
//! the stage costs' Hessians plus ω_i ∇F_i ∇F_iᵀ for every row whose penalty term is active).
//! Minimising it with the inputs that the forward-backward step puts on a bound of U fixed
//! there (as structured PANOC does, Pas et al., alpaqa) is an LQR problem over the stages,
//! solved by a Riccati recursion in O(N) instead of a dense n_u × n_u factorisation.
//! Where L-BFGS needs many iterations to learn the curvature of ψ (a band that binds at
//! penalty 1e3–1e8), this model has it from the first step.

use super::riccati::Riccati;
use crate::problem::{StageLayout, StageModel};

/// Buffers of the direction, allocated once for a layout.
#[derive(Debug)]
pub(crate) struct GaussNewton {
    pub(crate) layout: StageLayout,
    /// The problem's model at the current iterate (`ProblemFunctions::stage_model`).
    pub(crate) model: StageModel,
    /// The weight ω_i of every F1 / F2 row in the model (0 where its penalty term is flat).
    pub(crate) weights1: Vec<f64>,
    pub(crate) weights2: Vec<f64>,
    /// n_f1 scratch vectors for deriving `weights1`.
    pub(crate) t: Vec<f64>,
    pub(crate) w: Vec<f64>,
    /// The stage blocks with the constraint rows added: Q_1..Q_N, R_k, S_k.
    q: Vec<f64>,
    r: Vec<f64>,
    s: Vec<f64>,
    fixed: Vec<bool>,
    step: Vec<f64>,
    riccati: Riccati,
    /// The rows' weights and completeness at the last gradient evaluation (noted by the oracle),
    /// the weights the kept factorization was made with, and whether its last direction was
    /// taken whole (τ = 1): the conditions for reusing it (`direction_reusing`).
    pub(crate) noted_weights1: Vec<f64>,
    pub(crate) noted_complete: bool,
    factored_weights1: Vec<f64>,
    /// Which F2 rows were nonzero at the last gradient evaluation, and at the kept
    /// factorization's point: a max(0, ·) row switching on or off changes its ∇F2, and a
    /// factorization without that row's curvature taken whole again and again converges
    /// only linearly.
    pub(crate) noted_active2: Vec<bool>,
    factored_active2: Vec<bool>,
    factored_c2: f64,
    last_step_whole: bool,
    /// The last Newton-type direction was cut short by the line search: the next iteration
    /// takes L-BFGS's instead.
    rest_next: bool,
}

impl GaussNewton {
    pub(crate) fn new(layout: StageLayout) -> Self {
        let model = StageModel::new(&layout);
        let (n, nx, nu) = (layout.stages, layout.nx, layout.nu);
        let (n1, n2) = (layout.f1_stages.len(), layout.f2_stages.len());
        GaussNewton {
            weights1: vec![0.0; n1],
            weights2: vec![0.0; n2],
            t: vec![0.0; n1],
            w: vec![0.0; n1],
            q: vec![0.0; model.q.len()],
            r: vec![0.0; model.r.len()],
            s: vec![0.0; model.s.len()],
            fixed: vec![false; n * nu],
            step: vec![0.0; n * nu],
            riccati: Riccati::new(n, nx, nu),
            noted_weights1: vec![0.0; n1],
            noted_complete: false,
            factored_weights1: vec![0.0; n1],
            noted_active2: vec![false; n2],
            factored_active2: vec![false; n2],
            factored_c2: f64::NAN,
            last_step_whole: false,
            rest_next: false,
            model,
            layout,
        }
    }

    /// The number of f64 held (the fixed-input flags counted as one each).
    pub(crate) fn floats(&self) -> usize {
        self.model.floats()
            + self.weights1.len() * 5
            + self.weights2.len() * 3
            + self.q.len()
            + self.r.len()
            + self.s.len()
            + self.fixed.len()
            + self.step.len()
            + self.riccati.floats()
    }

    /// Sets the fixed inputs for u with gradient `grad`, whose forward-backward point for the
    /// step γ is `u_bar`: an input is fixed where the projection moved it, and its step goes to
    /// ū, on the bound. ū_i equals u_i − γ g_i bit for bit where the projection left it alone
    /// (the same expression, and a box projection returns interior values unchanged).
    pub(crate) fn fix_inputs(&mut self, u: &[f64], grad: &[f64], u_bar: &[f64], gamma: f64) {
        for ((((fixed, step), &ui), &gi), &bi) in self
            .fixed
            .iter_mut()
            .zip(self.step.iter_mut())
            .zip(u)
            .zip(grad)
            .zip(u_bar)
        {
            *fixed = bi != ui - gamma * gi;
            *step = bi - ui;
        }
    }

    /// With the inputs fixed (`fix_inputs`), writes into `d` the direction for PANOC's trial
    /// step u − d from the kept factorization of an earlier model and returns true, if that
    /// may be reused: its last direction was taken whole, the fixed set and the rows' weights
    /// at u (`noted_*`) are the ones it was made with, and `c2` the same. The matrices are
    /// then those of an earlier point, the gradient the current one: a quasi-Newton step at
    /// about a seventh of the recursion's cost (6 k against 44 k instructions at two robots;
    /// a warm MPC step needs one such step).
    pub(crate) fn direction_reusing(&mut self, grad: &[f64], c2: f64, d: &mut [f64]) -> bool {
        if !(self.last_step_whole
            && self.noted_complete
            && self.factored_c2 == c2
            && self.noted_weights1 == self.factored_weights1
            && self.noted_active2 == self.factored_active2)
        {
            return false;
        }
        let m = &self.model;
        let reused = self.riccati.solve_frozen(
            &m.a,
            &m.b,
            &self.r,
            &self.s,
            grad,
            &self.fixed,
            &mut self.step,
        );
        matches!(reused, Some(Ok(()))) && self.negated_step_into(d)
    }

    /// With the inputs fixed and the model in `model`, its rows' weights in `weights1` /
    /// `weights2` (all `c2`), writes into `d` the direction for the trial step u − d. Returns
    /// false where the model is not positive definite on the free inputs (no direction).
    pub(crate) fn direction(&mut self, grad: &[f64], c2: f64, d: &mut [f64]) -> bool {
        self.assemble();
        let m = &self.model;
        if self
            .riccati
            .solve(
                &m.a,
                &m.b,
                &self.q,
                &self.r,
                &self.s,
                grad,
                &self.fixed,
                &mut self.step,
            )
            .is_err()
        {
            return false;
        }
        self.factored_weights1.copy_from_slice(&self.weights1);
        for (active, &f2) in self.factored_active2.iter_mut().zip(&self.model.f2) {
            *active = f2 != 0.0;
        }
        self.factored_c2 = c2;
        self.negated_step_into(d)
    }

    fn negated_step_into(&self, d: &mut [f64]) -> bool {
        for (di, &si) in d.iter_mut().zip(&self.step) {
            *di = -si;
        }
        d.iter().all(|v| v.is_finite())
    }

    /// Whether the last direction was this one (`newton`) and PANOC took it whole (τ = 1).
    pub(crate) fn step_taken(&mut self, newton: bool, whole: bool) {
        self.last_step_whole = newton && whole;
        self.rest_next = newton && !whole;
    }

    /// Whether this iteration should take L-BFGS's direction (the last Newton one was cut short).
    pub(crate) fn resting(&mut self) -> bool {
        std::mem::take(&mut self.rest_next)
    }

    /// Forgets the kept factorization: the next direction is made from a fresh model (a new
    /// solve must not depend on an earlier one, except a continued one).
    pub(crate) fn forget(&mut self) {
        self.riccati.forget();
        self.last_step_whole = false;
    }

    /// Q, R and S of the model: the cost Hessians plus ω_i ∇F_i ∇F_iᵀ of every weighted row,
    /// split into its stage's (x, x), (u, u) and (u, x) blocks. x_0 is fixed, so a row's
    /// state part at stage 0 drops out; a row at stage N has no input part.
    fn assemble(&mut self) {
        let (n, nx, nu) = (self.layout.stages, self.layout.nx, self.layout.nu);
        let m = &self.model;
        self.q.copy_from_slice(&m.q);
        self.r.copy_from_slice(&m.r);
        self.s.copy_from_slice(&m.s);
        let rows1 = self
            .layout
            .f1_stages
            .iter()
            .zip(&self.weights1)
            .zip(m.j1.chunks_exact(nx + nu));
        let rows2 = self
            .layout
            .f2_stages
            .iter()
            .zip(&self.weights2)
            .zip(m.j2.chunks_exact(nx + nu));
        for ((&k, &omega), row) in rows1.chain(rows2) {
            if omega == 0.0 {
                continue;
            }
            let (jx, ju) = row.split_at(nx);
            if k >= 1 {
                let q = &mut self.q[(k - 1) * nx * nx..k * nx * nx];
                for (a, &ja) in jx.iter().enumerate() {
                    let wa = omega * ja;
                    for (qab, &jb) in q[a * nx..(a + 1) * nx].iter_mut().zip(jx) {
                        *qab += wa * jb;
                    }
                }
            }
            if k < n {
                let r = &mut self.r[k * nu * nu..(k + 1) * nu * nu];
                let s = &mut self.s[k * nu * nx..(k + 1) * nu * nx];
                for (a, &ja) in ju.iter().enumerate() {
                    let wa = omega * ja;
                    if wa == 0.0 {
                        continue;
                    }
                    for (rab, &jb) in r[a * nu..(a + 1) * nu].iter_mut().zip(ju) {
                        *rab += wa * jb;
                    }
                    for (sab, &jb) in s[a * nx..(a + 1) * nx].iter_mut().zip(jx) {
                        *sab += wa * jb;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two stages of one unicycle's sizes (the compiled recursion), identity dynamics and
    /// weights, one F1 row at stage 1 and an inactive F2 row at stage 2, its model made once
    /// (`direction`), its step taken whole.
    fn factored() -> (GaussNewton, Vec<f64>) {
        let layout = StageLayout {
            stages: 2,
            nx: 3,
            nu: 2,
            f1_stages: vec![1],
            f2_stages: vec![2],
        };
        let mut gn = GaussNewton::new(layout);
        for k in 0..2 {
            for i in 0..3 {
                gn.model.a[k * 9 + i * 4] = 1.0;
                gn.model.q[k * 9 + i * 4] = 1.0;
            }
            gn.model.b[k * 6] = 1.0;
            gn.model.b[k * 6 + 5] = 1.0;
            gn.model.r[k * 4] = 1.0;
            gn.model.r[k * 4 + 3] = 1.0;
        }
        gn.model.j1[..5].copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 0.0]);
        gn.weights1[0] = 10.0;
        let (u, grad) = ([0.0; 4], [1.0, -1.0, 0.5, 0.25]);
        let u_bar: Vec<f64> = grad.iter().map(|g| -0.1 * g).collect();
        gn.fix_inputs(&u, &grad, &u_bar, 0.1);
        let mut d = vec![0.0; 4];
        assert!(gn.direction(&grad, 5.0, &mut d));
        gn.step_taken(true, true);
        gn.noted_complete = true;
        gn.noted_weights1.copy_from_slice(&gn.weights1.clone());
        (gn, d)
    }

    #[test]
    fn the_factorization_is_reused_only_while_nothing_it_depends_on_changed() {
        let grad = [1.0, -1.0, 0.5, 0.25];
        let mut d = vec![0.0; 4];
        // Unchanged: reused, and for the same gradient the same direction as the fresh one.
        let (mut gn, fresh) = factored();
        assert!(gn.direction_reusing(&grad, 5.0, &mut d));
        for (a, b) in d.iter().zip(&fresh) {
            assert!(
                (a - b).abs() <= 1e-14 * b.abs().max(1.0),
                "{d:?} against {fresh:?}"
            );
        }
        // Each condition alone refuses it.
        let (mut gn, _) = factored();
        gn.step_taken(true, false);
        assert!(
            !gn.direction_reusing(&grad, 5.0, &mut d),
            "after a step not taken whole"
        );
        let (mut gn, _) = factored();
        assert!(
            !gn.direction_reusing(&grad, 50.0, &mut d),
            "at another penalty"
        );
        let (mut gn, _) = factored();
        gn.noted_weights1[0] = 0.0;
        assert!(
            !gn.direction_reusing(&grad, 5.0, &mut d),
            "with a row no longer active"
        );
        let (mut gn, _) = factored();
        gn.noted_active2[0] = true;
        assert!(
            !gn.direction_reusing(&grad, 5.0, &mut d),
            "with an F2 row switched on"
        );
        let (mut gn, _) = factored();
        gn.noted_complete = false;
        assert!(
            !gn.direction_reusing(&grad, 5.0, &mut d),
            "where the model is incomplete"
        );
        let (mut gn, _) = factored();
        gn.fixed[1] = true;
        assert!(
            !gn.direction_reusing(&grad, 5.0, &mut d),
            "with another fixed set"
        );
        let (mut gn, _) = factored();
        gn.forget();
        assert!(!gn.direction_reusing(&grad, 5.0, &mut d), "after forget");
    }

    #[test]
    fn a_newton_step_cut_short_rests_the_next_iteration_only() {
        let (mut gn, _) = factored();
        assert!(!gn.resting(), "after a whole step");
        gn.step_taken(true, false);
        assert!(gn.resting(), "after a step the line search cut short");
        assert!(!gn.resting(), "one iteration only");
        gn.step_taken(false, false);
        assert!(!gn.resting(), "after an L-BFGS step");
    }

    /// A reproducible pseudo-random number in [−1, 1) (a linear congruential step of `seed`).
    fn noise(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    /// Solves m x = b (m symmetric positive definite, row-major) by Gaussian elimination.
    fn dense_solve(mut m: Vec<f64>, mut b: Vec<f64>) -> Vec<f64> {
        let n = b.len();
        for col in 0..n {
            for row in col + 1..n {
                let f = m[row * n + col] / m[col * n + col];
                for j in col..n {
                    m[row * n + j] -= f * m[col * n + j];
                }
                b[row] -= f * b[col];
            }
        }
        for row in (0..n).rev() {
            let tail: f64 = (row + 1..n).map(|j| m[row * n + j] * b[j]).sum();
            b[row] = (b[row] - tail) / m[row * n + row];
        }
        b
    }

    /// The direction against the model's Hessian formed densely over Δu: with the sensitivities
    /// X = ∂(Δx_1..Δx_N)/∂Δu from A and B, H = Xᵀ Q X + R + (Sᵀ-terms) + Σ_i ω_i v_i v_iᵀ,
    /// v_i = X_{s_i}ᵀ Jx_i + E_{s_i}ᵀ Ju_i for row i at stage s_i, and d = H_FF⁻¹ (g_F + H_FJ s_J)
    /// on the free inputs, for both recursions (compiled sizes 3 × 2, general 2 × 1).
    #[test]
    fn the_direction_is_the_dense_gauss_newton_step_with_every_weighted_row() {
        for (nx, nu) in [(3, 2), (2, 1)] {
            let n = 4;
            let f1_stages = vec![0, 1, 2, 4, 4];
            let f2_stages = vec![0, 3, 4];
            let layout = StageLayout {
                stages: n,
                nx,
                nu,
                f1_stages: f1_stages.clone(),
                f2_stages: f2_stages.clone(),
            };
            let mut gn = GaussNewton::new(layout);
            let mut seed = 7 + nx as u64;
            let m = &mut gn.model;
            for v in m.a.iter_mut().chain(m.b.iter_mut()) {
                *v = 0.5 * noise(&mut seed);
            }
            for v in m.j1.iter_mut().chain(m.j2.iter_mut()) {
                *v = noise(&mut seed);
            }
            for v in m.s.iter_mut() {
                *v = 0.1 * noise(&mut seed);
            }
            for k in 0..n {
                for i in 0..nx {
                    m.q[k * nx * nx + i * nx + i] = 1.0 + 0.5 * noise(&mut seed).abs();
                }
                for i in 0..nu {
                    m.r[k * nu * nu + i * nu + i] = 1.0;
                }
            }
            // Some rows flat (weight 0), the others at different weights.
            gn.weights1.copy_from_slice(&[3.0, 0.0, 10.0, 2.0, 0.0]);
            gn.weights2.copy_from_slice(&[5.0, 1.0, 0.0]);
            let nu_all = n * nu;
            let grad: Vec<f64> = (0..nu_all).map(|_| noise(&mut seed)).collect();
            let u = vec![0.0; nu_all];
            // γ = 0.1; input 1 sits on a bound (ū differs from u − γ g there by −0.05).
            let mut u_bar: Vec<f64> = grad.iter().map(|g| -0.1 * g).collect();
            u_bar[1] -= 0.05;
            gn.fix_inputs(&u, &grad, &u_bar, 0.1);
            let mut d = vec![0.0; nu_all];
            assert!(gn.direction(&grad, 1.0, &mut d));

            // The dense reference.
            let m = &gn.model;
            let mut sens = vec![vec![0.0; nu_all]; (n + 1) * nx]; // rows of Δx_0..Δx_N
            for k in 0..n {
                for i in 0..nx {
                    let mut row = vec![0.0; nu_all];
                    for j in 0..nx {
                        let aij = m.a[k * nx * nx + i * nx + j];
                        for (r, &v) in row.iter_mut().zip(&sens[k * nx + j]) {
                            *r += aij * v;
                        }
                    }
                    for j in 0..nu {
                        row[k * nu + j] += m.b[k * nx * nu + i * nu + j];
                    }
                    sens[(k + 1) * nx + i] = row;
                }
            }
            let mut h = vec![0.0; nu_all * nu_all];
            let add_outer = |h: &mut Vec<f64>, w: f64, x: &[f64], y: &[f64]| {
                for a in 0..nu_all {
                    for b in 0..nu_all {
                        h[a * nu_all + b] += w * x[a] * y[b];
                    }
                }
            };
            let unit = |i: usize| -> Vec<f64> { (0..nu_all).map(|j| f64::from(j == i)).collect() };
            for k in 1..=n {
                for i in 0..nx {
                    for j in 0..nx {
                        let qij = m.q[(k - 1) * nx * nx + i * nx + j];
                        add_outer(&mut h, qij, &sens[k * nx + i], &sens[k * nx + j]);
                    }
                }
            }
            for k in 0..n {
                for i in 0..nu {
                    for j in 0..nu {
                        let rij = m.r[k * nu * nu + i * nu + j];
                        add_outer(&mut h, rij, &unit(k * nu + i), &unit(k * nu + j));
                    }
                    for j in 0..nx {
                        let sij = m.s[k * nu * nx + i * nx + j];
                        add_outer(&mut h, sij, &unit(k * nu + i), &sens[k * nx + j]);
                        add_outer(&mut h, sij, &sens[k * nx + j], &unit(k * nu + i));
                    }
                }
            }
            let rows1 = f1_stages
                .iter()
                .zip(&gn.weights1)
                .zip(m.j1.chunks_exact(nx + nu));
            let rows2 = f2_stages
                .iter()
                .zip(&gn.weights2)
                .zip(m.j2.chunks_exact(nx + nu));
            for ((&k, &w), row) in rows1.chain(rows2) {
                let mut v = vec![0.0; nu_all];
                for i in 0..nx {
                    for (vj, &sj) in v.iter_mut().zip(&sens[k * nx + i]) {
                        *vj += row[i] * sj;
                    }
                }
                if k < n {
                    for j in 0..nu {
                        v[k * nu + j] += row[nx + j];
                    }
                }
                add_outer(&mut h, w, &v, &v);
            }
            // Minimise ½ sᵀ H s + gᵀ s with s_1 = ū_1 − u_1 held: the free block's system.
            let free: Vec<usize> = (0..nu_all).filter(|&i| i != 1).collect();
            let s_fixed = u_bar[1] - u[1];
            let h_ff: Vec<f64> = free
                .iter()
                .flat_map(|&a| free.iter().map(move |&b| (a, b)))
                .map(|(a, b)| h[a * nu_all + b])
                .collect();
            let rhs: Vec<f64> = free
                .iter()
                .map(|&a| -(grad[a] + h[a * nu_all + 1] * s_fixed))
                .collect();
            let s_free = dense_solve(h_ff, rhs);
            let mut reference = vec![0.0; nu_all];
            reference[1] = -s_fixed;
            for (&i, &si) in free.iter().zip(&s_free) {
                reference[i] = -si;
            }
            for (a, b) in d.iter().zip(&reference) {
                assert!(
                    (a - b).abs() <= 1e-10 * b.abs().max(1.0),
                    "nx {nx}, nu {nu}: {d:?} against {reference:?}"
                );
            }
        }
    }
}
