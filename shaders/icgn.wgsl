// IC-GN subset matching, one workgroup per control point: the GPU path of a correlation's
// propagation waves. It does what the CPU reference (stereo/src/correlate/subset.rs) does:
// the reference subset's sums in one pass, then Gauss-Newton steps on the ZNSSD criterion
// with an affine shape function, each one pass over the warped subset sampled from the right
// image's cubic B-spline coefficients, until an update moves the corners less than the
// convergence distance. Grey levels enter less the centre pixel's (f) or the centre
// sample's (g), so f32 sums of a bright bed do not cancel. The shape parameters are solved
// scaled by the subset's half side (ux h, uy h, ...), which keeps the 6 x 6 system well
// conditioned in f32.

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

const WG: u32 = 64u;
// Reference sums: f, f^2, 21 Hessian entries, 6 sd, 6 sd f.
const NREF: u32 = 35u;
// Step sums: g, g^2, f g, 6 sd g.
const NSTEP: u32 = 9u;

@group(0) @binding(0) var<storage, read> prm: Params;
@group(0) @binding(1) var<storage, read> img_f: array<f32>;
@group(0) @binding(2) var<storage, read> img_gx: array<f32>;
@group(0) @binding(3) var<storage, read> img_gy: array<f32>;
@group(0) @binding(4) var<storage, read> coef: array<f32>;
// Per task: x, y, then the start's u, ux, uy, v, vx, vy.
@group(0) @binding(5) var<storage, read> tasks: array<f32>;
// Per task: the shape parameters, ZNCC, sigma (-1: failed).
@group(0) @binding(6) var<storage, read_write> results: array<f32>;

var<workgroup> red: array<array<f32, NREF>, WG>;
var<workgroup> warp: array<f32, 6>;
var<workgroup> hinv: array<f32, 36>;
var<workgroup> sd_sum: array<f32, 6>;
var<workgroup> sd_f: array<f32, 6>;
// 0 running, 1 converged, 2 failed.
var<workgroup> state: u32;
var<workgroup> outside: atomic<u32>;
var<workgroup> ref_mean: f32;
var<workgroup> ref_norm: f32;
var<workgroup> sse_final: f32;

// Tree sum of the first n columns of `red` over the workgroup, into red[0].
fn reduce(lid: u32, n: u32) {
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        workgroupBarrier();
        if (lid < stride) {
            for (var k = 0u; k < n; k++) {
                red[lid][k] += red[lid + stride][k];
            }
        }
    }
    workgroupBarrier();
}

// Coefficient (x, y), mirrored at the border as the prefilter assumes.
fn coef_at(x: i32, y: i32) -> f32 {
    let w = i32(prm.width);
    let h = i32(prm.height);
    var xi = x;
    var yi = y;
    if (xi < 0) { xi = -xi; } else if (xi >= w) { xi = 2 * (w - 1) - xi; }
    if (yi < 0) { yi = -yi; } else if (yi >= h) { yi = 2 * (h - 1) - yi; }
    xi = clamp(xi, 0, w - 1);
    yi = clamp(yi, 0, h - 1);
    return coef[u32(yi) * prm.width + u32(xi)];
}

fn weights(t: f32) -> vec4<f32> {
    let u = 1.0 - t;
    let t2 = t * t;
    let t3 = t2 * t;
    return vec4<f32>(
        u * u * u / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    );
}

// The right image at (x, y); the caller has checked it is inside.
fn sample(x: f32, y: f32) -> f32 {
    let fx = floor(x);
    let fy = floor(y);
    let wx = weights(x - fx);
    let wy = weights(y - fy);
    let ix = i32(fx) - 1;
    let iy = i32(fy) - 1;
    var acc = 0.0;
    if (ix >= 0 && iy >= 0 && ix + 3 < i32(prm.width) && iy + 3 < i32(prm.height)) {
        // The block is inside: no mirroring.
        var at = u32(iy) * prm.width + u32(ix);
        for (var j = 0; j < 4; j++) {
            let row = vec4<f32>(coef[at], coef[at + 1u], coef[at + 2u], coef[at + 3u]);
            acc += wy[j] * dot(wx, row);
            at += prm.width;
        }
        return acc;
    }
    for (var j = 0; j < 4; j++) {
        let row = vec4<f32>(
            coef_at(ix, iy + j),
            coef_at(ix + 1, iy + j),
            coef_at(ix + 2, iy + j),
            coef_at(ix + 3, iy + j),
        );
        acc += wy[j] * dot(wx, row);
    }
    return acc;
}

fn inside(x: f32, y: f32) -> bool {
    return x >= 0.0 && y >= 0.0 && x <= f32(prm.width - 1u) && y <= f32(prm.height - 1u);
}

// Index of entry (a, b), a <= b, of a packed symmetric 6 x 6 matrix.
fn packed(a: u32, b: u32) -> u32 {
    return a * 6u - a * (a + 1u) / 2u + b;
}

// Gauss-Jordan inverse of the packed Hessian in red[0][2..23] into hinv; false if singular.
fn invert() -> bool {
    var m: array<f32, 36>;
    var inv: array<f32, 36>;
    for (var a = 0u; a < 6u; a++) {
        for (var b = 0u; b < 6u; b++) {
            m[a * 6u + b] = red[0][2u + packed(min(a, b), max(a, b))];
            inv[a * 6u + b] = select(0.0, 1.0, a == b);
        }
    }
    for (var c = 0u; c < 6u; c++) {
        var piv = c;
        for (var r = c + 1u; r < 6u; r++) {
            if (abs(m[r * 6u + c]) > abs(m[piv * 6u + c])) { piv = r; }
        }
        if (!(abs(m[piv * 6u + c]) > 0.0)) { return false; }
        for (var k = 0u; k < 6u; k++) {
            let t = m[c * 6u + k];
            m[c * 6u + k] = m[piv * 6u + k];
            m[piv * 6u + k] = t;
            let s = inv[c * 6u + k];
            inv[c * 6u + k] = inv[piv * 6u + k];
            inv[piv * 6u + k] = s;
        }
        let d = m[c * 6u + c];
        for (var k = 0u; k < 6u; k++) {
            m[c * 6u + k] /= d;
            inv[c * 6u + k] /= d;
        }
        for (var r = 0u; r < 6u; r++) {
            if (r != c) {
                let f = m[r * 6u + c];
                for (var k = 0u; k < 6u; k++) {
                    m[r * 6u + k] -= f * m[c * 6u + k];
                    inv[r * 6u + k] -= f * inv[c * 6u + k];
                }
            }
        }
    }
    for (var k = 0u; k < 36u; k++) { hinv[k] = inv[k]; }
    return true;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let task = wid.y * prm.groups_x + wid.x;
    if (task >= prm.count) {
        return;
    }
    let half = i32(prm.half);
    let side = 2u * prm.half + 1u;
    let n_px = side * side;
    let h = max(f32(prm.half), 1.0);
    let x0 = u32(tasks[task * 8u]);
    let y0 = u32(tasks[task * 8u + 1u]);
    let centre = y0 * prm.width + x0;
    let shift_f = img_f[centre];

    // The reference subset's sums.
    var s: array<f32, NREF>;
    for (var k = 0u; k < NREF; k++) { s[k] = 0.0; }
    for (var k = lid; k < n_px; k += WG) {
        let dx = i32(k % side) - half;
        let dy = i32(k / side) - half;
        let at = u32(i32(centre) + dy * i32(prm.width) + dx);
        let f = img_f[at] - shift_f;
        let gx = img_gx[at];
        let gy = img_gy[at];
        let xi = f32(dx) / h;
        let eta = f32(dy) / h;
        let sd = array<f32, 6>(gx, gx * xi, gx * eta, gy, gy * xi, gy * eta);
        s[0] += f;
        s[1] += f * f;
        // Unrolled (constant indices keep the sums in registers): row a of the packed
        // upper triangle starts at packed(a, a).
        s[2] += sd[0] * sd[0]; s[3] += sd[0] * sd[1]; s[4] += sd[0] * sd[2];
        s[5] += sd[0] * sd[3]; s[6] += sd[0] * sd[4]; s[7] += sd[0] * sd[5];
        s[8] += sd[1] * sd[1]; s[9] += sd[1] * sd[2]; s[10] += sd[1] * sd[3];
        s[11] += sd[1] * sd[4]; s[12] += sd[1] * sd[5];
        s[13] += sd[2] * sd[2]; s[14] += sd[2] * sd[3]; s[15] += sd[2] * sd[4];
        s[16] += sd[2] * sd[5];
        s[17] += sd[3] * sd[3]; s[18] += sd[3] * sd[4]; s[19] += sd[3] * sd[5];
        s[20] += sd[4] * sd[4]; s[21] += sd[4] * sd[5];
        s[22] += sd[5] * sd[5];
        s[23] += sd[0]; s[24] += sd[1]; s[25] += sd[2];
        s[26] += sd[3]; s[27] += sd[4]; s[28] += sd[5];
        s[29] += sd[0] * f; s[30] += sd[1] * f; s[31] += sd[2] * f;
        s[32] += sd[3] * f; s[33] += sd[4] * f; s[34] += sd[5] * f;
    }
    for (var k = 0u; k < NREF; k++) { red[lid][k] = s[k]; }
    reduce(lid, NREF);
    if (lid == 0u) {
        let n = f32(n_px);
        let mean = red[0][0] / n;
        let norm = sqrt(max(red[0][1] - n * mean * mean, 0.0));
        ref_mean = mean;
        ref_norm = norm;
        for (var a = 0u; a < 6u; a++) {
            sd_sum[a] = red[0][23u + a];
            sd_f[a] = red[0][29u + a];
        }
        state = 0u;
        if (norm / sqrt(n) < prm.min_std || !invert()) {
            state = 2u;
        }
        for (var a = 0u; a < 6u; a++) { warp[a] = 0.0; }
        // (1 + ux, uy, u, vx, 1 + vy, v)
        warp[0] = 1.0 + tasks[task * 8u + 3u];
        warp[1] = tasks[task * 8u + 4u];
        warp[2] = tasks[task * 8u + 2u];
        warp[3] = tasks[task * 8u + 6u];
        warp[4] = 1.0 + tasks[task * 8u + 7u];
        warp[5] = tasks[task * 8u + 5u];
        atomicStore(&outside, 0u);
    }
    var st = workgroupUniformLoad(&state);

    for (var it = 0u; it < prm.max_iterations && st == 0u; it++) {
        let w = array<f32, 6>(warp[0], warp[1], warp[2], warp[3], warp[4], warp[5]);
        let cx = f32(x0) + w[2];
        let cy = f32(y0) + w[5];
        var shift_g = 0.0;
        if (inside(cx, cy)) { shift_g = sample(cx, cy); }
        var t: array<f32, NSTEP>;
        for (var k = 0u; k < NSTEP; k++) { t[k] = 0.0; }
        for (var k = lid; k < n_px; k += WG) {
            let dx = f32(i32(k % side) - half);
            let dy = f32(i32(k / side) - half);
            let x = f32(x0) + w[0] * dx + w[1] * dy + w[2];
            let y = f32(y0) + w[3] * dx + w[4] * dy + w[5];
            if (!inside(x, y)) {
                atomicStore(&outside, 1u);
                continue;
            }
            let g = sample(x, y) - shift_g;
            let at = u32(i32(centre) + i32(dy) * i32(prm.width) + i32(dx));
            let f = img_f[at] - shift_f;
            let gx = img_gx[at];
            let gy = img_gy[at];
            let xi = dx / h;
            let eta = dy / h;
            t[0] += g;
            t[1] += g * g;
            t[2] += f * g;
            t[3] += gx * g;
            t[4] += gx * xi * g;
            t[5] += gx * eta * g;
            t[6] += gy * g;
            t[7] += gy * xi * g;
            t[8] += gy * eta * g;
        }
        for (var k = 0u; k < NSTEP; k++) { red[lid][k] = t[k]; }
        reduce(lid, NSTEP);
        if (lid == 0u) {
            let n = f32(n_px);
            let mg = red[0][0] / n;
            let ng = sqrt(red[0][1] - n * mg * mg);
            if (atomicLoad(&outside) != 0u || !(ng > 0.0)) {
                state = 2u;
            } else {
                let mf = ref_mean;
                let scale = ref_norm / ng;
                var b: array<f32, 6>;
                for (var a = 0u; a < 6u; a++) {
                    b[a] = (sd_f[a] - mf * sd_sum[a]) - scale * (red[0][3u + a] - mg * sd_sum[a]);
                }
                let fg = red[0][2] - mf * red[0][0];
                let sse = max(2.0 * (ref_norm * ref_norm - scale * fg), 0.0);
                var dq: array<f32, 6>;
                var bdq = 0.0;
                for (var a = 0u; a < 6u; a++) {
                    var v = 0.0;
                    for (var c = 0u; c < 6u; c++) { v -= hinv[a * 6u + c] * b[c]; }
                    dq[a] = v;
                    bdq += b[a] * v;
                }
                // Unscaled update (u, ux, uy, v, vx, vy).
                let du = dq[0];
                let dux = dq[1] / h;
                let duy = dq[2] / h;
                let dv = dq[3];
                let dvx = dq[4] / h;
                let dvy = dq[5] / h;
                // w <- w * inverse(warp(dp)).
                let a11 = 1.0 + dux;
                let a12 = duy;
                let a21 = dvx;
                let a22 = 1.0 + dvy;
                let det = a11 * a22 - a12 * a21;
                let i11 = a22 / det;
                let i12 = -a12 / det;
                let i21 = -a21 / det;
                let i22 = a11 / det;
                let i13 = -(i11 * du + i12 * dv);
                let i23 = -(i21 * du + i22 * dv);
                warp[0] = w[0] * i11 + w[1] * i21;
                warp[1] = w[0] * i12 + w[1] * i22;
                warp[2] = w[0] * i13 + w[1] * i23 + w[2];
                warp[3] = w[3] * i11 + w[4] * i21;
                warp[4] = w[3] * i12 + w[4] * i22;
                warp[5] = w[3] * i13 + w[4] * i23 + w[5];
                let hh = f32(max(prm.half, 1u));
                let ex = (abs(dux) + abs(duy)) * hh;
                let ey = (abs(dvx) + abs(dvy)) * hh;
                let moved = sqrt(du * du + dv * dv + ex * ex + ey * ey);
                if (!(moved < 3.0e38) || !(abs(det) > 0.0)) {
                    state = 2u;
                } else if (moved < prm.convergence_px) {
                    sse_final = max(sse + bdq, 0.0);
                    state = 1u;
                }
            }
        }
        st = workgroupUniformLoad(&state);
    }

    if (lid == 0u) {
        let o = task * 8u;
        if (st == 1u) {
            results[o] = warp[2];
            results[o + 1u] = warp[0] - 1.0;
            results[o + 2u] = warp[1];
            results[o + 3u] = warp[5];
            results[o + 4u] = warp[3];
            results[o + 5u] = warp[4] - 1.0;
            let sse = sse_final;
            results[o + 6u] = 1.0 - sse / (2.0 * ref_norm * ref_norm);
            let dof = max(f32(n_px) - 6.0, 1.0);
            let v = sse / dof;
            let a = hinv[0] * v;
            let bb = hinv[3] * v;
            let d = hinv[21] * v;
            let lmax = (a + d) / 2.0 + sqrt(((a - d) / 2.0) * ((a - d) / 2.0) + bb * bb);
            results[o + 7u] = sqrt(max(lmax, 0.0));
        } else {
            for (var k = 0u; k < 7u; k++) { results[o + k] = 0.0; }
            results[o + 7u] = -1.0;
        }
    }
}
