"""The recording room: MCAP reading and writing, the recorder, recover, replay and verify,
Foxglove messages, reading a run, its report and plot.

The only room that imports `mcap`. Imports the ground floor, formation and net.
"""
