"""The commands room: the `swarm` CLI and every argparse front-end (run/demo, sim, design,
record, replay, report, plot, recover, router, bench).

Argument parsing lives here and nowhere below; every other room is importable without it.
"""
