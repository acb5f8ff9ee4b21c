"""Fault injection: rules from a TOML file (``[[link_down]]``, ``[[partition]]``, ``[[drop]]``,
``[[bandwidth_cap]]``) that every agent's transport evaluates against the shared clock, on send
and on receive, so a fault on one machine reads like a real one. Pure rules: no I/O but
reading the file. Drop decisions are a seeded hash of (seed, sender, receiver, message id): a
run is reproducible and both ends agree. A bad value is reported as
``<file>: <rule>[<i>].<field>: <why>``. The rules and examples: docs/transport.md, "Fault
injection".
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from agent.validation import format_errors

MAX_FAULT_FILE_BYTES = 1 << 20


class FaultConfigError(ValueError):
    """A fault file could not be read or holds a bad value; the message names the field."""


class _Rule(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    start_s: float = 0.0
    """Clock seconds at which the rule starts to apply (inclusive)."""
    end_s: float = math.inf
    """Clock seconds at which it stops (exclusive); omitted = until the end of the run."""

    @model_validator(mode="after")
    def _window(self) -> _Rule:
        if math.isnan(self.start_s) or math.isnan(self.end_s):
            raise ValueError("start_s and end_s must be numbers")
        if not self.end_s > self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        return self

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


class LinkDown(_Rule):
    """``agent`` can neither send nor receive during the window."""

    agent: str = Field(min_length=1)


class Partition(_Rule):
    """Agents in different groups cannot reach each other during the window."""

    groups: list[list[str]] = Field(min_length=2)

    @field_validator("groups")
    @classmethod
    def _disjoint(cls, groups: list[list[str]]) -> list[list[str]]:
        seen: dict[str, int] = {}
        for gi, group in enumerate(groups):
            if not group:
                raise ValueError(f"group [{gi}] is empty")
            for a in group:
                if a in seen:
                    raise ValueError(f"agent {a!r} is in group [{seen[a]}] and group [{gi}]")
                seen[a] = gi
        return groups

    def separates(self, a: str, b: str) -> bool:
        ga = gb = None
        for gi, group in enumerate(self.groups):
            if a in group:
                ga = gi
            if b in group:
                gb = gi
        return ga is not None and gb is not None and ga != gb


class Drop(_Rule):
    """Lose ``fraction`` of the messages on a link (from or to one of ``agents``; all if empty)."""

    fraction: float = Field(ge=0.0, le=1.0)
    agents: list[str] = Field(default_factory=list)

    def applies(self, sender: str, receiver: str) -> bool:
        return not self.agents or sender in self.agents or receiver in self.agents


class BandwidthCap(_Rule):
    """Cap ``agent``'s send budget (every agent when ``agent`` is omitted) at ``bps``."""

    bps: float = Field(gt=0, allow_inf_nan=False)
    agent: str | None = None


class FaultPlan(BaseModel):
    """All rules of one file; the query methods are what the transport calls per message."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = 0
    link_down: list[LinkDown] = Field(default_factory=list)
    partition: list[Partition] = Field(default_factory=list)
    drop: list[Drop] = Field(default_factory=list)
    bandwidth_cap: list[BandwidthCap] = Field(default_factory=list)

    def cut_off(self, agent: str, t: float) -> bool:
        """Is ``agent``'s every link down at clock time ``t``?"""
        return any(r.agent == agent and r.active(t) for r in self.link_down)

    def reachable(self, a: str, b: str, t: float) -> bool:
        """Can ``a`` and ``b`` exchange messages at ``t`` (ignoring random drops)?"""
        if self.cut_off(a, t) or self.cut_off(b, t):
            return False
        return not any(r.active(t) and r.separates(a, b) for r in self.partition)

    def dropped(self, sender: str, receiver: str, message_id: str, t: float) -> bool:
        """Is this message lost on the link ``sender -> receiver`` (unreachable or random drop)?"""
        if not self.reachable(sender, receiver, t):
            return True
        fraction = 0.0
        for r in self.drop:
            if r.active(t) and r.applies(sender, receiver):
                # Independent drop rules compose: survive each one.
                fraction = 1.0 - (1.0 - fraction) * (1.0 - r.fraction)
        if fraction <= 0.0:
            return False
        return _unit_hash(self.seed, sender, receiver, message_id) < fraction

    def bandwidth_cap_bps(self, agent: str, t: float) -> float | None:
        """The tightest active cap for ``agent``, or None."""
        caps = [r.bps for r in self.bandwidth_cap if r.active(t) and r.agent in (None, agent)]
        return min(caps) if caps else None

    def agents(self) -> set[str]:
        """Every agent a rule names (to warn about a misspelt id against the fleet)."""
        out = {r.agent for r in self.link_down}
        out |= {a for r in self.partition for g in r.groups for a in g}
        out |= {a for r in self.drop for a in r.agents}
        out |= {r.agent for r in self.bandwidth_cap if r.agent is not None}
        return out

    @property
    def empty(self) -> bool:
        return not (self.link_down or self.partition or self.drop or self.bandwidth_cap)


def _unit_hash(seed: int, sender: str, receiver: str, message_id: str) -> float:
    """A uniform number in [0, 1) fixed by its inputs (a seeded, stateless coin)."""
    h = hashlib.blake2b(
        f"{seed}\x00{sender}\x00{receiver}\x00{message_id}".encode(), digest_size=8
    ).digest()
    return int.from_bytes(h, "big") / 2.0**64


def parse_fault_plan(data: dict[str, Any], where: str = "<faults>") -> FaultPlan:
    """Validate a mapping (a parsed TOML document) into a plan."""
    try:
        return FaultPlan.model_validate(data)
    except ValidationError as err:
        raise FaultConfigError(format_errors(where, err)) from None


def load_fault_plan(path: str | Path) -> FaultPlan:
    """Read and validate a fault-injection TOML file."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_FAULT_FILE_BYTES + 1)
        if len(raw) > MAX_FAULT_FILE_BYTES:
            raise FaultConfigError(f"{p}: larger than {MAX_FAULT_FILE_BYTES} bytes")
        data = tomllib.loads(raw.decode("utf-8"))
    except OSError as err:
        raise FaultConfigError(f"{p}: cannot read fault file: {err.strerror or err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise FaultConfigError(f"{p}: not valid TOML: {str(err)[:300]}") from None
    return parse_fault_plan(data, str(p))
