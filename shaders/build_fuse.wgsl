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

fn r_at(blk: u32, inner: u32) -> u32 {
    if (blk < params.split) {
        let c = blk * 256u + inner;
        return (rdata[c >> 2u] >> ((c & 3u) * 8u)) & 0xffu;
    }
    let c = (blk - params.split) * 256u + inner;
    return (rdata_hi[c >> 2u] >> ((c & 3u) * 8u)) & 0xffu;
}

const COLUMN: i32 = 32;

@compute @workgroup_size(32, 1)
fn fuse(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let job = wid.y + wid.z * 65535u;
    if (job >= params.n_jobs) {
        return;
    }
    let di = i32(lid.x);
    let span = jobs[job];
    var best: array<u32, 32>;
    var best_sub: array<u32, 32>;
    var best_slot: array<u32, 32>;
    var best_inner: array<u32, 32>;
    for (var c = 0; c < COLUMN; c = c + 1) {
        best[c] = 0xffffffffu;
        best_sub[c] = 0xffffffffu;
    }
    var worst = 0xffffffffu; // the largest best cost of the column
    let last = span.x + span.y;
    for (var k = span.x; k < last; k = k + 1u) {
        let e = entries[k];
        if (u32(e.y) > worst) {
            break;
        }
        let sub = u32(e.x);
        let a = subs[3u * sub];
        let g = subs[3u * sub + 1u];
        let t = subs[3u * sub + 2u];
        var u_fx = e.z + a.x * di;
        var v_fx = e.w + a.z * di;
        for (var c = 0; c < COLUMN; c = c + 1) {
            let u = u_fx >> 16u;
            let v = v_fx >> 16u;
            u_fx = u_fx + a.y;
            v_fx = v_fx + a.w;
            if (u < 0 || v < 0 || u >= g.x || v >= g.y) {
                continue;
            }
            let dc = u - g.w;
            let dr = v - t.x;
            let base = u32(dc * dc + dr * dr) * u32(t.z) + u32(t.y);
            if (base + u32(t.w) > best[c]) {
                continue;
            }
            let slot = u32(g.z + (v >> 4u) * ((g.x + 15) >> 4u) + (u >> 4u));
            let blk = blocks[slot].x;
            if (blk == 0xffffffffu) {
                continue;
            }
            let inner = u32((v & 15) * 16 + (u & 15));
            let r = r_at(blk, inner);
            if (r == 128u) {
                continue;
            }
            let unc = 127u - min(u32(abs(i32(r) - 128)), 127u);
            let cost = base + unc * params.wc;
            if (cost < best[c] || (cost == best[c] && sub < best_sub[c])) {
                best[c] = cost;
                best_sub[c] = sub;
                best_slot[c] = slot;
                best_inner[c] = inner;
            }
        }
        worst = 0u;
        for (var c = 0; c < COLUMN; c = c + 1) {
            worst = max(worst, best[c]);
        }
    }
    for (var c = 0; c < COLUMN; c = c + 1) {
        var packed = 128u;
        if (best_sub[c] != 0xffffffffu) {
            let pair = blocks[best_slot[c]];
            let r = r_at(pair.x, best_inner[c]);
            var b = 0u;
            if (pair.y != 0xffffffffu) {
                let bc = pair.y * 256u + best_inner[c];
                b = (bdata[bc >> 2u] >> ((bc & 3u) * 8u)) & 0xffu;
            }
            packed = r | (b << 8u);
        }
        result[job * 1024u + u32(c) * 32u + u32(di)] = packed;
    }
}
