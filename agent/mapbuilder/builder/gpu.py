"""The WGSL back end of the builder: submaps resident in a GPU texture, tile jobs dispatched.

Pipelines come from the process's :class:`~agent.gpu.GpuContext` (created once). The fuse
shader reads everything through textures (see ``shaders/build_fuse.wgsl`` for why): the
submaps' cells stay resident in one texture that grows only when it must; each render uploads
its submap table and entry lists as two small textures and reads back one buffer.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.gpu import GpuContext
from agent.mapbuilder.builder.packing import TEXEL_UNITS, Dense, dense_units
from agent.mapbuilder.builder.reference import binomial_weights
from agent.mapbuilder.builder.tiles import TILE, FrameStart, SubmapTable, TileLists, entry_order
from protocol.submap import OCCUPIED_THRESHOLD, Submap

FUSE_SHADER = "build_fuse.wgsl"
BLUR_SHADER = "build_blur.wgsl"
_MAX_GROUPS = 65535
CELL_BITS = 14
"""log2 of the texels per row of the cell texture, where the device allows (16384)."""
CELLS_PER_TEXEL = TEXEL_UNITS
"""2-byte units (R | B << 8 of a cell, or two cells' R) per texel of the cell texture
(rgba16uint): 4x the units a 2D texture holds, so that WebGPU's default 8192 x 8192 limit
still fits 268 M of them (a 2D array texture would do too, but fetches slower:
docs/choices.md)."""
TABLE_BITS = 12
"""log2 of the texels per row of the submap-table and entry textures (4096)."""
FLUSH_BYTES = 4 * 2**20
"""Grid bytes written to the cell texture between two flushes of the queue. wgpu stages
every texture write in memory of its own until the next submit: flushed every few MiB, that
memory is reused while still mapped, and an upload costs lavapipe about 2.5x less than with
one submit per batch of grids (docs/builder.md, "Uploads")."""


def texture_bits(ctx: GpuContext) -> int:
    """log2 of the widest power-of-two texture side the device allows, at most 2**14."""
    dim = int(ctx.device.limits.get("max-texture-dimension-2d", 8192))
    return min(CELL_BITS, dim.bit_length() - 1)


def _texture(ctx: GpuContext, width: int, rows: int, fmt: Any) -> Any:
    import wgpu

    return ctx.device.create_texture(
        size=(width, max(rows, 1), 1), format=fmt,
        usage=wgpu.TextureUsage.TEXTURE_BINDING | wgpu.TextureUsage.COPY_DST)


def _write_rows(ctx: GpuContext, texture: Any, at: int, texels: NDArray, bits: int) -> None:
    """Write ``texels`` (``(n, ...)`` uint8 views of whole texels) into ``texture`` from
    linear texel ``at`` on, texel ``i`` at column ``i % 2**bits`` of row ``i >> bits``: at most
    three copies (the end of a first row, whole rows, the start of a last row)."""
    n = texels.shape[0]
    per = texels[0].nbytes if n else 0
    width = 1 << bits
    done = 0
    while done < n:
        row, col = divmod(at + done, width)
        if col == 0 and n - done >= width:
            rows = (n - done) // width
            count, size = rows * width, (width, rows, 1)
        else:
            count = min(width - col, n - done)
            size = (count, 1, 1)
        chunk = np.ascontiguousarray(texels[done:done + count])
        ctx.device.queue.write_texture(
            {"texture": texture, "mip_level": 0, "origin": (col, row, 0)}, chunk,
            {"offset": 0, "bytes_per_row": size[0] * per, "rows_per_image": size[1]}, size)
        done += count


class GpuSink:
    """Every submap's grid, densely, in one rgba16uint texture of 2-byte units, four per
    texel, 16384 texels per row where the device allows. Cell ``j = row * width + col`` of a
    submap whose first unit is ``f`` (a multiple of 4) is unit ``f + j``, R | B << 8; of an
    R-only grid (:class:`Dense`: B all 0), byte ``j % 2`` of unit ``f + j // 2``. The offset the
    kernels get is ``f``, plus 1 for an R-only grid.

    Dense rather than in blocks because a cell then costs the shader one fetch, not two (the
    block table, then the block), for 2 bytes per cell of each grid, 1 for R only
    (docs/choices.md)."""

    unit_bytes = (2,)
    needs_blocks = False

    def __init__(self, ctx: GpuContext) -> None:
        self.ctx = ctx
        self.bits = texture_bits(ctx)
        self.width = 1 << self.bits
        self.max_rows = int(ctx.device.limits.get("max-texture-dimension-2d", 8192))
        self.texture: Any = None
        self.cells = 0
        self._unflushed = 0
        """Bytes written since the queue was last flushed (``FLUSH_BYTES``)."""

    @property
    def nbytes(self) -> int:
        return 2 * self.cells

    def limits(self, limit_bytes: int) -> tuple[int, ...]:
        return (min(limit_bytes // 2, self.width * self.max_rows * CELLS_PER_TEXEL),)

    def sizes(self, sm: Submap, p: Dense) -> tuple[int, ...]:
        h, w = sm.shape  # not its cells: a submap held compressed would decode
        return (dense_units(h * w, p.r_only),)

    def allocate(self, caps: tuple[int, ...]) -> None:
        import wgpu

        if self.texture is not None:
            self.texture.destroy()
        rows = -(-max(caps[0], 1) // (self.width * CELLS_PER_TEXEL))
        self.texture = _texture(self.ctx, self.width, rows, wgpu.TextureFormat.rgba16uint)
        self.cells = rows * self.width * CELLS_PER_TEXEL

    def write(self, at: tuple[int, ...], sm: Submap, p: Dense) -> int:
        n = self.sizes(sm, p)[0]
        rb = np.empty(n, dtype=np.uint16)
        if p.r_only:
            r = rb.view(np.uint8)  # little-endian units: cell 2k is the low byte of unit k
            r[:sm.shape[0] * sm.shape[1]] = sm.occupancy.reshape(-1)
            r[sm.shape[0] * sm.shape[1]:] = 0
        else:
            cells = rb[:sm.shape[0] * sm.shape[1]]
            rb[cells.size:] = 0
            np.left_shift(sm.vertical.reshape(-1), 8, out=cells, dtype=np.uint16)
            np.bitwise_or(cells, sm.occupancy.reshape(-1), out=cells)
        _write_rows(self.ctx, self.texture, at[0] // CELLS_PER_TEXEL,
                    rb.view(np.uint8).reshape(-1, 2 * CELLS_PER_TEXEL), self.bits)
        self._unflushed += rb.nbytes
        if self._unflushed >= FLUSH_BYTES:
            self.ctx.device.queue.submit([])
            self._unflushed = 0
        return at[0] + int(p.r_only)


def _job_groups(n_jobs: int) -> tuple[int, int]:
    return min(n_jobs, _MAX_GROUPS), (n_jobs + _MAX_GROUPS - 1) // _MAX_GROUPS


class _Reused:
    """GPU resources kept from call to call and reallocated only when a call needs more room:
    creating (and zero-filling) textures and buffers for every render cost lavapipe a fifth
    of an incremental render (docs/choices.md)."""

    def __init__(self, ctx: GpuContext, table_bits: int) -> None:
        self.ctx = ctx
        self.table_bits = table_bits
        self.have: dict[str, tuple[Any, int]] = {}
        self.group: tuple[list[Any], Any] | None = None

    def texture(self, name: str, data: NDArray[np.int32]) -> Any:
        """An rgba32sint texture holding the ``(n, 4)`` rows of ``data`` from texel 0,
        ``2**table_bits`` per texture row."""
        import wgpu

        width = 1 << self.table_bits
        rows = -(-max(data.shape[0], 1) // width)
        tex, have = self.have.get(name, (None, 0))
        if rows > have:
            if rows > int(self.ctx.device.limits.get("max-texture-dimension-2d", 8192)):
                raise ValueError(f"MapBuilder: {data.shape[0]} submap or entry rows exceed the "
                                 f"device's largest texture; render a smaller window")
            if tex is not None:
                tex.destroy()
            max_rows = int(self.ctx.device.limits.get("max-texture-dimension-2d", 8192))
            rows = min(max(rows, int(have * 1.5)), max_rows)
            tex = _texture(self.ctx, width, rows, wgpu.TextureFormat.rgba32sint)
            self.have[name] = (tex, rows)
        _write_rows(self.ctx, tex, 0, np.ascontiguousarray(data, dtype=np.int32)
                    .view(np.uint8).reshape(data.shape[0], 16), self.table_bits)
        return tex

    def buffer(self, name: str, nbytes: int, readable: bool = False) -> Any:
        buf, have = self.have.get(name, (None, 0))
        if nbytes > have:
            if buf is not None:
                buf.destroy()
            have = max(nbytes, int(have * 1.5))
            buf = self.ctx.storage_buffer(size=have, readable=readable)
            self.have[name] = (buf, have)
        return buf

    def bind_group(self, pipe: Any, resources: list[Any]) -> Any:
        """The bind group of ``resources`` (bindings 0, 1, ...) for ``pipe``, remade when one
        of them changed."""
        # held, not their ids: a freed resource's id may come back for a new one
        held = [pipe, *resources]
        if self.group is None or len(self.group[0]) != len(held) or \
                any(a is not b for a, b in zip(self.group[0], held, strict=True)):
            import wgpu

            entries = []
            for i, res in enumerate(resources):
                if isinstance(res, wgpu.GPUTexture):
                    res = res.create_view()
                elif isinstance(res, wgpu.GPUBuffer):
                    res = {"buffer": res, "offset": 0, "size": res.size}
                entries.append({"binding": i, "resource": res})
            group = self.ctx.device.create_bind_group(layout=pipe.get_bind_group_layout(0),
                                                      entries=entries)
            self.group = (held, group)
        return self.group[1]

    @property
    def nbytes(self) -> int:
        return sum(r.size if hasattr(r, "size") and not hasattr(r, "create_view")
                   else 16 * n * (1 << self.table_bits) for r, n in self.have.values())


def submap_texels(table: SubmapTable, offsets: NDArray[np.int64]) -> NDArray[np.int32]:
    """The shader's two texels per submap: ``(a11, a12, width | height << 16, first cell)``
    and ``(origin col, origin row, age cost, k_s)``."""
    a = table.affine
    if not (np.array_equal(a[:, 3], a[:, 0]) and np.array_equal(a[:, 2], -a[:, 1])):
        raise ValueError("MapBuilder: the shader needs rotation-and-scale affines "
                         "(a21 = -a12, a22 = a11)")
    n = len(table)
    texels = np.zeros((n, 2, 4), dtype=np.int32)
    texels[:, 0, 0] = a[:, 0]
    texels[:, 0, 1] = a[:, 1]
    texels[:, 0, 2] = table.width | (table.height << 16)
    texels[:, 0, 3] = offsets
    texels[:, 1, 0] = table.origin_col
    texels[:, 1, 1] = table.origin_row
    texels[:, 1, 2] = table.age
    texels[:, 1, 3] = table.dist_scale
    return texels.reshape(2 * n, 4)


class GpuKernels:
    """Runs the fuse and blur shaders; results equal :mod:`.reference` exactly."""

    def __init__(self, ctx: GpuContext) -> None:
        self.ctx = ctx
        self.fuse_pipe = ctx.pipeline(FUSE_SHADER, "fuse")
        self.fuse_from_frame_pipe = ctx.pipeline(FUSE_SHADER, "fuse_from_frame")
        self.blur_pipe = ctx.pipeline(BLUR_SHADER, "blur")
        self.sink = GpuSink(ctx)
        self.table_bits = min(TABLE_BITS, self.sink.bits)
        self._reused = _Reused(ctx, self.table_bits)
        self._params = ctx.uniform_buffer(np.zeros(4, dtype=np.uint32))
        self.gpu_bytes = 0
        """Bytes of the per-render tables and buffers held for the last call (the submap
        store apart; for the memory figure)."""

    def fuse(self, lists: TileLists, table: SubmapTable, offsets: NDArray[np.int64], wc: int
             ) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint16]]:
        """R and B of each listed tile, ``(m, 32, 32)`` each (row = dj, column = di), and the
        number of the submap each cell came from (``NO_WINNER`` where none did; meaningful
        only while the table holds fewer than ``NO_WINNER`` submaps).

        Tiles that ``lists.start_from`` marks start from the last frame (see
        :class:`~.tiles.FrameStart`): their lists hold only the entries of changed submaps."""
        m = lists.tiles.size
        if m == 0:
            empty = np.zeros((0, TILE, TILE), dtype=np.uint8)
            return empty, empty, np.zeros((0, TILE, TILE), dtype=np.uint16)
        start = lists.start_from
        if start is None or not start.from_frame.any():
            return self._fuse(lists, table, offsets, wc, None)
        if start.from_frame.all():
            return self._fuse(lists, table, offsets, wc, start)
        # one dispatch of each entry point
        r_t = np.empty((m, TILE, TILE), dtype=np.uint8)
        b_t = np.empty((m, TILE, TILE), dtype=np.uint8)
        w_t = np.empty((m, TILE, TILE), dtype=np.uint16)
        for part, from_frame in ((~start.from_frame, False), (start.from_frame, True)):
            one = lists.select(part)
            r_t[part], b_t[part], w_t[part] = self._fuse(
                one, table, offsets, wc, one.start_from if from_frame else None)
        return r_t, b_t, w_t

    def _fuse(self, lists: TileLists, table: SubmapTable, offsets: NDArray[np.int64], wc: int,
              start: FrameStart | None
              ) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint16]]:
        """One dispatch: every listed tile walks its whole list, or (``start``) every one
        starts from the last frame."""
        m = lists.tiles.size
        # entries of the listed tiles, gathered in job order, then the winners' lists of the
        # tiles that start from the last frame
        total = int(lists.count.sum())
        order = entry_order(lists.start, lists.count)
        w_total = 0 if start is None else int(start.w_count.sum())
        entries = np.empty((max(total + w_total, 1), 4), dtype=np.int32)
        if total:
            entries[:total, 0] = lists.sub[order]
            entries[:total, 1] = np.minimum(lists.lb[order], 2**31 - 1)
            entries[:total, 2] = lists.bu[order]
            entries[:total, 3] = lists.bv[order]
        jobs = np.zeros((m, 4), dtype=np.uint32)
        jobs[:, 0] = np.cumsum(lists.count) - lists.count
        jobs[:, 1] = lists.count
        if start is not None:
            w_order = entry_order(start.w_start, start.w_count)
            w = entries[total:total + w_total]
            w[:, 0] = start.w_sub[w_order]
            w[:, 1] = 0
            w[:, 2] = start.w_bu[w_order]
            w[:, 3] = start.w_bv[w_order]
            jobs[:, 2] = total + np.cumsum(start.w_count) - start.w_count
        ctx = self.ctx
        res = self._reused
        subs_tex = res.texture("subs", submap_texels(table, offsets))
        entries_tex = res.texture("entries", entries)
        jobs_buf = res.buffer("jobs", jobs.nbytes)
        out_bytes = m * TILE * TILE * 4
        out = res.buffer("out", out_bytes, readable=True)
        ctx.device.queue.write_buffer(jobs_buf, 0, jobs.tobytes())
        if start is not None:
            ctx.device.queue.write_buffer(out, 0, np.ascontiguousarray(
                start.words, dtype=np.uint32).tobytes())
        params = self._params
        ctx.device.queue.write_buffer(params, 0, np.array(
            [wc, m, self.sink.bits, self.table_bits], dtype=np.uint32).tobytes())
        pipe = self.fuse_pipe if start is None else self.fuse_from_frame_pipe
        group = res.bind_group(pipe, [subs_tex, entries_tex, jobs_buf, self.sink.texture, out,
                                      params])
        self.gpu_bytes = res.nbytes
        gy, gz = _job_groups(m)
        ctx.dispatch(pipe, group, (1, gy, gz))
        raw = ctx.device.queue.read_buffer(out, 0, out_bytes)
        # word row * 32 + column: R, B, then the winner (little-endian 16 bits)
        cells = np.frombuffer(raw, dtype=np.uint8).reshape(m, TILE, TILE, 4)
        winners = np.frombuffer(raw, dtype=np.uint16).reshape(m, TILE, TILE, 2)
        return cells[..., 0], cells[..., 1], winners[..., 1]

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
