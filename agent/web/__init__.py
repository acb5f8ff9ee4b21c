"""The operator's console: a live fleet map in the browser, served by any agent.

``[web] listen = "127.0.0.1:8080"`` in a host config makes the agent serve a page (plain
JS and canvas, no build step, nothing vendored) that is pushed, over a websocket, the global
map's changed tiles, the constraint graph, every robot's pose and path, each agent's figures
and the fault rules as they happen; and a JSON API under ``/api/operator/`` for the
operator's actions (token-protected). How it works: ``docs/web.md``.

Modules: :mod:`agent.web.app` (the aiohttp app, routes and the agent's hooks),
:mod:`agent.web.hub` (websocket push), :mod:`agent.web.state` (views of the agent's state),
:mod:`agent.web.tiles` (tile cutting and diffing), :mod:`agent.web.status` (an agent's
figures of itself, also its ``agents/<id>/status`` queryable), :mod:`agent.web.api` (the
operator API's validation).
"""

from __future__ import annotations


async def start_console(agent):
    """Start ``agent``'s console if its config has ``[web] listen``; returns it, or None."""
    if agent.cfg.web.listen is None:
        return None
    from agent.web.app import Console

    console = Console(agent)
    await console.start()
    return console


def status_handler(agent):
    """The ``agents/<id>/status`` queryable handler every agent declares."""
    from agent.web.status import StatusProbe

    return StatusProbe(agent).answer
