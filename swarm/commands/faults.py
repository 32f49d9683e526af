"""`swarm run`'s side of fault experiments: a scenario's [[faults]] applied to the agents'
processes, agents that die (by a fault or by themselves) recorded and, with --respawn, started
again, and every such event published on swarm/<fleet>/events (messages.FleetEvent) for the
recorder.

Mission time. A fault's at_s counts from the ground station's common t0, which the launcher
reads from the start command on swarm/<fleet>/cmd.
- Real time: the fault is applied when the wall clock passes t0 + at_s (the launcher's loop
  polls every 0.1 s, so up to ~0.1 s late plus the machine's stalls; the event carries the
  instant it was applied).
- Lockstep: sim time decides. The plant runs with --lockstep-gated; once t0 is known the launcher
  arms one gate per fault instant t0 + at_s, rounded up to the step grid (swarm.net.gate). At a
  gate every agent has finished the tick of that instant and sim time stands; the launcher applies
  the instant's faults and waits until what they do is visible to the fleet (a stopped or killed
  agent's liveliness token gone, a continued agent's back, each plus SETTLE_S of wall time so
  every peer's view agrees; the same for an isolated agent, whose session closes, and one that
  rejoins), then releases the gate with the barrier changes (leave / join; an isolated agent's
  vehicle stays in the barrier: it still ticks). So
  every agent meets the fault on the same tick, and the event's stamp is the gate instant itself.

Deaths. An agent process that exits (any code, a fault's SIGKILL included) no longer stops the
run: it is recorded (kind "exit") and the fleet reacts as designed (its neighbours hold).
--respawn starts it again RESPAWN_DELAY_S later (as ROS 2 launch's respawn does), a restart fault
at once; an agent whose new process reports "running" again counts as recovered. The run's
exit code and summary name every death and whether it recovered.
"""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from swarm.clock import NS_PER_S
from swarm.errors import LaunchError, SwarmError
from swarm.messages import AgentStatus, ClockSample, FleetCommand, FleetEvent, LockstepGate
from swarm.net import keys, transport

__all__ = [
    "FaultRunner",
    "Death",
    "EXIT_DIED",
    "RESPAWN_DELAY_S",
    "SETTLE_S",
    "check_fault_run",
    "gate_instants_ns",
    "judged_formation",
]

RESPAWN_DELAY_S = 1.0
# What agent_proc.__main__ takes for an isolate fault (it closes its Zenoh session) and a rejoin.
ISOLATION_SIGNALS = {"isolate": signal.SIGUSR1, "rejoin": signal.SIGUSR2}
SETTLE_S = 1.0  # wall seconds after the launcher sees a token change, for every peer to see it
CONDITION_TIMEOUT_S = 30.0  # a gate is released anyway after this (named in the log)
EXIT_DIED = 3  # swarm run's exit code: an agent process died during the run and did not come back


@dataclass
class Death:
    process: str
    agent: int | None
    exit_code: int | None
    stamp_ns: int
    t_s: float | None
    cause: str  # "fault faults[i]" or "exited by itself"
    recovered_t_s: float | None = None
    respawn_at: float | None = None  # wall monotonic when --respawn starts it again

    @property
    def recovered(self) -> bool:
        return self.recovered_t_s is not None

    def text(self) -> str:
        when = f"t = {self.t_s:.2f} s" if self.t_s is not None else "before the start"
        back = f"recovered at t = {self.recovered_t_s:.2f} s" if self.recovered else "not recovered"
        return f"{self.process} died ({self.cause}, exit code {self.exit_code}) at {when}: {back}"


def gate_instants_ns(t0_ns: int, faults: tuple[Any, ...], period_ns: int) -> list[int]:
    """Each fault's instant on the step grid: t0 + at_s rounded up to a whole period."""
    return [t0_ns + math.ceil(round(f.at_s * NS_PER_S) / period_ns) * period_ns for f in faults]


@dataclass
class _Gate:
    at_ns: int
    faults: list[Any]
    applied: bool = False
    seen_since: dict[int, float] = field(default_factory=dict)  # agent -> wall when its token changed
    started: float = 0.0
    released: bool = False


class FaultRunner:
    """Driven by the launcher's loop (poll(), every ~0.1 s), from its own thread only.

    agent_child(i) -> the current process.Child of agent i (or None); respawn(i) starts a new
    process of agent i and returns it."""

    def __init__(
        self,
        session: Any,
        fleet: str,
        faults: tuple[Any, ...],
        *,
        agents: list[int],
        agent_child: Callable[[int], Any],
        respawn: Callable[[int], Any],
        lockstep: bool,
        period_ns: int,
        respawn_dead: bool,
        log: Callable[[str], None] = print,
    ) -> None:
        self.fleet = fleet
        self.faults = tuple(faults)
        self.agents = list(agents)
        self._agent_child = agent_child
        self._respawn = respawn
        self.lockstep = lockstep
        self.period_ns = period_ns
        self.respawn_dead = respawn_dead
        self._log = log
        self._session = session
        self.t0_ns: int | None = None
        self.sim_ns: int | None = None
        self.gate_ns: int | None = None
        self.events: list[FleetEvent] = []
        self.deaths: list[Death] = []
        self._pending = list(self.faults)  # real time
        self._gates: list[_Gate] = []
        self._watched: dict[int, Any] = {}  # agent -> the Child whose death is not handled yet
        self._awaiting_recovery: dict[int, tuple[Death | None, int]] = {}  # agent -> (death, respawned recv ns)
        self._killed_by: dict[int, str] = {}
        drops = transport.DropCounter()
        pub = transport.BlockingPublisher if lockstep else transport.ReliablePublisher
        self._pub = pub(session, keys.fleet_events(fleet))
        self._cmds = transport.Inbox(session, keys.fleet_cmd(fleet), FleetCommand, drops)
        self._statuses = transport.Inbox(session, keys.all_agent_status(fleet), AgentStatus, drops)
        self._clock = transport.Inbox(session, keys.sim_clock(fleet), ClockSample, drops) if lockstep else None
        self._alive = transport.LivelinessWatcher(session, fleet, "agent")

    # --- time ------------------------------------------------------------------------------
    def now_ns(self) -> int:
        """The run's clock: sim time in lockstep (the latest clock sample), else wall time."""
        if self.lockstep:
            return self.sim_ns if self.sim_ns is not None else 0
        return time.time_ns()

    def mission_s(self, stamp_ns: int) -> float | None:
        if self.t0_ns is None or stamp_ns < self.t0_ns:
            return None
        return round((stamp_ns - self.t0_ns) / NS_PER_S, 9)

    def _event(self, kind: str, process: str, stamp_ns: int | None = None, **fields: Any) -> FleetEvent:
        stamp = self.now_ns() if stamp_ns is None else stamp_ns
        ev = FleetEvent(stamp_ns=stamp, t_s=self.mission_s(stamp), kind=kind, process=process, **fields)  # type: ignore[arg-type]
        self.events.append(ev)
        try:
            self._pub.put(ev)
        except SwarmError as exc:
            self._log(f"swarm run: event not published: {exc}")
        except Exception as exc:  # zenoh's own error: the event is still in the summary
            self._log(f"swarm run: event not published: {exc!r}")
        when = f"t = {ev.t_s:.3f} s" if ev.t_s is not None else "before t0"
        words = [kind, process, fields.get("action", ""), fields.get("detail", "")]
        self._log(f"swarm run: event at {when}: {' '.join(w for w in words if w)}")
        return ev

    # --- the loop ----------------------------------------------------------------------------
    def watch(self, agent_id: int, child: Any) -> None:
        """Agent agent_id runs as `child` from now on; its exit will be recorded."""
        self._watched[agent_id] = child

    def poll(self) -> None:
        for _key, cmd in self._cmds.drain():
            if cmd.kind == "start" and cmd.t0_ns is not None and self.t0_ns is None:
                self.t0_ns = cmd.t0_ns
                if self.lockstep and self.faults:
                    self._arm()
        if self._clock is not None:
            for _key, sample in self._clock.drain():
                if self.sim_ns is None or sample.stamp_ns >= self.sim_ns:
                    self.sim_ns = sample.stamp_ns
                    self.gate_ns = sample.gate_ns
        self._check_deaths()
        if self.t0_ns is not None:
            if self.lockstep:
                self._poll_gates()
            else:
                self._poll_real_time()
        self._check_respawns()
        self._check_recovered()

    def _arm(self) -> None:
        from swarm.net.gate import request_gate

        assert self.t0_ns is not None
        instants = gate_instants_ns(self.t0_ns, self.faults, self.period_ns)
        by_instant: dict[int, list[Any]] = {}
        for at, fault in zip(instants, self.faults, strict=True):
            by_instant.setdefault(at, []).append(fault)
        self._gates = [_Gate(at, fs) for at, fs in sorted(by_instant.items())]
        reply = request_gate(self._session, self.fleet, LockstepGate(op="arm", at_ns=sorted(by_instant)))
        if not reply.ok:
            raise LaunchError(f"lockstep fault gates refused by the plant: {reply.reason}")
        self._log(
            "swarm run: fault gates armed at sim t = "
            + ", ".join(f"{self.mission_s(g.at_ns):.3f}" for g in self._gates) + " s of mission time"
        )

    def _poll_real_time(self) -> None:
        assert self.t0_ns is not None
        now = time.time_ns()
        while self._pending and now >= self.t0_ns + round(self._pending[0].at_s * NS_PER_S):
            self._apply(self._pending.pop(0), now)

    def _poll_gates(self) -> None:
        from swarm.net.gate import request_gate

        if not self._gates:
            return
        gate = self._gates[0]
        if not gate.applied:
            if self.gate_ns != gate.at_ns:
                return
            gate.applied, gate.started = True, time.monotonic()
            self.sim_ns = gate.at_ns
            for fault in gate.faults:
                self._apply(fault, gate.at_ns)
        # What the gate's faults do must be seen before time goes on.
        alive = self._alive.alive()
        wall = time.monotonic()
        leave, join, waiting = [], [], []
        mute = [f.agent for f in gate.faults if f.action == "stop"]
        isolate = [f.agent for f in gate.faults if f.action == "isolate"]
        rejoin = [f.agent for f in gate.faults if f.action == "rejoin"]
        final: dict[int, str] = {}
        for fault in gate.faults:
            final[fault.agent] = "gone" if fault.action in ("kill", "stop", "isolate") else "back"
        for agent, want in final.items():
            seen = (str(agent) not in alive) if want == "gone" else (str(agent) in alive)
            if seen:
                gate.seen_since.setdefault(agent, wall)
            else:
                gate.seen_since.pop(agent, None)
            if not seen or wall - gate.seen_since[agent] < SETTLE_S:
                waiting.append(agent)
            if agent in isolate or agent in rejoin:
                continue  # it never left the barrier: it ticks on, cut off from Zenoh only
            (leave if want == "gone" else join).append(agent)
        if waiting and wall - gate.started < CONDITION_TIMEOUT_S:
            return
        if waiting:
            self._log(
                f"swarm run: fault gate at t = {self.mission_s(gate.at_ns):.3f} s: agents {waiting}"
                f" not seen gone or back within {CONDITION_TIMEOUT_S:g} s; releasing anyway"
            )
        reply = request_gate(
            self._session, self.fleet, LockstepGate(
                op="release", gate_ns=gate.at_ns, leave=leave, join=join, mute=mute, isolate=isolate, rejoin=rejoin
            )
        )
        if not reply.ok:
            raise LaunchError(f"lockstep fault gate at {gate.at_ns} not released: {reply.reason}")
        self._gates.pop(0)

    def _apply(self, fault: Any, stamp_ns: int) -> None:
        agent = fault.agent
        child = self._agent_child(agent)
        name = f"agent{agent}"
        alive = child is not None and child.alive()
        sent = False
        if fault.action in ("kill", "restart"):
            self._killed_by[agent] = f"fault faults[{fault.index}]: {fault.action}"
            sent = alive and child.signal(signal.SIGKILL)
        elif fault.action == "stop":
            sent = alive and child.signal(signal.SIGSTOP)
        elif fault.action == "cont":
            sent = alive and child.signal(signal.SIGCONT)
        elif fault.action in ("isolate", "rejoin"):
            # The agent closes its Zenoh session / opens a new one (agent_proc.isolation).
            sent = alive and child.signal(ISOLATION_SIGNALS[fault.action])
        detail = f"faults[{fault.index}]" + ("" if sent else " (the process was not running: nothing sent)")
        self._event("fault", name, stamp_ns, agent=agent, action=fault.action, detail=detail)
        if fault.action == "restart":
            if child is not None:
                try:
                    child.wait(5.0)
                except Exception:
                    self._log(f"swarm run: {name} not reaped 5 s after SIGKILL")
            self._check_deaths(stamp_ns)
            self._start_again(agent, stamp_ns, why=f"faults[{fault.index}]: restart")

    def _check_deaths(self, stamp_ns: int | None = None) -> None:
        for agent, child in list(self._watched.items()):
            code = child.poll()
            if code is None:
                continue
            del self._watched[agent]
            stamp = self.now_ns() if stamp_ns is None else stamp_ns
            cause = self._killed_by.pop(agent, "exited by itself")
            death = Death(f"agent{agent}", agent, code, stamp, self.mission_s(stamp), cause)
            self.deaths.append(death)
            self._event("exit", death.process, stamp, agent=agent, exit_code=code, detail=cause)
            if self.respawn_dead and not cause.endswith("restart"):
                death.respawn_at = time.monotonic() + RESPAWN_DELAY_S

    def _check_respawns(self) -> None:
        for death in self.deaths:
            if death.respawn_at is not None and time.monotonic() >= death.respawn_at:
                death.respawn_at = None
                self._start_again(death.agent, None, why="--respawn", death=death)

    def _start_again(self, agent: int | None, stamp_ns: int | None, why: str, death: Death | None = None) -> None:
        assert agent is not None
        if death is None:
            death = next((d for d in reversed(self.deaths) if d.agent == agent and not d.recovered), None)
        child = self._respawn(agent)
        self.watch(agent, child)
        self._awaiting_recovery[agent] = (death, time.time_ns())
        self._event("respawn", f"agent{agent}", stamp_ns, agent=agent, detail=why)

    def _check_recovered(self) -> None:
        statuses = self._statuses.drain()
        if not self._awaiting_recovery:
            return
        for key, status in statuses:
            agent = keys.parse_agent_id(key)
            if agent not in self._awaiting_recovery or status.state != "running":
                continue
            death, since = self._awaiting_recovery[agent]
            if not self.lockstep and status.stamp_ns < since:
                continue  # the killed process's last words
            del self._awaiting_recovery[agent]
            ev = self._event("recovered", f"agent{agent}", agent=agent, detail="running again in the mission")
            if death is not None:
                death.recovered_t_s = ev.t_s if ev.t_s is not None else 0.0

    # --- the end -------------------------------------------------------------------------------
    def unrecovered(self) -> list[Death]:
        return [d for d in self.deaths if not d.recovered]

    def close(self) -> None:
        for obj in (self._alive, self._clock, self._statuses, self._cmds, self._pub):
            if obj is None:
                continue
            try:
                obj.close()
            except SwarmError:
                pass


def check_fault_run(args: Any, scenario: Any, duration_s: float) -> None:
    """Refuse, before anything starts, fault runs this launcher cannot do."""
    for fault in scenario.faults:
        if fault.at_s >= duration_s:
            raise SwarmError(
                f"faults[{fault.index}].at_s = {fault.at_s:g}: after the mission's end (--duration {duration_s:g} s)"
            )
        if args.lockstep and fault.action == "restart":
            raise SwarmError(
                f"faults[{fault.index}].action = 'restart' with --lockstep: a new agent process is brought"
                " into the mission by the ground station's rejoiner, which is off in lockstep"
            )
    if args.respawn and args.lockstep:
        raise SwarmError("--respawn with --lockstep: the ground station's rejoiner, which brings a new agent"
                         " process into the mission, is off in lockstep")
    if (scenario.faults or args.respawn) and (args.secure or args.tls):
        raise SwarmError("[[faults]] and --respawn with --secure: the launcher's identity may not publish"
                         " events (its ACL is read-only)")


def judged_formation(report: dict) -> dict:
    """The formation numbers the run is judged on: with fault events, after the last of them
    the fleet reconverged (report "faults".judged), else the usual steady state."""
    judged = (report.get("faults") or {}).get("judged")
    return judged if judged else report.get("formation", {})
