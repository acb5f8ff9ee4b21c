"""Fleet security: per-agent identities, signed envelopes, authorisation, Zenoh mTLS and ACL.

``material`` makes the CA, certificates, signing keys and roster (``magicmap keys``);
``roster`` reads and checks the signed roster; ``signing`` signs and verifies envelopes;
``policy`` says who may publish what; ``zenoh_security`` configures Zenoh's TLS and ACL;
``runtime`` is what the agent calls. See ``docs/operations.md``.
"""

from agent.security.material import (
    FleetMaterial,
    KeyMaterialError,
    load_manifest,
    new_fleet_material,
    update_fleet,
)
from agent.security.roster import Roster, RosterError
from agent.security.signing import FleetGate, Signer, Verifier

__all__ = ["FleetGate", "FleetMaterial", "KeyMaterialError", "Roster", "RosterError", "Signer",
           "Verifier", "load_manifest", "new_fleet_material", "update_fleet"]
