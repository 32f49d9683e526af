"""Benchmarks (not tests): `swarm bench NAME`, each writing JSON under bench/results/.

Part of the installed distribution (pyproject: packages include "bench*"), so `swarm bench`
imports it without path edits. The modules:

    cli.py           `swarm bench NAME`: the table of benchmarks, dispatched to their `main`
    quick.py         `swarm bench quick`: a few-minute subset, calling the benchmarks' functions
    common.py        paths, percentiles, printing rows, results files, SIGTERM -> cleanup
    fleet.py         the fleet runner: one real multi-process run of a scenario, measured
    sampler.py       CPU, memory, threads of a fleet's processes (psutil) and the machine's load
    tables.py        medians over repeats, summaries and markdown tables of the rows
    bench_<name>.py  one benchmark each: its measurement and its argparse `main`

A benchmark imports the shared modules above and the library (swarm, the executables'
packages), never another benchmark and never tests/. Child processes are swarm.process
children (own session, whole-group CONT -> TERM -> grace -> KILL).
"""
