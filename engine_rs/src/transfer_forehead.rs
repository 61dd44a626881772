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

/// The forehead blend's constants (`pyengine.avatar.transfer`'s `FOREHEAD_TEXELS`,
/// `FOREHEAD_SIDE`, `FOREHEAD_MIN_RISE`, `FOREHEAD_RISE`).
#[derive(Clone, Copy, Debug)]
pub struct BlendConstants {
    pub texels: f64,
    pub side: f64,
    pub min_rise: f64,
    pub rise: f64,
}

/// What [`blend_layer`] returns: the texture (`nv` rows of `nu` texels, premultiplied RGBA)
/// and the frame positions of its corners (top left, top right, bottom right, bottom left).
pub struct BlendLayer {
    pub texture: Vec<u8>,
    pub nu: usize,
    pub nv: usize,
    pub corners: [[f64; 2]; 4],
}

/// `pyengine.avatar.transfer.forehead_blend_layer` without an occlusion mask, from the
/// landmarks (`src` the person's, `dst` the avatar's, 68 points): the face frame
/// (`_forehead_geometry`), the grid (`FOREHEAD_TEXELS` per eye-corner distance over the span
/// and the arc's height) and its texture. None when no alpha is above 0.
pub fn blend_layer(
    src: &[f64],
    dst: &[f64],
    feather_px: f64,
    skin: [f32; 3],
    k: BlendConstants,
) -> Option<BlendLayer> {
    let p = |a: &[f64], i: usize| [a[2 * i], a[2 * i + 1]];
    let dot = |a: [f64; 2], b: [f64; 2]| a[0] * b[0] + a[1] * b[1];
    let eye = [dst[90] - dst[72], dst[91] - dst[73]];
    let d = (eye[0] * eye[0] + eye[1] * eye[1]).sqrt().max(1e-6);
    let e = [eye[0] / d, eye[1] / d];
    let up = [e[1], -e[0]];
    let (mut cx, mut cy) = (0.0, 0.0);
    for q in 17..27 {
        cx += dst[2 * q];
        cy += dst[2 * q + 1];
    }
    let c = [cx / 10.0, cy / 10.0];
    let rel = |q: [f64; 2]| [q[0] - c[0], q[1] - c[1]];
    let mut brow: Vec<(f64, f64)> = (17..27)
        .map(|q| (dot(rel(p(dst, q)), e), dot(rel(p(dst, q)), up)))
        .collect();
    brow.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (bu, bv): (Vec<f64>, Vec<f64>) = brow.into_iter().unzip();
    let (u_lo, u_hi) = (bu[0], bu[9]);
    let side = k.side * d;
    let left = (u_lo - side)
        .max(dot(rel(p(src, 0)), e))
        .max(dot(rel(p(dst, 0)), e));
    let right = (u_hi + side)
        .min(dot(rel(p(src, 16)), e))
        .min(dot(rel(p(dst, 16)), e));
    let (left, right) = (left.min(u_lo), right.max(u_hi));
    let step = d / k.texels;
    let f = feather_px.max(1.0);
    let bv_max = bv.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x));
    let bv_min = bv.iter().fold(f64::INFINITY, |m, &x| m.min(x));
    let v_top = bv_max + k.rise * d + step;
    let v_bot = bv_min - 2.0 * f - step;
    let u0 = left - step;
    let nu = ((right + step - u0) / step).ceil() as usize + 1;
    let nv = ((v_top - v_bot) / step).ceil() as usize + 1;
    let u: Vec<f64> = (0..nu).map(|j| u0 + step * j as f64).collect();
    let v: Vec<f64> = (0..nv).map(|j| v_top - step * j as f64).collect();
    let blend = ForeheadBlend {
        bu,
        bv,
        u_lo,
        u_hi,
        left,
        right,
        d,
        feather: f,
        min_rise: k.min_rise,
        rise: k.rise,
    };
    let (texture, any) = blend.texture(&u, &v, skin);
    if !any {
        return None;
    }
    let at = |cu: f64, cv: f64| [c[0] + cu * e[0] + cv * up[0], c[1] + cu * e[1] + cv * up[1]];
    let (ul, vl) = (u[nu - 1], v[nv - 1]);
    Some(BlendLayer {
        texture,
        nu,
        nv,
        corners: [at(u[0], v[0]), at(ul, v[0]), at(ul, vl), at(u[0], vl)],
    })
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

    /// A level face: the layer's quad spans the brows plus a side margin, from above the
    /// arc to below the feather, and is opaque skin on the brow line's middle.
    #[test]
    fn blend_layer_on_a_level_face() {
        let mut pts = vec![0.0; 136];
        for k in 0..68 {
            pts[2 * k] = 100.0 + k as f64; // every point somewhere; the ones that matter below
            pts[2 * k + 1] = 200.0;
        }
        for k in 17..27 {
            pts[2 * k] = 150.0 + 10.0 * (k - 17) as f64; // brows 150..240 at y = 100
            pts[2 * k + 1] = 100.0;
        }
        (pts[0], pts[1], pts[32], pts[33]) = (100.0, 150.0, 290.0, 150.0); // temples
        (pts[72], pts[73], pts[90], pts[91]) = (145.0, 130.0, 245.0, 130.0); // d = 100
        let k = BlendConstants {
            texels: 40.0,
            side: 0.15,
            min_rise: 0.06,
            rise: 0.5,
        };
        let b = blend_layer(&pts, &pts, 4.0, [200.0, 100.0, 50.0], k).unwrap();
        // the span: brows ±15 (side) = 135..255, one step (2.5) beyond: u from -62.5 to 62.5
        assert_eq!(b.nu, 51);
        assert!((b.corners[0][0] - (195.0 - 62.5)).abs() < 1e-9);
        assert!((b.corners[1][0] - (195.0 + 62.5)).abs() < 1e-9);
        // the top row one step above the arc (50 above the brows), y grows down the image
        assert!((b.corners[0][1] - (100.0 - 52.5)).abs() < 1e-9);
        // the brow line's row (v = 0: 21 rows down) in the middle column is the skin, opaque
        let px = &b.texture[4 * (21 * b.nu + 25)..4 * (21 * b.nu + 25) + 4];
        assert_eq!(px, &[200, 100, 50, 255]);
        // nothing in the corners
        assert_eq!(&b.texture[..4], &[0, 0, 0, 0]);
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
