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
#[inline]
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

/// OpenCV's `saturate_cast<uchar>(float)`: round half to even, saturate.
#[inline(always)]
fn saturate_u8(v: f32) -> u8 {
    // clamp first (NaN stays NaN, and `as u8` maps it to 0); then adding and
    // subtracting 2^23 rounds to an integer in the default rounding mode,
    // half to even, without a libm call
    const MAGIC: f32 = 8_388_608.0;
    let v = v.clamp(0.0, 255.0);
    ((v + MAGIC) - MAGIC) as u8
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

    /// One frame: `points` are the frame's landmarks (`x, y` pairs, frame
    /// pixels); `blend` picks the blended alpha (Eq. 17) or the hard one.
    pub fn run(&self, frame: &Image<'_>, points: &[f64], blend: bool) -> CloneOutput {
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
        // λ_I = P t − o
        let m = 3 * np;
        let lambda: Vec<f64> = (0..self.k_in())
            .map(|i| {
                let row = &self.project[i * m..(i + 1) * m];
                // 8 partial sums in f32 blocks of 256, added in f64
                let mut acc = 0f64;
                for (rc, tc) in row.chunks(256).zip(samples.chunks(256)) {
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
                acc - self.offset[i]
            })
            .collect();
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
            for (o, &c) in coef.iter().enumerate() {
                let rb = &self.rebuild[o * m + start..o * m + end];
                for (yv, r) in yb.iter_mut().zip(rb) {
                    *yv += c * r;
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
            .map(|(&v, &a)| saturate_u8(v * a))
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

    #[test]
    fn saturate_rounds_half_to_even() {
        assert_eq!(saturate_u8(2.5), 2);
        assert_eq!(saturate_u8(3.5), 4);
        assert_eq!(saturate_u8(-3.0), 0);
        assert_eq!(saturate_u8(300.0), 255);
        assert_eq!(saturate_u8(f32::NAN), 0);
    }
}
