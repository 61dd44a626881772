//! wgpu backend (cargo feature `wgpu`): uploads the frame into an RGBA8
//! render target, draws every layer's triangles in order with source-over
//! blending (`One`, `OneMinusSrcAlpha` on premultiplied colour), and reads
//! the target back into the caller's frame.
//!
//! The fragment shader implements the contract's sampling itself: the
//! interpolated source position is the affine pre-image of the pixel centre,
//! the texture is read with `textureLoad` and filtered bilinearly with edge
//! clamping, the colour matrix is applied per sample and the keep mask (an
//! `R8Unorm` texture read at the same footprint) scales the sample. Coverage and the
//! shared-edge rule are the GPU rasteriser's (Vulkan guarantees each pixel
//! centre on a shared edge is drawn once); blending happens in the
//! render target's 8-bit format. The device is created once per process.

use std::sync::{Mutex, OnceLock};

use crate::layer::{ComposeError, Frame, Layer};

const SHADER: &str = r#"
struct Params {
    m0: vec4<f32>,
    m1: vec4<f32>,
    m2: vec4<f32>,
    use_color: u32,
    use_keep: u32,
    _pad1: u32,
    _pad2: u32,
};
@group(0) @binding(0) var tex: texture_2d<f32>;
@group(0) @binding(1) var<uniform> params: Params;
@group(0) @binding(2) var keep: texture_2d<f32>;

struct VOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) @interpolate(linear) uv: vec2<f32>,
};

@vertex
fn vs(@location(0) pos: vec2<f32>, @location(1) uv: vec2<f32>) -> VOut {
    var o: VOut;
    o.pos = vec4<f32>(pos, 0.0, 1.0);
    o.uv = uv;
    return o;
}

@fragment
fn fs(in: VOut) -> @location(0) vec4<f32> {
    let dims = vec2<i32>(textureDimensions(tex));
    let p = clamp(in.uv, vec2<f32>(0.0), vec2<f32>(dims - 1));
    let i0 = min(vec2<i32>(floor(p)), max(dims - 2, vec2<i32>(0)));
    let f = p - vec2<f32>(i0);
    let i1 = min(i0 + 1, dims - 1);
    let t00 = textureLoad(tex, i0, 0);
    let t01 = textureLoad(tex, vec2<i32>(i1.x, i0.y), 0);
    let t10 = textureLoad(tex, vec2<i32>(i0.x, i1.y), 0);
    let t11 = textureLoad(tex, i1, 0);
    let top = t00 + (t01 - t00) * f.x;
    let bot = t10 + (t11 - t10) * f.x;
    var s = (top + (bot - top) * f.y) * 255.0;
    if (params.use_color != 0u) {
        let c = vec3<f32>(dot(params.m0, s), dot(params.m1, s), dot(params.m2, s));
        s = vec4<f32>(clamp(c, vec3<f32>(0.0), vec3<f32>(s.a)), s.a);
    }
    if (params.use_keep != 0u) {
        let k00 = textureLoad(keep, i0, 0).r;
        let k01 = textureLoad(keep, vec2<i32>(i1.x, i0.y), 0).r;
        let k10 = textureLoad(keep, vec2<i32>(i0.x, i1.y), 0).r;
        let k11 = textureLoad(keep, i1, 0).r;
        let kt = k00 + (k01 - k00) * f.x;
        let kb = k10 + (k11 - k10) * f.x;
        s = s * (kt + (kb - kt) * f.y);
    }
    return s / 255.0;
}
"#;

struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    max_dim: u32,
    info: String,
}

fn init() -> Result<Gpu, String> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::VULKAN,
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        force_fallback_adapter: false,
        compatible_surface: None,
        ..Default::default()
    }))
    .map_err(|e| format!("no Vulkan adapter: {e}"))?;
    let info = adapter.get_info();
    let limits = adapter.limits();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("pyengine compositor"),
        required_limits: limits.clone(),
        ..Default::default()
    }))
    .map_err(|e| format!("cannot open the Vulkan device {}: {e}", info.name))?;
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("compositor"),
        source: wgpu::ShaderSource::Wgsl(SHADER.into()),
    });
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("layer"),
        entries: &[
            wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 2,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 1,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            },
        ],
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("compositor"),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let attrs = wgpu::vertex_attr_array![0 => Float32x2, 1 => Float32x2];
    let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("compositor"),
        layout: Some(&pipeline_layout),
        vertex: wgpu::VertexState {
            module: &module,
            entry_point: Some("vs"),
            compilation_options: Default::default(),
            buffers: &[Some(wgpu::VertexBufferLayout {
                array_stride: 16,
                step_mode: wgpu::VertexStepMode::Vertex,
                attributes: &attrs,
            })],
        },
        primitive: wgpu::PrimitiveState {
            topology: wgpu::PrimitiveTopology::TriangleList,
            cull_mode: None,
            ..Default::default()
        },
        depth_stencil: None,
        multisample: wgpu::MultisampleState::default(),
        fragment: Some(wgpu::FragmentState {
            module: &module,
            entry_point: Some("fs"),
            compilation_options: Default::default(),
            targets: &[Some(wgpu::ColorTargetState {
                format: wgpu::TextureFormat::Rgba8Unorm,
                blend: Some(wgpu::BlendState::PREMULTIPLIED_ALPHA_BLENDING),
                write_mask: wgpu::ColorWrites::ALL,
            })],
        }),
        multiview_mask: None,
        cache: None,
    });
    Ok(Gpu {
        device,
        queue,
        pipeline,
        layout,
        max_dim: limits.max_texture_dimension_2d,
        info: format!("{} ({:?}, {:?})", info.name, info.device_type, info.backend),
    })
}

/// The device, created on first use; `Err` says why there is none.
fn gpu() -> Result<&'static Mutex<Gpu>, String> {
    static GPU: OnceLock<Result<Mutex<Gpu>, String>> = OnceLock::new();
    GPU.get_or_init(|| init().map(Mutex::new))
        .as_ref()
        .map_err(|e| e.clone())
}

/// A description of the adapter this backend renders on, or why there is none.
pub fn adapter_info() -> Result<String, String> {
    let g = gpu()?;
    let info = g
        .lock()
        .map_err(|_| "GPU state poisoned".to_string())?
        .info
        .clone();
    Ok(info)
}

fn texture(
    g: &Gpu,
    (w, h): (u32, u32),
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
    data: &[u8],
) -> wgpu::Texture {
    let bpp = format.block_copy_size(None).unwrap_or(4);
    let size = wgpu::Extent3d {
        width: w,
        height: h,
        depth_or_array_layers: 1,
    };
    let t = g.device.create_texture(&wgpu::TextureDescriptor {
        label: None,
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage: usage | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    g.queue.write_texture(
        wgpu::TexelCopyTextureInfo {
            texture: &t,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        data,
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(w * bpp),
            rows_per_image: Some(h),
        },
        size,
    );
    t
}

/// Composite (arguments already validated).
pub fn composite(frame: &mut Frame<'_>, layers: &[Layer<'_>]) -> Result<(), ComposeError> {
    use wgpu::util::DeviceExt;
    if frame.width == 0 || frame.height == 0 || layers.iter().all(|l| l.triangles.is_empty()) {
        return Ok(());
    }
    let g = gpu().map_err(|e| ComposeError(format!("wgpu backend unavailable: {e}")))?;
    let g = g
        .lock()
        .map_err(|_| ComposeError("GPU state poisoned".into()))?;
    let (w, h) = (frame.width as u32, frame.height as u32);
    let too_big = |a: usize, b: usize| a as u64 > g.max_dim as u64 || b as u64 > g.max_dim as u64;
    if too_big(frame.width, frame.height)
        || layers.iter().any(|l| too_big(l.tex_width, l.tex_height))
    {
        return Err(ComposeError(format!(
            "wgpu backend: an image is larger than this GPU's {} px limit",
            g.max_dim
        )));
    }
    let target = texture(
        &g,
        (w, h),
        wgpu::TextureFormat::Rgba8Unorm,
        wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        frame.data,
    );
    let target_view = target.create_view(&Default::default());
    // per layer: texture, uniforms, vertices (pixel centres -> NDC)
    let mut draws = Vec::new();
    for l in layers {
        if l.triangles.is_empty() {
            continue;
        }
        let dims = (l.tex_width as u32, l.tex_height as u32);
        let bind_only = wgpu::TextureUsages::TEXTURE_BINDING;
        let tex = texture(
            &g,
            dims,
            wgpu::TextureFormat::Rgba8Unorm,
            bind_only,
            l.texture,
        );
        // without a mask a 1x1 placeholder is bound and never read
        let keep = match l.keep {
            Some(k) => texture(&g, dims, wgpu::TextureFormat::R8Unorm, bind_only, k),
            None => texture(&g, (1, 1), wgpu::TextureFormat::R8Unorm, bind_only, &[255]),
        };
        let mut params = [0f32; 16];
        if let Some(m) = &l.color {
            params[..12].copy_from_slice(m);
            params[12] = f32::from_bits(1);
        }
        if l.keep.is_some() {
            params[13] = f32::from_bits(1);
        }
        let ubuf = g
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: &params
                    .iter()
                    .flat_map(|v| v.to_ne_bytes())
                    .collect::<Vec<u8>>(),
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let mut verts = Vec::with_capacity(l.triangles.len() * 4);
        for &i in l.triangles {
            let i = i as usize;
            let (x, y) = (l.dst[2 * i] as f64, l.dst[2 * i + 1] as f64);
            verts.push(((x + 0.5) / w as f64 * 2.0 - 1.0) as f32);
            verts.push((1.0 - (y + 0.5) / h as f64 * 2.0) as f32);
            verts.push(l.src[2 * i]);
            verts.push(l.src[2 * i + 1]);
        }
        let vbuf = g
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: &verts
                    .iter()
                    .flat_map(|v| v.to_ne_bytes())
                    .collect::<Vec<u8>>(),
                usage: wgpu::BufferUsages::VERTEX,
            });
        let view = tex.create_view(&Default::default());
        let keep_view = keep.create_view(&Default::default());
        let bind = g.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &g.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::TextureView(&view),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: ubuf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::TextureView(&keep_view),
                },
            ],
        });
        draws.push((bind, vbuf, l.triangles.len() as u32, (tex, keep), ubuf));
    }
    let stride = (w * 4).div_ceil(256) * 256;
    let readback = g.device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: stride as u64 * h as u64,
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    let mut enc = g.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("compose"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: &target_view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Load,
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: None,
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        pass.set_pipeline(&g.pipeline);
        for (bind, vbuf, n, _, _) in &draws {
            pass.set_bind_group(0, bind, &[]);
            pass.set_vertex_buffer(0, vbuf.slice(..));
            pass.draw(0..*n, 0..1);
        }
    }
    enc.copy_texture_to_buffer(
        wgpu::TexelCopyTextureInfo {
            texture: &target,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        wgpu::TexelCopyBufferInfo {
            buffer: &readback,
            layout: wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(stride),
                rows_per_image: Some(h),
            },
        },
        wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        },
    );
    g.queue.submit([enc.finish()]);
    let (tx, rx) = std::sync::mpsc::channel();
    readback.map_async(wgpu::MapMode::Read, .., move |r| {
        let _ = tx.send(r);
    });
    g.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| ComposeError(format!("wgpu: {e}")))?;
    rx.recv()
        .map_err(|_| ComposeError("wgpu: read-back never completed".into()))?
        .map_err(|e| ComposeError(format!("wgpu: read-back failed: {e}")))?;
    let mapped = readback
        .get_mapped_range(..)
        .map_err(|e| ComposeError(format!("wgpu: {e}")))?;
    let row = w as usize * 4;
    for (r, dst) in frame.data.chunks_exact_mut(row).enumerate() {
        let s = r * stride as usize;
        dst.copy_from_slice(&mapped[s..s + row]);
    }
    drop(mapped);
    readback.unmap();
    Ok(())
}
