//! Limited-memory BFGS on the fixed-point residual, with the cautious-BFGS safeguard.
//!
//! Pairs are `s = u⁺ − u`, `y = R(u⁺) − R(u)`; a pair is stored only if
//! `⟨s, y⟩ / ‖s‖² ≥ ε ‖R‖` (Li & Fukushima's cautious update), which keeps the inverse-Hessian
//! estimate positive definite on nonconvex problems.

/// ε of the cautious update.
const CBFGS_EPSILON: f64 = 1e-8;
/// Pairs with ⟨s, y⟩ below this are never stored (curvature lost in rounding).
const MIN_SY: f64 = 1e-14;

/// Ring buffer of the last `memory` pairs and the two-loop recursion.
#[derive(Debug)]
pub(crate) struct Lbfgs {
    n: usize,
    memory: usize,
    s: Vec<f64>,
    y: Vec<f64>,
    rho: Vec<f64>,
    alpha: Vec<f64>,
    /// Number of stored pairs.
    len: usize,
    /// Slot of the newest pair (valid when `len > 0`).
    newest: usize,
    /// Scaling of the initial inverse Hessian, ⟨s, y⟩ / ⟨y, y⟩ of the newest pair.
    h0: f64,
}

impl Lbfgs {
    pub(crate) fn new(n: usize, memory: usize) -> Self {
        Lbfgs {
            n,
            memory,
            s: vec![0.0; n * memory],
            y: vec![0.0; n * memory],
            rho: vec![0.0; memory],
            alpha: vec![0.0; memory],
            len: 0,
            newest: 0,
            h0: 1.0,
        }
    }

    /// Floats held by the buffers.
    pub(crate) fn floats(&self) -> usize {
        2 * self.n * self.memory + 2 * self.memory
    }

    pub(crate) fn reset(&mut self) {
        self.len = 0;
    }

    /// Forgets all but the newest `k` pairs.
    pub(crate) fn keep_newest(&mut self, k: usize) {
        self.len = self.len.min(k);
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Offers the pair `s = u_new − u_old`, `y = r_new − r_old`; returns whether it was kept.
    pub(crate) fn update(
        &mut self,
        u_new: &[f64],
        u_old: &[f64],
        r_new: &[f64],
        r_old: &[f64],
        r_norm: f64,
    ) -> bool {
        // Decide before writing, so a rejected pair never overwrites the oldest stored one.
        let (mut sy, mut ss, mut yy) = (0.0, 0.0, 0.0);
        for i in 0..self.n {
            let s = u_new[i] - u_old[i];
            let y = r_new[i] - r_old[i];
            sy += s * y;
            ss += s * s;
            yy += y * y;
        }
        if !(sy > MIN_SY && ss > 0.0 && yy > 0.0 && sy.is_finite() && yy.is_finite())
            || sy / ss < CBFGS_EPSILON * r_norm
        {
            return false;
        }
        let slot = if self.len == 0 {
            0
        } else {
            (self.newest + 1) % self.memory
        };
        let range = slot * self.n..(slot + 1) * self.n;
        for (((s, y), (un, uo)), (rn, ro)) in self.s[range.clone()]
            .iter_mut()
            .zip(&mut self.y[range])
            .zip(u_new.iter().zip(u_old))
            .zip(r_new.iter().zip(r_old))
        {
            *s = un - uo;
            *y = rn - ro;
        }
        self.rho[slot] = 1.0 / sy;
        self.h0 = sy / yy;
        self.newest = slot;
        self.len = (self.len + 1).min(self.memory);
        true
    }

    /// Replaces `q` by H q, H the L-BFGS inverse-Hessian estimate (two-loop recursion).
    ///
    /// Each update of q is fused with the inner product the next step needs, so q is read
    /// once per stored pair and loop.
    pub(crate) fn apply(&mut self, q: &mut [f64]) {
        let (n, m) = (self.n, self.memory);
        if self.len == 0 {
            q.iter_mut().for_each(|qj| *qj *= self.h0);
            return;
        }
        let slot = |k: usize| (self.newest + m - k) % m;
        // First loop, newest to oldest: α_i = ρ_i ⟨s_i, q⟩, q −= α_i y_i.
        let mut sq = dot(&self.s[slot(0) * n..][..n], q);
        for k in 0..self.len {
            let i = slot(k);
            let a = self.rho[i] * sq;
            self.alpha[i] = a;
            let y = &self.y[i * n..][..n];
            if k + 1 < self.len {
                sq = axpy_dot(q, -a, y, &self.s[slot(k + 1) * n..][..n]);
            } else {
                q.iter_mut().zip(y).for_each(|(qj, yj)| *qj -= a * yj);
            }
        }
        q.iter_mut().for_each(|qj| *qj *= self.h0);
        // Second loop, oldest to newest: β = ρ_i ⟨y_i, q⟩, q += (α_i − β) s_i.
        let mut yq = dot(&self.y[slot(self.len - 1) * n..][..n], q);
        for k in (0..self.len).rev() {
            let i = slot(k);
            let c = self.alpha[i] - self.rho[i] * yq;
            let s = &self.s[i * n..][..n];
            if k > 0 {
                yq = axpy_dot(q, c, s, &self.y[slot(k - 1) * n..][..n]);
            } else {
                q.iter_mut().zip(s).for_each(|(qj, sj)| *qj += c * sj);
            }
        }
    }
}

/// q += a x, returning ⟨z, q⟩ of the updated q (eight partial sums, see [`dot`]).
#[inline]
fn axpy_dot(q: &mut [f64], a: f64, x: &[f64], z: &[f64]) -> f64 {
    let n = q.len().min(x.len()).min(z.len());
    let (q, x, z) = (&mut q[..n], &x[..n], &z[..n]);
    let split = n - n % 8;
    let (qh, qt) = q.split_at_mut(split);
    let mut acc = [0.0f64; 8];
    for ((qc, xc), zc) in qh
        .chunks_exact_mut(8)
        .zip(x.chunks_exact(8))
        .zip(z.chunks_exact(8))
    {
        for k in 0..8 {
            qc[k] += a * xc[k];
            acc[k] += zc[k] * qc[k];
        }
    }
    let mut tail = 0.0;
    for ((qj, xj), zj) in qt.iter_mut().zip(&x[split..]).zip(&z[split..]) {
        *qj += a * xj;
        tail += zj * *qj;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// Whether every entry is finite, without an early exit so that it vectorises
/// (x · 0 is NaN exactly for NaN and ±∞).
#[inline]
pub(crate) fn all_finite(v: &[f64]) -> bool {
    let mut acc = [0.0f64; 8];
    let chunks = v.chunks_exact(8);
    let mut tail = 0.0;
    for x in chunks.remainder() {
        tail += x * 0.0;
    }
    for c in chunks {
        for k in 0..8 {
            acc[k] += c[k] * 0.0;
        }
    }
    acc.iter().sum::<f64>() + tail == 0.0
}

/// ⟨a, b⟩ with eight partial sums: a single running sum would make every product wait for
/// the previous addition, which dominated the two-loop recursion.
#[inline]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    let mut acc = [0.0f64; 8];
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two-loop recursion must satisfy the secant equation H y = s for the newest pair and
    /// keep H positive definite (R(u) = A u, A SPD, so every pair has positive curvature).
    #[test]
    fn satisfies_the_secant_equation_and_stays_positive_definite() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]];
        let mul = |v: &[f64]| -> Vec<f64> { (0..3).map(|i| dot(&a[i], v)).collect() };
        let mut lb = Lbfgs::new(3, 2);
        let points = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.5, 1.0, 1.0],
        ];
        for w in points.windows(2) {
            let (r0, r1) = (mul(&w[0]), mul(&w[1]));
            assert!(lb.update(&w[1], &w[0], &r1, &r0, 1.0));
            let s: Vec<f64> = w[1].iter().zip(&w[0]).map(|(x, y)| x - y).collect();
            let mut q: Vec<f64> = r1.iter().zip(&r0).map(|(x, y)| x - y).collect();
            lb.apply(&mut q);
            for (qi, si) in q.iter().zip(&s) {
                assert!((qi - si).abs() < 1e-12, "H y = {q:?}, s = {s:?}");
            }
        }
        for v in [[1.0, 0.0, 0.0], [0.3, -1.2, 2.0], [-1.0, 1.0, 1.0]] {
            let mut q = v.to_vec();
            lb.apply(&mut q);
            assert!(dot(&q, &v) > 0.0);
        }
    }

    #[test]
    fn cautious_update_rejects_negative_curvature() {
        let mut lb = Lbfgs::new(2, 3);
        assert!(!lb.update(&[1.0, 0.0], &[0.0, 0.0], &[-1.0, 0.0], &[0.0, 0.0], 1.0));
        assert!(lb.is_empty());
        assert!(lb.update(&[1.0, 0.0], &[0.0, 0.0], &[1.0, 0.0], &[0.0, 0.0], 1.0));
        // Memory full of one good pair: rejecting a bad one keeps it.
        assert!(!lb.update(&[0.0, 1.0], &[0.0, 0.0], &[0.0, -1.0], &[0.0, 0.0], 1.0));
        assert!(!lb.is_empty());
    }

    /// Each condition of the update's guard rejects a pair on its own: ⟨s, y⟩ at the floor
    /// MIN_SY, ⟨s, y⟩ = 0 (the cautious test cannot reject it when ‖R‖ = 0), and a positive
    /// but too small ⟨s, y⟩/‖s‖² (the cautious test alone).
    #[test]
    fn every_condition_of_the_guard_rejects_on_its_own() {
        let mut lb = Lbfgs::new(2, 3);
        let zero = [0.0, 0.0];
        // ⟨s, y⟩ = MIN_SY exactly (s = e0, y = MIN_SY e0): not above the floor.
        assert!(!lb.update(&[1.0, 0.0], &zero, &[MIN_SY, 0.0], &zero, 0.0));
        // s ⟂ y: no curvature along s, whatever ‖s‖ and ‖y‖.
        assert!(!lb.update(&[1.0, 0.0], &zero, &[0.0, 1.0], &zero, 0.0));
        // ⟨s, y⟩/‖s‖² = 1e-9 < ε ‖R‖ = 1e-8: rejected by the cautious test only.
        assert!(!lb.update(&[1.0, 0.0], &zero, &[1e-9, 0.0], &zero, 1.0));
        assert!(lb.is_empty());
        // The same pair with ‖R‖ small enough passes, and so does ⟨s, y⟩/‖s‖² = ε ‖R‖ exactly
        // (the cautious test asks for ≥).
        assert!(lb.update(&[1.0, 0.0], &zero, &[1e-9, 0.0], &zero, 0.01));
        assert!(lb.update(&[1.0, 0.0], &zero, &[CBFGS_EPSILON, 0.0], &zero, 1.0));
        // Non-finite curvature is never stored.
        assert!(!lb.update(&[1.0, 0.0], &zero, &[f64::INFINITY, 0.0], &zero, 0.0));
        assert!(!lb.update(&[1e300, 0.0], &zero, &[1e300, 1e300], &zero, 0.0));
    }

    /// With no pairs stored, H is h0·I: the identity before any pair, and after a reset the
    /// scaling ⟨s, y⟩/⟨y, y⟩ of the last pair stored (the engine only applies a non-empty memory,
    /// so this is the function's own contract).
    #[test]
    fn empty_memory_applies_the_initial_scaling() {
        let mut lb = Lbfgs::new(2, 2);
        let mut q = [3.0, -1.0];
        lb.apply(&mut q);
        assert_eq!(q, [3.0, -1.0]);
        // s = (2, 0), y = (1, 0): h0 = 2.
        assert!(lb.update(&[2.0, 0.0], &[0.0, 0.0], &[1.0, 0.0], &[0.0, 0.0], 1.0));
        lb.reset();
        let mut q = [3.0, -1.0];
        lb.apply(&mut q);
        assert_eq!(q, [6.0, -2.0]);
    }

    /// The two-loop recursion equals the dense BFGS recursion over the stored pairs, oldest first:
    /// H ← (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ from H = h0·I, h0 of the newest pair. Memory 3
    /// with 5 pairs, so the ring buffer has wrapped and the two oldest pairs must be gone.
    #[test]
    fn two_loop_recursion_equals_the_dense_bfgs_recursion() {
        const N: usize = 4;
        let a = [
            [5.0, 1.0, 0.5, 0.0],
            [1.0, 4.0, 0.3, 0.2],
            [0.5, 0.3, 3.0, 0.1],
            [0.0, 0.2, 0.1, 1.0],
        ];
        let mul = |v: &[f64]| -> Vec<f64> { (0..N).map(|i| dot(&a[i], v)).collect() };
        let points = [
            [0.0, 0.0, 0.0, 0.0],
            [1.0, 0.2, 0.0, -0.3],
            [0.4, 1.1, 0.5, 0.0],
            [-0.2, 0.3, 1.4, 0.6],
            [0.9, -0.5, 0.2, 1.3],
            [0.1, 0.7, -0.8, 0.4],
        ];
        let mut lb = Lbfgs::new(N, 3);
        let mut pairs = Vec::new();
        for w in points.windows(2) {
            let (r0, r1) = (mul(&w[0]), mul(&w[1]));
            assert!(lb.update(&w[1], &w[0], &r1, &r0, 1.0));
            let s: Vec<f64> = (0..N).map(|i| w[1][i] - w[0][i]).collect();
            let y: Vec<f64> = (0..N).map(|i| r1[i] - r0[i]).collect();
            pairs.push((s, y));
        }
        let kept = &pairs[pairs.len() - 3..];
        let (s_new, y_new) = kept.last().unwrap();
        let h0 = dot(s_new, y_new) / dot(y_new, y_new);
        let mut h = [[0.0; N]; N];
        for (i, row) in h.iter_mut().enumerate() {
            row[i] = h0;
        }
        for (s, y) in kept {
            let rho = 1.0 / dot(s, y);
            // V = I − ρ y sᵀ; H ← Vᵀ H V + ρ s sᵀ.
            let v = |i: usize, j: usize| f64::from(u8::from(i == j)) - rho * y[i] * s[j];
            let mut next = [[0.0; N]; N];
            for (i, row) in next.iter_mut().enumerate() {
                for (j, x) in row.iter_mut().enumerate() {
                    let mut acc = rho * s[i] * s[j];
                    for (k, h_row) in h.iter().enumerate() {
                        for (l, &h_kl) in h_row.iter().enumerate() {
                            acc += v(k, i) * h_kl * v(l, j);
                        }
                    }
                    *x = acc;
                }
            }
            h = next;
        }
        for q0 in [
            [1.0, 0.0, 0.0, 0.0],
            [0.3, -1.2, 2.0, 0.5],
            [-1.0, 1.0, 1.0, -2.0],
        ] {
            let mut q = q0.to_vec();
            lb.apply(&mut q);
            for (qi, h_row) in q.iter().zip(&h) {
                let expected = dot(h_row, &q0);
                assert!(
                    (qi - expected).abs() < 1e-12 * (1.0 + expected.abs()),
                    "{q:?}"
                );
            }
        }
    }
}
