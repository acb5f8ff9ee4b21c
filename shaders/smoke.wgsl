// Smoke kernel: out[i] = a[i] * scale + b[i]. Used by `magicmap doctor` and the GPU tests to
// prove that the device, the shader loader and the readback path work end to end.
struct Params {
    scale: f32,
    count: u32,
}

@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> b: array<f32>;
@group(0) @binding(2) var<storage, read_write> result: array<f32>;
@group(0) @binding(3) var<uniform> params: Params;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.count) {
        return;
    }
    result[i] = a[i] * params.scale + b[i];
}
