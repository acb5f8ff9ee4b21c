"""The demo harness around the agents: launch a fleet of agent processes (``launcher``), watch
it from outside over Zenoh (``observer``), run the demo to its end state (``demo``) and report
what it achieved and cost (``report``). Not part of any agent; see docs/agent.md ("The demo").
"""
