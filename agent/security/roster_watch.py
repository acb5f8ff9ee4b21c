"""A router's view of the fleet roster: which ACL its Zenoh session should run, updated when
``roster.json`` changes (``magicmap router`` reopens its session on it, as agents do through
``AgentSecurity.apply_roster``).

:class:`RosterWatch` ``(material, router_id)`` holds the roster in force and the Zenoh
security (mTLS files, ACL of the active members) built from it; :meth:`RosterWatch.poll`
re-reads ``roster.json`` when its mtime or size changed and returns the new settings when a
valid, newer roster (``roster.accept_update``: same fleet, higher version, signed by the CA)
changed who is active or their roles; else None. A bad or older file is logged and ignored
(the router keeps the rules it has). No I/O beyond reading the material folder.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from agent.security.material import KeyMaterialError, load_ca_public
from agent.security.roster import Roster, RosterError, accept_update, load_roster
from agent.security.runtime import SecurityError, router_security

log = logging.getLogger("agent.security")


class RosterWatch:
    """The roster a router runs under, and the Zenoh settings that follow it."""

    def __init__(self, material: str | Path, router_id: str, verify_name: bool = True) -> None:
        self.root = Path(material)
        self.router_id = router_id
        self.verify_name = verify_name
        try:
            self._ca = load_ca_public(self.root / "ca.pem")
        except KeyMaterialError as err:
            raise SecurityError(str(err)) from None
        self._stat = self._read_stat()
        self.roster: Roster = self._load()
        self.security = router_security(self.root, router_id, verify_name, self.roster)
        self.updates = 0

    def _read_stat(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.root / "roster.json")
        except OSError:
            return None
        return st.st_mtime_ns, st.st_size

    def _load(self) -> Roster:
        try:
            return load_roster(self.root / "roster.json", self._ca)
        except RosterError as err:
            raise SecurityError(str(err)) from None

    def poll(self):
        """The new ``ZenohSecurity`` when a newer roster changed the ACL, else None."""
        st = self._read_stat()
        if st is None or st == self._stat:
            return None
        self._stat = st
        try:
            new = accept_update(self.roster, self._load())
            sec = router_security(self.root, self.router_id, self.verify_name, new)
        except (RosterError, SecurityError) as err:
            log.warning("router %s: roster not updated: %s", self.router_id, err)
            return None
        self.roster = new
        self.updates += 1
        revoked = sorted(a for a, m in new.members.items() if m.revoked)
        if sec == self.security:
            log.warning("router %s: roster version %d: the ACL is unchanged", self.router_id,
                        new.version)
            return None
        self.security = sec
        log.warning("router %s: roster version %d: %d active agents, revoked %s: reopening "
                    "the session with its access control", self.router_id, new.version,
                    len(new.active()), revoked)
        return sec


__all__ = ["RosterWatch"]
