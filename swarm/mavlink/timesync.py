"""Time and place of a vehicle's measurements: its boot clock on the wall clock, its local origin.

BootClockMap maps the autopilot's time_boot_ms to wall-clock ns (a running minimum of receive -
boot time, which removes the network jitter; it follows clock drift slowly and resets on an
autopilot reboot). OriginEstimate places the vehicle's LOCAL_POSITION_NED origin on the
geodetic map finer than the 1e-7 degree (~1 cm) steps of its messages.
"""

from __future__ import annotations

import math

from swarm import geo

__all__ = ["BootClockMap", "OriginEstimate"]


class BootClockMap:
    """Maps the autopilot's time_boot_ms to wall-clock ns.

    offset = running minimum of (receive ns - boot ns): the packet that was delayed least gives
    the best offset (it includes the smallest one-way latency, which one-way timing cannot
    separate). The minimum may rise by `drift_ppm` (autopilot crystals drift), and it resets when
    the boot time goes backwards (a reboot) or the mapping drifts far off. time_boot_ms is
    truncated to whole milliseconds, so the instant lies in [mapped, mapped + 1 ms] and not after
    the arrival: the stamp is the middle of that interval (no half-millisecond bias).
    """

    def __init__(self, drift_ppm: float = 50.0, resolution_ns: int = 1_000_000) -> None:
        self._drift = drift_ppm * 1e-6
        self._resolution_ns = resolution_ns
        self._offset_ns: int | None = None
        self._last_recv_ns = 0
        self._last_boot_ms = -1
        self._late = 0

    def reset(self) -> None:
        self._offset_ns = None
        self._late = 0

    def stamp_ns(self, time_boot_ms: int, recv_ns: int) -> int:
        boot_ns = int(time_boot_ms) * 1_000_000
        sample = recv_ns - boot_ns
        if self._offset_ns is None or time_boot_ms + 1000 < self._last_boot_ms:
            self._offset_ns = sample
        else:
            allowed = self._offset_ns + int(self._drift * max(recv_ns - self._last_recv_ns, 0))
            self._offset_ns = min(allowed, sample)
            # A mapping that puts every measurement > 0.5 s before its arrival is wrong (the
            # wall clock stepped): start again.
            self._late = self._late + 1 if sample - self._offset_ns > 500_000_000 else 0
            if self._late > 50:
                self._offset_ns = sample
                self._late = 0
        self._last_recv_ns = recv_ns
        self._last_boot_ms = time_boot_ms
        lo = boot_ns + self._offset_ns
        hi = min(lo + self._resolution_ns, recv_ns)
        return (lo + hi) // 2


class OriginEstimate:
    """The vehicle's local origin on the geodetic map, finer than its 1e-7 degree messages.

    Start: the reported origin (HOME_POSITION shifted by its local x, y, z; or GPS_GLOBAL_ORIGIN),
    rounded to 1e-7 degrees (~1 cm). Refinement: every GLOBAL_POSITION_INT paired with the
    LOCAL_POSITION_NED of the same time_boot_ms gives one sample of (global - local) whose
    rounding error differs from one position to the next; their mean converges on the true origin.
    Only samples taken after the vehicle moved >= 2 cm count (a parked vehicle repeats one
    rounding error). A reported origin that moves by more than 1 m (an estimator reset) restarts.
    """

    MIN_STEP_M = 0.02
    RESET_M = 1.0

    def __init__(self) -> None:
        self.reported: geo.Geodetic | None = None
        self.source = ""
        self._sum = [0.0, 0.0, 0.0]
        self._count = 0
        self._last_local: tuple[float, float, float] | None = None

    @property
    def samples(self) -> int:
        return self._count

    def report(self, origin: geo.Geodetic, source: str) -> None:
        origin = geo.Geodetic(float(origin.lat_deg), float(origin.lon_deg), float(origin.alt_m))
        if self.reported is not None:
            moved = geo.to_ned_m(self.reported, *origin)  # origin - reported, on the reported one
            if math.hypot(*moved) < self.RESET_M:
                return  # the same origin, reported again
        self.reported = origin
        self.source = source
        self._sum = [0.0, 0.0, 0.0]
        self._count = 0
        self._last_local = None

    def add(self, lat_e7: int, lon_e7: int, alt_mm: int, local_ned_m: tuple[float, float, float]) -> None:
        ref = self.reported
        if ref is None:
            return
        last = self._last_local
        if last is not None and math.dist(last, local_ned_m) < self.MIN_STEP_M:
            return
        self._last_local = local_ned_m
        ned = geo.to_ned_m(ref, lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)
        for k in range(3):
            self._sum[k] += ned[k] - local_ned_m[k]
        self._count += 1

    def origin(self) -> geo.Geodetic | None:
        if self.reported is None:
            return None
        if self._count == 0:
            return self.reported
        mean = [v / self._count for v in self._sum]
        return geo.ned_to_geodetic(self.reported, mean)
