"""The bodies of the fleet's messages, as pydantic v2 models that validate everything.

A model that constructs is a message every agent can apply without further checks: names are
valid key chunks, numbers are finite and in range, angles are wrapped to (-pi, pi], information
matrices are symmetric positive semi-definite, grids are bounded and their compressed channels
decompress to exactly ``width * height`` bytes (with the decompressed size checked *before*
anything is allocated, so a zstd bomb costs nothing). The same checks run when the runtime
builds a message and when the decoder receives one, so a bad message is caught where it is made.

Models are frozen (messages are values). Python callers may pass lists or NumPy arrays where a
tuple is declared; the wire decoder validates strictly (no string-to-number coercion).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from protocol import keys, trinary_ctx
from protocol.channels import (
    ZSTD_LEVEL,
    GridError,
    _check_declared,
    _decompress_channel,
    compress_bytes,
    compress_channel,
    compress_occupancy,
    raw_dictionary,
    unpack_trinary,
)
from protocol.submap import Submap, SubmapId

# --- bounds -----------------------------------------------------------------------------------

MAX_GRID_SIDE = 2048  # cells; 204.8 m at 10 cm, far more than a 4 m-travel submap needs
MAX_GRID_CELLS = MAX_GRID_SIDE * MAX_GRID_SIDE
# zstd's worst case for incompressible input is a few bytes per 128 KiB block over the input.
MAX_CHANNEL_BYTES = MAX_GRID_CELLS + MAX_GRID_CELLS // 64 + 4096
MAX_COORD = 1.0e7  # metres: fleet frames are UTM minus a datum, local frames are small
MAX_STAMP = 1.0e11  # seconds: unix time or simulated time, both far below this
MAX_REVISION = 2**63 - 1
MAX_INFORMATION = 1.0e12  # entries of an information matrix (1 / (1 um)^2)
MAX_RESOLUTION = 100.0  # metres per cell
MAX_DIGEST_ENTRIES = 100_000
_SYM_RTOL = 1e-9
_PSD_RTOL = 1e-9

# --- field types ------------------------------------------------------------------------------


def _wrap(theta: float) -> float:
    """Wrap to (-pi, pi], the convention of ``agent.geometry.wrap_angle``."""
    w = math.remainder(theta, 2.0 * math.pi)
    return math.pi if w <= -math.pi else w


def _check_pose(p: tuple[float, float, float]) -> tuple[float, float, float]:
    return (p[0], p[1], _wrap(p[2]))


def _check_submap_id(sid: SubmapId) -> SubmapId:
    keys.check_name(sid.robot, "robot")
    keys.check_seq(sid.seq, "submap seq")
    return SubmapId(sid.robot, sid.seq)


def _check_information(m: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    a = np.asarray(m, dtype=np.float64)
    scale = max(1.0, float(np.max(np.abs(a))))
    if float(np.max(np.abs(a - a.T))) > _SYM_RTOL * scale:
        raise ValueError(f"information matrix is not symmetric: {a.tolist()}")
    lowest = float(np.linalg.eigvalsh(a)[0])
    if lowest < -_PSD_RTOL * scale:
        raise ValueError(
            f"information matrix is not positive semi-definite (smallest eigenvalue {lowest:.3g})"
        )
    return m


Name = Annotated[str, AfterValidator(lambda s: keys.check_name(s, "name"))]
ConstraintIdStr = Annotated[
    str, AfterValidator(lambda s: keys.check_name(s, "constraint id", keys.MAX_ID_LEN))
]
Seq = Annotated[int, Field(ge=0, le=keys.MAX_SEQ)]
Revision = Annotated[int, Field(ge=0, le=MAX_REVISION)]
Stamp = Annotated[float, Field(ge=-MAX_STAMP, le=MAX_STAMP)]
Coord = Annotated[float, Field(ge=-MAX_COORD, le=MAX_COORD)]
Angle = Annotated[float, Field(ge=-1.0e3, le=1.0e3)]  # wrapped after validation
Pose = Annotated[tuple[Coord, Coord, Angle], AfterValidator(_check_pose)]
Point = tuple[Coord, Coord]
Side = Annotated[int, Field(ge=1, le=MAX_GRID_SIDE)]
Resolution = Annotated[float, Field(gt=0.0, le=MAX_RESOLUTION)]
InfoEntry = Annotated[float, Field(ge=-MAX_INFORMATION, le=MAX_INFORMATION)]
InfoRow = tuple[InfoEntry, InfoEntry, InfoEntry]
Information = Annotated[tuple[InfoRow, InfoRow, InfoRow], AfterValidator(_check_information)]
SubmapRef = Annotated[SubmapId, AfterValidator(_check_submap_id)]
ConstraintKind = Literal["odometry", "gps", "match", "operator"]


class Message(BaseModel):
    """Base of every body: frozen, no unknown fields, no NaN or infinity anywhere."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    #: the envelope ``kind`` string of this body
    KIND: ClassVar[str] = ""

    @property
    def revision_hint(self) -> int | None:
        """The revision the store keeps the highest of, when the body has one."""
        return getattr(self, "revision", None)


# --- submaps ----------------------------------------------------------------------------------


class SubmapMeta(Message):
    """What a submap is, without its cells: small, sent first, enough to add a graph node."""

    KIND: ClassVar[str] = "submap_meta"

    robot: Name
    seq: Seq
    revision: Revision
    opened: Stamp
    updated: Stamp
    width: Side
    height: Side
    resolution: Resolution
    origin: Point
    closed: bool = False

    @model_validator(mode="after")
    def _times_in_order(self) -> SubmapMeta:
        if self.updated < self.opened:
            raise ValueError(f"updated stamp {self.updated} precedes opened stamp {self.opened}")
        return self

    @property
    def id(self) -> SubmapId:
        return SubmapId(self.robot, self.seq)

    @classmethod
    def from_submap(cls, submap: Submap, opened: float) -> SubmapMeta:
        """The meta of ``submap``, opened at ``opened`` and last updated at ``submap.stamp``."""
        h, w = submap.shape
        return cls(robot=submap.id.robot, seq=submap.id.seq, revision=submap.revision,
                   opened=opened, updated=submap.stamp, width=w, height=h,
                   resolution=submap.resolution, origin=submap.origin, closed=submap.closed)


#: bytes of :attr:`GridBase.hash` (a mismatch check, not security: the envelope tag is that)
BASE_HASH_BYTES = 8


class GridBase(BaseModel):
    """What a delta grid's frames were compressed against: an earlier revision of the same
    submap the receiver should hold (see :mod:`protocol.grid_delta`).

    ``hash``: BLAKE2b of the dictionaries built from that revision, so a receiver holding a
    different grid under that revision number finds out before decompressing. ``level``: the
    zstd level of the sender's full grid, and ``tag``: the sender's signature over the full
    grid's envelope (64 bytes Ed25519, 32 a legacy HMAC tag; None in an insecure fleet), so a
    receiver can rebuild that exact envelope from the cells and store it - resync then serves
    full grids only."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    revision: Revision
    hash: Annotated[bytes, Field(min_length=BASE_HASH_BYTES, max_length=BASE_HASH_BYTES)]
    level: Annotated[int, Field(ge=-7, le=22)]
    tag: Annotated[bytes, Field(min_length=32, max_length=64)] | None = None


class SubmapGrid(Message):
    """A submap's cells: R (occupancy) and B (vertical cost) channels, each a zstd frame of
    ``height`` rows of ``width`` uint8 cells (rows grow with y, as in :class:`Submap`).

    ``packing`` says how the occupancy frame holds its cells: ``raw`` (one byte a cell; what
    grids without the field hold) or ``trinary2`` (four cells a byte, see
    :func:`pack_trinary`).

    ``base`` set makes it a *delta grid*: both frames were compressed with dictionaries built
    from an earlier revision (:class:`GridBase`), so its cells exist only once
    :func:`protocol.grid_delta.resolve` is given that revision. Validation checks the frames'
    declared sizes (a zstd bomb still costs nothing) and leaves the cells unread;
    :meth:`occupancy_array` and :meth:`to_submap` refuse a delta grid. Only live publications
    carry deltas; stores hold (and resync serves) full grids."""

    KIND: ClassVar[str] = "submap_grid"

    robot: Name
    seq: Seq
    revision: Revision
    stamp: Stamp
    closed: bool = False
    width: Side
    height: Side
    resolution: Resolution
    origin: Point
    occupancy: Annotated[bytes, Field(max_length=MAX_CHANNEL_BYTES)]
    vertical: Annotated[bytes, Field(max_length=MAX_CHANNEL_BYTES)]
    packing: Literal["raw", "trinary2", "trinary-ctx"] = "raw"
    base: GridBase | None = None

    _r: NDArray[np.uint8] | None = PrivateAttr(default=None)
    _b: NDArray[np.uint8] | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _channels_fit(self) -> SubmapGrid:
        n = self.width * self.height
        shape = (self.height, self.width)
        if self.base is not None:  # a delta: its cells need the base (protocol.grid_delta)
            _check_declared(self.occupancy, self.occupancy_bytes, "occupancy")
            _check_declared(self.vertical, n, "vertical")
            return self
        if self.packing == "trinary-ctx":
            self._r = trinary_ctx.decode(self.occupancy, self.height, self.width)
        elif self.packing == "trinary2":
            packed = _decompress_channel(self.occupancy, (n + 3) // 4, "occupancy")
            self._r = unpack_trinary(packed, n, "occupancy").reshape(shape)
        else:
            self._r = _decompress_channel(self.occupancy, n, "occupancy").reshape(shape)
        self._b = _decompress_channel(self.vertical, n, "vertical").reshape(shape)
        return self

    def __eq__(self, other: object) -> bool:
        # Equal fields (the compressed bytes included) mean equal cells; pydantic's own __eq__
        # would also compare the decompressed arrays, which NumPy cannot reduce to one bool.
        if not isinstance(other, SubmapGrid):
            return NotImplemented
        return all(getattr(self, f) == getattr(other, f) for f in type(self).model_fields)

    def __hash__(self) -> int:
        return hash((self.robot, self.seq, self.revision, self.occupancy, self.vertical))

    @property
    def id(self) -> SubmapId:
        return SubmapId(self.robot, self.seq)

    @property
    def is_delta(self) -> bool:
        """True when the frames need an earlier revision to decode (``base`` is set)."""
        return self.base is not None

    @property
    def occupancy_bytes(self) -> int:
        """Bytes the occupancy frame decompresses to (a quarter of the cells when packed; a
        ``trinary-ctx`` delta carries ``trinary2`` content, see :mod:`protocol.grid_delta`)."""
        n = self.width * self.height
        if self.packing == "trinary-ctx" and self.base is None:
            return trinary_ctx.content_bytes(n)
        return (n + 3) // 4 if self.packing != "raw" else n

    def _cells(self, arr: NDArray[np.uint8] | None) -> NDArray[np.uint8]:
        if arr is None:
            raise GridError(f"grid {self.robot}/{self.seq} revision {self.revision} is a delta "
                            f"against revision {self.base.revision if self.base else '?'}: "
                            "resolve it (protocol.grid_delta.resolve) before reading cells")
        return arr

    def occupancy_array(self) -> NDArray[np.uint8]:
        """The R channel, ``(height, width)`` uint8, read-only (decompressed once)."""
        return self._cells(self._r)

    def vertical_array(self) -> NDArray[np.uint8]:
        """The B channel, ``(height, width)`` uint8, read-only."""
        return self._cells(self._b)

    @classmethod
    def from_submap(cls, submap: Submap, level: int = ZSTD_LEVEL, pack: bool = True,
                    ctx: bool = False) -> SubmapGrid:
        """``pack=False`` always sends the occupancy raw (what older builds wrote); ``ctx=True``
        sends a trinary grid as the smaller of ``trinary-ctx`` and ``trinary2`` (off by
        default: its decoder costs every receiver far more CPU than the 9 % it saves on the
        wire, docs/protocol.md "Grid coding")."""
        h, w = submap.shape
        if pack:
            occupancy, packing = compress_occupancy(submap.occupancy, level)
            sorted_frame = trinary_ctx.encode(submap.occupancy, level) if ctx else None
            if sorted_frame is not None and len(sorted_frame) < len(occupancy):
                occupancy, packing = sorted_frame, "trinary-ctx"
        else:
            occupancy, packing = compress_channel(submap.occupancy, level), "raw"
        return cls(robot=submap.id.robot, seq=submap.id.seq, revision=submap.revision,
                   stamp=submap.stamp, closed=submap.closed, width=w, height=h,
                   resolution=submap.resolution, origin=submap.origin,
                   occupancy=occupancy, packing=packing,
                   vertical=compress_channel(submap.vertical, level))

    def to_submap(self) -> Submap:
        """A :class:`Submap` with its own (writable) copies of the channels."""
        return Submap(id=self.id, resolution=self.resolution,
                      origin=(self.origin[0], self.origin[1]),
                      occupancy=self.occupancy_array().copy(),
                      vertical=self.vertical_array().copy(),
                      stamp=self.stamp, closed=self.closed, revision=self.revision)


# --- constraints ------------------------------------------------------------------------------


def constraint_id(kind: str, frm: SubmapId, to: SubmapId | None = None) -> str:
    """The conventional id of a constraint: deterministic, so two agents that find the same
    match (or a robot that re-sends an odometry edge) name it alike and the graph holds it once.
    Operator constraints take ids chosen by the GCS instead."""
    tail = "" if to is None else f":{to.robot}:{to.seq}"
    return keys.check_name(f"{kind}:{frm.robot}:{frm.seq}{tail}", "constraint id",
                           keys.MAX_ID_LEN)


class Constraint(Message):
    """A measurement on the pose graph.

    Binary (``to`` given): ``z = inv(x_frm) (+) x_to``, information in the frame of ``frm``.
    Unary (``to`` None; gps, or an operator pinning a submap): ``z`` is ``frm``'s pose in the
    fleet frame. A newer ``revision`` replaces an older one; ``active=False`` retracts it.
    """

    KIND: ClassVar[str] = "constraint"

    id: ConstraintIdStr
    kind: ConstraintKind
    frm: SubmapRef
    to: SubmapRef | None = None
    z: Pose
    information: Information
    stamp: Stamp
    origin: Name  # the agent that made it
    revision: Revision = 0
    score: Annotated[float, Field(ge=-1.0e6, le=1.0e6)] | None = None
    active: bool = True

    @model_validator(mode="after")
    def _ends_fit_kind(self) -> Constraint:
        if self.kind in ("odometry", "match") and self.to is None:
            raise ValueError(f"a {self.kind} constraint needs both ends ('to' is missing)")
        if self.kind == "gps" and self.to is not None:
            raise ValueError("a gps constraint is a unary prior: 'to' must be None")
        if self.to is not None and self.to == self.frm:
            raise ValueError(f"constraint joins submap {self.frm} to itself")
        if self.kind == "odometry" and self.to is not None and self.to.robot != self.frm.robot:
            raise ValueError(
                f"odometry joins submaps of one robot, got {self.frm.robot} and {self.to.robot}"
            )
        return self

    @property
    def unary(self) -> bool:
        return self.to is None

    def z_array(self) -> NDArray[np.float64]:
        return np.asarray(self.z, dtype=np.float64)

    def information_array(self) -> NDArray[np.float64]:
        return np.asarray(self.information, dtype=np.float64)


# --- poses and lockdowns ----------------------------------------------------------------------


class RobotPose(Message):
    """Where a robot is now: its current submap and its pose in that submap's frame, and the
    global (fleet-frame) pose when the sender has an optimised estimate."""

    KIND: ClassVar[str] = "robot_pose"

    robot: Name
    submap_seq: Seq
    pose: Pose
    stamp: Stamp
    global_pose: Pose | None = None

    @property
    def submap(self) -> SubmapId:
        return SubmapId(self.robot, self.submap_seq)


class Lockdown(Message):
    """The master fixes submap ``(robot, seq)`` at ``pose`` in the fleet frame. A higher
    ``epoch`` supersedes a lower one for the same submap."""

    KIND: ClassVar[str] = "lockdown"

    robot: Name
    seq: Seq
    pose: Pose
    epoch: Revision
    stamp: Stamp

    @property
    def id(self) -> SubmapId:
        return SubmapId(self.robot, self.seq)

    @property
    def revision_hint(self) -> int:
        return self.epoch


class ConstraintSwitch(Message):
    """An operator turns constraint ``constraint`` off (``enabled=False``) or back on.

    Any constraint can be switched (a wrong loop closure, an operator's own): every agent stores
    the switch under ``operator/switches/<constraint>`` and leaves a disabled constraint out of
    its optimisation until a switch of higher ``revision`` enables it again. The switch may
    arrive before the constraint it names; it then applies when the constraint does."""

    KIND: ClassVar[str] = "constraint_switch"

    constraint: ConstraintIdStr
    enabled: bool
    revision: Revision
    stamp: Stamp


def revision_of(body: Message) -> int | None:
    """The revision the store orders versions of this body by (None: use the envelope seq)."""
    return body.revision_hint


def as_dict(body: Message) -> dict[str, Any]:
    """The body as plain Python values (tuples, bytes), what the envelope packs."""
    return body.model_dump(mode="python")


__all__ = [
    "MAX_GRID_SIDE", "MAX_GRID_CELLS", "MAX_DIGEST_ENTRIES", "GridError", "Message", "SubmapMeta",
    "SubmapGrid", "Constraint", "ConstraintSwitch", "RobotPose", "Lockdown", "constraint_id",
    "compress_channel", "revision_of", "as_dict", "ZSTD_LEVEL",
    "GridBase", "BASE_HASH_BYTES", "compress_bytes", "raw_dictionary",
]
