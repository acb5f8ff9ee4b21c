"""The Zenoh key-space of a magicmap fleet: builders, the one parser, and subscription patterns.

Every key the fleet uses is built and parsed here and nowhere else, so a typo cannot create a
second, silent key-space. Concrete keys (what a message is published under)::

    magicmap/<fleet>/robots/<robot>/submaps/<seq>/meta     SubmapMeta
    magicmap/<fleet>/robots/<robot>/submaps/<seq>/grid     SubmapGrid
    magicmap/<fleet>/robots/<robot>/constraints/<id>       Constraint (odometry, gps, match)
    magicmap/<fleet>/robots/<robot>/pose                   RobotPose
    magicmap/<fleet>/master/lockdowns/<robot>/<seq>        Lockdown
    magicmap/<fleet>/operator/constraints/<id>             Constraint (kind operator)
    magicmap/<fleet>/operator/switches/<constraint id>     ConstraintSwitch (off / on again)
    magicmap/<fleet>/agents/<agent>/map|graph|digest       queryables of every agent
    magicmap/<fleet>/agents/<agent>                        liveliness token

Names (fleet, robot, agent, constraint id) are single key chunks: 1 to 64 characters from
``A-Z a-z 0-9 _ - . :``. That excludes everything Zenoh gives meaning to (``/ * $ ? # @``),
whitespace and empty chunks, so a name can never widen a subscription or split a key.
Sequence numbers are decimal without leading zeros (``0``, ``17``; never ``017``), so that each
item has exactly one key and ``build(parse(key)) == key``.

Key expressions for subscriptions (``*`` one chunk, ``**`` any number of chunks) come from the
``*_all`` helpers; :func:`matches` evaluates one against a concrete key without Zenoh, for
tests, fault injection and the store.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

ROOT = "magicmap"
MAX_NAME_LEN = 64
MAX_ID_LEN = 160  # constraint ids name both ends: "match:<robot>:<seq>:<robot>:<seq>"
MAX_SEQ = 2**31 - 1  # submap sequence numbers; a robot opens one every few metres
MAX_KEY_LEN = 512

_NAME_RE = re.compile(r"[A-Za-z0-9_\-.:]+")
_SEQ_RE = re.compile(r"0|[1-9][0-9]{0,9}")


class InvalidKey(ValueError):
    """A name, sequence number or key that the key-space does not allow."""


class Kind(StrEnum):
    """What a concrete key names."""

    SUBMAP_META = "submap_meta"
    SUBMAP_GRID = "submap_grid"
    CONSTRAINT = "constraint"
    ROBOT_POSE = "robot_pose"
    LOCKDOWN = "lockdown"
    OPERATOR_CONSTRAINT = "operator_constraint"
    OPERATOR_SWITCH = "operator_switch"
    AGENT_MAP = "agent_map"
    AGENT_GRAPH = "agent_graph"
    AGENT_DIGEST = "agent_digest"
    AGENT_STATUS = "agent_status"
    AGENT_LIVELINESS = "agent_liveliness"


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A parsed concrete key: its kind and the fields its chunks carry (None where absent)."""

    kind: Kind
    fleet: str
    robot: str | None = None
    seq: int | None = None
    id: str | None = None
    agent: str | None = None

    def build(self) -> str:
        """The key this was parsed from (keys are canonical, so this is exact)."""
        return build(self)


# --- validation -------------------------------------------------------------------------------


def check_name(name: object, what: str = "name", max_len: int = MAX_NAME_LEN) -> str:
    """Return ``name`` if it is a valid key chunk of at most ``max_len`` characters, else raise
    :class:`InvalidKey` saying why."""
    if not isinstance(name, str):
        raise InvalidKey(f"{what} must be a string, got {type(name).__name__}")
    if len(name) > max_len or not _NAME_RE.fullmatch(name):
        if not name:
            why = "is empty"
        elif len(name) > max_len:
            why = f"is longer than {max_len} characters"
        else:
            bad = sorted({c for c in name if not _NAME_RE.fullmatch(c)})
            why = f"contains {''.join(bad)!r} (allowed: letters, digits, _ - . :)"
        raise InvalidKey(f"{what} {name[:80]!r} {why}")
    return name


def check_seq(seq: object, what: str = "seq") -> int:
    """Return ``seq`` if it is an int in ``[0, MAX_SEQ]`` (bools are not numbers here)."""
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise InvalidKey(f"{what} must be an int, got {type(seq).__name__}")
    if not 0 <= seq <= MAX_SEQ:
        raise InvalidKey(f"{what} {seq} is outside [0, {MAX_SEQ}]")
    return seq


def _parse_seq(chunk: str, key: str) -> int:
    if not _SEQ_RE.fullmatch(chunk):
        raise InvalidKey(f"key {key[:200]!r}: {chunk[:40]!r} is not a canonical sequence number")
    return check_seq(int(chunk), "seq")


# --- builders ---------------------------------------------------------------------------------


def fleet_prefix(fleet: str) -> str:
    """``magicmap/<fleet>/``: a string prefix (for the store) of everything the fleet holds."""
    return f"{ROOT}/{check_name(fleet, 'fleet')}/"


def robot_prefix(fleet: str, robot: str) -> str:
    """``magicmap/<fleet>/robots/<robot>/``: string prefix of one robot's items."""
    return f"{fleet_prefix(fleet)}robots/{check_name(robot, 'robot')}/"


def _submap(fleet: str, robot: str, seq: int, leaf: str) -> str:
    return f"{robot_prefix(fleet, robot)}submaps/{check_seq(seq)}/{leaf}"


def submap_meta(fleet: str, robot: str, seq: int) -> str:
    return _submap(fleet, robot, seq, "meta")


def submap_grid(fleet: str, robot: str, seq: int) -> str:
    return _submap(fleet, robot, seq, "grid")


def constraint(fleet: str, robot: str, constraint_id: str) -> str:
    """Key of a robot-side constraint (odometry, gps, match), filed under ``frm``'s robot."""
    cid = check_name(constraint_id, "constraint id", MAX_ID_LEN)
    return f"{robot_prefix(fleet, robot)}constraints/{cid}"


def robot_pose(fleet: str, robot: str) -> str:
    return f"{robot_prefix(fleet, robot)}pose"


def lockdown(fleet: str, robot: str, seq: int) -> str:
    return f"{fleet_prefix(fleet)}master/lockdowns/{check_name(robot, 'robot')}/{check_seq(seq)}"


def operator_constraint(fleet: str, constraint_id: str) -> str:
    cid = check_name(constraint_id, "constraint id", MAX_ID_LEN)
    return f"{fleet_prefix(fleet)}operator/constraints/{cid}"


def operator_switch(fleet: str, constraint_id: str) -> str:
    cid = check_name(constraint_id, "constraint id", MAX_ID_LEN)
    return f"{fleet_prefix(fleet)}operator/switches/{cid}"


def agent_liveliness(fleet: str, agent: str) -> str:
    return f"{fleet_prefix(fleet)}agents/{check_name(agent, 'agent')}"


def agent_map(fleet: str, agent: str) -> str:
    return f"{agent_liveliness(fleet, agent)}/map"


def agent_graph(fleet: str, agent: str) -> str:
    return f"{agent_liveliness(fleet, agent)}/graph"


def agent_digest(fleet: str, agent: str) -> str:
    return f"{agent_liveliness(fleet, agent)}/digest"


def agent_status(fleet: str, agent: str) -> str:
    """Queryable: the agent's own figures (traffic, store, cycle times) for the console."""
    return f"{agent_liveliness(fleet, agent)}/status"


def build(parsed: ParsedKey) -> str:
    """The key for a :class:`ParsedKey` (inverse of :func:`parse`)."""
    k, f = parsed.kind, parsed.fleet
    if k is Kind.SUBMAP_META:
        return submap_meta(f, parsed.robot, parsed.seq)  # type: ignore[arg-type]
    if k is Kind.SUBMAP_GRID:
        return submap_grid(f, parsed.robot, parsed.seq)  # type: ignore[arg-type]
    if k is Kind.CONSTRAINT:
        return constraint(f, parsed.robot, parsed.id)  # type: ignore[arg-type]
    if k is Kind.ROBOT_POSE:
        return robot_pose(f, parsed.robot)  # type: ignore[arg-type]
    if k is Kind.LOCKDOWN:
        return lockdown(f, parsed.robot, parsed.seq)  # type: ignore[arg-type]
    if k is Kind.OPERATOR_CONSTRAINT:
        return operator_constraint(f, parsed.id)  # type: ignore[arg-type]
    if k is Kind.OPERATOR_SWITCH:
        return operator_switch(f, parsed.id)  # type: ignore[arg-type]
    if k is Kind.AGENT_LIVELINESS:
        return agent_liveliness(f, parsed.agent)  # type: ignore[arg-type]
    if k is Kind.AGENT_MAP:
        return agent_map(f, parsed.agent)  # type: ignore[arg-type]
    if k is Kind.AGENT_GRAPH:
        return agent_graph(f, parsed.agent)  # type: ignore[arg-type]
    if k is Kind.AGENT_DIGEST:
        return agent_digest(f, parsed.agent)  # type: ignore[arg-type]
    if k is Kind.AGENT_STATUS:
        return agent_status(f, parsed.agent)  # type: ignore[arg-type]
    raise InvalidKey(f"unknown key kind {k!r}")


# --- the parser -------------------------------------------------------------------------------

_AGENT_LEAVES = {"map": Kind.AGENT_MAP, "graph": Kind.AGENT_GRAPH, "digest": Kind.AGENT_DIGEST,
                 "status": Kind.AGENT_STATUS}


def parse(key: object) -> ParsedKey:
    """Parse a concrete key of the key-space; raise :class:`InvalidKey` naming what is wrong."""
    if not isinstance(key, str):
        raise InvalidKey(f"key must be a string, got {type(key).__name__}")
    if len(key) > MAX_KEY_LEN:
        raise InvalidKey(f"key is {len(key)} characters long, more than {MAX_KEY_LEN}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise InvalidKey(f"key {key[:200]!r} does not start with '{ROOT}/<fleet>/'")
    fleet = check_name(parts[1], "fleet")
    rest = parts[2:]
    for chunk in rest:
        check_name(chunk, f"chunk of key {key[:200]!r}", MAX_ID_LEN)
    n = len(rest)
    head = rest[0]
    if n >= 2 and head in ("robots", "agents"):
        check_name(rest[1], head[:-1])
    if head == "master" and n == 4:
        check_name(rest[2], "robot")
    if head == "robots" and n >= 3:
        robot = rest[1]
        if n == 3 and rest[2] == "pose":
            return ParsedKey(Kind.ROBOT_POSE, fleet, robot=robot)
        if n == 4 and rest[2] == "constraints":
            return ParsedKey(Kind.CONSTRAINT, fleet, robot=robot, id=rest[3])
        if n == 5 and rest[2] == "submaps" and rest[4] in ("meta", "grid"):
            kind = Kind.SUBMAP_META if rest[4] == "meta" else Kind.SUBMAP_GRID
            return ParsedKey(kind, fleet, robot=robot, seq=_parse_seq(rest[3], key))
    elif head == "master" and n == 4 and rest[1] == "lockdowns":
        return ParsedKey(Kind.LOCKDOWN, fleet, robot=rest[2], seq=_parse_seq(rest[3], key))
    elif head == "operator" and n == 3 and rest[1] == "constraints":
        return ParsedKey(Kind.OPERATOR_CONSTRAINT, fleet, id=rest[2])
    elif head == "operator" and n == 3 and rest[1] == "switches":
        return ParsedKey(Kind.OPERATOR_SWITCH, fleet, id=rest[2])
    elif head == "agents":
        if n == 2:
            return ParsedKey(Kind.AGENT_LIVELINESS, fleet, agent=rest[1])
        if n == 3 and rest[2] in _AGENT_LEAVES:
            return ParsedKey(_AGENT_LEAVES[rest[2]], fleet, agent=rest[1])
    raise InvalidKey(f"key {key[:200]!r} is not part of the magicmap key-space")


def check_key(key: object) -> str:
    """Return ``key`` if it parses (a concrete key of the key-space), else raise."""
    parse(key)
    return key  # type: ignore[return-value]


# --- key expressions for subscriptions ---------------------------------------------------------


def _name_or_star(name: str | None, what: str) -> str:
    return "*" if name is None else check_name(name, what)


def fleet_all(fleet: str) -> str:
    """``magicmap/<fleet>/**``: everything in the fleet."""
    return f"{ROOT}/{check_name(fleet, 'fleet')}/**"


def robot_all(fleet: str, robot: str | None = None) -> str:
    """Everything a robot (or, with ``robot=None``, every robot) publishes."""
    return f"{ROOT}/{check_name(fleet, 'fleet')}/robots/{_name_or_star(robot, 'robot')}/**"


def submap_meta_all(fleet: str, robot: str | None = None) -> str:
    f, r = check_name(fleet, "fleet"), _name_or_star(robot, "robot")
    return f"{ROOT}/{f}/robots/{r}/submaps/*/meta"


def submap_grid_all(fleet: str, robot: str | None = None) -> str:
    f, r = check_name(fleet, "fleet"), _name_or_star(robot, "robot")
    return f"{ROOT}/{f}/robots/{r}/submaps/*/grid"


def submaps_all(fleet: str, robot: str | None = None) -> str:
    """Metas and grids of one robot's (or every robot's) submaps."""
    f, r = check_name(fleet, "fleet"), _name_or_star(robot, "robot")
    return f"{ROOT}/{f}/robots/{r}/submaps/**"


def constraint_all(fleet: str, robot: str | None = None) -> str:
    f, r = check_name(fleet, "fleet"), _name_or_star(robot, "robot")
    return f"{ROOT}/{f}/robots/{r}/constraints/*"


def robot_pose_all(fleet: str) -> str:
    return f"{ROOT}/{check_name(fleet, 'fleet')}/robots/*/pose"


def lockdown_all(fleet: str, robot: str | None = None) -> str:
    f, r = check_name(fleet, "fleet"), _name_or_star(robot, "robot")
    return f"{ROOT}/{f}/master/lockdowns/{r}/*"


def operator_constraint_all(fleet: str) -> str:
    return f"{ROOT}/{check_name(fleet, 'fleet')}/operator/constraints/*"


def operator_switch_all(fleet: str) -> str:
    return f"{ROOT}/{check_name(fleet, 'fleet')}/operator/switches/*"


def agent_liveliness_all(fleet: str) -> str:
    """Liveliness tokens of every agent (use with ``session.liveliness().declare_subscriber``)."""
    return f"{ROOT}/{check_name(fleet, 'fleet')}/agents/*"


def agent_digest_all(fleet: str) -> str:
    """Every agent's digest queryable (``session.get`` this to ask the whole fleet)."""
    return f"{ROOT}/{check_name(fleet, 'fleet')}/agents/*/digest"


def matches(key_expr: str, key: str) -> bool:
    """True when concrete ``key`` is in ``key_expr`` (``*`` = one chunk, ``**`` = zero or more
    chunks), the subset of Zenoh's semantics this key-space uses."""
    pattern = key_expr.split("/")
    chunks = key.split("/")
    # Dynamic programming over (pattern position, chunk position): linear in their product,
    # so a hostile pattern of many ``**`` cannot blow up like naive backtracking.
    reach = [False] * (len(chunks) + 1)
    reach[0] = True
    for p in pattern:
        nxt = [False] * (len(chunks) + 1)
        if p == "**":
            seen = False
            for i in range(len(chunks) + 1):
                seen = seen or reach[i]
                nxt[i] = seen
        else:
            for i in range(len(chunks)):
                if reach[i] and (p == "*" or p == chunks[i]):
                    nxt[i + 1] = True
        reach = nxt
    return reach[len(chunks)]


__all__ = [
    "ROOT", "MAX_NAME_LEN", "MAX_ID_LEN", "MAX_SEQ", "MAX_KEY_LEN",
    "InvalidKey", "Kind", "ParsedKey",
    "check_name", "check_seq", "check_key", "parse", "build",
    "fleet_prefix", "robot_prefix",
    "submap_meta", "submap_grid", "constraint", "robot_pose", "lockdown", "operator_constraint",
    "operator_switch", "agent_liveliness", "agent_map", "agent_graph", "agent_digest",
    "agent_status",
    "fleet_all", "robot_all", "submap_meta_all", "submap_grid_all", "submaps_all",
    "constraint_all", "robot_pose_all", "lockdown_all", "operator_constraint_all",
    "operator_switch_all",    "agent_liveliness_all", "agent_digest_all", "matches",
]
