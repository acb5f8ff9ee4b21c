"""The WGSL smoke kernel on the process device (lavapipe in CI) against NumPy."""

import numpy as np
import pytest

pytestmark = pytest.mark.gpu


def test_smoke_kernel_matches_numpy(gpu):
    n = 10_000
    rng = np.random.default_rng(0)
    a = rng.standard_normal(n).astype(np.float32)
    b = rng.standard_normal(n).astype(np.float32)
    pipe = gpu.pipeline("smoke.wgsl")
    out = gpu.storage_buffer(size=4 * n, readable=True)
    params = np.zeros(2, dtype=np.float32)
    params[0] = 2.5
    params.view(np.uint32)[1] = n
    bg = gpu.bind_group(pipe, {0: gpu.storage_buffer(a), 1: gpu.storage_buffer(b), 2: out,
                               3: gpu.uniform_buffer(params)})
    gpu.dispatch(pipe, bg, ((n + 63) // 64, 1, 1))
    np.testing.assert_allclose(gpu.read(out, np.float32, n), a * 2.5 + b, rtol=1e-6)


def test_pipelines_are_created_once(gpu):
    assert gpu.pipeline("smoke.wgsl") is gpu.pipeline("smoke.wgsl")
