// Navigation cost (G channel) of the builder: a separable binomial blur of occupied cells
// (R > 160), integer weights summing to 4^n, each pass rounded to 0..255 exactly as
// agent/mapbuilder/builder/reference.py does. One workgroup per 32 x 32 tile job, one
// invocation per column: the occupancy arrives as bits (32 cells per word, row-major, the
// region padded by n cells), so a row's 2n + 1 taps come from two word loads; the column's
// horizontal sums stay in registers for the vertical pass. (On lavapipe this beats a tap-per-
// load kernel with a shared-memory halo several times over.)
struct Params {
    n: u32,
    pitch: u32,     // words per row of the padded occupancy bits
    n_jobs: u32,
    _pad: u32,
}

@group(0) @binding(0) var<storage, read> occ_bits: array<u32>;
@group(0) @binding(1) var<storage, read> jobs: array<vec2<u32>>; // tile column, tile row
@group(0) @binding(2) var<storage, read> weights: array<u32>;
@group(0) @binding(3) var<storage, read_write> result: array<u32>; // per job 32 x 32 G

const MAX_SPAN: u32 = 56u; // 32 + 2 * 12

@group(0) @binding(4) var<uniform> params: Params;

@compute @workgroup_size(32, 1)
fn blur(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let job = wid.x + wid.y * 65535u;
    if (job >= params.n_jobs) {
        return;
    }
    let n = params.n;
    let taps = 2u * n + 1u;
    let shift = 2u * n;
    let rounding = select(0u, 1u << (shift - 1u), shift > 0u);
    let span = 32u + 2u * n;
    // padded column of this invocation's first tap, and the tile's first padded row
    let x = jobs[job].x * 32u + lid.x;
    let y0 = jobs[job].y * 32u;
    let word = x >> 5u;
    let bit = x & 31u;
    var w: array<u32, 25>;
    for (var k = 0u; k < taps; k = k + 1u) {
        w[k] = weights[k];
    }
    var h: array<u32, 56>;
    for (var r = 0u; r < span; r = r + 1u) {
        let at = (y0 + r) * params.pitch + word;
        var bits = occ_bits[at] >> bit;
        if (bit != 0u) {
            bits = bits | (occ_bits[at + 1u] << (32u - bit));
        }
        var s = 0u;
        for (var k = 0u; k < taps; k = k + 1u) {
            s = s + w[k] * ((bits >> k) & 1u);
        }
        h[r] = (s * 255u + rounding) >> shift;
    }
    for (var r = 0u; r < 32u; r = r + 1u) {
        var s = 0u;
        for (var k = 0u; k < taps; k = k + 1u) {
            s = s + w[k] * h[r + k];
        }
        result[job * 1024u + r * 32u + lid.x] = (s + rounding) >> shift;
    }
}
