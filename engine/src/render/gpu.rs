//! The wgpu offscreen raymarcher: one compute pass of `shaders/raymarch.wgsl` into a
//! storage buffer, read back to the CPU.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use wgpu::util::DeviceExt;

use crate::render::scene::{
    FLAG_GEOMETRY, FLAG_GRID, FLAG_JITTER, FLAG_PAGED, FLAG_SKIP, FLAG_SPANS, Scene,
};
use crate::render::to_u8;
use crate::render::volume::Packed;

pub const RAYMARCH_WGSL: &str = include_str!("../../../shaders/raymarch.wgsl");

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter on this machine (no driver, or none that wgpu can use).
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    /// The adapter refused a device with the limits the volume needs.
    #[error("GPU device: {0}")]
    Device(String),
    /// The volume is larger than the adapter's storage buffers allow.
    #[error("the volume needs a {needed} byte buffer, the adapter allows {allowed}")]
    TooLarge { needed: u64, allowed: u64 },
    /// Submitting or reading back the frame failed.
    #[error("GPU frame: {0}")]
    Frame(String),
}

/// Milliseconds a frame spent in each GPU stage (upload and pipeline are 0 once cached).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GpuStages {
    pub upload_ms: f64,
    pub pipeline_ms: f64,
    pub march_ms: f64,
    pub readback_ms: f64,
}

/// Milliseconds since `t` (the frame budget's unit).
pub(crate) fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1000.0
}

/// Storage buffers the raymarcher binds: the frame's parameters, the BVH's nodes and boxes
/// and the image. The parameters are one, not a uniform buffer: lavapipe inlines uniform
/// values that steer branches into the shader and compiles a variant for each set of values
/// it sees, which for a camera that moves is an LLVM compile (about 150 ms here) every
/// frame. What the march reads at every step is in textures (see [`WordTexture`]).
const STORAGE_BUFFERS: u32 = 4;

/// The raymarcher's read-only storage textures: the volume's values, its part mask, the
/// brick distances and the page table (the downlevel default is 4).
const STORAGE_TEXTURES: u32 = 4;

/// The widest rows of a [`WordTexture`]: 2^14 texels, which every adapter with a 16384
/// texel 2-D limit (most) takes, and 2^28 words (1 GiB) in all.
const MAX_WORD_SHIFT: u32 = 14;

/// A word array (u32) as a 2-D `R32Uint` read-only storage texture, `2^shift` words a row,
/// the last row padded: word i is texel (i mod 2^shift, i / 2^shift). llvmpipe loads a
/// texel for all of a vector's lanes at once and a storage buffer's words lane by lane: the
/// enhanced march of the sample measured 1.5x faster from textures, and the raw one over
/// 2x. A storage texture rather than a sampled one: llvmpipe fetches a sampled texel in a
/// function call that works out each lane's mip level, and loads a storage texel inline
/// (the enhanced march 17 % faster, the raw one 13 %).
struct WordTexture {
    view: wgpu::TextureView,
}

/// The most bytes of a word texture staged at once (see [`WordTexture::new`]): the
/// sample's 27 MB volume in seven slabs took its one-frame render 135 -> 124 ms on
/// lavapipe (medians of 20, interleaved); more, smaller slabs measured the same.
const UPLOAD_SLAB_BYTES: usize = 4 << 20;

impl WordTexture {
    fn new(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        label: &str,
        words: &[u32],
        shift: u32,
    ) -> WordTexture {
        let row = 1usize << shift;
        let rows = words.len().div_ceil(row).max(1);
        let texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d {
                width: row as u32,
                height: rows as u32,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::R32Uint,
            usage: wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        // Whole rows straight from the words, the last one through a padded copy.
        let full = words.len() / row;
        let write = |y: usize, data: &[u32], height: usize| {
            queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    origin: wgpu::Origin3d {
                        x: 0,
                        y: y as u32,
                        z: 0,
                    },
                    ..texture.as_image_copy()
                },
                bytemuck::cast_slice(data),
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(row as u32 * 4),
                    rows_per_image: None,
                },
                wgpu::Extent3d {
                    width: row as u32,
                    height: height as u32,
                    depth_or_array_layers: 1,
                },
            );
        };
        // In slabs of UPLOAD_SLAB_BYTES, each submitted at once: the queue copies one slab
        // into the texture while this thread stages the next (on lavapipe both are
        // memcpys into fresh pages, and a volume's upload leads to its first frame).
        let slab = (UPLOAD_SLAB_BYTES / (row * 4)).max(1);
        for y in (0..full).step_by(slab) {
            let h = slab.min(full - y);
            write(y, &words[y * row..(y + h) * row], h);
            if full > slab {
                queue.submit([]);
            }
        }
        if full < rows {
            let mut last = vec![0u32; row];
            last[..words.len() - full * row].copy_from_slice(&words[full * row..]);
            write(full, &last, 1);
        }
        WordTexture {
            view: texture.create_view(&wgpu::TextureViewDescriptor::default()),
        }
    }
}

/// The transfer function's LUT as a 1-D `Rgba32Float` texture (fetched, never filtered).
fn lut_texture(device: &wgpu::Device, queue: &wgpu::Queue, lut: &[[f32; 4]]) -> wgpu::TextureView {
    let size = wgpu::Extent3d {
        width: lut.len().max(1) as u32,
        height: 1,
        depth_or_array_layers: 1,
    };
    let texture = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("lut"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D1,
        format: wgpu::TextureFormat::Rgba32Float,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    if !lut.is_empty() {
        queue.write_texture(
            texture.as_image_copy(),
            bytemuck::cast_slice(lut),
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(size.width * 16),
                rows_per_image: None,
            },
            size,
        );
    }
    texture.create_view(&wgpu::TextureViewDescriptor::default())
}

fn texture_entry(
    binding: u32,
    sample_type: wgpu::TextureSampleType,
    view_dimension: wgpu::TextureViewDimension,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Texture {
            sample_type,
            view_dimension,
            multisampled: false,
        },
        count: None,
    }
}

/// The pipeline constants of one frame (see the `override`s in the shader).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Variant {
    mode: u32,
    skip: u32,
    geometry: bool,
    clip: bool,
    jitter: bool,
    paged: bool,
    rgba8: bool,
}

impl Variant {
    /// A volume without a part mask marches without the overlay (as the CPU reads its
    /// zeros), and its mask's texture is left empty.
    fn of(scene: &Scene, vol: &Packed, rgba8: bool) -> Variant {
        let p = &scene.params;
        let flags = p.dims[3];
        Variant {
            mode: p.image[2],
            skip: if flags & FLAG_SPANS != 0 {
                3
            } else if flags & FLAG_GRID != 0 {
                2
            } else if flags & FLAG_SKIP != 0 {
                1
            } else {
                0
            },
            geometry: flags & FLAG_GEOMETRY != 0 && vol.has_geometry(),
            clip: p.clip[..3] != [0.0; 3],
            jitter: flags & FLAG_JITTER != 0,
            paged: flags & FLAG_PAGED != 0,
            rgba8,
        }
    }
}

/// The volume's textures, kept while frames of the same [`Packed`] follow.
struct Resident {
    id: u64,
    values: WordTexture,
    geometry: WordTexture,
    pages: WordTexture,
}

/// The output and readback buffers, kept while the frame size stays.
struct Target {
    bytes: u64,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
}

/// A device and the compiled raymarch pipelines, reusable across frames: a volume is
/// uploaded once for all the frames rendered from it (turntables, benchmarks).
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    module: wgpu::ShaderModule,
    pipeline_layout: wgpu::PipelineLayout,
    pipelines: Mutex<HashMap<Variant, wgpu::ComputePipeline>>,
    resident: Mutex<Option<Resident>>,
    target: Mutex<Option<Target>>,
    layout: wgpu::BindGroupLayout,
    pub adapter_name: String,
    pub backend: String,
    max_buffer: u64,
    /// log2 of a [`WordTexture`]'s row.
    word_shift: u32,
    /// Whether workgroup rows are dealt out of order (software adapters; see
    /// [`row_stride`]).
    deal_rows: bool,
}

/// A [`WordTexture`]'s binding.
fn word_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::StorageTexture {
            access: wgpu::StorageTextureAccess::ReadOnly,
            format: wgpu::TextureFormat::R32Uint,
            view_dimension: wgpu::TextureViewDimension::D2,
        },
        count: None,
    }
}

pub(crate) fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// The stride at which the shader deals `rows` workgroup rows out: row r marches band
/// (r * stride) mod rows. A software adapter (llvmpipe) splits a dispatch into one
/// contiguous run of workgroups a thread, so in order each thread gets one band of the
/// image, and the one with the build in it finishes long after the one with background.
/// Dealt at a stride near rows / golden ratio (coprime to rows, so every band is marched
/// once), each run samples the whole image. Hardware adapters schedule workgroups
/// dynamically and keep neighbours together for their caches: stride 1.
pub fn row_stride(rows: u32, deal: bool) -> u32 {
    if !deal || rows < 3 {
        return 1;
    }
    let gcd = |mut a: u32, mut b: u32| {
        while b != 0 {
            (a, b) = (b, a % b);
        }
        a
    };
    // The coprime stride nearest rows / golden ratio (the smaller on a tie).
    let golden = rows as f64 * 0.618_034;
    (1..rows)
        .filter(|&s| gcd(s, rows) == 1)
        .min_by(|&a, &b| {
            (a as f64 - golden)
                .abs()
                .total_cmp(&(b as f64 - golden).abs())
        })
        .unwrap_or(1)
}

/// Opens a device with compute shaders, `storage_buffers` storage buffers and
/// `storage_textures` storage textures a stage, and the adapter's largest buffers: a
/// hardware Vulkan adapter first, or a software one with `STEREOCT_ADAPTER=cpu`
/// (lavapipe/llvmpipe). Shared by the raymarcher and the correlation.
pub fn open_device(
    storage_buffers: u32,
    storage_textures: u32,
) -> Result<(wgpu::Device, wgpu::Queue, wgpu::AdapterInfo, wgpu::Limits), GpuError> {
    // Vulkan first (lavapipe in CI); GL only when there is no Vulkan adapter, since
    // probing it is noisy on headless machines. WGPU_BACKEND overrides both.
    let make = |backends: wgpu::Backends| {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = backends;
        wgpu::Instance::new(desc.with_env())
    };
    let mut adapters =
        pollster::block_on(make(wgpu::Backends::VULKAN).enumerate_adapters(wgpu::Backends::all()));
    if adapters.is_empty() {
        adapters = pollster::block_on(
            make(wgpu::Backends::all()).enumerate_adapters(wgpu::Backends::all()),
        );
    }
    let prefer_cpu = std::env::var("STEREOCT_ADAPTER").is_ok_and(|v| v.eq_ignore_ascii_case("cpu"));
    let pick = |want: &dyn Fn(&wgpu::AdapterInfo) -> bool| {
        adapters.iter().find(|a| {
            want(&a.get_info())
                && a.get_downlevel_capabilities()
                    .flags
                    .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
                && a.limits().max_storage_buffers_per_shader_stage >= storage_buffers
                && a.limits().max_storage_textures_per_shader_stage >= storage_textures
        })
    };
    let is_cpu = |i: &wgpu::AdapterInfo| i.device_type == wgpu::DeviceType::Cpu;
    let adapter = if prefer_cpu {
        pick(&|i| is_cpu(i) && i.backend == wgpu::Backend::Vulkan).or_else(|| pick(&is_cpu))
    } else {
        None
    }
    .or_else(|| pick(&|i| !is_cpu(i) && i.backend == wgpu::Backend::Vulkan))
    .or_else(|| pick(&|i| i.backend == wgpu::Backend::Vulkan))
    .or_else(|| pick(&|_| true))
    .ok_or_else(|| {
        let seen: Vec<String> = adapters
            .iter()
            .map(|a| format!("{} ({})", a.get_info().name, a.get_info().backend))
            .collect();
        GpuError::NoAdapter(if seen.is_empty() {
            "none found (install a Vulkan driver, e.g. Debian's mesa-vulkan-drivers)".into()
        } else {
            format!(
                "none with compute shaders, {storage_buffers} storage buffers and \
                 {storage_textures} storage textures a stage among {}",
                seen.join(", ")
            )
        })
    })?;
    let info = adapter.get_info();
    let limits = adapter.limits();
    let required_limits = wgpu::Limits {
        max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
        max_buffer_size: limits.max_buffer_size,
        max_storage_buffers_per_shader_stage: storage_buffers,
        max_storage_textures_per_shader_stage: storage_textures,
        max_texture_dimension_2d: limits.max_texture_dimension_2d,
        ..wgpu::Limits::downlevel_defaults()
    };
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("stereoct"),
        required_features: wgpu::Features::empty(),
        required_limits,
        experimental_features: wgpu::ExperimentalFeatures::disabled(),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }))
    .map_err(|e| GpuError::Device(e.to_string()))?;
    Ok((device, queue, info, limits))
}

impl GpuContext {
    /// Opens an adapter: `STEREOCT_ADAPTER=cpu` prefers a software one (lavapipe/llvmpipe).
    pub fn new() -> Result<GpuContext, GpuError> {
        let (device, queue, info, limits) = open_device(STORAGE_BUFFERS, STORAGE_TEXTURES)?;
        // The widest power-of-two rows the adapter takes, up to 2^14 texels.
        let word_shift = limits
            .max_texture_dimension_2d
            .max(1)
            .ilog2()
            .min(MAX_WORD_SHIFT);
        let texture_bytes = (1u64 << word_shift) * u64::from(limits.max_texture_dimension_2d) * 4;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("raymarch.wgsl"),
            source: wgpu::ShaderSource::Wgsl(RAYMARCH_WGSL.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("raymarch"),
            entries: &[
                storage_entry(0, true),
                word_entry(1),
                word_entry(2),
                texture_entry(
                    3,
                    wgpu::TextureSampleType::Float { filterable: false },
                    wgpu::TextureViewDimension::D1,
                ),
                storage_entry(4, true),
                storage_entry(5, true),
                storage_entry(6, false),
                word_entry(7),
                word_entry(8),
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("raymarch"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        Ok(GpuContext {
            device,
            queue,
            module,
            pipeline_layout: pl,
            pipelines: Mutex::new(HashMap::new()),
            resident: Mutex::new(None),
            target: Mutex::new(None),
            layout,
            adapter_name: info.name.clone(),
            backend: info.backend.to_string(),
            max_buffer: limits
                .max_storage_buffer_binding_size
                .min(limits.max_buffer_size)
                .min(texture_bytes),
            word_shift,
            deal_rows: info.device_type == wgpu::DeviceType::Cpu,
        })
    }

    /// Deals workgroup rows out of order (`true`, the default on software adapters) or in
    /// order (hardware adapters). Images are the same either way; only the time differs.
    pub fn set_deal_rows(&mut self, deal: bool) {
        self.deal_rows = deal;
    }

    /// The largest buffer a volume (or an image) may take on this adapter, bytes.
    pub fn max_buffer_bytes(&self) -> u64 {
        self.max_buffer
    }

    /// The pipeline for a frame's constants, compiled on first use.
    fn pipeline(&self, v: Variant) -> wgpu::ComputePipeline {
        let mut cache = self.pipelines.lock().unwrap_or_else(|e| e.into_inner());
        cache
            .entry(v)
            .or_insert_with(|| {
                let flag = |b: bool| if b { 1.0 } else { 0.0 };
                let constants = [
                    ("MODE", v.mode as f64),
                    ("SKIP", v.skip as f64),
                    ("GEOMETRY", flag(v.geometry)),
                    ("CLIP", flag(v.clip)),
                    ("JITTER", flag(v.jitter)),
                    ("PAGED", flag(v.paged)),
                    ("WORD_SHIFT", f64::from(self.word_shift)),
                    ("RGBA8", flag(v.rgba8)),
                ];
                self.device
                    .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some("raymarch"),
                        layout: Some(&self.pipeline_layout),
                        module: &self.module,
                        entry_point: Some("main"),
                        compilation_options: wgpu::PipelineCompilationOptions {
                            constants: &constants,
                            ..Default::default()
                        },
                        cache: None,
                    })
            })
            .clone()
    }

    /// Renders one frame; RGB floats row-major, top row first (as [`crate::render::cpu::render`]).
    pub fn render(&self, scene: &Scene, vol: &Packed) -> Result<Vec<[f32; 3]>, GpuError> {
        let p = &scene.params;
        let bg = [p.background[0], p.background[1], p.background[2]];
        self.march(scene, vol, false, &mut GpuStages::default(), |rect| {
            place(scene, bg, rect, |s: &[f32; 4]| [s[0], s[1], s[2]])
        })
    }

    /// The frame as [`crate::render::to_rgba8`] makes it of [`GpuContext::render`]'s
    /// floats, converted by the shader (a quarter of the bytes to write and read back),
    /// adding the time of each stage to `t` (the frame budget).
    pub fn render_rgba8(
        &self,
        scene: &Scene,
        vol: &Packed,
        t: &mut GpuStages,
    ) -> Result<Vec<u8>, GpuError> {
        let p = &scene.params;
        let bg = [p.background[0], p.background[1], p.background[2]];
        let bg = [to_u8(bg[0]), to_u8(bg[1]), to_u8(bg[2]), 255];
        self.march(scene, vol, true, t, |rect| {
            place(scene, bg, rect, |&s: &[u8; 4]| s).into_flattened()
        })
    }

    /// Marches the frame's footprint and hands its rows, as the shader wrote them (RGBA8
    /// words or four f32 words a pixel), to `read`.
    fn march<T>(
        &self,
        scene: &Scene,
        vol: &Packed,
        rgba8: bool,
        t: &mut GpuStages,
        read: impl FnOnce(&[u8]) -> T,
    ) -> Result<T, GpuError> {
        let [w, h, ..] = scene.params.image;
        let n_px = (w as u64) * (h as u64);
        let px_bytes = if rgba8 { 4 } else { 16 };
        let out_bytes = n_px * px_bytes;
        let (value_words, geometry_words) = vol.words();
        let needed = (value_words.len() as u64 * 4).max(out_bytes);
        if needed > self.max_buffer {
            return Err(GpuError::TooLarge {
                needed,
                allowed: self.max_buffer,
            });
        }
        let d = &self.device;
        let init = |label: &str, bytes: &[u8], usage: wgpu::BufferUsages| {
            // Empty bindings are not allowed: pad to one element.
            let pad = [0u8; 32];
            let contents = if bytes.is_empty() { &pad[..] } else { bytes };
            d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage,
            })
        };
        let storage = wgpu::BufferUsages::STORAGE;
        let [x0, y0, x1, y1] = scene.footprint();
        let (rect_w, rect_h) = (x1 - x0, y1 - y0);
        let rect_bytes = rect_w as u64 * rect_h as u64 * px_bytes;
        let mut frame = scene.params;
        frame.rect = [x0, y0, rect_w, rect_h];
        frame.dispatch[0] = row_stride(rect_h.div_ceil(8), self.deal_rows);
        let params = init("params", bytemuck::bytes_of(&frame), storage);
        let t_upload = Instant::now();
        let variant = Variant::of(scene, vol, rgba8);
        let compiled = self
            .pipelines
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&variant)
            .cloned();
        let mut resident = self.resident.lock().unwrap_or_else(|e| e.into_inner());
        let mut target = self.target.lock().unwrap_or_else(|e| e.into_inner());
        // A new pipeline (an LLVM compile on a software adapter) is compiled on a second
        // thread while the volume uploads; the pipeline stage is the wait beyond the upload.
        let (lut, nodes, boxes, cells, pipeline) = std::thread::scope(|scope| {
            let compiling = compiled
                .is_none()
                .then(|| scope.spawn(move || self.pipeline(variant)));
            if resident.as_ref().is_none_or(|r| r.id != vol.id()) {
                // Drop the old volume first: two large volumes need not fit at once.
                *resident = None;
                let words =
                    |label, w: &[u32]| WordTexture::new(d, &self.queue, label, w, self.word_shift);
                *resident = Some(Resident {
                    id: vol.id(),
                    values: words("values", value_words),
                    geometry: words(
                        "geometry",
                        if vol.has_geometry() {
                            geometry_words
                        } else {
                            &[]
                        },
                    ),
                    pages: words("pages", vol.pages().map_or(&[][..], |t| &t.entries)),
                });
            }
            let lut = lut_texture(d, &self.queue, &scene.lut);
            let nodes = init("nodes", bytemuck::cast_slice(&scene.nodes), storage);
            let boxes = init("boxes", bytemuck::cast_slice(&scene.boxes), storage);
            let cells = WordTexture::new(d, &self.queue, "cells", &scene.cells, self.word_shift);
            if target.as_ref().is_none_or(|t| t.bytes != out_bytes) {
                *target = None;
                *target = Some(Target {
                    bytes: out_bytes,
                    out: d.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("out"),
                        size: out_bytes,
                        usage: storage | wgpu::BufferUsages::COPY_SRC,
                        mapped_at_creation: false,
                    }),
                    readback: d.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("readback"),
                        size: out_bytes,
                        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    }),
                });
            }
            t.upload_ms += ms_since(t_upload);
            let t_pipeline = Instant::now();
            let pipeline = match compiling {
                Some(c) => c.join().unwrap_or_else(|p| std::panic::resume_unwind(p)),
                None => compiled.unwrap_or_else(|| self.pipeline(variant)),
            };
            t.pipeline_ms += ms_since(t_pipeline);
            (lut, nodes, boxes, cells, pipeline)
        });
        let Some(res) = resident.as_ref() else {
            return Err(GpuError::Frame("volume upload failed".into()));
        };
        let Some(Target { out, readback, .. }) = target.as_ref() else {
            return Err(GpuError::Frame("output buffers failed".into()));
        };
        let view = wgpu::BindingResource::TextureView;
        let entries: Vec<wgpu::BindGroupEntry> = [
            params.as_entire_binding(),
            view(&res.values.view),
            view(&res.geometry.view),
            view(&lut),
            nodes.as_entire_binding(),
            boxes.as_entire_binding(),
            out.as_entire_binding(),
            view(&cells.view),
            view(&res.pages.view),
        ]
        .into_iter()
        .enumerate()
        .map(|(k, resource)| wgpu::BindGroupEntry {
            binding: k as u32,
            resource,
        })
        .collect();
        let bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("raymarch"),
            layout: &self.layout,
            entries: &entries,
        });
        let t_march = Instant::now();
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("raymarch"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("raymarch"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind, &[]);
            if rect_bytes > 0 {
                pass.dispatch_workgroups(rect_w.div_ceil(8), rect_h.div_ceil(8), 1);
            }
        }
        // The march and the copy are two submissions, so the budget can tell them apart.
        self.queue.submit([enc.finish()]);
        self.wait()?;
        t.march_ms += ms_since(t_march);
        let t_read = Instant::now();
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("readback"),
        });
        if rect_bytes == 0 {
            // The box is out of view: nothing was marched.
            let pixels = read(&[]);
            t.readback_ms += ms_since(t_read);
            return Ok(pixels);
        }
        enc.copy_buffer_to_buffer(out, 0, readback, 0, rect_bytes);
        self.queue.submit([enc.finish()]);
        let slice = readback.slice(..rect_bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|e| GpuError::Frame(e.to_string()))?
            .map_err(|e| GpuError::Frame(e.to_string()))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Frame(e.to_string()))?;
        let pixels = read(&data);
        drop(data);
        readback.unmap();
        t.readback_ms += ms_since(t_read);
        Ok(pixels)
    }

    /// Waits for everything submitted (software adapters can take a while on big frames).
    fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: Some(Duration::from_secs(600)),
            })
            .map(|_| ())
            .map_err(|e| GpuError::Frame(e.to_string()))
    }
}

/// The whole frame: `bg`, with the footprint's rows `rect` (the bytes the shader wrote,
/// each pixel converted by `px`) in place.
fn place<S: bytemuck::Pod, T: Copy>(
    scene: &Scene,
    bg: T,
    rect: &[u8],
    px: impl Fn(&S) -> T,
) -> Vec<T> {
    let [w, h, ..] = scene.params.image;
    let [x0, y0, x1, _] = scene.footprint();
    let mut out = vec![bg; w as usize * h as usize];
    let rect_w = (x1 - x0) as usize;
    // An empty footprint has no bytes, whose address need not suit S.
    if rect_w == 0 || rect.is_empty() {
        return out;
    }
    let rect: &[S] = bytemuck::cast_slice(rect);
    for (row, src) in rect.chunks_exact(rect_w).enumerate() {
        let at = (y0 as usize + row) * w as usize + x0 as usize;
        for (o, s) in out[at..at + rect_w].iter_mut().zip(src) {
            *o = px(s);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::row_stride;

    /// Every band is marched once, and a thread's half of the rows reaches across the image.
    #[test]
    fn dealt_rows_are_a_permutation_that_spreads_each_half() {
        for rows in 1..=300u32 {
            let s = row_stride(rows, true);
            let mut seen = vec![false; rows as usize];
            for r in 0..rows {
                seen[((r * s) % rows) as usize] = true;
            }
            assert!(seen.iter().all(|&b| b), "rows {rows}, stride {s}");
            if rows >= 16 {
                // The first half of the workgroups covers bands in every quarter.
                let mut quarters = [0u32; 4];
                for r in 0..rows / 2 {
                    quarters[(((r * s) % rows) * 4 / rows) as usize] += 1;
                }
                let fair = rows as f64 / 8.0;
                assert!(
                    quarters.iter().all(|&q| (q as f64 - fair).abs() <= 4.0),
                    "rows {rows}, stride {s}: {quarters:?}"
                );
            }
        }
        assert_eq!(row_stride(48, true), 29);
        assert_eq!(row_stride(96, true), 59);
        assert_eq!(row_stride(48, false), 1);
        assert_eq!(row_stride(25, true), 16);
        assert_eq!(row_stride(2, true), 1);
    }
}
