"""The load monitor off the loop's thread: a process fed the loop's samples, its results fed back into the next step.

The monitor's two halves (the estimate and the detector's test, 2-4 ms each at their worst on this machine) do not
fit a tick's slack, and in a thread of the service's own process they would still hold the interpreter's lock
while the loop waits for it (a thread holding it and descheduled by a loaded kernel stalled the loop for whole
periods). So the service runs the monitor in a process of its own (``multiprocessing``, spawned at the start):
the loop sends it what ``LoadMonitor.push`` reads of each step's status, 58 bytes (``submit``; one pipe write of
the samples every ``FLUSH_NS``, which never blocks: samples that find the pipe full are dropped and counted), with a
tare when the step asks for one (``StepOutput.loads_tare``); a thread of the service (this ``Worker``) receives
what the process made, and the loop takes it (``take``: the findings, at most one record, tare outcome and failure)
into the next ``StepInput.loads_feed``. The process does both halves as soon as a half
is due, in the order the samples came. The virtual-time rig keeps the monitor in the step (``Driver`` without
``loads_elsewhere``), so the tests and the figures do not depend on another process's timing.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, cast

from tvc.config import Config
from tvc.control.driver import LoadsFeed
from tvc.control.fouling import LoadMonitor, ResidualMapState, TareResult
from tvc.control.status import EstimateView, Fault, LoadsRecord, ServiceState, TickStatus
from tvc.io.worker import Worker

if TYPE_CHECKING:
    from multiprocessing.process import BaseProcess

# (stamp_ns, tare, active, alpha_deg, beta_deg, z_mm, force_n × 3): what ``LoadMonitor.push`` reads of a status
_SAMPLE = struct.Struct("<q??6d")
# the samples go to the process in one write this often, or at a tare: the estimates' period (50 Hz), since the
# monitor uses no sample before its next estimate; each write wakes the process and costs the loop 25-40 µs of CPU
FLUSH_NS = 20_000_000
_BATCH_MAX = 64  # at most this many samples a write: 64 x 58 bytes with its header stays under PIPE_BUF (4096)
KEPT = 64  # results not yet taken by the loop: the oldest are dropped beyond this (the loop takes one a tick)
_WAIT_S = 0.1  # the receiving thread marks progress at least this often
# the monitor's process runs at this niceness: on a busy computer the kernel gives the loop its core first (the
# monitor's results may wait a tick, the loop's may not)
NICE = 10
FINAL_MAP_TIMEOUT_S = 60.0  # with ``keep_final_map``, the stop waits this long at most for the process's map (a
# starved process works through the samples still in the pipe first)


@dataclass(frozen=True)
class _Final:
    """The monitor's learned residual map, sent once when the samples' pipe closes (``tvc commission`` keeps it)."""

    residual_map: ResidualMapState


@dataclass(frozen=True)
class _Made:
    """What one sample made in the monitor's process (None: nothing of that kind; findings None: unchanged)."""

    record: LoadsRecord | None
    tare: TareResult | None
    error: str | None
    findings: tuple[Fault, ...] | None
    # the halves' thread CPU in the process for this sample (0: not done here): the service's CPU figures report them
    estimate_cpu_ns: int = 0
    test_cpu_ns: int = 0


# what the process sends back, one message each: a record alone whose findings are the ones last sent (50 Hz: all but
# a few), packed; anything else (findings, a tare's outcome, a failure, the final map) pickled
_RECORD_KIND, _PICKLED_KIND = b"R", b"P"
# estimate_ns, the record's 26 floats in field order, judged, left_out, the halves' CPU (ns)
_RECORD = struct.Struct("<q26d?qqq")


def encode(made: _Made | _Final, findings: tuple[Fault, ...]) -> bytes:
    """One result as the message the process sends (``findings``: those the service has, the last sent)."""
    r = made.record if isinstance(made, _Made) else None
    alone = isinstance(made, _Made) and made.tare is None and made.error is None and made.findings is None
    if r is None or not alone or r.findings != findings:
        return _PICKLED_KIND + pickle.dumps(made, pickle.HIGHEST_PROTOCOL)
    assert isinstance(made, _Made)  # ``alone``
    return _RECORD_KIND + _RECORD.pack(
        r.estimate_ns,
        r.thrust_n,
        r.thrust_sigma_n,
        *r.lateral_n,
        *r.lateral_sigma_n,
        *r.force_measured_n,
        *r.force_predicted_n,
        *r.leg_rate_mm_s,
        r.duct_score,
        *r.leg_scores,
        r.threshold,
        *r.friction_n,
        *r.viscous_nsm,
        r.judged,
        r.left_out,
        made.estimate_cpu_ns,
        made.test_cpu_ns,
    )


def decode(message: bytes, findings: tuple[Fault, ...]) -> _Made | _Final:
    """``encode``'s message back (``findings``: those received last, a packed record's)."""
    if message[:1] != _RECORD_KIND:
        made: _Made | _Final = pickle.loads(message[1:])
        return made
    v = _RECORD.unpack_from(message, 1)
    record = LoadsRecord(
        v[0],
        v[1],
        v[2],
        (v[3], v[4]),
        (v[5], v[6]),
        (v[7], v[8], v[9]),
        (v[10], v[11], v[12]),
        (v[13], v[14], v[15]),
        v[16],
        (v[17], v[18], v[19]),
        v[20],
        (v[21], v[22], v[23]),
        (v[24], v[25], v[26]),
        findings,
        v[27],
        v[28],
    )
    return _Made(record, None, None, None, v[29], v[30])


@dataclass(frozen=True)
class _Pushed:
    """The parts of a ``TickStatus`` that ``LoadMonitor.push`` reads."""

    state: ServiceState
    estimate: EstimateView | None
    forces_n: tuple[float, float, float] | None


def pack(now_ns: int, status: TickStatus, tare: bool) -> bytes:
    e, f = status.estimate, status.forces_n
    if status.state != ServiceState.ACTIVE or e is None or f is None:
        return _SAMPLE.pack(now_ns, tare, False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return _SAMPLE.pack(now_ns, tare, True, e.alpha_deg, e.beta_deg, e.p_mm[2], f[0], f[1], f[2])


def feed(monitor: LoadMonitor, sample: bytes, findings: tuple[Fault, ...]) -> _Made | None:
    """One sample (and its tare) into the monitor, and the halves it made due; None: nothing new."""
    return _feed(monitor, _SAMPLE.unpack(sample), findings)


def _feed(
    monitor: LoadMonitor, sample: tuple[int, bool, bool, float, float, float, float, float, float], findings: tuple[Fault, ...]
) -> _Made | None:
    """``feed`` of a sample unpacked (the process unpacks a batch at once)."""
    now_ns, tare, active, alpha_deg, beta_deg, z_mm, f0, f1, f2 = sample
    if tare:
        monitor.tare()
    pushed = (
        _Pushed(ServiceState.ACTIVE, EstimateView(alpha_deg, beta_deg, 0.0, (0.0, 0.0, z_mm), 0.0), (f0, f1, f2))
        if active
        else _Pushed(ServiceState.WAITING, None, None)
    )
    record, error = None, None
    estimate_ns = test_ns = 0
    try:
        if monitor.push(now_ns, cast(TickStatus, pushed)):
            testing = monitor.pending
            t0 = time.thread_time_ns()
            record = monitor.step()  # the estimate (or the test of one made before)
            t1 = time.thread_time_ns()
            if testing:
                test_ns = t1 - t0
            else:
                estimate_ns = t1 - t0
            if monitor.pending:
                record = monitor.step()  # its test, at once: the process has no tick to wait for
                test_ns = time.thread_time_ns() - t1
    except Exception as exc:  # a model failure (a singular pose): reported, the monitor goes on with the next
        error = repr(exc)
    result = monitor.take_tare_result()
    now = monitor.findings
    changed = now if now != findings else None
    if record is None and result is None and error is None and changed is None:
        return None
    return _Made(record, result, error, changed, estimate_ns, test_ns)


def _process_main(
    cfg: Config, samples: Connection, results: Connection, reference: ResidualMapState | None = None, final: bool = False
) -> None:
    """The monitor's process: until the service closes its end of the pipe (then, with ``final``, it sends its map)."""
    os.nice(NICE)
    monitor = LoadMonitor(cfg, reference=reference)
    findings: tuple[Fault, ...] = ()
    ready = _Made(None, None, None, findings)  # samples sent before this were dropped or wait in the pipe
    results.send_bytes(encode(ready, findings))
    while True:
        try:
            batch = samples.recv_bytes()
        except (EOFError, OSError):
            if final:
                try:
                    results.send_bytes(encode(_Final(monitor.detector.map.export()), findings))
                except OSError:  # the service is gone already
                    pass
            return
        for sample in _SAMPLE.iter_unpack(batch):
            made = _feed(monitor, sample, findings)
            if made is not None:
                message = encode(made, findings)
                if made.findings is not None:
                    findings = made.findings
                results.send_bytes(message)


class LoadsWorker(Worker):
    """The monitor's process, and the thread that receives what it made."""

    thread_name = "loads"

    def __init__(self, cfg: Config, reference: ResidualMapState | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.reference = reference  # the commissioned residual map the process's monitor starts from
        self.keep_final_map = False  # set before ``start``: the process sends its map at its end and ``stop`` waits for it
        self.final_map: ResidualMapState | None = None  # the process's map when it ended (after ``stop``)
        self._records: deque[LoadsRecord] = deque(maxlen=KEPT)
        self._tares: deque[TareResult] = deque(maxlen=KEPT)
        self._failures: deque[str] = deque(maxlen=KEPT)
        self._halves: deque[tuple[str, int]] = deque(maxlen=KEPT)  # ("estimate" | "test", CPU ns) in the process
        self._findings: tuple[Fault, ...] = ()
        self._fresh = False
        self._process: BaseProcess | None = None
        self._samples: Connection | None = None
        self._results: Connection | None = None
        self.sent = self.dropped = self.made = 0  # samples sent, dropped for a full pipe; results received
        self.ready = threading.Event()  # the process has built its monitor and reads the samples
        self._batch = bytearray()
        self._batched = 0
        self._flush_ns: int | None = None

    def _on_start(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # not fork: the service has threads (Zenoh's, the adapters')
        samples_rx, samples_tx = ctx.Pipe(duplex=False)
        results_rx, results_tx = ctx.Pipe(duplex=False)
        args = (self.cfg, samples_rx, results_tx, self.reference, self.keep_final_map)
        self._process = ctx.Process(target=_process_main, args=args, name="tvc-loads", daemon=True)
        self._process.start()
        samples_rx.close()
        results_tx.close()
        os.set_blocking(samples_tx.fileno(), False)  # a full pipe (the process starting, or starved) drops, never waits
        self._samples, self._results = samples_tx, results_rx

    @property
    def pid(self) -> int | None:
        """The monitor's process id once started (the service's CPU meter reads its CPU clock)."""
        return None if self._process is None else self._process.pid

    def submit(self, now_ns: int, status: TickStatus, tare: bool = False) -> None:
        """From the loop: this step's sample (after the tare the step asked for, if any); the samples go in one pipe
        write every ``FLUSH_NS``."""
        if self._samples is None:
            return
        self._batch += pack(now_ns, status, tare)
        self._batched += 1
        if self._flush_ns is None:
            self._flush_ns = now_ns + FLUSH_NS
        if tare or now_ns >= self._flush_ns or self._batched >= _BATCH_MAX:
            self._flush()

    def _flush(self) -> None:
        assert self._samples is not None
        batch, n = bytes(self._batch), self._batched
        self._batch.clear()
        self._batched, self._flush_ns = 0, None
        try:
            self._samples.send_bytes(batch)  # under PIPE_BUF: written whole or not at all
            self.sent += n
        except BlockingIOError:
            self.dropped += n
        except OSError as exc:  # the process is gone: the monitor stops, the loop goes on
            self._note_error(exc)
            self._samples = None

    def take(self) -> LoadsFeed | None:
        """From the loop: what the monitor made since the last take (None: nothing new)."""
        if not self._fresh and not self._records and not self._tares and not self._failures:
            return None
        self._fresh = False
        return LoadsFeed(
            self._findings,
            self._records.popleft() if self._records else None,
            self._tares.popleft() if self._tares else None,
            self._failures.popleft() if self._failures else None,
        )

    def take_halves(self) -> list[tuple[str, int]]:
        """From the loop: the halves the process did since the last take, with their CPU there (ns), oldest first."""
        out = []
        while self._halves:
            out.append(self._halves.popleft())
        return out

    def _run(self) -> None:
        results = self._results
        assert results is not None
        while not self._stop.is_set():
            self._beat()
            try:
                if not results.poll(_WAIT_S):
                    continue
                made = decode(results.recv_bytes(), self._findings)
            except (EOFError, OSError) as exc:
                if not self._stop.is_set():
                    self._note_error(exc)
                return
            if isinstance(made, _Final):
                self.final_map = made.residual_map
                continue
            self.made += 1
            self.ready.set()
            if made.record is not None:
                self._records.append(made.record)
            if made.tare is not None:
                self._tares.append(made.tare)
            if made.error is not None:
                self._failures.append(made.error)
            if made.estimate_cpu_ns:
                self._halves.append(("estimate", made.estimate_cpu_ns))
            if made.test_cpu_ns:
                self._halves.append(("test", made.test_cpu_ns))
            if made.findings is not None:
                self._findings = made.findings
                self._fresh = True

    def _after_stop(self) -> None:
        if self._samples is not None:
            self._samples.close()  # the process ends at the pipe's end, sending its map first
            self._samples = None
        if self.keep_final_map:
            self._receive_final()
        if self._process is not None:
            self._process.join(self.stop_timeout_s)
            if self._process.is_alive():
                self._process.terminate()
            self._process = None
        if self._results is not None:
            self._results.close()

    def _receive_final(self) -> None:
        """The process's map (``_Final``), after the results it sent before it (dropped: the loop has stopped)."""
        results = self._results
        deadline = time.monotonic() + FINAL_MAP_TIMEOUT_S
        while results is not None and self.final_map is None and (left := deadline - time.monotonic()) > 0:
            try:
                if not results.poll(left):
                    return
                made = decode(results.recv_bytes(), self._findings)
            except (EOFError, OSError):
                return
            if isinstance(made, _Final):
                self.final_map = made.residual_map
