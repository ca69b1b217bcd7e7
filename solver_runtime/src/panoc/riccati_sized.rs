//! The Riccati recursion of [`super::riccati`] for sizes known at compile time.
//!
//! At the formations' sizes (nx = 3n, nu = 2n) the general recursion spends ~13 instructions
//! per multiply-add on loops of 4–6 entries whose lengths are known only at run time (131 k
//! instructions a solve at N = 10, n = 2). Here every stage matrix is a fixed-size array, so
//! the compiler unrolls and vectorises the products, and a fixed input is eliminated without
//! gathering the free ones: its row and column of H_uu become the identity's, its row of H_ux
//! zero and its entry of h −d_i, which gives Δu_i = d_i and the free inputs their minimiser
//! with Δu_i = d_i moved into their linear term (h_F += H_Fi d_i); its cross term with Δx
//! (d_i times the original row i of H_ux) goes into p_k. The sizes stay fixed throughout.

use super::riccati::{NotPositiveDefinite, PIVOT_RELATIVE_TOLERANCE};

type Mat<const R: usize, const C: usize> = [[f64; C]; R];

/// y += a x over a whole row: a fixed-length loop the compiler unrolls.
#[inline(always)]
fn axpy<const N: usize>(y: &mut [f64; N], a: f64, x: &[f64; N]) {
    for (yi, &xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

fn load<const R: usize, const C: usize>(data: &[f64]) -> Mat<R, C> {
    let mut m = [[0.0; C]; R];
    for (row, chunk) in m.iter_mut().zip(data.chunks_exact(C)) {
        row.copy_from_slice(chunk);
    }
    m
}

/// L with L Lᵀ = h (lower triangle), or an error where a pivot is not clearly positive.
fn cholesky<const N: usize>(h: &Mat<N, N>) -> Result<Mat<N, N>, NotPositiveDefinite> {
    let scale = (0..N).fold(0.0f64, |m, i| m.max(h[i][i]));
    if !(scale.is_finite() && scale > 0.0) {
        return Err(NotPositiveDefinite);
    }
    let mut l = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..=i {
            let v = h[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                // (also false for NaN)
                if v.partial_cmp(&(PIVOT_RELATIVE_TOLERANCE * scale))
                    != Some(std::cmp::Ordering::Greater)
                {
                    return Err(NotPositiveDefinite);
                }
                l[i][i] = v.sqrt();
            } else {
                l[i][j] = v / l[j][j];
            }
        }
    }
    Ok(l)
}

/// x = −(L Lᵀ)⁻¹ b, column by column of the nx + 1 right-hand sides (H_ux and h).
fn solve_negated<const NU: usize, const NX: usize>(
    l: &Mat<NU, NU>,
    h_ux: &Mat<NU, NX>,
    h: &[f64; NU],
) -> (Mat<NU, NX>, [f64; NU]) {
    let mut k = *h_ux;
    let mut kappa = *h;
    // forward: L y = b
    for i in 0..NU {
        for j in 0..i {
            let (lij, k_j) = (l[i][j], k[j]);
            axpy(&mut k[i], -lij, &k_j);
            kappa[i] -= lij * kappa[j];
        }
        let inv = 1.0 / l[i][i];
        k[i].iter_mut().for_each(|v| *v *= inv);
        kappa[i] *= inv;
    }
    // backward: Lᵀ x = y, negated
    for i in (0..NU).rev() {
        for j in i + 1..NU {
            let (lji, k_j) = (l[j][i], k[j]);
            axpy(&mut k[i], -lji, &k_j);
            kappa[i] -= lji * kappa[j];
        }
        let inv = 1.0 / l[i][i];
        k[i].iter_mut().for_each(|v| *v *= inv);
        kappa[i] *= inv;
    }
    for row in k.iter_mut() {
        for v in row.iter_mut() {
            *v = -*v;
        }
    }
    for v in kappa.iter_mut() {
        *v = -*v;
    }
    (k, kappa)
}

/// The recursion for N stages of NX states and NU inputs; `gains` (N·NU·NX) and `offsets`
/// (N·NU) hold each stage's K_k and κ_k between the passes. Same contract as
/// [`super::riccati::Riccati::solve`].
#[allow(clippy::too_many_arguments)] // the six stage matrices, the free set, the step, the workspace
#[allow(clippy::needless_range_loop)] // index loops over fixed-size arrays unroll best
pub(super) fn solve<const NX: usize, const NU: usize>(
    a: &[f64],
    b: &[f64],
    q: &[f64],
    r: &[f64],
    s: &[f64],
    g: &[f64],
    fixed: &[bool],
    step: &mut [f64],
    gains: &mut [f64],
    offsets: &mut [f64],
    factors: &mut [f64],
) -> Result<(), NotPositiveDefinite> {
    let n = g.len() / NU;
    if n == 0 {
        return Ok(());
    }
    let mut p_mat: Mat<NX, NX> = load(&q[(n - 1) * NX * NX..n * NX * NX]);
    let mut p_vec = [0.0; NX];
    for k in (0..n).rev() {
        let ak: Mat<NX, NX> = load(&a[k * NX * NX..(k + 1) * NX * NX]);
        let bk: Mat<NX, NU> = load(&b[k * NX * NU..(k + 1) * NX * NU]);
        let rk: Mat<NU, NU> = load(&r[k * NU * NU..(k + 1) * NU * NU]);
        let sk: Mat<NU, NX> = load(&s[k * NU * NX..(k + 1) * NU * NX]);
        // P B, then H_uu = R + Bᵀ P B, H_ux = S + (P B)ᵀ A, h = g + Bᵀ p, row by row. (Skipping
        // the zeros of A and B, most of a unicycle's, measured no fewer instructions: the
        // branches cost what the products saved.)
        let mut pb = [[0.0; NU]; NX];
        for (pb_i, p_i) in pb.iter_mut().zip(&p_mat) {
            for (&pim, b_m) in p_i.iter().zip(&bk) {
                axpy(pb_i, pim, b_m);
            }
        }
        let mut h_uu = rk;
        let mut h_ux = sk;
        let mut h = [0.0; NU];
        h.copy_from_slice(&g[k * NU..(k + 1) * NU]);
        for ((b_m, pb_m), (a_m, &p_m)) in bk.iter().zip(&pb).zip(ak.iter().zip(&p_vec)) {
            for i in 0..NU {
                axpy(&mut h_uu[i], b_m[i], pb_m);
                axpy(&mut h_ux[i], pb_m[i], a_m);
                h[i] += b_m[i] * p_m;
            }
        }
        let stored = &mut factors[k * factor_len::<NX, NU>()..(k + 1) * factor_len::<NX, NU>()];
        let (l_out, rest) = stored.split_at_mut(NU * NU);
        let (h_uu_out, rest) = rest.split_at_mut(NU * NU);
        let (h_ux_out, h_ux_orig_out) = rest.split_at_mut(NU * NX);
        store(h_uu_out, &h_uu);
        store(h_ux_orig_out, &h_ux);
        // Fixed inputs: Δu_i = d_i, moved into the free inputs' linear term and into p_k.
        let fixed_k = &fixed[k * NU..(k + 1) * NU];
        let mut p_fixed = [0.0; NX];
        for i in 0..NU {
            if !fixed_k[i] {
                continue;
            }
            let d = step[k * NU + i];
            for j in 0..NU {
                if !fixed_k[j] {
                    h[j] += h_uu[j][i] * d;
                }
            }
            for c in 0..NX {
                p_fixed[c] += d * h_ux[i][c];
            }
        }
        for i in 0..NU {
            if fixed_k[i] {
                for j in 0..NU {
                    h_uu[i][j] = 0.0;
                    h_uu[j][i] = 0.0;
                }
                h_uu[i][i] = 1.0;
                h_ux[i] = [0.0; NX];
                h[i] = -step[k * NU + i];
            }
        }
        let l = cholesky(&h_uu)?;
        store(l_out, &l);
        store(h_ux_out, &h_ux);
        let (gain, offset) = solve_negated(&l, &h_ux, &h);
        for (dst, row) in gains[k * NU * NX..(k + 1) * NU * NX]
            .chunks_exact_mut(NX)
            .zip(&gain)
        {
            dst.copy_from_slice(row);
        }
        offsets[k * NU..(k + 1) * NU].copy_from_slice(&offset);
        if k == 0 {
            break; // Δx_0 = 0: V_0 is not needed
        }
        // P_k = Q_k + Aᵀ P A + H_uxᵀ K, p_k = Aᵀ p + H_uxᵀ κ + Σ_fixed d_i H_ux,i (original rows).
        let mut pa = [[0.0; NX]; NX];
        for (pa_i, p_i) in pa.iter_mut().zip(&p_mat) {
            for (&pim, a_m) in p_i.iter().zip(&ak) {
                axpy(pa_i, pim, a_m);
            }
        }
        let mut next: Mat<NX, NX> = load(&q[(k - 1) * NX * NX..k * NX * NX]);
        let mut next_vec = p_fixed;
        for ((a_m, pa_m), &p_m) in ak.iter().zip(&pa).zip(&p_vec) {
            for i in 0..NX {
                axpy(&mut next[i], a_m[i], pa_m);
                next_vec[i] += a_m[i] * p_m;
            }
        }
        for ((h_j, gain_j), &offset_j) in h_ux.iter().zip(&gain).zip(&offset) {
            for i in 0..NX {
                axpy(&mut next[i], h_j[i], gain_j);
                next_vec[i] += h_j[i] * offset_j;
            }
        }
        for i in 0..NX {
            for c in 0..i {
                let v = 0.5 * (next[i][c] + next[c][i]);
                next[i][c] = v;
                next[c][i] = v;
            }
        }
        p_mat = next;
        p_vec = next_vec;
    }
    forward::<NX, NU>(a, b, fixed, step, gains, offsets)
}

/// Δu_k = K_k Δx_k + κ_k, Δx_{k+1} = A_k Δx_k + B_k Δu_k from Δx_0 = 0, into the free entries.
fn forward<const NX: usize, const NU: usize>(
    a: &[f64],
    b: &[f64],
    fixed: &[bool],
    step: &mut [f64],
    gains: &[f64],
    offsets: &[f64],
) -> Result<(), NotPositiveDefinite> {
    let n = offsets.len() / NU;
    let mut dx = [0.0; NX];
    for k in 0..n {
        let mut du = [0.0; NU];
        du.copy_from_slice(&offsets[k * NU..(k + 1) * NU]);
        for (du_i, gain_i) in du
            .iter_mut()
            .zip(gains[k * NU * NX..(k + 1) * NU * NX].chunks_exact(NX))
        {
            *du_i += gain_i.iter().zip(&dx).map(|(g, x)| g * x).sum::<f64>();
        }
        for i in 0..NU {
            if !fixed[k * NU + i] {
                step[k * NU + i] = du[i];
            }
        }
        if k + 1 == n {
            break;
        }
        let rows = a[k * NX * NX..(k + 1) * NX * NX]
            .chunks_exact(NX)
            .zip(b[k * NX * NU..(k + 1) * NX * NU].chunks_exact(NU));
        let mut next = [0.0; NX];
        for (next_i, (a_i, b_i)) in next.iter_mut().zip(rows) {
            *next_i = a_i.iter().zip(&dx).map(|(a, x)| a * x).sum::<f64>()
                + b_i.iter().zip(&du).map(|(b, u)| b * u).sum::<f64>();
        }
        dx = next;
    }
    if step.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(NotPositiveDefinite)
    }
}

/// Floats [`solve`] keeps per stage for [`solve_frozen`]: L, H_uu and H_ux as given, H_ux with
/// the fixed inputs' rows zeroed.
pub(super) const fn factor_len<const NX: usize, const NU: usize>() -> usize {
    2 * NU * NU + 2 * NU * NX
}

fn store<const R: usize, const C: usize>(out: &mut [f64], m: &Mat<R, C>) {
    for (chunk, row) in out.chunks_exact_mut(C).zip(m) {
        chunk.copy_from_slice(row);
    }
}

/// The minimiser for a new gradient `g` and new fixed values, with the matrices of the last
/// [`solve`] (its factors, gains and A, B), for the same fixed set: the vector half of the
/// recursion only, O(N (nx² + nu nx)) instead of O(N nx³). Exact where the model's matrices
/// have not changed (a linear-quadratic problem); a quasi-Newton direction elsewhere.
#[allow(clippy::too_many_arguments)] // A, B, the gradient, the free set, the step and the kept matrices
#[allow(clippy::needless_range_loop)] // index loops over fixed-size arrays unroll best
pub(super) fn solve_frozen<const NX: usize, const NU: usize>(
    a: &[f64],
    b: &[f64],
    g: &[f64],
    fixed: &[bool],
    step: &mut [f64],
    gains: &[f64],
    offsets: &mut [f64],
    factors: &[f64],
) -> Result<(), NotPositiveDefinite> {
    let n = g.len() / NU;
    let mut p_vec = [0.0; NX];
    // The kept matrices are read in place (rows as slices): copying them into arrays first
    // cost more than the products.
    for k in (0..n).rev() {
        let stored = &factors[k * factor_len::<NX, NU>()..(k + 1) * factor_len::<NX, NU>()];
        let (l, rest) = stored.split_at(NU * NU);
        let (h_uu, rest) = rest.split_at(NU * NU);
        let (h_ux, h_ux_given) = rest.split_at(NU * NX);
        let mut h = [0.0; NU];
        h.copy_from_slice(&g[k * NU..(k + 1) * NU]);
        for (b_m, &p_m) in b[k * NX * NU..(k + 1) * NX * NU]
            .chunks_exact(NU)
            .zip(&p_vec)
        {
            for (hi, &bmi) in h.iter_mut().zip(b_m) {
                *hi += bmi * p_m;
            }
        }
        let fixed_k = &fixed[k * NU..(k + 1) * NU];
        let mut p_next = [0.0; NX];
        for i in 0..NU {
            if fixed_k[i] {
                let d = step[k * NU + i];
                for j in 0..NU {
                    if !fixed_k[j] {
                        h[j] += h_uu[j * NU + i] * d;
                    }
                }
                for (pn, &hv) in p_next.iter_mut().zip(&h_ux_given[i * NX..(i + 1) * NX]) {
                    *pn += d * hv;
                }
            }
        }
        for i in 0..NU {
            if fixed_k[i] {
                h[i] = -step[k * NU + i];
            }
        }
        // κ = −(L Lᵀ)⁻¹ h
        for i in 0..NU {
            let v = h[i] - (0..i).map(|j| l[i * NU + j] * h[j]).sum::<f64>();
            h[i] = v / l[i * NU + i];
        }
        for i in (0..NU).rev() {
            let v = h[i] - (i + 1..NU).map(|j| l[j * NU + i] * h[j]).sum::<f64>();
            h[i] = v / l[i * NU + i];
        }
        let offset = &mut offsets[k * NU..(k + 1) * NU];
        for (o, &hi) in offset.iter_mut().zip(&h) {
            *o = -hi;
        }
        if k == 0 {
            break;
        }
        for (a_m, &p_m) in a[k * NX * NX..(k + 1) * NX * NX]
            .chunks_exact(NX)
            .zip(&p_vec)
        {
            for (pn, &am) in p_next.iter_mut().zip(a_m) {
                *pn += p_m * am;
            }
        }
        for (h_j, &o) in h_ux.chunks_exact(NX).zip(offset.iter()) {
            for (pn, &hv) in p_next.iter_mut().zip(h_j) {
                *pn += o * hv;
            }
        }
        p_vec = p_next;
    }
    forward::<NX, NU>(a, b, fixed, step, gains, offsets)
}
