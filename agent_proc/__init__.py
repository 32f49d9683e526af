"""The per-agent process: `run(AgentOptions) -> int` (agent_proc.process) is its typed entry;
`swarm-agent` / `python -m agent_proc` (agent_proc.__main__) only parses the command line.

The names are loaded on first use, so `python -m agent_proc` sets the agent's environment
(agent_proc.__main__.AGENT_ENVIRONMENT) before numpy, zenoh or pymavlink are imported."""

from typing import Any

__all__ = ["AgentOptions", "run"]


def __getattr__(name: str) -> Any:
    if name == "AgentOptions":
        from agent_proc.agent import AgentOptions

        return AgentOptions
    if name == "run":
        from agent_proc.process import run

        return run
    raise AttributeError(f"module 'agent_proc' has no attribute {name!r}")
