"""Agent configuration: one TOML file per host, validated with pydantic.

A host's config says who the agent is (fleet, id, role, master flag), where its sensor readings
come from (the simulator, a CARMEN log, or nothing for the GCS), how it reaches the fleet over
Zenoh, how many bits per second it may send, how often the mapbuilder cycle runs, where its store
lives and which fault-injection rules apply. Every value is checked when the file is loaded, and a
bad one is reported as ``<file>: <section.field>: <why>`` so that an operator can fix the file
without reading code. Relative paths are resolved against the config file's folder.

Example (``deploy/small/r1.toml``)::

    [fleet]
    name = "small"
    datum = [0.0, 0.0]

    [agent]
    id = "r1"
    role = "robot"

    [sensors]
    source = "sim"
    scenario = "small"
    robot = "r1"

    [zenoh]
    listen = ["tcp/127.0.0.1:7451"]
    connect = ["tcp/127.0.0.1:7450"]
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from agent.validation import format_errors
from gcs_master.lockdown import LOCKDOWN_ROTATION_DEG, LOCKDOWN_TRANSLATION_M

_NAME = re.compile(r"^[A-Za-z0-9_\-.:@+]{1,64}$")  # one Zenoh key chunk, as protocol.keys
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


MAX_CONFIG_BYTES = 1 << 20


class ConfigError(ValueError):
    """A config file could not be read or holds a bad value; the message names file and field."""


def _check_name(value: str, what: str) -> str:
    """Names become Zenoh key chunks, so they must not hold '/', '*', '$' or whitespace."""
    if not _NAME.match(value):
        raise ValueError(
            f"{what} {value!r} must be 1-64 of letters, digits and _ - . : @ + (it becomes a "
            "Zenoh key chunk)"
        )
    return value


class _Section(BaseModel):
    """Unknown keys are errors: a misspelt field must not be silently ignored."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class FleetConfig(_Section):
    """The fleet every agent of one deployment shares."""

    name: str = "magicmap"
    datum: tuple[float, float] = (0.0, 0.0)
    """UTM easting/northing subtracted from GPS so fleet-frame floats keep mm precision."""

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return _check_name(v, "fleet name")


class AgentSection(_Section):
    """Who this agent is."""

    id: str
    role: Literal["robot", "gcs"] = "robot"
    master: bool = False
    """The master broadcasts lockdowns; exactly one agent of a fleet (the GCS) should be it."""

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        return _check_name(v, "agent id")


class SensorsConfig(_Section):
    """Where the agent's sensor readings come from."""

    source: Literal["sim", "carmen", "ros2", "none"] = "none"
    """``ros2``: the robot's live ROS 2 topics on Zenoh (names and session in ``[ros2]``)."""
    scenario: str | None = None
    """Simulator scenario name (``small``, ``orsc``, ``phase2``, ``phase2long``, ``urban500``)."""
    robot: str | None = None
    """Which of the scenario's robots this host is."""
    seed: int = 0
    duration_s: float | None = Field(default=None, gt=0)
    """Robot seconds of readings to produce; None = the scenario's own length."""
    path: Path | None = None
    """CARMEN log (``.clf`` or ``.clf.gz``) when ``source = "carmen"``."""
    profile: Literal["carmen", "default"] | None = None
    """The front-end's profile (``agent/replay/profile.py``, the one ``magicmap replay``
    uses): ``carmen`` for a real laser and wheel odometry (its front-end options, odometry
    re-stamped by the offset its turns show against the laser's), ``default`` the simulator's.
    None picks ``default`` for ``source = "sim"`` and ``carmen`` for real sensors."""

    @model_validator(mode="after")
    def _complete(self) -> SensorsConfig:
        if self.source == "sim" and (not self.scenario or not self.robot):
            raise ValueError("source 'sim' needs both 'scenario' and 'robot'")
        if self.source == "carmen" and self.path is None:
            raise ValueError("source 'carmen' needs 'path' (a .clf or .clf.gz log)")
        return self

    def front_end_profile(self) -> str:
        """The profile name the front-end runs with (``profile``, or the source's own)."""
        if self.profile is not None:
            return self.profile
        return "default" if self.source == "sim" else "carmen"


class ZenohConfig(_Section):
    """How this agent's one Zenoh session reaches the fleet."""

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = True
    lease_s: float = Field(default=10.0, ge=0.5, le=3600)
    """Zenoh link lease (wall seconds): a peer whose link has been silent this long is taken
    as gone, so its liveliness token (and its membership) drops. Zenoh's default is 10 s;
    shorter notices a real outage sooner, at the cost of keep-alives every lease/4."""
    shared_memory: bool = True
    """Zenoh's shared-memory transport between processes of one host (large payloads pass
    through /dev/shm, not the link). Off where one machine stands in for several hosts (the
    netns lab): there it took every grid off the links whose bytes and caps are measured."""
    rejoin_gap_s: float | None = Field(default=10.0, gt=0)
    """Clock seconds of silence from a member after which hearing from it again counts as a
    return (digest exchange at once), for outages shorter than the lease; None = off.
    (A whole fleet that falls silent, robots parked and nothing to send, also reads as an
    outage on the first sample after it: one digest round with each member, a summary each.)"""

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for i, ep in enumerate(v):
            if not _ENDPOINT.match(ep):
                raise ValueError(
                    f"endpoint [{i}] {ep!r} is not a Zenoh locator like 'tcp/127.0.0.1:7447'"
                )
        return v

    @model_validator(mode="after")
    def _reachable(self) -> ZenohConfig:
        if self.mode == "client" and not self.connect:
            raise ValueError("mode 'client' needs at least one router in 'connect'")
        return self


class BudgetConfig(_Section):
    """The token bucket every message this agent sends draws from."""

    bps: float = Field(default=60_000.0, gt=0)
    """Bits per second of robot (clock) time; the paper's UGVs used about 10 kbit/s."""
    burst_bits: float | None = Field(default=None, gt=0)
    """Bucket depth; None = two seconds' worth."""
    shared_link: bool = False
    """The budget is this agent's share of one link all agents share (the paper's radio):
    each published message costs one copy per reachable member, since in a peer mesh a put
    crosses the link once per subscriber. False: the budget counts each message once."""
    delta_grids: bool = True
    """Send a grid revision live as a zstd delta against the revision of the same submap sent
    before (about a third fewer grid bytes where open revisions go out; stores and resync
    always hold full grids). False sends every revision in full, e.g. for a fleet that still
    has agents of a release before delta grids, which reject them."""
    frame_linger_s: float = Field(default=1.5, ge=0, le=10)
    """Clock seconds a message may wait for others of this agent to go in one frame, one
    Zenoh put under one signature (``protocol.frames``): what keeps signatures at a few % of
    a robot's bytes. Longer than the 1 s between a robot's poses, so that a frame holds two
    poses at least (at 1.0 one pose's frame closed just as the next came). 0 sends each
    message alone, at once (and to agents of a release before frames, which do not read
    them)."""
    frame_zstd: bool = True
    """Compress each frame with zstd where that makes it smaller: a burst of the master's
    lockdowns takes about a third of the bytes. False for a fleet that still has agents of a
    release before compressed frames (they drop such frames as malformed)."""


class CycleConfig(_Section):
    """The mapbuilder cycle: optimise, then match in the time left, then maybe rebuild the map."""

    rate_hz: float = Field(default=1.0, gt=0, le=100)
    """Cycles per second of clock time."""
    map_rate_hz: float = Field(default=0.0, ge=0, le=100)
    """Global-map rebuilds per second of clock time; 0 = only when a map is queried."""
    matcher: bool = True
    """Search for loop closures: a robot its recent submaps, the GCS any overlapping pair."""
    matcher_duty: float = Field(default=0.2, gt=0, le=1)
    """Largest fraction of wall time the matcher may take, so the front-end keeps up."""
    pose_rate_hz: float = Field(default=1.0, ge=0, le=100)
    """How often a robot publishes its current pose; 0 = never."""


class StoreConfig(_Section):
    path: Path = Path("var/agent.sqlite")


class ClockConfig(_Section):
    """Real time, or a simulated clock that several processes share."""

    kind: Literal["real", "sim"] = "real"
    start_wall: float | None = None
    """Wall time (Unix seconds) at which simulated time was 0; None = when the agent starts."""
    scale: float = Field(default=1.0, gt=0, le=1000)
    """Simulated seconds per wall second."""


class MasterConfig(_Section):
    """The master's lockdown policy (only read when ``agent.master`` is true)."""

    lockdown_translation_m: float = Field(default=LOCKDOWN_TRANSLATION_M, gt=0)
    lockdown_rotation_deg: float = Field(default=LOCKDOWN_ROTATION_DEG, gt=0)


class ResyncConfig(_Section):
    """Catch-up after outages: digests compared with one peer per period, plus at once with
    any agent that (re)appears; missing items fetched within the send budget."""

    period_s: float = Field(default=20.0, gt=0)
    """Clock seconds between periodic digest rounds (one peer per round, in turn)."""
    timeout_s: float = Field(default=2.0, gt=0)
    """Wall seconds to wait for one digest or item reply."""
    fetch_retries: int = Field(default=3, ge=0, le=20)
    """Times a batch of items a peer listed but did not deliver is asked for again, after
    0.5, 1, 2 ... wall seconds (capped at 4), instead of waiting for a later round."""


class SecurityConfig(_Section):
    """Fleet security (docs/operations.md); the material comes from ``magicmap keys new``."""

    material: Path | None = None
    """Folder with ``ca.pem``, ``roster.json`` and this agent's ``agents/<id>.pem``, ``.key``
    and ``.sign``: every envelope is signed with the agent's key and every one received is
    checked against the roster; Zenoh links are mutual TLS with a deny-by-default ACL. Without
    it the agent refuses to start unless ``insecure`` is true."""
    insecure: bool = False
    """Run with nothing signed or checked and plain Zenoh links (a closed test bench only; the
    agent warns at start and every minute)."""
    zenoh_tls: bool = True
    """Zenoh mutual TLS and ACL (endpoints become ``tls/``); false keeps plain TCP links but
    still signs and checks every envelope."""
    verify_name: bool = True
    """Zenoh's ``verify_name_on_connect``: the dialled host must be named in the listener's
    certificate (its agent id, localhost/127.0.0.1, and ``keys new --san``)."""
    roster_poll_s: float = Field(default=2.0, gt=0.0, le=3600.0)
    """Wall seconds between checks of ``roster.json`` for an update (revocation, rotation)."""


class Ros2Config(_Section):
    """The ROS 2 side (``docs/ros2.md``): a Zenoh session of its own, apart from the fleet's,
    that reaches the ROS router; the map and fleet published as ROS topics; a robot's live
    sensor topics when ``sensors.source = "ros2"``."""

    enabled: bool = False
    """Open the ROS side (implied by ``sensors.source = "ros2"``)."""
    publish: bool | None = None
    """Publish the map and fleet as ROS topics; None = on for the GCS, off on robots."""
    domain: int = Field(default=0, ge=0, le=232)
    """ROS_DOMAIN_ID (the first chunk of every rmw_zenoh key)."""
    mode: Literal["peer", "client"] = "peer"
    connect: list[str] = Field(default_factory=lambda: ["tcp/localhost:7447"])
    """The ROS Zenoh router (``ros2 run rmw_zenoh_cpp rmw_zenohd``), as rmw_zenoh's default."""
    listen: list[str] = Field(default_factory=list)
    key_mapping: Literal["rmw_zenoh", "bridge"] = "rmw_zenoh"
    """``rmw_zenoh`` keys (``<domain>/<topic>/<type>/<hash>``) or zenoh-bridge-ros2dds's (the
    topic name alone)."""
    any_type_hash: bool = False
    """Live input: take a topic whatever type hash its key carries (Humble's rmw_zenoh keys
    say ``TypeHashNotSupported``); the CDR must still decode as the expected type."""
    namespace: str = ""
    """The robot's ROS namespace: relative topic names below resolve under it."""
    node: str | None = None
    """The ROS node name; default ``magicmap_<agent id>``."""
    publish_rate_hz: float = Field(default=1.0, gt=0, le=50)
    map_topic: str = "/map"
    scan_topic: str = "scan"
    odom_topic: str = "odom"
    imu_topic: str = "imu"
    gps_topic: str = "fix"
    tf_static_topic: str = "/tf_static"
    base_frame: str = "base_link"
    utm_zone: int | None = Field(default=None, ge=1, le=60)
    """UTM zone of the fleet datum for GPS fixes; None = each fix's own longitude's zone."""
    compass_from_imu: bool = False
    """The IMU's orientation is absolute (REP-145, yaw 0 = east): its yaw is also the compass
    the GPS filter needs beside each fix."""
    reorder_s: float = Field(default=0.2, ge=0, le=5)
    """Live input: readings are held this long (robot time) to be put in stamp order; one
    older than that behind the newest is late, and counted and dropped."""
    odom_gap_s: float = Field(default=0.2, gt=0, le=5)
    """Live input: a scan with no odometry within this of its stamp is reported and skipped."""
    end_after_idle_s: float | None = Field(default=None, gt=0)
    """Live input: the sensors end (the last submap closes) after this many wall seconds
    without a sample, once samples have come; None = never (a robot's normal life)."""
    max_queue: int = Field(default=10_000, ge=10, le=1_000_000)
    """Live input: readings waiting for the front-end at most; beyond it the oldest goes
    (counted)."""

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for i, ep in enumerate(v):
            if not _ENDPOINT.match(ep):
                raise ValueError(
                    f"endpoint [{i}] {ep!r} is not a Zenoh locator like 'tcp/localhost:7447'")
        return v

    @field_validator("map_topic", "scan_topic", "odom_topic", "imu_topic", "gps_topic",
                     "tf_static_topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        from agent.ros2.keys import full_topic

        full_topic("", v)  # raises with the reason
        return v


class FaultsConfig(_Section):
    file: Path | None = None
    """Fault-injection rules (TOML, see ``deploy/faults/``), applied inside the transport."""


class WebConfig(_Section):
    """The operator's console (``agent/web/``, docs/web.md): a page and JSON API over HTTP."""

    listen: str | None = None
    """``host:port`` to serve the console on, e.g. ``127.0.0.1:8080``; None = no console."""
    allow_remote: bool = False
    """Must be true to listen on anything but a loopback address: the page shows the whole
    fleet to whoever reaches the port (actions still need the token)."""
    token_file: Path | None = None
    """File holding the operator's token (actions need it); None = a fresh token is made at
    start and written beside the store as ``<store>.web-token`` (mode 0600)."""
    operator: str | None = Field(default=None, max_length=64)
    """The roster's operator identity the console's actions are signed as, in a secured fleet
    (its ``agents/<id>.sign`` must be in this agent's ``security.material``); None = the
    roster's one operator."""
    status_period_s: float = Field(default=5.0, ge=0.5, le=3600)
    """Wall seconds between asking each other agent for its figures (traffic, store, cycle
    times), only while a page is open: each answer is ~1 kB of that agent's traffic."""

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str | None) -> str | None:
        if v is None:
            return v
        host, sep, port = v.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"listen {v!r} must be HOST:PORT, e.g. '127.0.0.1:8080'")
        return v

    def host_port(self) -> tuple[str, int]:
        host, _, port = (self.listen or "").rpartition(":")
        return host.strip("[]"), int(port)

    @model_validator(mode="after")
    def _loopback(self) -> WebConfig:
        if self.listen is not None and not self.allow_remote:
            import ipaddress

            host = self.host_port()[0]
            try:
                loop = host == "localhost" or ipaddress.ip_address(host).is_loopback
            except ValueError:
                loop = False
            if not loop:
                raise ValueError(f"listen host {host!r} is not loopback: set "
                                 "'allow_remote = true' to serve the console beyond this host")
        return self


class AgentConfig(_Section):
    """The whole host config."""

    fleet: FleetConfig = Field(default_factory=FleetConfig)
    agent: AgentSection
    sensors: SensorsConfig = Field(default_factory=SensorsConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    budget: BudgetConfig = Field(default_factory=BudgetConfig)
    cycle: CycleConfig = Field(default_factory=CycleConfig)
    store: StoreConfig = Field(default_factory=StoreConfig)
    clock: ClockConfig = Field(default_factory=ClockConfig)
    master: MasterConfig = Field(default_factory=MasterConfig)
    resync: ResyncConfig = Field(default_factory=ResyncConfig)
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    security: SecurityConfig = Field(default_factory=SecurityConfig)
    web: WebConfig = Field(default_factory=WebConfig)
    ros2: Ros2Config = Field(default_factory=Ros2Config)

    def ros2_publishes(self) -> bool:
        """Whether this agent publishes the map and fleet as ROS topics."""
        r = self.ros2
        on = r.enabled or self.sensors.source == "ros2"
        return on and (r.publish if r.publish is not None else self.agent.role == "gcs")

    @model_validator(mode="after")
    def _roles(self) -> AgentConfig:
        if self.agent.role == "robot" and self.sensors.source == "none":
            raise ValueError("a robot needs a sensor source ('sensors.source' is 'none')")
        if self.agent.role == "gcs" and self.sensors.source != "none":
            raise ValueError("the GCS has no sensors; set 'sensors.source = \"none\"'")
        return self


def parse_config(data: Mapping[str, Any], where: str = "<config>",
                 base_dir: Path | None = None) -> AgentConfig:
    """Validate a config mapping; relative paths are resolved against ``base_dir``."""
    try:
        cfg = AgentConfig.model_validate(dict(data))
    except ValidationError as err:
        raise ConfigError(format_errors(where, err)) from None
    if base_dir is not None:
        cfg = _resolve_paths(cfg, base_dir)
    return cfg


def load_config(path: str | Path, overrides: Mapping[str, Any] | None = None) -> AgentConfig:
    """Read and validate ``path``; ``overrides`` (``{"section": {"field": value}}``) win."""
    p = Path(path)
    data = read_toml(p)
    for section, values in (overrides or {}).items():
        data.setdefault(section, {}).update(values)
    return parse_config(data, where=str(p), base_dir=p.resolve().parent)


def read_toml(p: Path) -> dict[str, Any]:
    """A config file's TOML, bounded in size; :class:`ConfigError` naming the file if bad."""
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config: {err.strerror or err}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: larger than {MAX_CONFIG_BYTES} bytes: not a host config")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise ConfigError(f"{p}: not valid TOML: {str(err)[:300]}") from None
    return data


def _resolve_paths(cfg: AgentConfig, base: Path) -> AgentConfig:
    def fix(p: Path | None) -> Path | None:
        return p if p is None or p.is_absolute() else (base / p)

    return cfg.model_copy(update={
        "store": cfg.store.model_copy(update={"path": fix(cfg.store.path)}),
        "sensors": cfg.sensors.model_copy(update={"path": fix(cfg.sensors.path)}),
        "faults": cfg.faults.model_copy(update={"file": fix(cfg.faults.file)}),
        "security": cfg.security.model_copy(update={
            "material": fix(cfg.security.material)}),
        "web": cfg.web.model_copy(update={"token_file": fix(cfg.web.token_file)}),
    })


def dump_config(cfg: AgentConfig) -> str:
    """The config as TOML text (for launchers that write per-run host files)."""
    out: list[str] = []
    for section, values in cfg.model_dump(mode="json", exclude_none=True).items():
        out.append(f"[{section}]")
        for key, value in values.items():
            out.append(f"{key} = {_toml_value(value)}")
        out.append("")
    return "\n".join(out)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")
