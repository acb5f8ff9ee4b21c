"""The agent process: configuration in, one asyncio loop wiring sensors, front-end, store,
transport, fleet graph and mapbuilder cycle (see ``docs/agent.md``).

``Agent(cfg).run()`` runs one fleet member; ``run_agent(cfg)`` does so until SIGTERM/SIGINT.
The demo harness (launcher, observer, report) is ``agent.demo``.
"""

from agent.runtime.agent import Agent, run_agent

__all__ = ["Agent", "run_agent"]
