//! The streaming transfer's shape (`pyengine.avatar.transfer.Avatar.target_points`,
//! the numpy code its reference) in one call: the pose removed by the
//! least-squares similarity onto the source model's mean shape, Eq. 12's
//! per-component projections as one affine map of the aligned landmarks
//! (`motion = L · aligned + b`, composed once per avatar in Python), the
//! hybrid shape unfolded (`pyengine.avatar.transfer.unfold`: each part's
//! motion halved until no triangle folds) and the pose put back.

/// What [`target_points`] needs besides the frame's landmarks.
pub struct ShapeMap<'a> {
    /// The source model's mean shape, `n` points (x, y).
    pub mean_shape: &'a [f64],
    /// `L`, `2n × 2n` row-major, and `b`, `2n`.
    pub lin: &'a [f64],
    pub off: &'a [f64],
    /// The avatar's neutral hybrid shape, `n` points.
    pub neutral: &'a [f64],
    /// The mesh checked for folds and each triangle's orientation in the
    /// template (the sign of twice its signed area: −1, 0 or 1).
    pub triangles: &'a [[u32; 3]],
    pub ref_sign: &'a [f64],
    /// Each point's part (its factor's index) and the number of parts.
    pub part: &'a [usize],
    pub n_parts: usize,
    /// Halvings before a part touching a fold falls back to the neutral shape.
    pub steps: usize,
}

fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        v // 0 (and NaN, as numpy's sign)
    }
}

/// `pyengine.aam.model.similarity_fit`: `(a, b, tx, ty)` of `x -> M x + t`,
/// `M = [[a, -b], [b, a]]`, mapping `src` onto `dst`; None when `src` is degenerate.
pub fn similarity_fit(src: &[f64], dst: &[f64]) -> Option<[f64; 4]> {
    let n = (src.len() / 2) as f64;
    let mean = |p: &[f64]| {
        let (mut x, mut y) = (0.0, 0.0);
        for q in p.chunks_exact(2) {
            x += q[0];
            y += q[1];
        }
        (x / n, y / n)
    };
    let (msx, msy) = mean(src);
    let (mdx, mdy) = mean(dst);
    let (mut nrm, mut dot, mut cross) = (0.0, 0.0, 0.0);
    for (s, d) in src.chunks_exact(2).zip(dst.chunks_exact(2)) {
        let (x0, x1, y0, y1) = (s[0] - msx, s[1] - msy, d[0] - mdx, d[1] - mdy);
        nrm += x0 * x0 + x1 * x1;
        dot += x0 * y0 + x1 * y1;
        cross += x0 * y1 - x1 * y0;
    }
    if nrm.is_nan() || nrm <= 1e-12 {
        return None;
    }
    let (a, b) = (dot / nrm, cross / nrm);
    Some([a, b, mdx - (a * msx - b * msy), mdy - (b * msx + a * msy)])
}

impl ShapeMap<'_> {
    fn folded(&self, pts: &[f64], bad: &mut Vec<usize>) {
        bad.clear();
        for (k, (t, &r)) in self.triangles.iter().zip(self.ref_sign).enumerate() {
            let p = |i: u32| (pts[2 * i as usize], pts[2 * i as usize + 1]);
            let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
            let area = (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0);
            if sign(area) != r {
                bad.push(k);
            }
        }
    }

    /// `unfold(neutral, target)`: `neutral + u_part · (target − neutral)`.
    fn unfold(&self, target: &[f64]) -> Vec<f64> {
        let base = self.neutral;
        let delta: Vec<f64> = target.iter().zip(base).map(|(t, b)| t - b).collect();
        let mut u = vec![1.0f64; self.n_parts];
        let mut bad = Vec::new();
        let mut moved = vec![0.0; delta.len()];
        let mut pts = vec![0.0; delta.len()];
        for k in 0..=self.steps {
            for (i, &pa) in self.part.iter().enumerate() {
                for j in 0..2 {
                    moved[2 * i + j] = u[pa] * delta[2 * i + j];
                    pts[2 * i + j] = base[2 * i + j] + moved[2 * i + j];
                }
            }
            self.folded(&pts, &mut bad);
            if bad.is_empty() {
                return pts;
            }
            if k == self.steps {
                break;
            }
            let mut blamed = vec![false; self.n_parts];
            for &t in &bad {
                let tri = self.triangles[t];
                let norm = |v: u32| {
                    let (x, y) = (moved[2 * v as usize], moved[2 * v as usize + 1]);
                    (x * x + y * y).sqrt()
                };
                // np.argmax: the first of the largest
                let mut far = 0;
                for j in 1..3 {
                    if norm(tri[j]) > norm(tri[far]) {
                        far = j;
                    }
                }
                blamed[self.part[tri[far] as usize]] = true;
            }
            for (uv, b) in u.iter_mut().zip(&blamed) {
                if *b {
                    *uv *= 0.5;
                }
            }
        }
        for &t in &bad {
            for &v in &self.triangles[t] {
                u[self.part[v as usize]] = 0.0;
            }
        }
        for (i, &pa) in self.part.iter().enumerate() {
            for j in 0..2 {
                pts[2 * i + j] = base[2 * i + j] + u[pa] * delta[2 * i + j];
            }
        }
        self.folded(&pts, &mut bad);
        if bad.is_empty() {
            pts
        } else {
            base.to_vec()
        }
    }

    /// The avatar's landmarks in the frame for the frame's landmarks `points`
    /// (`n` points, x, y); None when `points` is degenerate.
    pub fn target_points(&self, points: &[f64]) -> Option<Vec<f64>> {
        let [a, b, tx, ty] = similarity_fit(points, self.mean_shape)?;
        let aligned: Vec<f64> = points
            .chunks_exact(2)
            .flat_map(|p| [a * p[0] - b * p[1] + tx, b * p[0] + a * p[1] + ty])
            .collect();
        let m = aligned.len();
        let target: Vec<f64> = (0..m)
            .map(|r| {
                let row = &self.lin[r * m..(r + 1) * m];
                row.iter().zip(&aligned).map(|(l, x)| l * x).sum::<f64>()
                    + self.off[r]
                    + self.neutral[r]
            })
            .collect();
        let composed = self.unfold(&target);
        // the pose put back: M⁻¹ (x − t), M⁻¹ = [[a, b], [−b, a]] / (a² + b²)
        let det = a * a + b * b;
        Some(
            composed
                .chunks_exact(2)
                .flat_map(|p| {
                    let (x, y) = (p[0] - tx, p[1] - ty);
                    [(a * x + b * y) / det, (a * y - b * x) / det]
                })
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn similarity_recovers_a_known_pose() {
        let src = [0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 2.0];
        let (a, b, tx, ty) = (0.8, 0.6, 5.0, -1.0);
        let dst: Vec<f64> = src
            .chunks_exact(2)
            .flat_map(|p| [a * p[0] - b * p[1] + tx, b * p[0] + a * p[1] + ty])
            .collect();
        let got = similarity_fit(&src, &dst).unwrap();
        for (g, w) in got.iter().zip([a, b, tx, ty]) {
            assert!((g - w).abs() < 1e-12, "{got:?}");
        }
        assert!(similarity_fit(&[1.0, 1.0, 1.0, 1.0], &dst[..4]).is_none());
    }

    /// Two triangles sharing an edge, two parts; a motion that flips the
    /// second is halved until it does not, a pose is removed and put back.
    #[test]
    fn unfolds_and_keeps_the_pose() {
        let neutral = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        let tris = [[0u32, 1, 2], [1, 3, 2]];
        let sgn: Vec<f64> = tris
            .iter()
            .map(|t| {
                let p = |i: u32| (neutral[2 * i as usize], neutral[2 * i as usize + 1]);
                let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
                sign((b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0))
            })
            .collect();
        // motion: point 3 (part 1) moves by (-1.6, -1.6): past the shared edge (folds)
        let mut off = vec![0.0; 8];
        off[6] = -1.6;
        off[7] = -1.6;
        let lin = vec![0.0; 64];
        let map = ShapeMap {
            mean_shape: &neutral,
            lin: &lin,
            off: &off,
            neutral: &neutral,
            triangles: &tris,
            ref_sign: &sgn,
            part: &[0, 0, 0, 1],
            n_parts: 2,
            steps: 8,
        };
        // the frame's landmarks: the neutral shape scaled by 2, rotated by 90°, shifted
        let pts: Vec<f64> = neutral
            .chunks_exact(2)
            .flat_map(|p| [10.0 - 2.0 * p[1], 20.0 + 2.0 * p[0]])
            .collect();
        let out = map.target_points(&pts).unwrap();
        // in the model frame: point 3 at (1, 1) + u (-1.6, -1.6), folded at u = 1 and 0.5, not at
        // 0.25: (0.6, 0.6); the rest in place
        let want_aligned = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.6, 0.6];
        let want: Vec<f64> = want_aligned
            .chunks_exact(2)
            .flat_map(|p| [10.0 - 2.0 * p[1], 20.0 + 2.0 * p[0]])
            .collect();
        for (g, w) in out.iter().zip(&want) {
            assert!((g - w).abs() < 1e-9, "{out:?} vs {want:?}");
        }
    }
}
