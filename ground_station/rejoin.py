"""Rejoin: agents that come back or fail during a mission are brought back into it.

`Rejoiner` watches for agents that come back (a new liveliness token after a crash or a hang
past the lease) or that report "error" mid-mission (their vehicle failed safe), and brings them
into the mission without operator action: upload its configuration again if it lacks it, take
it off, wait until it is ready, start it with the mission's t0 (and hold it if the fleet is
holding). An agent that is back with the mission already running (same t0 and configuration)
is left alone. Everything runs from the caller's thread (step()), through a GroundStation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ground_station.results import UploadReport
from ground_station.station import AIRBORNE_STATES, IN_MISSION_STATES, GroundStation
from swarm.clock import NS_PER_S
from swarm.messages import AgentConfig, AgentStatus

__all__ = ["Rejoiner", "RejoinTask"]


COMEBACK_SETTLE_S = 1.5  # after a new token: a resumed agent may say "running" a tick or two
ERROR_GRACE_S = 2.0  # an agent in error that knows the mission first gets to recover itself
STATUS_FRESH_S = 2.0  # statuses come at 2 Hz
RETRY_AFTER_S = 3.0


@dataclass
class RejoinTask:
    agent_id: int
    phase: str = "upload"  # [settle ->] upload -> wait_ready -> done | failed
    since_ns: int = 0
    deadline: float = 0.0
    started: float = field(default_factory=time.monotonic)
    why: str = ""  # comeback | waiting_config | error


class Rejoiner:
    """Brings back agents that restart, resume or fail during a mission (on by default;
    --no-rejoin).

    Stage of the mission decides how far a returning agent is taken: "configured" (upload
    only), "airborne" (upload + takeoff), "started" (upload + takeoff + start with the
    mission t0, then hold if the rest of the fleet is holding).

    Triggers: a new liveliness token (the agent's status is awaited up to settle_s, unless it
    asks for a configuration: one that is already running the mission with the same t0 and
    configuration is left alone); a
    scenario agent that still waits for a configuration well after its ack; and, once the
    mission has started, a scenario agent alive and in "error" (its vehicle failed safe). An
    agent in error that reports the mission's t0 and configuration recovers by itself (see
    agent_proc.agent), so it gets error_grace_s first. The upload is skipped when the agent
    already has the mission's configuration.
    """

    def __init__(
        self,
        station: GroundStation,
        configs: dict[int, AgentConfig],
        *,
        enabled: bool = True,
        ready_timeout_s: float = 60.0,
        log: Callable[[str], None] = lambda _line: None,
        settle_s: float = COMEBACK_SETTLE_S,
        error_grace_s: float = ERROR_GRACE_S,
    ) -> None:
        self.station = station
        self.configs = dict(configs)
        self.enabled = enabled
        self.ready_timeout_s = ready_timeout_s
        self.log = log
        self.settle_s = settle_s
        self.error_grace_s = error_grace_s
        self.stage = "none"
        self.t0_ns: int | None = None
        self.tasks: dict[int, RejoinTask] = {}
        self.acked_ns: dict[int, int] = {}
        self.rejoined: dict[int, int] = {}  # agent id -> times it was brought back
        self.events: list[str] = []  # the last 50, oldest first
        self._fresh: list[str] = []
        self._retry_after: dict[int, float] = {}
        self._error_since: dict[int, float] = {}  # monotonic, first "error" status of a streak

    def note_uploaded(self, report: UploadReport) -> None:
        now = self.station.clock.now_ns()
        for row in report.results:
            if row.ok:
                self.acked_ns[row.agent_id] = now

    def _say(self, text: str) -> None:
        self.events.append(text)
        del self.events[:-50]
        self._fresh.append(text)
        self.log(text)

    def drain_events(self) -> list[str]:
        """Events since the previous call (for the monitor)."""
        out, self._fresh = self._fresh, []
        return out

    def in_mission(self, status: AgentStatus) -> bool:
        """Is the agent flying this mission now (same t0, same configuration)?"""
        cfg = self.configs.get(status.agent_id)
        return (
            self.stage == "started"
            and self.t0_ns is not None
            and cfg is not None
            and status.state in IN_MISSION_STATES
            and status.mission_t0_ns == self.t0_ns
            and status.config_id == cfg.config_id
        )

    def step(self) -> None:
        """One non-blocking pass (uploads and command acks take milliseconds)."""
        joined: dict[int, int] = {}
        for ident, is_alive, event_ns in self.station.agents.events():
            try:
                aid = int(ident)
            except ValueError:
                continue
            if aid not in self.configs:
                continue
            if is_alive:
                # Tokens seen before our upload are the initial fleet, not a comeback.
                if event_ns > self.acked_ns.get(aid, event_ns):
                    joined[aid] = event_ns
            else:
                self._say(f"agent {aid} lost (liveliness)")
                self.tasks.pop(aid, None)
                joined.pop(aid, None)
                self._error_since.pop(aid, None)
        if not self.enabled or self.stage == "none":
            return
        statuses = self.station.statuses()
        now_ns = self.station.clock.now_ns()
        for aid, event_ns in joined.items():
            if aid not in self.tasks:
                self._say(f"agent {aid} is back (liveliness): checking its status")
                self.tasks[aid] = RejoinTask(
                    aid, "settle", since_ns=event_ns, deadline=time.monotonic() + self.settle_s,
                    why="comeback",
                )
        # Fallback to liveliness: a scenario agent that still waits for a configuration well
        # after its ack (a restart whose token change we did not see).
        for aid, (status, _recv) in statuses.items():
            if (
                aid in self.configs
                and aid not in self.tasks
                and status.state == "waiting_config"
                and status.stamp_ns > self.acked_ns.get(aid, now_ns) + 2 * NS_PER_S
                and time.monotonic() >= self._retry_after.get(aid, 0.0)
            ):
                self._say(f"agent {aid} waits for a configuration: re-uploading it")
                self.tasks[aid] = RejoinTask(aid, why="waiting_config")
        self._errors_mid_mission(statuses)
        for aid in list(self.tasks):
            self._advance(self.tasks[aid], statuses)

    def _errors_mid_mission(self, statuses: dict[int, tuple[AgentStatus, int]]) -> None:
        """Scenario agents alive and in "error" once the mission has started."""
        if self.stage != "started" or self.t0_ns is None:
            return
        alive: set[int] | None = None
        wall_ns = time.time_ns()  # receive times are wall-clock (transport.LatestCache)
        for aid, (status, recv_ns) in statuses.items():
            if aid not in self.configs:
                continue
            if status.state != "error":
                self._error_since.pop(aid, None)
                continue
            if aid in self.tasks or wall_ns - recv_ns > STATUS_FRESH_S * NS_PER_S:
                continue
            now = time.monotonic()
            since = self._error_since.setdefault(aid, now)
            if now < self._retry_after.get(aid, 0.0):
                continue
            knows = (
                status.mission_t0_ns == self.t0_ns
                and status.config_id == self.configs[aid].config_id
            )
            if knows and now - since < self.error_grace_s:
                continue  # it goes back into the mission by itself
            if alive is None:
                alive = self.station.alive_agents()
            if aid not in alive:
                continue  # a comeback will be seen by liveliness
            self._say(
                f"agent {aid} in error mid-mission ({status.last_error or 'no reason given'}):"
                " bringing it back"
            )
            self.tasks[aid] = RejoinTask(aid, since_ns=status.stamp_ns, why="error")

    def _fail(self, task: RejoinTask, why: str) -> None:
        task.phase = "failed"
        self._say(f"rejoin of agent {task.agent_id} failed: {why}")
        self._retry_after[task.agent_id] = time.monotonic() + RETRY_AFTER_S
        self.tasks.pop(task.agent_id, None)

    def _back_by_itself(self, task: RejoinTask, status: AgentStatus) -> None:
        elapsed = time.monotonic() - task.started
        self._finish(
            task,
            f"agent {task.agent_id} rejoined the mission (same t0): already {status.state}"
            f" after {elapsed:.1f} s",
        )

    def _advance(self, task: RejoinTask, statuses: dict[int, tuple[AgentStatus, int]]) -> None:
        st = self.station
        aid = task.agent_id
        cfg = self.configs[aid]
        entry = statuses.get(aid)
        status = entry[0] if entry is not None else None
        if status is not None and status.stamp_ns < task.since_ns:
            status = None  # from before the comeback / the failure: says nothing now
        if task.phase == "settle":
            # A new process asks for its configuration at once; any other state may be a
            # resumed agent's last tick before it notices its vehicle: let it settle.
            fresh_start = status is not None and status.state == "waiting_config"
            if time.monotonic() < task.deadline and not fresh_start:
                return
            if status is not None and self.in_mission(status):
                self._back_by_itself(task, status)
                return
            task.phase = "upload"
        if task.phase == "upload":
            note = "it has the configuration"
            if status is None or status.config_id != cfg.config_id:
                report = st.upload({aid: cfg})
                row = report.results[0]
                if not row.ok:
                    self._fail(task, row.sentence())
                    return
                self.note_uploaded(report)
                note = f"{row.round_trip_ms:.1f} ms"
            if self.stage == "configured":
                self._finish(task, f"agent {aid} reconfigured ({note})")
                return
            if status is not None and status.state in IN_MISSION_STATES:
                self._start(task, statuses)  # flying already: a takeoff would be refused
                return
            takeoff = st.command("takeoff", [aid])
            if not takeoff.ok:
                latest = st.statuses().get(aid)
                if latest is not None and self.in_mission(latest[0]):
                    self._back_by_itself(task, latest[0])  # it recovered meanwhile
                    return
                self._fail(task, takeoff.reason())
                return
            task.phase = "wait_ready"
            # Statuses stamped after the agent's ack show what the takeoff did.
            acked = [r.stamp_ns for r in takeoff.results if r.stamp_ns]
            task.since_ns = max([takeoff.issued_ns, *acked])
            task.deadline = time.monotonic() + self.ready_timeout_s
            return
        if task.phase == "wait_ready":
            if status is not None:
                if status.state == "error":
                    self._fail(task, f"agent {aid} error: {status.last_error}")
                    return
                if status.state in AIRBORNE_STATES:
                    self._start(task, statuses)
                    return
            if time.monotonic() > task.deadline:
                state = entry[0].state if entry is not None else "no status"
                self._fail(task, f"not ready after {self.ready_timeout_s:g} s ({state})")

    def _start(self, task: RejoinTask, statuses: dict[int, tuple[AgentStatus, int]]) -> None:
        st = self.station
        aid = task.agent_id
        if self.stage != "started" or self.t0_ns is None:
            self._finish(task, f"agent {aid} reconfigured and airborne")
            return
        start = st.command("start", [aid], t0_ns=self.t0_ns)
        if not start.ok:
            self._fail(task, start.reason())
            return
        # Held by command, not holding for a stale neighbour (the rejoining agent's neighbours
        # hold because of it: a hold inferred from that would keep it held for good).
        others = [s.commanded_hold for a, (s, _) in statuses.items() if a != aid and a in self.configs]
        if others and sum(others) * 2 > len(others):
            hold = st.command("hold", [aid])
            if not hold.ok:
                self._fail(task, hold.reason())
                return
        elapsed = time.monotonic() - task.started
        self._finish(task, f"agent {aid} rejoined the mission (same t0) in {elapsed:.1f} s")

    def _finish(self, task: RejoinTask, text: str) -> None:
        task.phase = "done"
        self.rejoined[task.agent_id] = self.rejoined.get(task.agent_id, 0) + 1
        self.tasks.pop(task.agent_id, None)
        self._error_since.pop(task.agent_id, None)
        self._say(text)

    def busy(self) -> set[int]:
        return set(self.tasks)
