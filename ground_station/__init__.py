"""Ground station: design, upload, fleet commands, live monitor (`swarm-ground`, issue 6).

Public API (for the launcher and tests):
    run(GroundOptions) -> int                        one command, as `swarm-ground` runs it
    prepare_mission(path, fleet) -> Mission          validate + design, nothing sent
    GroundStation.open(fleet, opts) as gs            session + liveliness token "ground"
    gs.upload(configs) -> UploadReport               per-agent result table
    gs.command(kind, targets, t0_ns=...) -> CommandReport
    upload_mission / start_mission / check_fleet     the steps of the `run` command
    build_snapshot / render_screen / summary_line    the monitor's pure core
"""

from ground_station.app import GroundOptions, check_fleet, run, start_mission, upload_mission
from ground_station.mission import Mission, prepare_mission
from ground_station.monitor import render_screen, summary_line
from ground_station.rejoin import Rejoiner
from ground_station.results import (
    AgentsMissing,
    CommandNotAcked,
    CommandReport,
    UploadFailed,
    UploadReport,
    exit_code_of,
)
from ground_station.snapshot import MonitorSnapshot, build_snapshot
from ground_station.station import GroundStation

__all__ = [
    "GroundOptions",
    "run",
    "check_fleet",
    "upload_mission",
    "start_mission",
    "Mission",
    "prepare_mission",
    "MonitorSnapshot",
    "build_snapshot",
    "render_screen",
    "summary_line",
    "AgentsMissing",
    "CommandNotAcked",
    "CommandReport",
    "UploadFailed",
    "UploadReport",
    "exit_code_of",
    "GroundStation",
    "Rejoiner",
]
