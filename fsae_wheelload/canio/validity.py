"""Input validity: which messages are stale and which channels not to trust.

The estimator must degrade, not lie, when a sensor dies.  This tracker turns
decoded frames into the ``EstimatorStatus.StaleInputs`` bitmask:

* **stale** - a message is older than ``max(timeout_factor x GenMsgCycleTime,
  min_timeout_s)`` (5 x cycle, >= 10 ms by default) or a per-message override.
  A required message that never arrived is stale; an optional one that never
  arrived is only *absent* (a car without upright accelerometers is normal).
* **NaN/SNA** - the latest value of a channel is NaN (SNA on the bus).
* **out of range** - outside the DBC ``[min|max]`` (converted to SI) or the
  configured physical limits.
* **stuck** - value unchanged for more than ``stuck_after_s`` while the
  message keeps arriving; only for channels that are noisy in practice
  (dampers, accelerometers), where a constant value means a dead ADC.

One rule, two evaluations: `ValidityRule` states it as a pure function of (time, frames) and
evaluates it over a whole log (`ValidityRule.rows`, numpy: replay's ``row_validity`` and the
training rows' ``valid``); `ValidityTracker` evaluates the same rule incrementally, per frame, in
pure Python (the live service). tests/test_validity.py checks both agree bit for bit on the demo
log and on logs with injected faults. The lookup-table range of damper and rack travel is the
estimator's own check (it applies to the self-calibrated travel, estimator.py).

Everything recovers by itself: a fresh frame clears stale, a valid value
clears NaN/range, a changed value clears stuck.  :meth:`ValidityTracker.update`
and :meth:`ValidityTracker.status` never raise.

Timestamps: ``status(now)`` must use the same clock as the frames'
``timestamp`` (python-can uses ``time.time()`` for live buses). ``lag`` (the trigger
stream's backlog, `timebase.SampleClock.lag_s`) is subtracted from message ages: after a
stall the first frames of the burst are judged in sensor time, so a frame that was
only delayed together with everything else is not called stale.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntFlag
from typing import Any

import numpy as np

from .decode import DecodedFrame
from .signals import CORNERS, DEFAULT_CHANNEL_MAP, REQUIRED_CHANNELS, ChannelMap

__all__ = ["MessageRule", "RowFlags", "StatusBits", "ValidityConfig", "ValidityRule", "ValidityStatus", "ValidityTracker",
           "bits_to_names", "channel_bit"]


class StatusBits(IntFlag):
    """Bit layout of ``EstimatorStatus.StaleInputs`` (see the DBC comment): stale inputs (bits 0-6) and
    the estimator's other status (NaN, range, stuck, model, bus, envelope, calibration, time gap).
    Named for all of it; the DBC signal keeps its name so existing logger configs still decode."""

    NONE = 0
    DAMPERS = 1 << 0
    STEERING = 1 << 1
    IMU_ACCEL = 1 << 2
    IMU_GYRO = 1 << 3
    WHEEL_SPEEDS = 1 << 4
    VEHICLE_SPEED = 1 << 5
    UPRIGHT_ACCEL = 1 << 6
    NAN_INPUT = 1 << 7
    OUT_OF_RANGE = 1 << 8
    STUCK = 1 << 9
    MODEL = 1 << 10
    BUS_ERROR = 1 << 11
    ENVELOPE = 1 << 12  # input outside what the estimate was trained/calibrated on: model features (blended toward
    # physics) or damper-pot noise above the calibrated level (pot_noise.py: sigma widened)
    CAL_DRIFT = 1 << 13  # sum Fz disagrees with m (g + a_z) + downforce beyond its sigma, sustained
    CAL_ACTIVE = 1 << 14  # damper zero offsets from a standstill self-calibration applied
    TIME_GAP = 1 << 15  # a real gap (samples missing) in the Dampers stream in the last ~1 s (timebase.py)


def channel_bit(channel: str) -> StatusBits:
    """Staleness bit of a logical channel (``NONE`` for ground truth ``fz_true_*``)."""
    if channel.startswith("damper_"):
        return StatusBits.DAMPERS
    if channel in ("rack", "steer_wheel"):
        return StatusBits.STEERING
    if channel.startswith("accel_"):
        return StatusBits.IMU_ACCEL
    if channel in ("roll_rate", "pitch_rate", "yaw_rate"):
        return StatusBits.IMU_GYRO
    if channel.startswith("wheel_speed_"):
        return StatusBits.WHEEL_SPEEDS
    if channel == "speed":
        return StatusBits.VEHICLE_SPEED
    if channel.startswith("upright_accel_"):
        return StatusBits.UPRIGHT_ACCEL
    return StatusBits.NONE


_DEFAULT_STUCK = frozenset(
    [f"damper_{c}" for c in CORNERS] + ["accel_x", "accel_y", "accel_z"] + [f"upright_accel_{c}" for c in CORNERS]
)
_DEFAULT_IGNORE = frozenset(f"fz_true_{c}" for c in CORNERS)


@dataclass(frozen=True)
class ValidityConfig:
    """Thresholds; defaults suit the project DBC at 200-500 Hz."""

    timeout_factor: float = 5.0
    min_timeout_s: float = 0.010
    fallback_timeout_s: float = 0.100  # message without GenMsgCycleTime
    timeouts_s: Mapping[str, float] = field(default_factory=dict)  # per-message override
    stuck_after_s: float = 0.5
    stuck_channels: frozenset[str] = _DEFAULT_STUCK
    physical_limits: Mapping[str, tuple[float, float]] = field(default_factory=dict)  # SI, per channel
    check_dbc_range: bool = True
    ignore_channels: frozenset[str] = _DEFAULT_IGNORE  # ground truth is not an input
    bus_error_hold_s: float = 0.5


@dataclass(frozen=True)
class ValidityStatus:
    """Snapshot at one instant; ``bitmask`` is what goes into ``StaleInputs``."""

    bitmask: int
    stale_messages: frozenset[str]
    absent_messages: frozenset[str]
    nan_channels: frozenset[str]
    out_of_range_channels: frozenset[str]
    stuck_channels: frozenset[str]
    invalid_channels: frozenset[str]

    @property
    def ok(self) -> bool:
        return self.bitmask == 0


@dataclass(frozen=True)
class MessageRule:
    """One monitored message of the rule: its timeout, its bit and its channels' limits."""

    name: str
    timeout: float  # [s] max(timeout_factor x GenMsgCycleTime, min_timeout_s), or the override
    bit: int  # StatusBits of its channels
    channels: tuple[str, ...]
    required: bool  # never seen = stale (else: absent)
    limits: tuple[tuple[float, float], ...]  # SI [lo, hi] per channel (DBC range ∩ physical_limits)
    stuck: tuple[bool, ...]  # per channel: watched by the stuck check


@dataclass(frozen=True)
class RowFlags:
    """The rule evaluated at N instants (offline): every field of `ValidityStatus`, per row.

    ``bitmask`` (N,); the others map a message or a channel to an (N,) bool column."""

    bitmask: np.ndarray
    invalid: dict[str, np.ndarray]
    stale: dict[str, np.ndarray]
    absent: dict[str, np.ndarray]
    nan: dict[str, np.ndarray]
    out_of_range: dict[str, np.ndarray]
    stuck: dict[str, np.ndarray]

    def status(self, i: int) -> ValidityStatus:
        """Row ``i`` as the live snapshot (what `ValidityTracker.status` returns at that instant)."""
        def on(d: dict[str, np.ndarray]) -> frozenset[str]:
            return frozenset(k for k, v in d.items() if v[i])
        return ValidityStatus(int(self.bitmask[i]), on(self.stale), on(self.absent), on(self.nan),
                              on(self.out_of_range), on(self.stuck), on(self.invalid))


class ValidityRule:
    """The one validity rule, compiled from the DBC, the channel map and the config.

    A pure function of (time, frames): at instant ``t`` (sensor time ``t - lag``) it reads only
    the frames with timestamp <= ``t``. Per monitored message, with ``last`` its latest frame:

    * stale  - never seen and required, or ``(t - lag) - last.t > timeout``;
      absent - never seen and optional (no bit);
    * per channel of ``last`` (value ``v``, SI):
      NaN (SNA) - ``v`` is NaN; out of range - ``v`` not NaN and not ``lo <= v <= hi``;
      stuck - watched channel, message not stale, ``v`` not NaN, and ``last.t - start > stuck_after_s``
      where ``start`` is the timestamp of the first frame of the run of consecutive frames whose
      value equals ``v`` (a NaN frame ends a run);
    * ``invalid`` = the channels of stale messages, NaN, out of range and stuck channels; bits: the
      stale messages' bits, NAN_INPUT, OUT_OF_RANGE, STUCK; BUS_ERROR while ``t - e <= bus_error_hold_s``
      for the latest bus error ``e <= t`` (live: `ValidityTracker.mark_bus_error`; a log: its error frames).

    `ValidityTracker` evaluates it incrementally, per frame (pure Python, O(channels) a frame);
    `rows` evaluates it over a whole bulk-decoded log (numpy). tests/test_validity.py checks
    that the two agree bit for bit. Live frames are judged in arrival order, so the two agree
    where frames arrive in timestamp order (ties between messages: live has not yet seen a
    frame that arrives after the trigger with the trigger's own timestamp).
    """

    def __init__(self, db: Any, channel_map: ChannelMap | None = None, config: ValidityConfig | None = None) -> None:
        self.config = cfg = config if config is not None else ValidityConfig()
        cmap = channel_map if channel_map is not None else DEFAULT_CHANNEL_MAP
        msgs: list[MessageRule] = []
        for mname in cmap.messages():
            specs = [s for s in cmap.by_message(mname) if s.name not in cfg.ignore_channels]
            if not specs:
                continue
            try:
                msg = db.get_message_by_name(mname)
            except (KeyError, AttributeError):
                msg = None
            cycle = getattr(msg, "cycle_time", None) if msg is not None else None
            if mname in cfg.timeouts_s:
                timeout = float(cfg.timeouts_s[mname])
            elif cycle:
                timeout = max(cfg.timeout_factor * cycle / 1000.0, cfg.min_timeout_s)
            else:
                timeout = cfg.fallback_timeout_s
            bit = 0
            for s in specs:
                bit |= int(channel_bit(s.name))
            msgs.append(MessageRule(
                mname, timeout, bit, tuple(s.name for s in specs), any(s.name in REQUIRED_CHANNELS for s in specs),
                tuple(self._range(s, msg) for s in specs), tuple(s.name in cfg.stuck_channels for s in specs)))
        self.messages: tuple[MessageRule, ...] = tuple(msgs)
        self.by_name: dict[str, MessageRule] = {m.name: m for m in msgs}

    def _range(self, spec: Any, msg: Any) -> tuple[float, float]:
        lo, hi = -math.inf, math.inf
        if self.config.check_dbc_range and msg is not None:
            sig = next((s for s in msg.signals if s.name == spec.signal), None)
            if sig is not None and sig.minimum is not None and sig.maximum is not None:
                a, b = spec.to_si(sig.minimum), spec.to_si(sig.maximum)
                lo, hi = min(a, b), max(a, b)
                tol = 1e-9 * max(1.0, hi - lo)  # quantisation round-off at the limits
                lo, hi = lo - tol, hi + tol
        if spec.name in self.config.physical_limits:
            plo, phi = self.config.physical_limits[spec.name]
            lo, hi = max(lo, float(plo)), min(hi, float(phi))
        return lo, hi

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(c for m in self.messages for c in m.channels)

    def rows(self, decoded: Mapping[str, Any], t: np.ndarray, lag: np.ndarray | float | None = None,
             bus_errors: np.ndarray | None = None) -> RowFlags:
        """The rule at every instant ``t`` (N,) of a bulk-decoded log (`decode_bulk`: per message
        ``.t`` sorted and ``.channels``); ``lag`` (N,) or scalar, as `ValidityTracker.status`;
        ``bus_errors``: sorted times of the log's error frames (BUS_ERROR for ``bus_error_hold_s``
        after each, as the live service marks them)."""
        t = np.asarray(t, np.float64).reshape(-1)
        tt = t if lag is None else t - np.asarray(lag, np.float64)
        n = t.shape[0]
        bits = np.zeros(n, np.int64)
        invalid: dict[str, np.ndarray] = {}
        stale_d: dict[str, np.ndarray] = {}
        absent_d: dict[str, np.ndarray] = {}
        nan_d: dict[str, np.ndarray] = {}
        oor_d: dict[str, np.ndarray] = {}
        stuck_d: dict[str, np.ndarray] = {}
        after = self.config.stuck_after_s
        no = np.zeros(n, bool)
        for m in self.messages:
            msg = decoded.get(m.name)
            tm = np.asarray(msg.t, np.float64) if msg is not None else np.zeros(0)
            if tm.shape[0] == 0:
                stale = np.full(n, m.required)
                stale_d[m.name], absent_d[m.name] = stale, ~stale
                if m.required:
                    bits |= m.bit
                for ch in m.channels:
                    invalid[ch] = stale.copy()
                continue
            idx = np.searchsorted(tm, t, side="right") - 1
            seen = idx >= 0
            j = np.clip(idx, 0, None)
            stale = np.where(seen, (tt - tm[j]) > m.timeout, m.required)
            stale_d[m.name], absent_d[m.name] = stale, ~seen & ~stale
            bits |= np.where(stale, m.bit, 0)
            for ch, (lo, hi), watch in zip(m.channels, m.limits, m.stuck):
                bad = stale.copy()
                if ch in msg.channels:
                    vf = np.asarray(msg.channels[ch], np.float64)
                    v = vf[j]
                    isnan = np.isnan(v)
                    with np.errstate(invalid="ignore"):
                        nan = seen & isnan
                        oor = seen & ~isnan & ~((v >= lo) & (v <= hi))
                    nan_d[ch], oor_d[ch] = nan, oor
                    bad |= nan | oor
                    if watch:
                        st = seen & ~stale & _stuck_frames(tm, vf, after)[j]
                        stuck_d[ch] = st
                        bad |= st
                invalid[ch] = bad
        def any_of(d: dict[str, np.ndarray]) -> np.ndarray:
            out = no.copy()
            for v in d.values():
                out |= v
            return out
        bits |= np.where(any_of(nan_d), int(StatusBits.NAN_INPUT), 0)
        bits |= np.where(any_of(oor_d), int(StatusBits.OUT_OF_RANGE), 0)
        bits |= np.where(any_of(stuck_d), int(StatusBits.STUCK), 0)
        te = np.zeros(0) if bus_errors is None else np.asarray(bus_errors, np.float64).reshape(-1)
        if te.shape[0]:
            k = np.searchsorted(te, t, side="right") - 1
            d = t - te[np.clip(k, 0, None)]
            bits |= np.where((k >= 0) & (d >= 0) & (d <= self.config.bus_error_hold_s), int(StatusBits.BUS_ERROR), 0)
        return RowFlags(bits, invalid, stale_d, absent_d, nan_d, oor_d, stuck_d)


def _stuck_frames(tm: np.ndarray, v: np.ndarray, after: float) -> np.ndarray:
    """Per frame: stuck by the rule (value not NaN, equal to the previous frames' for more than
    ``after`` seconds of frame time; a NaN frame ends a run)."""
    nan = np.isnan(v)
    new = np.ones(v.shape, bool)
    if v.shape[0] > 1:
        new[1:] = nan[:-1] | (v[1:] != v[:-1])
    start = tm[np.maximum.accumulate(np.where(new, np.arange(v.shape[0]), 0))]
    return ~nan & ((tm - start) > after)


@dataclass
class _MsgInfo:
    timeout: float
    bit: int
    channels: tuple[str, ...]
    required: bool
    last_seen: float | None = None


class ValidityTracker:
    """`ValidityRule` evaluated live: message ages and channel health from decoded frames."""

    def __init__(self, db: Any, channel_map: ChannelMap | None = None, config: ValidityConfig | None = None) -> None:
        self.rule = rule = ValidityRule(db, channel_map, config)
        self.config = rule.config
        self._msgs: dict[str, _MsgInfo] = {}
        self._limits: dict[str, tuple[float, float]] = {}
        self._chan_msg: dict[str, str] = {}
        watch: set[str] = set()
        for m in rule.messages:
            for ch, lim, w in zip(m.channels, m.limits, m.stuck):
                self._chan_msg[ch] = m.name
                self._limits[ch] = lim
                if w:
                    watch.add(ch)
            self._msgs[m.name] = _MsgInfo(m.timeout, m.bit, m.channels, m.required)
        self._stuck_watch = frozenset(watch)
        self.reset()

    # -- state ----------------------------------------------------------
    def reset(self) -> None:
        """Forget everything seen (e.g. when a replay seeks)."""
        for m in self._msgs.values():
            m.last_seen = None
        self._nan: set[str] = set()
        self._range_bad: set[str] = set()
        self._last_val: dict[str, float] = {}
        self._last_change: dict[str, float] = {}
        self._last_bus_error: float | None = None
        self.errors = 0  # frames update() could not use

    @property
    def monitored_messages(self) -> tuple[str, ...]:
        return tuple(self._msgs)

    def timeout_of(self, message: str) -> float:
        return self._msgs[message].timeout

    def clock_step(self, dt: float) -> None:
        """The frames' clock was stepped by ``dt`` [s] while frames kept coming (the service's resync): what
        was seen stays as old as it was, so nothing turns stale (or fresh) by the step."""
        for m in self._msgs.values():
            if m.last_seen is not None:
                m.last_seen += dt
        for ch in self._last_change:
            self._last_change[ch] += dt
        if self._last_bus_error is not None:
            self._last_bus_error += dt

    def mark_bus_error(self, now: float) -> None:
        """Record a bus error (sets BUS_ERROR for ``bus_error_hold_s``)."""
        self._last_bus_error = now

    def update(self, frame: DecodedFrame) -> None:
        """Feed one decoded frame (frames of unmonitored messages are ignored)."""
        try:
            info = self._msgs.get(frame.message)
            if info is None:
                return
            t = float(frame.timestamp)
            info.last_seen = t
            chans = frame.channels
            for ch in info.channels:
                if ch not in chans:
                    continue
                v = chans[ch]
                if math.isnan(v):  # SNA: not out of range, ends a stuck run (never "stuck")
                    self._nan.add(ch)
                    self._range_bad.discard(ch)
                    self._last_val.pop(ch, None)
                    continue
                self._nan.discard(ch)
                lo, hi = self._limits[ch]
                if lo <= v <= hi:
                    self._range_bad.discard(ch)
                else:
                    self._range_bad.add(ch)
                if ch in self._stuck_watch and self._last_val.get(ch) != v:
                    self._last_val[ch] = v
                    self._last_change[ch] = t
        except Exception:  # noqa: BLE001 - never let a malformed frame stop the estimator
            self.errors += 1

    def status(self, now: float, lag: float = 0.0) -> ValidityStatus:
        """The rule at time ``now`` (same clock as frame timestamps) over the frames fed so far;
        ``lag`` >= 0 [s] is taken off message ages (staleness only)."""
        try:
            return self._status(float(now), float(lag))
        except Exception:  # noqa: BLE001 - fail safe: everything stale
            self.errors += 1
            all_ch = frozenset(self._chan_msg)
            bits = 0
            for m in self._msgs.values():
                bits |= m.bit
            return ValidityStatus(bits, frozenset(self._msgs), frozenset(), frozenset(), frozenset(), frozenset(), all_ch)

    def _status(self, now: float, lag: float = 0.0) -> ValidityStatus:
        bits = 0
        stale: set[str] = set()
        absent: set[str] = set()
        invalid: set[str] = set()
        stuck: set[str] = set()
        stuck_after = self.config.stuck_after_s
        for name, m in self._msgs.items():
            if m.last_seen is None:
                if m.required:
                    stale.add(name)
                    bits |= m.bit
                    invalid.update(m.channels)
                else:
                    absent.add(name)
                continue
            if now - lag - m.last_seen > m.timeout:
                stale.add(name)
                bits |= m.bit
                invalid.update(m.channels)
                continue
            for ch in m.channels:
                if (
                    ch in self._stuck_watch
                    and ch in self._last_val
                    and m.last_seen - self._last_change[ch] > stuck_after
                ):
                    stuck.add(ch)
        if self._nan:
            bits |= StatusBits.NAN_INPUT
        if self._range_bad:
            bits |= StatusBits.OUT_OF_RANGE
        if stuck:
            bits |= StatusBits.STUCK
        if self._last_bus_error is not None and 0 <= now - self._last_bus_error <= self.config.bus_error_hold_s:
            bits |= StatusBits.BUS_ERROR
        invalid |= self._nan | self._range_bad | stuck
        return ValidityStatus(
            int(bits),
            frozenset(stale),
            frozenset(absent),
            frozenset(self._nan),
            frozenset(self._range_bad),
            frozenset(stuck),
            frozenset(invalid),
        )


def bits_to_names(mask: int) -> list[str]:
    """Human-readable names of the set bits (for logs and the CLI)."""
    return [b.name for b in StatusBits if b.value and mask & b.value and b.name]
