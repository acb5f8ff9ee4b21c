"""The agent process: configuration in, one asyncio loop wiring sensors, front-end, store,
transport, fleet graph and mapbuilder cycle (see ``docs/agent.md``).

``Agent(cfg).run()`` runs one fleet member; ``run_agent(cfg)`` does so until SIGTERM/SIGINT;
``launcher.Fleet`` starts one process per host config.
"""

from agent.runtime.agent import Agent, run_agent

__all__ = ["Agent", "run_agent"]
