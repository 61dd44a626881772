//! The keep mask that holds an avatar wider than the person inside the
//! person's outline (`pyengine.avatar.transfer.inside_outline`), computed at
//! a resolution tied to its soft edge, not to the frame.
//!
//! The mask is the person's outline polygon `P` (jaw 0–16, then the brows
//! 26–17), blurred by a Gaussian of `σ = max(soft · eye, 0.5)` (`eye`: the
//! outer eye corners' distance), `m = G_σ * 1_P`, looked up at the frame
//! position of every pixel of the bare face's box (through the avatar's
//! mesh: three barycentric weights of the target landmarks per pixel).
//!
//! The numpy reference fills `P` at frame resolution and blurs it there, so
//! its cost grows with the face (a 1080p face: a 145-tap blur over ~600²
//! pixels). Here `P` is filled on cells of `c = σ / 3` frame pixels (at
//! most [`MAX_CELLS`] along a side) with its exact horizontal coverage on
//! [`SUB_ROWS`] sub-rows per cell row (an area-averaged fill: `1_P` convolved with the cell's box), blurred by
//! a separable Gaussian of `sqrt(σ² − c²/12)` (the box's variance taken
//! out, so the two together have variance σ²), and sampled bilinearly
//! (zero outside, like the reference's `BORDER_CONSTANT` remap). About 100²
//! cells at any frame size.

/// Cells along the longer side at most (a tiny σ on a large box: cells wider than σ / 3).
pub const MAX_CELLS: usize = 512;

/// Sub-rows per cell row on which the polygon's spans are measured.
pub const SUB_ROWS: usize = 16;

/// The frame positions of a box's pixels: per pixel three landmark indices
/// and weights; a pixel with no weights (`has == false`) lies off the mesh.
#[derive(Clone, Debug)]
pub struct BoxMap {
    pub h: usize,
    pub w: usize,
    pub vertices: Vec<[u32; 3]>,
    pub weights: Vec<[f32; 3]>,
    pub has: Vec<bool>,
}

impl BoxMap {
    pub fn validate(&self, n_points: usize) -> Result<(), String> {
        let n = self.h * self.w;
        if self.vertices.len() != n || self.weights.len() != n || self.has.len() != n {
            return Err(format!(
                "box map has {} / {} / {} rows, not {n} ({} x {})",
                self.vertices.len(),
                self.weights.len(),
                self.has.len(),
                self.h,
                self.w
            ));
        }
        if let Some(v) = self
            .vertices
            .iter()
            .flatten()
            .find(|&&v| v as usize >= n_points)
        {
            return Err(format!("vertex {v} out of range 0..{n_points}"));
        }
        Ok(())
    }
}

/// `rint(clip(v, 0, 255))` (half to even, like numpy's `rint`) without a
/// libm call: adding and subtracting 2^23 rounds in the default mode.
#[inline(always)]
fn to_u8(v: f32) -> u8 {
    const MAGIC: f32 = 8_388_608.0;
    ((v.clamp(0.0, 255.0) + MAGIC) - MAGIC) as u8
}

/// The face's outline polygon of 68 landmarks: the jaw (0–16), then the brows back (26–17).
pub fn outline(points: &[f64]) -> Vec<[f64; 2]> {
    let p = |i: usize| [points[2 * i], points[2 * i + 1]];
    (0..17).chain((17..27).rev()).map(p).collect()
}

/// Signed distance of `q` to the polygon's boundary: positive inside,
/// negative outside (OpenCV's `pointPolygonTest` with `measureDist`).
pub fn signed_distance(poly: &[[f64; 2]], q: [f64; 2]) -> f64 {
    let n = poly.len();
    let mut best = f64::INFINITY;
    let mut inside = false;
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = dx * dx + dy * dy;
        let t = if len2 > 0.0 {
            (((q[0] - a[0]) * dx + (q[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (ex, ey) = (q[0] - a[0] - t * dx, q[1] - a[1] - t * dy);
        best = best.min((ex * ex + ey * ey).sqrt());
        if (a[1] > q[1]) != (b[1] > q[1]) {
            let x = a[0] + (q[1] - a[1]) / (b[1] - a[1]) * dx;
            if q[0] < x {
                inside = !inside;
            }
        }
    }
    if inside {
        best
    } else {
        -best
    }
}

/// The x positions where the polygon's edges cross the line `y` (half-open
/// in y, so a vertex on the line counts once), sorted.
fn crossings(poly: &[[f64; 2]], y: f64, out: &mut Vec<f64>) {
    out.clear();
    let n = poly.len();
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        if (a[1] <= y) != (b[1] <= y) {
            out.push(a[0] + (y - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
        }
    }
    out.sort_by(f64::total_cmp);
}

/// A cell grid over the frame: cell `(i, j)` is centred at
/// `(x0 + j c, y0 + i c)` and covers `c × c` frame pixels.
#[derive(Clone, Debug)]
pub struct Cells {
    pub x0: f64,
    pub y0: f64,
    pub c: f64,
    pub nx: usize,
    pub ny: usize,
    pub values: Vec<f32>,
}

impl Cells {
    /// Bilinear sample at frame position `(x, y)`, 0 outside the grid.
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        self.sample_cells(
            ((x - self.x0) / self.c) as f32,
            ((y - self.y0) / self.c) as f32,
        )
    }

    /// Bilinear sample at `(u, v)` in cell units (cell `(i, j)` at `(j, i)`), 0 outside the grid.
    #[inline(always)]
    pub fn sample_cells(&self, u: f32, v: f32) -> f32 {
        let (nx, ny) = (self.nx, self.ny);
        if !(u > -1.0 && v > -1.0 && u < nx as f32 && v < ny as f32) {
            return 0.0; // (NaN too)
        }
        // floor without a libm call: u + 1 > 0 here, where truncation is the floor
        let (j0, i0) = ((u + 1.0) as isize - 1, (v + 1.0) as isize - 1);
        let (ax, ay) = (u - j0 as f32, v - i0 as f32);
        let vals = &self.values;
        let (p00, p01, p10, p11) =
            if j0 >= 0 && i0 >= 0 && (j0 as usize) + 1 < nx && (i0 as usize) + 1 < ny {
                let k = i0 as usize * nx + j0 as usize;
                (vals[k], vals[k + 1], vals[k + nx], vals[k + nx + 1])
            } else {
                let at = |i: isize, j: isize| -> f32 {
                    if i < 0 || j < 0 || i as usize >= ny || j as usize >= nx {
                        0.0
                    } else {
                        vals[i as usize * nx + j as usize]
                    }
                };
                (
                    at(i0, j0),
                    at(i0, j0 + 1),
                    at(i0 + 1, j0),
                    at(i0 + 1, j0 + 1),
                )
            };
        let top = p00 + (p01 - p00) * ax;
        let bot = p10 + (p11 - p10) * ax;
        top + (bot - top) * ay
    }
}

/// The area-averaged fill of `poly` (even-odd) on cells of size `c` whose
/// first centre is `(x0, y0)`: each cell's covered fraction, exact along x,
/// measured on [`SUB_ROWS`] sub-rows in y.
pub fn coverage(poly: &[[f64; 2]], x0: f64, y0: f64, c: f64, nx: usize, ny: usize) -> Cells {
    let mut values = vec![0f32; nx * ny];
    let mut xs = Vec::new();
    // per cell row: the partial cells' shares, and (a difference array) the fully covered runs
    let mut part = vec![0f64; nx + 1];
    let mut full = vec![0f64; nx + 1];
    let share = 1.0 / SUB_ROWS as f64;
    for i in 0..ny {
        part.iter_mut().for_each(|v| *v = 0.0);
        full.iter_mut().for_each(|v| *v = 0.0);
        let top = y0 + i as f64 * c - 0.5 * c;
        for k in 0..SUB_ROWS {
            let y = top + (k as f64 + 0.5) * c / SUB_ROWS as f64;
            crossings(poly, y, &mut xs);
            for pair in xs.chunks_exact(2) {
                // the span in cell units, cell j covering [j - 0.5, j + 0.5)
                let a = ((pair[0] - x0) / c + 0.5).max(0.0);
                let b = ((pair[1] - x0) / c + 0.5).min(nx as f64);
                if b <= a {
                    continue;
                }
                let (ja, jb) = (a.floor() as usize, (b.floor() as usize).min(nx));
                if ja == jb {
                    part[ja] += (b - a) * share;
                    continue;
                }
                part[ja] += (ja as f64 + 1.0 - a) * share; // the first cell, from a
                full[ja + 1] += share; // cells ja + 1 .. jb whole
                full[jb] -= share;
                part[jb] += (b - jb as f64) * share; // the last, to b (0 at the grid's end)
            }
        }
        let row = &mut values[i * nx..(i + 1) * nx];
        let mut run = 0f64;
        for (j, v) in row.iter_mut().enumerate() {
            run += full[j];
            *v = (run + part[j]) as f32;
        }
    }
    Cells {
        x0,
        y0,
        c,
        nx,
        ny,
        values,
    }
}

/// A normalised Gaussian of standard deviation `s` (cells), radius `ceil(4 s)`.
pub fn gaussian_kernel(s: f64) -> Vec<f32> {
    let r = (4.0 * s).ceil().max(1.0) as i64;
    let w: Vec<f64> = (-r..=r)
        .map(|k| (-0.5 * (k as f64 / s).powi(2)).exp())
        .collect();
    let sum: f64 = w.iter().sum();
    w.iter().map(|v| (v / sum) as f32).collect()
}

/// Separable convolution of `cells` by `kernel` in x and y, zero outside.
pub fn blur(cells: &mut Cells, kernel: &[f32]) {
    let (nx, ny) = (cells.nx, cells.ny);
    let r = kernel.len() / 2;
    let src = &cells.values;
    let mut tmp = vec![0f32; nx * ny];
    // x: tap by tap over the whole row (vectorised), which adds each output's terms in the same
    // order as a loop over its inputs from the left (input j + t - r for taps t = 0, 1, ...)
    for i in 0..ny {
        let row = &src[i * nx..(i + 1) * nx];
        let out = &mut tmp[i * nx..(i + 1) * nx];
        for (t, &k) in kernel.iter().enumerate() {
            // outputs j with 0 <= j + t - r < nx
            let (j0, j1) = (r.saturating_sub(t), (nx + r).saturating_sub(t).min(nx));
            if j0 >= j1 {
                continue;
            }
            let inp = &row[j0 + t - r..j1 + t - r];
            for (o, &v) in out[j0..j1].iter_mut().zip(inp) {
                *o += k * v;
            }
        }
    }
    let out = &mut cells.values;
    out.iter_mut().for_each(|v| *v = 0.0);
    for i in 0..ny {
        let lo = i.saturating_sub(r);
        let hi = (i + r + 1).min(ny);
        for ii in lo..hi {
            let k = kernel[ii + r - i];
            let (a, b) = (&tmp[ii * nx..(ii + 1) * nx], &mut out[i * nx..(i + 1) * nx]);
            for (o, &v) in b.iter_mut().zip(a) {
                *o += k * v;
            }
        }
    }
}

/// `G_σ * 1_poly` on cells covering the frame box `[lo, hi]` (frame pixels).
pub fn blurred_polygon(poly: &[[f64; 2]], lo: [f64; 2], hi: [f64; 2], sigma: f64) -> Cells {
    let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(0.0);
    let c = (sigma / 3.0).max(extent / MAX_CELLS as f64);
    let nx = ((hi[0] - lo[0]) / c).ceil() as usize + 1;
    let ny = ((hi[1] - lo[1]) / c).ceil() as usize + 1;
    let mut cells = coverage(poly, lo[0], lo[1], c, nx, ny);
    // the cell's box filter has variance c²/12 (cell units: 1/12)
    let s = ((sigma / c).powi(2) - 1.0 / 12.0).max(0.01).sqrt();
    blur(&mut cells, &gaussian_kernel(s));
    cells
}

/// The box's keep values (`rint(255 · m)`, row-major `h · w`) that keep the
/// avatar (landmarks `target`) inside the person's outline (`source`), or
/// `None` when every point of the avatar's jaw lies inside it (or less than
/// a pixel outside). `soft` > 0: the soft edge × the eye-corner distance.
pub fn inside_outline(map: &BoxMap, source: &[f64], target: &[f64], soft: f64) -> Option<Vec<u8>> {
    let poly = outline(source);
    let worst = (0..17)
        .map(|i| signed_distance(&poly, [target[2 * i], target[2 * i + 1]]))
        .fold(f64::INFINITY, f64::min);
    if worst > -1.0 {
        return None;
    }
    let eye = ((source[90] - source[72]).powi(2) + (source[91] - source[73]).powi(2)).sqrt();
    let sigma = (soft * eye).max(0.5);
    let pad = 3.0 * sigma + 2.0;
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let n = target.len() / 2;
    for q in poly
        .iter()
        .copied()
        .chain((0..n).map(|i| [target[2 * i], target[2 * i + 1]]))
    {
        for d in 0..2 {
            lo[d] = lo[d].min(q[d]);
            hi[d] = hi[d].max(q[d]);
        }
    }
    let cells = blurred_polygon(
        &poly,
        [lo[0] - pad, lo[1] - pad],
        [hi[0] + pad, hi[1] + pad],
        sigma,
    );
    // the landmarks in cell units (a pixel's barycentric weights sum to 1, so its position
    // in cells is the same combination of them), the values × 255
    let tgt: Vec<[f32; 2]> = (0..n)
        .map(|i| {
            [
                ((target[2 * i] - cells.x0) / cells.c) as f32,
                ((target[2 * i + 1] - cells.y0) / cells.c) as f32,
            ]
        })
        .collect();
    let scaled = Cells {
        values: cells.values.iter().map(|v| 255.0 * v).collect(),
        ..cells
    };
    // an off-mesh pixel reads the reference's position 0 of its box: the box's first corner
    let corner = to_u8(scaled.sample_cells(0.0, 0.0));
    let out = map
        .vertices
        .iter()
        .zip(&map.weights)
        .zip(&map.has)
        .map(|((v, w), &on)| {
            if !on {
                return corner;
            }
            let (a, b, c) = (tgt[v[0] as usize], tgt[v[1] as usize], tgt[v[2] as usize]);
            let u = w[0] * a[0] + w[1] * b[0] + w[2] * c[0];
            let v = w[0] * a[1] + w[1] * b[1] + w[2] * c[1];
            to_u8(scaled.sample_cells(u, v))
        })
        .collect();
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Φ, the standard normal CDF (Abramowitz–Stegun 7.1.26 erf, |error| < 1.5e-7).
    fn phi(x: f64) -> f64 {
        let z = x.abs() / std::f64::consts::SQRT_2;
        let t = 1.0 / (1.0 + 0.3275911 * z);
        let poly = t
            * (0.254829592
                + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
        let erf = 1.0 - poly * (-z * z).exp();
        0.5 * (1.0 + if x < 0.0 { -erf } else { erf })
    }

    /// The x pass tap by tap adds each output's terms in the order of a loop over its
    /// inputs: bit-identical to that loop (the pass as first written), any width.
    #[test]
    fn blur_rows_match_a_loop_over_the_inputs() {
        for (nx, ny, s) in [
            (37usize, 5usize, 3.0f64),
            (5, 4, 3.0),
            (1, 3, 1.0),
            (120, 2, 0.4),
        ] {
            let values: Vec<f32> = (0..nx * ny)
                .map(|k| ((k * 7919 % 113) as f32) / 113.0)
                .collect();
            let kernel = gaussian_kernel(s);
            let r = kernel.len() / 2;
            let mut cells = Cells {
                x0: 0.0,
                y0: 0.0,
                c: 1.0,
                nx,
                ny,
                values: values.clone(),
            };
            blur(&mut cells, &kernel);
            // the reference: x by a loop over each output's inputs, then y as `blur` does
            let mut tmp = vec![0f32; nx * ny];
            for i in 0..ny {
                for j in 0..nx {
                    let mut acc = 0f32;
                    for jj in j.saturating_sub(r)..(j + r + 1).min(nx) {
                        acc += kernel[jj + r - j] * values[i * nx + jj];
                    }
                    tmp[i * nx + j] = acc;
                }
            }
            let mut want = vec![0f32; nx * ny];
            for i in 0..ny {
                for ii in i.saturating_sub(r)..(i + r + 1).min(ny) {
                    for j in 0..nx {
                        want[i * nx + j] += kernel[ii + r - i] * tmp[ii * nx + j];
                    }
                }
            }
            assert_eq!(cells.values, want, "{nx} x {ny}");
        }
    }

    #[test]
    fn signed_distance_of_a_square() {
        let sq = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]];
        assert!((signed_distance(&sq, [5.0, 3.0]) - 3.0).abs() < 1e-12);
        assert!((signed_distance(&sq, [13.0, 5.0]) + 3.0).abs() < 1e-12);
        assert!((signed_distance(&sq, [13.0, 14.0]) + 5.0).abs() < 1e-12);
    }

    #[test]
    fn coverage_is_the_covered_area() {
        // a rectangle from x 2.25 to 7.5, y 1.0 to 4.0 on unit cells centred at integers
        let r = [[2.25, 1.0], [7.5, 1.0], [7.5, 4.0], [2.25, 4.0]];
        let cells = coverage(&r, 0.0, 0.0, 1.0, 10, 6);
        let total: f32 = cells.values.iter().sum();
        assert!((total - 5.25 * 3.0).abs() < 1e-4, "{total}");
        let at = |i: usize, j: usize| cells.values[i * 10 + j];
        assert!((at(2, 2) - 0.25).abs() < 1e-6); // cell 2 spans [1.5, 2.5): 0.25 of it from 2.25
        assert!((at(2, 5) - 1.0).abs() < 1e-6);
        assert!((at(1, 5) - 0.5).abs() < 1e-6); // y from 1.0 in [0.5, 1.5)
        assert!((at(2, 7) - 1.0).abs() < 1e-6 && at(2, 8) == 0.0);
    }

    /// Far from any corner, the blurred half of a huge square at signed
    /// distance d from its edge is Φ(d / σ), the Gaussian's definition.
    #[test]
    fn a_blurred_edge_is_the_normal_cdf() {
        for sigma in [0.7, 2.5, 8.0, 18.0] {
            let big = 40.0 * sigma;
            let sq = [[0.0, -big], [big, -big], [big, big], [0.0, big]];
            let cells = blurred_polygon(
                &sq,
                [-6.0 * sigma, -8.0 * sigma],
                [8.0 * sigma, 8.0 * sigma],
                sigma,
            );
            for d in [-3.0, -1.5, -0.5, 0.0, 0.3, 1.0, 2.0, 4.0] {
                let x = d * sigma;
                let got = cells.sample(x, 0.37 * sigma) as f64;
                let want = phi(d);
                assert!(
                    (got - want).abs() < 4e-3,
                    "σ {sigma} d {d}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn the_keep_mask_is_none_when_the_avatar_lies_inside() {
        // 68 points: the outline on a circle, every other point at its centre
        let mut src = vec![0f64; 136];
        for i in 0..27 {
            let idx = if i < 17 { i } else { 43 - i }; // outline order: 0..17 then 26..17
            let t = std::f64::consts::TAU * i as f64 / 27.0;
            src[2 * idx] = 100.0 + 50.0 * t.cos();
            src[2 * idx + 1] = 100.0 + 50.0 * t.sin();
        }
        for i in 27..68 {
            src[2 * i] = 100.0;
            src[2 * i + 1] = 100.0;
        }
        (src[72], src[90]) = (60.0, 140.0); // the outer eye corners 36 and 45: eye = 80, σ = 4.8
        let map = BoxMap {
            h: 1,
            w: 2,
            vertices: vec![[0, 0, 0], [0, 0, 0]],
            weights: vec![[1.0, 0.0, 0.0], [0.5, 0.5, 0.0]],
            has: vec![true, false],
        };
        map.validate(68).unwrap();
        assert!(inside_outline(&map, &src, &src, 0.06).is_none());
        // the jaw pushed out by 10%: point 0 lies ~5 px outside
        let mut dst = src.clone();
        for i in 0..17 {
            dst[2 * i] = 100.0 + 1.1 * (src[2 * i] - 100.0);
            dst[2 * i + 1] = 100.0 + 1.1 * (src[2 * i + 1] - 100.0);
        }
        let keep = inside_outline(&map, &src, &dst, 0.06).unwrap();
        // pixel 0 sits at dst point 0, outside an edge (curved slightly: R = 50 ≫ σ)
        let eye = ((src[90] - src[72]).powi(2) + (src[91] - src[73]).powi(2)).sqrt();
        let d = signed_distance(&outline(&src), [dst[0], dst[1]]);
        let want = 255.0 * phi(d / (0.06 * eye));
        assert!(
            want > 20.0 && (keep[0] as f64 - want).abs() <= 8.0,
            "{} vs {want}",
            keep[0]
        );
        assert_eq!(keep[1], 0); // off the mesh: the box's corner, outside
    }
}
