"""Recording everything on swarm/<fleet>/** into an MCAP file (`swarm record` is its front-end).

The Zenoh callback only stamps the receive time and enqueues (an unbounded SimpleQueue: put
never blocks, so the session is never stalled and nothing is dropped here); one writer thread
does the rest:
- log_time = receive time, publish_time = the message's own stamp (`stamp_ns`, or `issued_ns`
  for commands; the receive time when it has neither), read with a partial msgspec decode;
- lockstep (`lockstep=True`, `swarm record --lockstep`: the plant owns simulated time) swaps
  the clocks: log_time = simulated time, i.e. the message's own stamp where it has one in sim
  time, else the latest ClockSample of swarm/<fleet>/clock (a stamp outside
  [SIM_EPOCH_NS, latest sample + 1 s], e.g. a wall-stamped design record, counts as none), and
  publish_time = the wall receive time. Readers that order by log_time (report, plot, replay)
  then see the run on the sim timeline, and the wall time of every sample is still there;
- missing sequence numbers are counted per topic (the `seq` field of states and control
  reports): printed in the summary at exit and stored as metadata "recorder_summary";
- a DesignRecord becomes metadata "design" too (RunWriter does that), and is kept to draw the
  formation's edges in the Foxglove extras derived from the truth (swarm/recording/foxglove.py:
  the foxglove-sdk's typed SceneUpdate and PosesInFrame; statuses, control reports and fleet
  commands mark holding and lost agents and draw the commanded velocities there);
- `--scenario FILE` adds metadata "scenario" with the TOML text.
Every sample is recorded as it came, garbage too: a payload the recorder cannot read (not
JSON, nested too deep, a stamp outside MCAP's range, a design or truth that does not decode)
is counted per topic as "undecodable" and recorded all the same; only a failing writer (the
disk) ends a recording.

SIGINT/SIGTERM finish the file cleanly; a SIGKILL loses at most the last ~chunk_flush_s
(`swarm recover` makes such a file valid). An existing --out is never clobbered: a restarted
recorder writes run.1.mcap, run.2.mcap, ...
"""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from swarm.clock import NS_PER_S, SIM_EPOCH_NS
from swarm.errors import RecordingError, WireError
from swarm.messages import ClockSample, DesignRecord, TruthFrame, decode
from swarm.net import keys
from swarm.net.transport import RawSubscriber, declare_alive
from swarm.recording.foxglove import VizBuilder
from swarm.recording.mcap_io import (
    SCENARIO_METADATA,
    RunWriter,
    SeqGaps,
    fleet_of_topic,
    message_type_for_key,
)

__all__ = ["Recorder", "RecorderSummary", "next_free_path", "SUMMARY_METADATA"]

SUMMARY_METADATA = "recorder_summary"
_STOP = object()
_DRAIN_PERIOD_S = 0.005


class _Stamp(msgspec.Struct):
    """The top-level fields the recorder needs; everything else is skipped by the decoder."""

    stamp_ns: int | None = None
    issued_ns: int | None = None
    seq: int | None = None


_stamp_decoder = msgspec.json.Decoder(_Stamp)
# What a decode of a hostile payload raises: skipping deeply nested unknown fields recurses.
_DECODE_ERRORS = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)
_MAX_STAMP_NS = 2**63 - 1


def next_free_path(path: str | Path) -> Path:
    """path itself if it does not exist, else the first free run.1.mcap, run.2.mcap, ..."""
    path = Path(path)
    if not path.exists():
        return path
    stem, suffix = path.stem, path.suffix or ".mcap"
    for n in range(1, 100_000):
        candidate = path.with_name(f"{stem}.{n}{suffix}")
        if not candidate.exists():
            return candidate
    raise RecordingError(f"no free file name next to {path}")


@dataclass
class RecorderSummary:
    path: str
    fleet: str
    messages: int = 0
    duration_s: float = 0.0
    max_queue: int = 0
    process_cpu_s: float = 0.0  # CPU time of this process so far (all threads)
    topics: dict[str, dict[str, int]] = field(default_factory=dict)
    viz_skipped: int = 0  # truth frames the Foxglove extras could not be drawn from
    error: str = ""

    @property
    def gaps(self) -> int:
        return sum(t.get("gaps", 0) for t in self.topics.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "fleet": self.fleet,
            "messages": self.messages,
            "duration_s": round(self.duration_s, 3),
            "gaps": self.gaps,
            "max_queue": self.max_queue,
            "process_cpu_s": round(self.process_cpu_s, 4),
            "topics": self.topics,
            "viz_skipped": self.viz_skipped,
            "error": self.error,
        }

    def text(self) -> str:
        lines = [
            f"recorded {self.messages} messages in {self.duration_s:.1f} s to {self.path}"
            f" ({self.gaps} missing by sequence number, max queue {self.max_queue})"
        ]
        width = max((len(t) for t in self.topics), default=5)
        lines.append(f"  {'topic':<{width}}  {'count':>8}  {'gaps':>6}  {'reord':>6}  {'bad':>5}")
        for topic in sorted(self.topics):
            t = self.topics[topic]
            lines.append(
                f"  {topic:<{width}}  {t['count']:>8}  {t['gaps']:>6}  {t['reordered']:>6}"
                f"  {t['undecodable']:>5}"
            )
        if self.viz_skipped:
            lines.append(f"  {self.viz_skipped} truth frames could not be drawn (no Foxglove extras)")
        if self.error:
            lines.append(f"  error: {self.error}")
        return "\n".join(lines)


class Recorder:
    """Records swarm/<fleet>/** of an open session into `out` (never overwriting a file).

    Use as a context manager, or start()/stop(). stop() drains the queue, finishes the file
    and returns the summary.
    """

    def __init__(
        self,
        session: Any,
        fleet: str,
        out: str | Path,
        *,
        scenario_toml: str | None = None,
        scenario_path: str | None = None,
        viz_rate_hz: float = 10.0,
        chunk_flush_s: float = 1.0,
        ident: str | None = None,
        handler: str = "callback",
        fifo_capacity: int = 100_000,
        lockstep: bool = False,
    ) -> None:
        if handler not in ("fifo", "callback"):
            raise RecordingError(f"handler {handler!r}: use 'fifo' or 'callback'")
        self.fleet = keys.validate_fleet(fleet)
        self.session = session
        self.path = next_free_path(out)
        self._scenario = (scenario_toml, scenario_path)
        self._viz = VizBuilder(fleet, rate_hz=viz_rate_hz)
        self._chunk_flush_s = chunk_flush_s
        self._ident = ident or str(os.getpid())
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._gaps = SeqGaps()
        self._undecodable: dict[str, int] = {}
        self._kinds: dict[str, type | None] = {}
        self._writer: RunWriter | None = None
        self._thread: threading.Thread | None = None
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._handler = handler
        self._fifo_capacity = fifo_capacity
        self._sub: Any = None
        self._token: Any = None
        self._started_ns = 0
        self._max_queue = 0
        self._viz_skipped = 0
        self.error = ""
        self.failed = threading.Event()
        self.lockstep = lockstep
        self._sim_ns = SIM_EPOCH_NS  # lockstep: the latest ClockSample

    # -- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> Path:
        self._writer = RunWriter(self.path, chunk_flush_s=self._chunk_flush_s)
        self._started_ns = time.time_ns()
        self._writer.metadata(
            "recorder",
            {
                "fleet": self.fleet,
                "started_ns": str(self._started_ns),
                "host": socket.gethostname(),
                "pid": str(os.getpid()),
            },
        )
        toml_text, toml_path = self._scenario
        if toml_text is not None:
            self._writer.metadata(SCENARIO_METADATA, {"toml": toml_text, "path": toml_path or ""})
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        q = self._queue
        key = keys.fleet_all(self.fleet)
        if self._handler == "callback":

            def on_put(key_expr: str, payload: bytes) -> None:
                # Only stamp and enqueue: never block or parse inside the Zenoh runtime.
                q.put((key_expr, payload, time.time_ns()))

            self._sub = RawSubscriber(self.session, key, on_put)
        else:
            # Zenoh's own FIFO: its threads enqueue without taking the GIL, so a busy writer
            # thread cannot delay the session's receive path; a receive thread stamps the
            # samples (0.5 ms polling) and moves them to the queue. Measured no better than the
            # callback (bench/bench_recorder.py), so it is the alternative, not the default.
            self._sub = RawSubscriber(self.session, key, capacity=self._fifo_capacity)
            self._rx_thread = threading.Thread(target=self._receive, name="mcap-rx", daemon=True)
            self._rx_thread.start()
        self._token = declare_alive(self.session, self.fleet, "recorder", self._ident)
        return self.path

    def stop(self) -> RecorderSummary:
        if self._rx_thread is not None:
            self._rx_stop.set()
            self._rx_thread.join()  # it drains what Zenoh already holds before it returns
            self._rx_thread = None
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None
        summary = self.summary()
        if self._writer is not None:
            try:
                self._writer.metadata(SUMMARY_METADATA, {"json": json.dumps(summary.to_dict())})
            except RecordingError:
                pass  # the writer already failed; the summary still prints
            self._writer.close()
            self._writer = None
        return summary

    def summary(self) -> RecorderSummary:
        counts = dict(self._writer.counts) if self._writer is not None else {}
        topics = {}
        for topic in sorted(set(counts) | set(self._undecodable)):
            topics[topic] = {
                "count": counts.get(topic, 0),
                "gaps": self._gaps.gaps.get(topic, 0),
                "reordered": self._gaps.reordered.get(topic, 0),
                "restarts": self._gaps.restarts.get(topic, 0),
                "undecodable": self._undecodable.get(topic, 0),
            }
        return RecorderSummary(
            path=str(self.path),
            fleet=self.fleet,
            messages=sum(counts.values()),
            duration_s=(time.time_ns() - self._started_ns) / 1e9 if self._started_ns else 0.0,
            max_queue=self._max_queue,
            process_cpu_s=time.process_time(),
            topics=topics,
            viz_skipped=self._viz_skipped,
            error=self.error,
        )

    # -- the receive and writer threads --------------------------------------------------------

    def _receive(self) -> None:
        sub, q = self._sub, self._queue
        idle_s = 0.0005
        while True:
            sample = sub.try_recv()
            if sample is None:
                if self._rx_stop.is_set():
                    return
                time.sleep(idle_s)  # recv() would block holding the subscriber (no undeclare)
                continue
            q.put((*sample, time.time_ns()))

    def _run(self) -> None:
        assert self._writer is not None
        writer = self._writer
        q = self._queue
        try:
            while True:
                # Wake up every few ms and drain everything, rather than once per sample: a
                # blocked get() woken by every put() costs a thread switch per message.
                depth = q.qsize()
                if depth > self._max_queue:
                    self._max_queue = depth
                while True:
                    try:
                        item = q.get_nowait()
                    except queue.Empty:
                        break
                    if item is _STOP:
                        return
                    self._handle(writer, *item)
                writer.tick()
                time.sleep(_DRAIN_PERIOD_S)
        except Exception as exc:  # a failing disk must end the recording loudly
            self.error = f"{type(exc).__name__}: {exc}"
            self.failed.set()

    def _handle(self, writer: RunWriter, key: str, payload: bytes, recv_ns: int) -> None:
        """Record one sample as it came; what cannot be read of it is counted, never raised.

        Only the writer's own errors (a failing disk) propagate and end the recording.
        """
        bad = False
        try:
            head = _stamp_decoder.decode(payload)
        except _DECODE_ERRORS:  # RecursionError: nesting deeper than the interpreter's limit
            head = _Stamp()
            bad = True
        stamp = head.stamp_ns if head.stamp_ns is not None else head.issued_ns
        if stamp is not None and not 0 <= stamp <= _MAX_STAMP_NS:
            stamp = None  # MCAP times are uint64: a negative or huge stamp is unusable
            bad = True
        try:
            kind_type = self._kinds[key]
        except KeyError:
            kind_type = self._kinds[key] = message_type_for_key(key)
        if self.lockstep:
            if kind_type is ClockSample and stamp is not None and stamp > self._sim_ns:
                self._sim_ns = stamp
            in_sim = stamp is not None and SIM_EPOCH_NS <= stamp <= self._sim_ns + NS_PER_S
            log_ns = stamp if in_sim else self._sim_ns
            writer.write(key, payload, log_ns, recv_ns)
            recv_ns = log_ns  # the Foxglove extras live on the sim timeline too
        else:
            writer.write(key, payload, recv_ns, stamp if stamp is not None else recv_ns)
        if head.seq is not None:
            self._gaps.see(key, head.seq)
        if kind_type is DesignRecord:
            try:
                self._viz.set_design(decode(payload, DesignRecord))
            except WireError:
                bad = True
        elif kind_type is TruthFrame:
            try:
                truth = decode(payload, TruthFrame)
            except WireError:
                bad = True
            else:
                self._write_viz(writer, key, truth, recv_ns)
        else:
            self._viz.observe(kind_type, payload, recv_ns)
        if bad:
            self._undecodable[key] = self._undecodable.get(key, 0) + 1

    def _write_viz(self, writer: RunWriter, key: str, truth: TruthFrame, recv_ns: int) -> None:
        fleet = fleet_of_topic(key) or self.fleet
        if fleet != self._viz.fleet:
            self._viz.fleet = fleet
        try:
            extras = self._viz.from_truth(truth, recv_ns)
        except (ValueError, TypeError, ArithmeticError):
            # A well-typed but odd frame (e.g. vectors of different lengths) the drawing
            # cannot use: the frame itself is recorded, only its extras are skipped.
            self._viz_skipped += 1
            return
        for viz_key, viz_msg in extras:
            writer.write(viz_key, viz_msg.encode(), recv_ns, truth.stamp_ns)

