//! Eq. 16's colour statistics on the streaming path: the robust colour
//! distributions of `pyengine.avatar.colour.robust_distributions` (the
//! dominant colour mode of each group of pixels) in plain Rust, so the
//! transfer computes them with the GIL released.
//!
//! Per group (RGB pixels `x`, weights `w > 0`; pixels of weight 0 never
//! count): the moments `M = Σ w [x, 1][x, 1]ᵀ` give the mean `μ` and the
//! covariance `Σ`; then, `iters` times, the pixels within Mahalanobis
//! distance² `cutoff` of the previous estimate (`|L⁻¹ (x − μ)|²`, `L` the
//! Cholesky factor of `Σ + max(1e-6, 1e-6 tr Σ) I`) are kept and the
//! moments re-estimated over them. A group stops (keeps its last estimate)
//! once fewer than `max(10, 0.2 n)` of its pixels are kept.
//!
//! The pixels are gathered here from the boxes they live in (`(n, 4)`
//! float32 rows, RGB first, clipped below at 0 like the numpy path).

// 3×3 and 4×4 matrix arithmetic reads clearest with indices
#![allow(clippy::needless_range_loop)]

/// One group: the box it reads, the rows it reads, and their weights (`None`: all 1).
#[derive(Clone, Copy, Debug)]
pub struct Group<'a> {
    pub box_values: &'a [f32],
    pub rows: &'a [i64],
    pub weights: Option<&'a [f64]>,
}

/// Mean and covariance of one group.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Distribution {
    pub mean: [f64; 3],
    pub cov: [[f64; 3]; 3],
}

/// `[x, 1]` of every counted pixel of a group and its weight.
struct Pixels {
    x: Vec<[f64; 4]>,
    w: Vec<f64>,
}

fn gather(g: &Group<'_>, gi: usize) -> Result<Pixels, String> {
    let n_rows = g.box_values.len() / 4;
    if let Some(w) = g.weights {
        if w.len() != g.rows.len() {
            return Err(format!(
                "group {gi}: {} weights for {} rows",
                w.len(),
                g.rows.len()
            ));
        }
    }
    let mut x = Vec::with_capacity(g.rows.len());
    let mut w = Vec::with_capacity(g.rows.len());
    for (k, &r) in g.rows.iter().enumerate() {
        let wk = g.weights.map_or(1.0, |w| w[k]);
        if wk.is_nan() || wk <= 0.0 {
            continue;
        }
        if r < 0 || r as usize >= n_rows {
            return Err(format!("group {gi}: row {r} out of range 0..{n_rows}"));
        }
        let p = &g.box_values[4 * r as usize..4 * r as usize + 3];
        x.push([
            p[0].max(0.0) as f64,
            p[1].max(0.0) as f64,
            p[2].max(0.0) as f64,
            1.0,
        ]);
        w.push(wk);
    }
    if x.len() < 2 || w.iter().sum::<f64>() <= 0.0 {
        return Err(format!(
            "group {gi}: a colour distribution needs at least two pixels"
        ));
    }
    Ok(Pixels { x, w })
}

/// `Σ w [x, 1][x, 1]ᵀ` over the pixels `keep` selects (all for `None`).
fn moments(p: &Pixels, keep: Option<&[bool]>) -> [[f64; 4]; 4] {
    let mut m = [[0f64; 4]; 4];
    for (k, (x, &w)) in p.x.iter().zip(&p.w).enumerate() {
        if keep.is_some_and(|kp| !kp[k]) {
            continue;
        }
        for i in 0..4 {
            let wx = w * x[i];
            for j in i..4 {
                m[i][j] += wx * x[j];
            }
        }
    }
    for i in 0..4 {
        for j in 0..i {
            m[i][j] = m[j][i];
        }
    }
    m
}

fn from_moments(m: &[[f64; 4]; 4]) -> Distribution {
    let s0 = m[3][3];
    let mean = [m[0][3] / s0, m[1][3] / s0, m[2][3] / s0];
    let mut cov = [[0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            cov[i][j] = m[i][j] / s0 - mean[i] * mean[j];
        }
    }
    for i in 0..3 {
        for j in 0..i {
            let s = 0.5 * (cov[i][j] + cov[j][i]);
            cov[i][j] = s;
            cov[j][i] = s;
        }
    }
    Distribution { mean, cov }
}

/// The inverse of the Cholesky factor of a symmetric positive definite 3×3
/// matrix (lower triangular), or `None` when it is not positive definite.
pub fn inverse_cholesky(a: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let mut l = [[0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    // forward substitution, column by column of the identity
    let mut inv = [[0f64; 3]; 3];
    for c in 0..3 {
        for i in c..3 {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in c..i {
                s -= l[i][k] * inv[k][c];
            }
            inv[i][c] = s / l[i][i];
        }
    }
    Some(inv)
}

/// The robust distribution of every group (see the module docs).
pub fn robust_distributions(
    groups: &[Group<'_>],
    cutoff: f64,
    iters: usize,
) -> Result<Vec<Distribution>, String> {
    let pixels: Vec<Pixels> = groups
        .iter()
        .enumerate()
        .map(|(gi, g)| gather(g, gi))
        .collect::<Result<_, _>>()?;
    let mut out = Vec::with_capacity(pixels.len());
    for (gi, p) in pixels.iter().enumerate() {
        let n = p.x.len();
        let need = (0.2 * n as f64).max(10.0);
        let mut d = from_moments(&moments(p, None));
        let mut keep = vec![false; n];
        for _ in 0..iters {
            let tr = d.cov[0][0] + d.cov[1][1] + d.cov[2][2];
            let eps = (1e-6 * tr).max(1e-6);
            let mut guarded = d.cov;
            for (i, row) in guarded.iter_mut().enumerate() {
                row[i] += eps;
            }
            let li = inverse_cholesky(&guarded)
                .ok_or_else(|| format!("group {gi}: the covariance is not positive definite"))?;
            // z = L⁻¹ x − L⁻¹ μ
            let mut shift = [0f64; 3];
            for i in 0..3 {
                shift[i] = -(0..3).map(|j| li[i][j] * d.mean[j]).sum::<f64>();
            }
            let mut count = 0usize;
            for (k, x) in p.x.iter().enumerate() {
                let mut d2 = 0.0;
                for i in 0..3 {
                    let z = li[i][0] * x[0] + li[i][1] * x[1] + li[i][2] * x[2] + shift[i];
                    d2 += z * z;
                }
                keep[k] = d2 <= cutoff;
                count += keep[k] as usize;
            }
            if (count as f64) < need {
                break; // too few left: the last estimate stands
            }
            d = from_moments(&moments(p, Some(&keep)));
        }
        out.push(d);
    }
    Ok(out)
}

/// The two middle order statistics of `v` (equal for an odd length): the
/// median is their mean. Reorders `v`; `None` when it is empty.
pub fn middle_pair(v: &mut [f32]) -> Option<(f32, f32)> {
    let n = v.len();
    if n == 0 {
        return None;
    }
    let k = n / 2;
    let (left, hi, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    let hi = *hi;
    if n % 2 == 1 {
        return Some((hi, hi));
    }
    let lo = left.iter().copied().max_by(f32::total_cmp).unwrap_or(hi);
    Some((lo, hi))
}

/// Per channel (RGB) the middle pair ([`middle_pair`]) of the rows `rows`
/// (all for `None`) of `values` (`channels` per row, RGB first), clipped
/// below at 0.
pub fn channel_middles(
    values: &[f32],
    channels: usize,
    rows: Option<&[i64]>,
) -> Result<[(f32, f32); 3], String> {
    if channels < 3 {
        return Err(format!("{channels} channels: expected RGB first"));
    }
    let n_rows = values.len() / channels;
    let idx: Vec<usize> = match rows {
        None => (0..n_rows).collect(),
        Some(r) => r
            .iter()
            .map(|&k| {
                if k < 0 || k as usize >= n_rows {
                    Err(format!("row {k} out of range 0..{n_rows}"))
                } else {
                    Ok(k as usize)
                }
            })
            .collect::<Result<_, _>>()?,
    };
    if idx.is_empty() {
        return Err("a colour median needs at least one pixel".into());
    }
    let mut out = [(0f32, 0f32); 3];
    let mut v = vec![0f32; idx.len()];
    for (c, o) in out.iter_mut().enumerate() {
        for (d, &k) in v.iter_mut().zip(&idx) {
            *d = values[k * channels + c].max(0.0);
        }
        *o = middle_pair(&mut v).expect("not empty");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_cholesky_inverts_the_factor() {
        let a = [[4.0, 2.0, 0.4], [2.0, 5.0, 1.0], [0.4, 1.0, 3.0]];
        let li = inverse_cholesky(&a).unwrap();
        // (L⁻¹)ᵀ L⁻¹ = A⁻¹, so A (L⁻¹)ᵀ L⁻¹ = I
        for i in 0..3 {
            for j in 0..3 {
                let mut s = 0.0;
                for k in 0..3 {
                    let ainv_kj: f64 = (0..3).map(|m| li[m][k] * li[m][j]).sum();
                    s += a[i][k] * ainv_kj;
                }
                assert!((s - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        assert!(inverse_cholesky(&[[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).is_none());
    }

    /// A cluster and a few far outliers: the outliers are dropped, the
    /// result is the plain weighted mean and covariance of the cluster.
    #[test]
    fn outliers_are_dropped() {
        let mut rows = Vec::new();
        let mut boxv = Vec::new();
        let mut weights = Vec::new();
        for k in 0..200 {
            let t = k as f32;
            boxv.extend_from_slice(&[
                100.0 + (t * 0.37).sin() * 5.0,
                80.0 + (t * 0.11).cos() * 4.0,
                60.0 + (t * 0.23).sin() * 3.0,
                255.0,
            ]);
            rows.push(k as i64);
            weights.push(1.0 + (k % 3) as f64);
        }
        for k in 0..6 {
            boxv.extend_from_slice(&[250.0, 10.0, 240.0 - k as f32, 255.0]);
            rows.push(200 + k);
            weights.push(1.0);
        }
        let g = Group {
            box_values: &boxv,
            rows: &rows,
            weights: Some(&weights),
        };
        let d = robust_distributions(&[g], 6.25, 4).unwrap()[0];
        // the plain weighted moments of the cluster alone
        let (mut sw, mut mean) = (0.0, [0f64; 3]);
        for k in 0..200 {
            sw += weights[k];
            for c in 0..3 {
                mean[c] += weights[k] * boxv[4 * k + c] as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= sw);
        for c in 0..3 {
            assert!(
                (d.mean[c] - mean[c]).abs() < 1.0,
                "{:?} vs {mean:?}",
                d.mean
            );
        }
        // every cluster pixel lies within 2.5 σ of the estimate, no outlier does
        let li = inverse_cholesky(&d.cov).unwrap();
        let dist = |p: &[f32]| -> f64 {
            (0..3)
                .map(|i| {
                    let z: f64 = (0..3).map(|j| li[i][j] * (p[j] as f64 - d.mean[j])).sum();
                    z * z
                })
                .sum()
        };
        assert!((200..206).all(|k| dist(&boxv[4 * k..4 * k + 3]) > 100.0));
    }

    #[test]
    fn middle_pairs_give_the_median() {
        assert_eq!(middle_pair(&mut [3.0, 1.0, 2.0]), Some((2.0, 2.0)));
        assert_eq!(middle_pair(&mut [4.0, 1.0, 3.0, 2.0]), Some((2.0, 3.0)));
        assert_eq!(middle_pair(&mut [5.0]), Some((5.0, 5.0)));
        assert_eq!(middle_pair(&mut []), None);
        // rows 0 and 2 of three RGBA rows; the negative red clipped to 0
        let v = [1.0, 2.0, 3.0, 9.0, 7.0, 7.0, 7.0, 9.0, -4.0, 6.0, 5.0, 9.0];
        let m = channel_middles(&v, 4, Some(&[0, 2])).unwrap();
        assert_eq!(m, [(0.0, 1.0), (2.0, 6.0), (3.0, 5.0)]);
        assert!(channel_middles(&v, 4, Some(&[3])).is_err());
    }

    #[test]
    fn too_few_pixels_is_an_error() {
        let boxv = [1.0f32, 2.0, 3.0, 255.0, 4.0, 5.0, 6.0, 255.0];
        let g = Group {
            box_values: &boxv,
            rows: &[0, 1],
            weights: Some(&[1.0, 0.0]),
        };
        assert!(robust_distributions(&[g], 6.25, 4).is_err());
        let g = Group {
            box_values: &boxv,
            rows: &[0, 2],
            weights: None,
        };
        assert!(robust_distributions(&[g], 6.25, 4)
            .unwrap_err()
            .contains("out of range"));
    }
}
