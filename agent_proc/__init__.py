"""The per-agent process: `run(AgentOptions) -> int` (agent_proc.process) is its typed entry;
`swarm-agent` / `python -m agent_proc` (agent_proc.__main__) only parses the command line."""

from agent_proc.agent import AgentOptions
from agent_proc.process import run

__all__ = ["AgentOptions", "run"]
