"""Re-formation: the fleet flies on without an agent that is lost ([recovery] on_agent_lost =
"reform", swarm/formation/recovery.py), and takes it back when it returns.

`Reformer` runs from the monitor's loop (step(), the caller's thread; never from a Zenoh
callback). Once the mission has started it watches the agents' liveliness on the run's clock
(sim time in lockstep):
- an agent whose token is gone for lost_after_s of mission time is lost: the members still
  alive get a new framework (recovery.survivor_framework: the same shape without it, completed
  to minimal rigidity) as one more phase of their configuration, uploaded to each with
  acknowledgement, which they all switch to on the same control tick (the [[phases]] switch:
  swarm/formation/phase_law.py). The mission goes on with the same motion and scaling.
- an agent that was lost and is alive again rejoins at the next switch, REJOIN_AFTER_S later
  (later again, by as much, until its status says it flies the mission: "running" or "holding"
  with the mission's t0, stamped after it came back): every member and it get the framework of
  them all again (the scenario's own once every agent is back), the same way.
If a member refuses or does not answer, the members that took the new configuration get their
previous one back, and the fleet flies on as before (the lost agent's neighbours hold: "pause").
Every switch, refusal, loss and return is a FleetEvent on swarm/<fleet>/events (source "ground").

Lockstep (deterministic). The instant of a switch is fixed in sim time and the upload happens
while sim time stands: when the loss is first seen at sim instant T (the fault gate's instant if
sim time stands at one, as when `swarm run` kills the agent) the ground station arms a gate of
the plant (swarm.net.gate) at T + lost_after_s on the step grid; at that gate it uploads, with
the switch SWITCH_TICKS periods later, and releases the gate once every member acked. So the
same run switches on the same tick on any machine. In real time the switch is SWITCH_LEAD_S
after the decision, on the control grid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ground_station.mission import Mission, new_config_id
from ground_station.results import id_list
from ground_station.station import IN_MISSION_STATES, GroundStation
from swarm.clock import NS_PER_S
from swarm.errors import SwarmError
from swarm.messages import AgentConfig, FleetEvent, LockstepGate
from swarm.net import keys, transport

__all__ = ["Reformer", "SWITCH_TICKS", "SWITCH_LEAD_S", "REJOIN_AFTER_S"]

SWITCH_TICKS = 5  # lockstep: the switch this many control periods after the gate (agents need > 2)
SWITCH_LEAD_S = 0.5  # real time: the switch this long after the decision (the upload's time)
REJOIN_AFTER_S = 2.0  # a lost agent alive again rejoins at a switch this long after (again, until it flies)


@dataclass
class _Plan:
    why: str  # "lost" | "back"
    agents: list[int]  # the lost or returning agents
    due_ns: int  # run clock: when to switch (lockstep: the gate instant)
    gate: bool = False  # lockstep: a plant gate is armed at due_ns


@dataclass
class Switch:
    """A switch the fleet took (or refused), as report.json lists it."""

    t_s: float  # mission time of the decision
    switch_s: float | None
    why: str
    agents: list[int]
    edges: list[list[int]] = field(default_factory=list)  # 1-based (tail, head)
    added_edges: list[list[int]] = field(default_factory=list)
    ok: bool = True
    detail: str = ""


class Reformer:
    """Re-forms the fleet around lost agents (see the module doc). rejoiner: its configs are
    kept current, so an agent it brings back gets what the fleet flies."""

    def __init__(
        self,
        station: GroundStation,
        mission: Mission,
        *,
        t0_ns: int,
        lockstep: bool,
        gate_ns: Callable[[], int | None] = lambda: None,
        rejoiner: Any = None,
        log: Callable[[str], None] = lambda _line: None,
    ) -> None:
        from swarm.formation.design import design_formation

        scenario = mission.scenario
        self.station = station
        self.scenario = scenario
        self.design = mission.design if mission.design is not None else design_formation(scenario)
        self.recovery = scenario.recovery
        self.ids = tuple(mission.agent_ids)
        self.configs: dict[int, AgentConfig] = dict(mission.configs)
        self.members = set(self.ids)  # the agents of the framework the fleet flies
        self.lost: set[int] = set()
        self.t0_ns = int(t0_ns)
        self.lockstep = lockstep
        self.period_ns = int(round(NS_PER_S / float(scenario.rate_hz)))
        self._gate_ns = gate_ns
        self.rejoiner = rejoiner
        self.log = log
        self.gone_since: dict[int, int] = {}  # agent -> run-clock ns its token was first seen gone
        self.back_since: dict[int, int] = {}
        self.plans: list[_Plan] = []
        self.switches: list[Switch] = []
        self._fresh: list[str] = []
        pub = transport.BlockingPublisher if lockstep else transport.ReliablePublisher
        self._pub = pub(station.session, keys.fleet_events(station.fleet))

    def close(self) -> None:
        try:
            self._pub.close()
        except Exception:  # the session may be closing already
            pass

    # --- time ------------------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The run's clock; in lockstep the gate's instant while sim time stands at one."""
        held = self._gate_ns() if self.lockstep else None
        return held if held is not None else self.station.clock.now_ns()

    def _mission_s(self, stamp_ns: int) -> float:
        return round((stamp_ns - self.t0_ns) / NS_PER_S, 9)

    def _grid_ceil(self, stamp_ns: int) -> int:
        ticks = -(-(stamp_ns - self.t0_ns) // self.period_ns)
        return self.t0_ns + ticks * self.period_ns

    # --- events ------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        self._fresh.append(text)
        self.log(text)

    def drain_events(self) -> list[str]:
        out, self._fresh = self._fresh, []
        return out

    def busy(self) -> set[int]:
        return set()

    def _event(self, kind: str, stamp_ns: int, *, process: str = "ground", **fields: Any) -> None:
        ev = FleetEvent(
            stamp_ns=stamp_ns, t_s=self._mission_s(stamp_ns), kind=kind, process=process,  # type: ignore[arg-type]
            source="ground", **fields,
        )
        try:
            self._pub.put(ev)
        except Exception as exc:  # the event is in the log still
            self._say(f"event not published: {exc!r}")

    # --- the loop ------------------------------------------------------------------------------
    def step(self) -> None:
        """One pass: notice losses and returns, plan switches, make the due ones."""
        now = self._now_ns()
        if now < self.t0_ns:
            return
        alive = self.station.alive_agents()
        statuses = {a: st for a, (st, _recv) in self.station.statuses().items()}
        for aid in self.ids:
            if aid in alive:
                self.gone_since.pop(aid, None)
            elif aid in self.members and aid not in self.lost:
                if aid not in self.gone_since:
                    self.gone_since[aid] = now
                    self._plan_loss(aid, now)
            if aid in self.lost and aid in alive and aid not in self.back_since:
                # Its token is back: it rejoins at a switch REJOIN_AFTER_S later, once it is
                # flying the mission again (checked there, on the run's clock).
                self.back_since[aid] = now
                self._say(f"agent {aid} alive again at t = {self._mission_s(now):.3f} s: it rejoins at the next switch")
                self._plan(_Plan("back", [aid], now + round(REJOIN_AFTER_S * NS_PER_S)))
            elif aid not in alive:
                self.back_since.pop(aid, None)
        for plan in list(self.plans):
            if plan.gate and self._gate_ns() != plan.due_ns:
                if self.station.clock.now_ns() <= plan.due_ns:
                    continue
                # Sim time went past the gate without standing at it for us (another gate at the
                # same instant was released first): switch now, as in real time.
                self._say(f"the switch gate at t = {self._mission_s(plan.due_ns):.3f} s was missed: switching late")
                plan.gate = False
            elif now < plan.due_ns:
                continue
            self.plans.remove(plan)
            try:
                self._make(plan, alive, statuses)
            finally:
                if plan.gate and not any(p.gate and p.due_ns == plan.due_ns for p in self.plans):
                    self._release(plan.due_ns)

    def _plan_loss(self, aid: int, now: int) -> None:
        lost_ns = now + round(self.recovery.lost_after_s * NS_PER_S)
        self._say(
            f"agent {aid} not alive at t = {self._mission_s(now):.3f} s: lost unless back by"
            f" t = {self._mission_s(lost_ns):.3f} s (lost_after_s {self.recovery.lost_after_s:g})"
        )
        self._plan(_Plan("lost", [aid], lost_ns))

    def _plan(self, plan: _Plan) -> None:
        if self.lockstep:
            plan.due_ns = self._grid_ceil(plan.due_ns)
            plan.gate = self._arm(plan.due_ns)
        self.plans.append(plan)

    def _arm(self, at_ns: int) -> bool:
        """Lockstep: a plant gate at at_ns (False: the plant refused it, e.g. already past)."""
        from swarm.net.gate import request_gate

        try:
            reply = request_gate(self.station.session, self.station.fleet, LockstepGate(op="arm", at_ns=[at_ns]))
        except SwarmError as exc:
            self._say(f"no gate for the switch at t = {self._mission_s(at_ns):.3f} s: {exc}")
            return False
        if not reply.ok:
            self._say(f"no gate for the switch at t = {self._mission_s(at_ns):.3f} s: {reply.reason}")
        return bool(reply.ok)

    def _release(self, gate_ns: int) -> None:
        from swarm.net.gate import request_gate

        try:
            reply = request_gate(self.station.session, self.station.fleet, LockstepGate(op="release", gate_ns=gate_ns))
        except SwarmError as exc:
            self._say(f"the switch gate at t = {self._mission_s(gate_ns):.3f} s not released: {exc}")
            return
        if not reply.ok:
            self._say(f"the switch gate at t = {self._mission_s(gate_ns):.3f} s not released: {reply.reason}")

    # --- a switch --------------------------------------------------------------------------------
    def _make(self, plan: _Plan, alive: set[int], statuses: dict[int, Any]) -> None:
        now = plan.due_ns if plan.gate else self._now_ns()
        if plan.why == "lost":
            gone = [a for a in plan.agents if a not in alive]
            if not gone:
                self._say(f"agents {id_list(plan.agents)} back before lost_after_s: no switch")
                return
            for a in gone:
                self.gone_since.pop(a, None)
                if a not in self.lost:
                    self.lost.add(a)
                    self._event("lost", now, process=f"agent{a}", agent=a,
                                detail=f"liveliness gone for lost_after_s = {self.recovery.lost_after_s:g} s")
            if not any(a in self.members for a in gone):
                return  # an earlier switch left them out already (they were gone at it)
        else:
            ready, waiting = [], []
            for a in plan.agents:
                if a not in self.lost or a not in alive or a not in self.back_since:
                    continue  # gone again (the loss logic has it) or back in already
                st = statuses.get(a)
                flying = (
                    st is not None and st.state in IN_MISSION_STATES and st.mission_t0_ns == self.t0_ns
                    and st.stamp_ns >= self.back_since[a]
                )
                (ready if flying else waiting).append(a)
            if waiting:  # not flying the mission yet (e.g. taking off again after its failsafe)
                self._plan(_Plan("back", waiting, now + round(REJOIN_AFTER_S * NS_PER_S)))
            if not ready:
                return
            for a in ready:
                self._event("back", now, process=f"agent{a}", agent=a, detail="alive and running in the mission again")
            plan = _Plan("back", ready, plan.due_ns, plan.gate)
        # The members: every agent alive in the mission that is not lost, and the lost ones back.
        members = sorted(
            a for a in self.ids
            if a in alive and (a not in self.lost or (plan.why == "back" and a in plan.agents))
        )
        if plan.gate:
            switch_ns = now + SWITCH_TICKS * self.period_ns
        else:
            switch_ns = self._grid_ceil(now + round(SWITCH_LEAD_S * NS_PER_S))
        at_s = self._mission_s(switch_ns)
        why = f"agents {id_list(plan.agents)} {'lost' if plan.why == 'lost' else 'back'}"
        self._switch(members, at_s, now, why)

    def _refused(self, now: int, members: list[int], at_s: float, why: str, detail: str) -> None:
        self.switches.append(Switch(self._mission_s(now), None, why, members, ok=False, detail=detail))
        self._say(f"re-formation refused ({why}): {detail}; the fleet flies on as before")
        self._event("reform", now, action="refused", agents=members, detail=f"{why}: {detail}")

    def _switch(self, members: list[int], at_s: float, now: int, why: str) -> None:
        from swarm.formation.recovery import reform_configs

        cid = new_config_id()
        try:
            configs, sub = reform_configs(self.scenario, self.design, self.configs, members, at_s, cid)
        except SwarmError as exc:
            self._refused(now, members, at_s, why, str(exc))
            return
        report = self.station.upload(configs)
        if not report.ok:
            taken = [r.agent_id for r in report.results if r.ok]
            if taken:
                self.station.upload({a: self.configs[a] for a in taken})
            self._refused(now, members, at_s, why, f"not every member took it ({report.reason()});"
                          f" agents {id_list(taken) or '-'} got their previous configuration back")
            return
        self.configs.update(configs)
        if self.rejoiner is not None:
            self.rejoiner.configs.update(configs)
        for a in sorted(self.members - set(members) - self.lost):
            # Gone at this switch but not judged lost yet (its own lost_after_s runs on): it is
            # out of the framework now, so it counts as lost, and comes back like one.
            self.lost.add(a)
            self._event("lost", now, process=f"agent{a}", agent=a, detail="not alive at the switch of the others")
        self.members = set(members)
        for a in members:
            self.lost.discard(a)
            self.back_since.pop(a, None)
        edges = [[int(t) + 1, int(h) + 1] for t, h in sub.edges.tolist()]
        added = [[a + 1, b + 1] for a, b in sub.added]
        self.switches.append(Switch(self._mission_s(now), at_s, why, members, edges, added))
        plus = f", added {', '.join(f'{a}-{b}' for a, b in added)}" if added else ""
        self._say(
            f"re-formation ({why}): agents {id_list(members)} switch to {len(edges)} edges{plus}"
            f" at t = {at_s:.3f} s (config {cid}, acked by all)"
        )
        self._event(
            "reform", now, action="switch", switch_s=at_s, agents=members, edges=edges, added_edges=added,
            config_id=cid, detail=why,
        )

