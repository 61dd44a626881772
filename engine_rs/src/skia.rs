//! tiny-skia backend: `PixmapMut::from_bytes` over the caller's frame, one
//! non-anti-aliased path fill per triangle with a bilinear `Pattern` shader
//! whose `Transform` is the triangle's texture → frame affine.
//!
//! tiny-skia puts pixel centres at half-integers; the contract puts them at
//! integers, so paths and patterns are shifted by half a pixel. The colour
//! matrix and the keep mask are not tiny-skia features: both are applied to
//! a copy of the texture first (the clamp then acts per texel instead of per
//! sample, and the mask multiplies texels before filtering, not the filtered
//! sample: the two agree where mask and texture are smooth). Known
//! departures from the contract, measured by the parity tests: tiny-skia's
//! own edge rounding decides pixels whose centres lie within ~1/64 px of an
//! edge, a triangle whose *source* is degenerate draws nothing (its pattern
//! transform has no inverse), and a pure-translation pattern is sampled
//! nearest-neighbour (tiny-skia's choice).

use tiny_skia::{
    FillRule, FilterQuality, Paint, PathBuilder, Pattern, PixmapMut, PixmapRef, SpreadMode,
    Transform,
};

use crate::layer::{
    apply_color, bands, covered_rows, setup_layers, ComposeError, Frame, Layer, Tri,
};

const MIN_BAND_ROWS: usize = 16;

/// Premultiplied texture with the colour matrix and the keep mask baked in
/// (or `None`: borrow it as is).
fn bake(l: &Layer<'_>) -> Option<Vec<u8>> {
    if l.color.is_none() && l.keep.is_none() {
        return None;
    }
    let mut out = vec![0u8; l.texture.len()];
    for (t, (o, p)) in out
        .chunks_exact_mut(4)
        .zip(l.texture.chunks_exact(4))
        .enumerate()
    {
        let mut s = [p[0] as f32, p[1] as f32, p[2] as f32, p[3] as f32];
        if let Some(m) = &l.color {
            s = apply_color(m, s);
        }
        if let Some(keep) = l.keep {
            let k = keep[t] as f32 * (1.0 / 255.0);
            s = s.map(|v| v * k);
        }
        for c in 0..4 {
            o[c] = (s[c] + 0.5) as u8;
        }
    }
    Some(out)
}

/// Pattern transform (texture → band device space, tiny-skia conventions)
/// for a triangle whose frame → texture affine is `tri.affine`.
fn pattern_transform(tri: &Tri, band_lo: usize) -> Option<Transform> {
    let [ua, ub, uc, va, vb, vc] = tri.affine;
    let det = ua * vb - ub * va;
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let (p, q, r, s) = (vb / det, -ub / det, -va / det, ua / det);
    let (ox, oy) = (0.5 + uc, 0.5 + vc);
    let tx = -(p * ox + q * oy) + 0.5;
    let ty = -(r * ox + s * oy) + 0.5 - band_lo as f64;
    Some(Transform::from_row(
        p as f32, r as f32, q as f32, s as f32, tx as f32, ty as f32,
    ))
}

fn draw_band(
    band: &mut [u8],
    lo: usize,
    hi: usize,
    width: usize,
    layers: &[Layer<'_>],
    textures: &[&[u8]],
    tris: &[Vec<Tri>],
) -> Result<(), ComposeError> {
    let mut pixmap = PixmapMut::from_bytes(band, width as u32, (hi - lo) as u32)
        .ok_or_else(|| ComposeError("tiny-skia refused the frame buffer".into()))?;
    for ((l, tex), ts) in layers.iter().zip(textures).zip(tris) {
        let pixref = PixmapRef::from_bytes(tex, l.tex_width as u32, l.tex_height as u32)
            .ok_or_else(|| ComposeError("tiny-skia refused a texture".into()))?;
        for tri in ts {
            if tri.row_hi < lo as i64 || tri.row_lo >= hi as i64 {
                continue;
            }
            let Some(ts) = pattern_transform(tri, lo) else {
                continue;
            };
            let mut pb = PathBuilder::new();
            let dy = 0.5 - lo as f32;
            let v = &tri.fv;
            pb.move_to(v[0][0] + 0.5, v[0][1] + dy);
            pb.line_to(v[1][0] + 0.5, v[1][1] + dy);
            pb.line_to(v[2][0] + 0.5, v[2][1] + dy);
            pb.close();
            let Some(path) = pb.finish() else { continue };
            let paint = Paint {
                shader: Pattern::new(pixref, SpreadMode::Pad, FilterQuality::Bilinear, 1.0, ts),
                anti_alias: false,
                ..Paint::default()
            };
            pixmap.fill_path(
                &path,
                &paint,
                FillRule::Winding,
                Transform::identity(),
                None,
            );
        }
    }
    Ok(())
}

/// Composite (arguments already validated).
pub fn composite(
    frame: &mut Frame<'_>,
    layers: &[Layer<'_>],
    threads: usize,
) -> Result<(), ComposeError> {
    let tris = setup_layers(layers);
    let baked: Vec<Option<Vec<u8>>> = layers.iter().map(bake).collect();
    let textures: Vec<&[u8]> = layers
        .iter()
        .zip(&baked)
        .map(|(l, b)| b.as_deref().unwrap_or(l.texture))
        .collect();
    let (lo, hi) = covered_rows(&tris, frame.height);
    let width = frame.width;
    let stride = width * 4;
    let bands = bands(lo, hi, threads, MIN_BAND_ROWS);
    let mut rest = &mut frame.data[lo * stride..hi * stride];
    let mut chunks = Vec::with_capacity(bands.len());
    for &(a, b) in &bands {
        let (head, tail) = rest.split_at_mut((b - a) * stride);
        chunks.push((head, a, b));
        rest = tail;
    }
    let (tris, textures) = (&tris, &textures);
    std::thread::scope(|s| {
        let mut it = chunks.into_iter();
        let first = it.next();
        let handles: Vec<_> = it
            .map(|(chunk, a, b)| {
                s.spawn(move || draw_band(chunk, a, b, width, layers, textures, tris))
            })
            .collect();
        let mut result = match first {
            Some((chunk, a, b)) => draw_band(chunk, a, b, width, layers, textures, tris),
            None => Ok(()),
        };
        for h in handles {
            let r = h
                .join()
                .unwrap_or_else(|_| Err(ComposeError("tiny-skia band panicked".into())));
            result = result.and(r);
        }
        result
    })
}
