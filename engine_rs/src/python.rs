//! Thin pyo3 layer: argument checking and GIL handling only.

use numpy::{
    Element, PyArray, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray, PyReadwriteArray3,
    PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PySequence, PyTuple};

use crate::outline::BoxMap;
use crate::synth::{CloneComponent, Image};
use crate::{Backend, Frame, Layer};

/// Premultiply an `(H, W, 4) uint8` C-contiguous RGBA array in place.
#[pyfunction]
fn premultiply(py: Python<'_>, mut image: PyReadwriteArray3<'_, u8>) -> PyResult<()> {
    let shape = image.shape().to_vec();
    if shape[2] != 4 {
        return Err(PyValueError::new_err(format!(
            "expected an (H, W, 4) RGBA array, got shape {:?}",
            shape
        )));
    }
    let slice = image
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err("RGBA array must be C-contiguous"))?;
    py.detach(|| crate::pixels::premultiply_rgba8(slice))
        .map_err(PyValueError::new_err)
}

fn value_error(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

/// `obj` as a numpy array of element `T` with `ndim` dimensions whose
/// sizes match `want` (`None` = any), C-contiguous; a clear `ValueError`
/// otherwise.
fn typed_array<'py, T: Element, D: numpy::ndarray::Dimension>(
    obj: &Bound<'py, PyAny>,
    what: &str,
    want: &[Option<usize>],
    layout: &str,
) -> PyResult<Bound<'py, PyArray<T, D>>> {
    let py = obj.py();
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        let ty = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".into());
        value_error(format!("{what}: expected a numpy {layout} array, got {ty}"))
    })?;
    let want_dtype = numpy::dtype::<T>(py);
    if !arr.dtype().is_equiv_to(&want_dtype) {
        return Err(value_error(format!(
            "{what}: expected dtype {}, got {} (shape {:?})",
            want_dtype,
            arr.dtype(),
            arr.shape()
        )));
    }
    let shape = arr.shape();
    let ok = shape.len() == want.len()
        && shape
            .iter()
            .zip(want)
            .all(|(&s, w)| w.is_none_or(|w| s == w));
    if !ok {
        return Err(value_error(format!(
            "{what}: expected shape {layout}, got {shape:?}"
        )));
    }
    if !arr.is_c_contiguous() {
        return Err(value_error(format!(
            "{what}: array must be C-contiguous (use numpy.ascontiguousarray)"
        )));
    }
    Ok(arr.cast::<PyArray<T, D>>()?.clone())
}

fn readonly<'py, T: Element, D: numpy::ndarray::Dimension>(
    arr: &Bound<'py, PyArray<T, D>>,
    what: &str,
) -> PyResult<PyReadonlyArray<'py, T, D>> {
    arr.try_readonly().map_err(|e| {
        value_error(format!(
            "{what}: cannot be read while the frame is written ({e}); does it share memory with the frame?"
        ))
    })
}

fn slice<'a, T: Element, D: numpy::ndarray::Dimension>(
    arr: &'a PyReadonlyArray<'_, T, D>,
    what: &str,
) -> PyResult<&'a [T]> {
    arr.as_slice()
        .map_err(|e| value_error(format!("{what}: {e}")))
}

/// The layer arrays, borrowed read-only for the duration of the call.
struct LayerArrays<'py> {
    texture: PyReadonlyArray<'py, u8, numpy::Ix3>,
    src: PyReadonlyArray<'py, f32, numpy::Ix2>,
    dst: PyReadonlyArray<'py, f32, numpy::Ix2>,
    triangles: PyReadonlyArray<'py, i32, numpy::Ix2>,
    color: Option<[f32; 12]>,
    keep: Option<PyReadonlyArray<'py, u8, numpy::Ix2>>,
}

fn layer_arrays<'py>(item: &Bound<'py, PyAny>, li: usize) -> PyResult<LayerArrays<'py>> {
    let tup = item.cast::<PyTuple>().map_err(|_| {
        value_error(format!(
            "layer {li}: expected a tuple (texture, src, dst, triangles, color[, keep])"
        ))
    })?;
    if tup.len() != 5 && tup.len() != 6 {
        return Err(value_error(format!(
            "layer {li}: expected 5 or 6 items (texture, src, dst, triangles, color[, keep]), got {}",
            tup.len()
        )));
    }
    let texture = typed_array::<u8, numpy::Ix3>(
        &tup.get_item(0)?,
        &format!("layer {li} texture"),
        &[None, None, Some(4)],
        "(h, w, 4) uint8",
    )?;
    let src = typed_array::<f32, numpy::Ix2>(
        &tup.get_item(1)?,
        &format!("layer {li} src"),
        &[None, Some(2)],
        "(n, 2) float32",
    )?;
    let n = src.shape()[0];
    let dst = typed_array::<f32, numpy::Ix2>(
        &tup.get_item(2)?,
        &format!("layer {li} dst"),
        &[Some(n), Some(2)],
        &format!("({n}, 2) float32 (as many vertices as src)"),
    )?;
    let triangles = typed_array::<i32, numpy::Ix2>(
        &tup.get_item(3)?,
        &format!("layer {li} triangles"),
        &[None, Some(3)],
        "(T, 3) int32",
    )?;
    let color_obj = tup.get_item(4)?;
    let color = if color_obj.is_none() {
        None
    } else {
        let what = format!("layer {li} color");
        let c = typed_array::<f32, numpy::Ix2>(
            &color_obj,
            &what,
            &[Some(3), Some(4)],
            "(3, 4) float32",
        )?;
        let c = readonly(&c, &what)?;
        let s = slice(&c, &what)?;
        let mut m = [0f32; 12];
        m.copy_from_slice(s);
        Some(m)
    };
    let keep = if tup.len() < 6 || tup.get_item(5)?.is_none() {
        None
    } else {
        let what = format!("layer {li} keep");
        let (th, tw) = (texture.shape()[0], texture.shape()[1]);
        let k = typed_array::<u8, numpy::Ix2>(
            &tup.get_item(5)?,
            &what,
            &[Some(th), Some(tw)],
            &format!("({th}, {tw}) uint8 (the texture's size)"),
        )?;
        Some(readonly(&k, &what)?)
    };
    Ok(LayerArrays {
        texture: readonly(&texture, &format!("layer {li} texture"))?,
        src: readonly(&src, &format!("layer {li} src"))?,
        dst: readonly(&dst, &format!("layer {li} dst"))?,
        triangles: readonly(&triangles, &format!("layer {li} triangles"))?,
        color,
        keep,
    })
}

/// Composite `layers` onto `frame` in place.
///
/// `frame`: C-contiguous, writeable `(H, W, 4) uint8` RGBA, written in place.
/// `layers`: sequence of `(texture, src, dst, triangles, color[, keep])`
/// tuples: texture `(h, w, 4) uint8` premultiplied RGBA, src and dst `(n, 2)
/// float32` vertex positions (texture / frame pixels, pixel centres at
/// integers), triangles `(T, 3) int32`, color `(3, 4) float32` or None, keep
/// `(h, w) uint8` occlusion mask (sampled like the texture, scales the
/// sample by keep/255) or None.
/// `backend`: one of `backends()` (default `DEFAULT_BACKEND`); `threads`:
/// 0 = automatic (fused: a thread per 150k shaded pixels, at most one per
/// core; tiny-skia: one per core). The GIL is released while drawing. Bad arguments raise
/// `ValueError`.
#[pyfunction]
#[pyo3(signature = (frame, layers, backend=None, threads=0))]
fn composite(
    py: Python<'_>,
    frame: &Bound<'_, PyAny>,
    layers: &Bound<'_, PyAny>,
    backend: Option<&str>,
    threads: usize,
) -> PyResult<()> {
    let backend = match backend {
        None => Backend::DEFAULT,
        Some(name) => Backend::parse(name).map_err(|e| value_error(e.0))?,
    };
    let frame =
        typed_array::<u8, numpy::Ix3>(frame, "frame", &[None, None, Some(4)], "(H, W, 4) uint8")?;
    let mut frame = frame.try_readwrite().map_err(|e| {
        value_error(format!(
            "frame: cannot be written ({e}); is it a read-only array?"
        ))
    })?;
    let seq = layers
        .cast::<PySequence>()
        .map_err(|_| value_error("layers: expected a sequence of layer tuples".into()))?;
    let mut arrays = Vec::with_capacity(seq.len()?);
    for li in 0..seq.len()? {
        arrays.push(layer_arrays(&seq.get_item(li)?, li)?);
    }
    let mut views = Vec::with_capacity(arrays.len());
    for (li, a) in arrays.iter().enumerate() {
        let shape = a.texture.shape();
        views.push(Layer {
            texture: slice(&a.texture, &format!("layer {li} texture"))?,
            tex_width: shape[1],
            tex_height: shape[0],
            src: slice(&a.src, &format!("layer {li} src"))?,
            dst: slice(&a.dst, &format!("layer {li} dst"))?,
            triangles: slice(&a.triangles, &format!("layer {li} triangles"))?,
            color: a.color,
            keep: match &a.keep {
                Some(k) => Some(slice(k, &format!("layer {li} keep"))?),
                None => None,
            },
        });
    }
    let shape = frame.shape().to_vec();
    let data: &mut [u8] = if shape[0] * shape[1] == 0 {
        &mut []
    } else {
        frame
            .as_slice_mut()
            .map_err(|e| value_error(format!("frame: {e}")))?
    };
    let mut fr = Frame {
        data,
        width: shape[1],
        height: shape[0],
    };
    py.detach(|| crate::composite(&mut fr, &views, backend, threads))
        .map_err(|e| value_error(e.0))
}

/// Names of the compositor backends compiled into this build.
#[pyfunction]
fn backends() -> Vec<&'static str> {
    Backend::all().into_iter().map(|b| b.name()).collect()
}

/// The GPU adapter the `wgpu` backend renders on; `RuntimeError` saying why
/// when there is none (no Vulkan driver, or a build without that feature).
#[pyfunction]
fn wgpu_adapter(py: Python<'_>) -> PyResult<String> {
    #[cfg(feature = "wgpu")]
    {
        py.detach(crate::wgpu_adapter_info)
            .map_err(pyo3::exceptions::PyRuntimeError::new_err)
    }
    #[cfg(not(feature = "wgpu"))]
    {
        let _ = py;
        Err(pyo3::exceptions::PyRuntimeError::new_err(
            "this build of pyengine._native has no wgpu backend (cargo feature `wgpu`)",
        ))
    }
}

/// `obj` as an owned `Vec<T>` of a C-contiguous numpy array of `T` with `want` dims.
fn owned<T: Element + Copy, D: numpy::ndarray::Dimension>(
    obj: &Bound<'_, PyAny>,
    what: &str,
    want: &[Option<usize>],
    layout: &str,
) -> PyResult<(Vec<T>, Vec<usize>)> {
    let a = typed_array::<T, D>(obj, what, want, layout)?;
    let r = readonly(&a, what)?;
    Ok((slice(&r, what)?.to_vec(), a.shape().to_vec()))
}

/// Eq. 16's robust colour distributions (`engine_rs::colour`) of several
/// groups of pixels gathered from `boxes` (`(n, 4) float32`, RGB first):
/// `groups` is a sequence of `(box index, rows (k,) int64, weights (k,)
/// float64 or None)`. Returns `(means (G, 3), covariances (G, 3, 3))`
/// float64; the GIL is released while computing.
#[pyfunction]
#[pyo3(signature = (boxes, groups, cutoff=6.25, iters=4))]
fn robust_distributions<'py>(
    py: Python<'py>,
    boxes: &Bound<'py, PyAny>,
    groups: &Bound<'py, PyAny>,
    cutoff: f64,
    iters: usize,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let bseq = boxes
        .cast::<PySequence>()
        .map_err(|_| value_error("boxes: expected a sequence of arrays".into()))?;
    let mut box_arrays = Vec::with_capacity(bseq.len()?);
    for bi in 0..bseq.len()? {
        let what = format!("box {bi}");
        let a = typed_array::<f32, numpy::Ix2>(
            &bseq.get_item(bi)?,
            &what,
            &[None, Some(4)],
            "(n, 4) float32",
        )?;
        box_arrays.push(readonly(&a, &what)?);
    }
    let gseq = groups
        .cast::<PySequence>()
        .map_err(|_| value_error("groups: expected a sequence of tuples".into()))?;
    struct G<'py> {
        b: usize,
        rows: PyReadonlyArray<'py, i64, numpy::Ix1>,
        weights: Option<PyReadonlyArray<'py, f64, numpy::Ix1>>,
    }
    let mut gs = Vec::with_capacity(gseq.len()?);
    for gi in 0..gseq.len()? {
        let item = gseq.get_item(gi)?;
        let t = item.cast::<PyTuple>().map_err(|_| {
            value_error(format!("group {gi}: expected a tuple (box, rows, weights)"))
        })?;
        if t.len() != 3 {
            return Err(value_error(format!(
                "group {gi}: expected 3 items (box, rows, weights), got {}",
                t.len()
            )));
        }
        let b: usize = t.get_item(0)?.extract()?;
        if b >= box_arrays.len() {
            return Err(value_error(format!(
                "group {gi}: box {b} out of range 0..{}",
                box_arrays.len()
            )));
        }
        let what = format!("group {gi} rows");
        let r = typed_array::<i64, numpy::Ix1>(&t.get_item(1)?, &what, &[None], "(k,) int64")?;
        let k = r.shape()[0];
        let rows = readonly(&r, &what)?;
        let wobj = t.get_item(2)?;
        let weights = if wobj.is_none() {
            None
        } else {
            let what = format!("group {gi} weights");
            let w = typed_array::<f64, numpy::Ix1>(
                &wobj,
                &what,
                &[Some(k)],
                &format!("({k},) float64"),
            )?;
            Some(readonly(&w, &what)?)
        };
        gs.push(G { b, rows, weights });
    }
    let mut views = Vec::with_capacity(gs.len());
    for (gi, g) in gs.iter().enumerate() {
        views.push(crate::colour::Group {
            box_values: slice(&box_arrays[g.b], &format!("box {}", g.b))?,
            rows: slice(&g.rows, &format!("group {gi} rows"))?,
            weights: match &g.weights {
                Some(w) => Some(slice(w, &format!("group {gi} weights"))?),
                None => None,
            },
        });
    }
    let out = py
        .detach(|| crate::colour::robust_distributions(&views, cutoff, iters))
        .map_err(value_error)?;
    let n = out.len();
    let means: Vec<f64> = out.iter().flat_map(|d| d.mean).collect();
    let covs: Vec<f64> = out
        .iter()
        .flat_map(|d| d.cov.into_iter().flatten())
        .collect();
    Ok((
        PyArray::from_vec(py, means).reshape([n, 3])?.into_any(),
        PyArray::from_vec(py, covs).reshape([n, 3, 3])?.into_any(),
    ))
}

/// Per channel the two middle order statistics (their mean is the median)
/// of each of `groups`: `(values (n, C) float32 with C >= 3, RGB first, rows
/// (k,) int64 or None for all)`, clipped below at 0. Returns `(G, 3, 2)`
/// float32 `(lower, upper)`; the GIL is released while computing.
#[pyfunction]
fn channel_middles<'py>(
    py: Python<'py>,
    groups: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let gseq = groups
        .cast::<PySequence>()
        .map_err(|_| value_error("groups: expected a sequence of (values, rows) tuples".into()))?;
    struct G<'py> {
        values: PyReadonlyArray<'py, f32, numpy::Ix2>,
        channels: usize,
        rows: Option<PyReadonlyArray<'py, i64, numpy::Ix1>>,
    }
    let mut gs = Vec::with_capacity(gseq.len()?);
    for gi in 0..gseq.len()? {
        let item = gseq.get_item(gi)?;
        let t = item
            .cast::<PyTuple>()
            .map_err(|_| value_error(format!("group {gi}: expected a tuple (values, rows)")))?;
        if t.len() != 2 {
            return Err(value_error(format!(
                "group {gi}: expected 2 items (values, rows), got {}",
                t.len()
            )));
        }
        let what = format!("group {gi} values");
        let v = typed_array::<f32, numpy::Ix2>(
            &t.get_item(0)?,
            &what,
            &[None, None],
            "(n, C) float32",
        )?;
        let channels = v.shape()[1];
        let values = readonly(&v, &what)?;
        let robj = t.get_item(1)?;
        let rows = if robj.is_none() {
            None
        } else {
            let what = format!("group {gi} rows");
            let r = typed_array::<i64, numpy::Ix1>(&robj, &what, &[None], "(k,) int64")?;
            Some(readonly(&r, &what)?)
        };
        gs.push(G {
            values,
            channels,
            rows,
        });
    }
    let mut views = Vec::with_capacity(gs.len());
    for (gi, g) in gs.iter().enumerate() {
        let values: &[f32] = if g.values.shape()[0] == 0 {
            &[]
        } else {
            slice(&g.values, &format!("group {gi} values"))?
        };
        let rows = match &g.rows {
            Some(r) if r.shape()[0] > 0 => Some(slice(r, &format!("group {gi} rows"))?),
            Some(_) => Some(&[][..]),
            None => None,
        };
        views.push((values, g.channels, rows));
    }
    let out = py
        .detach(|| {
            views
                .iter()
                .enumerate()
                .map(|(gi, &(v, c, r))| {
                    crate::colour::channel_middles(v, c, r).map_err(|e| format!("group {gi}: {e}"))
                })
                .collect::<Result<Vec<_>, _>>()
        })
        .map_err(value_error)?;
    let n = out.len();
    let flat: Vec<f32> = out
        .iter()
        .flat_map(|m| m.iter().flat_map(|&(a, b)| [a, b]))
        .collect();
    Ok(PyArray::from_vec(py, flat).reshape([n, 3, 2])?.into_any())
}

/// Clone-mode texture synthesis of an avatar's components (Eq. 14–15), the
/// matrices registered once; `run` does every component with the GIL
/// released. See `engine_rs::synth`.
#[pyclass(frozen, module = "pyengine._native")]
struct CloneSynth {
    comps: Vec<CloneComponent>,
    n_points: usize,
}

#[pymethods]
impl CloneSynth {
    /// `components`: a sequence of tuples `(box_h, box_w, vertices (Np, 3)
    /// int32, weights (Np, 3) float32, project (k_i, 3 Np) float32, offset
    /// (k_i,) float64, texture_map (k_o, k_i) float64, rows (Nr,) int32 (the
    /// box pixels with a texture), rebuild (k_o + 1, 3 Nr) float32 (their
    /// RGB), alpha_hard and alpha_blend (box_h * box_w * 4,) float32)`;
    /// `n_points`: landmarks per shape (68); `quantize` (default): keep the
    /// eigentexture rows of `rebuild` as int16 with a scale per row
    /// (`engine_rs::synth::CloneComponent::pack`), else the float32 matrices.
    #[new]
    #[pyo3(signature = (components, n_points, quantize = true))]
    fn new(components: &Bound<'_, PyAny>, n_points: usize, quantize: bool) -> PyResult<Self> {
        let seq = components
            .cast::<PySequence>()
            .map_err(|_| value_error("components: expected a sequence of tuples".into()))?;
        let mut comps = Vec::new();
        for ci in 0..seq.len()? {
            let item = seq.get_item(ci)?;
            let t = item
                .cast::<PyTuple>()
                .map_err(|_| value_error(format!("component {ci}: expected a tuple")))?;
            if t.len() != 11 {
                return Err(value_error(format!(
                    "component {ci}: expected 11 items, got {}",
                    t.len()
                )));
            }
            let w = |k: &str| format!("component {ci} {k}");
            let box_h: usize = t.get_item(0)?.extract()?;
            let box_w: usize = t.get_item(1)?.extract()?;
            let n = box_h * box_w * 4;
            let (verts, vs) = owned::<i32, numpy::Ix2>(
                &t.get_item(2)?,
                &w("vertices"),
                &[None, Some(3)],
                "(Np, 3) int32",
            )?;
            let np_ = vs[0];
            let (weights, _) = owned::<f32, numpy::Ix2>(
                &t.get_item(3)?,
                &w("weights"),
                &[Some(np_), Some(3)],
                "(Np, 3) float32",
            )?;
            let (project, ps) = owned::<f32, numpy::Ix2>(
                &t.get_item(4)?,
                &w("project"),
                &[None, Some(3 * np_)],
                "(k_i, 3 Np) float32",
            )?;
            let (offset, _) = owned::<f64, numpy::Ix1>(
                &t.get_item(5)?,
                &w("offset"),
                &[Some(ps[0])],
                "(k_i,) float64",
            )?;
            let (texture_map, ms) = owned::<f64, numpy::Ix2>(
                &t.get_item(6)?,
                &w("texture_map"),
                &[None, Some(ps[0])],
                "(k_o, k_i) float64",
            )?;
            let (rows, rs) =
                owned::<i32, numpy::Ix1>(&t.get_item(7)?, &w("rows"), &[None], "(Nr,) int32")?;
            let (rebuild, _) = owned::<f32, numpy::Ix2>(
                &t.get_item(8)?,
                &w("rebuild"),
                &[Some(ms[0] + 1), Some(3 * rs[0])],
                "(k_o + 1, 3 Nr) float32",
            )?;
            let (hard, _) = owned::<f32, numpy::Ix1>(
                &t.get_item(9)?,
                &w("alpha_hard"),
                &[Some(n)],
                "(n,) float32",
            )?;
            let (blend, _) = owned::<f32, numpy::Ix1>(
                &t.get_item(10)?,
                &w("alpha_blend"),
                &[Some(n)],
                "(n,) float32",
            )?;
            if verts.iter().chain(&rows).any(|&v| v < 0) {
                return Err(value_error(format!("component {ci}: a negative index")));
            }
            let comp = CloneComponent {
                box_h,
                box_w,
                probe_vertices: verts
                    .chunks_exact(3)
                    .map(|v| [v[0] as u32, v[1] as u32, v[2] as u32])
                    .collect(),
                probe_weights: weights
                    .chunks_exact(3)
                    .map(|v| [v[0], v[1], v[2]])
                    .collect(),
                project,
                offset,
                texture_map,
                rows: rows.iter().map(|&r| r as u32).collect(),
                rebuild,
                alpha: [hard, blend],
                packed: None,
            };
            comp.validate(n_points)
                .map_err(|e| value_error(format!("component {ci}: {e}")))?;
            comps.push(if quantize { comp.pack() } else { comp });
        }
        Ok(CloneSynth { comps, n_points })
    }

    /// Synthesise every component for one frame: `frame` `(H, W, 3|4)`
    /// uint8 (RGB first), `points` `(n_points, 2)` float64 frame landmarks,
    /// `blend` the Eq. 17 alpha (else hard edges). Returns one tuple per
    /// component `(texture (box_h, box_w, 4) uint8 premultiplied, box
    /// (box_h * box_w, 4) float32, samples (Np * 3,) float32, lambda (k_i,)
    /// float64)`, fresh arrays. The GIL is released while computing.
    fn run<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        points: &Bound<'py, PyAny>,
        blend: bool,
    ) -> PyResult<Vec<Bound<'py, PyTuple>>> {
        let f = typed_array::<u8, numpy::Ix3>(
            frame,
            "frame",
            &[None, None, None],
            "(H, W, 3|4) uint8",
        )?;
        let shape = f.shape().to_vec();
        if !(shape[2] == 3 || shape[2] == 4) || shape[0] == 0 || shape[1] == 0 {
            return Err(value_error(format!(
                "frame: expected shape (H, W, 3|4) uint8 with H, W > 0, got {shape:?}"
            )));
        }
        let fr = readonly(&f, "frame")?;
        let data = slice(&fr, "frame")?;
        let p = typed_array::<f64, numpy::Ix2>(
            points,
            "points",
            &[Some(self.n_points), Some(2)],
            &format!("({}, 2) float64", self.n_points),
        )?;
        let pr = readonly(&p, "points")?;
        let pts = slice(&pr, "points")?;
        if let Some(k) = pts.iter().position(|v| !v.is_finite()) {
            return Err(value_error(format!(
                "points: landmark {} is not finite",
                k / 2
            )));
        }
        let img = Image {
            data,
            width: shape[1],
            height: shape[0],
            channels: shape[2],
        };
        let outs: Vec<_> =
            py.detach(|| self.comps.iter().map(|c| c.run(&img, pts, blend)).collect());
        let mut result = Vec::with_capacity(outs.len());
        for (c, o) in self.comps.iter().zip(outs) {
            let tex = PyArray::from_vec(py, o.texture).reshape([c.box_h, c.box_w, 4])?;
            let boxv = PyArray::from_vec(py, o.box_values).reshape([c.box_h * c.box_w, 4])?;
            let samples = PyArray::from_vec(py, o.samples);
            let lam = PyArray::from_vec(py, o.lambda);
            result.push(PyTuple::new(
                py,
                [
                    tex.into_any(),
                    boxv.into_any(),
                    samples.into_any(),
                    lam.into_any(),
                ],
            )?);
        }
        Ok(result)
    }

    /// Bytes of registered matrices.
    #[getter]
    fn nbytes(&self) -> usize {
        self.comps
            .iter()
            .map(|c| {
                c.matrix_bytes()
                    + 4 * (c.alpha[0].len() + c.alpha[1].len())
                    + 8 * (c.offset.len() + c.texture_map.len())
                    + 16 * c.probe_vertices.len()
                    + 4 * c.rows.len()
            })
            .sum()
    }
}

/// The keep mask that holds a wider avatar inside the person's outline, for
/// one box of the canonical grid (`engine_rs::outline`); `run` releases the
/// GIL.
#[pyclass(frozen, module = "pyengine._native")]
struct InsideOutline {
    map: BoxMap,
    n_points: usize,
}

#[pymethods]
impl InsideOutline {
    /// `h, w`: the box; `vertices (h * w, 3) int32`, `weights (h * w, 3)
    /// float32`: each box pixel's frame position as a combination of three
    /// landmarks; `has (h * w,) bool`: the pixels on the mesh;
    /// `n_points`: landmarks per shape (68).
    #[new]
    fn new(
        h: usize,
        w: usize,
        vertices: &Bound<'_, PyAny>,
        weights: &Bound<'_, PyAny>,
        has: &Bound<'_, PyAny>,
        n_points: usize,
    ) -> PyResult<Self> {
        let n = h * w;
        let (verts, _) = owned::<i32, numpy::Ix2>(
            vertices,
            "vertices",
            &[Some(n), Some(3)],
            &format!("({n}, 3) int32"),
        )?;
        let (wts, _) = owned::<f32, numpy::Ix2>(
            weights,
            "weights",
            &[Some(n), Some(3)],
            &format!("({n}, 3) float32"),
        )?;
        let (has, _) = owned::<bool, numpy::Ix1>(has, "has", &[Some(n)], &format!("({n},) bool"))?;
        if verts.iter().any(|&v| v < 0) {
            return Err(value_error("vertices: a negative index".into()));
        }
        if n_points < 46 {
            return Err(value_error(format!(
                "n_points: the outline needs the 68-point layout, got {n_points}"
            )));
        }
        let map = BoxMap {
            h,
            w,
            vertices: verts
                .chunks_exact(3)
                .map(|v| [v[0] as u32, v[1] as u32, v[2] as u32])
                .collect(),
            weights: wts.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
            has,
        };
        map.validate(n_points).map_err(value_error)?;
        Ok(InsideOutline { map, n_points })
    }

    /// The box's keep values `(h, w) uint8` for `source` and `target`
    /// landmarks `(n_points, 2) float64` and a soft edge of `soft` (> 0) ×
    /// the eye-corner distance, or None when the avatar's jaw lies inside
    /// the person's outline. The GIL is released while computing.
    fn run<'py>(
        &self,
        py: Python<'py>,
        source: &Bound<'py, PyAny>,
        target: &Bound<'py, PyAny>,
        soft: f64,
    ) -> PyResult<Option<Bound<'py, PyArray<u8, numpy::Ix2>>>> {
        if !(soft.is_finite() && soft > 0.0) {
            return Err(value_error(format!(
                "soft: expected a finite value > 0, got {soft}"
            )));
        }
        let layout = format!("({}, 2) float64", self.n_points);
        let want = [Some(self.n_points), Some(2)];
        let (src, _) = owned::<f64, numpy::Ix2>(source, "source", &want, &layout)?;
        let (tgt, _) = owned::<f64, numpy::Ix2>(target, "target", &want, &layout)?;
        for (what, p) in [("source", &src), ("target", &tgt)] {
            if let Some(k) = p.iter().position(|v| !v.is_finite()) {
                return Err(value_error(format!(
                    "{what}: landmark {} is not finite",
                    k / 2
                )));
            }
        }
        let out = py.detach(|| crate::outline::inside_outline(&self.map, &src, &tgt, soft));
        match out {
            None => Ok(None),
            Some(v) => Ok(Some(
                PyArray::from_vec(py, v).reshape([self.map.h, self.map.w])?,
            )),
        }
    }
}

/// One frame of the occlusion mask in one pass (`engine_rs::occlusion`): the level's
/// constants and the tracker's settings registered once, the memory between frames kept
/// here; `update` releases the GIL.
#[pyclass(module = "pyengine._native")]
struct OcclusionPass {
    geo: crate::occlusion::Geometry,
    params: crate::occlusion::Params,
    state: crate::occlusion::State,
    n_points: usize,
}

fn vec_of<T: Element + Copy>(
    obj: &Bound<'_, PyAny>,
    what: &str,
    n: Option<usize>,
    layout: &str,
) -> PyResult<Vec<T>> {
    Ok(owned::<T, numpy::Ix1>(obj, what, &[n], layout)?.0)
}

fn index_vec(obj: &Bound<'_, PyAny>, what: &str, n: Option<usize>) -> PyResult<Vec<usize>> {
    let v = vec_of::<i64>(obj, what, n, "(n,) int64")?;
    if v.iter().any(|&i| i < 0) {
        return Err(value_error(format!("{what}: a negative index")));
    }
    Ok(v.into_iter().map(|i| i as usize).collect())
}

fn kernel_of(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Option<crate::occlusion::Kernel>> {
    if obj.is_none() {
        return Ok(None);
    }
    let (k, shape) = owned::<u8, numpy::Ix2>(obj, what, &[None, None], "(h, w) uint8")?;
    crate::occlusion::Kernel::centred(&k, shape[0], shape[1])
        .map(Some)
        .map_err(value_error)
}

#[pymethods]
impl OcclusionPass {
    /// The fine level's reference frame `h, w`; `pix (P,) int64` its face pixels (flat),
    /// `grey_weight (P,) float32`; `inside_u8 (h, w) uint8` (0/1); on the cells
    /// (`ceil(h/2) × ceil(w/2)`): `inside_255`, `inv_den` (or None: no blur), `face_weight`
    /// float32; the cells' own pixels `sub_pix (n,) int64` with their warp `sub_vert (n, 3)
    /// int64`, `sub_weight (n, 3) float32`; `colour`: None or `(mean (2, n), inv_sd (2, n),
    /// valid (n,) float32, probe (k,) int64)`; `kernels`: `(open, motion, close, grow)`,
    /// each None or an `(h, w) uint8` structuring element (anchored at its centre);
    /// `least`: the smallest blob kept in pixels (0: none); `blur_sigma` the Gaussian's σ
    /// on the cells (0: none).
    #[new]
    #[allow(clippy::too_many_arguments)]
    fn new(
        h: usize,
        w: usize,
        pix: &Bound<'_, PyAny>,
        grey_weight: &Bound<'_, PyAny>,
        inside_u8: &Bound<'_, PyAny>,
        inside_255: &Bound<'_, PyAny>,
        inv_den: &Bound<'_, PyAny>,
        face_weight: &Bound<'_, PyAny>,
        sub_pix: &Bound<'_, PyAny>,
        sub_vert: &Bound<'_, PyAny>,
        sub_weight: &Bound<'_, PyAny>,
        colour: &Bound<'_, PyAny>,
        kernels: &Bound<'_, PyAny>,
        lo: f64,
        hi: f64,
        colour_lo: f64,
        colour_hi: f64,
        least: f64,
        confirm: bool,
        blur_sigma: f64,
        decay: f64,
        n_points: usize,
    ) -> PyResult<Self> {
        use crate::occlusion::{Colour, Geometry, Params, State};
        if h < 2 || w < 2 {
            return Err(value_error(format!("reference frame {h}×{w}: too small")));
        }
        if !(0.0 < lo && lo < hi && 0.0 < colour_lo && colour_lo < colour_hi) {
            return Err(value_error(
                "need 0 < lo < hi and 0 < colour_lo < colour_hi".into(),
            ));
        }
        let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
        let pix = index_vec(pix, "pix", None)?;
        let np_ = pix.len();
        let grey_weight = vec_of::<f32>(grey_weight, "grey_weight", Some(np_), "(P,) float32")?;
        let inside_u8 =
            owned::<u8, numpy::Ix2>(inside_u8, "inside_u8", &[Some(h), Some(w)], "(h, w) uint8")?.0;
        let cells = |o: &Bound<'_, PyAny>, what: &str| -> PyResult<Vec<f32>> {
            Ok(owned::<f32, numpy::Ix2>(o, what, &[Some(h2), Some(w2)], "(h2, w2) float32")?.0)
        };
        let inside_255 = cells(inside_255, "inside_255")?;
        let inv_den = if inv_den.is_none() {
            None
        } else {
            Some(cells(inv_den, "inv_den")?)
        };
        let face_weight = cells(face_weight, "face_weight")?;
        let sub_pix = index_vec(sub_pix, "sub_pix", None)?;
        let m = sub_pix.len();
        let sv =
            owned::<i64, numpy::Ix2>(sub_vert, "sub_vert", &[Some(m), Some(3)], "(n, 3) int64")?.0;
        if sv.iter().any(|&v| v < 0) {
            return Err(value_error("sub_vert: a negative index".into()));
        }
        let sw = owned::<f32, numpy::Ix2>(
            sub_weight,
            "sub_weight",
            &[Some(m), Some(3)],
            "(n, 3) float32",
        )?
        .0;
        let colour = if colour.is_none() {
            None
        } else {
            let t = colour.cast::<PyTuple>().map_err(|_| {
                value_error("colour: expected None or a tuple (mean, inv_sd, valid, probe)".into())
            })?;
            if t.len() != 4 {
                return Err(value_error(
                    "colour: expected (mean, inv_sd, valid, probe)".into(),
                ));
            }
            let two = |i: usize, what: &str| -> PyResult<[Vec<f32>; 2]> {
                let v = owned::<f32, numpy::Ix2>(
                    &t.get_item(i)?,
                    what,
                    &[Some(2), Some(m)],
                    "(2, n) float32",
                )?
                .0;
                Ok([v[..m].to_vec(), v[m..].to_vec()])
            };
            Some(Colour {
                mean: two(0, "colour mean")?,
                inv_sd: two(1, "colour inv_sd")?,
                valid: vec_of::<f32>(&t.get_item(2)?, "colour valid", Some(m), "(n,) float32")?,
                probe: index_vec(&t.get_item(3)?, "colour probe", None)?,
            })
        };
        let ks = kernels.cast::<PyTuple>().map_err(|_| {
            value_error("kernels: expected a tuple (open, motion, close, grow)".into())
        })?;
        if ks.len() != 4 {
            return Err(value_error(
                "kernels: expected 4 items (open, motion, close, grow)".into(),
            ));
        }
        let geo = Geometry {
            h,
            w,
            pix,
            grey_weight,
            inside_u8,
            inside_255,
            inv_den,
            face_weight,
            sub_pix,
            sub_vert: sv
                .chunks_exact(3)
                .map(|v| [v[0] as usize, v[1] as usize, v[2] as usize])
                .collect(),
            sub_weight: sw.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
            colour,
        };
        geo.validate(n_points).map_err(value_error)?;
        if blur_sigma > 0.0 && geo.inv_den.is_none() {
            return Err(value_error("inv_den: needed with a blur".into()));
        }
        let params = Params {
            lo,
            hi,
            colour_lo,
            colour_hi,
            open: kernel_of(&ks.get_item(0)?, "open kernel")?,
            motion: kernel_of(&ks.get_item(1)?, "motion kernel")?,
            close: kernel_of(&ks.get_item(2)?, "close kernel")?,
            grow: kernel_of(&ks.get_item(3)?, "grow kernel")?,
            least: least.max(0.0),
            confirm,
            blur_sigma: blur_sigma.max(0.0),
            decay,
        };
        Ok(OcclusionPass {
            geo,
            params,
            state: State::default(),
            n_points,
        })
    }

    /// Forget the previous frames.
    fn reset(&mut self) {
        self.state.reset();
    }

    /// One frame: `residual (≥ P,) float32`, its robust scale `sigma` (> 0), the fitted
    /// landmarks `points (n_points, 2) float32`, the frame `(H, W, C) uint8` C-contiguous
    /// or None (no colour cue). Returns `(mask (h2, w2) float32, fraction, positions (n, 2)
    /// float32 or None)`; the GIL is released while computing.
    fn update<'py>(
        &mut self,
        py: Python<'py>,
        residual: PyReadonlyArray<'py, f32, numpy::Ix1>,
        sigma: f64,
        points: &Bound<'py, PyAny>,
        frame: Option<PyReadonlyArray<'py, u8, numpy::Ix3>>,
    ) -> PyResult<(Bound<'py, PyAny>, f64, Option<Bound<'py, PyAny>>)> {
        let r = slice(&residual, "residual")?;
        if r.len() < self.geo.pix.len() {
            return Err(value_error(format!(
                "residual: {} values for {} pixels",
                r.len(),
                self.geo.pix.len()
            )));
        }
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(value_error(format!(
                "sigma: expected a finite value > 0, got {sigma}"
            )));
        }
        let layout = format!("({}, 2) float32", self.n_points);
        let (pv, _) =
            owned::<f32, numpy::Ix2>(points, "points", &[Some(self.n_points), Some(2)], &layout)?;
        let pts: Vec<[f32; 2]> = pv.chunks_exact(2).map(|v| [v[0], v[1]]).collect();
        let fshape = frame.as_ref().map(|f| f.shape().to_vec());
        let fdata = match &frame {
            Some(f) => Some(slice(f, "frame")?),
            None => None,
        };
        let view = match (fdata, fshape) {
            (Some(d), Some(s)) if s[0] > 0 && s[1] > 0 => Some(crate::occlusion::FrameView {
                data: d,
                h: s[0],
                w: s[1],
                channels: s[2],
            }),
            _ => None,
        };
        let (geo, params, state) = (&self.geo, &self.params, &mut self.state);
        let out = py
            .detach(|| crate::occlusion::update(geo, params, state, r, sigma, &pts, view.as_ref()));
        let (h2, w2) = geo.cells();
        let mask = PyArray::from_vec(py, out.mask)
            .reshape([h2, w2])?
            .into_any();
        let pos = match out.positions {
            Some(p) => {
                let n = p.len();
                let flat: Vec<f32> = p.into_iter().flatten().collect();
                Some(PyArray::from_vec(py, flat).reshape([n, 2])?.into_any())
            }
            None => None,
        };
        Ok((mask, out.fraction, pos))
    }
}

/// The occlusion mask carried into the frame (`engine_rs::occlusion::frame_mask`):
/// `values (n,) float32` at `positions (n, 2) float32` put on an `sh × sw` grid at
/// `rint((pos − lo)·scale)`, blurred with their hit count by σ `sigma`, divided where the
/// count exceeds `min_count`. Returns `(sh, sw) float32`; the GIL is released.
#[pyfunction]
#[pyo3(signature = (values, positions, lo_x, lo_y, scale, sh, sw, sigma=0.8, min_count=0.05))]
#[allow(clippy::too_many_arguments)]
fn occlusion_frame_mask<'py>(
    py: Python<'py>,
    values: &Bound<'py, PyAny>,
    positions: &Bound<'py, PyAny>,
    lo_x: f64,
    lo_y: f64,
    scale: f64,
    sh: usize,
    sw: usize,
    sigma: f64,
    min_count: f32,
) -> PyResult<Bound<'py, PyAny>> {
    let v = typed_array::<f32, numpy::Ix1>(values, "values", &[None], "(n,) float32")?;
    let n = v.shape()[0];
    let p = typed_array::<f32, numpy::Ix2>(
        positions,
        "positions",
        &[Some(n), Some(2)],
        &format!("({n}, 2) float32"),
    )?;
    if !(scale.is_finite()
        && scale > 0.0
        && sigma.is_finite()
        && sigma > 0.0
        && lo_x.is_finite()
        && lo_y.is_finite())
    {
        return Err(value_error(format!("scale {scale}, sigma {sigma}, lo ({lo_x}, {lo_y}): expected finite values, scale and sigma > 0")));
    }
    if sh == 0 || sw == 0 || sh.saturating_mul(sw) > 1 << 26 {
        return Err(value_error(format!(
            "grid {sh}×{sw}: expected a non-empty grid of at most 2^26 cells"
        )));
    }
    let (vr, pr) = (readonly(&v, "values")?, readonly(&p, "positions")?);
    let (vs, ps) = (slice(&vr, "values")?, slice(&pr, "positions")?);
    let pos: Vec<[f32; 2]> = ps.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    let out = py.detach(|| {
        crate::occlusion::frame_mask(vs, &pos, [lo_x, lo_y], scale, sh, sw, sigma, min_count)
    });
    Ok(PyArray::from_vec(py, out).reshape([sh, sw])?.into_any())
}

/// The avatar's keep on an `h × w` texture grid from a frame mask
/// (`engine_rs::occlusion::keep_grid`): the `hs × ws` sample pixels (every `step`-th) with
/// their three landmarks and weights registered once; `run` releases the GIL.
#[pyclass(frozen, module = "pyengine._native")]
struct GridKeep {
    verts: Vec<[usize; 3]>,
    weights: Vec<[f32; 3]>,
    hs: usize,
    ws: usize,
    h: usize,
    w: usize,
    step: usize,
    n_points: usize,
}

#[pymethods]
impl GridKeep {
    /// `verts (hs·ws, 3) int64`, `weights (hs·ws, 3) float32`: each sample pixel's frame
    /// position as a combination of three landmarks (weight 0: unused); the grid `h × w`
    /// sampled every `step` (a power of two ≤ 32) pixels; `n_points` landmarks (68).
    #[new]
    #[allow(clippy::too_many_arguments)]
    fn new(
        verts: &Bound<'_, PyAny>,
        weights: &Bound<'_, PyAny>,
        hs: usize,
        ws: usize,
        h: usize,
        w: usize,
        step: usize,
        n_points: usize,
    ) -> PyResult<Self> {
        let n = hs * ws;
        if n == 0 || h == 0 || w == 0 {
            return Err(value_error("an empty grid".into()));
        }
        if !(step.is_power_of_two() && step <= 32) {
            return Err(value_error(format!(
                "step {step}: expected a power of two ≤ 32"
            )));
        }
        let v = owned::<i64, numpy::Ix2>(
            verts,
            "verts",
            &[Some(n), Some(3)],
            &format!("({n}, 3) int64"),
        )?
        .0;
        if v.iter().any(|&i| i < 0 || i as usize >= n_points) {
            return Err(value_error(format!(
                "verts: an index outside 0..{n_points}"
            )));
        }
        let wt = owned::<f32, numpy::Ix2>(
            weights,
            "weights",
            &[Some(n), Some(3)],
            &format!("({n}, 3) float32"),
        )?
        .0;
        Ok(GridKeep {
            verts: v
                .chunks_exact(3)
                .map(|c| [c[0] as usize, c[1] as usize, c[2] as usize])
                .collect(),
            weights: wt.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            hs,
            ws,
            h,
            w,
            step,
            n_points,
        })
    }

    /// `255 (1 − m)` (`(h, w) uint8`) of `mask (mh, mw) float32` (frame pixel `(x, y)` at mask
    /// `((x − origin)·scale)`, 0 outside) through the landmarks `points (n_points, 2)
    /// float32`; the GIL is released.
    fn run<'py>(
        &self,
        py: Python<'py>,
        mask: &Bound<'py, PyAny>,
        origin_x: f64,
        origin_y: f64,
        scale: f64,
        points: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let m = typed_array::<f32, numpy::Ix2>(mask, "mask", &[None, None], "(mh, mw) float32")?;
        let (mh, mw) = (m.shape()[0], m.shape()[1]);
        if mh == 0 || mw == 0 {
            return Err(value_error("mask: empty".into()));
        }
        if !(scale.is_finite() && scale > 0.0 && origin_x.is_finite() && origin_y.is_finite()) {
            return Err(value_error(format!(
                "scale {scale}, origin ({origin_x}, {origin_y}): expected finite values, scale > 0"
            )));
        }
        let layout = format!("({}, 2) float32", self.n_points);
        let (pv, _) =
            owned::<f32, numpy::Ix2>(points, "points", &[Some(self.n_points), Some(2)], &layout)?;
        let pts: Vec<[f32; 2]> = pv.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        let mr = readonly(&m, "mask")?;
        let ms = slice(&mr, "mask")?;
        let out = py.detach(|| {
            crate::occlusion::keep_grid(
                ms,
                mh,
                mw,
                [origin_x, origin_y],
                scale,
                &self.verts,
                &self.weights,
                &pts,
                self.hs,
                self.ws,
                self.h,
                self.w,
                self.step,
            )
        });
        Ok(PyArray::from_vec(py, out)
            .reshape([self.h, self.w])?
            .into_any())
    }
}

/// Eq. 16's PCA colour matrix (`crate::colour_matrix::pca_matrix`): `params`
/// = source mean (3), source covariance (9, row-major), reference mean (3),
/// reference covariance (9), float64; returns the (3, 4) float32 matrix.
#[pyfunction]
#[pyo3(signature = (params, floor=0.25, rel=1e-4, degenerate_tol=0.15, max_gain=Some(3.0)))]
fn pca_matrix<'py>(
    py: Python<'py>,
    params: PyReadonlyArray<'py, f64, numpy::Ix1>,
    floor: f64,
    rel: f64,
    degenerate_tol: f64,
    max_gain: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let p = params
        .as_slice()
        .map_err(|_| value_error("params must be C-contiguous".into()))?;
    if p.len() != 24 {
        return Err(value_error(format!(
            "params: expected 24 float64 values (mean, cov, mean, cov), got {}",
            p.len()
        )));
    }
    let m3 = |o: usize| {
        [
            [p[o], p[o + 1], p[o + 2]],
            [p[o + 3], p[o + 4], p[o + 5]],
            [p[o + 6], p[o + 7], p[o + 8]],
        ]
    };
    let (sm, sc, rm, rc) = ([p[0], p[1], p[2]], m3(3), [p[12], p[13], p[14]], m3(15));
    let m =
        crate::colour_matrix::pca_matrix(&sm, &sc, &rm, &rc, floor, rel, degenerate_tol, max_gain);
    let flat: Vec<f32> = m.iter().flatten().copied().collect();
    Ok(PyArray::from_vec(py, flat).reshape([3, 4])?.into_any())
}

// ---- transfer_forehead (helper E, issue 14): the forehead blend's texture
/// The forehead blend's premultiplied texture (`crate::transfer_forehead`,
/// the numpy reference `pyengine.avatar.transfer._forehead_alpha_uv`): `u`
/// (nu,) and `v` (nv,) float64 the grid's face-frame positions, `bu`, `bv`
/// the brow line sorted by `u`, `params` = `(u_lo, u_hi, left, right, d,
/// feather, min_rise, rise)`, `skin` RGB. Returns `((nv, nu, 4) uint8, any
/// alpha above 0)`.
#[pyfunction]
fn forehead_blend_texture<'py>(
    py: Python<'py>,
    u: PyReadonlyArray<'py, f64, numpy::Ix1>,
    v: PyReadonlyArray<'py, f64, numpy::Ix1>,
    bu: PyReadonlyArray<'py, f64, numpy::Ix1>,
    bv: PyReadonlyArray<'py, f64, numpy::Ix1>,
    params: (f64, f64, f64, f64, f64, f64, f64, f64),
    skin: (f32, f32, f32),
) -> PyResult<(Bound<'py, PyAny>, bool)> {
    let (us, vs) = (slice(&u, "u")?, slice(&v, "v")?);
    let (bus, bvs) = (slice(&bu, "bu")?, slice(&bv, "bv")?);
    if bus.is_empty() || bus.len() != bvs.len() {
        return Err(value_error(format!(
            "bu, bv: expected as many values, at least one, got {} and {}",
            bus.len(),
            bvs.len()
        )));
    }
    if bus.iter().any(|b| b.is_nan()) || bus.windows(2).any(|w| w[0] > w[1]) {
        return Err(value_error("bu: expected increasing values".into()));
    }
    let (u_lo, u_hi, left, right, d, feather, min_rise, rise) = params;
    let blend = crate::transfer_forehead::ForeheadBlend {
        bu: bus.to_vec(),
        bv: bvs.to_vec(),
        u_lo,
        u_hi,
        left,
        right,
        d,
        feather,
        min_rise,
        rise,
    };
    let (tex, any) = blend.texture(us, vs, [skin.0, skin.1, skin.2]);
    let arr = PyArray::from_vec(py, tex).reshape([vs.len(), us.len(), 4])?;
    Ok((arr.into_any(), any))
}

/// The forehead band's mesh (`crate::transfer_forehead::band_vertices`, the numpy reference
/// `pyengine.avatar.transfer.forehead_layer`): `src`, `dst` (68, 2) float64 landmarks.
/// Returns `(verts_src (24, 2), verts_dst (24, 2) float64, e (x, y), d)`.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn forehead_band<'py>(
    py: Python<'py>,
    src: PyReadonlyArray<'py, f64, numpy::Ix2>,
    dst: PyReadonlyArray<'py, f64, numpy::Ix2>,
    lift: f64,
    band: f64,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, (f64, f64), f64)> {
    for (what, a) in [("src", &src), ("dst", &dst)] {
        if a.shape() != [68, 2] {
            return Err(value_error(format!(
                "{what}: expected shape (68, 2) float64, got {:?}",
                a.shape()
            )));
        }
    }
    let (ss, ds) = (slice(&src, "src")?, slice(&dst, "dst")?);
    let (vs, vd, e, d) = py.detach(|| crate::transfer_forehead::band_vertices(ss, ds, lift, band));
    let (n_s, n_d) = (vs.len() / 2, vd.len() / 2);
    Ok((
        PyArray::from_vec(py, vs).reshape([n_s, 2])?.into_any(),
        PyArray::from_vec(py, vd).reshape([n_d, 2])?.into_any(),
        (e[0], e[1]),
        d,
    ))
}

/// The forehead blend's layer without an occlusion mask
/// (`crate::transfer_forehead::blend_layer`, the numpy reference
/// `pyengine.avatar.transfer.forehead_blend_layer`): `src`, `dst` (68, 2) float64,
/// `constants` = `(texels, side, min_rise, rise)`. Returns `(texture (nv, nu, 4) uint8,
/// corners (4, 2) float64)` or None when the blend is empty.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn forehead_blend<'py>(
    py: Python<'py>,
    src: PyReadonlyArray<'py, f64, numpy::Ix2>,
    dst: PyReadonlyArray<'py, f64, numpy::Ix2>,
    feather_px: f64,
    skin: (f32, f32, f32),
    constants: (f64, f64, f64, f64),
) -> PyResult<Option<(Bound<'py, PyAny>, Bound<'py, PyAny>)>> {
    for (what, a) in [("src", &src), ("dst", &dst)] {
        if a.shape() != [68, 2] {
            return Err(value_error(format!(
                "{what}: expected shape (68, 2) float64, got {:?}",
                a.shape()
            )));
        }
    }
    let (texels, side, min_rise, rise) = constants;
    let k = crate::transfer_forehead::BlendConstants {
        texels,
        side,
        min_rise,
        rise,
    };
    let (ss, ds) = (slice(&src, "src")?, slice(&dst, "dst")?);
    let out = py.detach(|| {
        crate::transfer_forehead::blend_layer(ss, ds, feather_px, [skin.0, skin.1, skin.2], k)
    });
    match out {
        None => Ok(None),
        Some(b) => {
            let tex = PyArray::from_vec(py, b.texture).reshape([b.nv, b.nu, 4])?;
            let corners: Vec<f64> = b.corners.iter().flatten().copied().collect();
            let c = PyArray::from_vec(py, corners).reshape([4, 2])?;
            Ok(Some((tex.into_any(), c.into_any())))
        }
    }
}
// ---- end transfer_forehead

// ---- transfer_shape (helper E, issue 14): the streaming transfer's shape
/// The avatar's landmarks in the frame (`crate::transfer_shape`, the numpy
/// reference `pyengine.avatar.transfer.Avatar.target_points`): `points`
/// (n, 2) the frame's landmarks, `mean_shape` (n, 2) the source model's,
/// `lin` (2n, 2n) and `off` (2n,) the motion map, `neutral` (n, 2) the
/// hybrid's neutral shape, `triangles` (T, 3) int32 and `ref_sign` (T,) the
/// mesh checked for folds and its template orientations, `part` (n,) int64
/// each point's part (< `n_parts`), `steps` the unfolding's halvings.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn target_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray<'py, f64, numpy::Ix2>,
    mean_shape: PyReadonlyArray<'py, f64, numpy::Ix2>,
    lin: PyReadonlyArray<'py, f64, numpy::Ix2>,
    off: PyReadonlyArray<'py, f64, numpy::Ix1>,
    neutral: PyReadonlyArray<'py, f64, numpy::Ix2>,
    triangles: PyReadonlyArray<'py, i32, numpy::Ix2>,
    ref_sign: PyReadonlyArray<'py, f64, numpy::Ix1>,
    part: PyReadonlyArray<'py, i64, numpy::Ix1>,
    n_parts: usize,
    steps: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let n = points.shape()[0];
    let check = |what: &str, got: &[usize], want: &[usize]| {
        if got == want {
            Ok(())
        } else {
            Err(value_error(format!(
                "{what}: expected shape {want:?}, got {got:?}"
            )))
        }
    };
    check("points", points.shape(), &[n, 2])?;
    check("mean_shape", mean_shape.shape(), &[n, 2])?;
    check("lin", lin.shape(), &[2 * n, 2 * n])?;
    check("off", off.shape(), &[2 * n])?;
    check("neutral", neutral.shape(), &[n, 2])?;
    let nt = triangles.shape()[0];
    check("triangles", triangles.shape(), &[nt, 3])?;
    check("ref_sign", ref_sign.shape(), &[nt])?;
    check("part", part.shape(), &[n])?;
    let pts = slice(&points, "points")?;
    if pts.iter().any(|v| !v.is_finite()) {
        return Err(value_error("points: not all finite".into()));
    }
    let tri = slice(&triangles, "triangles")?;
    if tri.iter().any(|&v| v < 0 || v as usize >= n) {
        return Err(value_error(format!("triangles: an index out of 0..{n}")));
    }
    let parts = slice(&part, "part")?;
    if parts.iter().any(|&v| v < 0 || v as usize >= n_parts) {
        return Err(value_error(format!("part: a value out of 0..{n_parts}")));
    }
    let tris: Vec<[u32; 3]> = tri
        .chunks_exact(3)
        .map(|t| [t[0] as u32, t[1] as u32, t[2] as u32])
        .collect();
    let parts: Vec<usize> = parts.iter().map(|&v| v as usize).collect();
    let map = crate::transfer_shape::ShapeMap {
        mean_shape: slice(&mean_shape, "mean_shape")?,
        lin: slice(&lin, "lin")?,
        off: slice(&off, "off")?,
        neutral: slice(&neutral, "neutral")?,
        triangles: &tris,
        ref_sign: slice(&ref_sign, "ref_sign")?,
        part: &parts,
        n_parts,
        steps,
    };
    let out = py
        .detach(|| map.target_points(pts))
        .ok_or_else(|| value_error("points: degenerate shape (all landmarks coincide)".into()))?;
    Ok(PyArray::from_vec(py, out).reshape([n, 2])?.into_any())
}
// ---- end transfer_shape

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", crate::VERSION)?;
    m.add("DEFAULT_BACKEND", Backend::DEFAULT.name())?;
    m.add_function(wrap_pyfunction!(premultiply, m)?)?;
    m.add_function(wrap_pyfunction!(composite, m)?)?;
    m.add_function(wrap_pyfunction!(backends, m)?)?;
    m.add_function(wrap_pyfunction!(wgpu_adapter, m)?)?;
    m.add_function(wrap_pyfunction!(robust_distributions, m)?)?;
    m.add_function(wrap_pyfunction!(channel_middles, m)?)?;
    m.add_function(wrap_pyfunction!(pca_matrix, m)?)?;
    m.add_class::<CloneSynth>()?;
    m.add_class::<InsideOutline>()?;
    m.add_function(wrap_pyfunction!(forehead_blend_texture, m)?)?; // transfer_forehead (helper E)
    m.add_function(wrap_pyfunction!(forehead_band, m)?)?; // transfer_forehead (helper E)
    m.add_function(wrap_pyfunction!(forehead_blend, m)?)?; // transfer_forehead (helper E)
    m.add_function(wrap_pyfunction!(target_points, m)?)?; // transfer_shape (helper E)
    m.add_class::<OcclusionPass>()?;
    m.add_class::<GridKeep>()?;
    m.add_function(wrap_pyfunction!(occlusion_frame_mask, m)?)?;
    Ok(())
}
