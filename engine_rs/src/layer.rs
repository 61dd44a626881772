//! The compositor's contract, shared by every backend: layers and the frame,
//! argument validation, per-triangle set-up, the colour matrix and row bands.
//! Backends (`raster`, `skia`, `gpu`) depend on this module only; `compose`
//! dispatches to them.
//!
//! Conventions (identical to `pyengine.avatar.render.composite_reference`):
//!
//! * an image is row-major RGBA8; pixel `(row r, col c)` has its centre at
//!   `(x, y) = (c, r)`, in the frame and in textures alike;
//! * a layer is a **premultiplied** RGBA8 texture, `n` source vertices (texture
//!   pixels), `n` destination vertices (frame pixels) and `T` triangles of
//!   vertex indices, plus an optional 3×4 colour matrix `M`;
//! * for each layer in order and each triangle in order, every frame pixel
//!   whose centre lies inside the destination triangle (top-left rule for
//!   centres exactly on an edge, so a shared edge is covered exactly once)
//!   takes the edge-clamped bilinear sample of the texture at the affine
//!   pre-image of its centre; with a colour matrix, `c' = M[:, :3]·c +
//!   M[:, 3]·a` clamped to `[0, a]` (alpha unchanged); with a keep mask
//!   (an occlusion mask of the texture's size, 0..255), the edge-clamped
//!   bilinear sample `k` of the mask at the same pre-image scales all four
//!   channels: `s' = s·k/255`; then source-over: `out = s' + d·(1 − s'_a/255)`,
//!   rounded to nearest.

use std::fmt;

/// Destination coordinates must lie within ±`MAX_COORD` pixels (keeps the
/// fixed-point edge functions inside `i64`).
pub const MAX_COORD: f32 = 1_048_576.0;

/// Sub-pixel precision of destination vertices: 1/`SUBPIXEL` pixel.
pub const SUBPIXEL_BITS: u32 = 8;
pub const SUBPIXEL: i64 = 1 << SUBPIXEL_BITS;

/// One layer, borrowed from the caller's buffers.
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a> {
    /// Premultiplied RGBA8, `tex_height * tex_width * 4` bytes, row-major.
    pub texture: &'a [u8],
    pub tex_width: usize,
    pub tex_height: usize,
    /// `n * 2` floats: `(x, y)` per vertex, texture pixels.
    pub src: &'a [f32],
    /// `n * 2` floats: `(x, y)` per vertex, frame pixels.
    pub dst: &'a [f32],
    /// `T * 3` vertex indices.
    pub triangles: &'a [i32],
    /// Row-major 3×4 colour matrix, or `None` for identity.
    pub color: Option<[f32; 12]>,
    /// Occlusion keep mask, `tex_height * tex_width` bytes (0 = drop the
    /// texel, 255 = keep it), sampled like the texture; `None` keeps all.
    pub keep: Option<&'a [u8]>,
}

/// The frame, borrowed mutably: RGBA8, row-major, `height * width * 4` bytes.
pub struct Frame<'a> {
    pub data: &'a mut [u8],
    pub width: usize,
    pub height: usize,
}

/// An argument the compositor refuses; the message says which and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ComposeError(pub String);

impl fmt::Display for ComposeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ComposeError {}

fn err<T>(msg: String) -> Result<T, ComposeError> {
    Err(ComposeError(msg))
}

/// Check every argument; after `Ok` no backend can index out of bounds.
pub fn validate(frame: &Frame<'_>, layers: &[Layer<'_>]) -> Result<(), ComposeError> {
    let want = frame
        .width
        .checked_mul(frame.height)
        .and_then(|n| n.checked_mul(4));
    if want != Some(frame.data.len()) {
        return err(format!(
            "frame: {} bytes do not make a {}x{} RGBA image",
            frame.data.len(),
            frame.height,
            frame.width
        ));
    }
    if frame.width > MAX_COORD as usize || frame.height > MAX_COORD as usize {
        return err(format!(
            "frame: {}x{} is larger than the supported {} pixels a side",
            frame.height, frame.width, MAX_COORD as usize
        ));
    }
    for (li, l) in layers.iter().enumerate() {
        if l.tex_width == 0 || l.tex_height == 0 {
            return err(format!(
                "layer {li}: texture is empty ({}x{})",
                l.tex_height, l.tex_width
            ));
        }
        let tex_len = l
            .tex_width
            .checked_mul(l.tex_height)
            .and_then(|n| n.checked_mul(4));
        if tex_len != Some(l.texture.len()) {
            return err(format!(
                "layer {li}: texture has {} bytes, not {}x{}x4",
                l.texture.len(),
                l.tex_height,
                l.tex_width
            ));
        }
        if !l.src.len().is_multiple_of(2) || !l.dst.len().is_multiple_of(2) {
            return err(format!("layer {li}: vertex arrays must hold (x, y) pairs"));
        }
        if l.src.len() != l.dst.len() {
            return err(format!(
                "layer {li}: src has {} vertices but dst has {}",
                l.src.len() / 2,
                l.dst.len() / 2
            ));
        }
        if !l.triangles.len().is_multiple_of(3) {
            return err(format!("layer {li}: triangles must be index triples"));
        }
        let n = l.src.len() / 2;
        if let Some(k) = l.src.iter().position(|v| !v.is_finite()) {
            return err(format!(
                "layer {li}: src vertex {} has a non-finite coordinate ({})",
                k / 2,
                l.src[k]
            ));
        }
        if let Some(k) = l.dst.iter().position(|v| !v.is_finite()) {
            return err(format!(
                "layer {li}: dst vertex {} has a non-finite coordinate ({})",
                k / 2,
                l.dst[k]
            ));
        }
        if let Some(k) = l.dst.iter().position(|v| v.abs() > MAX_COORD) {
            return err(format!(
                "layer {li}: dst vertex {} has coordinate {}, not within ±{} px",
                k / 2,
                l.dst[k],
                MAX_COORD
            ));
        }
        if let Some(k) = l.triangles.iter().position(|&i| i < 0 || i as usize >= n) {
            return err(format!(
                "layer {li}: triangle {} has vertex index {} out of range 0..{}",
                k / 3,
                l.triangles[k],
                n
            ));
        }
        if let Some(keep) = l.keep {
            if Some(keep.len()) != tex_len.map(|n| n / 4) {
                return err(format!(
                    "layer {li}: keep mask has {} bytes, not {}x{} (the texture's size)",
                    keep.len(),
                    l.tex_height,
                    l.tex_width
                ));
            }
        }
        if let Some(m) = &l.color {
            if let Some(k) = m.iter().position(|v| !v.is_finite()) {
                return err(format!(
                    "layer {li}: colour matrix entry [{}, {}] is not finite ({})",
                    k / 4,
                    k % 4,
                    m[k]
                ));
            }
        }
    }
    Ok(())
}

/// A destination triangle ready to rasterise: fixed-point vertices in
/// positive orientation, and the affine map from frame to texture pixels.
#[derive(Clone, Copy, Debug)]
pub struct Tri {
    /// Fixed-point (`SUBPIXEL`) destination vertices, `cross(v1-v0, v2-v0) > 0`.
    pub v: [[i64; 2]; 3],
    /// The same vertices as given (frame pixels), in the same order.
    pub fv: [[f32; 2]; 3],
    /// `u = a[0]·x + a[1]·y + a[2]`, `v = a[3]·x + a[4]·y + a[5]` (texture pixels).
    pub affine: [f64; 6],
    /// Inclusive frame rows whose centres may be covered (unclamped).
    pub row_lo: i64,
    pub row_hi: i64,
    /// Twice the area on the sub-pixel grid (`SUBPIXEL²` units, > 0).
    pub area2: i64,
}

/// Snap a frame coordinate to the sub-pixel grid (round half away from zero).
#[inline]
pub fn to_fixed(x: f32) -> i64 {
    (x as f64 * SUBPIXEL as f64).round() as i64
}

/// Floor division for a positive divisor.
#[inline]
pub fn floor_div(a: i64, b: i64) -> i64 {
    a.div_euclid(b)
}

/// Ceiling division for a positive divisor.
#[inline]
pub fn ceil_div(a: i64, b: i64) -> i64 {
    -(-a).div_euclid(b)
}

/// Whether an edge `d = v1 - v0` of a positively oriented triangle is a top
/// or a left edge (pixel centres exactly on it are covered).
#[inline]
pub fn is_top_left(d: [i64; 2]) -> bool {
    d[1] < 0 || (d[1] == 0 && d[0] > 0)
}

/// Set up triangle `t` of `layer`; `None` when it covers no pixel centre
/// (zero area on the sub-pixel grid).
pub fn setup_triangle(layer: &Layer<'_>, t: usize) -> Option<Tri> {
    let idx = [
        layer.triangles[3 * t] as usize,
        layer.triangles[3 * t + 1] as usize,
        layer.triangles[3 * t + 2] as usize,
    ];
    let mut v = idx.map(|i| [to_fixed(layer.dst[2 * i]), to_fixed(layer.dst[2 * i + 1])]);
    let area2 =
        (v[1][0] - v[0][0]) * (v[2][1] - v[0][1]) - (v[1][1] - v[0][1]) * (v[2][0] - v[0][0]);
    if area2 == 0 {
        return None;
    }
    let mut order = [0usize, 1, 2];
    let area2_abs = area2.abs();
    if area2 < 0 {
        v.swap(1, 2);
        order.swap(1, 2);
    }
    // Affine frame -> texture from the exact float vertices.
    let p = order.map(|k| {
        let i = idx[k];
        (
            layer.dst[2 * i] as f64,
            layer.dst[2 * i + 1] as f64,
            layer.src[2 * i] as f64,
            layer.src[2 * i + 1] as f64,
        )
    });
    let (x0, y0, u0, w0) = p[0];
    let (x1, y1, u1, w1) = p[1];
    let (x2, y2, u2, w2) = p[2];
    let det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0);
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    // Solve [x1-x0 y1-y0; x2-x0 y2-y0] [a; b] = [u1-u0; u2-u0].
    let solve = |q0: f64, q1: f64, q2: f64| {
        let a = ((q1 - q0) * (y2 - y0) - (q2 - q0) * (y1 - y0)) / det;
        let b = ((x1 - x0) * (q2 - q0) - (x2 - x0) * (q1 - q0)) / det;
        (a, b, q0 - a * x0 - b * y0)
    };
    let (ua, ub, uc) = solve(u0, u1, u2);
    let (va, vb, vc) = solve(w0, w1, w2);
    let ymin = v[0][1].min(v[1][1]).min(v[2][1]);
    let ymax = v[0][1].max(v[1][1]).max(v[2][1]);
    let fv = order.map(|k| [layer.dst[2 * idx[k]], layer.dst[2 * idx[k] + 1]]);
    Some(Tri {
        v,
        fv,
        affine: [ua, ub, uc, va, vb, vc],
        row_lo: ceil_div(ymin, SUBPIXEL),
        row_hi: floor_div(ymax, SUBPIXEL),
        area2: area2_abs,
    })
}

impl Tri {
    /// The inclusive column span `[lo, hi]` of pixel centres in row `r`
    /// covered by the triangle (exact, top-left rule), clipped to
    /// `0..width`; `None` when empty.
    #[inline]
    pub fn span(&self, r: i64, width: i64) -> Option<(i64, i64)> {
        let py = r * SUBPIXEL;
        let mut lo = 0i64;
        let mut hi = width - 1;
        for e in 0..3 {
            let a = self.v[e];
            let b = self.v[(e + 1) % 3];
            let d = [b[0] - a[0], b[1] - a[1]];
            // E(c) = d.x·(py − a.y) − d.y·(c·S − a.x) = k·c + m, need E ≥ bias.
            let bias = if is_top_left(d) { 0 } else { 1 };
            let k = -d[1] * SUBPIXEL;
            let m = d[0] * (py - a[1]) + d[1] * a[0];
            let need = bias - m; // k·c ≥ need
            if k > 0 {
                lo = lo.max(ceil_div(need, k));
            } else if k < 0 {
                hi = hi.min(floor_div(-need, -k));
            } else if need > 0 {
                return None;
            }
        }
        (lo <= hi).then_some((lo, hi))
    }
}

/// Frame rows that any layer may touch, `[lo, hi)`, clipped to the frame.
pub fn covered_rows(tris: &[Vec<Tri>], height: usize) -> (usize, usize) {
    let mut lo = i64::MAX;
    let mut hi = i64::MIN;
    for t in tris.iter().flatten() {
        lo = lo.min(t.row_lo);
        hi = hi.max(t.row_hi);
    }
    let lo = lo.max(0);
    let hi = (hi + 1).min(height as i64);
    if lo >= hi {
        (0, 0)
    } else {
        (lo as usize, hi as usize)
    }
}

/// Set up every triangle of every layer.
pub fn setup_layers(layers: &[Layer<'_>]) -> Vec<Vec<Tri>> {
    layers
        .iter()
        .map(|l| {
            (0..l.triangles.len() / 3)
                .filter_map(|t| setup_triangle(l, t))
                .collect()
        })
        .collect()
}

/// Split rows `[lo, hi)` into at most `n` contiguous bands of at least
/// `min_rows` rows each.
pub fn bands(lo: usize, hi: usize, n: usize, min_rows: usize) -> Vec<(usize, usize)> {
    let rows = hi.saturating_sub(lo);
    if rows == 0 {
        return Vec::new();
    }
    let n = n.max(1).min(rows.div_ceil(min_rows.max(1))).max(1);
    (0..n)
        .map(|i| (lo + rows * i / n, lo + rows * (i + 1) / n))
        .collect()
}

/// Shaded pixels below which another thread is not worth its start and its
/// share of the caches (a 640x480 frame's face, ~100k pixels, stays on one
/// thread; a 1080p face, ~270k, takes two).
pub const PIXELS_PER_THREAD: f64 = 150_000.0;

/// The estimated pixels each frame row in `[lo, hi)` shades: every
/// triangle's area spread evenly over the rows it spans.
pub fn row_work(tris: &[Vec<Tri>], lo: usize, hi: usize) -> Vec<f64> {
    let n = hi.saturating_sub(lo);
    // a difference array: +w at a triangle's first row, −w after its last
    let mut diff = vec![0f64; n + 1];
    let area_px = 1.0 / (2.0 * (SUBPIXEL * SUBPIXEL) as f64);
    for t in tris.iter().flatten() {
        let rows = (t.row_hi - t.row_lo + 1).max(1);
        let w = t.area2 as f64 * area_px / rows as f64;
        let a = t.row_lo.max(lo as i64);
        let b = (t.row_hi + 1).min(hi as i64);
        if a < b {
            diff[(a - lo as i64) as usize] += w;
            diff[(b - lo as i64) as usize] -= w;
        }
    }
    let mut acc = 0.0;
    diff.truncate(n);
    for d in &mut diff {
        acc += *d;
        *d = acc.max(0.0);
    }
    diff
}

/// Threads worth using on these triangles: one per [`PIXELS_PER_THREAD`]
/// estimated shaded pixels, at least 1, at most `max`.
pub fn threads_for_work(tris: &[Vec<Tri>], lo: usize, hi: usize, max: usize) -> usize {
    let total: f64 = row_work(tris, lo, hi).iter().sum();
    ((total / PIXELS_PER_THREAD).ceil() as usize).clamp(1, max.max(1))
}

/// Split rows `[lo, hi)` into at most `n` contiguous bands of about equal
/// estimated work ([`row_work`]), each of at least `min_rows` rows.
pub fn balanced_bands(
    tris: &[Vec<Tri>],
    lo: usize,
    hi: usize,
    n: usize,
    min_rows: usize,
) -> Vec<(usize, usize)> {
    let rows = hi.saturating_sub(lo);
    if rows == 0 {
        return Vec::new();
    }
    let work = row_work(tris, lo, hi);
    let total: f64 = work.iter().sum();
    let n = n.max(1).min(rows.div_ceil(min_rows.max(1))).max(1);
    if n == 1 || total <= 0.0 {
        return bands(lo, hi, n, min_rows);
    }
    let mut out = Vec::with_capacity(n);
    let (mut start, mut acc, mut k) = (lo, 0.0, 1usize);
    for (i, w) in work.iter().enumerate() {
        acc += w;
        let r = lo + i + 1; // rows [start, r) so far
        if k < n
            && acc >= total * k as f64 / n as f64
            && r - start >= min_rows
            && hi - r >= min_rows
        {
            out.push((start, r));
            start = r;
            k += 1;
        }
    }
    out.push((start, hi));
    out
}

/// `c' = M[:, :3]·c + M[:, 3]·a`, clamped to `[0, a]`; alpha unchanged.
#[inline(always)]
pub fn apply_color(m: &[f32; 12], s: [f32; 4]) -> [f32; 4] {
    let a = s[3];
    let mut out = [0.0, 0.0, 0.0, a];
    for (i, o) in out.iter_mut().take(3).enumerate() {
        let v = m[4 * i] * s[0] + m[4 * i + 1] * s[1] + m[4 * i + 2] * s[2] + m[4 * i + 3] * a;
        *o = v.clamp(0.0, a);
    }
    out
}
