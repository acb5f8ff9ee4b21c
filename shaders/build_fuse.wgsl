// Global-map fusion (builder, gather form). One invocation per output cell of a tile job; it
// walks its tile's submap list (sorted by a lower bound of the depth cost), maps the cell
// centre into each submap with a fixed-point affine, and keeps the cheapest known cell:
//   cost = d2 * k_s + (127 - min(|R - 128|, 127)) * wc + age_s   (unknown R == 128 skipped)
// ties go to the lower submap number. The list is cut once the lower bound exceeds the best
// cost found, which is exact because the bound is a true lower bound (see tiles.py). The NumPy
// reference (agent/mapbuilder/builder/reference.py) computes the same integers.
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

@compute @workgroup_size(8, 8)
fn fuse(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let job = wid.y + wid.z * 65535u;
    if (job >= params.n_jobs) {
        return;
    }
    let di = i32((wid.x & 3u) * 8u + lid.x);
    let dj = i32((wid.x >> 2u) * 8u + lid.y);
    let span = jobs[job];
    var best = 0xffffffffu;
    var best_sub = 0xffffffffu;
    var best_slot = 0u;
    var best_inner = 0u;
    let last = span.x + span.y;
    for (var k = span.x; k < last; k = k + 1u) {
        let e = entries[k];
        if (u32(e.y) > best) {
            break;
        }
        let sub = u32(e.x);
        let a = subs[3u * sub];
        let u = (e.z + a.x * di + a.y * dj) >> 16u;
        let v = (e.w + a.z * di + a.w * dj) >> 16u;
        let g = subs[3u * sub + 1u];
        if (u < 0 || v < 0 || u >= g.x || v >= g.y) {
            continue;
        }
        // this cell's own bound (distance, age, the submap's least uncertainty) before any
        // lookup: most entries past the winner end here
        let t = subs[3u * sub + 2u];
        let dc = u - g.w;
        let dr = v - t.x;
        let base = u32(dc * dc + dr * dr) * u32(t.z) + u32(t.y);
        if (base + u32(t.w) > best) {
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
        if (cost < best || (cost == best && sub < best_sub)) {
            best = cost;
            best_sub = sub;
            best_slot = slot;
            best_inner = inner;
        }
    }
    var packed = 128u;
    if (best_sub != 0xffffffffu) {
        let pair = blocks[best_slot];
        let r = r_at(pair.x, best_inner);
        var b = 0u;
        if (pair.y != 0xffffffffu) {
            let bc = pair.y * 256u + best_inner;
            b = (bdata[bc >> 2u] >> ((bc & 3u) * 8u)) & 0xffu;
        }
        packed = r | (b << 8u);
    }
    result[job * 1024u + u32(dj) * 32u + u32(di)] = packed;
}
