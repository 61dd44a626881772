//! Eq. 16's PCA colour matrix (`pyengine.avatar.colour.pca_matrix`, the
//! numpy reference): `x' = μ_j + E_j Λ_j^½ Λ_i^−½ E_iᵀ (x − μ_i)` as a
//! (3, 4) matrix on 0..1 colours, with the reference's choices kept exactly:
//! eigenpairs sorted descending, each eigenvector's largest entry positive,
//! near-degenerate blocks (eigenvalues within `degenerate_tol`) aligned to the
//! other distribution's basis by a polar factor, the reference's signs fixed
//! so `e_k(j) · e_k(i) > 0`, eigenvalues guarded, gains clipped.
//!
//! The eigen-decompositions are cyclic Jacobi rotations (exact to rounding on
//! a 3×3 symmetric matrix); eigenvectors differ from LAPACK's only by sign
//! and, inside a degenerate block, by a rotation — both of which the
//! normalisations above remove.

// 3×3 index maths reads clearest with explicit indices
#![allow(clippy::needless_range_loop)]

type M3 = [[f64; 3]; 3];

/// Eigenpairs of the leading `n`×`n` block of the symmetric `a` (n ≤ 3):
/// eigenvalues (unsorted) and eigenvectors as the columns of the result.
fn jacobi(mut a: M3, n: usize) -> ([f64; 3], M3) {
    let mut v = [[0.0; 3]; 3];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..64 {
        let mut off = 0.0;
        let mut diag = 0.0;
        for i in 0..n {
            diag += a[i][i] * a[i][i];
            for j in i + 1..n {
                off += a[i][j] * a[i][j];
            }
        }
        if off <= 1e-32 * diag || off == 0.0 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut().take(n) {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut lam = [0.0; 3];
    for (i, l) in lam.iter_mut().enumerate().take(n) {
        *l = a[i][i];
    }
    (lam, v)
}

/// `sorted_eig`: eigenvalues descending, each eigenvector (column) with its
/// largest-magnitude entry positive.
pub fn sorted_eig(cov: &M3) -> ([f64; 3], M3) {
    let mut sym = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            sym[i][j] = 0.5 * (cov[i][j] + cov[j][i]);
        }
    }
    let (lam, v) = jacobi(sym, 3);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| lam[b].total_cmp(&lam[a]));
    let mut ls = [0.0; 3];
    let mut e = [[0.0; 3]; 3];
    for (col, &o) in order.iter().enumerate() {
        ls[col] = lam[o];
        let mut k = 0;
        for r in 1..3 {
            if v[r][o].abs() > v[k][o].abs() {
                k = r;
            }
        }
        let s = if v[k][o] > 0.0 {
            1.0
        } else if v[k][o] < 0.0 {
            -1.0
        } else {
            0.0
        };
        for r in 0..3 {
            e[r][col] = v[r][o] * s;
        }
    }
    (ls, e)
}

/// Consecutive (descending) eigenvalues whose gap is within `tol` of the larger.
fn blocks(lam: &[f64; 3], tol: f64) -> Vec<Vec<usize>> {
    let mut groups = vec![vec![0]];
    for k in 1..3 {
        if lam[k - 1] - lam[k] <= tol * lam[k - 1].max(1e-12) {
            groups.last_mut().expect("non-empty").push(k);
        } else {
            groups.push(vec![k]);
        }
    }
    groups
}

/// Within `block`, replace `e_move`'s columns by the orthonormal basis of
/// their span closest to `e_fixed`'s (the polar factor of the projection).
fn align_block(e_move: &mut M3, e_fixed: &M3, block: &[usize]) {
    let k = block.len();
    if k < 2 {
        return;
    }
    // proj = B (Bᵀ F), B = e_move[:, block], F = e_fixed[:, block]
    let mut btf = [[0.0; 3]; 3];
    for (a, &ca) in block.iter().enumerate() {
        for (b, &cb) in block.iter().enumerate() {
            btf[a][b] = (0..3).map(|r| e_move[r][ca] * e_fixed[r][cb]).sum();
        }
    }
    let mut proj = [[0.0; 3]; 3]; // 3×k
    for r in 0..3 {
        for b in 0..k {
            proj[r][b] = (0..k).map(|a| e_move[r][block[a]] * btf[a][b]).sum();
        }
    }
    // polar(P) = P (PᵀP)^−½; rank: singular values sqrt(eig(PᵀP)) > 1e-9
    let mut g = [[0.0; 3]; 3];
    for a in 0..k {
        for b in 0..k {
            g[a][b] = (0..3).map(|r| proj[r][a] * proj[r][b]).sum();
        }
    }
    let (mu, w) = jacobi(g, k);
    if mu.iter().take(k).any(|&m| m.max(0.0).sqrt() <= 1e-9) {
        return;
    }
    let mut inv_sqrt = [[0.0; 3]; 3];
    for a in 0..k {
        for b in 0..k {
            inv_sqrt[a][b] = (0..k).map(|l| w[a][l] * w[b][l] / mu[l].sqrt()).sum();
        }
    }
    for r in 0..3 {
        for (b, &cb) in block.iter().enumerate() {
            e_move[r][cb] = (0..k).map(|a| proj[r][a] * inv_sqrt[a][b]).sum();
        }
    }
}

fn guard(lam: &[f64; 3], floor: f64, rel: f64) -> [f64; 3] {
    let top = lam.iter().copied().fold(0.0f64, f64::max);
    let lo = floor.max(rel * top);
    lam.map(|l| l.max(lo))
}

/// Eq. 16's (3, 4) colour matrix from `src` (mean, covariance) to `reference`,
/// row-major, as `pyengine.avatar.colour.pca_matrix` computes it (its
/// arguments, in its order).
#[allow(clippy::too_many_arguments)]
pub fn pca_matrix(
    src_mean: &[f64; 3],
    src_cov: &M3,
    ref_mean: &[f64; 3],
    ref_cov: &M3,
    floor: f64,
    rel: f64,
    degenerate_tol: f64,
    max_gain: Option<f64>,
) -> [[f32; 4]; 3] {
    let (lam_i, mut e_i) = sorted_eig(src_cov);
    let (lam_j, mut e_j) = sorted_eig(ref_cov);
    for blk in blocks(&lam_j, degenerate_tol) {
        align_block(&mut e_j, &e_i, &blk);
    }
    for blk in blocks(&lam_i, degenerate_tol) {
        align_block(&mut e_i, &e_j, &blk);
    }
    for c in 0..3 {
        let d: f64 = (0..3).map(|r| e_j[r][c] * e_i[r][c]).sum();
        if d < 0.0 {
            for row in e_j.iter_mut() {
                row[c] = -row[c];
            }
        }
    }
    let (li, lj) = (guard(&lam_i, floor, rel), guard(&lam_j, floor, rel));
    let mut gain = [0.0; 3];
    for k in 0..3 {
        gain[k] = (lj[k] / li[k]).sqrt();
        if let Some(mg) = max_gain {
            gain[k] = gain[k].clamp(1.0 / mg, mg);
        }
    }
    let mut out = [[0.0f32; 4]; 3];
    for r in 0..3 {
        let mut a_row = [0.0; 3];
        for (c, a) in a_row.iter_mut().enumerate() {
            *a = (0..3).map(|k| e_j[r][k] * gain[k] * e_i[c][k]).sum();
        }
        let shift: f64 = (0..3).map(|c| a_row[c] * src_mean[c]).sum();
        for c in 0..3 {
            out[r][c] = a_row[c] as f32;
        }
        out[r][3] = ((ref_mean[r] - shift) / 255.0) as f32;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mul(a: &M3, b: &M3) -> M3 {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        m
    }

    fn t(a: &M3) -> M3 {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = a[j][i];
            }
        }
        m
    }

    #[test]
    fn eigenpairs_reconstruct_the_matrix() {
        let c = [[40.0, 12.0, -3.0], [12.0, 25.0, 5.0], [-3.0, 5.0, 9.0]];
        let (lam, e) = sorted_eig(&c);
        assert!(lam[0] >= lam[1] && lam[1] >= lam[2]);
        let mut d = [[0.0; 3]; 3];
        for k in 0..3 {
            d[k][k] = lam[k];
        }
        let back = mul(&mul(&e, &d), &t(&e));
        for i in 0..3 {
            for j in 0..3 {
                assert!((back[i][j] - c[i][j]).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn maps_the_source_covariance_onto_the_target() {
        // M Σ_s Mᵀ = Σ_t when no guard or gain bound is reached (distinct eigenvalues)
        let s = [[30.0, 8.0, 2.0], [8.0, 18.0, -4.0], [2.0, -4.0, 6.0]];
        let r = [[50.0, -10.0, 6.0], [-10.0, 22.0, 3.0], [6.0, 3.0, 8.0]];
        let m = pca_matrix(
            &[100.0, 90.0, 80.0],
            &s,
            &[140.0, 100.0, 70.0],
            &r,
            0.25,
            1e-4,
            0.0,
            None,
        );
        let mut a = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] = m[i][j] as f64;
            }
        }
        let out = mul(&mul(&a, &s), &t(&a));
        for i in 0..3 {
            for j in 0..3 {
                assert!((out[i][j] - r[i][j]).abs() < 1e-3 * 50.0, "{out:?}");
            }
        }
        // the source mean goes to the target mean (0..1 colours)
        for i in 0..3 {
            let x: f64 = (0..3)
                .map(|j| a[i][j] * [100.0, 90.0, 80.0][j] / 255.0)
                .sum::<f64>()
                + m[i][3] as f64;
            assert!((x * 255.0 - [140.0, 100.0, 70.0][i]).abs() < 1e-3);
        }
    }
}
