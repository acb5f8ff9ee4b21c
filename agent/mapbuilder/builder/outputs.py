"""Map files users can load: PNG for people, ROS map_server PGM + YAML, NPZ raw arrays.

PNG is written with zlib alone (no imaging library): 8-bit grey, or RGB when overlays are
drawn. Images put north (+y) up, so their rows are the map's rows reversed.
"""

from __future__ import annotations

import re
import struct
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.global_map import GlobalMap
from protocol.submap import FREE_THRESHOLD, OCCUPIED_THRESHOLD

GRAPH_BLUE = (40, 90, 255)
TRAJECTORY_COLOURS = [(230, 25, 75), (60, 180, 75), (245, 130, 48), (145, 30, 180),
                      (70, 240, 240), (240, 50, 230), (128, 128, 0), (0, 128, 128)]

# map_saver's trinary values and thresholds
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196


# ----------------------------------------------------------------------------- PNG
def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + \
        struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: NDArray[np.uint8], level: int = 6) -> bytes:
    """PNG bytes of a ``(h, w)`` grey or ``(h, w, 3)`` RGB uint8 image (first row on top);
    ``level``: zlib's, 1 (fastest) to 9."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or \
            (image.ndim == 3 and image.shape[2] != 3) or image.size == 0:
        raise ValueError(f"encode_png: need a non-empty (h, w) or (h, w, 3) uint8 image, got "
                         f"{image.dtype} {image.shape}")
    h, w = image.shape[:2]
    colour = 2 if image.ndim == 3 else 0
    rows = np.ascontiguousarray(image).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1)  # filter 0 per row
    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + \
        _chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + _chunk(b"IEND", b"")


def decode_png(data: bytes) -> NDArray[np.uint8]:
    """Decode the PNGs :func:`encode_png` writes (8-bit grey/RGB, filter 0); for tests/tools."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("decode_png: not a PNG file")
    pos, idat, hdr = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        if zlib.crc32(kind + body) & 0xFFFFFFFF != struct.unpack(">I", data[pos + 8 + n:
                                                                          pos + 12 + n])[0]:
            raise ValueError(f"decode_png: bad CRC in chunk {kind!r}")
        if kind == b"IHDR":
            hdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    if hdr is None:
        raise ValueError("decode_png: no IHDR chunk")
    w, h, depth, colour = hdr[0], hdr[1], hdr[2], hdr[3]
    channels = {0: 1, 2: 3}.get(colour)
    if depth != 8 or channels is None:
        raise ValueError(f"decode_png: only 8-bit grey/RGB is supported (depth {depth}, "
                         f"colour type {colour})")
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * channels)
    if np.any(raw[:, 0] != 0):
        raise ValueError("decode_png: only filter type 0 is supported")
    img = raw[:, 1:]
    return img.reshape(h, w, 3) if channels == 3 else img.copy()


def map_image(gmap: GlobalMap) -> NDArray[np.uint8]:
    """Grey picture of R, north up: free white, unknown mid-grey, occupied black (``255 - R``)."""
    return (255 - gmap.r)[::-1].copy()


def _world_to_pixel(gmap: GlobalMap, xy: NDArray[np.float64]) -> NDArray[np.int64]:
    col = np.floor((xy[..., 0] - gmap.origin[0]) / gmap.resolution).astype(np.int64)
    row = np.floor((xy[..., 1] - gmap.origin[1]) / gmap.resolution).astype(np.int64)
    return np.stack([gmap.shape[0] - 1 - row, col], axis=-1)  # image row, column


def draw_polylines(image: NDArray[np.uint8], gmap: GlobalMap,
                   segments: NDArray[np.float64], colour: tuple[int, int, int],
                   thickness: int = 1) -> None:
    """Draw world-frame segments ``(n, 2, 2)`` into an RGB image in place (vectorised)."""
    segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if segments.size == 0:
        return
    length = np.hypot(*(segments[:, 1] - segments[:, 0]).T) / gmap.resolution
    steps = int(min(max(2, np.ceil(length.max()) * 2 + 1), 20000))
    t = np.linspace(0.0, 1.0, steps)[None, :, None]
    pts = segments[:, 0, None, :] + t * (segments[:, 1] - segments[:, 0])[:, None, :]
    pix = _world_to_pixel(gmap, pts.reshape(-1, 2))
    h, w = image.shape[:2]
    for dr in range(-(thickness // 2), thickness - thickness // 2):
        for dc in range(-(thickness // 2), thickness - thickness // 2):
            r, c = pix[:, 0] + dr, pix[:, 1] + dc
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            image[r[ok], c[ok]] = colour


def png_bytes(gmap: GlobalMap,
              graph_edges: Iterable[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None,
              trajectories: Mapping[str, NDArray[np.float64]] | None = None) -> bytes:
    """The PNG :func:`write_png` writes, as bytes (for a map queryable's reply)."""
    grey = map_image(gmap)
    edges = [] if graph_edges is None else list(graph_edges)
    if not edges and not trajectories:
        return encode_png(grey)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    if edges:
        seg = np.array([[np.asarray(a, float)[:2], np.asarray(b, float)[:2]] for a, b in edges])
        draw_polylines(img, gmap, seg, GRAPH_BLUE)
    for i, (_, pts) in enumerate(sorted((trajectories or {}).items())):
        p = np.asarray(pts, dtype=np.float64)[:, :2]
        if len(p) >= 2:
            draw_polylines(img, gmap, np.stack([p[:-1], p[1:]], axis=1),
                           TRAJECTORY_COLOURS[i % len(TRAJECTORY_COLOURS)], thickness=2)
    return encode_png(img)


def region_png(gmap: GlobalMap, bounds: tuple[float, float, float, float] | None = None,
               channel: str = "r", resolution: float | None = None) -> bytes:
    """One channel of a region as a north-up grey PNG (see :meth:`GlobalMap.extract`): R as
    people read it (free white, occupied black), G and B as their raw cost values."""
    arr, _, _ = gmap.extract(bounds, channel, resolution)
    return encode_png(((255 - arr) if channel == "r" else arr)[::-1].copy())


def write_png(gmap: GlobalMap, path: str | Path,
              graph_edges: Iterable[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None,
              trajectories: Mapping[str, NDArray[np.float64]] | None = None) -> Path:
    """Write the map for people. ``graph_edges``: pairs of poses (or xy) of constrained
    submaps, drawn in blue like the paper's figure 5; ``trajectories``: name -> ``(n, 2+)``
    world points, one colour each."""
    path = Path(path)
    path.write_bytes(png_bytes(gmap, graph_edges, trajectories))
    return path


# ----------------------------------------------------------------------------- ROS map_server
def map_server_bytes(gmap: GlobalMap, image_name: str = "map.pgm") -> tuple[bytes, str]:
    """The PGM bytes and YAML text ROS ``map_saver`` would write for ``gmap`` (trinary values
    0 / 254 / 205, ``occupied_thresh`` 0.65, ``free_thresh`` 0.196, origin = lower-left cell);
    the YAML names the image ``image_name``."""
    pix = np.full(gmap.shape, PGM_UNKNOWN, dtype=np.uint8)
    pix[gmap.r < FREE_THRESHOLD] = PGM_FREE
    pix[gmap.r > OCCUPIED_THRESHOLD] = PGM_OCCUPIED
    h, w = gmap.shape
    pgm = (f"P5\n# magicmap global map, {gmap.resolution} m/cell\n{w} {h}\n255\n"
           .encode("ascii") + pix[::-1].tobytes())
    yaml = (
        f"image: {image_name}\n"
        f"mode: trinary\n"
        f"resolution: {gmap.resolution!r}\n"
        f"origin: [{gmap.origin[0]!r}, {gmap.origin[1]!r}, 0.0]\n"
        f"negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
    )
    return pgm, yaml


def write_map_server(gmap: GlobalMap, path: str | Path) -> tuple[Path, Path]:
    """Write ``<path>.pgm`` and ``<path>.yaml`` as ROS ``map_saver`` does
    (see :func:`map_server_bytes`)."""
    base = Path(path)
    if base.suffix in (".pgm", ".yaml"):
        base = base.with_suffix("")
    pgm, yaml = base.with_suffix(".pgm"), base.with_suffix(".yaml")
    pgm_bytes, yaml_text = map_server_bytes(gmap, pgm.name)
    pgm.write_bytes(pgm_bytes)
    yaml.write_text(yaml_text)
    return pgm, yaml


#: the largest PGM the reader accepts (cells), and the most header bytes it reads
MAX_PGM_CELLS = 1 << 28
_SEP = rb"(?:\s|#[^\n]*\n)+"  # one whitespace byte or one comment per step: no backtracking blow-up
_PGM_HEADER = re.compile(rb"P5" + _SEP + rb"(\d{1,9})" + _SEP + rb"(\d{1,9})" + _SEP
                         + rb"(\d{1,5})\s")


def parse_pgm(data: bytes, where: str = "PGM") -> NDArray[np.uint8]:
    """The pixels of a binary 8-bit PGM (P5, maxval 255; ``#`` comments in the header).

    Anything else - another format, a truncated header or raster, sides over
    :data:`MAX_PGM_CELLS` - raises ``ValueError`` saying where and why; no input makes it
    loop or allocate more than the file's own size."""
    m = _PGM_HEADER.match(data[:4096])
    if m is None:
        if not data.startswith(b"P5"):
            raise ValueError(f"{where}: only binary 8-bit PGM (P5, maxval 255) is supported")
        raise ValueError(f"{where}: truncated or malformed PGM header")
    w, h, maxval = (int(v) for v in m.groups())
    if maxval != 255:
        raise ValueError(f"{where}: only binary 8-bit PGM (P5, maxval 255) is supported")
    if not (0 < w and 0 < h and w * h <= MAX_PGM_CELLS):
        raise ValueError(f"{where}: size {w} x {h} is outside 1..{MAX_PGM_CELLS} cells")
    start = m.end()
    pix = np.frombuffer(data, np.uint8, count=min(w * h, max(0, len(data) - start)),
                        offset=min(start, len(data)))
    if pix.size != w * h:
        raise ValueError(f"{where}: truncated: {pix.size} of {w * h} pixels")
    return pix.reshape(h, w)


def _read_pgm(path: Path) -> NDArray[np.uint8]:
    size = path.stat().st_size
    if size > MAX_PGM_CELLS + 4096:
        raise ValueError(f"{path}: {size} bytes is larger than any PGM this reads")
    return parse_pgm(path.read_bytes(), str(path))


def read_map_server(yaml_path: str | Path) -> tuple[NDArray[np.int8], dict]:
    """Load a map_server pair the way ``map_server`` does: ``(data, meta)`` with ``data`` the
    OccupancyGrid values (``[row from the bottom, col]``: 100 occupied, 0 free, -1 unknown)."""
    yaml_path = Path(yaml_path)
    meta: dict = {}
    for n, line in enumerate(yaml_path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if ":" not in line:
            raise ValueError(f"{yaml_path}:{n}: expected 'key: value', got {line!r}")
        key, value = (s.strip() for s in line.split(":", 1))
        if value.startswith("["):
            meta[key] = [float(v) for v in value.strip("[]").split(",")]
        elif key in ("image", "mode"):
            meta[key] = value
        else:
            meta[key] = float(value)
    for key in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"):
        if key not in meta:
            raise ValueError(f"{yaml_path}: missing {key!r}")
    pix = _read_pgm(yaml_path.parent / meta["image"]).astype(np.float64)
    occ = pix / 255.0 if meta["negate"] else (255.0 - pix) / 255.0
    data = np.full(pix.shape, -1, dtype=np.int8)
    mode = meta.get("mode", "trinary")
    if mode != "trinary":
        raise ValueError(f"{yaml_path}: mode {mode!r}: only trinary is read here")
    data[occ > meta["occupied_thresh"]] = 100
    data[occ < meta["free_thresh"]] = 0
    return data[::-1].copy(), meta


# ----------------------------------------------------------------------------- NPZ
def write_npz(gmap: GlobalMap, path: str | Path) -> Path:
    """Raw R, G, B with the georeference: ``origin`` (fleet frame, m, lower-left corner of
    cell [0, 0]), ``resolution``, ``datum`` (UTM easting/northing of the fleet frame's origin,
    NaN when unknown), and ``rows_grow_with_y`` = True."""
    path = Path(path)
    datum = gmap.datum if gmap.datum is not None else (np.nan, np.nan)
    with path.open("wb") as fh:
        np.savez_compressed(fh, r=gmap.r, g=gmap.g, b=gmap.b,
                            origin=np.array(gmap.origin), resolution=np.array(gmap.resolution),
                            datum=np.array(datum, dtype=np.float64),
                            windowed=np.array(gmap.windowed), rows_grow_with_y=np.array(True))
    return path


def read_npz(path: str | Path) -> GlobalMap:
    with np.load(Path(path)) as z:
        datum = tuple(float(v) for v in z["datum"])
        return GlobalMap(r=z["r"], g=z["g"], b=z["b"],
                         origin=(float(z["origin"][0]), float(z["origin"][1])),
                         resolution=float(z["resolution"]),
                         datum=None if np.isnan(datum[0]) else datum,  # type: ignore[arg-type]
                         windowed=bool(z["windowed"]))
