"""One wgpu device per process, shaders from the ``shaders`` package, pipelines created once.

Use ``get_context()``: it returns a :class:`GpuContext`, or ``None`` when no adapter exists (the
caller then takes its NumPy path; the absence is logged once per process). Set
``MAGICMAP_GPU=off`` to force the NumPy paths.
"""

from agent.gpu.device import GpuContext, get_context, gpu_available

__all__ = ["GpuContext", "get_context", "gpu_available"]
