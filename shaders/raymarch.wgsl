// Front-to-back emission-absorption ray marching through a quantised build volume, with
// empty-space skipping on a grid of occupied bricks (3-D DDA) or over a BVH of occupied
// boxes. Mirrors engine/src/render/cpu.rs line by line; change both together. One
// difference: the samples in a row that read one voxel are composited here in one step (a
// run, see `run`), there one by one; the sums are the same up to rounding. A GPU lane
// waits on its slowest neighbour, so fewer steps pay; a CPU core overlaps independent
// samples, and the run's end, which the next step waits on, costs it more than it saves.

// Pipeline constants, set from the frame's flags (engine/src/render/gpu.rs). Software adapters run
// both sides of a branch under a lane mask, so features a frame does not use are compiled
// out rather than branched around.
override MODE: u32 = 0u;        // 0 composite, 1 MIP, 2 MinIP
override SKIP: u32 = 0u;        // 0 brute force, 1 BVH, 2 brick grid, 3 given spans
override GEOMETRY: bool = false;
override CLIP: bool = false;
override JITTER: bool = false;
override PAGED: bool = false;
override WORD_SHIFT: u32 = 12u;
// Pixels as RGBA8 words (frames), else as four f32 words (the tests' exact colours).
override RGBA8: bool = false;

// Keep in sync with RayParams in engine/src/render/scene.rs.
struct Params {
    cam_origin: vec4<f32>,
    cam_right: vec4<f32>,
    cam_up: vec4<f32>,
    cam_forward: vec4<f32>,
    box_min: vec4<f32>,
    box_max: vec4<f32>,
    voxel: vec4<f32>,
    dims: vec4<u32>,
    image: vec4<u32>,
    clip: vec4<f32>,
    background: vec4<f32>,
    geometry: vec4<f32>,
    misc: vec4<f32>,
    grid: vec4<u32>,
    pages: vec4<u32>,
    page_offset: vec4<u32>,
    dispatch: vec4<u32>,
    rect: vec4<u32>,
}

// Keep in sync with GpuNode / GpuBox in engine/src/render/scene.rs.
struct Node {
    min: vec3<f32>,
    count: u32,
    max: vec3<f32>,
    first: u32,
}

struct Box3 {
    min: vec3<f32>,
    pad0: u32,
    max: vec3<f32>,
    pad1: u32,
}

const STACK: u32 = 64u;
const BRICK: vec3<u32> = vec3<u32>(2u, 2u, 4u);
const MAX_SAMPLES: u32 = 1048576u;
const LUT_LEN: u32 = 1024u;
const INTERVALS: u32 = 8u;
const PAGE_Z: u32 = 16u;
const NO_PAGE: u32 = 0xffffffffu;

// A storage buffer, not a uniform one: see STORAGE_BUFFERS in engine/src/render/gpu.rs.
@group(0) @binding(0) var<storage, read> params: Params;
// The parameters copied once per invocation: reads of a storage buffer inside the march
// loops are bounds-checked loads on a software adapter, a private copy is registers.
var<private> p: Params;
// What the march reads at every step is in textures, word arrays as rows of 2^WORD_SHIFT
// texels (see WordTexture in engine/src/render/gpu.rs): a software adapter fetches texels
// for all lanes at once, and loads storage buffers lane by lane. Storage textures, which
// it loads inline, where it fetches a sampled texel in a call.
@group(0) @binding(1) var values: texture_storage_2d<r32uint, read>;
@group(0) @binding(2) var geometry: texture_storage_2d<r32uint, read>;
@group(0) @binding(3) var lut: texture_1d<f32>;
@group(0) @binding(4) var<storage, read> nodes: array<Node>;
@group(0) @binding(5) var<storage, read> boxes: array<Box3>;
@group(0) @binding(6) var<storage, read_write> out_px: array<u32>;
@group(0) @binding(7) var cells: texture_storage_2d<r32uint, read>;
@group(0) @binding(8) var page_table: texture_storage_2d<r32uint, read>;

// Word i of a word texture.
fn word(t: texture_storage_2d<r32uint, read>, i: u32) -> u32 {
    let row = 1u << WORD_SHIFT;
    return textureLoad(t, vec2<u32>(i & (row - 1u), i >> WORD_SHIFT)).x;
}

fn pcg(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

fn jitter(px: u32, py: u32) -> f32 {
    return f32(pcg(px + pcg(py)) >> 8u) / 16777216.0;
}

struct Ray {
    o: vec3<f32>,
    d: vec3<f32>,
    inv: vec3<f32>,
    // Origin and direction in voxel units from the box corner: a sample's voxel is
    // floor(ov + dv * t), with no division per sample.
    ov: vec3<f32>,
    dv: vec3<f32>,
    // Sample spacing (mm): the step fraction of a voxel along the axis the ray crosses
    // fastest, so no axis advances more than that fraction of a voxel per sample.
    step: f32,
    inv_step: f32,
}

fn safe_inv(d: f32) -> f32 {
    var s = d;
    if (abs(d) < 1e-9) {
        if (d < 0.0) { s = -1e-9; } else { s = 1e-9; }
    }
    return 1.0 / s;
}

fn slab(r: Ray, bmin: vec3<f32>, bmax: vec3<f32>) -> vec2<f32> {
    let ta = (bmin - r.o) * r.inv;
    let tb = (bmax - r.o) * r.inv;
    let lo = min(ta, tb);
    let hi = max(ta, tb);
    return vec2<f32>(max(max(lo.x, lo.y), lo.z), min(min(hi.x, hi.y), hi.z));
}

fn camera_ray(px: u32, py: u32) -> Ray {
    let u = (f32(px) + 0.5) / f32(p.image.x) * 2.0 - 1.0;
    let v = 1.0 - (f32(py) + 0.5) / f32(p.image.y) * 2.0;
    let r = p.cam_right;
    let up = p.cam_up;
    var ray: Ray;
    if (p.cam_origin.w > 0.5) {
        let d = p.cam_forward.xyz + r.xyz * (u * r.w) + up.xyz * (v * up.w);
        ray.o = p.cam_origin.xyz;
        ray.d = d / sqrt(dot(d, d));
    } else {
        ray.o = p.cam_origin.xyz + r.xyz * (u * r.w) + up.xyz * (v * up.w);
        ray.d = p.cam_forward.xyz;
    }
    ray.inv = vec3<f32>(safe_inv(ray.d.x), safe_inv(ray.d.y), safe_inv(ray.d.z));
    ray.ov = (ray.o - p.box_min.xyz) / p.voxel.xyz;
    ray.dv = ray.d / p.voxel.xyz;
    let a = abs(ray.dv);
    ray.step = p.voxel.w / max(max(a.x, a.y), a.z);
    ray.inv_step = 1.0 / ray.step;
    return ray;
}

// One traversal of the BVH: the earliest INTERVALS occupied intervals after t, sorted by
// entry (clamped to t), in `list`; returns their count, plus INTERVALS + 1 when more lie
// beyond them (collect again from the last exit). Boxes are disjoint, so the intervals in
// order cover exactly the occupied space, front to back.
fn collect(r: Ray, t: f32, list: ptr<function, array<vec2<f32>, 8>>) -> u32 {
    var n = 0u;
    var overflow = false;
    var stack: array<u32, 64>;
    var sp = 1u;
    stack[0] = 0u;
    while (sp > 0u) {
        sp = sp - 1u;
        let node = nodes[stack[sp]];
        let ab = slab(r, node.min, node.max);
        if (ab.y <= t || ab.x > ab.y) {
            continue;
        }
        if (n == INTERVALS && max(ab.x, t) >= (*list)[INTERVALS - 1u].x) {
            overflow = true;
            continue;
        }
        if (node.count > 0u) {
            for (var k = node.first; k < node.first + node.count; k = k + 1u) {
                let bx = boxes[k];
                let pab = slab(r, bx.min, bx.max);
                let pa = max(pab.x, t);
                if (pab.y <= t || pa > pab.y) {
                    continue;
                }
                if (n == INTERVALS) {
                    overflow = true;
                    if (pa >= (*list)[INTERVALS - 1u].x) {
                        continue;
                    }
                    n = n - 1u;
                }
                var i = n;
                while (i > 0u && (*list)[i - 1u].x > pa) {
                    (*list)[i] = (*list)[i - 1u];
                    i = i - 1u;
                }
                (*list)[i] = vec2<f32>(pa, pab.y);
                n = n + 1u;
            }
        } else if (sp + 2u <= STACK) {
            stack[sp] = node.first;
            stack[sp + 1u] = node.first + 1u;
            sp = sp + 2u;
        }
    }
    if (overflow) {
        return n + INTERVALS + 1u;
    }
    return n;
}

// The brick distance of `cells` at brick c (0: occupied; see Scene::cells).
fn jump(c: vec3<u32>) -> u32 {
    let i = (c.z * p.grid.y + c.y) * p.grid.x + c.x;
    return (word(cells, i >> 2u) >> ((i & 3u) * 8u)) & 0xffu;
}

fn lut_index(q: u32) -> u32 {
    return ((q - 1u) * (LUT_LEN - 1u) + 32767u) / 65534u;
}

fn value_at(idx: u32) -> u32 {
    return (word(values, idx >> 1u) >> ((idx & 1u) * 16u)) & 0xffffu;
}

fn geometry_at(idx: u32) -> u32 {
    return (word(geometry, idx >> 2u) >> ((idx & 3u) * 8u)) & 0xffu;
}

// Where voxel ijk lies in the packed words; NO_PAGE in a page with no data (see
// PageTable in engine/src/render/volume.rs).
fn locate(ijk: vec3<u32>) -> u32 {
    if (!PAGED) {
        return (ijk.z * p.dims.y + ijk.y) * p.dims.x + ijk.x;
    }
    // Sides are powers of two (pages.w = log2 side): shifts and masks, no divisions.
    let g = ijk.xy + p.page_offset.xy;
    let pg = g >> vec2<u32>(p.pages.w);
    let e = word(page_table, ((ijk.z >> 4u) * p.pages.z + pg.y) * p.pages.y + pg.x);
    if (e == NO_PAGE) {
        return NO_PAGE;
    }
    let d = e >> 28u;
    let first = (e & 0x0fffffffu) * 16u;
    let s = p.pages.x >> d;
    let l = (g & vec2<u32>(p.pages.x - 1u)) >> vec2<u32>(d);
    return first + ((ijk.z & (PAGE_Z - 1u)) * s + l.y) * s + l.x;
}

struct Acc {
    rgb: vec3<f32>,
    t: f32,
    best: u32,
    found: bool,
    // The voxel the last sample read (packed index), its value, LUT entry and geometry.
    seen: u32,
    q: u32,
    e: vec4<f32>,
    g: bool,
}

// The voxel a sample at t reads (clamped into the volume).
fn voxel(r: Ray, t: f32) -> vec3<u32> {
    // Converting a non-negative value truncates, which is its floor. Through i32, which
    // saturates below u32's range and above the volume's: one instruction on x86, where a
    // conversion to u32 takes six.
    let hi = vec3<u32>(p.dims.x - 1u, p.dims.y - 1u, p.dims.z - 1u);
    return min(vec3<u32>(vec3<i32>(max(r.ov + r.dv * t, vec3<f32>(0.0)))), hi);
}

// How many samples from sample k on read voxel ijk: the grid points before the ray leaves
// the voxel or reaches t_end, at least 1 (always 1 under a clip plane, which may cut
// through the voxel). t0 is where sample 0 lies, idv the ray's mm per voxel on each axis.
fn run(r: Ray, ijk: vec3<u32>, k: f32, t0: f32, t_end: f32, idv: vec3<f32>) -> f32 {
    if (CLIP) {
        return 1.0;
    }
    let face = vec3<f32>(ijk) + select(vec3<f32>(0.0), vec3<f32>(1.0), r.dv >= vec3<f32>(0.0));
    let te = (face - r.ov) * idv;
    let t_out = min(min(min(te.x, te.y), te.z), t_end);
    return max(ceil((t_out - t0) * r.inv_step), k + 1.0) - k;
}

// n samples from t on, all in voxel ijk, composited at once (the same colour and
// extinction: one exp of n steps' optical depth).
fn sample(r: Ray, t: f32, ijk: vec3<u32>, n: f32, acc: ptr<function, Acc>) {
    if (CLIP && dot(p.clip.xyz, r.o + r.d * t) > p.clip.w) {
        return;
    }
    let idx = locate(ijk);
    if (idx == NO_PAGE) {
        return;
    }
    // A sample that reads the voxel of the sample before it (about every other one)
    // reuses its value, LUT entry and geometry: on lavapipe the enhanced preset marches 5 %
    // faster so, the raw one 2 % slower.
    if (idx != (*acc).seen) {
        (*acc).seen = idx;
        (*acc).q = value_at(idx);
        (*acc).e = vec4<f32>(0.0);
        if ((*acc).q != 0u) {
            (*acc).e = textureLoad(lut, lut_index((*acc).q), 0);
        }
        if (GEOMETRY) {
            (*acc).g = geometry_at(idx) != 0u;
        }
    }
    let q = (*acc).q;
    let sigma_v = (*acc).e.w;
    let col_v = (*acc).e.xyz;
    if (MODE != 0u) {
        if (sigma_v > 0.0) {
            var better = q < (*acc).best;
            if (MODE == 1u) { better = q > (*acc).best; }
            if (!(*acc).found || better) {
                (*acc).best = q;
                (*acc).found = true;
            }
        }
        return;
    }
    var sigma_g = 0.0;
    if (GEOMETRY && (*acc).g) {
        sigma_g = p.geometry.w;
    }
    let sigma = sigma_v + sigma_g;
    if (sigma > 0.0) {
        let alpha = 1.0 - exp(-sigma * n * r.step);
        var col = col_v;
        if (sigma_g != 0.0) {
            col = (col_v * sigma_v + p.geometry.xyz * sigma_g) / sigma;
        }
        (*acc).rgb = (*acc).rgb + (*acc).t * alpha * col;
        (*acc).t = (*acc).t * (1.0 - alpha);
    }
}

fn shade(px: u32, py: u32) -> vec3<f32> {
    let bg = p.background.xyz;
    let r = camera_ray(px, py);
    let te = slab(r, p.box_min.xyz, p.box_max.xyz);
    let t_enter = max(te.x, 0.0);
    let t_exit = te.y;
    if (t_enter >= t_exit) {
        return bg;
    }
    let step = r.step;
    var jit = 0.5;
    if (JITTER) {
        jit = jitter(px, py);
    }
    var acc: Acc;
    acc.rgb = vec3<f32>(0.0);
    acc.t = 1.0;
    acc.best = 0u;
    acc.found = false;
    acc.seen = NO_PAGE;
    let stop = p.misc.x;
    let composite = MODE == 0u;
    var taken = 0u;
    // The ray's mm per voxel along each axis, and where sample 0 lies.
    let idv = p.voxel.xyz * r.inv;
    let t0 = t_enter + jit * step;
    if (SKIP == 2u) {
        // Samples stay on the brute-force grid t_enter + (k + jit) * step. One whose voxel
        // lies in a clear brick at distance d from the nearest occupied one is skipped along
        // with the rest of the ray's path through the clear cube of bricks within d - 1 of
        // it (which, up to rounding at its faces, reads only clear voxels).
        var k = 0.0;
        var steps = 0u;
        loop {
            let tk = t_enter + (k + jit) * step;
            if (tk >= t_exit || steps >= MAX_SAMPLES) { break; }
            steps = steps + 1u;
            let ijk = voxel(r, tk);
            let b = ijk / BRICK;
            let d = jump(b);
            // Either way the ray steps to where it leaves a box: the voxel (a run) or the
            // clear cube of bricks (a jump).
            let occupied = d == 0u;
            let dd = vec3<u32>(d);
            let lo = select((b + 1u - min(dd, b + 1u)) * BRICK, ijk, occupied);
            let hi = select((b + dd) * BRICK, ijk + 1u, occupied);
            // Through i32, one instruction a lane where u32 takes five (see `voxel`).
            let far = vec3<f32>(vec3<i32>(select(lo, hi, r.dv >= vec3<f32>(0.0))));
            let te = (far - r.ov) * idv;
            let t_out = min(min(min(te.x, te.y), te.z), t_exit);
            var next = max(k + 1.0, ceil((t_out - t0) * r.inv_step));
            if (occupied) {
                if (CLIP) { next = k + 1.0; }
                sample(r, tk, ijk, next - k, &acc);
                if (composite && acc.t < stop) { break; }
            }
            k = next;
        }
    } else if (SKIP == 3u) {
        // The benchmark's measured floor: the samples of the ray's spans, given in `cells`
        // (see spans_scene in engine/src/render/cpu.rs), and no others.
        let n_px = p.rect.z * p.rect.w;
        let pixel = (py - p.rect.y) * p.rect.z + (px - p.rect.x);
        var done = false;
        for (var s = word(cells, pixel); s < word(cells, pixel + 1u); s = s + 1u) {
            var k = f32(word(cells, n_px + 1u + 2u * s));
            let kb = f32(word(cells, n_px + 2u + 2u * s));
            loop {
                if (k >= kb) { break; }
                let tk = t_enter + (k + jit) * step;
                let ijk = voxel(r, tk);
                let n = min(run(r, ijk, k, t0, t_exit, idv), kb - k);
                sample(r, tk, ijk, n, &acc);
                k = k + n;
                if (composite && acc.t < stop) { done = true; break; }
            }
            if (done) { break; }
        }
    } else if (SKIP == 1u) {
        if (p.image.w > 0u) {
            var t = t_enter;
            var k_next = 0.0;
            var list: array<vec2<f32>, 8>;
            var done = false;
            loop {
                let got = collect(r, t, &list);
                let more = got > INTERVALS;
                var n = got;
                if (more) { n = got - INTERVALS - 1u; }
                for (var s = 0u; s < n; s = s + 1u) {
                    let a = list[s].x;
                    let b = min(list[s].y, t_exit);
                    if (a >= t_exit) { done = true; break; }
                    var k = max(k_next, floor((a - t_enter) / step - jit));
                    loop {
                        let tk = t_enter + (k + jit) * step;
                        if (tk >= b || taken >= MAX_SAMPLES) { break; }
                        var n = 1.0;
                        if (tk >= t_enter) {
                            let ijk = voxel(r, tk);
                            n = run(r, ijk, k, t0, b, idv);
                            sample(r, tk, ijk, n, &acc);
                            taken = taken + 1u;
                        }
                        k = k + n;
                        if (composite && acc.t < stop) { break; }
                    }
                    k_next = k;
                    t = b;
                    if ((composite && acc.t < stop) || b >= t_exit) { done = true; break; }
                }
                if (done || !more) { break; }
            }
        }
    } else {
        var k = 0.0;
        loop {
            let tk = t_enter + (k + jit) * step;
            if (tk >= t_exit || taken >= MAX_SAMPLES) { break; }
            let ijk = voxel(r, tk);
            let n = run(r, ijk, k, t0, t_exit, idv);
            sample(r, tk, ijk, n, &acc);
            taken = taken + 1u;
            k = k + n;
            if (composite && acc.t < stop) { break; }
        }
    }
    if (composite) {
        return acc.rgb + acc.t * bg;
    }
    if (acc.found) {
        return textureLoad(lut, lut_index(acc.best), 0).xyz;
    }
    return bg;
}

// The dispatch covers rect (x0, y0, width, height), the pixels whose rays can enter the
// box; out_px holds its rows. Workgroup row r marches the rect's row band
// (r * dispatch.x) mod rows, a permutation (dispatch.x is coprime to rows). A software
// adapter gives each thread one contiguous run of workgroups; dealt in order, that run is
// one band of the image, and the thread with the busy band finishes last.
@compute @workgroup_size(8, 8, 1)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
    @builtin(local_invocation_id) local: vec3<u32>,
) {
    p = params;
    let band = (wg.y * p.dispatch.x) % groups.y;
    let x = wg.x * 8u + local.x;
    let y = band * 8u + local.y;
    if (x >= p.rect.z || y >= p.rect.w) {
        return;
    }
    let c = shade(p.rect.x + x, p.rect.y + y);
    let i = y * p.rect.z + x;
    if (RGBA8) {
        out_px[i] = to_u8(c.x) | (to_u8(c.y) << 8u) | (to_u8(c.z) << 16u) | 0xff000000u;
    } else {
        out_px[4u * i] = bitcast<u32>(c.x);
        out_px[4u * i + 1u] = bitcast<u32>(c.y);
        out_px[4u * i + 2u] = bitcast<u32>(c.z);
    }
}

// An 8-bit channel, rounded half away from zero: to_u8 in engine/src/render/mod.rs, whose
// arithmetic it repeats so both backends give the same bytes (lavapipe's pack4x8unorm
// gives others).
fn to_u8(c: f32) -> u32 {
    let x = clamp(c, 0.0, 1.0) * 255.0;
    let whole = floor(x);
    return u32(whole) + select(0u, 1u, x - whole >= 0.5);
}
