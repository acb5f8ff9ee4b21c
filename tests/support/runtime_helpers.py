"""Agents of the real runtime on transports a test made (``transport_helpers.start_fleet``),
driven by a manual clock: the pieces the runtime tests share."""

from __future__ import annotations

from agent.config import AgentConfig
from agent.runtime.agent import Agent
from agent.store import Store
from tests.support.transport_helpers import ManualClock


class Clock(ManualClock):
    """A manual clock whose wall time is its clock time (no scaling of waits)."""

    def to_wall(self, dt: float) -> float:
        return dt


def agent_for(agent_id: str, fleet: str, tmp_path, transport, clock, material=None,
              budget: dict | None = None) -> Agent:
    """An :class:`Agent` (robot if the id starts with ``r``, else GCS) with its store in
    ``tmp_path`` and ``transport`` as its session, not started: tests call its paths."""
    role = "robot" if agent_id.startswith("r") else "gcs"
    raw = {"fleet": {"name": fleet}, "agent": {"id": agent_id, "role": role},
           "store": {"path": str(tmp_path / f"{agent_id}.sqlite")}, "budget": budget or {}}
    if role == "robot":
        raw["sensors"] = {"source": "sim", "scenario": "small", "robot": agent_id}
    raw["security"] = ({"material": str(material)} if material is not None
                       else {"insecure": True})
    agent = Agent(AgentConfig.model_validate(raw), clock=clock)
    agent.store = Store(agent.cfg.store.path)
    agent.transport = transport
    return agent
