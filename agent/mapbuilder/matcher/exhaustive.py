"""Exhaustive correlation of a :class:`CorrelationProblem`: the WGSL kernel and its reference.

Both return the integer surface ``(T, ny, nx)`` (uint32): for every hypothesis, the sum over the
source points of the target's uint8 likelihood at the point's moved cell. Multiply by
``problem.score_scale()`` for the mean likelihood per point.
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from agent.gpu import GpuContext, get_context
from agent.mapbuilder.matcher.problem import CorrelationProblem

SHADER = "match_correlate.wgsl"
BLOCK = 32  # x offsets per invocation; must match the shader
CELLS_PER_TEXEL = 16  # uint8 cells in one rgba32uint texel
POINT_ROW = 4096  # point codes per row of the points texture
_POINT_CHUNK = 256  # points per NumPy gather (bounds the temporary to chunk * ny * nx bytes)


def correlate_numpy(problem: CorrelationProblem) -> NDArray[np.uint32]:
    """The reference: gather each point's ``(ny, nx)`` window of the padded likelihood and sum."""
    t_count, ny, nx = problem.shape
    windows = sliding_window_view(problem.padded, (ny, nx))
    out = np.zeros((t_count, ny, nx), dtype=np.uint32)
    for t in range(t_count):  # a handful of angles; the work inside is vectorised
        rows, cols = problem.points_of(t)
        for a in range(0, len(rows), _POINT_CHUNK):
            block = windows[rows[a:a + _POINT_CHUNK], cols[a:a + _POINT_CHUNK]]
            out[t] += block.sum(axis=0, dtype=np.uint32)
    return out


class GpuCorrelator:
    """Runs ``match_correlate.wgsl``; the pipeline is created once per process and reused."""

    def __init__(self, ctx: GpuContext) -> None:
        self.ctx = ctx
        self.pipeline = ctx.pipeline(SHADER, "main")

    @staticmethod
    def pack(problem: CorrelationProblem) -> tuple[NDArray[np.uint8], NDArray[np.uint32]]:
        """The likelihood as 16 shifted layers of rgba32uint texels (16 cells each), and each
        point's texel code ``shift << 28 | row << 14 | texel`` (its first window cell)."""
        n = CELLS_PER_TEXEL
        hp, wp = problem.padded.shape
        texels = (wp + n - 1) // n + 1
        if hp >= 1 << 14 or texels >= 1 << 14:
            raise ValueError(f"likelihood of {hp} x {wp} cells is too large for the kernel's "
                             f"point codes (under 16384 rows and 16384 texels per row)")
        layers = np.zeros((n, hp, n * texels), dtype=np.uint8)
        for s in range(n):  # sixteen shifted copies, not a loop over cells
            layers[s, :, :wp - s] = problem.padded[:, s:]
        cols = problem.cols_flat.astype(np.int64)
        code = ((cols % n) << 28) | (problem.rows_flat.astype(np.int64) << 14) | (cols // n)
        return layers, code.astype(np.uint32)

    def correlate(self, problem: CorrelationProblem) -> NDArray[np.uint32]:
        import wgpu

        t_count, ny, nx = problem.shape
        layers, code = self.pack(problem)
        depth, hp, row_bytes = layers.shape
        texels = row_bytes // 16
        limit = int(self.ctx.device.limits.get("max-texture-dimension-2d", 8192))
        if hp > limit or texels > limit:
            raise ValueError(f"likelihood of {hp} rows x {texels} texels exceeds the device's "
                             f"texture limit {limit}; use a smaller window or submap")
        dev = self.ctx.device
        tex = dev.create_texture(size=(texels, hp, depth), format=wgpu.TextureFormat.rgba32uint,
                                 usage=wgpu.TextureUsage.TEXTURE_BINDING
                                 | wgpu.TextureUsage.COPY_DST, dimension="2d")
        dev.queue.write_texture({"texture": tex, "mip_level": 0, "origin": (0, 0, 0)},
                                layers.tobytes(),
                                {"offset": 0, "bytes_per_row": row_bytes, "rows_per_image": hp},
                                (texels, hp, depth))
        blocks = (nx + BLOCK - 1) // BLOCK
        params = np.array([nx, ny, t_count, blocks], dtype=np.uint32)
        out = self.ctx.storage_buffer(size=4 * t_count * ny * nx, readable=True)
        rows = max(1, (len(code) + POINT_ROW - 1) // POINT_ROW)
        if rows > limit:
            raise ValueError(f"{len(code)} point codes exceed the points texture ({limit} rows)")
        codes = np.zeros(rows * POINT_ROW, dtype=np.uint32)
        codes[:len(code)] = code
        ptex = dev.create_texture(size=(POINT_ROW, rows, 1), format=wgpu.TextureFormat.r32uint,
                                  usage=wgpu.TextureUsage.TEXTURE_BINDING
                                  | wgpu.TextureUsage.COPY_DST, dimension="2d")
        dev.queue.write_texture({"texture": ptex, "mip_level": 0, "origin": (0, 0, 0)},
                                codes.tobytes(),
                                {"offset": 0, "bytes_per_row": 4 * POINT_ROW,
                                 "rows_per_image": rows}, (POINT_ROW, rows, 1))
        buffers = {2: self.ctx.storage_buffer(problem.offsets.astype(np.uint32)),
                   3: out, 4: self.ctx.uniform_buffer(params)}
        entries = [{"binding": 0, "resource": tex.create_view(dimension="2d-array")},
                   {"binding": 1, "resource": ptex.create_view()}]
        entries += [{"binding": b, "resource": {"buffer": buf, "offset": 0, "size": buf.size}}
                    for b, buf in buffers.items()]
        bind = dev.create_bind_group(layout=self.pipeline.get_bind_group_layout(0),
                                     entries=entries)
        invocations = blocks * ny * t_count
        self.ctx.dispatch(self.pipeline, bind, ((invocations + 63) // 64, 1, 1))
        return self.ctx.read(out, np.uint32, t_count * ny * nx).reshape(t_count, ny, nx).copy()


_correlator: GpuCorrelator | None = None
_correlator_lock = threading.Lock()


def gpu_correlator() -> GpuCorrelator | None:
    """The process's GPU correlator, or ``None`` without an adapter; built once, whichever
    thread asks first (a robot opens it before its scans flow, a pass may ask meanwhile)."""
    global _correlator
    if _correlator is None:
        with _correlator_lock:
            if _correlator is None:
                ctx = get_context()
                if ctx is None:
                    return None
                _correlator = GpuCorrelator(ctx)
    return _correlator


def correlate(problem: CorrelationProblem, use_gpu: bool = True) -> NDArray[np.uint32]:
    """The surface on the GPU when there is one (and ``use_gpu``), else by the reference."""
    corr = gpu_correlator() if use_gpu else None
    return corr.correlate(problem) if corr is not None else correlate_numpy(problem)
