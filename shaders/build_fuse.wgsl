// Global-map fusion (builder, gather form). One workgroup per 32 x 32 tile job, one invocation
// per column of it: each invocation walks its tile's submap list (sorted by a lower bound of
// the depth cost) once for its 32 cells, maps each cell centre into each submap with a
// fixed-point affine, and keeps the cheapest known cell:
//   cost = d2 * k_s + (127 - min(|R - 128|, 127)) * wc + age_s   (unknown R == 128 skipped)
// ties go to the lower submap number. The walk stops once an entry's lower bound exceeds the
// best cost of every cell of the column, and a cell skips an entry whose distance-and-age part
// alone exceeds its best; both are exact because the bounds are true lower bounds (tiles.py).
// The NumPy reference (agent/mapbuilder/builder/reference.py) computes the same integers.
// One walk per column instead of per cell: on a CPU rasteriser (lavapipe) the walk's fixed
// cost dominates, and sharing it cut the kernel's time about 6-fold.
struct Params {
    wc: u32,
    n_jobs: u32,
    split: u32,     // R blocks below this are in rdata, the rest in rdata_hi
    _pad: u32,
}

// per submap, 3 x vec4: (a11, a12, a21, a22) fixed 16.16; (width, height, first block-table
// pair, origin col); (origin row, age cost, distance scale k_s, 0)
@group(0) @binding(0) var<storage, read> subs: array<vec4<i32>>;
// per entry: (submap, lower bound, bu, bv)
@group(0) @binding(1) var<storage, read> entries: array<vec4<i32>>;
// per job (tile): (first entry, entry count)
@group(0) @binding(2) var<storage, read> jobs: array<vec2<u32>>;
// 16 x 16-cell blocks of R and of B (256 bytes each), and per submap its block table of
// (R block, B block) pairs, 0xffffffff for a block not stored (all unknown / all zero)
@group(0) @binding(3) var<storage, read> rdata: array<u32>;
@group(0) @binding(4) var<storage, read> bdata: array<u32>;
@group(0) @binding(7) var<storage, read> blocks: array<vec2<u32>>;
@group(0) @binding(8) var<storage, read> rdata_hi: array<u32>;
// per job 32 x 32 cells: R | B << 8
@group(0) @binding(5) var<storage, read_write> result: array<u32>;
@group(0) @binding(6) var<uniform> params: Params;

// `two`: whether the pool reaches into the second binding. The entry points pass a constant,
// so the compiler drops the test where one binding holds every block (10 % of the kernel's
// time on lavapipe).
fn r_at(blk: u32, inner: u32, two: bool) -> u32 {
    if (!two || blk < params.split) {
        let c = blk * 256u + inner;
        return (rdata[c >> 2u] >> ((c & 3u) * 8u)) & 0xffu;
    }
    let c = (blk - params.split) * 256u + inner;
    return (rdata_hi[c >> 2u] >> ((c & 3u) * 8u)) & 0xffu;
}

const COLUMN: i32 = 32;
const NONE: u32 = 0xffffffffu;
const PENDING: u32 = 8u;

// The cost of a cell at fixed-point submap coordinates (u_fx, v_fx) of entry e's submap, or
// NONE; with its block-table slot << 8 | cell within the block. `bound`: the cost already
// held, so a cell whose distance and age alone exceed it is not looked up.
fn cell_cost(u_fx: i32, v_fx: i32, g: vec4<i32>, t: vec4<i32>, bound: u32, two: bool
             ) -> vec2<u32> {
    let u = u_fx >> 16u;
    let v = v_fx >> 16u;
    if (u < 0 || v < 0 || u >= g.x || v >= g.y) {
        return vec2<u32>(NONE, 0u);
    }
    let dc = u - g.w;
    let dr = v - t.x;
    let base = u32(dc * dc + dr * dr) * u32(t.z) + u32(t.y);
    if (base + u32(t.w) > bound) {
        return vec2<u32>(NONE, 0u);
    }
    let slot = u32(g.z + (v >> 4u) * ((g.x + 15) >> 4u) + (u >> 4u));
    let blk = blocks[slot].x;
    if (blk == NONE) {
        return vec2<u32>(NONE, 0u);
    }
    let inner = u32((v & 15) * 16 + (u & 15));
    let r = r_at(blk, inner, two);
    if (r == 128u) {
        return vec2<u32>(NONE, 0u);
    }
    let unc = 127u - min(u32(abs(i32(r) - 128)), 127u);
    return vec2<u32>(base + unc * params.wc, (slot << 8u) | inner);
}

@compute @workgroup_size(32, 1)
fn fuse(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    fuse_tile(wid, lid, true);
}

// the same where every R block lies in the first binding
@compute @workgroup_size(32, 1)
fn fuse_one(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    fuse_tile(wid, lid, false);
}

fn fuse_tile(wid: vec3<u32>, lid: vec3<u32>, two: bool) {
    let job = wid.y + wid.z * 65535u;
    if (job >= params.n_jobs) {
        return;
    }
    let di = i32(lid.x);
    let span = jobs[job];
    var best: array<u32, 32>;
    var best_sub: array<u32, 32>;
    var best_at: array<u32, 32>; // block-table slot << 8 | cell within the block
    for (var c = 0; c < COLUMN; c = c + 1) {
        best[c] = NONE;
        best_sub[c] = NONE;
    }
    var worst = NONE;     // the largest best cost of the column (NONE while a cell is open)
    var known_worst = 0u; // the largest finite best cost
    var open = 32u;       // cells of the column without a known value yet
    let last = span.x + span.y;
    var k = span.x;
    // phase 1, every cell of the column: until the known cells are settled (the next bound
    // exceeds their worst best) and few cells remain open
    for (; k < last; k = k + 1u) {
        let e = entries[k];
        if (u32(e.y) > worst || (u32(e.y) > known_worst && open <= PENDING)) {
            break;
        }
        let sub = u32(e.x);
        let a = subs[3u * sub];
        let g = subs[3u * sub + 1u];
        let t = subs[3u * sub + 2u];
        var u_fx = e.z + a.x * di;
        var v_fx = e.w + a.z * di;
        for (var c = 0; c < COLUMN; c = c + 1) {
            let hit = cell_cost(u_fx, v_fx, g, t, best[c], two);
            u_fx = u_fx + a.y;
            v_fx = v_fx + a.w;
            if (hit.x < best[c] || (hit.x == best[c] && hit.x != NONE && sub < best_sub[c])) {
                best[c] = hit.x;
                best_sub[c] = sub;
                best_at[c] = hit.y;
            }
        }
        worst = 0u;
        known_worst = 0u;
        open = 0u;
        for (var c = 0; c < COLUMN; c = c + 1) {
            worst = max(worst, best[c]);
            if (best[c] == NONE) {
                open = open + 1u;
            } else {
                known_worst = max(known_worst, best[c]);
            }
        }
    }
    // phase 2, the rest of the list for the open cells only (the settled ones cannot improve)
    if (k < last && open > 0u) {
        var pend: array<i32, 32>;
        var n = 0u;
        for (var c = 0; c < COLUMN; c = c + 1) {
            if (best[c] == NONE) {
                pend[n] = c;
                n = n + 1u;
            }
        }
        for (; k < last; k = k + 1u) {
            let e = entries[k];
            var pw = 0u;
            for (var i = 0u; i < n; i = i + 1u) {
                pw = max(pw, best[pend[i]]);
            }
            if (u32(e.y) > pw) {
                break;
            }
            let sub = u32(e.x);
            let a = subs[3u * sub];
            let g = subs[3u * sub + 1u];
            let t = subs[3u * sub + 2u];
            for (var i = 0u; i < n; i = i + 1u) {
                let c = pend[i];
                let hit = cell_cost(e.z + a.x * di + a.y * c, e.w + a.z * di + a.w * c, g, t,
                                    best[c], two);
                if (hit.x < best[c] || (hit.x == best[c] && hit.x != NONE && sub < best_sub[c])) {
                    best[c] = hit.x;
                    best_sub[c] = sub;
                    best_at[c] = hit.y;
                }
            }
        }
    }
    for (var c = 0; c < COLUMN; c = c + 1) {
        var packed = 128u;
        if (best_sub[c] != NONE) {
            let inner = best_at[c] & 0xffu;
            let pair = blocks[best_at[c] >> 8u];
            let r = r_at(pair.x, inner, two);
            var b = 0u;
            if (pair.y != NONE) {
                let bc = pair.y * 256u + inner;
                b = (bdata[bc >> 2u] >> ((bc & 3u) * 8u)) & 0xffu;
            }
            packed = r | (b << 8u);
        }
        result[job * 1024u + u32(c) * 32u + u32(di)] = packed;
    }
}
