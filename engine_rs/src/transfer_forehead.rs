//! The forehead blend's texture (`pyengine.avatar.transfer.forehead_blend_layer`):
//! its alpha on a small grid in the avatar's face frame (`_forehead_alpha_uv`,
//! the numpy reference) and the premultiplied skin, in one call instead of
//! ~40 small numpy operations per frame.
//!
//! On a texel at face-frame position `(u, v)` (`u` along the eye line, `v` up
//! the face): the brow line's height `b(u)` (numpy's `interp` through the
//! sorted brow points, clamped at the ends), `h = v − b(u)`; across the span,
//! `s(min(ramp_l, ramp_r))`, with `s` the smoothstep `t² (3 − 2t)` of `t`
//! clipped to `[0, 1]`; the arc `clip(1 − ((u − u_m)/w)², 0, 1)`; above the
//! brow line `1 − s(h / (d (r_min + (r − r_min) arc)))`, below it
//! `s((h + 2f) / f)`. The alpha is rounded to float32 as the reference does,
//! the texel is `rint(α · (skin, 255))` in float32 (half to even).

/// The blend's frame (see `pyengine.avatar.transfer._ForeheadGeometry`) and constants.
#[derive(Clone, Debug)]
pub struct ForeheadBlend {
    /// The brow line, sorted by `u` (at least one point).
    pub bu: Vec<f64>,
    pub bv: Vec<f64>,
    pub u_lo: f64,
    pub u_hi: f64,
    pub left: f64,
    pub right: f64,
    /// The outer-eye-corner distance.
    pub d: f64,
    /// The feather below the brow line (frame pixels, ≥ 1).
    pub feather: f64,
    /// `FOREHEAD_MIN_RISE`, `FOREHEAD_RISE` (× `d`).
    pub min_rise: f64,
    pub rise: f64,
}

/// numpy's `np.interp(x, xp, fp)` for increasing `xp` (the same search and formula).
fn interp(x: f64, xp: &[f64], fp: &[f64]) -> f64 {
    let n = xp.len();
    if x.is_nan() {
        return x;
    }
    if x < xp[0] {
        return fp[0];
    }
    if x > xp[n - 1] {
        return fp[n - 1];
    }
    // the largest j with xp[j] <= x
    let j = xp.iter().rposition(|&p| p <= x).unwrap_or(0);
    if j == n - 1 || xp[j] == x {
        return fp[j];
    }
    let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    let r = slope * (x - xp[j]) + fp[j];
    if r.is_nan() {
        let r2 = slope * (x - xp[j + 1]) + fp[j + 1];
        if r2.is_nan() && fp[j] == fp[j + 1] {
            return fp[j];
        }
        return r2;
    }
    r
}

#[inline]
fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl ForeheadBlend {
    /// The alpha (float32) on the grid `v` (rows) × `u` (columns), row-major.
    pub fn alpha(&self, u: &[f64], v: &[f64]) -> Vec<f32> {
        let f = self.feather.max(1.0);
        let mid = 0.5 * (self.left + self.right);
        let half = (0.5 * (self.right - self.left)).max(1e-6);
        // the per-column factors
        let cols: Vec<(f64, f64, f64)> = u
            .iter()
            .map(|&x| {
                let ramp_l = if self.u_lo > self.left {
                    (x - self.left) / (self.u_lo - self.left)
                } else if x >= self.left {
                    1.0
                } else {
                    0.0
                };
                let ramp_r = if self.right > self.u_hi {
                    (self.right - x) / (self.right - self.u_hi)
                } else if x <= self.right {
                    1.0
                } else {
                    0.0
                };
                let across = smoothstep(ramp_l.min(ramp_r));
                let q = (x - mid) / half;
                let arc = (1.0 - q * q).clamp(0.0, 1.0);
                let inv_rise = 1.0 / (self.d * (self.min_rise + (self.rise - self.min_rise) * arc));
                (across, inv_rise, interp(x, &self.bu, &self.bv))
            })
            .collect();
        let mut out = Vec::with_capacity(u.len() * v.len());
        for &y in v {
            for &(across, inv_rise, brow) in &cols {
                let h = y - brow;
                let a = if h >= 0.0 {
                    1.0 - smoothstep(h * inv_rise)
                } else {
                    smoothstep((h + 2.0 * f) / f)
                };
                out.push((a * across) as f32);
            }
        }
        out
    }

    /// The premultiplied texture `(v.len(), u.len(), 4)` of `skin` (RGB, clipped to
    /// `[0, 255]` here) and whether any alpha is above 0.
    pub fn texture(&self, u: &[f64], v: &[f64], skin: [f32; 3]) -> (Vec<u8>, bool) {
        let a = self.alpha(u, v);
        let s = [
            skin[0].clamp(0.0, 255.0),
            skin[1].clamp(0.0, 255.0),
            skin[2].clamp(0.0, 255.0),
            255.0,
        ];
        let mut tex = Vec::with_capacity(4 * a.len());
        let mut any = false;
        for &x in &a {
            any |= x > 0.0;
            for c in s {
                // 0 <= x * c <= 255: the cast cannot saturate
                tex.push((x * c).round_ties_even() as u8);
            }
        }
        (tex, any)
    }
}

/// The forehead band's mesh (`pyengine.avatar.transfer.forehead_layer`, the numpy
/// reference): `src`, `dst` the source's and the avatar's landmarks (68 points, x, y),
/// `lift` and `band` (× the source's outer-eye-corner distance `d`). Returns the band's
/// vertices in the source frame and where they go (`2 (10 + 2)` points each: the lower edge
/// — the two ends beyond the brows, mapped onto themselves, and the brows, lifted in the
/// source — then the upper edge, above both, mapped onto itself), the source's eye-line
/// unit vector `e` and `d`.
pub fn band_vertices(
    src: &[f64],
    dst: &[f64],
    lift: f64,
    band: f64,
) -> (Vec<f64>, Vec<f64>, [f64; 2], f64) {
    let p = |a: &[f64], i: usize| [a[2 * i], a[2 * i + 1]];
    let dot = |a: [f64; 2], b: [f64; 2]| a[0] * b[0] + a[1] * b[1];
    let eye = [src[90] - src[72], src[91] - src[73]]; // points 45 - 36
    let d = (eye[0] * eye[0] + eye[1] * eye[1]).sqrt();
    let e = [eye[0] / d.max(1e-9), eye[1] / d.max(1e-9)];
    let up = [e[1], -e[0]];
    let ld = lift * d;
    let (s17, s26, d17, d26) = (p(src, 17), p(src, 26), p(dst, 17), p(dst, 26));
    let left = dot(s17, e).min(dot(d17, e)) - 0.08 * d;
    let right = dot(s26, e).max(dot(d26, e)) + 0.08 * d;
    let (l17, l26) = (left - dot(d17, e), right - dot(d26, e));
    let end_l = [d17[0] + l17 * e[0], d17[1] + l17 * e[1]];
    let end_r = [d26[0] + l26 * e[0], d26[1] + l26 * e[1]];
    let mut lo_src = vec![end_l];
    let mut lo_dst = vec![end_l];
    for k in 17..27 {
        let q = p(src, k);
        lo_src.push([q[0] + ld * up[0], q[1] + ld * up[1]]);
        lo_dst.push(p(dst, k));
    }
    lo_src.push(end_r);
    lo_dst.push(end_r);
    let reach: Vec<f64> = lo_src
        .iter()
        .zip(&lo_dst)
        .map(|(a, b)| dot([a[0] - b[0], a[1] - b[1]], up).max(0.0))
        .collect();
    let most = reach.iter().fold(f64::NEG_INFINITY, |m, &r| m.max(r));
    let top: Vec<[f64; 2]> = lo_dst
        .iter()
        .zip(&reach)
        .map(|(b, &r)| {
            let h = most * 0.5 + r * 0.5 + band * d;
            [b[0] + h * up[0], b[1] + h * up[1]]
        })
        .collect();
    let flat =
        |a: &[[f64; 2]], b: &[[f64; 2]]| a.iter().chain(b).flatten().copied().collect::<Vec<f64>>();
    (flat(&lo_src, &top), flat(&lo_dst, &top), e, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blend() -> ForeheadBlend {
        ForeheadBlend {
            bu: vec![-20.0, -10.0, 0.0, 10.0, 20.0],
            bv: vec![0.0, 2.0, 3.0, 2.0, 0.0],
            u_lo: -20.0,
            u_hi: 20.0,
            left: -30.0,
            right: 30.0,
            d: 40.0,
            feather: 4.0,
            min_rise: 0.1,
            rise: 0.3,
        }
    }

    /// A level face: the band's lower edge on the avatar's brows, its upper edge `band d`
    /// above the higher of the two edges, its ends beyond both brow ends on the eye line.
    #[test]
    fn band_by_hand() {
        let mut src = vec![0.0; 136];
        for k in 17..27 {
            src[2 * k] = 10.0 * k as f64;
            src[2 * k + 1] = 100.0;
        }
        src[72] = 150.0; // 36
        src[73] = 120.0;
        src[90] = 250.0; // 45: d = 100, e = (1, 0), up = (0, -1)
        src[91] = 120.0;
        let mut dst = src.clone();
        for k in 17..27 {
            dst[2 * k + 1] = 104.0; // the avatar's brows 4 px lower
        }
        let (vs, vd, e, d) = band_vertices(&src, &dst, 0.06, 0.1);
        assert_eq!((e, d), ([1.0, 0.0], 100.0));
        assert_eq!(vs.len(), 48);
        // ends at x = 170 - 8 and 260 + 8 on the avatar's brows' line, mapped onto themselves
        assert_eq!(&vs[0..2], &[162.0, 104.0]);
        assert_eq!(&vd[0..2], &[162.0, 104.0]);
        assert_eq!(&vs[22..24], &[268.0, 104.0]);
        // a brow point: lifted by 6 in the source, on the avatar's brow below
        assert_eq!(&vs[2..4], &[170.0, 94.0]);
        assert_eq!(&vd[2..4], &[170.0, 104.0]);
        // the upper edge: reach 10 at the brows (0 at the ends), 5 + r/2 + 10 above the avatar's brows
        assert_eq!(&vs[26..28], &[170.0, 104.0 - 20.0]);
        assert_eq!(&vs[24..26], &[162.0, 104.0 - 15.0]);
        assert_eq!(&vs[24..], &vd[24..]);
    }

    #[test]
    fn interp_like_numpy() {
        let xp = [0.0, 1.0, 3.0];
        let fp = [10.0, 20.0, 0.0];
        assert_eq!(interp(-1.0, &xp, &fp), 10.0);
        assert_eq!(interp(4.0, &xp, &fp), 0.0);
        assert_eq!(interp(1.0, &xp, &fp), 20.0);
        assert_eq!(interp(0.5, &xp, &fp), 15.0);
        assert_eq!(interp(2.0, &xp, &fp), 10.0);
        assert_eq!(interp(3.0, &xp, &fp), 0.0);
    }

    /// The alpha against its definition at hand-picked texels.
    #[test]
    fn alpha_by_hand() {
        let b = blend();
        // on the brow line in the middle: h = 0, above = 1 - s(0) = 1, across = 1
        let a = b.alpha(&[0.0], &[3.0]);
        assert_eq!(a, vec![1.0]);
        // the middle column, at the arc's top (rise 0.3 d = 12 above the brows): 0
        let a = b.alpha(&[0.0], &[15.0, 9.0]);
        assert_eq!(a[0], 0.0);
        // half way up: 1 - s(0.5) = 0.5
        assert!((a[1] - 0.5).abs() < 1e-6);
        // the feather below the brows: h = -6 -> s((-6 + 8) / 4) = s(0.5) = 0.5
        let a = b.alpha(&[0.0], &[-3.0]);
        assert!((a[0] - 0.5).abs() < 1e-6);
        // beyond the span's ends: 0; half way along the left ramp: s(0.5) = 0.5
        let a = b.alpha(&[-31.0, -25.0], &[0.0]);
        assert_eq!(a[0], 0.0);
        assert!((a[1] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn texture_premultiplies_and_rounds_half_to_even() {
        let b = blend();
        let (tex, any) = b.texture(&[0.0, -31.0], &[3.0], [300.0, -5.0, 100.5]);
        assert!(any);
        assert_eq!(&tex[..4], &[255, 0, 100, 255]);
        assert_eq!(&tex[4..], &[0, 0, 0, 0]);
        let (_, any) = b.texture(&[-40.0], &[3.0], [1.0, 1.0, 1.0]);
        assert!(!any);
    }
}
