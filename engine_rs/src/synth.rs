//! Clone-mode texture synthesis (paper Eq. 14–15 on the streaming path),
//! the per-frame arithmetic of `pyengine.avatar.transfer.Avatar._fast` for
//! one component in plain Rust, so the Python layer can run all five with
//! the GIL released:
//!
//! 1. sample the source frame at the component's probe pixels (positions =
//!    barycentric combinations of three landmarks; edge-clamped bilinear),
//!    `t` (3 values per pixel, RGB);
//! 2. `λ_I = P t − o` (P: A_Iᵀ or its least-squares version on the probe
//!    pixels, o = P ā_I);
//! 3. Eq. 15, `λ_O = M λ_I`, and Eq. 14 on the component's box of the
//!    canonical grid: `x = [λ_O; 1] · R` (R: the target's eigentextures and
//!    mean, RGB, on the box pixels that have a texture, `rows`; every other
//!    box value is 0 and every alpha 255), clipped above at 255;
//! 4. the premultiplied texture `round(max(x, 0) · α)` (α per channel: W_c
//!    for RGB, `rint(255 W_c)/255` for alpha), rounded half to even and
//!    saturated like OpenCV's `saturate_cast<uchar>`.
//!
//! The matrices are registered once ([`CloneComponent`]); [`CloneComponent::run`]
//! allocates only its outputs.
//!
//! [`CloneComponent::pack`] stores the eigentexture rows of `rebuild` (not
//! its mean row) as int16 with one scale per row
//! (`q = round(v / s)`, `s = max |v| / 32767`), the mean row as float32: the
//! per-frame stream through memory is half the float32 one (issue 14: at
//! 1080p the synthesis is mostly that stream), and each value is within
//! `s / 2` of the float32 one (relative to the row's largest value 1.5e-5,
//! ~30× finer than float16's 2⁻¹¹); the scale goes into the row's
//! coefficient, so the inner loop is one int16 → float32 conversion, a
//! multiply and an add, which the compiler vectorises. The projector stays
//! float32: λ_I sums tens of thousands of its products, where int16 steps
//! added up to 0.2 % of λ.

/// An RGB(A) uint8 image, row-major, `channels` 3 or 4 (only RGB is read).
#[derive(Clone, Copy, Debug)]
pub struct Image<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub channels: usize,
}

/// One component's registered matrices (see the module docs).
#[derive(Clone, Debug)]
pub struct CloneComponent {
    pub box_h: usize,
    pub box_w: usize,
    /// Per probe pixel: three landmark indices (< `n_points`) and weights.
    pub probe_vertices: Vec<[u32; 3]>,
    pub probe_weights: Vec<[f32; 3]>,
    /// `k_i` rows of `3 · n_probe` (row-major).
    pub project: Vec<f32>,
    /// `k_i`.
    pub offset: Vec<f64>,
    /// `k_o` rows of `k_i`.
    pub texture_map: Vec<f64>,
    /// Box pixels (row-major index) with a texture, strictly increasing.
    pub rows: Vec<u32>,
    /// `k_o + 1` rows of `3 · rows.len()` (RGB of those pixels; the last row is the mean).
    pub rebuild: Vec<f32>,
    /// `[hard edges, blended]`, each `box_h · box_w · 4`.
    pub alpha: [Vec<f32>; 2],
    /// `rebuild` packed by [`CloneComponent::pack`] (then `rebuild` is empty), or `None`: the
    /// float32 matrix above is used as it is.
    pub packed: Option<Packed>,
}

/// int16 rows with one float32 scale each (see the module docs).
#[derive(Clone, Debug, Default)]
pub struct QuantRows {
    pub values: Vec<i16>,
    pub scale: Vec<f32>,
    pub cols: usize,
}

impl QuantRows {
    /// `data`: `rows` rows of `cols` values, row-major.
    pub fn new(data: &[f32], cols: usize) -> QuantRows {
        let rows = data.len().checked_div(cols).unwrap_or(0);
        let mut values = Vec::with_capacity(rows * cols);
        let mut scale = Vec::with_capacity(rows);
        for row in data.chunks_exact(cols.max(1)).take(rows) {
            let peak = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let s = if peak > 0.0 && peak.is_finite() {
                peak / 32767.0
            } else {
                1.0
            };
            let inv = 1.0 / s as f64;
            values.extend(
                row.iter()
                    .map(|&v| (v as f64 * inv).round().clamp(-32767.0, 32767.0) as i16),
            );
            scale.push(s);
        }
        QuantRows {
            values,
            scale,
            cols,
        }
    }

    pub fn row(&self, k: usize) -> &[i16] {
        &self.values[k * self.cols..(k + 1) * self.cols]
    }

    /// The value row `k`, column `j` stands for.
    pub fn get(&self, k: usize, j: usize) -> f32 {
        self.values[k * self.cols + j] as f32 * self.scale[k]
    }
}

/// A component's per-frame matrices as [`CloneComponent::pack`] stores them.
#[derive(Clone, Debug, Default)]
pub struct Packed {
    /// `rebuild`'s first `k_o` rows (the eigentextures).
    pub modes: QuantRows,
    /// `rebuild`'s last row (the mean), float32.
    pub mean: Vec<f32>,
}

/// What [`CloneComponent::run`] returns.
#[derive(Clone, Debug, Default)]
pub struct CloneOutput {
    /// Premultiplied RGBA, `box_h · box_w · 4`.
    pub texture: Vec<u8>,
    /// Eq. 14 on the box (clipped above at 255, not below), `box_h · box_w · 4`.
    pub box_values: Vec<f32>,
    /// The probe samples, `3 · n_probe`.
    pub samples: Vec<f32>,
    /// `λ_I`, `k_i`.
    pub lambda: Vec<f64>,
}

/// Columns per block of Eq. 14's accumulation (the block of `x` stays in L1).
const BLOCK: usize = 2048;

/// Edge-clamped bilinear sample of `img`'s RGB at `(x, y)`.
#[inline(always)]
fn bilinear(img: &Image<'_>, x: f64, y: f64, out: &mut [f32]) {
    let (w, h, ch) = (img.width, img.height, img.channels);
    let x = if x.is_nan() {
        0.0
    } else {
        x.clamp(0.0, (w - 1) as f64)
    };
    let y = if y.is_nan() {
        0.0
    } else {
        y.clamp(0.0, (h - 1) as f64)
    };
    // (via i32: x, y are clamped to the frame, NaN mapped to 0 above, and f64 -> i32 is one
    // instruction where f64 -> usize is a branchy sequence; frames are far below 2^31 pixels)
    let x0 = (x as i32 as usize).min(w.saturating_sub(2));
    let y0 = (y as i32 as usize).min(h.saturating_sub(2));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let i = (y0 * w + x0) * ch;
    let dx = if w > 1 { ch } else { 0 };
    let dy = if h > 1 { w * ch } else { 0 };
    // one bounds check for the whole 2x2 footprint
    let last = i + dy + dx + 2;
    assert!(last < img.data.len(), "bilinear footprint out of the frame");
    let d = &img.data[i..=last];
    for (c, o) in out.iter_mut().enumerate().take(3) {
        let p00 = d[c] as f32;
        let p01 = d[dx + c] as f32;
        let p10 = d[dy + c] as f32;
        let p11 = d[dy + dx + c] as f32;
        let top = p00 + (p01 - p00) * fx;
        let bot = p10 + (p11 - p10) * fx;
        *o = top + (bot - top) * fy;
    }
}

/// `Σ row · t` with 8 partial sums in float32 blocks of 256, added in float64.
#[inline(always)]
fn dot_blocks(row: &[f32], t: &[f32]) -> f64 {
    let mut acc = 0f64;
    for (rc, tc) in row.chunks(256).zip(t.chunks(256)) {
        let mut part = [0f32; 8];
        let mut ri = rc.chunks_exact(8);
        let mut ti = tc.chunks_exact(8);
        for (r8, t8) in (&mut ri).zip(&mut ti) {
            for l in 0..8 {
                part[l] += r8[l] * t8[l];
            }
        }
        let mut s: f64 = part.iter().map(|&p| p as f64).sum();
        for (r, t) in ri.remainder().iter().zip(ti.remainder()) {
            s += (*r as f64) * (*t as f64);
        }
        acc += s;
    }
    acc
}

/// OpenCV's `saturate_cast<uchar>(float)`: round half to even, saturate (the
/// definition [`saturate_u8_lanes`] is held to).
#[cfg(test)]
fn saturate_u8(v: f32) -> u8 {
    // clamp first (NaN stays NaN, and `as u8` maps it to 0); then adding and
    // subtracting 2^23 rounds to an integer in the default rounding mode,
    // half to even, without a libm call
    const MAGIC: f32 = 8_388_608.0;
    let v = v.clamp(0.0, 255.0);
    ((v + MAGIC) - MAGIC) as u8
}

/// [`saturate_u8`] in a form the compiler vectorises: `max` maps NaN to 0
/// (as `clamp` then `as u8` do), and the rounded value, an integer in
/// 0..=255, converts exactly by truncation.
#[inline(always)]
#[allow(clippy::manual_clamp)] // (clamp keeps NaN, where `max` maps it to 0, as wanted here)
fn saturate_u8_lanes(v: f32) -> u8 {
    const MAGIC: f32 = 8_388_608.0;
    let v = v.max(0.0).min(255.0);
    // SAFETY: v is finite and in 0..=255, so the rounded value fits an i32.
    unsafe { ((v + MAGIC) - MAGIC).to_int_unchecked::<i32>() as u8 }
}

impl CloneComponent {
    pub fn n_probe(&self) -> usize {
        self.probe_vertices.len()
    }
    pub fn k_in(&self) -> usize {
        self.offset.len()
    }
    pub fn k_out(&self) -> usize {
        self.texture_map.len() / self.k_in().max(1)
    }
    pub fn box_len(&self) -> usize {
        self.box_h * self.box_w * 4
    }

    /// Check the sizes agree with each other and with `n_points` landmarks.
    pub fn validate(&self, n_points: usize) -> Result<(), String> {
        let (np, ki, n) = (self.n_probe(), self.k_in(), self.box_len());
        if self.probe_weights.len() != np {
            return Err(format!(
                "{} probe weights for {np} probe pixels",
                self.probe_weights.len()
            ));
        }
        if let Some(v) = self
            .probe_vertices
            .iter()
            .flatten()
            .find(|&&v| v as usize >= n_points)
        {
            return Err(format!("probe vertex {v} out of range 0..{n_points}"));
        }
        if ki == 0 || self.project.len() != ki * 3 * np {
            return Err(format!(
                "projector has {} values, not {ki} x {}",
                self.project.len(),
                3 * np
            ));
        }
        if self.texture_map.len() != self.k_out() * ki || self.k_out() == 0 {
            return Err(format!(
                "texture map has {} values, not a multiple of {ki}",
                self.texture_map.len()
            ));
        }
        let m = 3 * self.rows.len();
        if self.rebuild.len() != (self.k_out() + 1) * m {
            return Err(format!(
                "rebuild matrix has {} values, not {} x {m}",
                self.rebuild.len(),
                self.k_out() + 1
            ));
        }
        if self.rows.windows(2).any(|w| w[0] >= w[1])
            || self.rows.last().is_some_and(|&r| r as usize >= n / 4)
        {
            return Err(format!(
                "rows are not increasing box pixels below {}",
                n / 4
            ));
        }
        if self.alpha.iter().any(|a| a.len() != n) {
            return Err(format!("alpha factors are not {n} values"));
        }
        Ok(())
    }

    /// Pack `rebuild`'s eigentexture rows as int16 (see the module docs); call after
    /// [`CloneComponent::validate`]. The float32 `rebuild` is dropped.
    pub fn pack(mut self) -> CloneComponent {
        let m = 3 * self.rows.len();
        let ko = self.k_out();
        let packed = Packed {
            modes: QuantRows::new(&self.rebuild[..ko * m], m),
            mean: self.rebuild[ko * m..].to_vec(),
        };
        self.rebuild = Vec::new();
        self.packed = Some(packed);
        self
    }

    /// Bytes of the registered matrices (the float32 ones or the packed ones).
    pub fn matrix_bytes(&self) -> usize {
        let packed = self.packed.as_ref().map_or(0, |p| {
            2 * p.modes.values.len() + 4 * (p.modes.scale.len() + p.mean.len())
        });
        4 * (self.project.len() + self.rebuild.len()) + packed
    }

    /// One frame: `points` are the frame's landmarks (`x, y` pairs, frame
    /// pixels); `blend` picks the blended alpha (Eq. 17) or the hard one.
    ///
    /// On an x86-64 CPU with AVX2 the same arithmetic is compiled for AVX2's
    /// 8-lane registers ([`CloneComponent::run_portable`] is the baseline
    /// build): the same operations in the same order, no fused multiply-adds
    /// (Rust never contracts them), so the outputs are bit-identical
    /// (`avx2_matches_portable`).
    pub fn run(&self, frame: &Image<'_>, points: &[f64], blend: bool) -> CloneOutput {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2, checked just above.
                return unsafe { self.run_avx2(frame, points, blend) };
            }
        }
        self.run_portable(frame, points, blend)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, frame: &Image<'_>, points: &[f64], blend: bool) -> CloneOutput {
        self.run_body(frame, points, blend)
    }

    /// [`CloneComponent::run`] built for the target's baseline instruction set.
    pub fn run_portable(&self, frame: &Image<'_>, points: &[f64], blend: bool) -> CloneOutput {
        self.run_body(frame, points, blend)
    }

    #[inline(always)]
    fn run_body(&self, frame: &Image<'_>, points: &[f64], blend: bool) -> CloneOutput {
        let np = self.n_probe();
        let mut samples = vec![0f32; 3 * np];
        for ((v, w), out) in self
            .probe_vertices
            .iter()
            .zip(&self.probe_weights)
            .zip(samples.chunks_exact_mut(3))
        {
            let mut x = 0.0;
            let mut y = 0.0;
            for k in 0..3 {
                let i = v[k] as usize;
                x += w[k] as f64 * points[2 * i];
                y += w[k] as f64 * points[2 * i + 1];
            }
            bilinear(frame, x, y, out);
        }
        // λ_I = P t − o (a plain loop, not an iterator's `collect`: that is a function of its own,
        // which the AVX2 build would not inline, and these are most of the multiply-adds)
        let m = 3 * np;
        let mut lambda: Vec<f64> = Vec::with_capacity(self.k_in());
        for i in 0..self.k_in() {
            lambda.push(dot_blocks(&self.project[i * m..(i + 1) * m], &samples) - self.offset[i]);
        }
        // Eq. 15 and the mean row's 1
        let (ki, ko) = (self.k_in(), self.k_out());
        let mut coef: Vec<f32> = (0..ko)
            .map(|o| {
                let row = &self.texture_map[o * ki..(o + 1) * ki];
                row.iter().zip(&lambda).map(|(a, b)| a * b).sum::<f64>() as f32
            })
            .collect();
        coef.push(1.0);
        // Eq. 14 on the textured pixels' RGB, blocked over columns
        let m = 3 * self.rows.len();
        let mut y = vec![0f32; m];
        let mut start = 0;
        while start < m {
            let end = (start + BLOCK).min(m);
            let yb = &mut y[start..end];
            match &self.packed {
                Some(p) => {
                    for (o, &c) in coef[..ko].iter().enumerate() {
                        let c = c * p.modes.scale[o];
                        let rb = &p.modes.row(o)[start..end];
                        for (yv, &q) in yb.iter_mut().zip(rb) {
                            *yv += c * q as f32;
                        }
                    }
                    for (yv, r) in yb.iter_mut().zip(&p.mean[start..end]) {
                        *yv += r;
                    }
                }
                None => {
                    for (o, &c) in coef.iter().enumerate() {
                        let rb = &self.rebuild[o * m + start..o * m + end];
                        for (yv, r) in yb.iter_mut().zip(rb) {
                            *yv += c * r;
                        }
                    }
                }
            }
            start = end;
        }
        // the box: 0 and alpha 255 everywhere, the textured pixels' RGB clipped at 255
        let n = self.box_len();
        let mut x: Vec<f32> = [0.0, 0.0, 0.0, 255.0].repeat(n / 4);
        for (&r, v) in self.rows.iter().zip(y.chunks_exact(3)) {
            let px = &mut x[4 * r as usize..4 * r as usize + 3];
            for (d, s) in px.iter_mut().zip(v) {
                *d = s.min(255.0);
            }
        }
        let alpha = &self.alpha[blend as usize];
        let texture: Vec<u8> = x
            .iter()
            .zip(alpha)
            .map(|(&v, &a)| saturate_u8_lanes(v * a))
            .collect();
        CloneOutput {
            texture,
            box_values: x,
            samples,
            lambda,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-pixel box, one probe pixel, one mode: every step by hand.
    #[test]
    fn one_pixel_by_hand() {
        // 3x2 RGB frame, the probe at the centroid of landmarks (0,0),(2,0),(0,1)·… = (2/3, 1/3)
        let data: Vec<u8> = vec![
            10, 20, 30, 40, 50, 60, 70, 80, 90, //
            100, 110, 120, 130, 140, 150, 160, 170, 180,
        ];
        let img = Image {
            data: &data,
            width: 3,
            height: 2,
            channels: 3,
        };
        let pts = [0.0, 0.0, 2.0, 0.0, 0.0, 1.0];
        let comp = CloneComponent {
            box_h: 1,
            box_w: 2,
            probe_vertices: vec![[0, 1, 2]],
            probe_weights: vec![[1.0 / 3.0; 3]],
            project: vec![1.0, 0.0, 0.5],
            offset: vec![2.0],
            texture_map: vec![2.0],
            rows: vec![0, 1],
            rebuild: vec![
                1.0, -1.0, 0.5, 100.0, 0.0, 0.0, //
                10.0, 20.0, 30.0, 250.0, 0.0, 5.0,
            ],
            alpha: [
                vec![1.0; 8],
                vec![0.5, 0.5, 0.5, 128.0 / 255.0, 1.0, 1.0, 1.0, 1.0],
            ],
            packed: None,
        };
        comp.validate(3).unwrap();
        let out = comp.run(&img, &pts, true);
        // bilinear at (2/3, 1/3)
        let (fx, fy) = (2.0f64 / 3.0, 1.0f64 / 3.0);
        let want_t: Vec<f64> = (0..3)
            .map(|c| {
                let at = |x: usize, y: usize| data[(y * 3 + x) * 3 + c] as f64;
                let top = at(0, 0) + (at(1, 0) - at(0, 0)) * fx;
                let bot = at(0, 1) + (at(1, 1) - at(0, 1)) * fx;
                top + (bot - top) * fy
            })
            .collect();
        for (got, want) in out.samples.iter().zip(&want_t) {
            assert!((*got as f64 - want).abs() < 1e-4);
        }
        let lam = want_t[0] + 0.5 * want_t[2] - 2.0;
        assert!((out.lambda[0] - lam).abs() < 1e-3);
        let c = 2.0 * lam;
        let row0 = [1.0, -1.0, 0.5, 0.0, 100.0, 0.0, 0.0, 0.0];
        let mean = [10.0, 20.0, 30.0, 255.0, 250.0, 0.0, 5.0, 255.0];
        for p in 0..8 {
            let x = (c * row0[p] + mean[p]).min(255.0);
            assert!((out.box_values[p] as f64 - x).abs() < 1e-2, "box {p}");
            let a = comp.alpha[1][p] as f64;
            let want = (x.max(0.0) * a).round().min(255.0);
            assert!((out.texture[p] as f64 - want).abs() <= 1.0, "texture {p}");
        }
        // the second pixel's red saturates at 255 (100 c + 250 > 255)
        assert_eq!(out.box_values[4], 255.0);
        assert_eq!(out.texture[4], 255);
    }

    /// A component with random matrices of a realistic spread.
    fn random_component(seed: u64) -> (CloneComponent, Vec<u8>, Vec<f64>) {
        let mut state = seed;
        let mut rnd = move || {
            // xorshift64*: uniform in [0, 1)
            state ^= state >> 12;
            state ^= state << 25;
            state ^= state >> 27;
            (state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
        };
        let (w, h) = (40usize, 30usize);
        let frame: Vec<u8> = (0..w * h * 3).map(|_| (rnd() * 255.0) as u8).collect();
        let pts: Vec<f64> = (0..6)
            .map(|k| {
                if k % 2 == 0 {
                    5.0 + 30.0 * rnd()
                } else {
                    5.0 + 20.0 * rnd()
                }
            })
            .collect();
        let np = 50;
        let (bh, bw) = (6usize, 7usize);
        let rows: Vec<u32> = (0..(bh * bw) as u32).filter(|r| r % 5 != 0).collect();
        let (ki, ko) = (4, 5);
        let m = 3 * rows.len();
        let mut rebuild: Vec<f32> = (0..ko * m).map(|_| (rnd() as f32 - 0.5) * 0.2).collect();
        rebuild.extend((0..m).map(|_| 40.0 + 180.0 * rnd() as f32));
        let comp = CloneComponent {
            box_h: bh,
            box_w: bw,
            probe_vertices: (0..np).map(|_| [0, 1, 2]).collect(),
            probe_weights: (0..np)
                .map(|_| {
                    let (a, b) = (rnd() as f32 * 0.5, rnd() as f32 * 0.5);
                    [a, b, 1.0 - a - b]
                })
                .collect(),
            project: (0..ki * 3 * np)
                .map(|_| (rnd() as f32 - 0.5) * 0.1)
                .collect(),
            offset: (0..ki).map(|_| rnd() * 10.0).collect(),
            texture_map: (0..ko * ki).map(|_| (rnd() - 0.5) * 40.0).collect(),
            rows,
            rebuild,
            alpha: [
                (0..bh * bw * 4).map(|_| rnd() as f32).collect(),
                (0..bh * bw * 4).map(|_| rnd() as f32).collect(),
            ],
            packed: None,
        };
        comp.validate(3).unwrap();
        (comp, frame, pts)
    }

    /// [`random_component`]'s 40 x 30 RGB frame as an [`Image`].
    fn test_image(frame: &[u8]) -> Image<'_> {
        Image {
            data: frame,
            width: 40,
            height: 30,
            channels: 3,
        }
    }

    #[test]
    fn quant_rows_are_within_half_a_step() {
        let data: Vec<f32> = (0..300)
            .map(|k| ((k * 37 % 101) as f32 - 50.0) * 0.013)
            .collect();
        let q = QuantRows::new(&data, 100);
        assert_eq!(q.scale.len(), 3);
        for k in 0..3 {
            let row = &data[k * 100..(k + 1) * 100];
            let peak = row.iter().fold(0f32, |a, v| a.max(v.abs()));
            assert!((q.scale[k] - peak / 32767.0).abs() <= 1e-12);
            assert!(q.row(k).iter().any(|v| v.unsigned_abs() == 32767));
            for (j, &v) in row.iter().enumerate() {
                // (half a step, and float32 rounding of the product)
                assert!(
                    (q.get(k, j) - v).abs() <= 0.5 * q.scale[k] + 2e-7 * v.abs(),
                    "{k} {j}"
                );
            }
        }
        // a row of zeros stays zeros
        let z = QuantRows::new(&[0.0; 8], 4);
        assert!(z.values.iter().all(|&v| v == 0));
    }

    /// The packed matrices give Eq. 14–15 within the bound their steps allow.
    #[test]
    fn packed_matches_float32_within_its_steps() {
        for seed in 1..6u64 {
            let (comp, frame, pts) = random_component(seed);
            let img = test_image(&frame);
            let a = comp.run(&img, &pts, true);
            let packed = comp.clone().pack();
            assert!(packed.rebuild.is_empty() && packed.project == comp.project);
            assert!(packed.matrix_bytes() < comp.matrix_bytes());
            let b = packed.run(&img, &pts, true);
            assert_eq!(a.samples, b.samples);
            let p = packed.packed.as_ref().unwrap();
            assert_eq!(a.lambda, b.lambda); // (the projector is not packed)
                                            // the box: |Δx| <= Σ_o |c_o| · step_o / 2
            let ko = comp.k_out();
            let m = 3 * comp.rows.len();
            let coef: Vec<f64> = (0..ko)
                .map(|o| {
                    (0..comp.k_in())
                        .map(|i| comp.texture_map[o * comp.k_in() + i] * b.lambda[i])
                        .sum()
                })
                .collect();
            for (j, &r) in comp.rows.iter().enumerate() {
                for ch in 0..3 {
                    let col = 3 * j + ch;
                    let exact: f64 = (0..ko)
                        .map(|o| coef[o] * comp.rebuild[o * m + col] as f64)
                        .sum::<f64>()
                        + comp.rebuild[ko * m + col] as f64;
                    let bound: f64 = (0..ko)
                        .map(|o| coef[o].abs() * p.modes.scale[o] as f64 / 2.0)
                        .sum::<f64>()
                        + 1e-3;
                    let got = b.box_values[4 * r as usize + ch] as f64;
                    assert!(
                        (got - exact.min(255.0)).abs() <= bound,
                        "seed {seed} px {r}"
                    );
                }
            }
            for (ta, tb) in a.texture.iter().zip(&b.texture) {
                assert!(ta.abs_diff(*tb) <= 1);
            }
        }
    }

    /// The AVX2 build and the baseline build give the same bits, float32 and packed.
    #[test]
    fn avx2_matches_portable() {
        for seed in 1..6u64 {
            let (comp, frame, pts) = random_component(seed);
            let img = test_image(&frame);
            for c in [comp.clone(), comp.pack()] {
                for blend in [false, true] {
                    let a = c.run(&img, &pts, blend);
                    let b = c.run_portable(&img, &pts, blend);
                    assert_eq!(a.samples, b.samples, "seed {seed}");
                    assert_eq!(a.lambda, b.lambda, "seed {seed}");
                    assert_eq!(a.box_values, b.box_values, "seed {seed}");
                    assert_eq!(a.texture, b.texture, "seed {seed}");
                }
            }
        }
    }

    /// The vectorisable rounding is OpenCV's on every float32 in and around 0..=255
    /// (each half step and its neighbours), the infinities and NaN.
    #[test]
    fn saturate_lanes_match_the_definition() {
        let mut vals = vec![
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            -0.0,
            1e30,
            -1e30,
        ];
        for k in -20..=1100 {
            let v = k as f32 * 0.25;
            vals.extend([
                v,
                f32::from_bits(v.to_bits() + 1),
                f32::from_bits(v.to_bits().max(1) - 1),
            ]);
        }
        for v in vals {
            assert_eq!(saturate_u8_lanes(v), saturate_u8(v), "{v:e}");
        }
    }

    #[test]
    fn saturate_rounds_half_to_even() {
        assert_eq!(saturate_u8(2.5), 2);
        assert_eq!(saturate_u8(3.5), 4);
        assert_eq!(saturate_u8(-3.0), 0);
        assert_eq!(saturate_u8(300.0), 255);
        assert_eq!(saturate_u8(f32::NAN), 0);
    }
}
