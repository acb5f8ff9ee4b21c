"""The process-wide wgpu device and its cache of compute pipelines.

Creating a wgpu device or a compute pipeline is slow (tens to hundreds of milliseconds on
lavapipe), so both are made once per process and reused by every kernel call.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import shaders

log = logging.getLogger(__name__)

_lock = threading.Lock()
_context: GpuContext | None = None
_probed = False


@dataclass
class GpuContext:
    """A wgpu device with helpers for the buffer and dispatch patterns the kernels share."""

    device: Any
    adapter_info: dict[str, Any]
    _pipelines: dict[tuple[str, str], Any] = field(default_factory=dict)
    _modules: dict[str, Any] = field(default_factory=dict)

    @property
    def description(self) -> str:
        info = self.adapter_info
        return f"{info.get('device', '?')} ({info.get('adapter_type', '?')}, " \
               f"{info.get('backend_type', '?')})"

    @property
    def is_cpu(self) -> bool:
        """True on a software rasteriser such as lavapipe."""
        return str(self.adapter_info.get("adapter_type", "")).lower() == "cpu"

    @property
    def max_storage_binding(self) -> int:
        return int(self.device.limits["max-storage-buffer-binding-size"])

    def shader_module(self, name: str) -> Any:
        with _lock:
            if name not in self._modules:
                self._modules[name] = self.device.create_shader_module(
                    label=name, code=shaders.load(name)
                )
            return self._modules[name]

    def pipeline(self, shader_name: str, entry_point: str = "main") -> Any:
        """The compute pipeline for ``entry_point`` of ``shader_name``, created on first use."""
        key = (shader_name, entry_point)
        pipe = self._pipelines.get(key)
        if pipe is None:
            module = self.shader_module(shader_name)
            with _lock:
                pipe = self._pipelines.get(key)
                if pipe is None:
                    pipe = self.device.create_compute_pipeline(
                        label=f"{shader_name}:{entry_point}",
                        layout="auto",
                        compute={"module": module, "entry_point": entry_point},
                    )
                    self._pipelines[key] = pipe
        return pipe

    def storage_buffer(self, data: np.ndarray | None = None, size: int | None = None,
                       readable: bool = False) -> Any:
        """A storage buffer holding ``data`` (or ``size`` zeroed bytes); ``readable`` adds
        COPY_SRC so results can be read back."""
        import wgpu

        usage = wgpu.BufferUsage.STORAGE | wgpu.BufferUsage.COPY_DST
        if readable:
            usage |= wgpu.BufferUsage.COPY_SRC
        if data is not None:
            arr = np.ascontiguousarray(data)
            nbytes = max(arr.nbytes, 4)
            buf = self.device.create_buffer(size=_align4(nbytes), usage=usage)
            if arr.nbytes:
                self.device.queue.write_buffer(buf, 0, arr.tobytes())
            return buf
        if size is None:
            raise ValueError("storage_buffer needs data or size")
        return self.device.create_buffer(size=_align4(max(size, 4)), usage=usage)

    def uniform_buffer(self, data: np.ndarray | bytes) -> Any:
        import wgpu

        raw = data if isinstance(data, bytes) else np.ascontiguousarray(data).tobytes()
        padded = raw + b"\0" * (-len(raw) % 16)
        buf = self.device.create_buffer(
            size=max(len(padded), 16), usage=wgpu.BufferUsage.UNIFORM | wgpu.BufferUsage.COPY_DST
        )
        self.device.queue.write_buffer(buf, 0, padded)
        return buf

    def bind_group(self, pipeline: Any, buffers: Mapping[int, Any], group: int = 0) -> Any:
        entries = [
            {"binding": b, "resource": {"buffer": buf, "offset": 0, "size": buf.size}}
            for b, buf in sorted(buffers.items())
        ]
        return self.device.create_bind_group(
            layout=pipeline.get_bind_group_layout(group), entries=entries
        )

    def dispatch(self, pipeline: Any, bind_group: Any,
                 workgroups: tuple[int, int, int]) -> None:
        """Record and submit one compute pass."""
        encoder = self.device.create_command_encoder()
        cpass = encoder.begin_compute_pass()
        cpass.set_pipeline(pipeline)
        cpass.set_bind_group(0, bind_group)
        cpass.dispatch_workgroups(*workgroups)
        cpass.end()
        self.device.queue.submit([encoder.finish()])

    def read(self, buffer: Any, dtype: np.dtype | type, count: int | None = None) -> np.ndarray:
        """Copy a buffer back to the host as a NumPy array (one readback per result)."""
        raw = self.device.queue.read_buffer(buffer)
        arr = np.frombuffer(raw, dtype=dtype)
        return arr if count is None else arr[:count]


def _align4(n: int) -> int:
    return (n + 3) & ~3


def gpu_available() -> bool:
    return get_context() is not None


def get_context() -> GpuContext | None:
    """The process's GPU context, created on first call; ``None`` when there is no adapter."""
    global _context, _probed
    if _probed:
        return _context
    with _lock:
        if _probed:
            return _context
        try:
            _context = _open_context()
        finally:
            # set last: a thread that sees it set outside the lock reads the finished result
            _probed = True
        return _context


def _open_context() -> GpuContext | None:
    if os.environ.get("MAGICMAP_GPU", "").lower() in {"off", "0", "no", "numpy"}:
        log.warning("GPU disabled by MAGICMAP_GPU; using the NumPy paths")
        return None
    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
    try:
        import wgpu

        adapter = wgpu.gpu.request_adapter_sync(power_preference="high-performance")
        if adapter is None:
            raise RuntimeError("no wgpu adapter")
        limits = adapter.limits
        wanted = {
            k: limits[k]
            for k in (
                "max-storage-buffer-binding-size",
                "max-buffer-size",
                "max-compute-workgroup-storage-size",
                "max-compute-invocations-per-workgroup",
                "max-storage-buffers-per-shader-stage",
            )
            if k in limits
        }
        device = adapter.request_device_sync(required_limits=wanted)
        info = dict(adapter.info)
    except Exception as exc:  # noqa: BLE001 - any failure means "no GPU", said once
        log.warning("no usable GPU adapter (%s); using the NumPy paths", exc)
        return None
    context = GpuContext(device=device, adapter_info=info)
    log.info("GPU: %s", context.description)
    return context
