"""The formation room: the paper's mathematics, pure (numpy and scipy, no I/O, no clocks).

Graphs and frameworks, rigidity, the U/W/S design and the per-agent design, the plan of each
agent's share, scaling signals, the law, one agent's control step, scenarios, the one-process
simulation. Imports only the ground floor (`swarm.messages`, `swarm.geo`, `swarm.errors`).
"""
