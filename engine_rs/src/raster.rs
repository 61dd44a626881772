//! The fused half-space rasteriser: exact fixed-point edge functions with
//! the top-left rule give each row's covered span directly; bilinear
//! sampling, the colour matrix and source-over are fused per pixel. Rows are
//! split into bands of about equal work (the triangles' areas per row), one
//! thread each (`threads` 0: one per 150k shaded pixels, at most one per
//! core); every band draws all
//! layers in order, so no pixel is touched by two threads.

use crate::layer::{
    apply_color, balanced_bands, covered_rows, setup_layers, threads_for_work, Frame, Layer, Tri,
};

/// Rows per band below which another thread is not worth starting.
const MIN_BAND_ROWS: usize = 16;

/// A texture prepared for sampling.
struct Tex<'a> {
    data: &'a [u8],
    w: usize,
    /// Largest valid coordinate, `w − 1` / `h − 1`.
    xmax: f32,
    ymax: f32,
    /// Largest valid top-left corner of a bilinear footprint.
    x0max: usize,
    y0max: usize,
    color: Option<[f32; 12]>,
    /// The occlusion keep mask (one byte per texel), if any.
    keep: Option<&'a [u8]>,
    /// Byte offsets to the right and lower neighbours (0 for a 1-pixel dimension).
    dx: usize,
    dy: usize,
}

impl<'a> Tex<'a> {
    fn new(l: &Layer<'a>) -> Self {
        Tex {
            data: l.texture,
            w: l.tex_width,
            xmax: (l.tex_width - 1) as f32,
            ymax: (l.tex_height - 1) as f32,
            x0max: l.tex_width.saturating_sub(2),
            y0max: l.tex_height.saturating_sub(2),
            color: l.color,
            keep: l.keep,
            dx: if l.tex_width > 1 { 4 } else { 0 },
            dy: if l.tex_height > 1 { l.tex_width * 4 } else { 0 },
        }
    }

    /// The bilinear footprint of `(x, y)` (edge-clamped): byte index of its
    /// top-left texel and the fractional weights.
    #[inline(always)]
    fn footprint(&self, x: f32, y: f32) -> (usize, f32, f32) {
        // NaN clamps to NaN and casts to 0: still in bounds
        let x = x.clamp(0.0, self.xmax);
        let y = y.clamp(0.0, self.ymax);
        // (via i32: the value is clamped to [0, max] or NaN, which both casts map to the same
        // integer, and f32 -> i32 is one instruction where f32 -> usize is a branchy sequence)
        let x0 = (x as i32 as usize).min(self.x0max);
        let y0 = (y as i32 as usize).min(self.y0max);
        ((y0 * self.w + x0) * 4, x - x0 as f32, y - y0 as f32)
    }

    /// The keep mask's factor `k/255` at the footprint `(i, fx, fy)` (the
    /// mask's bilinear sample, the same weights as the texture's), or `None`
    /// without a mask.
    #[inline(always)]
    fn keep_factor(&self, i: usize, fx: f32, fy: f32) -> Option<f32> {
        let keep = self.keep?;
        let (i, dx, dy) = (i / 4, self.dx / 4, self.dy / 4);
        // SAFETY: the same footprint as the texture's, one byte per texel;
        // `validate` checked that the mask holds w * h bytes.
        let px = |k: usize| unsafe { *keep.get_unchecked(k) } as f32;
        let top = px(i) + (px(i + dx) - px(i)) * fx;
        let bot = px(i + dy) + (px(i + dy + dx) - px(i + dy)) * fx;
        Some((top + (bot - top) * fy) * (1.0 / 255.0))
    }

    /// Edge-clamped bilinear sample at `(x, y)`, premultiplied, 0..255,
    /// with the colour matrix applied when `COLOR`, then scaled by the keep
    /// mask.
    #[inline(always)]
    fn sample<const COLOR: bool>(&self, x: f32, y: f32) -> [f32; 4] {
        let (i, fx, fy) = self.footprint(x, y);
        let (dx, dy) = (self.dx, self.dy);
        // SAFETY: x0 + dx/4 <= w - 1 and y0 + dy/(4w) <= h - 1 (clamped in
        // `footprint`, `dx`/`dy` are 0 for a 1-pixel dimension), and
        // `validate` checked that the texture holds w * h * 4 bytes.
        let px = |k: usize| unsafe { *self.data.get_unchecked(k) } as f32;
        let mut out = [0.0f32; 4];
        for (c, o) in out.iter_mut().enumerate() {
            let a = px(i + c);
            let b = px(i + dx + c);
            let top = a + (b - a) * fx;
            let a = px(i + dy + c);
            let b = px(i + dy + dx + c);
            let bot = a + (b - a) * fx;
            *o = top + (bot - top) * fy;
        }
        if COLOR {
            if let Some(m) = &self.color {
                out = apply_color(m, out);
            }
        }
        if let Some(k) = self.keep_factor(i, fx, fy) {
            for o in &mut out {
                *o *= k;
            }
        }
        out
    }
}

/// Source-over of premultiplied `s` (0..255) onto `d`, rounded to nearest.
#[inline(always)]
pub fn blend(s: [f32; 4], d: &mut [u8]) {
    let k = 1.0 - s[3] * (1.0 / 255.0);
    for c in 0..4 {
        // `as u8` saturates; +0.5 rounds to nearest (values are ≥ 0)
        d[c] = (s[c] + d[c] as f32 * k + 0.5) as u8;
    }
}

/// Portable per-pixel kernel for one span.
#[inline(always)]
fn shade_row_portable<const COLOR: bool>(
    row: &mut [u8],
    tex: &Tex<'_>,
    u0: f32,
    v0: f32,
    du: f32,
    dv: f32,
) {
    for (k, px) in row.chunks_exact_mut(4).enumerate() {
        let kf = k as f32;
        let s = tex.sample::<COLOR>(u0 + du * kf, v0 + dv * kf);
        blend(s, px);
    }
}

/// The SSE2 kernel's constants for one texture (see [`shade_px_sse2`]).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Sse2Consts {
    zero: std::arch::x86_64::__m128i,
    inv255: std::arch::x86_64::__m128,
    one: std::arch::x86_64::__m128,
    half: std::arch::x86_64::__m128,
    /// The colour matrix by columns; the alpha lane is 1·a.
    cols: Option<[std::arch::x86_64::__m128; 4]>,
}

#[cfg(target_arch = "x86_64")]
impl Sse2Consts {
    #[inline(always)]
    fn new(tex: &Tex<'_>) -> Self {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is part of x86_64.
        unsafe {
            Sse2Consts {
                zero: _mm_setzero_si128(),
                inv255: _mm_set1_ps(1.0 / 255.0),
                one: _mm_set1_ps(1.0),
                half: _mm_set1_ps(0.5),
                cols: tex.color.map(|m| {
                    [
                        _mm_setr_ps(m[0], m[4], m[8], 0.0),
                        _mm_setr_ps(m[1], m[5], m[9], 0.0),
                        _mm_setr_ps(m[2], m[6], m[10], 0.0),
                        _mm_setr_ps(m[3], m[7], m[11], 1.0),
                    ]
                }),
            }
        }
    }
}

/// One pixel's shading from its footprint `(i, fx, fy)`, four channels per
/// instruction: the portable kernel's arithmetic in its order. A footprint of
/// four transparent black texels leaves the pixel as it is (the sample is 0
/// whatever the colour matrix and keep mask do, and source-over of 0 changes
/// nothing).
///
/// # Safety
/// `i` is a footprint of `tex` from [`Tex::footprint`] and `tex.dx == 4`
/// (the texture is at least 2 pixels wide: the 8-byte loads at `i` and
/// `i + dy` read texels x0, x0 + 1 of rows y0, y1); `px` holds 4 bytes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn shade_px_sse2<const COLOR: bool>(
    px: &mut [u8],
    tex: &Tex<'_>,
    k: &Sse2Consts,
    i: usize,
    fx: f32,
    fy: f32,
) {
    use std::arch::x86_64::*;
    let base = tex.data.as_ptr();
    let zero = k.zero;
    let t = _mm_loadl_epi64(base.add(i) as *const __m128i);
    let b = _mm_loadl_epi64(base.add(i + tex.dy) as *const __m128i);
    if _mm_cvtsi128_si64(_mm_or_si128(t, b)) == 0 {
        return;
    }
    let t = _mm_unpacklo_epi8(t, zero);
    let b = _mm_unpacklo_epi8(b, zero);
    let p00 = _mm_cvtepi32_ps(_mm_unpacklo_epi16(t, zero));
    let p01 = _mm_cvtepi32_ps(_mm_unpackhi_epi16(t, zero));
    let p10 = _mm_cvtepi32_ps(_mm_unpacklo_epi16(b, zero));
    let p11 = _mm_cvtepi32_ps(_mm_unpackhi_epi16(b, zero));
    let fxv = _mm_set1_ps(fx);
    let top = _mm_add_ps(p00, _mm_mul_ps(_mm_sub_ps(p01, p00), fxv));
    let bot = _mm_add_ps(p10, _mm_mul_ps(_mm_sub_ps(p11, p10), fxv));
    let mut s = _mm_add_ps(top, _mm_mul_ps(_mm_sub_ps(bot, top), _mm_set1_ps(fy)));
    if COLOR {
        if let Some(cols) = &k.cols {
            // apply_color's sums in its order, one lane per channel
            let r = _mm_shuffle_ps::<0x00>(s, s);
            let g = _mm_shuffle_ps::<0x55>(s, s);
            let b = _mm_shuffle_ps::<0xAA>(s, s);
            let a = _mm_shuffle_ps::<0xFF>(s, s);
            let v = _mm_add_ps(_mm_mul_ps(cols[0], r), _mm_mul_ps(cols[1], g));
            let v = _mm_add_ps(v, _mm_mul_ps(cols[2], b));
            let v = _mm_add_ps(v, _mm_mul_ps(cols[3], a));
            s = _mm_min_ps(_mm_max_ps(v, _mm_setzero_ps()), a);
        }
    }
    if let Some(kf) = tex.keep_factor(i, fx, fy) {
        s = _mm_mul_ps(s, _mm_set1_ps(kf));
    }
    let sa = _mm_shuffle_ps::<0xFF>(s, s);
    let kv = _mm_sub_ps(k.one, _mm_mul_ps(sa, k.inv255));
    let d = (px.as_ptr() as *const u32).read_unaligned();
    let d = _mm_unpacklo_epi16(_mm_unpacklo_epi8(_mm_cvtsi32_si128(d as i32), zero), zero);
    let o = _mm_add_ps(_mm_add_ps(s, _mm_mul_ps(_mm_cvtepi32_ps(d), kv)), k.half);
    let o = _mm_cvttps_epi32(o);
    let o = _mm_packus_epi16(_mm_packs_epi32(o, zero), zero);
    (px.as_mut_ptr() as *mut u32).write_unaligned(_mm_cvtsi128_si32(o) as u32);
}

/// SSE2 kernel for one span: the same arithmetic, in the same order, as the
/// portable kernel (bit-identical results), four channels per instruction.
/// Needs a texture at least 2 pixels wide (one 8-byte load per texel pair).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn shade_row_sse2<const COLOR: bool>(
    row: &mut [u8],
    tex: &Tex<'_>,
    u0: f32,
    v0: f32,
    du: f32,
    dv: f32,
) {
    use std::arch::x86_64::*;
    debug_assert!(tex.dx == 4);
    // SAFETY: SSE2 is part of x86_64. Footprints come from `Tex::footprint`'s
    // arithmetic (below, lane by lane), so `shade_px_sse2`'s loads stay in the
    // texture; frame writes go through `chunks_exact_mut(4)` pointers.
    unsafe {
        let consts = Sse2Consts::new(tex);
        // the footprints of four pixels at a time: the same arithmetic as `Tex::footprint`, lane
        // by lane (u = u0 + du·k, clamped with NaN kept, truncated, the corner clamped, the
        // fractions), so the results are bit-identical to the portable kernel's
        let (xmax, ymax) = (_mm_set1_ps(tex.xmax), _mm_set1_ps(tex.ymax));
        let (x0max, y0max) = (_mm_set1_ps(tex.x0max as f32), _mm_set1_ps(tex.y0max as f32));
        let (u0v, v0v, duv, dvv) = (
            _mm_set1_ps(u0),
            _mm_set1_ps(v0),
            _mm_set1_ps(du),
            _mm_set1_ps(dv),
        );
        let zerof = _mm_setzero_ps();
        let corner = |c: __m128, cmax: __m128, c0max: __m128| {
            // clamp(c, 0, max) keeping NaN (max/min return their second operand on NaN)
            let c = _mm_min_ps(cmax, _mm_max_ps(zerof, c));
            // `c as i32 as usize` (NaN -> 0), then `.min(c0max)`, as floats (exact: small integers)
            let t = _mm_and_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(c)), _mm_cmpord_ps(c, c));
            let t = _mm_min_ps(t, c0max);
            (_mm_sub_ps(c, t), _mm_cvttps_epi32(t))
        };
        let mut quads = row.chunks_exact_mut(16);
        let mut k = 0usize;
        for quad in &mut quads {
            let kf = _mm_add_ps(_mm_set1_ps(k as f32), _mm_setr_ps(0.0, 1.0, 2.0, 3.0));
            let (fxv, x0v) = corner(_mm_add_ps(u0v, _mm_mul_ps(duv, kf)), xmax, x0max);
            let (fyv, y0v) = corner(_mm_add_ps(v0v, _mm_mul_ps(dvv, kf)), ymax, y0max);
            let (mut fx, mut fy, mut x0, mut y0) = ([0f32; 4], [0f32; 4], [0i32; 4], [0i32; 4]);
            _mm_storeu_ps(fx.as_mut_ptr(), fxv);
            _mm_storeu_ps(fy.as_mut_ptr(), fyv);
            _mm_storeu_si128(x0.as_mut_ptr() as *mut __m128i, x0v);
            _mm_storeu_si128(y0.as_mut_ptr() as *mut __m128i, y0v);
            for (l, px) in quad.chunks_exact_mut(4).enumerate() {
                let i = (y0[l] as usize * tex.w + x0[l] as usize) * 4;
                shade_px_sse2::<COLOR>(px, tex, &consts, i, fx[l], fy[l]);
            }
            k += 4;
        }
        for px in quads.into_remainder().chunks_exact_mut(4) {
            let kf = k as f32;
            let (i, fx, fy) = tex.footprint(u0 + du * kf, v0 + dv * kf);
            shade_px_sse2::<COLOR>(px, tex, &consts, i, fx, fy);
            k += 1;
        }
    }
}

/// AVX2 kernel for one span: [`shade_row_sse2`]'s arithmetic, lane by lane
/// and in the same order (bit-identical results), the footprints of eight
/// pixels at a time and the shading of two pixels (eight channels) per
/// instruction; the last pixels of a span (fewer than eight) go through
/// [`shade_px_sse2`]. A pair of footprints that are both four transparent
/// black texels is skipped; a pair where only one is gets it shaded, which
/// leaves it as it is (a sample of 0: `d · 1 + 0.5` truncates to `d`).
///
/// # Safety
/// The CPU has AVX2; `tex.dx == 4`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn shade_row_avx2<const COLOR: bool>(
    row: &mut [u8],
    tex: &Tex<'_>,
    u0: f32,
    v0: f32,
    du: f32,
    dv: f32,
) {
    use std::arch::x86_64::*;
    debug_assert!(tex.dx == 4);
    let consts = Sse2Consts::new(tex);
    let base = tex.data.as_ptr();
    let (xmax, ymax) = (_mm256_set1_ps(tex.xmax), _mm256_set1_ps(tex.ymax));
    let (x0max, y0max) = (
        _mm256_set1_ps(tex.x0max as f32),
        _mm256_set1_ps(tex.y0max as f32),
    );
    let (u0v, v0v, duv, dvv) = (
        _mm256_set1_ps(u0),
        _mm256_set1_ps(v0),
        _mm256_set1_ps(du),
        _mm256_set1_ps(dv),
    );
    let zerof = _mm256_setzero_ps();
    let corner = |c: __m256, cmax: __m256, c0max: __m256| {
        let c = _mm256_min_ps(cmax, _mm256_max_ps(zerof, c));
        let t = _mm256_and_ps(
            _mm256_cvtepi32_ps(_mm256_cvttps_epi32(c)),
            _mm256_cmp_ps::<_CMP_ORD_Q>(c, c),
        );
        let t = _mm256_min_ps(t, c0max);
        (_mm256_sub_ps(c, t), _mm256_cvttps_epi32(t))
    };
    let one = _mm256_set1_ps(1.0);
    let inv255 = _mm256_set1_ps(1.0 / 255.0);
    let half = _mm256_set1_ps(0.5);
    let cols = consts.cols.map(|c| c.map(|v| _mm256_set_m128(v, v)));
    let lanes = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
    let w = tex.w;
    let dy = tex.dy;
    // the 8-byte texel pair at byte `i` of rows y0 and y1
    let pair = |i: usize| {
        (
            _mm_loadl_epi64(base.add(i) as *const __m128i),
            _mm_loadl_epi64(base.add(i + dy) as *const __m128i),
        )
    };
    let mut octs = row.chunks_exact_mut(32);
    let mut k = 0usize;
    for oct in &mut octs {
        let kf = _mm256_add_ps(_mm256_set1_ps(k as f32), lanes);
        let (fxv, x0v) = corner(_mm256_add_ps(u0v, _mm256_mul_ps(duv, kf)), xmax, x0max);
        let (fyv, y0v) = corner(_mm256_add_ps(v0v, _mm256_mul_ps(dvv, kf)), ymax, y0max);
        let (mut fx, mut fy, mut x0, mut y0) = ([0f32; 8], [0f32; 8], [0i32; 8], [0i32; 8]);
        _mm256_storeu_ps(fx.as_mut_ptr(), fxv);
        _mm256_storeu_ps(fy.as_mut_ptr(), fyv);
        _mm256_storeu_si256(x0.as_mut_ptr() as *mut __m256i, x0v);
        _mm256_storeu_si256(y0.as_mut_ptr() as *mut __m256i, y0v);
        for (j, two) in oct.chunks_exact_mut(8).enumerate() {
            let (la, lb) = (2 * j, 2 * j + 1);
            let ia = (y0[la] as usize * w + x0[la] as usize) * 4;
            let ib = (y0[lb] as usize * w + x0[lb] as usize) * 4;
            let (ta, ba) = pair(ia);
            let (tb, bb) = pair(ib);
            let any = _mm_or_si128(_mm_or_si128(ta, ba), _mm_or_si128(tb, bb));
            if _mm_cvtsi128_si64(any) == 0 {
                continue;
            }
            // [A.p00 B.p00 A.p01 B.p01] (4 bytes each), then each pixel pair widened
            let t = _mm_unpacklo_epi32(ta, tb);
            let b = _mm_unpacklo_epi32(ba, bb);
            let p00 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(t));
            let p01 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128::<8>(t)));
            let p10 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(b));
            let p11 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128::<8>(b)));
            let fxp = _mm256_set_m128(_mm_set1_ps(fx[lb]), _mm_set1_ps(fx[la]));
            let fyp = _mm256_set_m128(_mm_set1_ps(fy[lb]), _mm_set1_ps(fy[la]));
            let top = _mm256_add_ps(p00, _mm256_mul_ps(_mm256_sub_ps(p01, p00), fxp));
            let bot = _mm256_add_ps(p10, _mm256_mul_ps(_mm256_sub_ps(p11, p10), fxp));
            let mut s = _mm256_add_ps(top, _mm256_mul_ps(_mm256_sub_ps(bot, top), fyp));
            if COLOR {
                if let Some(cols) = &cols {
                    let r = _mm256_shuffle_ps::<0x00>(s, s);
                    let g = _mm256_shuffle_ps::<0x55>(s, s);
                    let bl = _mm256_shuffle_ps::<0xAA>(s, s);
                    let a = _mm256_shuffle_ps::<0xFF>(s, s);
                    let v = _mm256_add_ps(_mm256_mul_ps(cols[0], r), _mm256_mul_ps(cols[1], g));
                    let v = _mm256_add_ps(v, _mm256_mul_ps(cols[2], bl));
                    let v = _mm256_add_ps(v, _mm256_mul_ps(cols[3], a));
                    s = _mm256_min_ps(_mm256_max_ps(v, _mm256_setzero_ps()), a);
                }
            }
            if tex.keep.is_some() {
                let ka = tex.keep_factor(ia, fx[la], fy[la]).unwrap_or(1.0);
                let kb = tex.keep_factor(ib, fx[lb], fy[lb]).unwrap_or(1.0);
                s = _mm256_mul_ps(s, _mm256_set_m128(_mm_set1_ps(kb), _mm_set1_ps(ka)));
            }
            let sa = _mm256_shuffle_ps::<0xFF>(s, s);
            let kv = _mm256_sub_ps(one, _mm256_mul_ps(sa, inv255));
            let d = _mm_loadl_epi64(two.as_ptr() as *const __m128i);
            let d = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(d));
            let o = _mm256_add_ps(_mm256_add_ps(s, _mm256_mul_ps(d, kv)), half);
            let o = _mm256_cvttps_epi32(o);
            let o = _mm_packs_epi32(_mm256_castsi256_si128(o), _mm256_extracti128_si256::<1>(o));
            let o = _mm_packus_epi16(o, _mm_setzero_si128());
            _mm_storel_epi64(two.as_mut_ptr() as *mut __m128i, o);
        }
        k += 8;
    }
    for px in octs.into_remainder().chunks_exact_mut(4) {
        let kf = k as f32;
        let (i, fx, fy) = tex.footprint(u0 + du * kf, v0 + dv * kf);
        shade_px_sse2::<COLOR>(px, tex, &consts, i, fx, fy);
        k += 1;
    }
}

/// The per-pixel kernels of the fused rasteriser (all bit-identical).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// Plain Rust, one channel at a time.
    Portable,
    /// SSE2 (every x86-64 CPU): one pixel's four channels per instruction.
    Sse2,
    /// AVX2: two pixels per instruction, eight footprints at a time.
    Avx2,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                return Kernel::Avx2;
            }
            Kernel::Sse2
        }
        #[cfg(not(target_arch = "x86_64"))]
        Kernel::Portable
    }

    /// Whether this CPU runs the kernel.
    pub fn available(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Sse2 => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => std::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

/// Shade one span with `kernel` (the SIMD kernels need a texture at least 2
/// pixels wide; narrower ones take the portable kernel).
#[inline(always)]
fn shade_row(row: &mut [u8], tex: &Tex<'_>, u0: f32, v0: f32, du: f32, dv: f32, kernel: Kernel) {
    let color = tex.color.is_some();
    #[cfg(target_arch = "x86_64")]
    if tex.dx == 4 {
        match (kernel, color) {
            // SAFETY: `Kernel::Avx2` is only chosen where the CPU has AVX2
            // (`Kernel::best`, or `composite_with`'s check of `available`).
            (Kernel::Avx2, true) => {
                return unsafe { shade_row_avx2::<true>(row, tex, u0, v0, du, dv) }
            }
            (Kernel::Avx2, false) => {
                return unsafe { shade_row_avx2::<false>(row, tex, u0, v0, du, dv) }
            }
            (Kernel::Sse2, true) => return shade_row_sse2::<true>(row, tex, u0, v0, du, dv),
            (Kernel::Sse2, false) => return shade_row_sse2::<false>(row, tex, u0, v0, du, dv),
            (Kernel::Portable, _) => {}
        }
    }
    let _ = kernel;
    if color {
        shade_row_portable::<true>(row, tex, u0, v0, du, dv);
    } else {
        shade_row_portable::<false>(row, tex, u0, v0, du, dv);
    }
}

/// What every band needs to know besides its rows.
#[derive(Clone, Copy)]
struct Ctx<'l, 'a> {
    width: usize,
    kernel: Kernel,
    layers: &'l [Layer<'a>],
    tris: &'l [Vec<Tri>],
}

/// Draw one triangle's rows `[r0, r1)` of a band whose first row is `band_lo`.
#[inline]
fn draw_tri(
    band: &mut [u8],
    band_lo: usize,
    rows: (usize, usize),
    ctx: Ctx<'_, '_>,
    tri: &Tri,
    tex: &Tex<'_>,
) {
    let width = ctx.width;
    let [ua, ub, uc, va, vb, vc] = tri.affine;
    for r in rows.0..rows.1 {
        let Some((lo, hi)) = tri.span(r as i64, width as i64) else {
            continue;
        };
        let (lo, hi) = (lo as usize, hi as usize);
        let yf = r as f64;
        let u0 = (ua * lo as f64 + ub * yf + uc) as f32;
        let v0 = (va * lo as f64 + vb * yf + vc) as f32;
        let (du, dv) = (ua as f32, va as f32);
        let start = ((r - band_lo) * width + lo) * 4;
        let row = &mut band[start..start + (hi + 1 - lo) * 4];
        shade_row(row, tex, u0, v0, du, dv, ctx.kernel);
    }
}

/// Draw every layer onto rows `[lo, hi)`, held in `band`.
fn draw_band(band: &mut [u8], lo: usize, hi: usize, ctx: Ctx<'_, '_>) {
    for (l, ts) in ctx.layers.iter().zip(ctx.tris) {
        let tex = Tex::new(l);
        for t in ts {
            let r0 = t.row_lo.max(lo as i64);
            let r1 = (t.row_hi + 1).min(hi as i64);
            if r0 < r1 {
                draw_tri(band, lo, (r0 as usize, r1 as usize), ctx, t, &tex);
            }
        }
    }
}

/// Composite (arguments already validated); `threads` 0 = as many as the
/// work is worth ([`threads_for_work`]), at most one per core.
pub fn composite(frame: &mut Frame<'_>, layers: &[Layer<'_>], threads: usize) {
    composite_with(frame, layers, threads, Kernel::best())
}

/// [`composite`] with the choice of per-pixel kernel (for tests: they are
/// bit-identical); a kernel this CPU does not run is replaced by [`Kernel::best`].
pub fn composite_with(frame: &mut Frame<'_>, layers: &[Layer<'_>], threads: usize, kernel: Kernel) {
    let kernel = if kernel.available() {
        kernel
    } else {
        Kernel::best()
    };
    let tris = setup_layers(layers);
    let (lo, hi) = covered_rows(&tris, frame.height);
    let stride = frame.width * 4;
    let ctx = Ctx {
        width: frame.width,
        kernel,
        layers,
        tris: &tris,
    };
    let threads = if threads == 0 {
        threads_for_work(&tris, lo, hi, crate::compose::default_threads())
    } else {
        threads
    };
    let bands = balanced_bands(&tris, lo, hi, threads, MIN_BAND_ROWS);
    if bands.len() <= 1 {
        if let Some(&(a, b)) = bands.first() {
            draw_band(&mut frame.data[a * stride..b * stride], a, b, ctx);
        }
        return;
    }
    let mut rest = &mut frame.data[lo * stride..hi * stride];
    let mut chunks = Vec::with_capacity(bands.len());
    for &(a, b) in &bands {
        let (head, tail) = rest.split_at_mut((b - a) * stride);
        chunks.push((head, a, b));
        rest = tail;
    }
    std::thread::scope(|s| {
        let mut it = chunks.into_iter();
        let first = it.next();
        for (chunk, a, b) in it {
            s.spawn(move || draw_band(chunk, a, b, ctx));
        }
        if let Some((chunk, a, b)) = first {
            draw_band(chunk, a, b, ctx);
        }
    });
}
