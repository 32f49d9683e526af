"""The fleet-wide pause as one agent keeps it (pure: no I/O, no clock, no threads).

Every running agent publishes a PauseWish (swarm/<fleet>/agent/<id>/pause) and reads every
other agent's; each one runs this same FleetClock on what it holds, so all of them come to the
same mission clock without a leader:

- A wish: the agent holds for a stale or lost neighbour, or on a ground hold. It records its
  onset (since_ns) and the mission time it read then (mission_ns); it ends at clear_ns.
- The fleet is paused while any live agent wishes, and every agent holds. The mission clock
  stands at the earliest onset's mission time of the pause (an agent that heard late goes back
  to it: a few ticks of mission time, never more than the transport's latency), and never above
  the standing time any other paused clock publishes (frozen_ns), so clocks that weighed the
  same messages differently (one back from a freeze) still agree at the resume.
- Coast: a wish for silent neighbours (stale or lost) carries coast_until_ns, when their vehicles
  stop flying their last setpoint (last state + the vehicle's setpoint-loss time, which every
  agent announces in its messages: PX4 COM_OF_LOSS_T). Until then every agent flies its own last
  command (agent_proc.pause_sync; control.compute_command's coast), so the fleet moves as the
  silent vehicles do, then holds. The mission clock runs through the coast (the vehicles fly the
  mission's motion, to first order) and stands from its end; the pause's coast is its first
  wish's. A ground hold does not coast.
- Resume: once every wish of the pause is clear, at the common instant
  R = the latest clear_ns + margin, rounded up onto the mission grid t0 + k * period. Since R
  and the frozen mission time are computed from the messages, not from when they came, an
  agent that hears a clear late still resumes on the same clock (it only held longer).
- After a resume the clock is mission(t) = frozen + (t - R): d(t), the rotation and the
  translation go on from where they stopped. Each message carries the sender's anchor
  (frozen, R), so an agent that rejoins (a restart) takes the fleet's clock; a paused agent
  takes no anchor from a message (it works the resume out from the wishes: an agent that was
  frozen may announce a resume from its stale view before it hears the others).
- A dead agent's wish is forgotten (its liveliness token is gone: FleetClock.forget); its
  neighbours hold for it anyway, so the fleet stays paused while it is lost and resumes when
  it is back. If the only wishers died before anyone else wished, the pause ends at the
  instant this agent noticed + margin (a fallback: the neighbours' own wishes come first).
"""

from __future__ import annotations

from dataclasses import dataclass

from swarm.messages import PauseWish

__all__ = ["FleetClock", "PauseView", "snap_up"]


def snap_up(instant_ns: int, t0_ns: int, period_ns: int) -> int:
    """The first instant of the grid t0 + k * period at or after instant_ns."""
    k = -((t0_ns - instant_ns) // period_ns)  # ceil((instant - t0) / period)
    return t0_ns + k * period_ns


@dataclass(frozen=True)
class PauseView:
    """The fleet's pause at one tick, as this agent sees it."""

    paused: bool
    mission_ns: int  # the mission time of this instant (standing while paused)
    cause: str = ""  # "agent 2: neighbour 3 stale ..." while paused
    resume_at_ns: int | None = None  # the announced resume instant, once every wish is clear
    coast_until_ns: int | None = None  # the pause coasts until then (its first wish's silent vehicles)

    def coasting(self, now_ns: int) -> bool:
        """Fly the last command instead of stopping at now_ns (the first part of a pause for
        silent neighbours: their vehicles fly their last setpoint until their failsafe)."""
        return self.paused and self.coast_until_ns is not None and now_ns <= self.coast_until_ns

    def epoch_ns(self, now_ns: int) -> int:
        """The t0 the control law takes at now_ns (now - mission time)."""
        return now_ns - self.mission_ns


@dataclass
class _Wish:
    agent_id: int
    wishing: bool = False
    cause: str = ""
    since_ns: int = 0
    mission_ns: int = 0
    clear_ns: int | None = None
    stamp_ns: int = 0
    paused: bool = False
    frozen_ns: int | None = None  # where its clock stood when it sent this (paused only)
    coast_until_ns: int | None = None  # its silent neighbours' vehicles fly on until then
    setpoint_loss_ns: int | None = None  # its own vehicle flies on this long when it falls silent


class FleetClock:
    """One agent's view of the fleet pause and of the mission clock, for one mission (t0)."""

    def __init__(
        self, me: int, t0_ns: int, period_ns: int, margin_ns: int, setpoint_loss_ns: int | None = None
    ) -> None:
        self.me = me
        self.setpoint_loss_ns = setpoint_loss_ns  # this agent's vehicle's (its messages say it)
        self.t0_ns = t0_ns
        self.period_ns = max(int(period_ns), 1)
        self.margin_ns = max(int(margin_ns), 0)
        self.anchor_mission_ns = 0
        self.anchor_ns = t0_ns
        self.own = _Wish(me)
        self.others: dict[int, _Wish] = {}
        self.paused = False
        self.frozen_ns = 0
        self._fallback_ns: int | None = None
        self.heard = False  # a message of another agent of this mission came
        self.view = PauseView(paused=False, mission_ns=0)

    # --- inputs ---------------------------------------------------------------------------

    def observe(self, msg: PauseWish) -> bool:
        """Take another agent's message (ignored: our own, another mission, an older one)."""
        if msg.agent_id == self.me or msg.t0_ns != self.t0_ns:
            return False
        prev = self.others.get(msg.agent_id)
        if prev is not None and msg.stamp_ns < prev.stamp_ns:
            return False
        self.others[msg.agent_id] = _Wish(
            msg.agent_id, msg.wishing, msg.cause, msg.since_ns, msg.mission_ns, msg.clear_ns, msg.stamp_ns,
            msg.paused, msg.frozen_ns if msg.paused else None, msg.coast_until_ns, msg.setpoint_loss_ns,
        )
        self.heard = True
        if msg.anchor_ns > self.anchor_ns and not self.paused:
            # A resume we did not see (we joined late). Paused, we work the resume out from the
            # wishes ourselves: an agent that was frozen may announce one from a stale view.
            self.anchor_mission_ns, self.anchor_ns = msg.anchor_mission_ns, msg.anchor_ns
        return True

    def coast_until(self, silent_since_ns: dict[int, int]) -> int | None:
        """Until when the vehicles of silent neighbours fly their last setpoint: the earliest of
        (last state stamp + that vehicle's setpoint-loss time, from its messages, else ours)."""
        ends = []
        for agent_id, since_ns in silent_since_ns.items():
            other = self.others.get(agent_id)
            loss = other.setpoint_loss_ns if other is not None else None
            if loss is None:
                loss = self.setpoint_loss_ns
            if loss is not None:
                ends.append(since_ns + loss)
        return min(ends) if ends else None

    def forget(self, agent_id: int) -> None:
        """The agent is gone (liveliness): its wish no longer holds the fleet."""
        self.others.pop(agent_id, None)

    # --- the decision ---------------------------------------------------------------------

    def running_mission_ns(self, now_ns: int) -> int:
        return self.anchor_mission_ns + (now_ns - self.anchor_ns)

    def step(self, now_ns: int, own_cause: str, coast_until_ns: int | None = None) -> PauseView:
        """This agent's wish at now_ns ("" = none) and the fleet's pause that follows.
        coast_until_ns: a new wish's coast (coast_until(), for silent neighbours).
        Calling it again for the same instant and cause changes nothing."""
        self._own_wish(now_ns, own_cause, coast_until_ns)
        live = [self.own, *self.others.values()]
        active = [w for w in live if w.wishing or (w.clear_ns is not None and w.clear_ns > self.anchor_ns)]
        wishing = [w for w in active if w.wishing]
        if not active:
            if not self.paused:
                self.view = PauseView(paused=False, mission_ns=self.running_mission_ns(now_ns))
                return self.view
            # Every wisher of this pause is gone: resume at the instant we noticed + margin.
            if self._fallback_ns is None:
                self._fallback_ns = snap_up(now_ns + self.margin_ns, self.t0_ns, self.period_ns)
            self._stand(now_ns, self.frozen_ns)
            return self._resume_or_wait(now_ns, self._fallback_ns, "the agents that paused are gone")
        self._fallback_ns = None
        first = min(active, key=lambda w: (w.since_ns, w.agent_id))
        earliest = min(w.mission_ns for w in active)
        self._stand(max(now_ns, first.coast_until_ns or now_ns), earliest)
        cause = f"agent {first.agent_id}: {first.cause}"
        if wishing:
            self.view = PauseView(paused=True, mission_ns=self.frozen_ns, cause=cause, coast_until_ns=first.coast_until_ns)
            return self.view
        resume_ns = snap_up(max(w.clear_ns or 0 for w in active) + self.margin_ns, self.t0_ns, self.period_ns)
        return self._resume_or_wait(now_ns, resume_ns, cause, first.coast_until_ns)

    def _stand(self, now_ns: int, earliest_ns: int) -> None:
        """Where the clock stands in this pause (now_ns: the instant it stops, the end of the
        pause's coast if it has one): the earliest onset's mission time, and never
        above where any other paused clock says it stands (their messages carry it). Clocks can
        see a different earliest onset from the same messages (an agent back from a freeze ran
        a pause of its own on its stale view, resumed alone, and so counts its old wish as over
        where the others count it in, and takes its lone resume for a floor); taking the lowest
        standing time that any paused clock publishes makes them agree: in lockstep every
        paused agent holds every other paused agent's message of the previous tick
        (agent_proc.pause_sync), so at the resume tick all take the same minimum."""
        standing = [  # of this pause: sent since our last resume (not a paused agent's last word of an older one)
            w.frozen_ns for w in self.others.values()
            if w.paused and w.frozen_ns is not None and w.stamp_ns > self.anchor_ns
        ]
        if not self.paused:
            self.paused = True
            self.frozen_ns = min(self.running_mission_ns(now_ns), earliest_ns)
        else:
            self.frozen_ns = min(self.frozen_ns, earliest_ns)
        # Not below where our clock last resumed (it never runs back on our own wishes) ...
        self.frozen_ns = max(self.frozen_ns, self.anchor_mission_ns)
        # ... unless the fleet's paused clocks stand lower: a resume nobody else made (one back
        # from a freeze resumed alone on its stale view) is no floor for the fleet's.
        self.frozen_ns = min([self.frozen_ns, *standing])

    def _resume_or_wait(self, now_ns: int, resume_ns: int, cause: str, coast_until_ns: int | None = None) -> PauseView:
        if now_ns < resume_ns:
            self.view = PauseView(
                paused=True, mission_ns=self.frozen_ns, cause=cause, resume_at_ns=resume_ns, coast_until_ns=coast_until_ns
            )
            return self.view
        self.anchor_mission_ns, self.anchor_ns = self.frozen_ns, resume_ns
        self.paused = False
        self._fallback_ns = None
        self.view = PauseView(paused=False, mission_ns=self.running_mission_ns(now_ns))
        return self.view

    def _own_wish(self, now_ns: int, cause: str, coast_until_ns: int | None) -> None:
        own = self.own
        if cause and not own.wishing:
            # A coast flies the mission's motion (to first order) until its end: the clock stands
            # from there, where the vehicles stop.
            stop_ns = max(now_ns, coast_until_ns or now_ns)
            mission = self.frozen_ns if self.paused else self.running_mission_ns(stop_ns)
            self.own = _Wish(self.me, True, cause, now_ns, mission, None, now_ns, coast_until_ns=coast_until_ns)
        elif cause:
            own.cause = cause
        elif own.wishing:
            own.wishing = False
            own.clear_ns = now_ns

    # --- output ---------------------------------------------------------------------------

    def message(self, now_ns: int, seq: int) -> PauseWish:
        """This agent's PauseWish at now_ns (after step)."""
        own, view = self.own, self.view
        return PauseWish(
            agent_id=self.me,
            seq=seq,
            stamp_ns=now_ns,
            t0_ns=self.t0_ns,
            wishing=own.wishing,
            cause=own.cause,
            since_ns=own.since_ns,
            mission_ns=own.mission_ns,
            clear_ns=own.clear_ns,
            anchor_mission_ns=self.anchor_mission_ns,
            anchor_ns=self.anchor_ns,
            paused=view.paused,
            resume_at_ns=view.resume_at_ns,
            frozen_ns=self.frozen_ns if view.paused else None,
            coast_until_ns=own.coast_until_ns,
            setpoint_loss_ns=self.setpoint_loss_ns,
        )
