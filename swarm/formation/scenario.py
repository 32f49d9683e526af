"""Scenario files (TOML): typed decode, validation with errors that name the key, initial conditions.

The format is in docs/design.md; the keys this module adds are documented at the top of
scenarios/paper_square.toml. Loading validates everything a run depends on: shapes, finite
numbers, edges, distances, the scaling signal over [0, duration_s], rigidity and degeneracy of
the desired shape. A loaded `Scenario` holds 0-based numpy arrays (ids are 1-based in the file).

Frames. Scenario coordinates are the formation's: x = north, y = east and, in 3D, z = up
(height above agents.altitude_m). In the world NED frame of the plant:
    2D: (x, y)    -> (north, east, down) = (x, y, -altitude_m)
    3D: (x, y, z) -> (x, y, -(altitude_m + z))
Vehicles start landed at (x0, y0, 0) below their initial position and take off to their own
altitude: altitude_m in 2D, altitude_m + z0_i in 3D (so the 3D start is not coplanar).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import msgspec
import numpy as np

from swarm.errors import RigidityError, ScalingError, ScenarioError
from swarm.formation import scaling as scaling_signals
from swarm.formation.graph import Framework, edges_from_ids, edges_to_ids, henneberg_framework
from swarm.formation.rigidity import RigidityReport, check_rigidity, rigidity_matrix
from swarm.messages import ScalingNone, ScalingSpec

__all__ = [
    "SCENARIO_DIR",
    "Scenario",
    "bundled",
    "load_scenario",
    "parse_scenario",
    "initial_conditions",
    "ground_positions_ned_m",
    "takeoff_altitudes_m",
    "to_world_ned_m",
    "velocity_to_world_ned_m_s",
    "scenario_toml",
    "henneberg_scenario_toml",
]

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
COMPONENTS = ("translation", "rotation", "scaling")


# --- the file, as typed sections ------------------------------------------------------------


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class _Formation(_Section):
    positions: list[list[float]]
    edges: list[tuple[int, int]]
    gain: float


class _Motion(_Section):
    velocity: list[float] | None = None
    angular_velocity: float | list[float] | None = None


class _Vectors(_Section):
    mu: list[float]
    mu_tilde: list[float]


class _Parameters(_Section):
    translation: _Vectors | None = None
    rotation: _Vectors | None = None
    scaling: _Vectors | None = None


class _Initial(_Section):
    positions: list[list[float]] | None = None
    perturbation_m: float = 0.0
    seed: int = 0
    headings_deg: Literal["random"] | list[float] = "random"


class _Agents(_Section):
    rate_hz: float = 50.0
    altitude_m: float = 10.0
    neighbour_timeout_s: float = 0.5
    # Where in the control period the law is evaluated (states extrapolated there): 0 = at the
    # tick, 0.5 = the middle of the zero-order hold the vehicle then flies (a second-order hold
    # error instead of a first-order one: 0.0087 m -> 0.0020 m on the paper square at 50 Hz).
    hold_lead: float = 0.5
    # The vehicles' autopilot: "px4" or "ardupilot" for all, or one per agent (a mixed fleet).
    autopilot: str | list[str] = "px4"


class _File(_Section):
    name: str
    duration_s: float
    formation: _Formation
    description: str = ""
    motion: _Motion = msgspec.field(default_factory=_Motion)
    # kind + the signal's fields + compensate_rotation; the signal is decoded into ScalingSpec.
    scaling: dict[str, Any] = msgspec.field(default_factory=dict)
    parameters: _Parameters = msgspec.field(default_factory=_Parameters)
    initial: _Initial = msgspec.field(default_factory=_Initial)
    agents: _Agents = msgspec.field(default_factory=_Agents)
    phases: list[dict[str, Any]] = []  # validated by swarm.formation.phases
    safety: dict[str, Any] | None = None  # validated by swarm.formation.safety
    faults: list[dict[str, Any]] = []  # validated by swarm.formation.faults


AUTOPILOTS = ("px4", "ardupilot")


def _autopilots(value: str | list[str], n: int) -> tuple[str, ...]:
    names = [value] * n if isinstance(value, str) else list(value)
    if len(names) != n:
        raise ScenarioError(f"agents.autopilot has {len(names)} entries for {n} agents (give one, or one per agent)")
    for k, name in enumerate(names):
        if name not in AUTOPILOTS:
            where = "" if isinstance(value, str) else f"[{k}]"
            raise ScenarioError(f"agents.autopilot{where} = {name!r}: expected one of {', '.join(AUTOPILOTS)}")
    return tuple(names)


# --- the validated scenario -----------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Arrays are 0-based; positions in scenario coordinates, m."""

    name: str
    description: str
    duration_s: float
    positions_m: np.ndarray  # (n, m) desired shape p*
    edges: np.ndarray  # (E, 2) 0-based (tail, head)
    gain: float  # c
    velocity_m_s: np.ndarray | None  # [motion] velocity if given, (m,)
    angular_velocity_rad_s: float | np.ndarray | None  # [motion] angular_velocity if given
    scaling: ScalingSpec
    compensate_rotation: bool
    explicit_parameters: dict[str, tuple[np.ndarray, np.ndarray]]  # component -> (mu, mu_tilde)
    initial_positions_m: np.ndarray  # (n, m) where the agents start (scenario coordinates)
    headings_rad: np.ndarray  # (n,) initial yaw in the world NED frame
    rate_hz: float
    altitude_m: float
    neighbour_timeout_s: float
    rigidity: RigidityReport
    hold_lead: float = 0.5  # fraction of the control period the law is evaluated ahead (asked)
    autopilots: tuple[str, ...] = ()  # per agent: "px4" | "ardupilot" (empty: all px4)
    loop_gain: float = 0.0  # T c lambda_max: the sampled loop's fastest mode (fastest_mode)
    source_toml: str = ""
    path: Path | None = None
    phases: tuple[Any, ...] = ()  # swarm.formation.phases.Phase, after the base (t = 0)
    safety: Any = None  # swarm.formation.safety.Safety ([safety]), or None: no limits
    faults: tuple[Any, ...] = ()  # swarm.formation.faults.Fault ([[faults]]), in time order

    @property
    def effective_hold_lead(self) -> float:
        """The hold lead the agents use: agents.hold_lead, reduced so the fastest mode keeps
        half its stability margin. With lead l the sampled loop of a mode with a = T c lambda
        is x' = (1 - a) x - a l w, w' = -a x - a l w (w: the last step flown), stable for
        a < 2 / (1 + 2 l); the lead is kept only while a (1 + 2 l) <= 1."""
        a = self.loop_gain
        if a <= 0.0 or a * (1.0 + 2.0 * self.hold_lead) <= 1.0:
            return self.hold_lead
        return max(0.0, min(self.hold_lead, (1.0 / a - 1.0) / 2.0))

    @property
    def n_agents(self) -> int:
        return int(self.positions_m.shape[0])

    @property
    def dims(self) -> int:
        return int(self.positions_m.shape[1])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def desired_distances_m(self) -> np.ndarray:
        """d_k*, (E,)."""
        z = self.positions_m[self.edges[:, 0]] - self.positions_m[self.edges[:, 1]]
        return np.linalg.norm(z, axis=1)

    @property
    def framework(self) -> Framework:
        return Framework(self.positions_m, self.edges)

    @property
    def edge_ids(self) -> list[list[int]]:
        return edges_to_ids(self.edges)


def bundled(name: str) -> Path:
    """Path of a bundled scenario in /work/main/scenarios ('paper_square' or 'paper_square.toml')."""
    path = SCENARIO_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(f"no bundled scenario {name!r} (have: {known})")
    return path


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; ScenarioError (or a subclass) names the bad key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario: {exc.strerror}") from None
    return parse_scenario(text, path=path)


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_FIELD = re.compile(r"field `([^`]+)`")


def _decode_error(exc: msgspec.ValidationError, prefix: str = "") -> ScenarioError:
    """msgspec's 'Expected int - at `$.formation.edges[2]`' -> 'formation.edges[2]: expected int'."""
    match = _AT.match(str(exc))
    msg = match.group("msg") if match else str(exc)
    path = (match.group("path") if match else "") or ""
    path = prefix + path
    field = _FIELD.search(msg)
    if msg.startswith("Object contains unknown field") and field:
        path, msg = f"{path}.{field.group(1)}", "unknown key"
    elif msg.startswith("Object missing required field") and field:
        path, msg = f"{path}.{field.group(1)}", "missing required key"
    path = path.lstrip(".") or "scenario"
    return ScenarioError(f"{path}: {msg[:1].lower() + msg[1:]}")


def parse_scenario(text: str, path: Path | None = None) -> Scenario:
    """Validate a scenario given as TOML text (see load_scenario)."""
    where = f"{path}: " if path else ""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}TOML syntax error: {exc}") from None
    try:
        file = msgspec.convert(raw, _File)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{where}{_decode_error(exc)}") from None
    try:
        return _validate(file, text, path)
    except ScenarioError as exc:
        if where:
            raise type(exc)(f"{where}{exc}") from None
        raise


def _finite(key: str, value: float) -> float:
    if not math.isfinite(value):
        raise ScenarioError(f"{key} = {value} is not a finite number")
    return float(value)


def _positive(key: str, value: float) -> float:
    if _finite(key, value) <= 0.0:
        raise ScenarioError(f"{key} = {value} must be > 0")
    return float(value)


def _matrix(
    key: str, rows: list[list[float]], n_rows: int | None, n_cols: int | None
) -> np.ndarray:
    """A finite (rows, 2|3) matrix; errors name the row and the column."""
    if not rows:
        raise ScenarioError(f"{key}: is empty")
    if n_rows is not None and len(rows) != n_rows:
        raise ScenarioError(f"{key}: has {len(rows)} rows, expected one per agent ({n_rows})")
    width = len(rows[0]) if n_cols is None else n_cols
    if width not in (2, 3):
        raise ScenarioError(f"{key}[0]: has {width} coordinates; positions need 2 (2D) or 3 (3D)")
    for i, row in enumerate(rows):
        if len(row) != width:
            raise ScenarioError(
                f"{key}[{i}]: has {len(row)} coordinates, expected {width} like every other row"
            )
        for j, value in enumerate(row):
            _finite(f"{key}[{i}][{j}]", value)
    return np.asarray(rows, dtype=float)


def _vector(key: str, values: list[float], length: int, what: str) -> np.ndarray:
    if len(values) != length:
        raise ScenarioError(f"{key}: has {len(values)} values, expected {length} ({what})")
    for j, value in enumerate(values):
        _finite(f"{key}[{j}]", value)
    return np.asarray(values, dtype=float)


def _validate_edges(edge_ids: list[tuple[int, int]], n: int, positions: np.ndarray) -> np.ndarray:
    if not edge_ids:
        raise ScenarioError("formation.edges: is empty")
    seen: dict[tuple[int, int], int] = {}
    for k, (tail, head) in enumerate(edge_ids):
        key = f"formation.edges[{k}]"
        for role, agent in (("tail", tail), ("head", head)):
            if not 1 <= agent <= n:
                raise ScenarioError(
                    f"{key} = [{tail}, {head}]: {role} agent {agent} does not exist (agents are 1..{n})"
                )
        if tail == head:
            raise ScenarioError(f"{key} = [{tail}, {head}]: self edge (agent {tail} to itself)")
        pair = (min(tail, head), max(tail, head))
        if pair in seen:
            raise ScenarioError(
                f"{key} = [{tail}, {head}]: duplicate of formation.edges[{seen[pair]}]"
                f" (agents {pair[0]} and {pair[1]} are already joined)"
            )
        seen[pair] = k
        distance = float(np.linalg.norm(positions[tail - 1] - positions[head - 1]))
        if distance <= 0.0:
            raise ScenarioError(
                f"{key} = [{tail}, {head}]: desired distance {distance:g} m; agents {tail} and {head}"
                " coincide in formation.positions"
            )
    return edges_from_ids([list(e) for e in edge_ids])


def _scaling(table: dict[str, Any], duration_s: float) -> tuple[ScalingSpec, bool]:
    table = dict(table)
    compensate = table.pop("compensate_rotation", False)
    if not isinstance(compensate, bool):
        raise ScenarioError(f"scaling.compensate_rotation = {compensate!r} must be true or false")
    if not table:
        return ScalingNone(), compensate
    try:
        spec = msgspec.convert(table, ScalingSpec)
    except msgspec.ValidationError as exc:
        raise _decode_error(exc, prefix=".scaling") from None
    try:
        scaling_signals.validate(spec, duration_s)
    except ScalingError as exc:
        text = str(exc)
        raise ScalingError(text if text.startswith("scaling") else f"scaling: {text}") from None
    return spec, compensate


def _validate(file: _File, text: str, path: Path | None) -> Scenario:
    duration_s = _positive("duration_s", file.duration_s)
    form = file.formation
    positions = _matrix("formation.positions", form.positions, None, None)
    n, m = positions.shape
    edges = _validate_edges(form.edges, n, positions)
    gain = _positive("formation.gain", form.gain)

    velocity = None
    if file.motion.velocity is not None:
        velocity = _vector("motion.velocity", file.motion.velocity, m, f"a {m}D velocity, m/s")
    omega: float | np.ndarray | None = None
    w = file.motion.angular_velocity
    if w is not None:
        if m == 2:
            if isinstance(w, list):
                raise ScenarioError(
                    "motion.angular_velocity: in 2D it is one number (rad/s, axis 1 toward axis 2)"
                )
            omega = _finite("motion.angular_velocity", w)
        else:
            if not isinstance(w, list):
                raise ScenarioError(
                    "motion.angular_velocity: in 3D it is a vector [wx, wy, wz] (rad/s)"
                )
            omega = _vector("motion.angular_velocity", w, 3, "[wx, wy, wz], rad/s")

    spec, compensate = _scaling(file.scaling, duration_s)

    explicit: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in COMPONENTS:
        vectors = getattr(file.parameters, name)
        if vectors is not None:
            what = "one per edge"
            mu = _vector(f"parameters.{name}.mu", vectors.mu, len(edges), what)
            mu_tilde = _vector(f"parameters.{name}.mu_tilde", vectors.mu_tilde, len(edges), what)
            explicit[name] = (mu, mu_tilde)

    agents = file.agents
    rate_hz = _positive("agents.rate_hz", agents.rate_hz)
    if rate_hz > 1000.0:
        raise ScenarioError(f"agents.rate_hz = {rate_hz:g} must be <= 1000")
    altitude_m = _finite("agents.altitude_m", agents.altitude_m)
    timeout_s = _positive("agents.neighbour_timeout_s", agents.neighbour_timeout_s)
    hold_lead = _finite("agents.hold_lead", agents.hold_lead)
    if not 0.0 <= hold_lead <= 1.0:
        raise ScenarioError(
            f"agents.hold_lead = {hold_lead:g} must be in [0, 1] (a fraction of the control period)"
        )

    initial, headings = _initial(file.initial, positions, edges)
    if m == 2 and altitude_m <= 0.0:
        raise ScenarioError(
            f"agents.altitude_m = {altitude_m:g} must be > 0 (the 2D flight altitude)"
        )
    if m == 3:
        takeoff = altitude_m + initial[:, 2]
        low = int(np.argmin(takeoff))
        if takeoff[low] <= 0.0:
            raise ScenarioError(
                f"initial: agent {low + 1} would start at altitude {takeoff[low]:.3g} m"
                f" (agents.altitude_m {altitude_m:g} + z {initial[low, 2]:.3g}); raise agents.altitude_m"
            )

    report = check_rigidity(positions, edges)
    if not report.ok:
        raise RigidityError("formation: " + "; ".join(report.problems))
    lam = fastest_mode(positions, edges)
    loop_gain = gain * lam / rate_hz
    if loop_gain >= LOOP_GAIN_LIMIT:
        raise ScenarioError(
            f"agents.rate_hz = {rate_hz:g} is too slow for formation.gain = {gain:g} on this shape:"
            f" the sampled loop's fastest mode has T c lambda_max = {loop_gain:.2f} (lambda_max"
            f" {lam:.3g}), unstable at 2; raise agents.rate_hz above"
            f" {gain * lam / LOOP_GAIN_LIMIT:.0f} Hz or lower the gain"
        )
    scenario = Scenario(
        name=file.name,
        description=file.description,
        duration_s=duration_s,
        positions_m=positions,
        edges=edges,
        gain=gain,
        velocity_m_s=velocity,
        angular_velocity_rad_s=omega,
        scaling=spec,
        compensate_rotation=compensate,
        explicit_parameters=explicit,
        initial_positions_m=initial,
        headings_rad=headings,
        rate_hz=rate_hz,
        altitude_m=altitude_m,
        neighbour_timeout_s=timeout_s,
        hold_lead=hold_lead,
        autopilots=_autopilots(agents.autopilot, positions.shape[0]),
        loop_gain=loop_gain,
        rigidity=report,
        source_toml=text,
        path=path,
    )
    if file.phases:
        from swarm.formation.phases import attach_phases

        scenario = attach_phases(scenario, file.phases)
    if file.safety is not None:
        from swarm.formation.safety import attach_safety

        scenario = attach_safety(scenario, file.safety)
    if file.faults:
        from swarm.formation.faults import attach_faults

        scenario = attach_faults(scenario, file.faults)
    return scenario


LOOP_GAIN_LIMIT = 1.8  # T c lambda_max: 2 is the sampled gradient loop's stability limit


def fastest_mode(positions_m: np.ndarray, edges: np.ndarray) -> float:
    """lambda_max of Rn Rn^T, Rn the rigidity matrix with unit rows (the law uses unit vectors):
    near the shape, the errors obey e' = -c Rn Rn^T e, so the fastest mode decays at c lambda_max
    and a zero-order hold of period T is stable only while T c lambda_max < 2."""
    z = positions_m[edges[:, 0]] - positions_m[edges[:, 1]]
    rn = rigidity_matrix(positions_m, edges) / np.linalg.norm(z, axis=1)[:, None]
    return float(np.linalg.eigvalsh(rn @ rn.T).max())


def _initial(
    section: _Initial, positions: np.ndarray, edges: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Initial positions and headings. One rng per seed: the perturbation first, then headings."""
    n, m = positions.shape
    rng = np.random.default_rng(section.seed)
    if section.positions is not None:
        start = _matrix("initial.positions", section.positions, n, m)
    else:
        amplitude = _finite("initial.perturbation_m", section.perturbation_m)
        if amplitude < 0.0:
            raise ScenarioError(f"initial.perturbation_m = {amplitude:g} must be >= 0")
        start = positions + rng.uniform(-amplitude, amplitude, size=positions.shape)
    if isinstance(section.headings_deg, str):
        headings = rng.uniform(-math.pi, math.pi, size=n)
    else:
        headings = np.radians(
            _vector("initial.headings_deg", section.headings_deg, n, "one per agent, deg")
        )
    gaps = np.linalg.norm(start[edges[:, 0]] - start[edges[:, 1]], axis=1)
    if np.any(gaps <= 0.0):
        k = int(np.argmin(gaps))
        tail, head = edges[k] + 1
        raise ScenarioError(
            f"initial: agents {tail} and {head} (formation.edges[{k}]) start at the same point"
        )
    return start, headings


# --- frames ---------------------------------------------------------------------------------


def to_world_ned_m(points_m: np.ndarray, altitude_m: float) -> np.ndarray:
    """Scenario coordinates (..., m) -> world NED (..., 3): x north, y east, z up from altitude_m."""
    pts = np.asarray(points_m, dtype=float)
    out = np.zeros(pts.shape[:-1] + (3,))
    out[..., 0] = pts[..., 0]
    out[..., 1] = pts[..., 1]
    out[..., 2] = -altitude_m - (pts[..., 2] if pts.shape[-1] == 3 else 0.0)
    return out


def velocity_to_world_ned_m_s(velocities_m_s: np.ndarray) -> np.ndarray:
    """Scenario-frame velocities (..., m) -> world NED (..., 3)."""
    return to_world_ned_m(velocities_m_s, 0.0)


def initial_conditions(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(positions_world_ned_m (n, 3), yaw_rad (n,)) at the start of the mission (airborne)."""
    return to_world_ned_m(
        scenario.initial_positions_m, scenario.altitude_m
    ), scenario.headings_rad.copy()


def ground_positions_ned_m(scenario: Scenario) -> np.ndarray:
    """Where the vehicles stand before take-off: (north, east, 0) below their initial position."""
    ground = to_world_ned_m(scenario.initial_positions_m, 0.0)
    ground[:, 2] = 0.0
    return ground


def takeoff_altitudes_m(scenario: Scenario) -> np.ndarray:
    """Each agent's take-off altitude above its home, (n,): altitude_m (2D), altitude_m + z0_i (3D)."""
    if scenario.dims == 2:
        return np.full(scenario.n_agents, scenario.altitude_m)
    return scenario.altitude_m + scenario.initial_positions_m[:, 2]


# --- writing generated scenarios ------------------------------------------------------------


def _num(x: float) -> str:
    return repr(float(x)) if not float(x).is_integer() else f"{float(x):.1f}"


def scenario_toml(
    name: str,
    framework: Framework,
    *,
    description: str = "",
    duration_s: float = 20.0,
    gain: float = 5.0,
    velocity_m_s: list[float] | None = None,
    angular_velocity_rad_s: float | list[float] | None = None,
    scaling: dict[str, float | str] | None = None,
    perturbation_m: float = 1.0,
    initial_seed: int = 0,
    rate_hz: float = 50.0,
    header: str = "",
) -> str:
    """TOML text of a scenario for a generated framework (inverse of parse_scenario)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"name = {name!r}".replace("'", '"'), f"duration_s = {_num(duration_s)}"]
    if description:
        lines.append(f'description = "{description}"')
    lines += ["", "[formation]", "positions = ["]
    lines += [f"  [{', '.join(_num(v) for v in row)}]," for row in framework.positions_m]
    lines += ["]", "edges = ["]
    ids = edges_to_ids(framework.edges)
    for start in range(0, len(ids), 8):
        lines.append("  " + ", ".join(f"[{a}, {b}]" for a, b in ids[start : start + 8]) + ",")
    lines += ["]", f"gain = {_num(gain)}", "", "[motion]"]
    if velocity_m_s is not None:
        lines.append(f"velocity = [{', '.join(_num(v) for v in velocity_m_s)}]")
    if angular_velocity_rad_s is not None:
        w = angular_velocity_rad_s
        lines.append(
            f"angular_velocity = [{', '.join(_num(v) for v in w)}]"
            if isinstance(w, list)
            else f"angular_velocity = {_num(w)}"
        )
    lines += ["", "[scaling]"]
    for key, value in (scaling or {"kind": "none"}).items():
        lines.append(f'{key} = "{value}"' if isinstance(value, str) else f"{key} = {_num(value)}")
    lines += [
        "",
        "[initial]",
        f"perturbation_m = {_num(perturbation_m)}",
        f"seed = {initial_seed}",
        'headings_deg = "random"',
        "",
        "[agents]",
        f"rate_hz = {_num(rate_hz)}",
        "",
    ]
    return "\n".join(lines)


def henneberg_scenario_toml(
    n_agents: int, dims: int = 2, seed: int = 0, *, name: str | None = None, **options: Any
) -> str:
    """A scenario over graph.henneberg_framework(n_agents, dims, seed); options go to scenario_toml."""
    name = name or f"henneberg-{n_agents}-{dims}d-seed{seed}"
    header = options.pop(
        "header",
        f"Generated: swarm.formation.scenario.henneberg_scenario_toml({n_agents}, dims={dims}, seed={seed})"
        " (minimally rigid, Henneberg type-I).",
    )
    return scenario_toml(name, henneberg_framework(n_agents, dims, seed), header=header, **options)
