// Navigation cost (G channel) of the builder: a separable binomial blur of occupied cells
// (R > 160), computed per 32 x 32 tile job with its halo in workgroup memory. Integer weights
// summing to 4^n; each pass rounds to 0..255 exactly as agent/mapbuilder/builder/reference.py.
struct Params {
    n: u32,
    pitch: u32,     // bytes per row of the padded R raster
    n_jobs: u32,
    _pad: u32,
}

@group(0) @binding(0) var<storage, read> rpad: array<u32>;     // padded R, 4 cells per word
@group(0) @binding(1) var<storage, read> jobs: array<vec2<u32>>; // tile column, tile row
@group(0) @binding(2) var<storage, read> weights: array<u32>;
@group(0) @binding(3) var<storage, read_write> result: array<u32>; // per job 32 x 32 G
@group(0) @binding(4) var<uniform> params: Params;

var<workgroup> hrow: array<u32, 1792>; // (32 + 2 * 12) rows x 32 columns

fn occupied(byte: u32) -> bool {
    return ((rpad[byte >> 2u] >> ((byte & 3u) * 8u)) & 0xffu) > 160u;
}

@compute @workgroup_size(32, 8)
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
    let x0 = jobs[job].x * 32u + lid.x;
    let y0 = jobs[job].y * 32u;
    for (var r = lid.y; r < span; r = r + 8u) {
        var s = 0u;
        let row = (y0 + r) * params.pitch + x0;
        for (var k = 0u; k < taps; k = k + 1u) {
            s = s + select(0u, weights[k], occupied(row + k));
        }
        hrow[r * 32u + lid.x] = (s * 255u + rounding) >> shift;
    }
    workgroupBarrier();
    for (var r = lid.y; r < 32u; r = r + 8u) {
        var s = 0u;
        for (var k = 0u; k < taps; k = k + 1u) {
            s = s + weights[k] * hrow[(r + k) * 32u + lid.x];
        }
        result[job * 1024u + r * 32u + lid.x] = (s + rounding) >> shift;
    }
}
