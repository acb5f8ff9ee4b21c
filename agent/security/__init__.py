"""Fleet security: the HMAC fleet key and Zenoh TLS/usrpwd/ACL material (``magicmap keys``).

See ``docs/operations.md`` for how an operator secures a deployment.
"""

from agent.security.fleet_auth import FleetAuth, FleetKeyError, load_fleet_key
from agent.security.material import (
    FleetMaterial,
    KeyMaterialError,
    load_manifest,
    new_fleet_material,
    openssl_path,
)

__all__ = ["FleetAuth", "FleetKeyError", "FleetMaterial", "KeyMaterialError", "load_fleet_key",
           "load_manifest", "new_fleet_material", "openssl_path"]
