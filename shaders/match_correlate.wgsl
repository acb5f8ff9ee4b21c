// Exhaustive submap correlation (paper section III-D-3, figure 4 left).
//
// One invocation scores 16 consecutive x offsets of one (y offset, transform) row of the
// search window. The target likelihood is uint8, packed four cells to a word, and stored in four
// copies shifted by 0..3 cells, so the 16 cells a point needs are always four aligned words:
// one address per point (precomputed on the host), four loads, and SWAR adds that sum two
// cells per 32-bit lane pair (16-bit halves; flushed every 256 points so they never overflow).
// Sums are exact integers, so the NumPy reference agrees bit for bit.

struct Params {
    nx: u32,        // x offsets in the window
    ny: u32,        // y offsets in the window
    transforms: u32,// angles (times sub-cell shifts)
    blocks: u32,    // ceil(nx / 16)
    row_words: u32, // words per packed row
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read> like: array<u32>;     // 4 shifted packed copies
@group(0) @binding(1) var<storage, read> points: array<u32>;   // word address per point
@group(0) @binding(2) var<storage, read> offsets: array<u32>;  // transform t: [o[t], o[t+1])
@group(0) @binding(3) var<storage, read_write> surface: array<u32>; // [t][y][x]
@group(0) @binding(4) var<uniform> params: Params;

const LO: u32 = 0x00FF00FFu;
const CHUNK: u32 = 256u;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    let per_t = params.blocks * params.ny;
    if (idx >= per_t * params.transforms) {
        return;
    }
    let t = idx / per_t;
    let rem = idx - t * per_t;
    let y = rem / params.blocks;
    let blk = rem - y * params.blocks;
    let shift = y * params.row_words + 4u * blk;

    let lo16 = vec4<u32>(0xFFFFu);
    let mask = vec4<u32>(LO);
    var tot_e_lo = vec4<u32>(0u); // x offsets 0, 4, 8, 12
    var tot_o_lo = vec4<u32>(0u); // 1, 5, 9, 13
    var tot_e_hi = vec4<u32>(0u); // 2, 6, 10, 14
    var tot_o_hi = vec4<u32>(0u); // 3, 7, 11, 15

    var p = offsets[t];
    let p_end = offsets[t + 1u];
    loop {
        if (p >= p_end) {
            break;
        }
        let stop = min(p + CHUNK, p_end);
        var acc_e = vec4<u32>(0u);
        var acc_o = vec4<u32>(0u);
        for (; p < stop; p = p + 1u) {
            let a = points[p] + shift;
            let w = vec4<u32>(like[a], like[a + 1u], like[a + 2u], like[a + 3u]);
            acc_e = acc_e + (w & mask);
            acc_o = acc_o + ((w >> vec4<u32>(8u)) & mask);
        }
        tot_e_lo = tot_e_lo + (acc_e & lo16);
        tot_e_hi = tot_e_hi + (acc_e >> vec4<u32>(16u));
        tot_o_lo = tot_o_lo + (acc_o & lo16);
        tot_o_hi = tot_o_hi + (acc_o >> vec4<u32>(16u));
    }

    let row = (t * params.ny + y) * params.nx;
    let x0 = 16u * blk;
    for (var k = 0u; k < 4u; k = k + 1u) {
        let x = x0 + 4u * k;
        if (x < params.nx) { surface[row + x] = tot_e_lo[k]; }
        if (x + 1u < params.nx) { surface[row + x + 1u] = tot_o_lo[k]; }
        if (x + 2u < params.nx) { surface[row + x + 2u] = tot_e_hi[k]; }
        if (x + 3u < params.nx) { surface[row + x + 3u] = tot_o_hi[k]; }
    }
}
