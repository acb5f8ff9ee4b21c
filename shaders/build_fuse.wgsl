// Global-map fusion (builder, gather form). One workgroup per 32 x 32 tile job, one invocation
// per column of it. The column is taken as four runs of 8 cells; for each run the invocation
// walks its tile's submap list (sorted by a lower bound of the depth cost), maps each cell
// centre into each submap with a fixed-point affine, and keeps the cheapest known cell:
//   cost = d2 * k_s + (127 - min(|R - 128|, 127)) * wc + age_s   (unknown R == 128 skipped)
// ties go to the lower submap number. A run's walk stops once an entry's lower bound exceeds
// the best cost of each of its 8 cells; exact, because the bounds are true lower bounds
// (tiles.py). The NumPy reference (agent/mapbuilder/builder/reference.py) computes the same
// integers.
//
// `fuse_from_frame` starts from the last frame (an incremental render, docs/builder.md
// "Walking only what changed"): its jobs' cells' words in `result` then hold the R | B << 8
// the last frame drew and, in the high half, where in the job's list of the tile's entries
// the submap that won the cell sits (0xffff: none did). Each cell starts from that winner's
// cost, computed from its entry and the drawn R without reading its grid, and the walk visits
// only the job's entries of submaps that changed; the minimum is the same as over the whole
// list.
//
// Why it is laid out like this (measured on lavapipe, Mesa's CPU Vulkan, where the shader
// runs 8 invocations per SIMD vector and predicates every branch):
// - Every table is a texture read with textureLoad: a storage-buffer load with a different
//   address per invocation is a loop over the lanes, one scalar load per lane and per
//   component (~9 ns each), while a texel fetch is one vector gather of all its components
//   (~5 ns for a whole vec4).
// - Submaps are stored densely (R | B << 8 of every cell of the grid, four cells per
//   rgba16uint texel), so a cell costs one fetch, with no block table in between.
// - A run's 8 cells live in registers (the eight `Cell` variables; an array indexed in a loop
//   is not kept in registers) and their stop test is tighter than one test for all 32.
struct Params {
    wc: u32,
    n_jobs: u32,
    cell_bits: u32,   // the cell texture has 2**cell_bits texels per row
    table_bits: u32,  // the table textures have 2**table_bits texels per row
}

// per submap, 2 texels: (a11, a12, width | height << 16, first unit | R only) and (origin
// col, origin row, age cost, distance scale k_s); the affine is a rotation and scale in 16.16
// fixed point, so a21 = -a12 and a22 = a11
@group(0) @binding(0) var subs: texture_2d<i32>;
// per entry: (submap, lower bound, bu, bv)
@group(0) @binding(1) var entries: texture_2d<i32>;
// per job (tile): (first entry, entry count, first entry of its winners' list (only read by
// `fuse_from_frame`), unused)
@group(0) @binding(2) var<storage, read> jobs: array<vec4<u32>>;
// every submap's grid, row-major from its first unit (a multiple of 4), four 16-bit units per
// rgba16uint texel: R | B << 8 per cell, or for an R-only grid (B all 0: bit 0 of the first
// unit's field set) two cells' R per unit, the even cell in the low byte
@group(0) @binding(3) var cells: texture_2d<u32>;
// per job 32 x 32 cells, one word per cell (word row * 32 + column): R | B << 8 in the low
// half, the number of the submap it came from in the high half (0xffff: none); on input, for
// a job that starts from the last frame, the high half is a position in its winners' list
@group(0) @binding(4) var<storage, read_write> result: array<u32>;
@group(0) @binding(5) var<uniform> params: Params;

const RUN: i32 = 8;
const NONE: u32 = 0xffffffffu;

fn table_at(i: u32) -> vec2<u32> {
    return vec2<u32>(i & ((1u << params.table_bits) - 1u), i >> params.table_bits);
}

// (R, B) of cell j of the grid whose first-unit field is `first` (branch-free: h is 1 for
// an R-only grid, 0 for R | B)
fn cell_rb(first: u32, j: u32) -> vec2<u32> {
    let h = first & 1u;
    let i = (first & ~3u) + (j >> h);
    let t = i >> 2u;
    let q = textureLoad(cells, vec2<u32>(t & ((1u << params.cell_bits) - 1u),
                                         t >> params.cell_bits), 0);
    let c = i & 3u;
    let unit = select(select(q.x, q.y, c == 1u), select(q.z, q.w, c == 3u), c >= 2u);
    return vec2<u32>((unit >> ((j & h) * 8u)) & 0xffu, (unit >> 8u) * (1u - h));
}

// The best candidate of one output cell so far: its cost (NONE while no submap knows it),
// its submap (for ties) and its R | B << 8.
struct Cell {
    cost: u32,
    sub: u32,
    rb: u32,
}

// The depth cost of submap cell (u, v) of occupancy r, for the submap whose second texel is
// `s1` (origin col, origin row, age cost, distance scale).
fn cost_at(u: i32, v: i32, r: u32, s1: vec4<i32>) -> u32 {
    let dc = u - s1.x;
    let dr = v - s1.y;
    return u32(dc * dc + dr * dr) * u32(s1.w) + u32(s1.z)
        + (127u - min(u32(abs(i32(r) - 128)), 127u)) * params.wc;
}

// Offer output cell `cell` the submap cell at fixed-point coordinates (u_fx, v_fx) of submap
// `sub` (texels s0, s1).
fn visit(cell: ptr<function, Cell>, u_fx: i32, v_fx: i32, s0: vec4<i32>, s1: vec4<i32>,
         sub: u32) {
    let u = u_fx >> 16u;
    let v = v_fx >> 16u;
    let w = s0.z & 0xffff;
    if (u < 0 || v < 0 || u >= w || v >= (s0.z >> 16u)) {
        return;
    }
    let rb = cell_rb(u32(s0.w), u32(v * w + u));
    if (rb.x == 128u) {
        return;
    }
    let cost = cost_at(u, v, rb.x, s1);
    if (cost < (*cell).cost || (cost == (*cell).cost && sub < (*cell).sub)) {
        *cell = Cell(cost, sub, rb.x | (rb.y << 8u));
    }
}

// The cell at column `di`, row `row` of the job as the last frame drew it: `word` is its
// R | B << 8 and the position of its winner in the winners' list from `first` (0xffff: none).
fn drawn(word: u32, first: u32, di: i32, row: i32) -> Cell {
    let at = word >> 16u;
    if (at == 0xffffu) {
        return Cell(NONE, NONE, 128u);
    }
    let e = textureLoad(entries, table_at(first + at), 0);
    let sub = u32(e.x);
    let s0 = textureLoad(subs, table_at(2u * sub), 0);
    let s1 = textureLoad(subs, table_at(2u * sub + 1u), 0);
    // as in `visit`: the cell's submap coordinates, then its cost
    let u = (e.z + s0.x * di + s0.y * row) >> 16u;
    let v = (e.w - s0.y * di + s0.x * row) >> 16u;
    return Cell(cost_at(u, v, word & 0xffu, s1), sub, word & 0xffffu);
}

// Two entry points of one body: `fuse` walks whole lists, `fuse_from_frame` starts each cell
// from the last frame. `from_frame` is a constant in each, so the compiler drops the other's
// code (lavapipe runs an `if` whose lanes all skip it at full cost).
@compute @workgroup_size(32, 1)
fn fuse(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    fuse_job(wid.y + wid.z * 65535u, i32(lid.x), false);
}

@compute @workgroup_size(32, 1)
fn fuse_from_frame(@builtin(workgroup_id) wid: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    fuse_job(wid.y + wid.z * 65535u, i32(lid.x), true);
}

fn fuse_job(job: u32, di: i32, from_frame: bool) {
    if (job >= params.n_jobs) {
        return;
    }
    let span = jobs[job];
    let last = span.x + span.y;
    let base = job * 1024u + u32(di);
    for (var c0 = 0; c0 < 32; c0 = c0 + RUN) {
        var q0 = Cell(NONE, NONE, 128u);
        var q1 = q0;
        var q2 = q0;
        var q3 = q0;
        var q4 = q0;
        var q5 = q0;
        var q6 = q0;
        var q7 = q0;
        let at = base + u32(c0) * 32u;
        if (from_frame) {
            q0 = drawn(result[at], span.z, di, c0);
            q1 = drawn(result[at + 32u], span.z, di, c0 + 1);
            q2 = drawn(result[at + 64u], span.z, di, c0 + 2);
            q3 = drawn(result[at + 96u], span.z, di, c0 + 3);
            q4 = drawn(result[at + 128u], span.z, di, c0 + 4);
            q5 = drawn(result[at + 160u], span.z, di, c0 + 5);
            q6 = drawn(result[at + 192u], span.z, di, c0 + 6);
            q7 = drawn(result[at + 224u], span.z, di, c0 + 7);
        }
        // the largest best cost of the run (NONE while a cell is open)
        var worst = max(max(max(q0.cost, q1.cost), max(q2.cost, q3.cost)),
                        max(max(q4.cost, q5.cost), max(q6.cost, q7.cost)));
        // The stop test comes at the end of an iteration, on the next entry: lavapipe runs a
        // loop's body predicated until the end of the iteration in which every lane broke, so
        // a test at the top would cost one more (masked) pass of the eight visits.
        var k = span.x;
        var e = vec4<i32>(0, 0, 0, 0);
        var walk = k < last;
        if (walk) {
            e = textureLoad(entries, table_at(k), 0);
            walk = u32(e.y) <= worst;
        }
        if (walk) {
            loop {
                let sub = u32(e.x);
                let s0 = textureLoad(subs, table_at(2u * sub), 0);
                let s1 = textureLoad(subs, table_at(2u * sub + 1u), 0);
                // submap coordinates of the run's first cell, and the step down the column
                let u_fx = e.z + s0.x * di + s0.y * c0;
                let v_fx = e.w - s0.y * di + s0.x * c0;
                let du = s0.y;
                let dv = s0.x;
                visit(&q0, u_fx, v_fx, s0, s1, sub);
                visit(&q1, u_fx + du, v_fx + dv, s0, s1, sub);
                visit(&q2, u_fx + 2 * du, v_fx + 2 * dv, s0, s1, sub);
                visit(&q3, u_fx + 3 * du, v_fx + 3 * dv, s0, s1, sub);
                visit(&q4, u_fx + 4 * du, v_fx + 4 * dv, s0, s1, sub);
                visit(&q5, u_fx + 5 * du, v_fx + 5 * dv, s0, s1, sub);
                visit(&q6, u_fx + 6 * du, v_fx + 6 * dv, s0, s1, sub);
                visit(&q7, u_fx + 7 * du, v_fx + 7 * dv, s0, s1, sub);
                worst = max(max(max(q0.cost, q1.cost), max(q2.cost, q3.cost)),
                            max(max(q4.cost, q5.cost), max(q6.cost, q7.cost)));
                k = k + 1u;
                if (k >= last) {
                    break;
                }
                e = textureLoad(entries, table_at(k), 0);
                if (u32(e.y) > worst) {
                    break;
                }
            }
        }
        result[at] = q0.rb | (q0.sub << 16u);
        result[at + 32u] = q1.rb | (q1.sub << 16u);
        result[at + 64u] = q2.rb | (q2.sub << 16u);
        result[at + 96u] = q3.rb | (q3.sub << 16u);
        result[at + 128u] = q4.rb | (q4.sub << 16u);
        result[at + 160u] = q5.rb | (q5.sub << 16u);
        result[at + 192u] = q6.rb | (q6.sub << 16u);
        result[at + 224u] = q7.rb | (q7.sub << 16u);
    }
}
