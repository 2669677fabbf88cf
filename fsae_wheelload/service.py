"""The live service: python-can Bus + Notifier -> decode -> window -> Estimator -> send.

Design for a small logger that must run for hours whatever the bus throws at it:

* **One thread does the work.** The Notifier's receive thread calls
  `ServiceListener.on_message_received` for every frame; per frame it only decodes
  (`FrameDecoder`, shift/mask, ~5 us), updates the `ValidityTracker` and the
  `WindowAssembler` (dict stores). Only a trigger (a `Dampers` frame) runs the
  estimator (N = 1) and sends the three output frames. No hand-off queue, so no GIL
  ping-pong between threads and no second copy of the state; the consumer keeps up with
  the bus, which matters on python-can's `virtual` bus where a full receive queue blocks
  the *sender*.
* **Dropped frames** (EstimatorStatus.DroppedFrames): triggers whose estimate was skipped
  because the service was behind - the trigger frame was already older than
  `deadline_s` when its turn came (checked only when the frame timestamps are on the
  wall clock, as python-can's live interfaces stamp them). The frame itself is still
  decoded and assembled (nothing logged is lost); only that estimate is not sent, so the
  service catches up instead of falling further behind. In fixed-rate mode a tick that
  could not run on time counts the same way. There is no internal queue to overflow.
* **The status frame never goes silent.** A skipped trigger still sends
  ``EstimatorStatus`` (no estimate/sigma frames), its DroppedFrames counting the skip. In
  trigger mode a watchdog (the supervisor loop) sends status with bit 0 (DAMPERS) and Mode
  NO_OUTPUT at the DBC's nominal ``EstimatorStatus`` rate (GenMsgCycleTime, 2 ms) whenever
  no trigger has been handled for the Dampers stale timeout (10 ms).
* **The clock is not latched by one bad stamp.** A frame stamped outside
  [latest stamp - ``clock_tolerance_s``, latest stamp + ``clock_tolerance_s`` +
  ``clock_max_rate`` x monotonic time since] (a clock glitch: +1 h, NaN) is re-stamped with the service clock and counted; only
  ``clock_resync_frames`` consecutive frames that agree on the new clock move it (a real
  clock step, e.g. NTP at boot).
* **Never raises on bus input.** Unknown IDs, wrong DLC, error/remote/FD frames are
  counted by the decoder (``frames in = decoded + rejected``) and logged rate-limited;
  an exception anywhere in the handler is caught and counted; `on_error` is implemented
  (python-can's Notifier thread otherwise dies silently on a bus error) and marks the
  bus failed, the supervisor loop then tears it down and reconnects with exponential
  backoff. Send failures are counted and set StatusBits.BUS_ERROR (bit 11) for a while.
* **Clean stop**: `stop()` (the CLI wires SIGINT/SIGTERM to it) stops the Notifier and
  shuts the bus down.
"""

from __future__ import annotations

import gc
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import can

from .calibration import SelfCalConfig, SelfCalibration, estimate_calibrated, offsets_frames
from .canio.database import load_database
from .canio.decode import DecodeCounters, FrameDecoder
from .canio.encode import OutputEncoder
from .canio.validity import StatusBits, ValidityConfig, ValidityStatus, ValidityTracker
from .estimator import EstimateResult, Estimator
from .mode import EstimatorMode
from .pot_noise import PotNoiseError, PotNoiseWatch, band_for
from .ratelog import RateLimitedLog
from .window import SensorWindow
from .window_assembler import WindowAssembler

__all__ = ["EstimatorService", "RateLimitedLog", "ServiceConfig", "ServiceListener", "ServiceStats", "make_bus_factory"]

_MODE_NAMES = {int(m): m.name for m in EstimatorMode}  # mode value -> name, without an enum call per trigger
log = logging.getLogger(__name__)


@dataclass
class ServiceConfig:
    """Knobs of the live service (defaults suit 500 Hz dampers on a 1 Mbit/s bus)."""

    rate_hz: float | None = None  # None: estimate on every damper frame; else fixed rate
    deadline_s: float = 0.004  # a trigger older than this when processed is skipped (counted dropped)
    send_timeout_s: float = 0.002
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 5.0
    log_interval_s: float = 5.0  # rate limit per kind of complaint
    stats_interval_s: float = 30.0  # periodic one-line health log (0: never)
    poll_s: float = 0.05  # supervisor wake-up
    # The interpreter hands the GIL between threads every 5 ms by default: a trigger that
    # arrives while another thread (the bus reader, a logger) runs Python can wait that
    # long. 0.5 ms keeps the estimator's wait below its own cost (p99 3.2 -> 1.9 ms in
    # tools/bench/bench_latency at 500 Hz). Process-wide; None leaves it alone.
    gil_switch_interval_s: float | None = 0.0005
    # The receive thread waits in the interface's recv (select) between frames, and the core
    # idles: a virtual CPU that halts, or a core that drops into a C-state, comes back with cold
    # caches, and a trigger after an idle gap costs ~1.4x at p50 and ~3x at p99 (docs/runtime.md
    # "Busy polling"). True: recv(timeout=0) in a loop, the core stays busy (100 % of one core; for
    # a logger that gives the service a core of its own). The supervisor still gets the GIL
    # every gil_switch_interval_s.
    busy_poll: bool = False
    # gc.freeze() when serving starts: what is loaded by then is never walked by the cyclic collector again
    gc_freeze: bool = True
    # Trigger mode: status with bit 0 while no trigger is handled for the Dampers stale timeout,
    # every watchdog_period_s (None: EstimatorStatus's GenMsgCycleTime from the DBC, else Dampers',
    # else 10 ms). 0 disables it.
    watchdog_period_s: float | None = None
    # A stamp further than this from the service clock is a glitch (re-stamped, counted) ...
    clock_tolerance_s: float = 0.1
    # ... where the frames' clock may run up to this many times faster than the monotonic one
    # (a log played at speed, as `demo --speed` does, across a stall of its feeder) ...
    clock_max_rate: float = 4.0
    # ... unless this many consecutive frames agree on the new clock (then the clock steps to it).
    clock_resync_frames: int = 10
    # Damper-zero self-calibration at standstill (fsae_wheelload/calibration.py); state file: the
    # offsets survive a restart (opt-in; None: every run starts uncalibrated).
    selfcal: SelfCalConfig = field(default_factory=SelfCalConfig)
    selfcal_state_path: str | None = None
    pot_noise: bool = True  # watch the damper-pot noise (pot_noise.json beside the vehicle file), widen sigma


@dataclass
class ServiceStats:
    """Everything the service counts; ``frames_in == decoded + rejected`` always.

    The frame accounting is the decoder's own `DecodeCounters` (``decode``), read through
    properties, not a second count of the same frames."""

    decode: DecodeCounters = field(default_factory=DecodeCounters)
    triggers: int = 0
    estimates: int = 0
    dropped: int = 0
    sent: int = 0
    send_errors: int = 0
    bus_errors: int = 0  # error frames + bus exceptions
    reconnect_attempts: int = 0  # connect tries after the first one
    reconnects: int = 0  # successful ones among them
    connect_failures: int = 0
    status_only: int = 0  # status frames of skipped triggers (no estimate)
    watchdog_status: int = 0  # status frames sent by the watchdog (no trigger for a while)
    clock_glitches: int = 0  # frames re-stamped: stamp far from the service clock
    clock_resyncs: int = 0  # service clock stepped to a new, consistent clock
    handler_errors: int = 0
    inference_us_last: int = 0
    inference_us_max: int = 0
    mode_counts: dict[str, int] = field(default_factory=lambda: {m.name: 0 for m in EstimatorMode})

    @property
    def frames_in(self) -> int:
        return self.decode.received

    @property
    def decoded(self) -> int:
        return self.decode.decoded

    @property
    def rejected(self) -> int:
        return self.decode.rejected

    @property
    def reject_reasons(self) -> dict[str, int]:
        """Rejected frames by reason (unknown_id, bad_dlc, error_frame, ...), non-zero ones only."""
        return {k: n for k, n in self.decode.as_dict().items() if k not in ("received", "decoded") and n}

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        del d["decode"]
        return {"frames_in": self.frames_in, "decoded": self.decoded, "rejected": self.rejected, **d,
                "reject_reasons": self.reject_reasons}


class ServiceListener(can.Listener):
    """The Notifier's callbacks; both never raise."""

    def __init__(self, service: EstimatorService) -> None:
        self.service = service

    def on_message_received(self, msg: can.Message) -> None:
        self.service.handle(msg)

    def on_error(self, exc: Exception) -> None:
        self.service.bus_failed(exc)

    def stop(self) -> None:  # Listener API; the service owns the lifecycle
        pass


BusFactory = Callable[[], can.BusABC]


def make_bus_factory(interface: str, channel: Any, bitrate: int | None = None, **kwargs: Any) -> BusFactory:
    """``can.Bus(interface=..., channel=..., [bitrate=...])`` as a factory, for reconnects."""
    def factory() -> can.BusABC:
        kw = dict(kwargs)
        if bitrate:
            kw["bitrate"] = int(bitrate)
        return can.Bus(interface=interface, channel=channel, **kw)
    return factory


class EstimatorService:
    """Live estimator on one CAN bus; see the module doc for the design."""

    def __init__(self, estimator: Estimator, bus_factory: BusFactory | None = None, *, db: Any = None,
                 config: ServiceConfig | None = None, validity_config: ValidityConfig | None = None,
                 on_estimate: Callable[[EstimateResult, list[can.Message]], None] | None = None) -> None:
        self.estimator = estimator
        self.db = db if db is not None else load_database()
        self.config = config if config is not None else ServiceConfig()
        cmap = estimator.channel_map
        self.decoder = FrameDecoder(self.db, cmap)
        self.tracker = ValidityTracker(self.db, cmap, validity_config)
        band = None  # pot_noise.PotNoiseBand: a noisy pot's rate switches order, its sigma widens
        if self.config.pot_noise:
            try:
                band = band_for(estimator)
            except PotNoiseError as e:  # a broken file must not stop the service: run without the watch
                log.warning("%s; running without the pot-noise watch", e)
        self.assembler = WindowAssembler(trigger=cmap["damper_fl"].message, db=self.db, pot_noise=band)
        self.encoder = OutputEncoder(self.db)
        sc = self.config
        self.selfcal = SelfCalibration(estimator.linkage, sc.selfcal, sc.selfcal_state_path) if sc.selfcal.enabled else None
        self.pot_noise = None if band is None else PotNoiseWatch(band, estimator.linkage,
                                                                 self.assembler.timebase.period_s, self.assembler.k)
        self.bus_factory = bus_factory
        self.bus: can.BusABC | None = None
        self.notifier: can.Notifier | None = None
        self.listener = ServiceListener(self)
        self.stats = ServiceStats(decode=self.decoder.counters)
        self.on_estimate = on_estimate
        self.rlog = RateLimitedLog(log, self.config.log_interval_s)
        self._lock = threading.Lock()
        self._tx_lock = threading.Lock()  # encode (alive counter) + send, trigger path vs watchdog
        self._stop = threading.Event()
        self._failed = threading.Event()
        self._last_ts: float | None = None  # latest frame timestamp (the frames' clock)
        self._last_mono = time.monotonic()
        self._fixed = self.config.rate_hz is not None and self.config.rate_hz > 0
        self._jump_n = 0  # consecutive frames off the service clock ...
        self._jump_off = 0.0  # ... and their (stamp - monotonic) offset
        self._last_mode = int(EstimatorMode.NO_OUTPUT)
        self._last_bits = 0  # stale bits of the latest estimate
        self._tracker_bits = int(StatusBits.DAMPERS | StatusBits.STEERING | StatusBits.IMU_ACCEL | StatusBits.IMU_GYRO
                                 | StatusBits.WHEEL_SPEEDS | StatusBits.VEHICLE_SPEED | StatusBits.UPRIGHT_ACCEL
                                 | StatusBits.NAN_INPUT | StatusBits.OUT_OF_RANGE | StatusBits.STUCK
                                 | StatusBits.BUS_ERROR)
        self._last_trigger_mono = time.monotonic()  # when the trigger path last sent status
        self.watchdog_after_s, self.watchdog_period_s = self._watchdog_timing()
        if estimator.model is None and estimator.model_unavailable_reason:
            log.warning("model unavailable: %s -> PHYSICS_FALLBACK, status bit 10", estimator.model_unavailable_reason)

    # ------------------------------------------------------------------ clock
    def now(self) -> float:
        """Current time on the frames' clock (latest frame stamp + monotonic time since)."""
        if self._last_ts is None:
            return time.time()
        return self._last_ts + (time.monotonic() - self._last_mono)

    def _watchdog_timing(self) -> tuple[float, float]:
        """(silence before the watchdog starts, its period): the Dampers stale timeout and the
        nominal status period (EstimatorStatus's DBC cycle time, else the trigger's, else 10 ms)."""
        trig = self.assembler.trigger
        try:
            after = self.tracker.timeout_of(trig)
        except KeyError:
            after = 0.010
        period = self.config.watchdog_period_s
        if period is None:
            period = 0.010
            for name in (OutputEncoder.STATUS, trig):
                try:
                    cycle = getattr(self.db.get_message_by_name(name), "cycle_time", None)
                except (KeyError, AttributeError):
                    cycle = None
                if cycle:
                    period = cycle / 1000.0
                    break
        return after, max(float(period), 0.0)

    def _clock(self, ts: float) -> float:
        """The stamp to use for a frame; moves the service clock (see the module doc).

        In band: ``latest - tol <= ts <= latest + tol + max_rate * (monotonic time since)``; a newer in-band stamp
        moves the clock. Out of band (or not finite): a glitch, re-stamped with the service
        clock, unless ``clock_resync_frames`` consecutive out-of-band frames agree on one
        offset to the monotonic clock: then the clock steps to them."""
        mono = time.monotonic()
        last = self._last_ts
        try:
            ts = float(ts)
            finite = math.isfinite(ts)
        except (TypeError, ValueError):
            finite = False
        if last is None:
            if not finite:
                self.stats.clock_glitches += 1
                return time.time()
            self._last_ts, self._last_mono = ts, mono
            return ts
        tol = self.config.clock_tolerance_s
        since = mono - self._last_mono
        predicted = last + since
        if finite and last - tol <= ts <= last + tol + self.config.clock_max_rate * since:
            self._jump_n = 0
            if ts >= last:
                self._last_ts, self._last_mono = ts, mono
            return ts
        if finite:
            off = ts - mono
            if self._jump_n and abs(off - self._jump_off) <= tol:
                self._jump_n += 1
            else:
                self._jump_n, self._jump_off = 1, off
            if self._jump_n >= max(1, self.config.clock_resync_frames):
                self._jump_n = 0
                self.stats.clock_resyncs += 1
                # the frames kept coming: a stepped clock, not missing samples (a real gap shows in the
                # sensor clock as usual); what holds stamps moves with it
                self.assembler.clock_step(ts - predicted)
                self.tracker.clock_step(ts - predicted)
                self._last_ts, self._last_mono = ts, mono
                self.rlog("resync", f"frame clock stepped by {ts - predicted:+.3f} s: service clock follows "
                          f"(resyncs {self.stats.clock_resyncs})")
                return ts
        self.stats.clock_glitches += 1
        self.rlog("glitch", f"frame stamped {ts - predicted:+.3f} s off the service clock: re-stamped "
                  f"(glitches {self.stats.clock_glitches})")
        return predicted

    def _mark_time(self) -> float:
        """When a bus problem happened, on the frames' clock: the latest frame's stamp (so the
        next trigger's status, evaluated at its own stamp, never sees the mark in its future)."""
        return self._last_ts if self._last_ts is not None else time.time()

    @staticmethod
    def _lateness(ts: float) -> float:
        d = time.time() - ts
        return d if -1.0 < d < 60.0 else 0.0  # frames on another clock (replays, tests): no deadline

    # ------------------------------------------------------------------ per frame
    def handle(self, msg: can.Message) -> None:
        """Process one received frame; never raises (see module doc)."""
        st = self.stats
        try:
            frame = self.decoder.decode(msg)  # counts the frame (stats.frames_in / decoded / rejected)
            if frame is None:
                self._rejected(msg)
                return
            with self._lock:
                ts = self._clock(frame.timestamp)
                if ts != frame.timestamp:
                    frame.timestamp = ts
                self.tracker.update(frame)
                if not self.assembler.update(frame) or self._fixed:
                    return
                st.triggers += 1
                late = self._lateness(ts)
                if late > self.config.deadline_s:
                    st.dropped += 1
                    # keep x_{t-1} and the model's history in step with the samples; the estimate is skipped
                    self.estimator.skip(self.assembler.window())
                    bits = int(self.tracker.status(ts, self.assembler.clock_lag).bitmask) | (self._last_bits & ~self._tracker_bits)
                    self.rlog("late", f"service behind: trigger {late * 1e3:.1f} ms late, "
                              f"estimate skipped, status sent (dropped so far: {st.dropped})")
                    skipped = True
                else:
                    win = self.assembler.window()
                    status = self.tracker.status(ts, self.assembler.clock_lag)  # ages in sensor time
                    skipped = False
            if skipped:
                self._send_status(self._last_mode, bits, ts)
                st.status_only += 1
                self._last_trigger_mono = time.monotonic()
                return
            self._estimate_and_send(win, status, ts)
            self._last_trigger_mono = time.monotonic()
        except Exception as e:  # noqa: BLE001 - the live loop must survive anything
            st.handler_errors += 1
            self.rlog("handler", f"frame handler error ({type(e).__name__}: {e}); continuing")

    def _rejected(self, msg: can.Message) -> None:
        c = self.decoder.counters
        if getattr(msg, "is_error_frame", False):
            self.stats.bus_errors += 1
            ts = getattr(msg, "timestamp", None)
            ok = isinstance(ts, float) and math.isfinite(ts) and (self._last_ts is None or abs(ts - self._last_ts) < 1.0)
            self.tracker.mark_bus_error(ts if ok else self._mark_time())
            reason = "error frame"
        elif getattr(msg, "is_remote_frame", False):
            reason = "remote frame"
        elif getattr(msg, "is_fd", False):
            reason = "CAN FD frame"
        else:
            known = (getattr(msg, "arbitration_id", None), bool(getattr(msg, "is_extended_id", False)))
            reason = "wrong DLC" if known in self.decoder.layouts else "unknown ID"
        self.rlog(reason, f"rejected {reason} (id {getattr(msg, 'arbitration_id', '?')!r}); "
                  f"rejected so far {c.rejected}", logging.INFO)

    def _estimate_and_send(self, win: SensorWindow, status: ValidityStatus, ts: float) -> list[can.Message]:
        st = self.stats
        t0 = time.perf_counter()
        res, cal = estimate_calibrated(self.estimator, self.selfcal, win, status, noise=self.pot_noise)
        us = int((time.perf_counter() - t0) * 1e6)
        st.inference_us_last = us
        st.inference_us_max = max(st.inference_us_max, us)
        mode = int(res.mode[0])
        st.mode_counts[_MODE_NAMES[mode]] += 1
        st.estimates += 1
        bits = int(res.stale_bits[0])
        self._last_mode, self._last_bits = mode, bits
        with self._tx_lock:
            frames = self.encoder.encode(res.fz[0], res.sigma[0], mode, bits, us, st.dropped, timestamp=ts)
            frames += offsets_frames(self.encoder, cal, ts)
            self._send(frames)
        if self.on_estimate is not None:
            try:
                self.on_estimate(res, frames)
            except Exception as e:  # noqa: BLE001
                self.rlog("callback", f"on_estimate callback failed: {e}")
        return frames

    def _send_status(self, mode: int, bits: int, ts: float) -> None:
        """A status frame alone (skipped trigger, watchdog): InferenceTimeUs 0."""
        with self._tx_lock:
            self._send([self.encoder.status(mode, bits, 0, self.stats.dropped, ts)])

    def watchdog_status(self) -> None:
        """Status while the trigger is missing: bit 0 (DAMPERS) forced, Mode NO_OUTPUT (no estimate
        frames go with it), the other bits as the tracker sees them now."""
        with self._lock:
            now = self.now()
            bits = int(self.tracker.status(now).bitmask) | int(StatusBits.DAMPERS)
        self._send_status(int(EstimatorMode.NO_OUTPUT), bits, now)
        self.stats.watchdog_status += 1

    def _send(self, frames: list[can.Message]) -> None:
        bus = self.bus
        if bus is None:
            return
        for m in frames:
            try:
                bus.send(m, timeout=self.config.send_timeout_s)
                self.stats.sent += 1
            except Exception as e:  # noqa: BLE001 - CanError, OSError, a bus half torn down
                self.stats.send_errors += 1
                self.tracker.mark_bus_error(self._mark_time())
                self.rlog("send", f"send failed ({type(e).__name__}: {e}); send errors {self.stats.send_errors}")

    def bus_failed(self, exc: Exception) -> None:
        """Notifier `on_error`: count, flag BUS_ERROR, ask the supervisor to reconnect."""
        self.stats.bus_errors += 1
        self.tracker.mark_bus_error(self._mark_time())  # never raises: a float store
        self.rlog("bus", f"bus error ({type(exc).__name__}: {exc}); reconnecting")
        self._failed.set()
        time.sleep(0.01)  # the Notifier retries recv() at once: do not spin until the supervisor acts

    # ------------------------------------------------------------------ fixed-rate tick
    def tick(self) -> list[can.Message]:
        """One fixed-rate estimate at the current time (also usable by tests)."""
        with self._lock:
            now = self.now()
            win = self.assembler.window(t=now)
            status = self.tracker.status(now)
        self.stats.triggers += 1
        return self._estimate_and_send(win, status, now)

    # ------------------------------------------------------------------ lifecycle
    def _connect(self) -> bool:
        if self.bus_factory is None:
            raise RuntimeError("EstimatorService.run needs a bus_factory")
        try:
            self.bus = self.bus_factory()
            self.notifier = can.Notifier(self.bus, [self.listener], timeout=0.0 if self.config.busy_poll else 0.1)
        except Exception as e:  # noqa: BLE001 - interface missing, device down, server not up yet
            self.stats.connect_failures += 1
            self.rlog("connect", f"cannot open the CAN bus ({type(e).__name__}: {e}); retrying")
            self._teardown()
            return False
        self._failed.clear()
        log.info("listening on %s", getattr(self.bus, "channel_info", self.bus))
        return True

    def _teardown(self) -> None:
        n, self.notifier = self.notifier, None
        if n is not None:
            try:
                n.stop(timeout=1.0)
            except Exception as e:  # noqa: BLE001
                log.debug("notifier stop: %s", e)
        b, self.bus = self.bus, None
        if b is not None:
            try:
                b.shutdown()
            except Exception as e:  # noqa: BLE001
                # A bus whose peer went away can raise here (python-can-remote: OSError 107 from
                # socket.shutdown) before BusABC.shutdown marked it shut down; BusABC.__del__ would
                # then retry at garbage collection and print "Exception ignored ...". Mark it shut
                # down and close its socket ourselves.
                log.debug("bus shutdown: %s", e)
                self._force_closed(b)

    @staticmethod
    def _force_closed(bus: can.BusABC) -> None:
        try:
            can.BusABC.shutdown(bus)
        except Exception as e:  # noqa: BLE001
            log.debug("bus shutdown (base): %s", e)
        bus._is_shutdown = True
        sock = getattr(bus, "socket", None)
        if sock is not None and hasattr(sock, "close"):
            try:
                sock.close()
            except Exception as e:  # noqa: BLE001
                log.debug("bus socket close: %s", e)

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self, duration: float | None = None) -> ServiceStats:
        """Serve until `stop()` or ``duration`` seconds; reconnects with backoff on bus failure."""
        cfg = self.config
        if cfg.gil_switch_interval_s is not None:
            sys.setswitchinterval(cfg.gil_switch_interval_s)
        if cfg.gc_freeze:
            # everything loaded so far (database, model sessions, a replayed log) lives for the whole run: out of
            # the collector's sight, so a full collection does not walk it (in `make demo` a 138 ms pass over the
            # demo's 90 000 frames stalled every thread and shed a trigger; docs/runtime.md "Time base")
            gc.freeze()
        end = None if duration is None else time.monotonic() + duration
        backoff = cfg.reconnect_min_s
        period = 1.0 / cfg.rate_hz if self._fixed else None
        next_tick = time.monotonic()
        next_stats = time.monotonic() + cfg.stats_interval_s if cfg.stats_interval_s > 0 else math.inf
        first = True
        backoff_at_connect = 0
        wd_period = self.watchdog_period_s if period is None else 0.0
        next_wd = 0.0
        try:
            while not self._stop.is_set() and (end is None or time.monotonic() < end):
                if self.bus is None:
                    retry, first = not first, False
                    if retry:
                        self.stats.reconnect_attempts += 1
                    if not self._connect():
                        self._stop.wait(backoff)
                        backoff = min(backoff * 2, cfg.reconnect_max_s)
                        continue
                    if retry:
                        self.stats.reconnects += 1
                    backoff_at_connect = self.stats.frames_in
                    self._last_trigger_mono = time.monotonic()
                if self._failed.is_set():
                    self._teardown()
                    if self.stats.frames_in > backoff_at_connect:
                        backoff = cfg.reconnect_min_s  # it worked for a while: start over
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, cfg.reconnect_max_s)
                    continue
                now = time.monotonic()
                if period is not None:
                    if now >= next_tick:
                        missed = int((now - next_tick) / period)
                        if missed:
                            self.stats.dropped += missed
                        next_tick += (missed + 1) * period
                        self.tick()
                    self._stop.wait(max(0.0, min(next_tick - time.monotonic(), cfg.poll_s)))
                elif wd_period > 0:
                    quiet_from = self._last_trigger_mono + self.watchdog_after_s
                    if now < quiet_from:
                        next_wd = quiet_from
                    elif now >= next_wd:
                        self.watchdog_status()
                        next_wd += wd_period  # a steady rate; behind by a period or more: no burst
                        if next_wd <= now:
                            next_wd = now + wd_period
                    self._stop.wait(max(0.0, min(next_wd - time.monotonic(), cfg.poll_s)))
                else:
                    self._stop.wait(cfg.poll_s)
                if now >= next_stats:
                    next_stats = now + cfg.stats_interval_s
                    log.info("health: %s", self.summary())
        finally:
            self._teardown()
        return self.stats

    def summary(self) -> str:
        s = self.stats
        modes = " ".join(f"{k}={v}" for k, v in s.mode_counts.items() if v)
        return (f"frames in {s.frames_in} (decoded {s.decoded}, rejected {s.rejected}), triggers {s.triggers}, "
                f"estimates {s.estimates}, dropped {s.dropped}, sent {s.sent}, send errors {s.send_errors}, "
                f"bus errors {s.bus_errors}, reconnects {s.reconnects} ok of {s.reconnect_attempts} attempts "
                f"({s.connect_failures} failed opens), status-only {s.status_only}, watchdog status "
                f"{s.watchdog_status}, clock glitches {s.clock_glitches} (resyncs {s.clock_resyncs}), inference {s.inference_us_last} us "
                f"(max {s.inference_us_max}), modes {modes or '-'}; stale bits now "
                f"{int(self.tracker.status(self.now()).bitmask) | int(StatusBits.NONE):#06x}")
