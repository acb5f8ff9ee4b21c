"""Fleet membership: who is reachable now, and who just came back (docs/transport.md).

A member is an agent whose liveliness token is visible *and* that no fault rule separates from
this one, so a fault-injected dropout reads exactly like a real one. The rejoin heuristic also
reports a member heard again after ``rejoin_gap_s`` of silence as (re)joining: an outage too
short for the link lease to notice still starts a catch-up. Pure bookkeeping on the caller's
clock times; the transport feeds it and tells its callbacks.
"""

from __future__ import annotations

from agent.transport.faults import FaultPlan


class Membership:
    """Reachable agents and the rejoin heuristic for one agent (``agent_id``)."""

    def __init__(self, agent_id: str, faults: FaultPlan | None = None,
                 rejoin_gap_s: float | None = None) -> None:
        self.agent_id = agent_id
        self.faults = faults
        self.rejoin_gap_s = rejoin_gap_s
        self._announced: set[str] = set()  # liveliness tokens seen
        self._members: set[str] = set()
        self._was_alone = True
        self._last_heard: dict[str, float] = {}  # sender -> clock time of its last sample
        self._last_heard_any: float | None = None
        self._joined_at: dict[str, float] = {}  # member -> clock time it (re)joined
        self._reheard = 0

    @property
    def announced(self) -> frozenset[str]:
        """Agents whose liveliness token is visible (reachable or not)."""
        return frozenset(self._announced)

    @property
    def members(self) -> frozenset[str]:
        """Other agents reachable now."""
        return frozenset(self._members)

    @property
    def was_alone(self) -> bool:
        """During the last change: had this agent no reachable peer before it? (A join seen by
        an agent that was alone means *it* is the one coming back.)"""
        return self._was_alone

    @property
    def reheard(self) -> int:
        """Members reported as rejoining because they were heard again after a silence."""
        return self._reheard

    def last_heard(self) -> dict[str, float]:
        """Clock time of the last sample heard from each other agent."""
        return dict(self._last_heard)

    def liveliness(self, agent: str, alive: bool) -> None:
        """A liveliness token appeared or went (call :meth:`update` after)."""
        if alive:
            self._announced.add(agent)
        else:
            self._announced.discard(agent)

    def update(self, now: float) -> tuple[list[str], list[str]]:
        """Re-evaluate who is reachable at clock time ``now``; ``(left, joined)``, sorted."""
        reachable = {a for a in self._announced
                     if self.faults is None or self.faults.reachable(self.agent_id, a, now)}
        joined, left = reachable - self._members, self._members - reachable
        self._was_alone = not self._members
        self._members = reachable
        for agent in joined:
            self._joined_at[agent] = now
        return sorted(left), sorted(joined)

    def heard(self, sender: str, now: float) -> list[str]:
        """A sample from ``sender`` arrived at ``now``: the members to report as back.

        After a silence of ``rejoin_gap_s`` (and no leave/join in between, which
        :meth:`update` reported already) the sender is back, so catching up starts now rather
        than at the next periodic round. If nobody at all was heard for that long, it is this
        agent's own link that came back, and every member is back at once, as when the lease
        noticed the outage (resync then fetches each member's own bucket from that member;
        told only of the one heard first, it would skip the others' buckets expecting rounds
        with them that never come)."""
        last = self._last_heard.get(sender)
        any_last = self._last_heard_any
        self._last_heard[sender] = now
        self._last_heard_any = now
        gap = self.rejoin_gap_s
        if (gap is None or last is None or now - last < gap or sender not in self._members
                or self._joined_at.get(sender, -float("inf")) > last):
            return []
        self._reheard += 1
        self._was_alone = any_last is None or now - any_last >= gap
        back = sorted(self._members) if self._was_alone else [sender]
        for agent in back:
            self._joined_at[agent] = now
        return back
