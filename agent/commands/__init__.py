"""Subcommands of ``magicmap``; each module registers itself (see ``agent.cli``)."""
