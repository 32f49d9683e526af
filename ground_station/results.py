"""What the ground station reports: per-agent result tables, its errors and their exit codes.

Pure data and formatting (no Zenoh), so the tables and the one-line reasons are unit-tested.

Exit codes (also in `swarm-ground --help`):
    0  success
    1  anything else (agents not ready in time, an agent in error, transport failure)
    2  bad scenario or usage (not rigid, degenerate, bad scaling signal, unknown key, bad flag)
    3  refused or missing agents (an upload refused or unanswered, a scenario agent not alive)
    4  a fleet command not acknowledged by every targeted agent (or refused by one)
    130 interrupted by SIGINT/SIGTERM (see ground_station.app)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from swarm.errors import (
    DesignError,
    NoAgentError,
    ScenarioError,
    SwarmError,
    UploadRefused,
)

__all__ = [
    "EXIT_OK",
    "EXIT_FAILURE",
    "EXIT_USAGE",
    "EXIT_AGENTS",
    "EXIT_NOT_ACKED",
    "EXIT_CODES_HELP",
    "GroundError",
    "AgentsMissing",
    "NoAgents",
    "UploadFailed",
    "CommandNotAcked",
    "NotReady",
    "FleetMatch",
    "match_fleet",
    "UploadResult",
    "UploadReport",
    "CommandResult",
    "CommandReport",
    "format_table",
    "exit_code_of",
    "id_list",
]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_AGENTS = 3
EXIT_NOT_ACKED = 4

EXIT_CODES_HELP = """exit codes:
  0  success
  1  anything else (agents not ready in time, an agent in error, transport failure)
  2  bad scenario or usage (not rigid, degenerate, bad scaling signal, bad key/flag)
  3  refused or missing agents (upload refused/unanswered, scenario agent not alive)
  4  a fleet command not acknowledged (or refused) by every targeted agent"""


def id_list(ids: Iterable[int]) -> str:
    return ", ".join(str(i) for i in sorted(ids))


class GroundError(SwarmError):
    """A ground-station failure; `exit_code` is what swarm-ground exits with."""

    exit_code = EXIT_FAILURE


class AgentsMissing(GroundError):
    """Scenario agents that are not alive in the fleet (by liveliness)."""

    exit_code = EXIT_AGENTS

    def __init__(self, fleet: str, missing: Iterable[int]) -> None:
        self.fleet = fleet
        self.missing = tuple(sorted(missing))
        ids = id_list(self.missing)
        if len(self.missing) == 1:
            text = f"agent {ids} missing: no agent {ids} in fleet {fleet!r}"
        else:
            text = f"agents {ids} missing: no agents {ids} in fleet {fleet!r}"
        super().__init__(text)


class NoAgents(GroundError):
    """No agent alive in the fleet (a command without a scenario found nobody to command)."""

    exit_code = EXIT_AGENTS

    def __init__(self, fleet: str, waited_s: float) -> None:
        self.fleet = fleet
        super().__init__(f"no agent alive in fleet {fleet!r} (waited {waited_s:g} s)")


class NotReady(GroundError):
    """Agents did not reach the awaited lifecycle state (or went to 'error')."""

    exit_code = EXIT_FAILURE


@dataclass(frozen=True)
class FleetMatch:
    """Scenario agents versus the agents alive in the fleet."""

    expected: tuple[int, ...]
    alive: tuple[int, ...]
    missing: tuple[int, ...]
    extra: tuple[int, ...]

    @property
    def ok(self) -> bool:
        return not self.missing

    def notes(self, fleet: str) -> list[str]:
        """Human lines for the extra agents (they are reported, not fatal)."""
        if not self.extra:
            return []
        word = "agent" if len(self.extra) == 1 else "agents"
        verb = "is" if len(self.extra) == 1 else "are"
        return [
            f"note: {word} {id_list(self.extra)} {verb} alive in fleet {fleet!r} but not in the"
            " scenario; they get no configuration and no command"
        ]


def match_fleet(expected: Iterable[int], alive: Iterable[int | str]) -> FleetMatch:
    """Compare scenario ids with liveliness ids (non-integer ids are extra, reported as is)."""
    exp = sorted(set(expected))
    live: set[int] = set()
    for ident in alive:
        try:
            live.add(int(ident))
        except (TypeError, ValueError):
            continue
    return FleetMatch(
        expected=tuple(exp),
        alive=tuple(sorted(live)),
        missing=tuple(i for i in exp if i not in live),
        extra=tuple(sorted(live - set(exp))),
    )


# --- tables ----------------------------------------------------------------------------------


def format_table(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> list[str]:
    """A plain left-aligned text table (numbers right-aligned)."""
    text_rows = [[_cell(v) for v in row] for row in rows]
    widths = [len(h) for h in headers]
    for row in text_rows:
        for i, cell in enumerate(row):
            widths[i] = max(widths[i], len(cell))
    numeric = [
        all(_is_number(row[i]) for row in text_rows if row[i] not in ("", "-")) and bool(text_rows)
        for i in range(len(headers))
    ]

    def line(cells: Sequence[str]) -> str:
        out = []
        for i, cell in enumerate(cells):
            out.append(cell.rjust(widths[i]) if numeric[i] else cell.ljust(widths[i]))
        return "  ".join(out).rstrip()

    lines = [line(list(headers)), "  ".join("-" * w for w in widths)]
    lines += [line(r) for r in text_rows]
    return lines


def _cell(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# --- upload ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class UploadResult:
    """One agent's upload outcome. result: acked | refused | missing | timeout | error."""

    agent_id: int
    result: str
    reason: str = ""
    round_trip_ms: float | None = None
    attempts: int = 1
    config_id: int | None = None

    @property
    def ok(self) -> bool:
        return self.result == "acked"

    def sentence(self) -> str:
        match self.result:
            case "acked":
                return f"agent {self.agent_id} acked"
            case "refused":
                return f"agent {self.agent_id} refused: {self.reason}"
            case "missing":
                return f"agent {self.agent_id} missing: {self.reason}"
            case "timeout":
                return f"agent {self.agent_id} did not answer: {self.reason}"
        return f"agent {self.agent_id}: {self.reason}"


@dataclass(frozen=True)
class UploadReport:
    results: tuple[UploadResult, ...]

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results)

    @property
    def failed(self) -> tuple[UploadResult, ...]:
        return tuple(r for r in self.results if not r.ok)

    def table(self) -> list[str]:
        return format_table(
            ("agent", "result", "round trip ms", "attempts", "reason"),
            (
                (r.agent_id, r.result, r.round_trip_ms, r.attempts, r.reason)
                for r in sorted(self.results, key=lambda r: r.agent_id)
            ),
        )

    def reason(self) -> str:
        """One line naming every failed agent and why (empty if all acked)."""
        return "; ".join(r.sentence() for r in sorted(self.failed, key=lambda r: r.agent_id))


class UploadFailed(GroundError):
    """At least one agent did not ack its configuration: nothing may start."""

    exit_code = EXIT_AGENTS

    def __init__(self, report: UploadReport) -> None:
        self.report = report
        super().__init__(report.reason())


# --- commands --------------------------------------------------------------------------------


@dataclass(frozen=True)
class CommandResult:
    """One agent's answer to a fleet command. result: acked | refused | no ack."""

    agent_id: int
    result: str
    reason: str = ""
    latency_ms: float | None = None  # ack stamp - command issue time (same wall clock)
    stamp_ns: int | None = None

    @property
    def ok(self) -> bool:
        return self.result == "acked"

    def sentence(self, kind: str) -> str:
        if self.result == "refused":
            # Agents often prefix their reason with the command ("hold: not running"): say it once.
            reason = self.reason.removeprefix(f"{kind}: ")
            return f"agent {self.agent_id} refused {kind}: {reason}"
        if self.result == "no ack":
            return f"agent {self.agent_id} did not ack {kind}"
        return f"agent {self.agent_id} acked {kind}"


@dataclass(frozen=True)
class CommandReport:
    kind: str
    cmd_id: str
    issued_ns: int
    t0_ns: int | None
    results: tuple[CommandResult, ...]

    @property
    def ok(self) -> bool:
        return bool(self.results) and all(r.ok for r in self.results)

    @property
    def failed(self) -> tuple[CommandResult, ...]:
        return tuple(r for r in self.results if not r.ok)

    @property
    def last_ack_ns(self) -> int | None:
        stamps = [r.stamp_ns for r in self.results if r.ok and r.stamp_ns]
        return max(stamps) if stamps else None

    def table(self) -> list[str]:
        return format_table(
            ("agent", self.kind, "ack ms", "reason"),
            (
                (r.agent_id, r.result, r.latency_ms, r.reason)
                for r in sorted(self.results, key=lambda r: r.agent_id)
            ),
        )

    def reason(self) -> str:
        if not self.results:
            return f"{self.kind}: no agent to command"
        return "; ".join(
            r.sentence(self.kind) for r in sorted(self.failed, key=lambda r: r.agent_id)
        )


class CommandNotAcked(GroundError):
    """A fleet command that some targeted agent did not ack (or refused)."""

    exit_code = EXIT_NOT_ACKED

    def __init__(self, report: CommandReport) -> None:
        self.report = report
        super().__init__(report.reason())


def exit_code_of(exc: BaseException) -> int:
    """The swarm-ground exit code for an error."""
    if isinstance(exc, GroundError):
        return exc.exit_code
    if isinstance(exc, ScenarioError | DesignError):
        return EXIT_USAGE
    if isinstance(exc, UploadRefused | NoAgentError):
        return EXIT_AGENTS
    if isinstance(exc, SwarmError):
        return EXIT_FAILURE
    return EXIT_FAILURE
