//! Core compositor tests (no Python): coverage, the top-left rule, bilinear
//! values, the colour matrix, source-over, threading and argument checks.

use engine_rs::layer::{setup_triangle, to_fixed, SUBPIXEL};
use engine_rs::{
    composite, composite_fused, composite_fused_kernel, Backend, Frame, Kernel, Layer,
};

/// xorshift64*: deterministic test randomness without a crate.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next() >> 40) as f32 / (1u64 << 24) as f32)
    }
}

struct Mesh {
    src: Vec<f32>,
    dst: Vec<f32>,
    tris: Vec<i32>,
}

/// A `(nx+1) x (ny+1)` vertex grid over `[x0, x0+w] x [y0, y0+h]`, jittered
/// by up to `jitter` px (inner vertices only), two triangles per cell with
/// alternating diagonals; the source is the unjittered grid scaled to a
/// `tw x th` texture.
fn grid_mesh(
    nx: usize,
    ny: usize,
    rect: [f32; 4],
    jitter: f32,
    tex: (usize, usize),
    rng: &mut Rng,
) -> Mesh {
    let [x0, y0, w, h] = rect;
    let (mut src, mut dst, mut tris) = (vec![], vec![], vec![]);
    for j in 0..=ny {
        for i in 0..=nx {
            let (fx, fy) = (i as f32 / nx as f32, j as f32 / ny as f32);
            let inner = i > 0 && j > 0 && i < nx && j < ny;
            let (jx, jy) = if inner {
                (rng.uniform(-jitter, jitter), rng.uniform(-jitter, jitter))
            } else {
                (0.0, 0.0)
            };
            dst.extend([x0 + fx * w + jx, y0 + fy * h + jy]);
            src.extend([fx * (tex.0 - 1) as f32, fy * (tex.1 - 1) as f32]);
        }
    }
    let id = |i: usize, j: usize| (j * (nx + 1) + i) as i32;
    for j in 0..ny {
        for i in 0..nx {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i, j + 1), id(i + 1, j + 1));
            if (i + j) % 2 == 0 {
                tris.extend([a, b, d, a, d, c]);
            } else {
                tris.extend([a, b, c, b, d, c]);
            }
        }
    }
    Mesh { src, dst, tris }
}

/// A texture whose every texel is premultiplied `(step, 0, 0, 0)`: alpha 0,
/// so source-over *adds* `step` to red and red counts how often a pixel was
/// drawn.
fn counting_texture(w: usize, h: usize, step: u8) -> Vec<u8> {
    [step, 0, 0, 0].repeat(w * h)
}

fn layer<'a>(
    tex: &'a [u8],
    tw: usize,
    th: usize,
    m: &'a Mesh,
    color: Option<[f32; 12]>,
) -> Layer<'a> {
    Layer {
        texture: tex,
        tex_width: tw,
        tex_height: th,
        src: &m.src,
        dst: &m.dst,
        triangles: &m.tris,
        color,
        keep: None,
    }
}

fn render(
    w: usize,
    h: usize,
    bg: [u8; 4],
    layers: &[Layer<'_>],
    backend: Backend,
    threads: usize,
) -> Vec<u8> {
    let mut data = bg.repeat(w * h);
    let mut f = Frame {
        data: &mut data,
        width: w,
        height: h,
    };
    composite(&mut f, layers, backend, threads).expect("composite");
    data
}

/// Exact inside test on the sub-pixel grid, written independently of
/// `Tri::span`: the sign of each edge function, with the top-left tie rule.
fn inside_brute(v: [[i64; 2]; 3], px: i64, py: i64) -> bool {
    let mut v = v;
    let area =
        (v[1][0] - v[0][0]) * (v[2][1] - v[0][1]) - (v[1][1] - v[0][1]) * (v[2][0] - v[0][0]);
    if area == 0 {
        return false;
    }
    if area < 0 {
        v.swap(1, 2);
    }
    (0..3).all(|e| {
        let (a, b) = (v[e], v[(e + 1) % 3]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let ev = dx * (py - a[1]) - dy * (px - a[0]);
        ev > 0 || (ev == 0 && (dy < 0 || (dy == 0 && dx > 0)))
    })
}

#[test]
fn span_matches_brute_force_inside_test() {
    let mut rng = Rng(7);
    let src = [0.0f32; 6];
    for trial in 0..400 {
        // half of the trials put vertices on pixel centres or half-pixels,
        // so many centres lie exactly on edges
        let mut dst = [0f32; 6];
        for d in &mut dst {
            *d = rng.uniform(-4.0, 28.0);
            if trial % 2 == 0 {
                *d = (*d * 2.0).round() / 2.0;
            }
        }
        let tris = [0, 1, 2];
        let l = Layer {
            texture: &[0; 4],
            tex_width: 1,
            tex_height: 1,
            src: &src,
            dst: &dst,
            triangles: &tris,
            color: None,
            keep: None,
        };
        let v = [0, 1, 2].map(|i| [to_fixed(dst[2 * i]), to_fixed(dst[2 * i + 1])]);
        let tri = setup_triangle(&l, 0);
        for r in -2..26i64 {
            for c in 0..24i64 {
                let want = inside_brute(v, c * SUBPIXEL, r * SUBPIXEL);
                let got = tri
                    .and_then(|t| t.span(r, 24))
                    .is_some_and(|(lo, hi)| lo <= c && c <= hi);
                assert_eq!(got, want, "trial {trial} dst {dst:?} pixel ({c}, {r})");
            }
        }
    }
}

#[test]
fn top_left_rule_on_a_right_triangle() {
    // (0,0) (4,0) (0,4): top edge y=0 and left edge x=0 are covered, the
    // hypotenuse x+y=4 is not.
    let src = [0.0f32; 6];
    let dst = [0.0, 0.0, 4.0, 0.0, 0.0, 4.0];
    let m = Mesh {
        src: src.to_vec(),
        dst: dst.to_vec(),
        tris: vec![0, 2, 1], // either winding
    };
    let tex = counting_texture(1, 1, 1);
    for backend in [Backend::Fused] {
        let out = render(6, 6, [0; 4], &[layer(&tex, 1, 1, &m, None)], backend, 1);
        for r in 0..6 {
            for c in 0..6 {
                let want = (c + r < 4) as u8;
                assert_eq!(out[(r * 6 + c) * 4], want, "{backend:?} pixel ({c}, {r})");
            }
        }
    }
}

#[test]
fn shared_edges_are_covered_exactly_once() {
    let mut rng = Rng(11);
    for &(jitter, snap) in &[(0.0f32, true), (0.45, false), (3.0, false)] {
        let mut m = grid_mesh(8, 6, [3.0, 2.0, 48.0, 36.0], jitter, (2, 2), &mut rng);
        if snap {
            // every vertex on a pixel centre: many centres exactly on edges
            for v in &mut m.dst {
                *v = v.round();
            }
        }
        let tex = counting_texture(2, 2, 1);
        let out = render(
            56,
            44,
            [0; 4],
            &[layer(&tex, 2, 2, &m, None)],
            Backend::Fused,
            2,
        );
        // the hull is the rectangle [3, 51] x [2, 38]: its left and top
        // borders are covered, the right and bottom are not
        for r in 0..44 {
            for c in 0..56 {
                let inside = (3..51).contains(&c) && (2..38).contains(&r);
                assert_eq!(
                    out[(r * 56 + c) * 4],
                    inside as u8,
                    "jitter {jitter} pixel ({c}, {r})"
                );
            }
        }
    }
}

#[test]
fn fan_around_a_vertex_covers_each_pixel_once() {
    // 9 triangles around (20.5, 20) with jittered angles: no seam, no double.
    let mut rng = Rng(5);
    let angles: Vec<f32> = (0..9)
        .map(|k| (k as f32 * 40.0 + rng.uniform(-15.0, 15.0)).to_radians())
        .collect();
    let mut dst = vec![20.5f32, 20.0];
    for a in &angles {
        dst.extend([20.5 + 60.0 * a.cos(), 20.0 + 60.0 * a.sin()]);
    }
    let mut tris = vec![];
    for k in 0..9i32 {
        tris.extend([0, 1 + k, 1 + (k + 1) % 9]);
    }
    let m = Mesh {
        src: vec![0.0; dst.len()],
        dst,
        tris,
    };
    let tex = counting_texture(1, 1, 1);
    let out = render(
        41,
        41,
        [0; 4],
        &[layer(&tex, 1, 1, &m, None)],
        Backend::Fused,
        1,
    );
    // gaps are < 70°, so the fan covers a disc of radius > 49 about the centre
    for r in 10..31 {
        for c in 10..31 {
            assert_eq!(out[(r * 41 + c) * 4], 1, "pixel ({c}, {r})");
        }
    }
}

#[test]
fn bilinear_values_match_the_definition() {
    // 3x2 texture, opaque; frame pixels map to texture positions
    // u = 0.25·x − 0.3, v = 0.4·y − 0.2 (edge-clamped)
    let texels: [[u8; 4]; 6] = [
        [10, 200, 30, 255],
        [90, 100, 0, 255],
        [250, 0, 60, 255],
        [0, 50, 255, 255],
        [40, 40, 40, 255],
        [128, 255, 7, 255],
    ];
    let tex: Vec<u8> = texels.iter().flatten().copied().collect();
    let dst = vec![-10.0f32, -10.0, 30.0, -10.0, -10.0, 30.0, 30.0, 30.0];
    let src: Vec<f32> = dst
        .chunks(2)
        .flat_map(|p| [0.25 * p[0] - 0.3, 0.4 * p[1] - 0.2])
        .collect();
    let m = Mesh {
        src,
        dst,
        tris: vec![0, 1, 3, 0, 3, 2],
    };
    let out = render(
        12,
        6,
        [0, 0, 0, 255],
        &[layer(&tex, 3, 2, &m, None)],
        Backend::Fused,
        1,
    );
    let at = |x: usize, y: usize, c: usize| texels[y * 3 + x][c] as f64;
    for r in 0..6 {
        for col in 0..12 {
            let u = (0.25 * col as f64 - 0.3).clamp(0.0, 2.0);
            let v = (0.4 * r as f64 - 0.2).clamp(0.0, 1.0);
            let x0 = (u.floor() as usize).min(1);
            let y0 = 0usize;
            let (fx, fy) = (u - x0 as f64, v - y0 as f64);
            for c in 0..3 {
                let top = at(x0, 0, c) + (at(x0 + 1, 0, c) - at(x0, 0, c)) * fx;
                let bot = at(x0, 1, c) + (at(x0 + 1, 1, c) - at(x0, 1, c)) * fx;
                let want = top + (bot - top) * fy;
                let got = out[(r * 12 + col) * 4 + c] as f64;
                assert!(
                    (got - want).abs() <= 0.5 + 1e-3,
                    "pixel ({col}, {r}) ch {c}: {got} vs {want}"
                );
            }
            assert_eq!(out[(r * 12 + col) * 4 + 3], 255);
        }
    }
}

#[test]
fn colour_matrix_and_source_over() {
    // premultiplied texel (100, 50, 20, 128) over an opaque (40, 80, 120)
    // background, with a matrix that swaps red and blue, doubles green (so
    // it clamps to alpha) and adds 0.1·a to blue
    let tex = [100u8, 50, 20, 128];
    let m = Mesh {
        src: vec![0.0; 6],
        dst: vec![-1.0, -1.0, 9.0, -1.0, -1.0, 9.0],
        tris: vec![0, 1, 2],
    };
    let color = [
        0.0, 0.0, 1.0, 0.0, //
        0.0, 2.0, 0.0, 0.5, //
        1.0, 0.0, 0.0, 0.1,
    ];
    let out = render(
        2,
        2,
        [40, 80, 120, 255],
        &[layer(&tex, 1, 1, &m, Some(color))],
        Backend::Fused,
        1,
    );
    let k = 1.0 - 128.0 / 255.0;
    let s = [20.0, (100.0f64 + 64.0).min(128.0), 100.0 + 12.8];
    let want: Vec<u8> = [40.0, 80.0, 120.0]
        .iter()
        .zip(s)
        .map(|(d, s)| (s + d * k + 0.5) as u8)
        .chain([(128.0 + 255.0 * k + 0.5) as u8])
        .collect();
    assert_eq!(&out[..4], &want[..]);
    // a negative result clamps to 0
    let neg = [
        -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0,
    ];
    let out = render(
        2,
        2,
        [0, 0, 0, 0],
        &[layer(&tex, 1, 1, &m, Some(neg))],
        Backend::Fused,
        1,
    );
    assert_eq!(&out[..4], &[0, 0, 0, 128]);
}

/// A smooth premultiplied test texture and a smooth keep mask, `tw x th`.
fn smooth_texture_and_mask(tw: usize, th: usize) -> (Vec<u8>, Vec<u8>) {
    let tex = (0..tw * th)
        .flat_map(|i| {
            let (x, y) = ((i % tw) as f32, (i / tw) as f32);
            let a = (128.0 + 120.0 * (x * 0.2).sin()) as u8;
            let c = |v: f32| (v.min(255.0) * a as f32 / 255.0) as u8;
            [c(x * 4.0), c(y * 5.0), c((x + y) * 2.0), a]
        })
        .collect();
    let keep = (0..tw * th)
        .map(|i| {
            let (x, y) = ((i % tw) as f32, (i / tw) as f32);
            (127.5 + 127.5 * (x * 0.15 + y * 0.1).cos()) as u8
        })
        .collect();
    (tex, keep)
}

#[test]
fn keep_mask_scales_the_sample_by_its_bilinear_value() {
    // 3x2 texture and mask; frame pixels map to texture positions
    // u = 0.25·x − 0.3, v = 0.4·y − 0.2 (edge-clamped), as above
    let texels: [[u8; 4]; 6] = [
        [10, 200, 30, 255],
        [90, 100, 0, 200],
        [250, 0, 60, 255],
        [0, 50, 255, 255],
        [40, 40, 40, 100],
        [128, 255, 7, 255],
    ];
    let keep = [255u8, 0, 128, 30, 200, 255];
    let tex: Vec<u8> = texels.iter().flatten().copied().collect();
    let dst = vec![-10.0f32, -10.0, 30.0, -10.0, -10.0, 30.0, 30.0, 30.0];
    let src: Vec<f32> = dst
        .chunks(2)
        .flat_map(|p| [0.25 * p[0] - 0.3, 0.4 * p[1] - 0.2])
        .collect();
    let m = Mesh {
        src,
        dst,
        tris: vec![0, 1, 3, 0, 3, 2],
    };
    let bg = [60u8, 120, 180, 255];
    let color = [
        0.9, 0.1, 0.0, 0.02, 0.0, 1.1, 0.0, 0.0, 0.05, 0.0, 0.8, 0.01,
    ];
    let l = Layer {
        keep: Some(&keep),
        ..layer(&tex, 3, 2, &m, Some(color))
    };
    let out = render(12, 6, bg, &[l], Backend::Fused, 1);
    let bil = |u: f64, v: f64, f: &dyn Fn(usize) -> f64| {
        let x0 = (u.floor() as usize).min(1);
        let fx = u - x0 as f64;
        let top = f(x0) + (f(x0 + 1) - f(x0)) * fx;
        let bot = f(3 + x0) + (f(3 + x0 + 1) - f(3 + x0)) * fx;
        top + (bot - top) * v
    };
    for r in 0..6 {
        for col in 0..12 {
            let u = (0.25 * col as f64 - 0.3).clamp(0.0, 2.0);
            let v = (0.4 * r as f64 - 0.2).clamp(0.0, 1.0);
            let s: Vec<f64> = (0..4)
                .map(|c| bil(u, v, &|i| texels[i][c] as f64))
                .collect();
            let k = bil(u, v, &|i| keep[i] as f64) / 255.0;
            let a = s[3];
            let mut want = [0f64; 4];
            for c in 0..3 {
                let m = &color[4 * c..4 * c + 4];
                let cc = m[0] as f64 * s[0] + m[1] as f64 * s[1] + m[2] as f64 * s[2];
                want[c] = (cc + m[3] as f64 * a).clamp(0.0, a) * k;
            }
            want[3] = a * k;
            for c in 0..4 {
                let w = want[c] + bg[c] as f64 * (1.0 - want[3] / 255.0);
                let got = out[(r * 12 + col) * 4 + c] as f64;
                assert!(
                    (got - w).abs() <= 0.5 + 1e-3,
                    "pixel ({col}, {r}) ch {c}: {got} vs {w}"
                );
            }
        }
    }
}

#[test]
fn keep_mask_extremes() {
    let mut rng = Rng(5);
    let (tw, th) = (40, 30);
    let (tex, _) = smooth_texture_and_mask(tw, th);
    let m = grid_mesh(5, 4, [3.2, 2.7, 70.0, 50.0], 3.0, (tw, th), &mut rng);
    let full = vec![255u8; tw * th];
    let none = vec![0u8; tw * th];
    let bg = [30, 60, 90, 255];
    for backend in Backend::all() {
        if matches!(backend.name(), "wgpu") {
            continue; // needs an adapter: see the wgpu test
        }
        let plain = render(80, 60, bg, &[layer(&tex, tw, th, &m, None)], backend, 2);
        let kept = Layer {
            keep: Some(&full),
            ..layer(&tex, tw, th, &m, None)
        };
        let with_full = render(80, 60, bg, &[kept], backend, 2);
        assert!(
            plain == with_full,
            "{}: keep 255 is no mask",
            backend.name()
        );
        let dropped = Layer {
            keep: Some(&none),
            ..layer(&tex, tw, th, &m, None)
        };
        let with_none = render(80, 60, bg, &[dropped], backend, 2);
        assert!(
            with_none.chunks(4).all(|p| p == bg),
            "{}: keep 0 draws nothing",
            backend.name()
        );
    }
}

#[test]
fn tiny_skia_keep_mask_matches_fused_on_smooth_masks() {
    let mut rng = Rng(21);
    let (tw, th) = (64, 48);
    let (tex, keep) = smooth_texture_and_mask(tw, th);
    let m = grid_mesh(6, 5, [10.2, 8.7, 100.0, 80.0], 4.0, (tw, th), &mut rng);
    let l = Layer {
        keep: Some(&keep),
        ..layer(&tex, tw, th, &m, None)
    };
    let a = render(128, 100, [30, 60, 90, 255], &[l], Backend::Fused, 1);
    let b = render(128, 100, [30, 60, 90, 255], &[l], Backend::TinySkia, 1);
    let diffs: Vec<i32> = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (*x as i32 - *y as i32).abs())
        .collect();
    let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
    assert!(mean <= 1.0, "mean abs diff {mean}");
}

#[test]
fn layers_draw_in_order() {
    let m = Mesh {
        src: vec![0.0; 6],
        dst: vec![-1.0, -1.0, 9.0, -1.0, -1.0, 9.0],
        tris: vec![0, 1, 2],
    };
    let red = [255u8, 0, 0, 255];
    let half_blue = [0u8, 0, 128, 128];
    let layers = [
        layer(&red, 1, 1, &m, None),
        layer(&half_blue, 1, 1, &m, None),
    ];
    let out = render(2, 2, [0, 0, 0, 255], &layers, Backend::Fused, 1);
    assert_eq!(&out[..4], &[127, 0, 128, 255]);
}

#[test]
fn threads_do_not_change_the_result() {
    let mut rng = Rng(3);
    let (tw, th) = (37, 29);
    let tex: Vec<u8> = (0..tw * th)
        .flat_map(|_| {
            let a = (rng.next() % 256) as u8;
            let c = |r: &mut Rng| ((r.next() % 256) as u32 * a as u32 / 255) as u8;
            [c(&mut rng), c(&mut rng), c(&mut rng), a]
        })
        .collect();
    let m = grid_mesh(7, 9, [5.3, 4.1, 90.0, 110.0], 3.0, (tw, th), &mut rng);
    let one = render(
        100,
        120,
        [9, 99, 199, 255],
        &[layer(&tex, tw, th, &m, None)],
        Backend::Fused,
        1,
    );
    for threads in [2, 3, 7, 64] {
        let many = render(
            100,
            120,
            [9, 99, 199, 255],
            &[layer(&tex, tw, th, &m, None)],
            Backend::Fused,
            threads,
        );
        assert!(one == many, "threads={threads} differs");
    }
}

#[test]
fn triangles_off_the_frame_are_clipped() {
    let mut rng = Rng(9);
    let m = grid_mesh(4, 4, [-30.0, -20.0, 90.0, 70.0], 2.0, (2, 2), &mut rng);
    let tex = counting_texture(2, 2, 1);
    for backend in Backend::all() {
        let out = render(20, 15, [0; 4], &[layer(&tex, 2, 2, &m, None)], backend, 2);
        assert!(
            out.chunks(4).all(|p| p[0] == 1),
            "{backend:?}: every pixel once"
        );
    }
}

#[test]
fn tiny_skia_matches_fused_away_from_edges() {
    let mut rng = Rng(21);
    let (tw, th) = (64, 48);
    let tex: Vec<u8> = (0..tw * th)
        .flat_map(|i| {
            let (x, y) = ((i % tw) as f32, (i / tw) as f32);
            let a = 255u8;
            [(x * 4.0) as u8, (y * 5.0) as u8, ((x + y) * 2.0) as u8, a]
        })
        .collect();
    let m = grid_mesh(6, 5, [10.2, 8.7, 100.0, 80.0], 4.0, (tw, th), &mut rng);
    let color = Some([0.9, 0.1, 0.0, 0.02, 0.0, 1.0, 0.0, 0.0, 0.05, 0.0, 0.9, 0.0]);
    for color in [None, color] {
        let layers = [layer(&tex, tw, th, &m, color)];
        let a = render(128, 100, [30, 60, 90, 255], &layers, Backend::Fused, 1);
        let b = render(128, 100, [30, 60, 90, 255], &layers, Backend::TinySkia, 2);
        let diffs: Vec<i32> = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (*x as i32 - *y as i32).abs())
            .collect();
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        assert!(mean <= 1.0, "mean abs diff {mean}");
        // interior of the mesh away from any triangle edge: compare with a
        // tolerance (tiny-skia's highp pipeline and rounding differ slightly)
        for r in 20..80 {
            for c in 25..100 {
                let near_edge = (0..m.tris.len() / 3).any(|t| {
                    let p: Vec<[f32; 2]> = (0..3)
                        .map(|k| {
                            let i = m.tris[3 * t + k] as usize;
                            [m.dst[2 * i], m.dst[2 * i + 1]]
                        })
                        .collect();
                    (0..3).any(|e| seg_dist(p[e], p[(e + 1) % 3], [c as f32, r as f32]) < 1.5)
                });
                if near_edge {
                    continue;
                }
                for ch in 0..4 {
                    let d = diffs[(r * 128 + c) * 4 + ch];
                    assert!(
                        d <= 4,
                        "pixel ({c}, {r}) ch {ch}: fused {} skia {}",
                        a[(r * 128 + c) * 4 + ch],
                        b[(r * 128 + c) * 4 + ch]
                    );
                }
            }
        }
    }
}

fn seg_dist(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let t = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
    let (qx, qy) = (a[0] + t * dx - p[0], a[1] + t * dy - p[1]);
    (qx * qx + qy * qy).sqrt()
}

#[test]
fn bad_arguments_are_errors_not_panics() {
    let tex = [0u8; 16];
    let src = [0.0f32; 6];
    let dst = [0.0f32, 0.0, 5.0, 0.0, 0.0, 5.0];
    let tris = [0, 1, 2];
    let base = Layer {
        texture: &tex,
        tex_width: 2,
        tex_height: 2,
        src: &src,
        dst: &dst,
        triangles: &tris,
        color: None,
        keep: None,
    };
    let nan_dst = [0.0f32, f32::NAN, 5.0, 0.0, 0.0, 5.0];
    let far_dst = [0.0f32, 0.0, 5.0e7, 0.0, 0.0, 5.0];
    let inf_src = [0.0f32, f32::INFINITY, 0.0, 0.0, 0.0, 0.0];
    let bad_idx = [0, 1, 3];
    let neg_idx = [0, -1, 2];
    let cases: Vec<(Layer<'_>, &str)> = vec![
        (
            Layer {
                dst: &nan_dst,
                ..base
            },
            "non-finite",
        ),
        (
            Layer {
                dst: &far_dst,
                ..base
            },
            "within",
        ),
        (
            Layer {
                src: &inf_src,
                ..base
            },
            "non-finite",
        ),
        (
            Layer {
                triangles: &bad_idx,
                ..base
            },
            "out of range",
        ),
        (
            Layer {
                triangles: &neg_idx,
                ..base
            },
            "out of range",
        ),
        (
            Layer {
                tex_width: 3,
                ..base
            },
            "texture has",
        ),
        (
            Layer {
                tex_width: 0,
                ..base
            },
            "empty",
        ),
        (
            Layer {
                src: &src[..4],
                ..base
            },
            "vertices",
        ),
        (
            Layer {
                triangles: &tris[..2],
                ..base
            },
            "triples",
        ),
        (
            Layer {
                color: Some([f32::NAN; 12]),
                ..base
            },
            "colour matrix",
        ),
        (
            Layer {
                keep: Some(&tex[..3]),
                ..base
            },
            "keep mask has 3 bytes",
        ),
    ];
    for backend in Backend::all() {
        for (l, needle) in &cases {
            let mut data = vec![7u8; 8 * 8 * 4];
            let mut f = Frame {
                data: &mut data,
                width: 8,
                height: 8,
            };
            let e = composite(&mut f, &[*l], backend, 1).expect_err(needle);
            assert!(e.0.contains(needle), "{e} should mention {needle:?}");
            assert!(data.iter().all(|&b| b == 7), "frame untouched on error");
        }
        let mut data = vec![0u8; 10];
        let mut f = Frame {
            data: &mut data,
            width: 8,
            height: 8,
        };
        assert!(composite(&mut f, &[base], backend, 1).is_err());
    }
    assert!(Backend::parse("nope").unwrap_err().0.contains("fused"));
}

#[test]
fn simd_kernel_matches_portable_bit_for_bit() {
    let mut rng = Rng(17);
    let (tw, th) = (53, 41);
    let mut tex: Vec<u8> = (0..tw * th)
        .flat_map(|_| {
            let a = (rng.next() % 256) as u8;
            let c = |r: &mut Rng| ((r.next() % 256) as u32 * a as u32 / 255) as u8;
            [c(&mut rng), c(&mut rng), c(&mut rng), a]
        })
        .collect();
    // a transparent band (the SIMD kernel skips footprints of four zero texels)
    tex[10 * tw * 4..24 * tw * 4].fill(0);
    // extends past the texture and the frame: exercises the clamps
    let mut m = grid_mesh(6, 6, [-8.0, -6.0, 130.0, 120.0], 4.0, (tw, th), &mut rng);
    for s in &mut m.src {
        *s = *s * 1.2 - 4.0;
    }
    let color = Some([
        1.1, 0.1, -0.2, 0.05, 0.0, 0.9, 0.1, -0.02, 0.3, 0.0, 0.8, 0.0,
    ]);
    let keep: Vec<u8> = (0..tw * th).map(|_| (rng.next() % 256) as u8).collect();
    for (color, keep) in [
        (None, None),
        (color, None),
        (None, Some(&keep)),
        (color, Some(&keep)),
    ] {
        let layers = [Layer {
            keep: keep.map(|k| &k[..]),
            ..layer(&tex, tw, th, &m, color)
        }];
        let mut a = [40u8, 90, 140, 255].repeat(120 * 100);
        let mut b = a.clone();
        for (data, portable) in [(&mut a, false), (&mut b, true)] {
            let mut f = Frame {
                data,
                width: 120,
                height: 100,
            };
            composite_fused(&mut f, &layers, 2, portable).unwrap();
        }
        assert!(
            a == b,
            "kernels differ (color {color:?}, keep {})",
            keep.is_some()
        );
        // each SIMD kernel this CPU runs, on its own, against the portable one
        for kernel in [Kernel::Sse2, Kernel::Avx2] {
            if !kernel.available() {
                println!("SKIPPED: the {kernel:?} kernel (this CPU does not run it)");
                continue;
            }
            let mut c = [40u8, 90, 140, 255].repeat(120 * 100);
            let mut f = Frame {
                data: &mut c,
                width: 120,
                height: 100,
            };
            composite_fused_kernel(&mut f, &layers, 2, kernel).unwrap();
            assert!(
                c == b,
                "{kernel:?} differs from portable (color {color:?}, keep {})",
                keep.is_some()
            );
        }
    }
}

/// Whether the environment says a wgpu adapter must exist
/// (`PYENGINE_REQUIRE_WGPU` set to anything but empty or `0`; CI sets it
/// where it installs Mesa lavapipe).
#[cfg(feature = "wgpu")]
fn wgpu_required() -> bool {
    std::env::var("PYENGINE_REQUIRE_WGPU").is_ok_and(|v| !matches!(v.trim(), "" | "0"))
}

/// wgpu against the fused rasteriser, where a Vulkan driver (e.g. Mesa
/// lavapipe) is present. Without one, libtest has no runtime skip: the test
/// prints a `SKIPPED: no wgpu adapter (...)` line (run with `--nocapture` to
/// see it) and checks nothing, unless [`wgpu_required`], when it fails.
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_matches_fused_within_tolerance() {
    let adapter = match engine_rs::wgpu_adapter_info() {
        Ok(info) => info,
        Err(why) => {
            assert!(
                !wgpu_required(),
                "no wgpu adapter ({why}), but PYENGINE_REQUIRE_WGPU says one must exist"
            );
            eprintln!(
                "SKIPPED: no wgpu adapter ({why}); wgpu_matches_fused_within_tolerance \
                 checked nothing (PYENGINE_REQUIRE_WGPU=1 makes this a failure)"
            );
            return;
        }
    };
    eprintln!("wgpu adapter: {adapter}");
    let mut rng = Rng(33);
    let (tw, th) = (64, 48);
    let tex: Vec<u8> = (0..tw * th)
        .flat_map(|i| {
            let (x, y) = ((i % tw) as f32, (i / tw) as f32);
            let a = (128.0 + 120.0 * (x * 0.2).sin()) as u8;
            let c = |v: f32| (v * a as f32 / 255.0) as u8;
            [c(x * 4.0), c(y * 5.0), c((x + y) * 2.0), a]
        })
        .collect();
    let m = grid_mesh(6, 5, [10.2, 8.7, 100.0, 80.0], 4.0, (tw, th), &mut rng);
    let color = Some([0.9, 0.1, 0.0, 0.02, 0.0, 1.0, 0.0, 0.0, 0.05, 0.0, 0.9, 0.0]);
    let layers = [
        layer(&tex, tw, th, &m, None),
        layer(&tex, tw, th, &m, color),
    ];
    let a = render(128, 100, [30, 60, 90, 255], &layers, Backend::Fused, 1);
    let b = render(128, 100, [30, 60, 90, 255], &layers, Backend::Wgpu, 1);
    let diffs: Vec<i32> = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (*x as i32 - *y as i32).abs())
        .collect();
    let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
    assert!(mean <= 1.0, "mean abs diff {mean}");
    // the mesh interior is drawn (not left as background)
    assert!(b[(50 * 128 + 60) * 4..(50 * 128 + 60) * 4 + 3] != [30, 60, 90]);
    let max = diffs.iter().max().unwrap();
    eprintln!("wgpu vs fused: mean {mean:.4}, max {max}");
    // counting texture: every pixel of a fully covered frame exactly once
    let cm = grid_mesh(4, 4, [-30.0, -20.0, 90.0, 70.0], 2.0, (2, 2), &mut rng);
    let ct = counting_texture(2, 2, 1);
    let out = render(
        20,
        15,
        [0; 4],
        &[layer(&ct, 2, 2, &cm, None)],
        Backend::Wgpu,
        1,
    );
    assert!(out.chunks(4).all(|p| p[0] == 1), "wgpu: every pixel once");
}

/// The keep mask on wgpu against the fused rasteriser (skips like the test
/// above without an adapter).
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_keep_mask_matches_fused() {
    if let Err(why) = engine_rs::wgpu_adapter_info() {
        assert!(
            !wgpu_required(),
            "no wgpu adapter ({why}), but PYENGINE_REQUIRE_WGPU says one must exist"
        );
        eprintln!("SKIPPED: no wgpu adapter ({why}); wgpu_keep_mask_matches_fused checked nothing");
        return;
    }
    let mut rng = Rng(34);
    let (tw, th) = (64, 48);
    let (tex, keep) = smooth_texture_and_mask(tw, th);
    let m = grid_mesh(6, 5, [10.2, 8.7, 100.0, 80.0], 4.0, (tw, th), &mut rng);
    let color = Some([0.9, 0.1, 0.0, 0.02, 0.0, 1.0, 0.0, 0.0, 0.05, 0.0, 0.9, 0.0]);
    let layers = [
        Layer {
            keep: Some(&keep),
            ..layer(&tex, tw, th, &m, None)
        },
        layer(&tex, tw, th, &m, None),
        Layer {
            keep: Some(&keep),
            ..layer(&tex, tw, th, &m, color)
        },
    ];
    for ls in [&layers[..1], &layers[1..]] {
        let a = render(128, 100, [30, 60, 90, 255], ls, Backend::Fused, 1);
        let b = render(128, 100, [30, 60, 90, 255], ls, Backend::Wgpu, 1);
        let diffs: Vec<i32> = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (*x as i32 - *y as i32).abs())
            .collect();
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        let max = diffs.iter().max().unwrap();
        eprintln!("wgpu keep vs fused: mean {mean:.4}, max {max}");
        assert!(mean <= 1.0, "mean abs diff {mean}");
    }
}

#[test]
fn row_work_and_balanced_bands() {
    use engine_rs::layer::{balanced_bands, row_work, setup_layers, threads_for_work};
    let mut rng = Rng(41);
    // a big mesh in the lower half, a small one at the top: equal rows are unequal work
    let big = grid_mesh(8, 8, [10.0, 100.0, 380.0, 290.0], 3.0, (2, 2), &mut rng);
    let small = grid_mesh(2, 2, [10.0, 5.0, 40.0, 60.0], 0.0, (2, 2), &mut rng);
    let tex = counting_texture(2, 2, 1);
    let layers = [
        layer(&tex, 2, 2, &big, None),
        layer(&tex, 2, 2, &small, None),
    ];
    let tris = setup_layers(&layers);
    let (lo, hi) = (0usize, 400usize);
    let work = row_work(&tris, lo, hi);
    // the estimate sums to the meshes' areas (exact coverage differs by edge pixels only)
    let total: f64 = work.iter().sum();
    let want = 380.0 * 290.0 + 40.0 * 60.0;
    assert!((total - want).abs() < 1e-6 * want, "{total} vs {want}");
    // and the pixels each row really shades (counting texture) are close to it
    // (each triangle's area is spread evenly over its rows: an estimate)
    let out = render(400, 400, [0; 4], &layers, Backend::Fused, 1);
    for r in [20usize, 150, 300] {
        let got = (0..400).map(|c| out[(r * 400 + c) * 4] as f64).sum::<f64>();
        assert!(
            (got - work[r]).abs() <= 0.1 * got + 4.0,
            "row {r}: {got} vs {}",
            work[r]
        );
    }
    for n in 1..=5 {
        let b = balanced_bands(&tris, lo, hi, n, 16);
        assert_eq!(b.len(), n);
        assert_eq!(b[0].0, lo);
        assert_eq!(b[n - 1].1, hi);
        assert!(b.windows(2).all(|w| w[0].1 == w[1].0), "contiguous: {b:?}");
        assert!(b.iter().all(|&(a, z)| z - a >= 16), "min rows: {b:?}");
        let share: Vec<f64> = b.iter().map(|&(a, z)| work[a..z].iter().sum()).collect();
        let worst = share.iter().cloned().fold(0.0, f64::max);
        // balanced to within a row's work (~380 px) of the ideal share
        assert!(worst <= total / n as f64 + 400.0, "n={n}: {share:?}");
        // the same picture on every band split
        let many = render(400, 400, [0; 4], &layers, Backend::Fused, n);
        assert!(many == out, "threads {n} differ");
    }
    assert_eq!(threads_for_work(&tris, lo, hi, 8), 1); // ~113k px: one thread
    assert_eq!(threads_for_work(&tris, lo, hi, 0), 1);
    let huge = grid_mesh(4, 4, [0.0, 0.0, 1900.0, 1000.0], 0.0, (2, 2), &mut rng);
    let t2 = setup_layers(&[layer(&tex, 2, 2, &huge, None)]);
    assert_eq!(threads_for_work(&t2, 0, 1080, 64), 13); // 1.9M px
    assert_eq!(threads_for_work(&t2, 0, 1080, 2), 2);
}
