"""Exhaustive correlation of a :class:`CorrelationProblem`: the WGSL kernel and its reference.

Both return the integer surface ``(T, ny, nx)`` (uint32): for every hypothesis, the sum over the
source points of the target's uint8 likelihood at the point's moved cell. Multiply by
``problem.score_scale()`` for the mean likelihood per point.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from agent.gpu import GpuContext, get_context
from agent.mapbuilder.matcher.problem import CorrelationProblem

SHADER = "match_correlate.wgsl"
BLOCK = 16  # x offsets per invocation; must match the shader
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
    def pack(problem: CorrelationProblem) -> tuple[NDArray[np.uint32], NDArray[np.uint32], int]:
        """The four shifted packed copies of the likelihood and each point's word address."""
        hp, wp = problem.padded.shape
        row_words = (wp + 3) // 4 + 1
        copies = np.zeros((4, hp, 4 * row_words), dtype=np.uint8)
        for s in range(4):
            copies[s, :, :wp - s] = problem.padded[:, s:]
        packed = copies.view("<u4").reshape(-1)
        cols = problem.cols_flat.astype(np.int64)
        addr = ((cols % 4) * hp + problem.rows_flat) * row_words + cols // 4
        return packed, addr.astype(np.uint32), row_words

    def correlate(self, problem: CorrelationProblem) -> NDArray[np.uint32]:
        t_count, ny, nx = problem.shape
        packed, addr, row_words = self.pack(problem)
        if packed.nbytes > self.ctx.max_storage_binding:
            raise ValueError(f"likelihood of {packed.nbytes} bytes exceeds the device's storage "
                             f"binding limit {self.ctx.max_storage_binding}; use a smaller window")
        blocks = (nx + BLOCK - 1) // BLOCK
        params = np.array([nx, ny, t_count, blocks, row_words, 0, 0, 0], dtype=np.uint32)
        out = self.ctx.storage_buffer(size=4 * t_count * ny * nx, readable=True)
        bind = self.ctx.bind_group(self.pipeline, {
            0: self.ctx.storage_buffer(packed),
            1: self.ctx.storage_buffer(addr),
            2: self.ctx.storage_buffer(problem.offsets.astype(np.uint32)),
            3: out,
            4: self.ctx.uniform_buffer(params),
        })
        invocations = blocks * ny * t_count
        self.ctx.dispatch(self.pipeline, bind, ((invocations + 63) // 64, 1, 1))
        return self.ctx.read(out, np.uint32, t_count * ny * nx).reshape(t_count, ny, nx).copy()


_correlator: GpuCorrelator | None = None


def gpu_correlator() -> GpuCorrelator | None:
    """The process's GPU correlator, or ``None`` without an adapter."""
    global _correlator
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
