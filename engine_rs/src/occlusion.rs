//! One frame of the occlusion mask (`pyengine.aam.occlusion.OcclusionTracker.update`, its
//! numpy/OpenCV code the reference) in one pass: the grey residual's score and the colour
//! cue on the reference frame, the opening, the gate in time, the blob filter, the pooling to
//! the mask's cells, the closing at a quarter of the resolution, the growth, the normalised
//! blur and the stability in time.
//!
//! The per-level constants (reference pixels, cells, the face's inside and the blur's
//! normaliser, the cells' warp, the colour model) and the structuring elements come from
//! Python once ([`Geometry`], [`Params`]); the state between frames is [`State`]. The
//! OpenCV operations are written out with OpenCV's definitions: morphology with the
//! structuring element given (outside the image ignored), bilinear sampling as OpenCV 5's
//! `remap` (float, fused multiply-adds, `BORDER_REPLICATE`), area and
//! bilinear resizing, and the separable Gaussian with `BORDER_REFLECT_101`.

/// A structuring element: its size, anchor and the offsets (dx, dy) of its set elements
/// relative to the anchor (OpenCV's `dst(x, y) = max src(x + dx, y + dy)`).
#[derive(Clone, Debug)]
pub struct Kernel {
    offsets: Vec<(isize, isize)>,
}

impl Kernel {
    /// `mask` (`h × w`, row-major, non-zero = set) anchored at `(ax, ay)`.
    pub fn new(mask: &[u8], h: usize, w: usize, ax: usize, ay: usize) -> Result<Self, String> {
        if mask.len() != h * w || ax >= w.max(1) || ay >= h.max(1) {
            return Err(format!(
                "kernel: {} values for {h}×{w}, anchor ({ax}, {ay})",
                mask.len()
            ));
        }
        let mut offsets = Vec::new();
        for y in 0..h {
            for x in 0..w {
                if mask[y * w + x] != 0 {
                    offsets.push((x as isize - ax as isize, y as isize - ay as isize));
                }
            }
        }
        Ok(Kernel { offsets })
    }

    /// OpenCV's default anchor: the centre `(w / 2, h / 2)`.
    pub fn centred(mask: &[u8], h: usize, w: usize) -> Result<Self, String> {
        Kernel::new(mask, h, w, w / 2, h / 2)
    }
}

/// `max` (dilation) or `min` (erosion) of `src` (`h × w`) over `k`; pixels outside the image
/// do not count (OpenCV's default border for morphology).
fn morph(src: &[u8], h: usize, w: usize, k: &Kernel, dilate: bool) -> Vec<u8> {
    let mut dst = vec![if dilate { 0u8 } else { 255u8 }; h * w];
    let (hi, wi) = (h as isize, w as isize);
    for &(dx, dy) in &k.offsets {
        let (y0, y1) = ((-dy).max(0), (hi - dy).min(hi));
        let (x0, x1) = ((-dx).max(0), (wi - dx).min(wi));
        if x0 >= x1 {
            continue;
        }
        for y in y0..y1 {
            let d = &mut dst[(y * wi + x0) as usize..(y * wi + x1) as usize];
            let s0 = ((y + dy) * wi + x0 + dx) as usize;
            let s = &src[s0..s0 + d.len()];
            if dilate {
                d.iter_mut().zip(s).for_each(|(a, &b)| *a = (*a).max(b));
            } else {
                d.iter_mut().zip(s).for_each(|(a, &b)| *a = (*a).min(b));
            }
        }
    }
    dst
}

/// Pixels to cells: cell (i, j) is the maximum of the 3×3 pixels around pixel (2i, 2j).
fn pool(src: &[u8], h: usize, w: usize) -> Vec<u8> {
    let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
    let mut out = vec![0u8; h2 * w2];
    let mut col = vec![0u8; w];
    for i in 0..h2 {
        // the column maxima of rows 2i − 1 ..= 2i + 1, then the row's maxima of three
        let (ya, yb) = ((2 * i).saturating_sub(1), (2 * i + 1).min(h - 1));
        col.copy_from_slice(&src[ya * w..(ya + 1) * w]);
        for y in ya + 1..=yb {
            col.iter_mut()
                .zip(&src[y * w..(y + 1) * w])
                .for_each(|(a, &b)| *a = (*a).max(b));
        }
        let o = &mut out[i * w2..(i + 1) * w2];
        for (j, v) in o.iter_mut().enumerate() {
            let x = 2 * j;
            let mut m = col[x];
            if x > 0 {
                m = m.max(col[x - 1]);
            }
            if x + 1 < w {
                m = m.max(col[x + 1]);
            }
            *v = m;
        }
    }
    out
}

/// Each 8-connected blob of non-zero pixels with fewer than `least` pixels set to 0 (the
/// blobs found as runs of a row joined to the runs they touch in the row above).
fn drop_small_blobs(img: &mut [u8], h: usize, w: usize, least: f64) {
    // runs (row, start, end exclusive) and a union-find over them
    let mut runs: Vec<(usize, usize, usize)> = Vec::new();
    let mut parent: Vec<usize> = Vec::new();
    fn find(parent: &mut [usize], mut a: usize) -> usize {
        while parent[a] != a {
            parent[a] = parent[parent[a]];
            a = parent[a];
        }
        a
    }
    let mut prev_start = 0; // the first run of the row above
    for y in 0..h {
        let row = &img[y * w..(y + 1) * w];
        let this_start = runs.len();
        let mut x = 0;
        while x < w {
            if row[x] == 0 {
                x += 1;
                continue;
            }
            let a = x;
            while x < w && row[x] != 0 {
                x += 1;
            }
            let id = runs.len();
            parent.push(id);
            // the runs above that touch [a − 1, x] (8-connected)
            for (r, &(_, c, d)) in runs.iter().enumerate().take(this_start).skip(prev_start) {
                if c <= x && d + 1 > a {
                    let (ra, rb) = (find(&mut parent, r), find(&mut parent, id));
                    if ra != rb {
                        parent[ra.max(rb)] = ra.min(rb);
                    }
                }
            }
            runs.push((y, a, x));
        }
        prev_start = this_start;
    }
    let mut size = vec![0usize; runs.len()];
    for (r, &(_, a, b)) in runs.iter().enumerate() {
        let root = find(&mut parent, r);
        size[root] += b - a;
    }
    for (r, &(y, a, b)) in runs.iter().enumerate() {
        let root = find(&mut parent, r);
        if (size[root] as f64) < least {
            img[y * w + a..y * w + b].iter_mut().for_each(|v| *v = 0);
        }
    }
}

/// OpenCV's `INTER_AREA` resize of `src` (`h × w`, uint8) down to `dh × dw` (both scales ≥ 1).
fn resize_area(src: &[u8], h: usize, w: usize, dh: usize, dw: usize) -> Vec<u8> {
    let (sx, sy) = (w as f64 / dw as f64, h as f64 / dh as f64);
    let (ix, iy) = (sx.round(), sy.round());
    if (sx - ix).abs() < f64::EPSILON && (sy - iy).abs() < f64::EPSILON {
        // the integer scale: the mean of each block (OpenCV's resizeAreaFast), rounded
        let (ix, iy) = (ix as usize, iy as usize);
        let area = (ix * iy) as u32;
        let mut out = vec![0u8; dh * dw];
        for dy in 0..dh {
            for dx in 0..dw {
                if (dx + 1) * ix <= w && (dy + 1) * iy <= h {
                    let mut s = 0u32;
                    for y in dy * iy..(dy + 1) * iy {
                        for x in dx * ix..(dx + 1) * ix {
                            s += src[y * w + x] as u32;
                        }
                    }
                    out[dy * dw + dx] = ((s + area / 2) / area) as u8;
                } else {
                    // a partial block at the border: the mean of the pixels inside
                    let mut s = 0u32;
                    let mut n = 0u32;
                    for y in dy * iy..((dy + 1) * iy).min(h) {
                        for x in dx * ix..((dx + 1) * ix).min(w) {
                            s += src[y * w + x] as u32;
                            n += 1;
                        }
                    }
                    out[dy * dw + dx] = (s as f32 / n.max(1) as f32).round_ties_even() as u8;
                }
            }
        }
        return out;
    }
    let xtab = area_tab(w, dw, sx);
    let ytab = area_tab(h, dh, sy);
    let mut out = vec![0u8; dh * dw];
    let mut buf = vec![0f32; dw];
    let mut sum = vec![0f32; dw];
    let mut prev: Option<usize> = None;
    for &(dy, sy_, beta) in &ytab {
        buf.iter_mut().for_each(|v| *v = 0.0);
        let row = &src[sy_ * w..(sy_ + 1) * w];
        for &(dx, sx_, alpha) in &xtab {
            buf[dx] += row[sx_] as f32 * alpha;
        }
        if prev != Some(dy) {
            if let Some(p) = prev {
                for (o, &s) in out[p * dw..(p + 1) * dw].iter_mut().zip(&sum) {
                    *o = s.round_ties_even().clamp(0.0, 255.0) as u8;
                }
            }
            for (s, &b) in sum.iter_mut().zip(&buf) {
                *s = beta * b;
            }
            prev = Some(dy);
        } else {
            for (s, &b) in sum.iter_mut().zip(&buf) {
                *s += beta * b;
            }
        }
    }
    if let Some(p) = prev {
        for (o, &s) in out[p * dw..(p + 1) * dw].iter_mut().zip(&sum) {
            *o = s.round_ties_even().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// OpenCV's `computeResizeAreaTab`: `(dst index, src index, weight)`.
fn area_tab(ssize: usize, dsize: usize, scale: f64) -> Vec<(usize, usize, f32)> {
    let mut tab = Vec::new();
    for dx in 0..dsize {
        let fsx1 = dx as f64 * scale;
        let fsx2 = fsx1 + scale;
        let cell = scale.min(ssize as f64 - fsx1);
        let sx2 = (fsx2.floor() as usize).min(ssize - 1);
        let sx1 = (fsx1.ceil() as usize).min(sx2);
        if sx1 as f64 - fsx1 > 1e-3 {
            tab.push((dx, sx1 - 1, ((sx1 as f64 - fsx1) / cell) as f32));
        }
        for sx in sx1..sx2 {
            tab.push((dx, sx, (1.0 / cell) as f32));
        }
        if fsx2 - sx2 as f64 > 1e-3 {
            let a = (fsx2 - sx2 as f64).min(1.0).min(cell) / cell;
            tab.push((dx, sx2, a as f32));
        }
    }
    tab
}

/// OpenCV's `INTER_LINEAR` resize of `src` (`h × w`, uint8) to `dh × dw`: 11-bit fixed-point
/// weights, the horizontal pass in integers, the vertical one as OpenCV's vector code.
fn resize_linear(src: &[u8], h: usize, w: usize, dh: usize, dw: usize) -> Vec<u8> {
    let tab = |ssize: usize, dsize: usize, clamp: bool| -> Vec<(isize, i32, i32)> {
        let scale = 1.0 / (dsize as f64 / ssize as f64);
        (0..dsize)
            .map(|d| {
                let mut f = ((d as f64 + 0.5) * scale - 0.5) as f32;
                let mut s = f.floor() as isize;
                f -= s as f32;
                if clamp && s < 0 {
                    f = 0.0;
                    s = 0;
                }
                if clamp && s >= ssize as isize - 1 {
                    f = 0.0;
                    s = ssize as isize - 1;
                }
                let a1 = (f * 2048.0).round_ties_even() as i32;
                let a0 = ((1.0 - f) * 2048.0).round_ties_even() as i32;
                (s, a0, a1)
            })
            .collect()
    };
    // along x the position is clamped to the image (its weight moves to the edge pixel);
    // along y it is not: the rows outside are the edge row (both weights on one row)
    let xt = tab(w, dw, true);
    let yt = tab(h, dh, false);
    let hrow = |y: usize| -> Vec<i32> {
        let r = &src[y * w..(y + 1) * w];
        xt.iter()
            .map(|&(s, a0, a1)| {
                let s = s as usize;
                let b = if s + 1 < w { r[s + 1] as i32 } else { 0 };
                r[s] as i32 * a0 + b * a1
            })
            .collect()
    };
    let mut out = vec![0u8; dh * dw];
    let row = |s: isize| s.clamp(0, h as isize - 1) as usize;
    for (dy, &(s, b0, b1)) in yt.iter().enumerate() {
        let r0 = hrow(row(s));
        let r1 = hrow(row(s + 1));
        for x in 0..dw {
            let v = (((r0[x] >> 4) * b0) >> 16) + (((r1[x] >> 4) * b1) >> 16);
            out[dy * dw + x] = ((v + 2) >> 2).clamp(0, 255) as u8;
        }
    }
    out
}

/// OpenCV's Gaussian kernel of `n` taps and `sigma` (`getGaussianKernel`, float).
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let n = (((sigma * 4.0 * 2.0 + 1.0).round_ties_even()) as usize) | 1;
    let s2 = -0.5 / (sigma * sigma);
    let c: Vec<f64> = (0..n)
        .map(|i| {
            let x = i as f64 - (n - 1) as f64 * 0.5;
            (s2 * x * x).exp()
        })
        .collect();
    let sum: f64 = c.iter().sum();
    c.iter().map(|v| (v / sum) as f32).collect()
}

/// `BORDER_REFLECT_101` index.
fn reflect101(i: isize, n: isize) -> usize {
    if n == 1 {
        return 0;
    }
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * n - 2 - i };
    }
    i as usize
}

/// The separable Gaussian blur of `src` (`h × w × cn` interleaved, float32),
/// `BORDER_REFLECT_101`, summed as OpenCV's vector code does: along a row the taps from the
/// left with fused multiply-adds; down a column the centre tap, then each symmetric pair's
/// sum fused in (the last `(w·cn) % 8` values of a row, OpenCV's scalar tail with 8-lane
/// vectors, without fusing).
fn gaussian_blur(src: &[f32], h: usize, w: usize, cn: usize, sigma: f64) -> Vec<f32> {
    let k = gaussian_kernel(sigma);
    let r = k.len() / 2;
    let (hi, wi) = (h as isize, w as isize);
    let n = w * cn;
    let mut tmp = vec![0f32; h * n];
    let mut pad = vec![0f32; (w + 2 * r) * cn];
    for y in 0..h {
        let row = &src[y * n..(y + 1) * n];
        for i in 0..w + 2 * r {
            let x = reflect101(i as isize - r as isize, wi);
            pad[i * cn..(i + 1) * cn].copy_from_slice(&row[x * cn..(x + 1) * cn]);
        }
        let t = &mut tmp[y * n..(y + 1) * n];
        for (i, &kk) in k.iter().enumerate() {
            t.iter_mut()
                .zip(&pad[i * cn..i * cn + n])
                .for_each(|(s, &v)| *s = fma32(v, kk, *s));
        }
    }
    let vec_end = n - n % 8;
    let mut out = vec![0f32; h * n];
    for y in 0..hi {
        let c = y as usize * n;
        let o = &mut out[c..c + n];
        o.iter_mut()
            .zip(&tmp[c..c + n])
            .for_each(|(s, &v)| *s = k[r] * v);
        for t in 1..=r {
            let (a, b) = (
                reflect101(y - t as isize, hi) * n,
                reflect101(y + t as isize, hi) * n,
            );
            let kk = k[r + t];
            for (x, s) in o.iter_mut().enumerate() {
                let pair = tmp[a + x] + tmp[b + x];
                *s = if x < vec_end {
                    fma32(kk, pair, *s)
                } else {
                    *s + kk * pair
                };
            }
        }
    }
    out
}

/// An RGB(A) frame, row-major `h × w × channels` uint8.
pub struct FrameView<'a> {
    pub data: &'a [u8],
    pub h: usize,
    pub w: usize,
    pub channels: usize,
}

/// `a·b + c` fused (one rounding: the product is exact in f64).
fn fma32(a: f32, b: f32, c: f32) -> f32 {
    (a as f64 * b as f64 + c as f64) as f32
}

/// `floor(x)` for |x| < 2^31 (without a libm call on baseline x86-64).
fn floor32(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// `x` rounded half to even for 0 ≤ x < 2^23 (the FPU's default rounding of `x + 2^23`).
fn rint_pos(x: f32) -> f32 {
    const MAGIC: f32 = 8_388_608.0;
    (x + MAGIC) - MAGIC
}

/// The frame's first three channels at `(x, y)` as `cv2.remap` (OpenCV 5, `INTER_LINEAR`,
/// `BORDER_REPLICATE`) computes them: float linear interpolation along x then y with fused
/// multiply-adds, rounded half to even.
pub fn sample_bilinear(f: &FrameView, x: f32, y: f32) -> [u8; 3] {
    let (fx0, fy0) = (floor32(x), floor32(y));
    let (ax, ay) = (x - fx0, y - fy0);
    let (x0, y0) = (fx0 as i64, fy0 as i64);
    let cx = |v: i64| v.clamp(0, f.w as i64 - 1) as usize;
    let cy = |v: i64| v.clamp(0, f.h as i64 - 1) as usize;
    let (xa, xb, ya, yb) = (cx(x0), cx(x0 + 1), cy(y0), cy(y0 + 1));
    let (ra, rb) = (ya * f.w, yb * f.w);
    let ch = f.channels;
    let (i00, i01, i10, i11) = (
        (ra + xa) * ch,
        (ra + xb) * ch,
        (rb + xa) * ch,
        (rb + xb) * ch,
    );
    let d = f.data;
    let mut out = [0u8; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let (p00, p01) = (d[i00 + c] as f32, d[i01 + c] as f32);
        let (p10, p11) = (d[i10 + c] as f32, d[i11 + c] as f32);
        let t = fma32(ax, p01 - p00, p00);
        let b = fma32(ax, p11 - p10, p10);
        *o = rint_pos(fma32(ay, b - t, t).clamp(0.0, 255.0)) as u8;
    }
    out
}

/// BT.601 chroma (Cr, Cb) of RGB without the offset (`occlusion._CHROMA`).
const CHROMA: [[f32; 3]; 2] = [[0.5, -0.418688, -0.081312], [-0.168736, -0.331264, 0.5]];

/// The colour model on the cells (`occlusion.ColourModel`).
pub struct Colour {
    pub mean: [Vec<f32>; 2],
    pub inv_sd: [Vec<f32>; 2],
    pub valid: Vec<f32>,
    pub probe: Vec<usize>,
}

/// Per level: the reference frame `h × w`, its face pixels and their grey weights, the
/// cells (`h2 × w2`, every 2nd pixel) with the face's inside `/ 255`, the blur's normaliser
/// and the mean's weights, and the cells' own pixels with their warp (three landmarks and
/// barycentric weights each, in increasing landmark order).
pub struct Geometry {
    pub h: usize,
    pub w: usize,
    pub pix: Vec<usize>,
    pub grey_weight: Vec<f32>,
    pub inside_u8: Vec<u8>,
    pub inside_255: Vec<f32>,
    pub inv_den: Option<Vec<f32>>,
    pub face_weight: Vec<f32>,
    pub sub_pix: Vec<usize>,
    pub sub_vert: Vec<[usize; 3]>,
    pub sub_weight: Vec<[f32; 3]>,
    pub colour: Option<Colour>,
}

impl Geometry {
    pub fn cells(&self) -> (usize, usize) {
        (self.h.div_ceil(2), self.w.div_ceil(2))
    }

    /// Checks the sizes and indices agree.
    pub fn validate(&self, n_points: usize) -> Result<(), String> {
        let (h2, w2) = self.cells();
        let n = self.h * self.w;
        if self.grey_weight.len() != self.pix.len() || self.inside_u8.len() != n {
            return Err("grey_weight / inside: sizes do not match the pixels".into());
        }
        if self.inside_255.len() != h2 * w2
            || self.face_weight.len() != h2 * w2
            || self.inv_den.as_ref().is_some_and(|d| d.len() != h2 * w2)
        {
            return Err(format!("the cells' arrays must have {h2}×{w2} values"));
        }
        if self.pix.iter().chain(&self.sub_pix).any(|&p| p >= n) {
            return Err(format!(
                "a pixel index outside the {}×{} frame",
                self.h, self.w
            ));
        }
        let m = self.sub_pix.len();
        if self.sub_vert.len() != m || self.sub_weight.len() != m {
            return Err("sub_vert / sub_weight: one row per cell pixel".into());
        }
        if self.sub_vert.iter().flatten().any(|&v| v >= n_points) {
            return Err(format!("sub_vert: a landmark index ≥ {n_points}"));
        }
        if let Some(c) = &self.colour {
            if c.mean.iter().chain(&c.inv_sd).any(|v| v.len() != m) || c.valid.len() != m {
                return Err("colour: one value per cell pixel".into());
            }
            if c.probe.is_empty() || c.probe.iter().any(|&p| p >= m) {
                return Err("colour: probe indices empty or out of range".into());
            }
        }
        Ok(())
    }
}

/// The tracker's settings (`OcclusionTracker`'s, resolved on the level).
pub struct Params {
    pub lo: f64,
    pub hi: f64,
    pub colour_lo: f64,
    pub colour_hi: f64,
    pub open: Option<Kernel>,
    pub motion: Option<Kernel>,
    pub close: Option<Kernel>,
    pub grow: Option<Kernel>,
    /// the smallest blob kept, in pixels (0: no blob filter)
    pub least: f64,
    pub confirm: bool,
    /// the Gaussian's σ on the cells (0: none)
    pub blur_sigma: f64,
    pub decay: f64,
}

/// The memory between frames.
#[derive(Default)]
pub struct State {
    prev: Option<Vec<f32>>,
    prev_u8: Vec<u8>,
    raw: Option<Vec<u8>>,
}

impl State {
    pub fn reset(&mut self) {
        *self = State::default();
    }
}

/// One frame's mask on the cells (`h2 × w2`, float32), the mean over the face's cells, and
/// the cells' pixels' frame positions (with the colour cue).
pub struct Output {
    pub mask: Vec<f32>,
    pub fraction: f64,
    pub positions: Option<Vec<[f32; 2]>>,
}

/// The cells' pixels' frame positions under the piecewise-affine warp onto `pts`.
pub fn positions(g: &Geometry, pts: &[[f32; 2]]) -> Vec<[f32; 2]> {
    g.sub_vert
        .iter()
        .zip(&g.sub_weight)
        .map(|(v, b)| {
            let mut x = 0f32;
            let mut y = 0f32;
            for k in 0..3 {
                x += b[k] * pts[v[k]][0];
                y += b[k] * pts[v[k]][1];
            }
            [x, y]
        })
        .collect()
}

/// Per cell pixel: the chroma distance of the frame at `pos` from the colour model
/// (`ColourModel.distance`).
pub fn colour_distance(c: &Colour, frame: &FrameView, pos: &[[f32; 2]]) -> Vec<f32> {
    let n = pos.len();
    let mut ch = [vec![0f32; n], vec![0f32; n]];
    for (i, p) in pos.iter().enumerate() {
        let px = sample_bilinear(frame, p[0], p[1]);
        let (r, g, b) = (px[0] as f32, px[1] as f32, px[2] as f32);
        for (k, chk) in ch.iter_mut().enumerate() {
            chk[i] = CHROMA[k][0] * r + CHROMA[k][1] * g + CHROMA[k][2] * b - c.mean[k][i];
        }
    }
    let mid = c.probe.len() / 2;
    for (chk, inv) in ch.iter_mut().zip(&c.inv_sd) {
        let mut v: Vec<f32> = c.probe.iter().map(|&p| chk[p]).collect();
        let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        let m = *m;
        for (x, &s) in chk.iter_mut().zip(inv) {
            *x = (*x - m) * s;
        }
    }
    (0..n)
        .map(|i| (ch[0][i] * ch[0][i] + ch[1][i] * ch[1][i]).sqrt() * c.valid[i])
        .collect()
}

/// One frame: `residual` (the fit's, the first `pix.len()` values used), its robust scale
/// `sigma`, the fitted landmarks `pts` and, for the colour cue, the frame.
pub fn update(
    g: &Geometry,
    p: &Params,
    st: &mut State,
    residual: &[f32],
    sigma: f64,
    pts: &[[f32; 2]],
    frame: Option<&FrameView>,
) -> Output {
    let (h, w) = (g.h, g.w);
    let (h2, w2) = g.cells();
    // 1. the grey score, scattered (truncated to uint8) into the reference frame
    let off = (p.lo * sigma) as f32;
    let gain = (255.0 / ((p.hi - p.lo) * sigma)) as f32;
    let mut u = vec![0u8; h * w];
    for ((&pi, &r), &gw) in g.pix.iter().zip(residual).zip(&g.grey_weight) {
        let a = ((r.abs() * gw - off) * gain).clamp(0.0, 255.0);
        u[pi] = a as u8;
    }
    // the colour cue on the cells' pixels, each standing for its 2×2 block
    let mut positions_out = None;
    if let (Some(c), Some(f)) = (&g.colour, frame) {
        let pos = positions(g, pts);
        let d = if f.channels >= 3 {
            colour_distance(c, f, &pos)
        } else {
            vec![0f32; pos.len()]
        };
        let coff = p.colour_lo as f32;
        let cgain = (255.0 / (p.colour_hi - p.colour_lo)) as f32;
        // (OpenCV: scattered into an image, dilated by a 2×2 square anchored at (0, 0), the
        // maximum taken, times the inside: each pixel has one cell pixel in its 2×2 window)
        for (&pi, &v) in g.sub_pix.iter().zip(&d) {
            let c = ((v - coff) * cgain).clamp(0.0, 255.0) as u8;
            let (y, x) = (pi / w, pi % w);
            for yy in y.saturating_sub(1)..=y {
                for xx in x.saturating_sub(1)..=x {
                    let q = yy * w + xx;
                    if g.inside_u8[q] != 0 && u[q] < c {
                        u[q] = c;
                    }
                }
            }
        }
        positions_out = Some(pos);
    }
    // 2. opened, gated in time, blobs filtered
    let mut img = match &p.open {
        Some(k) => morph(&morph(&u, h, w, k, false), h, w, k, true),
        None => u,
    };
    let same = st.prev.is_some();
    if p.confirm {
        match (&st.raw, same) {
            (Some(raw), true) => {
                let mut gate: Vec<u8> = raw
                    .iter()
                    .zip(&st.prev_u8)
                    .map(|(&a, &b)| a.max(b))
                    .collect();
                if let Some(k) = &p.motion {
                    gate = morph(&gate, h2, w2, k, true);
                }
                let full = half_up(&gate, h2, w2, h, w);
                st.raw = Some(pool(&img, h, w));
                img.iter_mut()
                    .zip(&full)
                    .for_each(|(a, &b)| *a = (*a).min(b));
            }
            _ => st.raw = Some(pool(&img, h, w)),
        }
    }
    if p.least > 0.0 {
        let count = img.iter().filter(|&&v| v > 0).count();
        if (count as f64) < p.least {
            img.iter_mut().for_each(|v| *v = 0);
        } else {
            drop_small_blobs(&mut img, h, w, p.least);
        }
    }
    let mut cells = pool(&img, h, w);
    // 3. the closing at half the cells' resolution, the growth
    if let Some(k) = &p.close {
        let (sh, sw) = (h2.div_ceil(2), w2.div_ceil(2));
        let small = resize_area(&cells, h2, w2, sh, sw);
        let small = morph(&morph(&small, sh, sw, k, true), sh, sw, k, false);
        let up = resize_linear(&small, sh, sw, h2, w2);
        cells
            .iter_mut()
            .zip(&up)
            .for_each(|(a, &b)| *a = (*a).max(b));
    }
    if let Some(k) = &p.grow {
        cells = morph(&cells, h2, w2, k, true);
    }
    let mut m: Vec<f32> = cells
        .iter()
        .zip(&g.inside_255)
        .map(|(&v, &s)| v as f32 * s)
        .collect();
    if p.blur_sigma > 0.0 {
        m = gaussian_blur(&m, h2, w2, 1, p.blur_sigma);
        if let Some(den) = &g.inv_den {
            m.iter_mut().zip(den).for_each(|(a, &d)| *a *= d);
        }
    }
    // 4. stable in time: a rising score at once, a falling one decays
    if let Some(prev) = &st.prev {
        let (d, e) = (p.decay as f32, (1.0 - p.decay) as f32);
        m.iter_mut()
            .zip(prev)
            .for_each(|(a, &b)| *a = (*a).max(d * b + e * *a));
    }
    if p.confirm {
        st.prev_u8 = m
            .iter()
            .map(|&v| (v * 255.0).abs().round_ties_even().min(255.0) as u8)
            .collect();
    }
    let fraction = m
        .iter()
        .zip(&g.face_weight)
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum();
    st.prev = Some(m.clone());
    Output {
        mask: m,
        fraction,
        positions: positions_out,
    }
}

/// Cells to pixels: pixel (x, y) ← cell (x / 2, y / 2) ([`upscale`] by 2).
fn half_up(cells: &[u8], h2: usize, w2: usize, h: usize, w: usize) -> Vec<u8> {
    upscale(cells, h2, w2, h, w, 2)
}

/// `src` (`sh × sw`) to `h × w`: pixel (x, y) ← source (x / f, y / f), bilinear in OpenCV's
/// fixed point (`cv2.warpAffine` with the `1 / f` matrix, `WARP_INVERSE_MAP`, `INTER_LINEAR`,
/// `BORDER_REPLICATE`; `f` a power of two ≤ 32, so the position's 1/32 is exact): weights
/// `(32 − fx)(32 − fy)·32 …` summing to 2^15, the sum rounded.
pub fn upscale(src: &[u8], sh: usize, sw: usize, h: usize, w: usize, f: usize) -> Vec<u8> {
    let step = 32 / f as u32;
    // the weights factor: (32 − fx)(32 − fy)·32 summed and rounded ≡ each source row
    // interpolated along x (weights summing to 32), then along y, `(Σ + 512) >> 10`
    let xs: Vec<(usize, usize, u32)> = (0..w)
        .map(|x| {
            (
                (x / f).min(sw - 1),
                (x / f + 1).min(sw - 1),
                step * (x % f) as u32,
            )
        })
        .collect();
    let rows: Vec<u32> = (0..sh)
        .flat_map(|r| {
            let row = &src[r * sw..(r + 1) * sw];
            xs.iter()
                .map(move |&(a, b, fx)| row[a] as u32 * (32 - fx) + row[b] as u32 * fx)
        })
        .collect();
    let mut out = vec![0u8; h * w];
    for (y, o) in out.chunks_exact_mut(w).enumerate() {
        let (ya, yb) = ((y / f).min(sh - 1), (y / f + 1).min(sh - 1));
        let fy = step * (y % f) as u32;
        let (ra, rb) = (&rows[ya * w..(ya + 1) * w], &rows[yb * w..(yb + 1) * w]);
        for ((v, &a), &b) in o.iter_mut().zip(ra).zip(rb) {
            *v = ((a * (32 - fy) + b * fy + 512) >> 10) as u8;
        }
    }
    out
}

/// The occlusion mask carried into the frame (`occlusion.to_frame`): each cell's pixel's
/// value `values[i]` put at `rint((pos_i − lo)·scale)` on a `sh × sw` grid (a later one
/// overwrites), with a hit count; both blurred by a Gaussian of σ `sigma`; the value over the
/// count where the count exceeds `min_count`, else 0.
#[allow(clippy::too_many_arguments)]
pub fn frame_mask(
    values: &[f32],
    pos: &[[f32; 2]],
    lo: [f64; 2],
    scale: f64,
    sh: usize,
    sw: usize,
    sigma: f64,
    min_count: f32,
) -> Vec<f32> {
    let mut both = vec![0f32; sh * sw * 2];
    for (&v, p) in values.iter().zip(pos) {
        let cx = ((p[0] as f64 - lo[0]) * scale).round_ties_even();
        let cy = ((p[1] as f64 - lo[1]) * scale).round_ties_even();
        if cx < 0.0 || cy < 0.0 || cx >= sw as f64 || cy >= sh as f64 {
            continue;
        }
        let q = (cy as usize * sw + cx as usize) * 2;
        both[q] = v;
        both[q + 1] = 1.0;
    }
    let b = gaussian_blur(&both, sh, sw, 2, sigma);
    b.chunks_exact(2)
        .map(|c| if c[1] > min_count { c[0] / c[1] } else { 0.0 })
        .collect()
}

/// `mask` (`mh × mw`, float32) at `(x, y)`, bilinear as OpenCV 5's `remap` (`INTER_LINEAR`,
/// `BORDER_CONSTANT` 0): the neighbours outside the mask are 0.
fn sample_mask(mask: &[f32], mh: usize, mw: usize, x: f32, y: f32) -> f32 {
    let (fx0, fy0) = (floor32(x), floor32(y));
    let (ax, ay) = (x - fx0, y - fy0);
    let (x0, y0) = (fx0 as i64, fy0 as i64);
    let at = |yy: i64, xx: i64| {
        if xx < 0 || yy < 0 || xx >= mw as i64 || yy >= mh as i64 {
            0.0
        } else {
            mask[yy as usize * mw + xx as usize]
        }
    };
    let (p00, p01, p10, p11) = (
        at(y0, x0),
        at(y0, x0 + 1),
        at(y0 + 1, x0),
        at(y0 + 1, x0 + 1),
    );
    let t = fma32(ax, p01 - p00, p00);
    let b = fma32(ax, p11 - p10, p10);
    fma32(ay, b - t, t)
}

/// The avatar's keep on its `h × w` texture grid from a frame mask (`FrameMask.keep_on_grid`):
/// at every `step`-th grid pixel (`hs × ws` of them, each a combination of three landmarks
/// `verts`/`weights` of `pts`) the mask sampled at `((x − origin)·scale)`, clipped to [0, 1],
/// `rint(|255 − 255 m|)`, brought back to `h × w` by [`upscale`].
#[allow(clippy::too_many_arguments)]
pub fn keep_grid(
    mask: &[f32],
    mh: usize,
    mw: usize,
    origin: [f64; 2],
    scale: f64,
    verts: &[[usize; 3]],
    weights: &[[f32; 3]],
    pts: &[[f32; 2]],
    hs: usize,
    ws: usize,
    h: usize,
    w: usize,
    step: usize,
) -> Vec<u8> {
    let small: Vec<u8> = verts
        .iter()
        .zip(weights)
        .map(|(v, b)| {
            let mut x = 0f32;
            let mut y = 0f32;
            for k in 0..3 {
                x += b[k] * pts[v[k]][0];
                y += b[k] * pts[v[k]][1];
            }
            let mx = ((x as f64 - origin[0]) * scale) as f32;
            let my = ((y as f64 - origin[1]) * scale) as f32;
            let m = sample_mask(mask, mh, mw, mx, my).clamp(0.0, 1.0);
            rint_pos(fma32(m, -255.0, 255.0).abs().min(255.0)) as u8
        })
        .collect();
    debug_assert_eq!(small.len(), hs * ws);
    upscale(&small, hs, ws, h, w, step)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dilation_and_erosion_follow_the_kernel_and_ignore_the_border() {
        let cross = Kernel::centred(&[0, 1, 0, 1, 1, 1, 0, 1, 0], 3, 3).unwrap();
        let mut img = vec![0u8; 25];
        img[12] = 9;
        let d = morph(&img, 5, 5, &cross, true);
        let want: Vec<usize> = vec![7, 11, 12, 13, 17];
        for (i, &v) in d.iter().enumerate() {
            assert_eq!(v, if want.contains(&i) { 9 } else { 0 }, "pixel {i}");
        }
        // erosion of the dilated cross by the cross: only the centre survives
        let e = morph(&d, 5, 5, &cross, false);
        assert_eq!(e.iter().filter(|&&v| v > 0).count(), 1);
        // a full image erodes to itself (outside ignored)
        assert!(morph(&[7u8; 9], 3, 3, &cross, false)
            .iter()
            .all(|&v| v == 7));
        // the 2×2 kernel anchored at (0, 0): each pixel takes its right and lower neighbours
        let k2 = Kernel::new(&[1, 1, 1, 1], 2, 2, 0, 0).unwrap();
        let d2 = morph(&img, 5, 5, &k2, true);
        let hits: Vec<usize> = (0..25).filter(|&i| d2[i] > 0).collect();
        assert_eq!(hits, vec![6, 7, 11, 12]);
    }

    #[test]
    fn pool_is_the_max_of_three_by_three_around_even_pixels() {
        let (h, w) = (5, 6);
        let img: Vec<u8> = (0..(h * w) as u8).collect();
        let c = pool(&img, h, w);
        assert_eq!(c.len(), 3 * 3);
        // cell (1, 1): pixels rows 1..=3, cols 1..=3: max at (3, 3) = 21
        assert_eq!(c[4], 21);
        // cell (0, 2): rows 0..=1, cols 3..=5: max at (1, 5) = 11
        assert_eq!(c[2], 11);
    }

    #[test]
    fn small_blobs_go_large_ones_stay() {
        let (h, w) = (6, 6);
        let mut img = vec![0u8; 36];
        img[0] = 5; // one pixel
        for &p in &[21, 22, 27, 28, 35] {
            img[p] = 7; // five pixels, 8-connected (35 touches 28 diagonally)
        }
        drop_small_blobs(&mut img, h, w, 3.0);
        assert_eq!(img[0], 0);
        assert!([21, 22, 27, 28, 35].iter().all(|&p| img[p] == 7));
    }

    #[test]
    fn gaussian_keeps_a_constant_and_sums_to_one() {
        let k = gaussian_kernel(0.75);
        assert_eq!(k.len(), 7);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let b = gaussian_blur(&[0.5f32; 20], 4, 5, 1, 0.75);
        assert!(b.iter().all(|&v| (v - 0.5).abs() < 1e-6));
    }

    #[test]
    fn bilinear_sampling_is_exact_on_pixels_and_halfway_between() {
        let data: Vec<u8> = vec![10, 0, 0, 20, 0, 0, 30, 0, 0, 41, 0, 0];
        let f = FrameView {
            data: &data,
            h: 2,
            w: 2,
            channels: 3,
        };
        assert_eq!(sample_bilinear(&f, 1.0, 1.0)[0], 41);
        assert_eq!(sample_bilinear(&f, 0.5, 0.0)[0], 15);
        assert_eq!(sample_bilinear(&f, 0.5, 0.5)[0], 25); // (10 + 20 + 30 + 41) / 4 = 25.25
        assert_eq!(sample_bilinear(&f, 0.25, 0.0)[0], 12); // 12.5, half to even
        assert_eq!(sample_bilinear(&f, -3.0, 7.0)[0], 30); // replicated border
    }

    #[test]
    fn resizes_keep_a_constant_image() {
        let img = vec![77u8; 59 * 60];
        assert!(resize_area(&img, 59, 60, 30, 30).iter().all(|&v| v == 77));
        assert!(resize_linear(&[77u8; 900], 30, 30, 59, 60)
            .iter()
            .all(|&v| v == 77));
        let img2 = vec![40u8; 16];
        assert!(resize_area(&img2, 4, 4, 2, 2).iter().all(|&v| v == 40));
    }

    #[test]
    fn half_up_interpolates_cells() {
        let cells = vec![0u8, 10, 20, 30];
        let full = half_up(&cells, 2, 2, 4, 4);
        assert_eq!(full[0], 0);
        assert_eq!(full[1], 5);
        assert_eq!(full[2], 10);
        assert_eq!(full[3], 10); // replicated
        assert_eq!(full[5], 15);
        assert_eq!(full[15], 30);
    }
}
