// Exhaustive submap correlation (paper section III-D-3, figure 4 left).
//
// One invocation scores 32 consecutive x offsets of one (y offset, transform) row of the
// search window. The target likelihood is uint8, packed sixteen cells to an rgba32uint texel,
// in sixteen texture layers shifted by 0..15 cells, so the 32 cells a point needs are always two
// texels. The points' codes are a texture too: on lavapipe a texel fetch is much cheaper than a
// storage-buffer load, and the fetches, not the arithmetic, set the kernel's speed. Sums are
// SWAR: two cells per 32-bit lane in 16-bit halves, flushed every 256 points so they never
// overflow; they are exact integers, so the NumPy reference agrees bit for bit.

struct Params {
    nx: u32,         // x offsets in the window
    ny: u32,         // y offsets in the window
    transforms: u32, // angles (times sub-cell shifts)
    blocks: u32,     // ceil(nx / 32)
}

@group(0) @binding(0) var like: texture_2d_array<u32>;          // [shift][row][texel]
@group(0) @binding(1) var points: texture_2d<u32>; // shift<<28 | row<<14 | texel, 4096 a row
@group(0) @binding(2) var<storage, read> offsets: array<u32>;   // transform t: [o[t], o[t+1])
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

    let lo16 = vec4<u32>(0xFFFFu);
    let mask = vec4<u32>(LO);
    var tot_e_lo = vec4<u32>(0u); // x offsets 0, 4, 8, 12
    var tot_o_lo = vec4<u32>(0u); // 1, 5, 9, 13
    var tot_e_hi = vec4<u32>(0u); // 2, 6, 10, 14
    var tot_o_hi = vec4<u32>(0u); // 3, 7, 11, 15
    var tot_e_lo2 = vec4<u32>(0u); // the same, 16 further
    var tot_o_lo2 = vec4<u32>(0u);
    var tot_e_hi2 = vec4<u32>(0u);
    var tot_o_hi2 = vec4<u32>(0u);

    var p = offsets[t];
    let p_end = offsets[t + 1u];
    loop {
        if (p >= p_end) {
            break;
        }
        let stop = min(p + CHUNK, p_end);
        var acc_e = vec4<u32>(0u);
        var acc_o = vec4<u32>(0u);
        var acc_e2 = vec4<u32>(0u);
        var acc_o2 = vec4<u32>(0u);
        for (; p < stop; p = p + 1u) {
            let code = textureLoad(points, vec2<u32>(p & 4095u, p >> 12u), 0).x;
            let layer = code >> 28u;
            let row = ((code >> 14u) & 0x3FFFu) + y;
            let col = (code & 0x3FFFu) + 2u * blk;
            let w = textureLoad(like, vec2<u32>(col, row), layer, 0);
            let w2 = textureLoad(like, vec2<u32>(col + 1u, row), layer, 0);
            acc_e = acc_e + (w & mask);
            acc_o = acc_o + ((w >> vec4<u32>(8u)) & mask);
            acc_e2 = acc_e2 + (w2 & mask);
            acc_o2 = acc_o2 + ((w2 >> vec4<u32>(8u)) & mask);
        }
        tot_e_lo = tot_e_lo + (acc_e & lo16);
        tot_e_hi = tot_e_hi + (acc_e >> vec4<u32>(16u));
        tot_o_lo = tot_o_lo + (acc_o & lo16);
        tot_o_hi = tot_o_hi + (acc_o >> vec4<u32>(16u));
        tot_e_lo2 = tot_e_lo2 + (acc_e2 & lo16);
        tot_e_hi2 = tot_e_hi2 + (acc_e2 >> vec4<u32>(16u));
        tot_o_lo2 = tot_o_lo2 + (acc_o2 & lo16);
        tot_o_hi2 = tot_o_hi2 + (acc_o2 >> vec4<u32>(16u));
    }

    let base = (t * params.ny + y) * params.nx;
    let x0 = 32u * blk;
    for (var k = 0u; k < 4u; k = k + 1u) {
        let x = x0 + 4u * k;
        if (x < params.nx) { surface[base + x] = tot_e_lo[k]; }
        if (x + 1u < params.nx) { surface[base + x + 1u] = tot_o_lo[k]; }
        if (x + 2u < params.nx) { surface[base + x + 2u] = tot_e_hi[k]; }
        if (x + 3u < params.nx) { surface[base + x + 3u] = tot_o_hi[k]; }
        let z = x + 16u;
        if (z < params.nx) { surface[base + z] = tot_e_lo2[k]; }
        if (z + 1u < params.nx) { surface[base + z + 1u] = tot_o_lo2[k]; }
        if (z + 2u < params.nx) { surface[base + z + 2u] = tot_e_hi2[k]; }
        if (z + 3u < params.nx) { surface[base + z + 3u] = tot_o_hi2[k]; }
    }
}
