"""The WGSL back end of the builder: submaps resident in storage buffers, tile jobs dispatched.

Pipelines come from the process's :class:`~agent.gpu.GpuContext` (created once); the two
submap stores grow only when they must; each render uploads the entry lists and reads back one
buffer per kernel.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.gpu import GpuContext
from agent.mapbuilder.builder.packing import BLOCK_CELLS
from agent.mapbuilder.builder.reference import binomial_weights
from agent.mapbuilder.builder.tiles import TILE, SubmapTable, TileLists
from agent.submap import OCCUPIED_THRESHOLD

FUSE_SHADER = "build_fuse.wgsl"
BLUR_SHADER = "build_blur.wgsl"
_MAX_GROUPS = 65535
FUSE_GROUPS_PER_TILE = 1  # one 32-invocation workgroup (one per column) per 32 x 32 tile


class GpuSink:
    """Packed submap blocks in GPU storage buffers: the R pool split over two bindings at
    block ``split`` (one binding is limited to 128 MiB on lavapipe), the B pool, the tables."""

    def __init__(self, ctx: GpuContext, split_blocks: int) -> None:
        self.ctx = ctx
        self.split = int(split_blocks)
        self.r0: Any = None
        self.r1: Any = None
        self.b: Any = None
        self.index: Any = None
        self.uses_hi = False
        """Whether any R block lies in the second binding (else the cheaper entry point)."""

    @property
    def nbytes(self) -> int:
        return sum(x.size for x in (self.r0, self.r1, self.b, self.index) if x is not None)

    def allocate(self, r_blocks: int, b_blocks: int, index_pairs: int) -> None:
        for buf in (self.r0, self.r1, self.b, self.index):
            if buf is not None:
                buf.destroy()
        self.r0 = self.ctx.storage_buffer(size=max(min(r_blocks, self.split), 1) * BLOCK_CELLS)
        self.r1 = self.ctx.storage_buffer(size=max(r_blocks - self.split, 1) * BLOCK_CELLS)
        self.b = self.ctx.storage_buffer(size=max(b_blocks, 1) * BLOCK_CELLS)
        self.index = self.ctx.storage_buffer(size=max(index_pairs, 1) * 8)
        self.uses_hi = False
        if index_pairs >= 1 << 24:  # the shader packs a block-table slot into 24 bits
            raise ValueError(f"MapBuilder: {index_pairs} submap blocks exceed the shader's "
                             f"2**24; render a smaller window")

    def write(self, r_at: int, r: NDArray[np.uint8], b_at: int, b: NDArray[np.uint8],
              index_at: int, index: NDArray[np.uint32]) -> None:
        queue = self.ctx.device.queue
        n0 = max(0, min(r.size // BLOCK_CELLS, self.split - r_at))  # blocks into r0
        if n0:
            queue.write_buffer(self.r0, r_at * BLOCK_CELLS, r[:n0 * BLOCK_CELLS].tobytes())
        if r.size > n0 * BLOCK_CELLS:
            at1 = max(r_at, self.split) - self.split
            queue.write_buffer(self.r1, at1 * BLOCK_CELLS, r[n0 * BLOCK_CELLS:].tobytes())
            self.uses_hi = True
        if b.size:
            queue.write_buffer(self.b, b_at * BLOCK_CELLS, b.tobytes())
        if index.size:
            queue.write_buffer(self.index, index_at * 8, index.tobytes())


def _job_groups(n_jobs: int) -> tuple[int, int]:
    return min(n_jobs, _MAX_GROUPS), (n_jobs + _MAX_GROUPS - 1) // _MAX_GROUPS


class GpuKernels:
    """Runs the fuse and blur shaders; results equal :mod:`.reference` exactly."""

    def __init__(self, ctx: GpuContext, split_blocks: int) -> None:
        self.ctx = ctx
        self.fuse_pipe = ctx.pipeline(FUSE_SHADER, "fuse")
        self.fuse_one_pipe = ctx.pipeline(FUSE_SHADER, "fuse_one")
        self.blur_pipe = ctx.pipeline(BLUR_SHADER, "blur")
        self.sink = GpuSink(ctx, split_blocks)
        self.gpu_bytes = 0
        """Bytes of the transient buffers of the last call (for the memory figure)."""

    def fuse(self, lists: TileLists, table: SubmapTable, offsets: NDArray[np.int64], wc: int
             ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        m = lists.tiles.size
        if m == 0:
            empty = np.zeros((0, TILE, TILE), dtype=np.uint8)
            return empty, empty
        n = len(table)
        subs = np.zeros((n, 3, 4), dtype=np.int32)
        subs[:, 0, :] = table.affine
        subs[:, 1, 0] = table.width
        subs[:, 1, 1] = table.height
        subs[:, 1, 2] = offsets
        subs[:, 1, 3] = table.origin_col
        subs[:, 2, 0] = table.origin_row
        subs[:, 2, 1] = table.age
        subs[:, 2, 2] = table.dist_scale
        if table.floor is not None:
            subs[:, 2, 3] = table.floor
        # entries of the listed tiles, gathered in job order
        total = int(lists.count.sum())
        order = np.repeat(lists.start - (np.cumsum(lists.count) - lists.count), lists.count) \
            + np.arange(total)
        entries = np.empty((max(total, 1), 4), dtype=np.int32)
        if total:
            entries[:total, 0] = lists.sub[order]
            entries[:total, 1] = np.minimum(lists.lb[order], 2**31 - 1)
            entries[:total, 2] = lists.bu[order]
            entries[:total, 3] = lists.bv[order]
        jobs = np.empty((m, 2), dtype=np.uint32)
        jobs[:, 0] = np.cumsum(lists.count) - lists.count
        jobs[:, 1] = lists.count
        params = np.array([wc, m, self.sink.split, 0], dtype=np.uint32)
        ctx = self.ctx
        out = ctx.storage_buffer(size=m * TILE * TILE * 4, readable=True)
        bufs = {0: ctx.storage_buffer(subs), 1: ctx.storage_buffer(entries),
                2: ctx.storage_buffer(jobs), 3: self.sink.r0, 4: self.sink.b, 5: out,
                6: ctx.uniform_buffer(params), 7: self.sink.index, 8: self.sink.r1}
        self.gpu_bytes = sum(bufs[k].size for k in (0, 1, 2, 5))
        gy, gz = _job_groups(m)
        pipe = self.fuse_pipe if self.sink.uses_hi else self.fuse_one_pipe
        ctx.dispatch(pipe, ctx.bind_group(pipe, bufs), (FUSE_GROUPS_PER_TILE, gy, gz))
        packed = ctx.read(out, np.uint32, m * TILE * TILE).reshape(m, TILE, TILE)
        for k in (0, 1, 2, 5):
            bufs[k].destroy()
        return (packed & 0xFF).astype(np.uint8), ((packed >> 8) & 0xFF).astype(np.uint8)

    def blur(self, r_padded: NDArray[np.uint8], n: int, tiles_xy: NDArray[np.int64]
             ) -> NDArray[np.uint8]:
        m = tiles_xy.shape[0]
        if m == 0:
            return np.zeros((0, TILE, TILE), dtype=np.uint8)
        h, w = r_padded.shape
        pitch = (w + 31) // 32 + 1  # words per row, one spare so a window may read past
        occ = np.zeros((h, pitch * 32), dtype=bool)
        occ[:, :w] = r_padded > OCCUPIED_THRESHOLD
        raster = np.packbits(occ, axis=1, bitorder="little").view(np.uint32)
        ctx = self.ctx
        out = ctx.storage_buffer(size=m * TILE * TILE * 4, readable=True)
        bufs = {0: ctx.storage_buffer(raster), 1: ctx.storage_buffer(tiles_xy.astype(np.uint32)),
                2: ctx.storage_buffer(binomial_weights(n).astype(np.uint32)), 3: out,
                4: ctx.uniform_buffer(np.array([n, pitch, m, 0], dtype=np.uint32))}
        self.gpu_bytes = max(self.gpu_bytes, sum(bufs[k].size for k in (0, 1, 3)))
        gx, gy = _job_groups(m)
        ctx.dispatch(self.blur_pipe, ctx.bind_group(self.blur_pipe, bufs), (gx, gy, 1))
        g = ctx.read(out, np.uint32, m * TILE * TILE).reshape(m, TILE, TILE).astype(np.uint8)
        for k in (0, 1, 3):
            bufs[k].destroy()
        return g
