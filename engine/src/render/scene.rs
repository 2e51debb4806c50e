//! Everything one frame of ray marching needs, in the exact layout the shader reads:
//! camera, volume box, quantised volume, transfer-function table and the structure that
//! skips the space the transfer function hides (a grid of occupied bricks, or a BVH over
//! merged bricks). Built once on the CPU and handed to either backend.

use bytemuck::{Pod, Zeroable};
use glam::Vec3;
use obvhs::aabb::Aabb;
use obvhs::{BvhBuildParams, bvh2::builder::build_bvh2};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::render::tf::{LUT_LEN, Mode, lut_index};
use crate::render::volume::{NO_DATA, PAGE_Z, Packed, PageTable};

/// Bricks of the skipping grid, in voxels (x, y, z); keep in sync with `BRICK` in the
/// shader. 0.48 x 0.48 x 0.24 mm at 240 x 240 x 60 um voxels. With distance jumps, small
/// bricks clip the march to the visible voxels more tightly than they cost in extra jumps:
/// the enhanced iso view of the 100-layer sample at 1024 x 768 takes 3.70 M steps (samples
/// and jumps) with these, 4.05 M with 2^3, 4.76 M with 4^3, 4.85 M with 4 x 4 x 8 and 3.80 M
/// with single voxels.
pub const BRICK: [usize; 3] = [2, 2, 4];
/// Bricks merged into the BVH's boxes: about 2 x 2 x 0.5 mm.
pub const BVH_BRICK: [usize; 3] = [8, 8, 8];
/// Above this fraction of occupied bricks the grid skips too little to pay for its checks,
/// and the scene marches brute force.
pub const DENSE_GRID: f64 = 0.9;

/// Flag bits of [`RayParams::dims`]`[3]`.
pub const FLAG_SKIP: u32 = 1;
pub const FLAG_JITTER: u32 = 2;
pub const FLAG_GEOMETRY: u32 = 4;
pub const FLAG_GRID: u32 = 8;
/// The volume is paged: voxels are found through its page table.
pub const FLAG_PAGED: u32 = 16;
/// The benchmark's measured floor: [`Scene::cells`] holds each ray's spans of samples in
/// occupied bricks, worked out beforehand (see `cpu::spans_scene`).
pub const FLAG_SPANS: u32 = 32;

/// How a ray skips the space the transfer function hides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Skipping {
    /// Brute force: every sample from entry to exit.
    Off,
    /// Walk the grid of occupied bricks (3-D DDA) and sample only inside them: no stack and
    /// little branching, which suits SIMD software adapters such as lavapipe.
    #[default]
    Grid,
    /// Traverse a BVH over merged occupied boxes (fewer, larger boxes; stack-based).
    Bvh,
}

impl Skipping {
    pub fn name(self) -> &'static str {
        match self {
            Skipping::Off => "off",
            Skipping::Grid => "grid",
            Skipping::Bvh => "bvh",
        }
    }
}

// `skipping = true/false` (older specs) or a name.
impl<'de> Deserialize<'de> for Skipping {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Skipping, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Skipping;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("\"grid\", \"bvh\", \"off\" or a boolean")
            }
            fn visit_bool<E: serde::de::Error>(self, v: bool) -> Result<Skipping, E> {
                Ok(if v { Skipping::Grid } else { Skipping::Off })
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Skipping, E> {
                match v {
                    "grid" => Ok(Skipping::Grid),
                    "bvh" => Ok(Skipping::Bvh),
                    "off" => Ok(Skipping::Off),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// Uniform block of `shaders/raymarch.wgsl` (keep in sync with `struct Params` there).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct RayParams {
    /// Camera position (perspective) or view-plane centre (orthographic); w = 1 perspective.
    pub cam_origin: [f32; 4],
    /// Unit right vector; w = half width of the view (mm, or tan of the half angle x aspect).
    pub cam_right: [f32; 4],
    /// Unit up vector; w = half height (mm, or tan of the half angle).
    pub cam_up: [f32; 4],
    /// Unit view direction; w unused.
    pub cam_forward: [f32; 4],
    /// World box of the volume (mm, z exaggerated); w unused.
    pub box_min: [f32; 4],
    pub box_max: [f32; 4],
    /// World voxel size (x, y, z); w = sampling step as a fraction of a voxel.
    pub voxel: [f32; 4],
    /// nx, ny, nz, flags.
    pub dims: [u32; 4],
    /// width, height, mode (0 composite, 1 MIP, 2 MinIP), BVH node count.
    pub image: [u32; 4],
    /// Clip plane: samples with dot(n, p) > d are cut; n = 0 disables it.
    pub clip: [f32; 4],
    /// Background colour (linear in the image's 0-1 sRGB values), alpha 1.
    pub background: [f32; 4],
    /// Geometry overlay colour (rgb) and extinction per mm (w).
    pub geometry: [f32; 4],
    /// x: transmittance below which a ray stops; y: the LUT length; z, w unused.
    pub misc: [f32; 4],
    /// Brick grid of [`Scene::cells`]: bricks along x, y, z; w unused.
    pub grid: [u32; 4],
    /// Page table of a paged volume: page side, pages along x and y, log2 of the side.
    pub pages: [u32; 4],
    /// Where voxel (0, 0) lies in its page, x and y; z, w unused.
    pub page_offset: [u32; 4],
    /// x: the stride at which workgroup rows are dealt out (set by the GPU marcher per
    /// adapter, see `gpu::row_stride`); y, z, w unused.
    pub dispatch: [u32; 4],
    /// The pixels the GPU marcher casts, x0, y0, width, height (its [`Scene::footprint`],
    /// set per frame); the image buffer holds this rectangle's rows.
    pub rect: [u32; 4],
}

/// A BVH node as the shader reads it (keep in sync with `struct Node`): `count == 0` is an
/// inner node whose children are `first` and `first + 1`; otherwise a leaf over
/// `boxes[first .. first + count]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GpuNode {
    pub min: [f32; 3],
    pub count: u32,
    pub max: [f32; 3],
    pub first: u32,
}

/// An occupied box (a run of visible bricks), world mm (keep in sync with `struct Box3`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GpuBox {
    pub min: [f32; 3],
    pub _pad0: u32,
    pub max: [f32; 3],
    pub _pad1: u32,
}

/// Camera of a render.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    pub projection: Projection,
    /// Degrees; 0 looks from +X towards -X, -90 from -Y (the front).
    pub azimuth_deg: f64,
    /// Degrees above the build plane; 90 looks straight down.
    pub elevation_deg: f64,
    /// >1 magnifies.
    pub zoom: f64,
    /// Vertical field of view of the perspective camera.
    pub fov_deg: f64,
    /// World point (mm, z in real mm above the platform) the view centres on and orbits
    /// around; None centres the volume. The framing scale stays the whole volume's.
    pub target_mm: Option<[f64; 3]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    #[default]
    Orthographic,
    Perspective,
}

impl Default for CameraSpec {
    fn default() -> Self {
        CameraSpec::view("iso").unwrap_or(CameraSpec {
            projection: Projection::Orthographic,
            azimuth_deg: -60.0,
            elevation_deg: 35.0,
            zoom: 1.0,
            fov_deg: 30.0,
            target_mm: None,
        })
    }
}

impl CameraSpec {
    /// Named views: iso, top, front, side.
    pub fn view(name: &str) -> Option<CameraSpec> {
        let (az, el) = match name {
            "iso" => (-60.0, 35.0),
            "top" => (-90.0, 90.0),
            "front" => (-90.0, 0.0),
            "side" => (0.0, 0.0),
            _ => return None,
        };
        Some(CameraSpec {
            projection: Projection::Orthographic,
            azimuth_deg: az,
            elevation_deg: el,
            zoom: 1.0,
            fov_deg: 30.0,
            target_mm: None,
        })
    }
}

/// The screen placement of a frame: where world directions point, how big a mm is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Framing {
    /// mm per pixel at the view plane (orthographic), or at the volume centre (perspective).
    pub mm_per_px: f64,
    /// Screen directions (x right, y down) of world +X, +Y, +Z.
    pub axes: [[f32; 2]; 3],
}

/// Fraction of the image the volume may fill, leaving room for title and colour bar.
const FILL_W: f64 = 0.80;
const FILL_H: f64 = 0.72;
/// Where the volume's centre lands, as a fraction of the image (x right, y down).
const CENTER_AT: [f64; 2] = [0.45, 0.53];

#[derive(Clone)]
pub struct Scene {
    pub params: RayParams,
    pub lut: Vec<[f32; 4]>,
    pub nodes: Vec<GpuNode>,
    pub boxes: Vec<GpuBox>,
    /// One byte per [`BRICK`] (x fastest, four to a u32, low byte first): 0 where the brick
    /// holds a voxel the transfer function (or the geometry overlay) can make visible, else
    /// the chessboard distance in bricks to the nearest such brick ahead of the camera's
    /// rays (see [`brick_distances`] and [`Scene::toward`]), so a ray in a clear brick leaves
    /// the whole clear cube ahead of it in one jump. Empty unless the scene skips on the grid.
    /// Under [`FLAG_SPANS`], the rays' spans instead.
    pub cells: Vec<u32>,
    /// Bricks of [`Scene::cells`] that are occupied.
    pub occupied: u32,
    /// Which bricks are occupied (x fastest), to measure `cells` again for a new camera.
    bricks: Vec<bool>,
    /// The side of each brick axis that `cells` looks ahead to: +1 or -1 where all the
    /// camera's rays run that way, 0 (both sides) where they do not.
    pub toward: [i8; 3],
    pub framing: Framing,
    /// The vertical exaggeration the box was built with (a camera target's z follows it).
    pub z_exaggeration: f64,
}

/// Inputs of [`Scene::build`] besides the volume.
#[derive(Debug, Clone)]
pub struct SceneSpec {
    pub width: u32,
    pub height: u32,
    pub camera: CameraSpec,
    pub z_exaggeration: f64,
    pub mode: Mode,
    /// Sampling step as a fraction of a voxel along the axis a ray crosses fastest (<= 0.5).
    pub step_fraction: f64,
    pub skipping: Skipping,
    pub jitter: bool,
    /// Geometry overlay colour and extinction per mm (None = off).
    pub geometry: Option<([f32; 3], f64)>,
    pub background: [f32; 3],
    /// Clip plane in world mm (before exaggeration): keep points with dot(n, p) <= d.
    pub clip_plane: Option<([f64; 3], f64)>,
}

fn v3(a: Vec3) -> [f32; 4] {
    [a.x, a.y, a.z, 0.0]
}

impl Scene {
    /// Bricks of the skipping grid marked occupied (0 when the scene does not skip on it).
    pub fn occupied_bricks(&self) -> u32 {
        self.occupied
    }

    /// The pixels whose rays can enter the volume's box, `[x0, y0, x1, y1)`: the bounds of
    /// its projected corners, a pixel wider each side for rounding. Every other pixel is
    /// background, so neither marcher casts it (a 1024 x 768 iso view of the sample casts
    /// 46 % of its rays). The whole image when a corner is not in front of a perspective eye.
    pub fn footprint(&self) -> [u32; 4] {
        let p = &self.params;
        let [w, h] = [p.image[0], p.image[1]];
        let rows = [p.cam_origin, p.cam_right, p.cam_up, p.cam_forward];
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for c in 0..8 {
            let pick = |a: usize| {
                if c >> a & 1 == 0 {
                    p.box_min[a]
                } else {
                    p.box_max[a]
                }
            };
            let (at, depth) = project(
                &rows,
                Vec3::new(pick(0), pick(1), pick(2)),
                w as f32,
                h as f32,
            );
            // Pixel x's ray passes through x + 0.5.
            if !(depth > 1e-6 && at[0].is_finite() && at[1].is_finite()) {
                return [0, 0, w, h];
            }
            for a in 0..2 {
                lo[a] = lo[a].min(at[a] - 0.5);
                hi[a] = hi[a].max(at[a] - 0.5);
            }
        }
        let clamp = |x: f32, n: u32| x.clamp(0.0, n as f32) as u32;
        let [x0, y0] = [clamp(lo[0].floor() - 1.0, w), clamp(lo[1].floor() - 1.0, h)];
        let [x1, y1] = [clamp(hi[0].ceil() + 2.0, w), clamp(hi[1].ceil() + 2.0, h)];
        [x0, y0, x1.max(x0), y1.max(y0)]
    }

    /// Another camera and image size over the same volume, transfer function and skipping
    /// structure (a viewer's drag frames and the full frame after them).
    pub fn set_view(&mut self, camera: &CameraSpec, width: u32, height: u32) {
        self.params.image[0] = width;
        self.params.image[1] = height;
        self.set_camera(camera);
    }

    /// Points the scene's camera elsewhere, keeping the volume, transfer function and
    /// skipping structure (turntables).
    pub fn set_camera(&mut self, camera: &CameraSpec) {
        let p = &mut self.params;
        let corner = |b: [f32; 4]| Vec3::new(b[0], b[1], b[2]);
        let (rows, framing) = camera_frame(
            corner(p.box_min),
            corner(p.box_max),
            p.image[0],
            p.image[1],
            camera,
            self.z_exaggeration,
        );
        [p.cam_origin, p.cam_right, p.cam_up, p.cam_forward] = rows;
        self.framing = framing;
        let toward = toward(&self.params);
        if !self.cells.is_empty() && toward != self.toward {
            self.cells = cells_of(&self.bricks, self.params.grid, toward);
            self.toward = toward;
        }
    }

    pub fn build(
        packed: &Packed,
        box_min_mm: [f64; 3],
        voxel_mm: [f64; 3],
        lut: Vec<[f32; 4]>,
        s: &SceneSpec,
    ) -> Scene {
        let k = s.z_exaggeration.max(1e-6);
        let vox = Vec3::new(
            voxel_mm[0] as f32,
            voxel_mm[1] as f32,
            (voxel_mm[2] * k) as f32,
        );
        let bmin = Vec3::new(
            box_min_mm[0] as f32,
            box_min_mm[1] as f32,
            (box_min_mm[2] * k) as f32,
        );
        let [nx, ny, nz] = packed.dims;
        let bmax = bmin + vox * Vec3::new(nx as f32, ny as f32, nz as f32);
        // Each ray scales it by its fastest axis (see the marchers' `Ray::step`).
        let step = s.step_fraction.clamp(0.01, 0.5) as f32;

        let (camera, framing) = camera_frame(bmin, bmax, s.width, s.height, &s.camera, k);

        let mut flags = 0;
        match s.skipping {
            Skipping::Off => {}
            Skipping::Bvh => flags |= FLAG_SKIP,
            Skipping::Grid => flags |= FLAG_GRID,
        }
        if s.jitter {
            flags |= FLAG_JITTER;
        }
        let (geo_rgb, geo_sigma) = s.geometry.unwrap_or(([0.0; 3], 0.0));
        if s.geometry.is_some() {
            flags |= FLAG_GEOMETRY;
        }
        let (pages, page_offset) = match packed.pages() {
            Some(t) => {
                flags |= FLAG_PAGED;
                (
                    [t.side, t.grid[0], t.grid[1], t.side.trailing_zeros()],
                    [t.offset[0], t.offset[1], 0, 0],
                )
            }
            None => ([0; 4], [0; 4]),
        };
        let clip = match s.clip_plane {
            // The plane is given in real mm; the march runs in exaggerated z.
            Some((n, d)) => [n[0] as f32, n[1] as f32, (n[2] / k) as f32, d as f32],
            None => [0.0; 4],
        };
        let (nodes, boxes) = if s.skipping == Skipping::Bvh {
            occupied_bvh(packed, &lut, bmin, vox, s.geometry.is_some())
        } else {
            (Vec::new(), Vec::new())
        };
        let grid = [
            nx.div_ceil(BRICK[0]) as u32,
            ny.div_ceil(BRICK[1]) as u32,
            nz.div_ceil(BRICK[2]) as u32,
            0,
        ];
        let mut bricks = if s.skipping == Skipping::Grid {
            occupied_bricks_of(packed, &lut, s.geometry.is_some())
        } else {
            Vec::new()
        };
        let mut occupied = bricks.iter().filter(|&&o| o).count() as u32;
        let total = (grid[0] * grid[1] * grid[2]) as f64;
        if occupied as f64 > DENSE_GRID * total {
            flags &= !FLAG_GRID;
            bricks.clear();
            occupied = 0;
        }
        let params = RayParams {
            cam_origin: camera[0],
            cam_right: camera[1],
            cam_up: camera[2],
            cam_forward: camera[3],
            box_min: v3(bmin),
            box_max: v3(bmax),
            voxel: [vox.x, vox.y, vox.z, step],
            dims: [nx as u32, ny as u32, nz as u32, flags],
            image: [s.width, s.height, s.mode.code(), nodes.len() as u32],
            clip,
            background: [s.background[0], s.background[1], s.background[2], 1.0],
            geometry: [geo_rgb[0], geo_rgb[1], geo_rgb[2], geo_sigma as f32],
            misc: [0.002, LUT_LEN as f32, 0.0, 0.0],
            grid,
            pages,
            page_offset,
            dispatch: [1, 0, 0, 0],
            rect: [0; 4],
        };
        let toward = toward(&params);
        let cells = if bricks.is_empty() {
            Vec::new()
        } else {
            cells_of(&bricks, grid, toward)
        };
        Scene {
            params,
            lut,
            nodes,
            boxes,
            cells,
            occupied,
            bricks,
            toward,
            framing,
            z_exaggeration: k,
        }
    }
}

/// The camera rows of [`RayParams`] (origin, right, up, forward) and the framing that puts
/// the box `bmin..bmax` (z exaggerated by `k`) in a `width x height` image.
/// Where a scene point lands in the image (px from the left and top edges, so pixel `x`
/// has its centre at `x + 0.5`), as the marchers' rays see it, and its depth along the view
/// direction (1 for an orthographic camera).
pub(crate) fn project(rows: &[[f32; 4]; 4], p: Vec3, w: f32, h: f32) -> ([f32; 2], f32) {
    let row = |r: [f32; 4]| Vec3::new(r[0], r[1], r[2]);
    let (o, right, up, fwd) = (row(rows[0]), row(rows[1]), row(rows[2]), row(rows[3]));
    let d = p - o;
    let z = if rows[0][3] > 0.5 { d.dot(fwd) } else { 1.0 };
    let (u, v) = (d.dot(right) / z / rows[1][3], d.dot(up) / z / rows[2][3]);
    ([(u + 1.0) / 2.0 * w, (1.0 - v) / 2.0 * h], z)
}

pub(crate) fn camera_frame(
    bmin: Vec3,
    bmax: Vec3,
    width: u32,
    height: u32,
    camera: &CameraSpec,
    k: f64,
) -> ([[f32; 4]; 4], Framing) {
    // Camera basis.
    let (az, el) = (
        camera.azimuth_deg.to_radians(),
        camera.elevation_deg.to_radians(),
    );
    let to_eye = Vec3::new(
        (el.cos() * az.cos()) as f32,
        (el.cos() * az.sin()) as f32,
        el.sin() as f32,
    );
    let forward = -to_eye;
    let mut right = forward.cross(Vec3::Z);
    if right.length_squared() < 1e-8 {
        // Looking straight down: keep +Y up on screen by taking right from the azimuth.
        right = Vec3::new(-(az.sin() as f32), az.cos() as f32, 0.0);
    }
    let right = right.normalize_or_zero();
    let up = right.cross(forward).normalize_or_zero();
    let center = 0.5 * (bmin + bmax);
    // The point that lands at CENTER_AT; the scale is fitted to the whole box either way.
    let target = camera.target_mm.map_or(center, |t| {
        Vec3::new(t[0] as f32, t[1] as f32, (t[2] * k) as f32)
    });
    let corners: Vec<Vec3> = (0..8)
        .map(|c| {
            Vec3::new(
                if c & 1 == 0 { bmin.x } else { bmax.x },
                if c & 2 == 0 { bmin.y } else { bmax.y },
                if c & 4 == 0 { bmin.z } else { bmax.z },
            )
        })
        .collect();
    let (w, h) = (width.max(1) as f64, height.max(1) as f64);
    let aspect = w / h;
    let zoom = camera.zoom.max(1e-3);
    let radius = corners
        .iter()
        .map(|c| (*c - center).length())
        .fold(0.0f32, f32::max)
        .max(1e-3);
    let (origin, half_w, half_h, persp, mm_per_px);
    match camera.projection {
        Projection::Orthographic => {
            let ext_r = corners
                .iter()
                .map(|c| (*c - center).dot(right).abs())
                .fold(0.0f32, f32::max) as f64;
            let ext_u = corners
                .iter()
                .map(|c| (*c - center).dot(up).abs())
                .fold(0.0f32, f32::max) as f64;
            // half sizes so that the extents fill FILL_W x FILL_H of the image
            let hh = (ext_u / FILL_H).max(ext_r / FILL_W / aspect).max(1e-3) / zoom;
            let hw = hh * aspect;
            half_w = hw as f32;
            half_h = hh as f32;
            mm_per_px = 2.0 * hh / h;
            // Shift the view so the centre lands at CENTER_AT.
            let du = (0.5 - CENTER_AT[0]) * 2.0 * hw;
            let dv = (CENTER_AT[1] - 0.5) * 2.0 * hh;
            let view_center = target + right * du as f32 + up * dv as f32;
            // Far enough back that every ray starts outside the box.
            let back = 2.0 * radius + (target - center).length() + 1.0;
            origin = view_center - forward * back;
            persp = 0.0;
        }
        Projection::Perspective => {
            let tan_half = (camera.fov_deg.clamp(5.0, 120.0).to_radians() / 2.0).tan();
            let fit = (radius as f64 / FILL_H).max(radius as f64 / FILL_W / aspect);
            let dist = fit / tan_half / zoom + radius as f64;
            half_h = tan_half as f32;
            half_w = (tan_half * aspect) as f32;
            mm_per_px = 2.0 * (dist - 0.0) * tan_half / h;
            let du = (0.5 - CENTER_AT[0]) * 2.0 * tan_half * aspect * dist;
            let dv = (CENTER_AT[1] - 0.5) * 2.0 * tan_half * dist;
            origin = target - forward * dist as f32 + right * du as f32 + up * dv as f32;
            persp = 1.0;
        }
    }
    let screen = |d: Vec3| {
        let v = [d.dot(right), -d.dot(up)];
        let n = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if n < 1e-4 {
            [0.0, 0.0]
        } else {
            [v[0] / n, v[1] / n]
        }
    };
    let framing = Framing {
        mm_per_px,
        axes: [screen(Vec3::X), screen(Vec3::Y), screen(Vec3::Z)],
    };
    (
        [
            [origin.x, origin.y, origin.z, persp],
            [right.x, right.y, right.z, half_w],
            [up.x, up.y, up.z, half_h],
            v3(forward),
        ],
        framing,
    )
}

/// Whether each voxel (i, j, k) can be visible under the transfer function (or the
/// geometry overlay).
fn visible_voxels(
    packed: &Packed,
    lut: &[[f32; 4]],
    geometry: bool,
) -> impl Fn(usize, usize, usize) -> bool {
    let visible_q = visible_values(lut);
    move |i, j, k| {
        packed.locate(i, j, k).is_some_and(|idx| {
            visible_q[packed.value(idx) as usize] || (geometry && packed.geometry(idx) != 0)
        })
    }
}

/// Whether each stored value (0 is no data) has extinction under `lut`: one table lookup a
/// voxel, where the LUT index costs a division (the occupancy scan of the sample took 2x
/// as long so).
fn visible_values(lut: &[[f32; 4]]) -> Vec<bool> {
    (0..=u16::MAX)
        .map(|q| q != NO_DATA && lut[lut_index(q)][3] > 0.0)
        .collect()
}

/// Whether each brick of the skipping grid holds a voxel that can be visible, x fastest.
fn occupied_bricks_of(packed: &Packed, lut: &[[f32; 4]], geometry: bool) -> Vec<bool> {
    if let Some(t) = packed.pages() {
        return occupied_bricks_paged(packed, t, lut, geometry);
    }
    let [nx, ny, nz] = packed.dims;
    let (bx, by, bz) = (
        nx.div_ceil(BRICK[0]),
        ny.div_ceil(BRICK[1]),
        nz.div_ceil(BRICK[2]),
    );
    let visible = visible_values(lut);
    // visible_below[q]: how many stored values under q are visible.
    let mut visible_below = vec![0u32; visible.len() + 1];
    for (q, &v) in visible.iter().enumerate() {
        visible_below[q + 1] = visible_below[q] + u32::from(v);
    }
    let vis = visible_voxels(packed, lut, geometry);
    // Each slab of brick layers is scanned on its own thread: first each brick's range of
    // stored values (no data aside) and whether it holds a part, which vectorises; a brick
    // is clear where no value in its range is visible and occupied where an end of it is.
    // Only the bricks whose range holds visible values strictly inside it are scanned
    // voxel by voxel.
    let mut seen = vec![false; bx * by * bz];
    seen.par_chunks_mut(bx * by)
        .enumerate()
        .for_each(|(kb, slab)| {
            let ks = kb * BRICK[2]..((kb + 1) * BRICK[2]).min(nz);
            let n = bx * by;
            // Values less one, so that no data (0) wraps to the top and drops out of a
            // minimum.
            let mut lo = vec![u16::MAX; n];
            let mut hi = vec![0u16; n];
            let mut part = vec![false; n];
            let mut row = vec![0u16; nx];
            for k in ks.clone() {
                for j in 0..ny {
                    let at = (k * ny + j) * nx;
                    let row: &[u16] = if cfg!(target_endian = "little") {
                        &bytemuck::cast_slice(packed.words().0)[at..at + nx]
                    } else {
                        for (i, v) in row.iter_mut().enumerate() {
                            *v = packed.value(at + i);
                        }
                        &row
                    };
                    let cells = (j / BRICK[1]) * bx..(j / BRICK[1] + 1) * bx;
                    let (lo, hi) = (&mut lo[cells.clone()], &mut hi[cells.clone()]);
                    const { assert!(BRICK[0] == 2) };
                    let pairs = row.chunks_exact(2);
                    if let [v] = pairs.remainder() {
                        lo[bx - 1] = lo[bx - 1].min(v.wrapping_sub(1));
                        hi[bx - 1] = hi[bx - 1].max(*v);
                    }
                    for ((p, lo), hi) in pairs.zip(lo.iter_mut()).zip(hi.iter_mut()) {
                        *lo = (*lo).min(p[0].wrapping_sub(1)).min(p[1].wrapping_sub(1));
                        *hi = (*hi).max(p[0]).max(p[1]);
                    }
                    if geometry {
                        for (i, p) in part[cells].iter_mut().enumerate() {
                            let i0 = i * BRICK[0];
                            *p |=
                                (i0..(i0 + BRICK[0]).min(nx)).any(|i| packed.geometry(at + i) != 0);
                        }
                    }
                }
            }
            for (c, o) in slab.iter_mut().enumerate() {
                let (lo, hi) = (lo[c].wrapping_add(1) as usize, hi[c] as usize);
                *o = if part[c] || (lo != 0 && (visible[lo] || visible[hi])) {
                    true
                } else if lo == 0 || visible_below[hi + 1] == visible_below[lo] {
                    false // no data only, or no visible value between its ends
                } else {
                    let (bi, bj) = (c % bx, c / bx);
                    ks.clone().any(|k| {
                        (bj * BRICK[1]..((bj + 1) * BRICK[1]).min(ny)).any(|j| {
                            (bi * BRICK[0]..((bi + 1) * BRICK[0]).min(nx)).any(|i| vis(i, j, k))
                        })
                    })
                };
            }
        });
    seen
}

/// [`occupied_bricks_of`] for a paged volume, page by page: each stored voxel marks the
/// bricks it covers, so a coarse voxel is read once rather than once per volume voxel
/// under it. A slab of pages spans whole bricks in z, so slabs run on their own threads.
fn occupied_bricks_paged(
    packed: &Packed,
    t: &PageTable,
    lut: &[[f32; 4]],
    geometry: bool,
) -> Vec<bool> {
    const { assert!(PAGE_Z.is_multiple_of(BRICK[2])) };
    let [nx, ny, nz] = packed.dims;
    let (bx, by, bz) = (
        nx.div_ceil(BRICK[0]),
        ny.div_ceil(BRICK[1]),
        nz.div_ceil(BRICK[2]),
    );
    let visible_q = visible_values(lut);
    let vis = |idx: usize| {
        visible_q[packed.value(idx) as usize] || (geometry && packed.geometry(idx) != 0)
    };
    let side = t.side as usize;
    let [gx, gy, _] = t.grid.map(|g| g as usize);
    // The volume voxels (end exclusive) under node `l` of a page `page` pages along an
    // axis, `d` levels coarser than the volume, clipped to its `n` voxels.
    let under = |page: usize, l: usize, d: u32, offset: u32, n: usize| {
        let g = page * side + (l << d);
        let lo = g.saturating_sub(offset as usize).min(n);
        let hi = (g + (1 << d)).saturating_sub(offset as usize).min(n);
        (lo, hi)
    };
    let mut seen = vec![false; bx * by * bz];
    let slab_bricks = bx * by * (PAGE_Z / BRICK[2]);
    seen.par_chunks_mut(slab_bricks.max(1))
        .enumerate()
        .for_each(|(pk, slab)| {
            for pj in 0..gy {
                for pi in 0..gx {
                    let Some((d, first)) = PageTable::decode(t.entries[(pk * gy + pj) * gx + pi])
                    else {
                        continue;
                    };
                    let s = side >> d;
                    for lk in 0..PAGE_Z.min(nz.saturating_sub(pk * PAGE_Z)) {
                        let kb = lk / BRICK[2];
                        for lj in 0..s {
                            let (j0, j1) = under(pj, lj, d, t.offset[1], ny);
                            if j0 == j1 {
                                continue;
                            }
                            let row = first + (lk * s + lj) * s;
                            for li in 0..s {
                                let (i0, i1) = under(pi, li, d, t.offset[0], nx);
                                if i0 == i1 || !vis(row + li) {
                                    continue;
                                }
                                for jb in j0 / BRICK[1]..=(j1 - 1) / BRICK[1] {
                                    let cells = &mut slab[(kb * by + jb) * bx..][..bx];
                                    for c in &mut cells[i0 / BRICK[0]..=(i1 - 1) / BRICK[0]] {
                                        *c = true;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        });
    seen
}

/// The largest jump [`Scene::cells`] stores (bricks): further jumps would save a few steps
/// of rays through large empty regions and cost the transform more than they save (the
/// enhanced frame of the sample: 0.74 M jumps at 8, 0.64 M at 16, 0.63 M at 32).
pub const MAX_JUMP: u8 = 16;

/// The side of each axis that all the rays of `p`'s camera run to: +1 where the march's
/// `dv >= 0` holds for every ray, -1 where `dv < 0` does, 0 where rays go both ways (or
/// nearly along the axis's plane, where rounding could turn a ray).
pub fn toward(p: &RayParams) -> [i8; 3] {
    let (f, r, u) = (p.cam_forward, p.cam_right, p.cam_up);
    std::array::from_fn(|c| {
        if p.cam_origin[3] <= 0.5 {
            // Orthographic: every ray runs along the forward vector.
            return if f[c] >= 0.0 { 1 } else { -1 };
        }
        // A perspective ray's direction f + u r + v up is linear in (u, v) over the image
        // (u, v in -1..1), so each component has the sign of the four corners' where they
        // agree.
        let corners = [-1.0f32, 1.0]
            .map(|a| [-1.0f32, 1.0].map(|b| f[c] + a * r[3] * r[c] + b * u[3] * u[c]));
        let corners = corners.as_flattened();
        let margin = 1e-4 * (1.0 + r[3] + u[3]);
        if corners.iter().all(|&x| x > margin) {
            1
        } else if corners.iter().all(|&x| x < -margin) {
            -1
        } else {
            0
        }
    })
}

/// [`Scene::cells`] of occupied bricks on `grid`, looking `toward` (see [`brick_distances`]).
fn cells_of(bricks: &[bool], grid: [u32; 4], toward: [i8; 3]) -> Vec<u32> {
    let dims = [grid[0] as usize, grid[1] as usize, grid[2] as usize];
    brick_distances(bricks, dims, toward)
        .chunks(4)
        .map(|q| {
            q.iter()
                .enumerate()
                .fold(0u32, |w, (k, &v)| w | u32::from(v) << (8 * k))
        })
        .collect()
}

/// Chessboard distance (in bricks, at most [`MAX_JUMP`]) from each brick of a `dims` grid
/// (x fastest) to the nearest occupied one ahead of it; 0 for an occupied brick. Ahead on
/// axis c means at a higher index for `toward[c] = 1`, a lower one for -1, and either for 0:
/// a ray running that way never meets a brick behind it, and leaves the clear cube ahead
/// through the same faces as the cube around it. The metric separates: the distance along
/// x first, then for y and z in turn `d(p) = min over q ahead on p's line of
/// max(|p - q|, d_before(q))`, each row of x on its own thread.
pub fn brick_distances(occupied: &[bool], dims: [usize; 3], toward: [i8; 3]) -> Vec<u8> {
    let [bx, by, bz] = dims;
    let mut d = vec![MAX_JUMP; occupied.len()];
    // Along x: a sweep over each row from each side ahead.
    d.par_chunks_mut(bx.max(1))
        .zip(occupied.par_chunks(bx.max(1)))
        .for_each(|(row, occ)| {
            let step = |run: &mut u8, v: &mut u8, o: bool| {
                *run = if o { 0 } else { (*run + 1).min(MAX_JUMP) };
                *v = (*v).min(*run);
            };
            if toward[0] <= 0 {
                let mut run = MAX_JUMP;
                for (v, &o) in row.iter_mut().zip(occ) {
                    step(&mut run, v, o);
                }
            }
            if toward[0] >= 0 {
                let mut run = MAX_JUMP;
                for (v, &o) in row.iter_mut().zip(occ).rev() {
                    step(&mut run, v, o);
                }
            }
        });
    // Along y, then z, a row of x at a time (so the min and max vectorise): the rows r
    // bricks ahead improve a row's distances while r is below the cap.
    for (n, rows_apart, ahead) in [(by, 1, toward[1]), (bz, by, toward[2])] {
        let before = d.clone();
        d.par_chunks_mut(bx.max(1))
            .enumerate()
            .for_each(|(row_index, row)| {
                let m = (row_index / rows_apart) % n.max(1);
                let mut take = |q: usize, r: u8| {
                    for (v, &g) in row.iter_mut().zip(&before[q * bx..(q + 1) * bx]) {
                        *v = (*v).min(g.max(r));
                    }
                };
                for r in 1..MAX_JUMP as usize {
                    if ahead >= 0 && m + r < n {
                        take(row_index + r * rows_apart, r as u8);
                    }
                    if ahead <= 0 && m >= r {
                        take(row_index - r * rows_apart, r as u8);
                    }
                }
            });
    }
    d
}

/// Bricks the transfer function can make visible, merged into runs along x, and a BVH over
/// them (obvhs), flattened into the shader's node layout.
pub fn occupied_bvh(
    packed: &Packed,
    lut: &[[f32; 4]],
    bmin: Vec3,
    vox: Vec3,
    geometry: bool,
) -> (Vec<GpuNode>, Vec<GpuBox>) {
    let [nx, ny, nz] = packed.dims;
    let (bx, by, bz) = (
        nx.div_ceil(BVH_BRICK[0]),
        ny.div_ceil(BVH_BRICK[1]),
        nz.div_ceil(BVH_BRICK[2]),
    );
    let vis = visible_voxels(packed, lut, geometry);
    let mut visible = vec![false; bx * by * bz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                if vis(i, j, k) {
                    visible[((k / BVH_BRICK[2]) * by + j / BVH_BRICK[1]) * bx + i / BVH_BRICK[0]] =
                        true;
                }
            }
        }
    }
    // Greedy 3-D merge of visible bricks into disjoint boxes (x runs, grown along y, then
    // z): fewer, larger boxes mean fewer traversals per ray.
    let at = |i: usize, j: usize, k: usize| (k * by + j) * bx + i;
    let mut claimed = vec![false; visible.len()];
    let free = |claimed: &[bool], i: usize, j: usize, k: usize| {
        visible[at(i, j, k)] && !claimed[at(i, j, k)]
    };
    let mut boxes = Vec::new();
    for k in 0..bz {
        for j in 0..by {
            for i in 0..bx {
                if !free(&claimed, i, j, k) {
                    continue;
                }
                let mut i1 = i + 1;
                while i1 < bx && free(&claimed, i1, j, k) {
                    i1 += 1;
                }
                let mut j1 = j + 1;
                while j1 < by && (i..i1).all(|ii| free(&claimed, ii, j1, k)) {
                    j1 += 1;
                }
                let mut k1 = k + 1;
                while k1 < bz && (j..j1).all(|jj| (i..i1).all(|ii| free(&claimed, ii, jj, k1))) {
                    k1 += 1;
                }
                for kk in k..k1 {
                    for jj in j..j1 {
                        for ii in i..i1 {
                            claimed[at(ii, jj, kk)] = true;
                        }
                    }
                }
                let lo = [i * BVH_BRICK[0], j * BVH_BRICK[1], k * BVH_BRICK[2]];
                let hi = [
                    (i1 * BVH_BRICK[0]).min(nx),
                    (j1 * BVH_BRICK[1]).min(ny),
                    (k1 * BVH_BRICK[2]).min(nz),
                ];
                let w = |c: usize, n: usize| bmin[c] + vox[c] * n as f32;
                boxes.push(GpuBox {
                    min: [w(0, lo[0]), w(1, lo[1]), w(2, lo[2])],
                    _pad0: 0,
                    max: [w(0, hi[0]), w(1, hi[1]), w(2, hi[2])],
                    _pad1: 0,
                });
            }
        }
    }
    if boxes.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let aabbs: Vec<Aabb> = boxes
        .iter()
        .map(|b| Aabb::new(Vec3::from(b.min).into(), Vec3::from(b.max).into()))
        .collect();
    let mut build_time = std::time::Duration::ZERO;
    let bvh = build_bvh2(&aabbs, BvhBuildParams::fast_build(), &mut build_time);
    // Leaves index boxes in BVH order so each leaf's boxes are contiguous.
    let ordered: Vec<GpuBox> = bvh
        .primitive_indices
        .iter()
        .map(|&p| boxes[p as usize])
        .collect();
    let nodes = bvh
        .nodes
        .iter()
        .map(|n| GpuNode {
            min: [n.aabb.min.x, n.aabb.min.y, n.aabb.min.z],
            count: n.prim_count,
            max: [n.aabb.max.x, n.aabb.max.y, n.aabb.max.z],
            first: n.first_index,
        })
        .collect();
    (nodes, ordered)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shader() {
        assert_eq!(std::mem::size_of::<RayParams>(), 18 * 16);
        assert_eq!(std::mem::offset_of!(RayParams, rect), 17 * 16);
        assert_eq!(std::mem::offset_of!(RayParams, dispatch), 16 * 16);
        assert_eq!(std::mem::offset_of!(RayParams, pages), 14 * 16);
        assert_eq!(std::mem::offset_of!(RayParams, grid), 13 * 16);
        assert_eq!(std::mem::size_of::<GpuNode>(), 32);
        assert_eq!(std::mem::offset_of!(GpuNode, max), 16);
        assert_eq!(std::mem::offset_of!(GpuNode, first), 28);
        assert_eq!(std::mem::size_of::<GpuBox>(), 32);
        assert_eq!(std::mem::offset_of!(RayParams, misc), 12 * 16);
    }

    #[test]
    fn a_camera_target_lands_where_the_centre_would_at_the_same_scale() {
        let (bmin, bmax) = (Vec3::new(10.0, 20.0, 0.0), Vec3::new(110.0, 90.0, 12.0));
        let (w, h) = (800u32, 600u32);
        let want = [
            CENTER_AT[0] as f32 * w as f32,
            CENTER_AT[1] as f32 * h as f32,
        ];
        let k = 2.0;
        for projection in [Projection::Orthographic, Projection::Perspective] {
            let mut cam = CameraSpec {
                projection,
                azimuth_deg: -50.0,
                elevation_deg: 30.0,
                zoom: 3.0,
                ..CameraSpec::default()
            };
            let (rows, plain) = camera_frame(bmin, bmax, w, h, &cam, k);
            let (at, _) = project(&rows, 0.5 * (bmin + bmax), w as f32, h as f32);
            assert!(
                (at[0] - want[0]).abs() < 0.01 && (at[1] - want[1]).abs() < 0.01,
                "{at:?}"
            );

            // A world point near a corner, 3 mm up: z is exaggerated like the box's.
            cam.target_mm = Some([100.0, 30.0, 3.0]);
            let (rows, framing) = camera_frame(bmin, bmax, w, h, &cam, k);
            let t = Vec3::new(100.0, 30.0, 6.0);
            let (at, _) = project(&rows, t, w as f32, h as f32);
            assert!(
                (at[0] - want[0]).abs() < 0.01 && (at[1] - want[1]).abs() < 0.01,
                "{projection:?}: the target lands at {at:?}, not {want:?}"
            );
            assert!((framing.mm_per_px - plain.mm_per_px).abs() < 1e-9 * plain.mm_per_px);
            // Every orthographic ray starts in front of the box (a perspective eye may
            // sit inside it, as in a fly-through; its rays start at the eye).
            if projection == Projection::Perspective {
                continue;
            }
            let row = |r: [f32; 4]| Vec3::new(r[0], r[1], r[2]);
            for c in 0..8 {
                let corner = Vec3::new(
                    if c & 1 == 0 { bmin.x } else { bmax.x },
                    if c & 2 == 0 { bmin.y } else { bmax.y },
                    if c & 4 == 0 { bmin.z } else { bmax.z },
                );
                assert!((corner - row(rows[0])).dot(row(rows[3])) > 0.0);
            }
        }
    }

    /// The occupied bricks a voxel-by-voxel scan of `vis` gives, x fastest.
    fn bricks_of_voxels(dims: [usize; 3], vis: impl Fn(usize, usize, usize) -> bool) -> Vec<bool> {
        let [bx, by, bz] = [0, 1, 2].map(|a| dims[a].div_ceil(BRICK[a]));
        let mut want = vec![false; bx * by * bz];
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    if vis(i, j, k) {
                        want[((k / BRICK[2]) * by + j / BRICK[1]) * bx + i / BRICK[0]] = true;
                    }
                }
            }
        }
        want
    }

    /// Page by page, the occupied bricks of a paged volume are those its voxels one by one
    /// give: pages at three levels, a crop offset into the first page, a short last slab.
    #[test]
    fn paged_occupancy_matches_a_scan_of_every_voxel() {
        use crate::render::volume::Quantizer;
        let dims = [11, 6, 20];
        let entries = vec![
            PageTable::entry(0, 0),
            PageTable::entry(1, 1024),
            PageTable::entry(2, 1280),
            PageTable::entry(0, 1296),
        ];
        let n = 1296 + 8 * 8 * 4;
        let table = PageTable {
            side: 8,
            grid: [2, 1, 2],
            offset: [3, 1],
            entries,
        };
        let pool: Vec<f32> = (0..n as u32)
            .map(|k| match k.wrapping_mul(2_654_435_761) % 7 {
                0 => f32::NAN,
                r => -0.2 + 0.05 * r as f32,
            })
            .collect();
        let mask: Vec<u8> = (0..n).map(|k| u8::from(k % 11 == 0)).collect();
        let packed = Packed::paged(dims, &pool, &mask, table.clone(), Quantizer::HEIGHTS);
        let lut: Vec<[f32; 4]> = (0..LUT_LEN)
            .map(|k| [0.0, 0.0, 0.0, if k < LUT_LEN / 3 { 1.0 } else { 0.0 }])
            .collect();
        for geometry in [false, true] {
            let got = occupied_bricks_paged(&packed, &table, &lut, geometry);
            let vis = visible_voxels(&packed, &lut, geometry);
            let want = bricks_of_voxels(dims, vis);
            assert_eq!(got, want, "geometry {geometry}");
            assert!(want.iter().any(|&o| o) && !want.iter().all(|&o| o));
        }
    }

    /// The occupied bricks of a whole volume are those its voxels one by one give: odd
    /// sides, holes, bricks whose values lie in one hidden band, bricks whose ends are
    /// hidden but hold a visible value between them, and part masks.
    #[test]
    fn whole_occupancy_matches_a_scan_of_every_voxel() {
        use crate::render::volume::{Quantizer, Volume};
        let dims = [11, 7, 9];
        let n = dims[0] * dims[1] * dims[2];
        let hash = |k: usize| (k as u32).wrapping_mul(2_654_435_761) >> 8;
        // Each brick row of the volume draws from its own narrow range of heights.
        let values: Vec<f32> = (0..n)
            .map(|k| {
                let (i, j, z) = (
                    k % dims[0],
                    (k / dims[0]) % dims[1],
                    k / (dims[0] * dims[1]),
                );
                if hash(k) % 13 == 0 {
                    return f32::NAN;
                }
                let base = -0.18 + 0.02 * ((i / 2 + 3 * (j / 2) + 5 * (z / 4)) % 18) as f32;
                base + 0.012 * (hash(k) % 5) as f32 / 4.0
            })
            .collect();
        let geometry: Vec<u8> = (0..n).map(|k| u8::from(hash(k) % 17 == 0)).collect();
        let v = Volume {
            dims,
            voxel_mm: [1.0; 3],
            box_min_mm: [0.0; 3],
            values,
            geometry,
            first_layer: 1,
            channel: "fused".into(),
            level: 0,
        };
        let packed = Packed::new(&v, Quantizer::HEIGHTS);
        // Visible in narrow bands, so a brick's range can hold visible values between
        // hidden ends.
        let lut: Vec<[f32; 4]> = (0..LUT_LEN)
            .map(|k| [0.0, 0.0, 0.0, if k % 40 < 3 { 1.0 } else { 0.0 }])
            .collect();
        for geometry in [false, true] {
            let got = occupied_bricks_of(&packed, &lut, geometry);
            let vis = visible_voxels(&packed, &lut, geometry);
            let want = bricks_of_voxels(dims, vis);
            assert_eq!(got, want, "geometry {geometry}");
            let occupied = want.iter().filter(|&&o| o).count();
            assert!(
                occupied > want.len() / 5 && occupied < want.len() * 4 / 5,
                "{occupied} of {}",
                want.len()
            );
        }
    }

    /// The side each axis's rays run to: an orthographic camera's forward vector's signs;
    /// a perspective camera's where its four image corners agree, 0 where they do not.
    #[test]
    fn toward_is_where_every_ray_runs() {
        let (bmin, bmax) = (Vec3::new(0.0, 0.0, 0.0), Vec3::new(100.0, 70.0, 6.0));
        let params = |camera: CameraSpec| {
            let (rows, _) = camera_frame(bmin, bmax, 320, 240, &camera, 1.0);
            let mut p = RayParams::zeroed();
            [p.cam_origin, p.cam_right, p.cam_up, p.cam_forward] = rows;
            p
        };
        let view = |name: &str, projection| CameraSpec {
            projection,
            ..CameraSpec::view(name).unwrap()
        };
        let (ortho, persp) = (Projection::Orthographic, Projection::Perspective);
        // From +X, 30 degrees up: every ray runs to -x and -z, and along y only rounding's way.
        let side = CameraSpec {
            azimuth_deg: 0.0,
            elevation_deg: 30.0,
            ..CameraSpec::default()
        };
        let side_p = CameraSpec {
            projection: persp,
            ..side
        };
        let iso = view("iso", ortho);
        let f = params(iso).cam_forward;
        let signs = [0, 1, 2].map(|c| if f[c] >= 0.0 { 1 } else { -1 });
        assert_eq!(toward(&params(iso)), signs);
        assert_eq!(toward(&params(view("top", persp))), [0, 0, -1]);
        assert_eq!(toward(&params(side_p))[0], -1);
        assert_eq!(
            toward(&params(side_p))[1],
            0,
            "the view spans both sides of y"
        );
        assert_eq!(toward(&params(side_p))[2], -1, "every ray looks down");
        let low = CameraSpec {
            elevation_deg: 5.0,
            fov_deg: 40.0,
            ..side_p
        };
        assert_eq!(toward(&params(low))[2], 0, "the top of the image looks up");
        assert_eq!(toward(&params(side))[0], -1);
        assert_eq!(toward(&params(side))[2], -1);
    }

    /// The transform against the definition (the nearest occupied brick by brute force) on
    /// sparse pseudo-random grids, an empty one and a single occupied corner; the second
    /// grid is longer than the cap along y and z, so their passes stop at the cap.
    #[test]
    fn brick_distances_are_chessboard_distances() {
        for (dims, one_in) in [([13, 9, 7], 97), ([5, 21, 19], 400)] {
            chessboard_distances_by_brute_force(dims, one_in);
        }
        let dims = [13, 9, 7];
        let n = dims[0] * dims[1] * dims[2];
        let mut corner = vec![false; n];
        corner[n - 1] = true;
        // The corner's far end is 12 bricks away along x; 5 bricks from it along x is 5,
        // unless the rays run away from it.
        let d = brick_distances(&corner, dims, [0; 3]);
        assert_eq!(d[0], 12);
        assert_eq!(d[n - 1 - 5], 5);
        // Beyond the cap, the cap.
        let far = MAX_JUMP as usize + 3;
        let mut row = vec![false; far + 1];
        row[far] = true;
        let d = brick_distances(&row, [far + 1, 1, 1], [0; 3]);
        assert_eq!((d[0], d[3], d[4]), (MAX_JUMP, MAX_JUMP, MAX_JUMP - 1));
        assert_eq!(brick_distances(&corner, dims, [1, 1, 1])[n - 1 - 5], 5);
        assert_eq!(
            brick_distances(&corner, dims, [-1, 1, 1])[n - 1 - 5],
            MAX_JUMP
        );
    }

    /// `brick_distances` on a `dims` grid with about 3 bricks in `one_in` occupied, none,
    /// and the last corner alone, equal the nearest occupied brick ahead found by brute force.
    fn chessboard_distances_by_brute_force(dims: [usize; 3], one_in: u32) {
        let n = dims[0] * dims[1] * dims[2];
        let coords = |c: usize| {
            [
                (c % dims[0]) as i64,
                ((c / dims[0]) % dims[1]) as i64,
                (c / (dims[0] * dims[1])) as i64,
            ]
        };
        // The nearest occupied brick ahead (toward) by brute force.
        let brute = |occ: &[bool], c: usize, toward: [i8; 3]| {
            let a = coords(c);
            (0..n)
                .filter(|&o| occ[o])
                .filter(|&o| {
                    let b = coords(o);
                    (0..3).all(|k| (b[k] - a[k]) * i64::from(toward[k]) >= 0)
                })
                .map(|o| {
                    let b = coords(o);
                    (0..3).map(|k| (a[k] - b[k]).abs()).max().unwrap_or(0)
                })
                .min()
                .map_or(MAX_JUMP, |d| d.min(MAX_JUMP as i64) as u8)
        };
        let sparse: Vec<bool> = (0..n as u32)
            .map(|c| c.wrapping_mul(2_654_435_761) % one_in < 3)
            .collect();
        let mut corner = vec![false; n];
        corner[n - 1] = true;
        let octants = [[0, 0, 0], [1, 1, -1], [-1, 1, 1], [1, -1, 0], [0, 0, -1]];
        for occ in [sparse, vec![false; n], corner] {
            for toward in octants {
                let d = brick_distances(&occ, dims, toward);
                assert_eq!(d.len(), n);
                for (c, &got) in d.iter().enumerate() {
                    assert_eq!(
                        got,
                        brute(&occ, c, toward),
                        "{dims:?}: brick {:?} toward {toward:?}",
                        coords(c)
                    );
                }
            }
        }
    }
}
