//! The wgpu path of a correlation's propagation waves (`shaders/icgn.wgsl`): each wave's
//! control points matched at once, one workgroup a point. The CPU keeps the seeds and the
//! order of the waves, so a GPU correlation follows the CPU reference point for point.

use stereoct_stereo::StereoError;
use stereoct_stereo::correlate::{
    Prepared, SubsetMatch, SubsetTask, WaveSolver, WaveSolverFactory,
};
use wgpu::util::DeviceExt;

use crate::render::gpu::{GpuError, open_device, storage_entry};

pub const ICGN_WGSL: &str = include_str!("../../shaders/icgn.wgsl");

/// Parameters, images, tasks, results.
const STORAGE_BUFFERS: u32 = 7;
/// f32 values a task and a result take.
const STRIDE: usize = 8;
/// The most workgroups along one dispatch dimension.
const MAX_GROUPS: usize = 65_535;

/// Opens the GPU wave solver for each pair it is given.
#[derive(Debug, Default, Clone, Copy)]
pub struct GpuWaves;

impl WaveSolverFactory for GpuWaves {
    fn open(&self, p: &Prepared) -> stereoct_stereo::Result<Box<dyn WaveSolver>> {
        Ok(Box::new(GpuWaveSolver::new(p).map_err(to_stereo)?))
    }
}

fn to_stereo(e: GpuError) -> StereoError {
    StereoError::Solver(e.to_string())
}

/// The shader's `Params`, field for field: the images' size, the subset, the IC-GN settings,
/// and the wave's task count and dispatch width.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    width: u32,
    height: u32,
    half: u32,
    max_iterations: u32,
    min_std: f32,
    convergence_px: f32,
    count: u32,
    groups_x: u32,
}

struct Tasks {
    capacity: usize,
    tasks: wgpu::Buffer,
    results: wgpu::Buffer,
    readback: wgpu::Buffer,
    bind: wgpu::BindGroup,
}

struct GpuWaveSolver {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    params: Params,
    params_buf: wgpu::Buffer,
    images: [wgpu::Buffer; 4],
    tasks: Option<Tasks>,
}

impl GpuWaveSolver {
    fn new(p: &Prepared) -> Result<GpuWaveSolver, GpuError> {
        let (device, queue, _, limits) = open_device(STORAGE_BUFFERS, 0)?;
        let bytes = (p.width * p.height * 4) as u64;
        let allowed = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        if bytes > allowed {
            return Err(GpuError::TooLarge {
                needed: bytes,
                allowed,
            });
        }
        let upload = |label: &str, data: &[f32]| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::cast_slice(data),
                usage: wgpu::BufferUsages::STORAGE,
            })
        };
        let images = [
            upload("left", p.left),
            upload("left gx", p.left_gx),
            upload("left gy", p.left_gy),
            upload("right coefficients", p.right_coefficients),
        ];
        let params = Params {
            width: p.width as u32,
            height: p.height as u32,
            half: p.half as u32,
            max_iterations: p.max_iterations as u32,
            min_std: p.min_std as f32,
            convergence_px: p.convergence_px as f32,
            count: 0,
            groups_x: 1,
        };
        let params_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("icgn params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("icgn.wgsl"),
            source: wgpu::ShaderSource::Wgsl(ICGN_WGSL.into()),
        });
        let entries: Vec<wgpu::BindGroupLayoutEntry> =
            (0..7).map(|b| storage_entry(b, b != 6)).collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("icgn"),
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("icgn"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("icgn"),
            layout: Some(&pl),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        Ok(GpuWaveSolver {
            device,
            queue,
            pipeline,
            layout,
            params,
            params_buf,
            images,
            tasks: None,
        })
    }

    /// Task and result buffers for at least `n` tasks (grown by doubling).
    fn ensure_tasks(&mut self, n: usize) {
        if self.tasks.as_ref().is_none_or(|t| t.capacity < n) {
            let capacity = n.next_power_of_two().max(256);
            let size = (capacity * STRIDE * 4) as u64;
            let buffer = |label: &str, usage| {
                self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size,
                    usage,
                    mapped_at_creation: false,
                })
            };
            let tasks = buffer(
                "icgn tasks",
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            );
            let results = buffer(
                "icgn results",
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            );
            let readback = buffer(
                "icgn readback",
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            );
            let all = [
                &self.params_buf,
                &self.images[0],
                &self.images[1],
                &self.images[2],
                &self.images[3],
                &tasks,
                &results,
            ];
            let entries: Vec<wgpu::BindGroupEntry> = all
                .iter()
                .enumerate()
                .map(|(i, b)| wgpu::BindGroupEntry {
                    binding: i as u32,
                    resource: b.as_entire_binding(),
                })
                .collect();
            let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("icgn"),
                layout: &self.layout,
                entries: &entries,
            });
            self.tasks = Some(Tasks {
                capacity,
                tasks,
                results,
                readback,
                bind,
            });
        }
    }
}

impl WaveSolver for GpuWaveSolver {
    fn solve(&mut self, tasks: &[SubsetTask]) -> stereoct_stereo::Result<Vec<Option<SubsetMatch>>> {
        if tasks.is_empty() {
            return Ok(Vec::new());
        }
        let n = tasks.len();
        let groups_x = n.min(MAX_GROUPS);
        let groups_y = n.div_ceil(groups_x);
        let mut params = self.params;
        params.count = n as u32;
        params.groups_x = groups_x as u32;
        let data: Vec<f32> = tasks
            .iter()
            .flat_map(|t| {
                let mut v = [0f32; STRIDE];
                v[0] = t.x as f32;
                v[1] = t.y as f32;
                for (o, p) in v[2..].iter_mut().zip(t.p0) {
                    *o = p as f32;
                }
                v
            })
            .collect();
        self.queue
            .write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&params));
        let bytes = (n * STRIDE * 4) as u64;
        self.ensure_tasks(n);
        let Some(t) = self.tasks.as_ref() else {
            return Err(StereoError::Solver("GPU wave: no task buffers".into()));
        };
        self.queue
            .write_buffer(&t.tasks, 0, bytemuck::cast_slice(&data));
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("icgn"),
            });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("icgn"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &t.bind, &[]);
            pass.dispatch_workgroups(groups_x as u32, groups_y as u32, 1);
        }
        enc.copy_buffer_to_buffer(&t.results, 0, &t.readback, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = t.readback.slice(..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: Some(std::time::Duration::from_secs(600)),
            })
            .map_err(|e| StereoError::Solver(format!("GPU wave: {e}")))?;
        rx.recv()
            .map_err(|e| StereoError::Solver(format!("GPU wave: {e}")))?
            .map_err(|e| StereoError::Solver(format!("GPU wave: {e}")))?;
        let out: Vec<Option<SubsetMatch>> = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| StereoError::Solver(format!("GPU wave: {e}")))?;
            let values: &[f32] = bytemuck::cast_slice(&view);
            values
                .chunks_exact(STRIDE)
                .map(|r| {
                    (r[7] >= 0.0 && r.iter().all(|v| v.is_finite())).then(|| SubsetMatch {
                        p: [r[0], r[1], r[2], r[3], r[4], r[5]].map(f64::from),
                        zncc: r[6] as f64,
                        sigma: r[7] as f64,
                    })
                })
                .collect()
        };
        t.readback.unmap();
        Ok(out)
    }
}
