//! Backward Riccati recursion for the Gauss–Newton direction of a single-shooting problem whose
//! inputs are partly fixed (the active bounds of PANOC's forward-backward point).
//!
//! Over the free entries of Δu it minimises
//!
//! ```text
//! ½ Σ_{k=1..N} Δx_kᵀ Q_k Δx_k + Σ_{k=0..N−1} [½ Δu_kᵀ R_k Δu_k + Δu_kᵀ S_k Δx_k + g_kᵀ Δu_k]
//! s.t. Δx_0 = 0,  Δx_{k+1} = A_k Δx_k + B_k Δu_k,
//! ```
//!
//! the fixed entries held at their given values d_J. With V_{k+1}(z) = ½ zᵀ P z + pᵀ z and the
//! inputs of stage k split into free F and fixed J (e = B_J d_J):
//!
//! ```text
//! H_FF = R_FF + B_Fᵀ P B_F,   H_Fx = S_F + B_Fᵀ P A,   h_F = g_F + R_FJ d_J + B_Fᵀ (P e + p)
//! Δu_F = −H_FF⁻¹ (H_Fx Δx + h_F)
//! P_k = Q_k + Aᵀ P A − H_Fxᵀ H_FF⁻¹ H_Fx,   p_k = Aᵀ (P e + p) + S_Jᵀ d_J − H_Fxᵀ H_FF⁻¹ h_F
//! ```
//!
//! With H_FF = L Lᵀ, M = L⁻¹ H_Fx and m = L⁻¹ h_F the corrections are Mᵀ M and Mᵀ m.
//! Every matrix is row-major; stage 0 needs only its feedforward term, since Δx_0 = 0.

use super::riccati_sized;

/// A reduced Hessian block H_FF was not positive definite (or the data were not finite), so the
/// Gauss–Newton direction does not exist; the caller takes another step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct NotPositiveDefinite;

/// Cholesky pivots at or below this fraction of the block's largest diagonal entry count as
/// zero: the block is singular to working precision.
pub(super) const PIVOT_RELATIVE_TOLERANCE: f64 = 1e-12;

/// Workspace of the recursion for `stages` stages of `nx` states and `nu` inputs.
#[derive(Debug)]
pub(crate) struct Riccati {
    stages: usize,
    nx: usize,
    nu: usize,
    /// P and p of the value function of the stage after the current one.
    value_hessian: Vec<f64>,
    value_gradient: Vec<f64>,
    /// The same for the current stage, swapped in when the stage is done.
    next_value_hessian: Vec<f64>,
    next_value_gradient: Vec<f64>,
    /// P A.
    pa: Vec<f64>,
    /// B_Fᵀ (one row per free input) and B_Fᵀ P.
    b_free_t: Vec<f64>,
    b_free_t_p: Vec<f64>,
    /// H_FF, factorised in place to L (lower triangle, row stride nu).
    h_ff: Vec<f64>,
    /// H_Fx, overwritten by M = L⁻¹ H_Fx.
    h_fx: Vec<f64>,
    /// Feedback K_k (rows of the free inputs, stride nx) and feedforward κ_k of every stage.
    gains: Vec<f64>,
    offsets: Vec<f64>,
    /// The current stage's vectors, which the full recursion and its frozen vector half share.
    work: StageWork,
    /// Indices of the free inputs of the current stage.
    free: Vec<usize>,
    /// What a recursion keeps for `solve_frozen`: each stage's factors (`factor_len` floats a
    /// stage), whether they are valid, and the fixed set they are for.
    factors: Vec<f64>,
    factored: bool,
    factored_fixed: Vec<bool>,
}

/// `riccati_sized::$f::<NX, NU>(args)` for the formations' sizes (nx = 3n, nu = 2n, n = 1..8),
/// `None` for any other.
macro_rules! formation_sizes {
    ($nx:expr, $nu:expr, $f:ident($($arg:expr),*)) => {
        match ($nx, $nu) {
            (3, 2) => Some(riccati_sized::$f::<3, 2>($($arg),*)),
            (6, 4) => Some(riccati_sized::$f::<6, 4>($($arg),*)),
            (9, 6) => Some(riccati_sized::$f::<9, 6>($($arg),*)),
            (12, 8) => Some(riccati_sized::$f::<12, 8>($($arg),*)),
            (15, 10) => Some(riccati_sized::$f::<15, 10>($($arg),*)),
            (18, 12) => Some(riccati_sized::$f::<18, 12>($($arg),*)),
            (21, 14) => Some(riccati_sized::$f::<21, 14>($($arg),*)),
            (24, 16) => Some(riccati_sized::$f::<24, 16>($($arg),*)),
            _ => None,
        }
    };
}

/// The vectors of one stage of the recursion, and the steps on them that the full recursion and
/// its frozen vector half (`frozen_general`) share.
#[derive(Debug)]
struct StageWork {
    /// P e + p; in the forward pass, Δx_k.
    affine: Vec<f64>,
    /// e = B_J d_J; in the forward pass, Δx_{k+1}.
    fixed_effect: Vec<f64>,
    /// h_F, overwritten by m = L⁻¹ h_F.
    h_f: Vec<f64>,
    /// The fixed inputs' values d_J of the current stage, zero at the free inputs.
    fixed_values: Vec<f64>,
}

/// Gathers the indices of a stage's free inputs into `free`; returns how many there are.
fn gather_free(fixed: &[bool], free: &mut [usize]) -> usize {
    let mut nf = 0;
    for (j, &is_fixed) in fixed.iter().enumerate() {
        if !is_fixed {
            free[nf] = j;
            nf += 1;
        }
    }
    nf
}

impl StageWork {
    /// affine = P e + p with e = B_J d_J, d_J padded with zeros (in `fixed_values`) so the
    /// products need no branches; `d` holds the fixed inputs' values.
    fn set_affine(&mut self, p_mat: &[f64], p_vec: &[f64], b: &[f64], fixed: &[bool], d: &[f64]) {
        let (nx, nu) = (p_vec.len(), fixed.len());
        self.affine.copy_from_slice(p_vec);
        if fixed.iter().any(|&f| f) {
            let padded = self.fixed_values.iter_mut().zip(fixed).zip(d);
            for ((v, &is_fixed), &dj) in padded {
                *v = if is_fixed { dj } else { 0.0 };
            }
            for (e_i, b_row) in self.fixed_effect.iter_mut().zip(b.chunks_exact(nu)) {
                *e_i = dot(b_row, &self.fixed_values);
            }
            for (w, p_row) in self.affine.iter_mut().zip(p_mat.chunks_exact(nx)) {
                *w += dot(p_row, &self.fixed_effect);
            }
        }
    }

    /// From h_F in `h_f` (nf free inputs) and the factor L of H_FF (row stride nu): m = L⁻¹ h_F
    /// in `h_f` and the feedforward κ = −L⁻ᵀ m in `offsets`.
    fn feedforward(&mut self, l: &[f64], nf: usize, offsets: &mut [f64]) {
        let nu = self.fixed_values.len();
        forward_substitute(l, nu, nf, &mut self.h_f, 1);
        for (o, &m) in offsets.iter_mut().zip(&self.h_f[..nf]) {
            *o = -m;
        }
        back_substitute(l, nu, nf, offsets, 1);
    }

    /// p_k = Aᵀ (P e + p) + S_Jᵀ d_J − Mᵀ m into `next_p`, M's nf rows in `m_rows`.
    fn next_gradient(
        &self,
        next_p: &mut [f64],
        a: &[f64],
        s: &[f64],
        fixed: &[bool],
        m_rows: &[f64],
        nf: usize,
    ) {
        let nx = next_p.len();
        next_p.fill(0.0);
        for (&w, a_row) in self.affine.iter().zip(a.chunks_exact(nx)) {
            add_scaled(next_p, w, a_row);
        }
        if nf < fixed.len() {
            let rows = self.fixed_values.iter().zip(fixed).zip(s.chunks_exact(nx));
            for ((&dj, &is_fixed), s_row) in rows {
                if is_fixed {
                    add_scaled(next_p, dj, s_row);
                }
            }
        }
        for (&m, m_row) in self.h_f[..nf].iter().zip(m_rows.chunks_exact(nx)) {
            add_scaled(next_p, -m, m_row);
        }
    }
}

/// Floats kept per stage for `solve_frozen`: the compiled recursion's at its sizes, else the
/// general one's (P_{k+1}, the factor L of H_FF and M = L⁻¹ H_Fx).
fn factor_len(nx: usize, nu: usize) -> usize {
    formation_sizes!(nx, nu, factor_len()).unwrap_or(nx * nx + nu * nu + nu * nx)
}

impl Riccati {
    pub(crate) fn new(stages: usize, nx: usize, nu: usize) -> Self {
        // The row loops take rows of nx and nu entries; empty rows would make them panic.
        assert!(
            nx > 0 && nu > 0,
            "a stage needs at least one state and one input"
        );
        Riccati {
            stages,
            nx,
            nu,
            value_hessian: vec![0.0; nx * nx],
            value_gradient: vec![0.0; nx],
            next_value_hessian: vec![0.0; nx * nx],
            next_value_gradient: vec![0.0; nx],
            pa: vec![0.0; nx * nx],
            b_free_t: vec![0.0; nu * nx],
            b_free_t_p: vec![0.0; nu * nx],
            h_ff: vec![0.0; nu * nu],
            h_fx: vec![0.0; nu * nx],
            gains: vec![0.0; stages * nu * nx],
            offsets: vec![0.0; stages * nu],
            work: StageWork {
                affine: vec![0.0; nx],
                fixed_effect: vec![0.0; nx],
                h_f: vec![0.0; nu],
                fixed_values: vec![0.0; nu],
            },
            free: vec![0; nu],
            factors: vec![0.0; stages * factor_len(nx, nu)],
            factored: false,
            factored_fixed: vec![false; stages * nu],
        }
    }

    /// Floats held by the buffers (the `nu` free-input indices come on top).
    ///
    /// The kept factors are the compiled recursion's at its sizes, else the general one's.
    pub(crate) fn floats(&self) -> usize {
        let (nx, nu) = (self.nx, self.nu);
        3 * nx * nx
            + 4 * nx
            + 3 * nu * nx
            + nu * nu
            + 2 * nu
            + self.stages * nu * (nx + 1)
            + self.factors.len()
    }

    /// Writes the minimiser into the free entries of `step`, whose fixed entries (given on
    /// entry) are left as they are. On `Err` the free entries are unspecified.
    ///
    /// The formations' sizes (nx = 3n, nu = 2n for n = 1..8 unicycles) run a copy of the
    /// recursion compiled for them (`riccati_sized`: 44 k instead of 131 k instructions at two
    /// robots, N = 10); other sizes this one.
    #[allow(clippy::too_many_arguments)] // the six stage matrices, the free set and the step
    pub(crate) fn solve(
        &mut self,
        a: &[f64],
        b: &[f64],
        q: &[f64],
        r: &[f64],
        s: &[f64],
        g: &[f64],
        fixed: &[bool],
        step: &mut [f64],
    ) -> Result<(), NotPositiveDefinite> {
        self.factored = false;
        let sized = formation_sizes!(
            self.nx,
            self.nu,
            solve(
                a,
                b,
                q,
                r,
                s,
                g,
                fixed,
                step,
                &mut self.gains,
                &mut self.offsets,
                &mut self.factors
            )
        );
        let result = match sized {
            Some(result) => result,
            None => self.solve_general(a, b, q, r, s, g, fixed, step),
        };
        if result.is_ok() {
            self.factored = true;
            self.factored_fixed.copy_from_slice(fixed);
        }
        result
    }

    /// The minimiser for a new gradient `g` and fixed values with the matrices of the last
    /// successful [`solve`](Self::solve), whose A, B, R and S are passed again (the caller kept
    /// them): `None` where there are none to reuse (no such solve since
    /// [`forget`](Self::forget), or another fixed set).
    #[allow(clippy::too_many_arguments)] // A, B, R, S, the gradient, the free set and the step
    pub(crate) fn solve_frozen(
        &mut self,
        a: &[f64],
        b: &[f64],
        r: &[f64],
        s: &[f64],
        g: &[f64],
        fixed: &[bool],
        step: &mut [f64],
    ) -> Option<Result<(), NotPositiveDefinite>> {
        if !self.factored || self.factored_fixed != fixed {
            return None;
        }
        let sized = formation_sizes!(
            self.nx,
            self.nu,
            solve_frozen(
                a,
                b,
                g,
                fixed,
                step,
                &self.gains,
                &mut self.offsets,
                &self.factors
            )
        );
        Some(sized.unwrap_or_else(|| self.frozen_general(a, b, r, s, g, fixed, step)))
    }

    /// Drops the kept matrices: the next direction is computed afresh.
    pub(crate) fn forget(&mut self) {
        self.factored = false;
    }

    /// The recursion for any sizes.
    #[allow(clippy::too_many_arguments)]
    fn solve_general(
        &mut self,
        a: &[f64],
        b: &[f64],
        q: &[f64],
        r: &[f64],
        s: &[f64],
        g: &[f64],
        fixed: &[bool],
        step: &mut [f64],
    ) -> Result<(), NotPositiveDefinite> {
        let (n, nx, nu) = (self.stages, self.nx, self.nu);
        debug_assert_eq!(a.len(), n * nx * nx);
        debug_assert_eq!(b.len(), n * nx * nu);
        debug_assert_eq!(q.len(), n * nx * nx);
        debug_assert_eq!(r.len(), n * nu * nu);
        debug_assert_eq!(s.len(), n * nu * nx);
        debug_assert_eq!(g.len(), n * nu);
        debug_assert_eq!(fixed.len(), n * nu);
        debug_assert_eq!(step.len(), n * nu);
        if n == 0 {
            return Ok(());
        }

        // V_N = ½ Δxᵀ Q_N Δx, its lower triangle mirrored so P is exactly symmetric.
        let q_last = &q[(n - 1) * nx * nx..n * nx * nx];
        for i in 0..nx {
            for j in 0..=i {
                let v = q_last[i * nx + j];
                self.value_hessian[i * nx + j] = v;
                self.value_hessian[j * nx + i] = v;
            }
        }
        self.value_gradient.fill(0.0);

        for k in (0..n).rev() {
            self.backward_stage(
                k,
                &a[k * nx * nx..(k + 1) * nx * nx],
                &b[k * nx * nu..(k + 1) * nx * nu],
                &q[k.saturating_sub(1) * nx * nx..k.max(1) * nx * nx],
                &r[k * nu * nu..(k + 1) * nu * nu],
                &s[k * nu * nx..(k + 1) * nu * nx],
                &g[k * nu..(k + 1) * nu],
                &fixed[k * nu..(k + 1) * nu],
                &step[k * nu..(k + 1) * nu],
            )?;
        }
        self.forward(a, b, fixed, step)
    }

    /// Turns V_{k+1} into the gains of stage k and, for k > 0, into V_k. `q` is Q_k (unused at
    /// k = 0, where Δx_0 = 0 makes the feedback and V_0 irrelevant).
    #[allow(clippy::too_many_arguments)] // one stage's share of `solve`'s arguments
    fn backward_stage(
        &mut self,
        k: usize,
        a: &[f64],
        b: &[f64],
        q: &[f64],
        r: &[f64],
        s: &[f64],
        g: &[f64],
        fixed: &[bool],
        d: &[f64],
    ) -> Result<(), NotPositiveDefinite> {
        let (nx, nu) = (self.nx, self.nu);
        let p_mat = &self.value_hessian[..];
        let p_vec = &self.value_gradient[..];
        let kept = &mut self.factors[k * factor_len(nx, nu)..(k + 1) * factor_len(nx, nu)];
        kept[..nx * nx].copy_from_slice(p_mat);

        let nf = gather_free(fixed, &mut self.free);
        let free = &self.free[..nf];
        let any_fixed = nf < nu;
        self.work.set_affine(p_mat, p_vec, b, fixed, d);

        if nf > 0 {
            // Gather B_Fᵀ, then B_Fᵀ P row by row (P symmetric, so rows of P are its columns).
            for (f, &j) in free.iter().enumerate() {
                let row = &mut self.b_free_t[f * nx..(f + 1) * nx];
                for (i, v) in row.iter_mut().enumerate() {
                    *v = b[i * nu + j];
                }
            }
            let rows = self
                .b_free_t
                .chunks_exact(nx)
                .zip(self.b_free_t_p.chunks_exact_mut(nx));
            for (bt_row, out) in rows.take(nf) {
                product_row(out, bt_row, p_mat);
            }
            // Lower triangle of H_FF, and h_F.
            for (f, &jf) in free.iter().enumerate() {
                let btp_row = &self.b_free_t_p[f * nx..(f + 1) * nx];
                let r_row = &r[jf * nu..(jf + 1) * nu];
                for (f2, &jf2) in free[..=f].iter().enumerate() {
                    let bt_row = &self.b_free_t[f2 * nx..(f2 + 1) * nx];
                    self.h_ff[f * nu + f2] = r_row[jf2] + dot(btp_row, bt_row);
                }
                let bt_row = &self.b_free_t[f * nx..(f + 1) * nx];
                let mut h = g[jf] + dot(bt_row, &self.work.affine);
                if any_fixed {
                    h += dot(r_row, &self.work.fixed_values);
                }
                self.work.h_f[f] = h;
            }
            cholesky(&mut self.h_ff, nu, nf)?;
            self.factors[k * factor_len(nx, nu) + nx * nx..][..nu * nu].copy_from_slice(&self.h_ff);
        }
        self.work
            .feedforward(&self.h_ff, nf, &mut self.offsets[k * nu..k * nu + nf]);
        if k == 0 {
            return Ok(());
        }

        // P A, needed for both H_Fx = S_F + B_Fᵀ (P A) and Aᵀ P A.
        for (p_row, out) in p_mat.chunks_exact(nx).zip(self.pa.chunks_exact_mut(nx)) {
            product_row(out, p_row, a);
        }
        if nf > 0 {
            for (f, &jf) in free.iter().enumerate() {
                let bt_row = &self.b_free_t[f * nx..(f + 1) * nx];
                let out = &mut self.h_fx[f * nx..(f + 1) * nx];
                out.copy_from_slice(&s[jf * nx..(jf + 1) * nx]);
                for (&bfi, pa_row) in bt_row.iter().zip(self.pa.chunks_exact(nx)) {
                    add_scaled(out, bfi, pa_row);
                }
            }
            forward_substitute(&self.h_ff, nu, nf, &mut self.h_fx, nx);
            self.factors[k * factor_len(nx, nu) + nx * nx + nu * nu..][..nu * nx]
                .copy_from_slice(&self.h_fx);
            let gains = &mut self.gains[k * nu * nx..(k * nu + nf) * nx];
            for (kv, &m) in gains.iter_mut().zip(&self.h_fx[..nf * nx]) {
                *kv = -m;
            }
            back_substitute(&self.h_ff, nu, nf, gains, nx);
        }

        // P_k = Q_k + Aᵀ (P A) − Mᵀ M in full rows (short loops of one length run faster than
        // a triangle's), then averaged with its transpose so it stays exactly symmetric.
        let next = &mut self.next_value_hessian;
        next.copy_from_slice(q);
        for (a_row, pa_row) in a.chunks_exact(nx).zip(self.pa.chunks_exact(nx)) {
            for (&ali, out) in a_row.iter().zip(next.chunks_exact_mut(nx)) {
                add_scaled(out, ali, pa_row);
            }
        }
        for m_row in self.h_fx.chunks_exact(nx).take(nf) {
            for (&mi, out) in m_row.iter().zip(next.chunks_exact_mut(nx)) {
                add_scaled(out, -mi, m_row);
            }
        }
        for i in 0..nx {
            for j in 0..i {
                let mean = 0.5 * (next[i * nx + j] + next[j * nx + i]);
                next[i * nx + j] = mean;
                next[j * nx + i] = mean;
            }
        }

        self.work
            .next_gradient(&mut self.next_value_gradient, a, s, fixed, &self.h_fx, nf);

        std::mem::swap(&mut self.value_hessian, &mut self.next_value_hessian);
        std::mem::swap(&mut self.value_gradient, &mut self.next_value_gradient);
        Ok(())
    }

    /// `solve_frozen` for the sizes the general recursion serves: the vector half of
    /// `backward_stage` (h_F, m = L⁻¹ h_F, κ and p_k) from the kept P_{k+1}, L and M, then the
    /// forward pass with the kept gains.
    #[allow(clippy::too_many_arguments)]
    fn frozen_general(
        &mut self,
        a: &[f64],
        b: &[f64],
        r: &[f64],
        s: &[f64],
        g: &[f64],
        fixed: &[bool],
        step: &mut [f64],
    ) -> Result<(), NotPositiveDefinite> {
        let (n, nx, nu) = (self.stages, self.nx, self.nu);
        self.value_gradient.fill(0.0);
        for k in (0..n).rev() {
            let (a_k, b_k) = (
                &a[k * nx * nx..(k + 1) * nx * nx],
                &b[k * nx * nu..(k + 1) * nx * nu],
            );
            let (r_k, s_k) = (
                &r[k * nu * nu..(k + 1) * nu * nu],
                &s[k * nu * nx..(k + 1) * nu * nx],
            );
            let (fixed_k, d) = (&fixed[k * nu..(k + 1) * nu], &step[k * nu..(k + 1) * nu]);
            let kept = &self.factors[k * factor_len(nx, nu)..(k + 1) * factor_len(nx, nu)];
            let (p_mat, rest) = kept.split_at(nx * nx);
            let (l, m_rows) = rest.split_at(nu * nu);
            let nf = gather_free(fixed_k, &mut self.free);
            let any_fixed = nf < nu;
            self.work
                .set_affine(p_mat, &self.value_gradient, b_k, fixed_k, d);
            for (f, &jf) in self.free[..nf].iter().enumerate() {
                let column: f64 = b_k
                    .chunks_exact(nu)
                    .zip(&self.work.affine)
                    .map(|(row, &w)| row[jf] * w)
                    .sum();
                let mut h = g[k * nu + jf] + column;
                if any_fixed {
                    h += dot(&r_k[jf * nu..(jf + 1) * nu], &self.work.fixed_values);
                }
                self.work.h_f[f] = h;
            }
            self.work
                .feedforward(l, nf, &mut self.offsets[k * nu..k * nu + nf]);
            if k == 0 {
                break;
            }
            self.work
                .next_gradient(&mut self.next_value_gradient, a_k, s_k, fixed_k, m_rows, nf);
            std::mem::swap(&mut self.value_gradient, &mut self.next_value_gradient);
        }
        self.forward(a, b, fixed, step)
    }

    /// Rolls the dynamics out from Δx_0 = 0 with Δu_F = K Δx + κ.
    fn forward(
        &mut self,
        a: &[f64],
        b: &[f64],
        fixed: &[bool],
        step: &mut [f64],
    ) -> Result<(), NotPositiveDefinite> {
        let (n, nx, nu) = (self.stages, self.nx, self.nu);
        self.work.affine.fill(0.0);
        let mut finite = true;
        for k in 0..n {
            let u = &mut step[k * nu..(k + 1) * nu];
            let mut f = 0;
            for (j, &is_fixed) in fixed[k * nu..(k + 1) * nu].iter().enumerate() {
                if is_fixed {
                    continue;
                }
                let mut v = self.offsets[k * nu + f];
                if k > 0 {
                    let gain_row = &self.gains[(k * nu + f) * nx..(k * nu + f + 1) * nx];
                    v += dot(gain_row, &self.work.affine);
                }
                finite &= v.is_finite();
                u[j] = v;
                f += 1;
            }
            if k + 1 == n {
                break;
            }
            let a_k = &a[k * nx * nx..(k + 1) * nx * nx];
            let b_k = &b[k * nx * nu..(k + 1) * nx * nu];
            let rows = a_k.chunks_exact(nx).zip(b_k.chunks_exact(nu));
            for (x_next, (a_row, b_row)) in self.work.fixed_effect.iter_mut().zip(rows) {
                *x_next = dot(a_row, &self.work.affine) + dot(b_row, u);
            }
            std::mem::swap(&mut self.work.affine, &mut self.work.fixed_effect);
        }
        if finite {
            Ok(())
        } else {
            Err(NotPositiveDefinite)
        }
    }
}

/// out = Σ_l x_l · (row l of `matrix`): one row of a product, rows as long as `out`.
fn product_row(out: &mut [f64], x: &[f64], matrix: &[f64]) {
    let mut rows = matrix.chunks_exact(out.len());
    let first = rows.next().expect("a nonempty matrix");
    for (o, &v) in out.iter_mut().zip(first) {
        *o = x[0] * v;
    }
    for (&xl, row) in x[1..].iter().zip(rows) {
        add_scaled(out, xl, row);
    }
}

/// ⟨x, y⟩ over the shorter of the two.
fn dot(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(a, b)| a * b).sum()
}

/// out += alpha · x.
fn add_scaled(out: &mut [f64], alpha: f64, x: &[f64]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o += alpha * v;
    }
}

/// In-place Cholesky factor L of the leading `size` × `size` block of `h` (row stride `stride`,
/// lower triangle read and written); fails on pivots that are not clearly positive.
fn cholesky(h: &mut [f64], stride: usize, size: usize) -> Result<(), NotPositiveDefinite> {
    let largest_diagonal = (0..size).map(|i| h[i * stride + i]).fold(0.0, f64::max);
    if !(largest_diagonal > 0.0 && largest_diagonal.is_finite()) {
        return Err(NotPositiveDefinite);
    }
    let tolerance = PIVOT_RELATIVE_TOLERANCE * largest_diagonal;
    for j in 0..size {
        let (upto_j, below) = h.split_at_mut((j + 1) * stride);
        let row_j = &mut upto_j[j * stride..];
        let pivot = row_j[j] - row_j[..j].iter().map(|x| x * x).sum::<f64>();
        if !(pivot > tolerance && pivot.is_finite()) {
            return Err(NotPositiveDefinite);
        }
        let diagonal = pivot.sqrt();
        row_j[j] = diagonal;
        let row_j = &row_j[..j];
        for i in j + 1..size {
            let row_i = &mut below[(i - j - 1) * stride..(i - j) * stride];
            row_i[j] = (row_i[j] - dot(&row_i[..j], row_j)) / diagonal;
        }
    }
    Ok(())
}

/// Overwrites the `size` rows of `x` (each `width` long) by L⁻¹ x.
fn forward_substitute(l: &[f64], stride: usize, size: usize, x: &mut [f64], width: usize) {
    for f in 0..size {
        let (solved, rest) = x.split_at_mut(f * width);
        let row = &mut rest[..width];
        for (g, &lfg) in l[f * stride..f * stride + f].iter().enumerate() {
            for (o, &v) in row.iter_mut().zip(&solved[g * width..(g + 1) * width]) {
                *o -= lfg * v;
            }
        }
        let inverse = 1.0 / l[f * stride + f];
        row.iter_mut().for_each(|o| *o *= inverse);
    }
}

/// Overwrites the `size` rows of `x` (each `width` long) by L⁻ᵀ x.
fn back_substitute(l: &[f64], stride: usize, size: usize, x: &mut [f64], width: usize) {
    for f in (0..size).rev() {
        let (head, solved) = x.split_at_mut((f + 1) * width);
        let row = &mut head[f * width..];
        for g in f + 1..size {
            let lgf = l[g * stride + f];
            let solved_row = &solved[(g - f - 1) * width..(g - f) * width];
            for (o, &v) in row.iter_mut().zip(solved_row) {
                *o -= lgf * v;
            }
        }
        let inverse = 1.0 / l[f * stride + f];
        row.iter_mut().for_each(|o| *o *= inverse);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// xorshift64*: deterministic data without crates.
    struct Rng(u64);

    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let bits = self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11;
            2.0 * (bits as f64 / (1u64 << 53) as f64) - 1.0
        }

        fn vector(&mut self, len: usize, scale: f64) -> Vec<f64> {
            (0..len).map(|_| scale * self.uniform()).collect()
        }

        /// MᵀM / dim + shift·I, symmetric (PSD for shift = 0).
        fn gram(&mut self, dim: usize, shift: f64) -> Vec<f64> {
            let m = self.vector(dim * dim, 1.0);
            let mut out = vec![0.0; dim * dim];
            for i in 0..dim {
                for j in 0..dim {
                    let dot: f64 = (0..dim).map(|l| m[l * dim + i] * m[l * dim + j]).sum();
                    out[i * dim + j] = dot / dim as f64 + if i == j { shift } else { 0.0 };
                }
            }
            out
        }
    }

    struct Problem {
        n: usize,
        nx: usize,
        nu: usize,
        a: Vec<f64>,
        b: Vec<f64>,
        q: Vec<f64>,
        r: Vec<f64>,
        s: Vec<f64>,
        g: Vec<f64>,
        fixed: Vec<bool>,
        /// Given values of the fixed entries (free entries: noise, which must be ignored).
        step: Vec<f64>,
    }

    impl Problem {
        /// Stable-ish dynamics I + 0.3·noise, PSD Q, PD R, small S; each input fixed with
        /// probability `fixed_fraction`.
        fn random(seed: u64, n: usize, nx: usize, nu: usize, fixed_fraction: f64) -> Problem {
            let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
            let mut a = rng.vector(n * nx * nx, 0.3);
            for k in 0..n {
                for i in 0..nx {
                    a[k * nx * nx + i * nx + i] += 1.0;
                }
            }
            let b = rng.vector(n * nx * nu, 1.0);
            let q = (0..n).flat_map(|_| rng.gram(nx, 0.0)).collect();
            let r = (0..n).flat_map(|_| rng.gram(nu, 0.5)).collect();
            let s = rng.vector(n * nu * nx, 0.1);
            let g = rng.vector(n * nu, 1.0);
            let fixed = (0..n * nu)
                .map(|_| rng.uniform() < 2.0 * fixed_fraction - 1.0)
                .collect();
            let step = rng.vector(n * nu, 1.0);
            Problem {
                n,
                nx,
                nu,
                a,
                b,
                q,
                r,
                s,
                g,
                fixed,
                step,
            }
        }

        /// The minimiser by `solve`; where it takes the compiled-size recursion, the general
        /// one must agree with it (both Err, or steps within 1e-11 relative).
        fn riccati(&self) -> Result<Vec<f64>, NotPositiveDefinite> {
            let mut solver = Riccati::new(self.n, self.nx, self.nu);
            let run = |solver: &mut Riccati, general: bool| {
                let mut step = self.step.clone();
                let (a, b, q, r, s, g, f) = (
                    &self.a,
                    &self.b,
                    &self.q,
                    &self.r,
                    &self.s,
                    &self.g,
                    &self.fixed,
                );
                let result = if general {
                    solver.solve_general(a, b, q, r, s, g, f, &mut step)
                } else {
                    solver.solve(a, b, q, r, s, g, f, &mut step)
                };
                result.map(|()| step)
            };
            let chosen = run(&mut solver, false);
            let general = run(&mut solver, true);
            match (&chosen, &general) {
                (Ok(x), Ok(y)) => assert_close(x, y, 1e-11),
                (Err(_), Err(_)) => {}
                _ => panic!("the two recursions disagree: {chosen:?} against {general:?}"),
            }
            chosen
        }

        /// States Δx_1..Δx_N of the rollout of `u` from Δx_0 = 0.
        fn simulate(&self, u: &[f64]) -> Vec<f64> {
            let (nx, nu) = (self.nx, self.nu);
            let mut states = vec![0.0; self.n * nx];
            let mut x = vec![0.0; nx];
            for k in 0..self.n {
                let next = &mut states[k * nx..(k + 1) * nx];
                for (i, xi) in next.iter_mut().enumerate() {
                    let ax: f64 = (0..nx)
                        .map(|j| self.a[k * nx * nx + i * nx + j] * x[j])
                        .sum();
                    let bu: f64 = (0..nu)
                        .map(|j| self.b[k * nx * nu + i * nu + j] * u[k * nu + j])
                        .sum();
                    *xi = ax + bu;
                }
                x.copy_from_slice(next);
            }
            states
        }

        /// The objective, summed stage by stage along the rollout.
        fn objective(&self, u: &[f64]) -> f64 {
            let (nx, nu) = (self.nx, self.nu);
            let states = self.simulate(u);
            let mut total = 0.0;
            for k in 0..self.n {
                let uk = &u[k * nu..(k + 1) * nu];
                let next = &states[k * nx..(k + 1) * nx];
                let x = if k == 0 {
                    vec![0.0; nx]
                } else {
                    states[(k - 1) * nx..k * nx].to_vec()
                };
                for i in 0..nu {
                    for j in 0..nu {
                        total += 0.5 * uk[i] * self.r[k * nu * nu + i * nu + j] * uk[j];
                    }
                    for (j, &xj) in x.iter().enumerate() {
                        total += uk[i] * self.s[k * nu * nx + i * nx + j] * xj;
                    }
                    total += self.g[k * nu + i] * uk[i];
                }
                for i in 0..nx {
                    for j in 0..nx {
                        total += 0.5 * next[i] * self.q[k * nx * nx + i * nx + j] * next[j];
                    }
                }
            }
            total
        }

        /// Dense Hessian of the objective in u: Jᵀ Q J + R + (S J) + (S J)ᵀ, J the sensitivity
        /// Δx = J Δu built column by column by unit rollouts.
        fn dense_hessian(&self) -> Vec<f64> {
            let (n, nx, nu) = (self.n, self.nx, self.nu);
            let dim = n * nu;
            let mut jac = vec![0.0; n * nx * dim];
            for c in 0..dim {
                let mut unit = vec![0.0; dim];
                unit[c] = 1.0;
                for (row, v) in self.simulate(&unit).into_iter().enumerate() {
                    jac[row * dim + c] = v;
                }
            }
            let mut h = vec![0.0; dim * dim];
            for k in 0..n {
                // Q_{k+1} weighs Δx_{k+1}, rows k·nx.. of J.
                for c1 in 0..dim {
                    for c2 in 0..dim {
                        let mut v = 0.0;
                        for i in 0..nx {
                            for j in 0..nx {
                                v += jac[(k * nx + i) * dim + c1]
                                    * self.q[k * nx * nx + i * nx + j]
                                    * jac[(k * nx + j) * dim + c2];
                            }
                        }
                        h[c1 * dim + c2] += v;
                    }
                }
                for i in 0..nu {
                    for j in 0..nu {
                        h[(k * nu + i) * dim + k * nu + j] += self.r[k * nu * nu + i * nu + j];
                    }
                }
                // Δu_kᵀ S_k Δx_k with Δx_k = rows (k−1)·nx.. of J (Δx_0 = 0).
                if k > 0 {
                    for i in 0..nu {
                        for c in 0..dim {
                            let v: f64 = (0..nx)
                                .map(|l| {
                                    self.s[k * nu * nx + i * nx + l]
                                        * jac[((k - 1) * nx + l) * dim + c]
                                })
                                .sum();
                            h[(k * nu + i) * dim + c] += v;
                            h[c * dim + k * nu + i] += v;
                        }
                    }
                }
            }
            h
        }

        /// Solves H_FF x_F = −(g_F + H_FJ d_J) by Gaussian elimination with partial pivoting.
        fn dense(&self) -> Vec<f64> {
            let dim = self.n * self.nu;
            let h = self.dense_hessian();
            let free: Vec<usize> = (0..dim).filter(|&i| !self.fixed[i]).collect();
            let m = free.len();
            let mut aug = vec![0.0; m * (m + 1)];
            for (r, &i) in free.iter().enumerate() {
                for (c, &j) in free.iter().enumerate() {
                    aug[r * (m + 1) + c] = h[i * dim + j];
                }
                let coupling: f64 = (0..dim)
                    .filter(|&j| self.fixed[j])
                    .map(|j| h[i * dim + j] * self.step[j])
                    .sum();
                aug[r * (m + 1) + m] = -(self.g[i] + coupling);
            }
            for col in 0..m {
                let pivot_row = (col..m)
                    .max_by(|&x, &y| {
                        aug[x * (m + 1) + col]
                            .abs()
                            .total_cmp(&aug[y * (m + 1) + col].abs())
                    })
                    .unwrap();
                for c in 0..=m {
                    aug.swap(col * (m + 1) + c, pivot_row * (m + 1) + c);
                }
                for row in col + 1..m {
                    let factor = aug[row * (m + 1) + col] / aug[col * (m + 1) + col];
                    for c in col..=m {
                        aug[row * (m + 1) + c] -= factor * aug[col * (m + 1) + c];
                    }
                }
            }
            let mut x = vec![0.0; m];
            for row in (0..m).rev() {
                let tail: f64 = (row + 1..m).map(|c| aug[row * (m + 1) + c] * x[c]).sum();
                x[row] = (aug[row * (m + 1) + m] - tail) / aug[row * (m + 1) + row];
            }
            let mut step = self.step.clone();
            for (r, &i) in free.iter().enumerate() {
                step[i] = x[r];
            }
            step
        }
    }

    /// ‖x − reference‖∞ ≤ tolerance · max(1, ‖reference‖∞).
    fn assert_close(x: &[f64], reference: &[f64], tolerance: f64) {
        let scale = reference.iter().fold(1.0_f64, |m, v| m.max(v.abs()));
        let error = x
            .iter()
            .zip(reference)
            .fold(0.0_f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            error <= tolerance * scale,
            "error {error:e} at scale {scale:e}"
        );
    }

    fn assert_matches_dense(problem: &Problem) {
        let step = problem.riccati().expect("positive definite");
        for i in (0..step.len()).filter(|&i| problem.fixed[i]) {
            assert_eq!(
                step[i].to_bits(),
                problem.step[i].to_bits(),
                "fixed entry {i} changed"
            );
        }
        assert_close(&step, &problem.dense(), 1e-9);
    }

    #[test]
    fn no_input_fixed_matches_the_dense_solve() {
        for seed in 0..5 {
            assert_matches_dense(&Problem::random(seed, 10, 6, 4, 0.0));
        }
    }

    #[test]
    fn a_random_subset_fixed_matches_the_dense_solve() {
        for seed in 10..20 {
            let problem = Problem::random(seed, 10, 6, 4, 0.3);
            assert!(problem.fixed.iter().any(|&f| f) && problem.fixed.iter().any(|&f| !f));
            assert_matches_dense(&problem);
        }
    }

    #[test]
    fn a_stage_all_fixed_and_a_stage_none_fixed_match_the_dense_solve() {
        for seed in 20..25 {
            let mut problem = Problem::random(seed, 10, 6, 4, 0.3);
            let nu = problem.nu;
            problem.fixed[3 * nu..4 * nu].fill(true);
            problem.fixed[4 * nu..5 * nu].fill(false);
            // The first and last stages too, where the recursion starts and ends.
            problem.fixed[..nu].fill(true);
            problem.fixed[9 * nu..].fill(true);
            assert_matches_dense(&problem);
        }
    }

    #[test]
    fn all_inputs_fixed_leave_the_step_unchanged() {
        let mut problem = Problem::random(30, 10, 6, 4, 0.0);
        problem.fixed.fill(true);
        let step = problem.riccati().expect("nothing to factorise");
        assert_eq!(step, problem.step);
    }

    #[test]
    fn other_sizes_match_the_dense_solve() {
        // (3, 2), (9, 6), (12, 8) and (24, 16) run the compiled-size recursion too.
        let sizes = [
            (1, 1, 1),
            (4, 3, 5),
            (10, 3, 5),
            (3, 1, 2),
            (2, 5, 1),
            (5, 3, 2),
            (6, 9, 6),
            (4, 12, 8),
            (2, 24, 16),
        ];
        for (n, nx, nu) in sizes {
            for (seed, fraction) in [(40, 0.0), (41, 0.3), (42, 0.3), (43, 0.6)] {
                let problem = Problem::random(seed, n, nx, nu, fraction);
                if problem.fixed.iter().all(|&f| f) {
                    continue;
                }
                assert_matches_dense(&problem);
            }
        }
    }

    #[test]
    fn an_indefinite_input_weight_without_state_weight_is_rejected() {
        let mut problem = Problem::random(50, 10, 6, 4, 0.0);
        problem.q.fill(0.0);
        problem.s.fill(0.0);
        problem.r[5 * 16 + 2 * 4 + 2] = -0.3; // R_5[2][2]
        assert_eq!(problem.riccati(), Err(NotPositiveDefinite));
        // Fixing the input with the negative weight makes the problem convex again.
        problem.fixed[5 * 4 + 2] = true;
        assert_matches_dense(&problem);
    }

    #[test]
    fn a_singular_block_is_rejected() {
        let mut problem = Problem::random(51, 4, 3, 2, 0.0);
        problem.q.fill(0.0);
        problem.s.fill(0.0);
        problem.r[2 * 4..3 * 4].fill(0.0); // R_2 = 0: stage 2 costs nothing
        assert_eq!(problem.riccati(), Err(NotPositiveDefinite));
    }

    #[test]
    fn a_block_singular_to_working_precision_is_rejected_at_any_scale() {
        // R_1 = σ [[1, 2], [2, 4 + ε]], Q = S = 0, so H_FF = R_1: its second pivot is σ ε, and
        // its ratio to the largest diagonal entry σ (4 + ε) is ε / 4, against the relative
        // tolerance 1e-12. Both recursions run (3 × 2 is a compiled size).
        for sigma in [1e-3, 1.0, 1e3] {
            for (epsilon, singular) in [(3e-12, true), (1e-11, false)] {
                let mut problem = Problem::random(54, 3, 3, 2, 0.0);
                problem.q.fill(0.0);
                problem.s.fill(0.0);
                problem.r[4..8].copy_from_slice(&[
                    sigma,
                    2.0 * sigma,
                    2.0 * sigma,
                    sigma * (4.0 + epsilon),
                ]);
                let result = problem.riccati();
                assert_eq!(
                    result.is_err(),
                    singular,
                    "σ {sigma}, ε {epsilon}: {result:?}"
                );
            }
        }
    }

    #[test]
    fn non_finite_data_are_never_ok() {
        let mut problem = Problem::random(52, 10, 6, 4, 0.3);
        let free = problem.fixed.iter().position(|&f| !f).unwrap();
        problem.g[free] = f64::NAN;
        assert_eq!(problem.riccati(), Err(NotPositiveDefinite));
        let mut problem = Problem::random(53, 10, 6, 4, 0.3);
        problem.a[7 * 36 + 4] = f64::INFINITY; // A_7[0][4]
        assert_eq!(problem.riccati(), Err(NotPositiveDefinite));
    }

    #[test]
    fn the_minimiser_beats_random_perturbations_of_the_free_entries() {
        for seed in 60..64 {
            let problem = Problem::random(seed, 10, 6, 4, 0.3);
            let step = problem.riccati().unwrap();
            let best = problem.objective(&step);
            let mut rng = Rng(seed + 1);
            for trial in 0..50 {
                let scale = 10f64.powi(trial % 5 - 3);
                let mut perturbed = step.clone();
                for (i, v) in perturbed.iter_mut().enumerate() {
                    if !problem.fixed[i] {
                        *v += scale * rng.uniform();
                    }
                }
                let value = problem.objective(&perturbed);
                assert!(
                    value >= best - 1e-12 * best.abs().max(1.0),
                    "trial {trial}: {value} < {best}"
                );
            }
        }
    }

    #[test]
    fn the_gradient_on_the_free_entries_vanishes_at_the_minimiser() {
        for (seed, n, nx, nu) in [(70, 10, 6, 4), (71, 4, 3, 5), (72, 1, 1, 1)] {
            let problem = Problem::random(seed, n, nx, nu, 0.3);
            let step = problem.riccati().unwrap();
            // Central differences are exact on a quadratic up to rounding.
            let delta = 1e-3;
            let gradient = |u: &[f64], i: usize| {
                let (mut plus, mut minus) = (u.to_vec(), u.to_vec());
                plus[i] += delta;
                minus[i] -= delta;
                (problem.objective(&plus) - problem.objective(&minus)) / (2.0 * delta)
            };
            let zero: Vec<f64> = (0..step.len())
                .map(|i| if problem.fixed[i] { step[i] } else { 0.0 })
                .collect();
            for i in (0..step.len()).filter(|&i| !problem.fixed[i]) {
                let scale = gradient(&zero, i).abs().max(1.0);
                let at_minimiser = gradient(&step, i);
                assert!(
                    at_minimiser.abs() <= 1e-7 * scale,
                    "entry {i}: {at_minimiser:e}"
                );
            }
        }
    }

    #[test]
    fn a_reused_workspace_gives_the_same_answer() {
        let first = Problem::random(80, 10, 6, 4, 0.3);
        let second = Problem::random(81, 10, 6, 4, 0.2);
        let mut solver = Riccati::new(10, 6, 4);
        let solve = |solver: &mut Riccati, p: &Problem| {
            let mut step = p.step.clone();
            solver
                .solve(&p.a, &p.b, &p.q, &p.r, &p.s, &p.g, &p.fixed, &mut step)
                .unwrap();
            step
        };
        let once = solve(&mut solver, &first);
        solve(&mut solver, &second);
        assert_eq!(solve(&mut solver, &first), once);
        assert_eq!(
            solver.floats(),
            3 * 36 + 4 * 6 + 3 * 24 + 16 + 2 * 4 + 10 * 4 * 7 + 10 * (2 * 16 + 2 * 24)
        );
    }

    #[test]
    fn a_frozen_solve_with_the_same_matrices_is_the_full_one() {
        // Same A, B, Q, R, S and fixed set, a new gradient and new fixed values: the kept
        // factorization gives the minimiser of the new problem exactly (to rounding), from the
        // compiled recursion (6 × 4) and from the general one (3 × 5, 2 × 1).
        for (seed, n, nx, nu) in [(71, 10, 6, 4), (73, 4, 3, 5), (75, 6, 2, 1)] {
            let first = Problem::random(seed, n, nx, nu, 0.3);
            let mut second = Problem::random(seed + 1, n, nx, nu, 0.3);
            second.a.clone_from(&first.a);
            second.b.clone_from(&first.b);
            second.q.clone_from(&first.q);
            second.r.clone_from(&first.r);
            second.s.clone_from(&first.s);
            second.fixed.clone_from(&first.fixed);
            let mut solver = Riccati::new(n, nx, nu);
            let mut step = first.step.clone();
            let p = &first;
            solver
                .solve(&p.a, &p.b, &p.q, &p.r, &p.s, &p.g, &p.fixed, &mut step)
                .unwrap();
            let q = &second;
            let mut frozen = second.step.clone();
            solver
                .solve_frozen(&q.a, &q.b, &q.r, &q.s, &q.g, &q.fixed, &mut frozen)
                .expect("kept")
                .unwrap();
            assert_close(&frozen, &second.dense(), 1e-10);
            // another fixed set, or after `forget`: none kept
            let mut other = second.fixed.clone();
            other[0] = !other[0];
            assert!(solver
                .solve_frozen(&q.a, &q.b, &q.r, &q.s, &q.g, &other, &mut frozen)
                .is_none());
            solver.forget();
            assert!(solver
                .solve_frozen(&q.a, &q.b, &q.r, &q.s, &q.g, &q.fixed, &mut frozen)
                .is_none());
        }
    }
}
