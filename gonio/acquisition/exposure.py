"""Exposure control: how long each reading of a run is exposed, fixed or chosen per entry within a time budget.

A run's exposure is either **fixed** (every reading at ``exposure_ms``, a
saturated one again at a quarter of it, as the plan says) or **auto**: the
exposure of each entry is chosen so that its brightest channel lands near
``target`` of the sensor's full well, predicted from the reading taken just
before (the plan is tour-ordered, so the previous entry is a neighbour of
this one), with

- a short pre-exposure (:data:`PRE_EXPOSURE_MS`) where nothing is known yet:
  the first entry of a session, after a lamp reference, after a jump of the
  arms (more than :data:`JUMP_DEG` on an axis) or after a reading that stayed
  saturated;
- a re-measure at a longer exposure when a reading comes back darker than
  ``target / 4`` of full well and a longer exposure is allowed (at least
  twice the one taken);
- the run's re-measure at a quarter of the exposure while saturated;

every exposure bounded by ``max_exposure_ms`` and by a **time budget**:
``budget_ms`` of exposure + readout per entry (each exposure costs the
plan's ``readout_ms`` too).  The budget is enforced as a running total: an
exposure is taken only if what remains of the session's budget still pays
a shortest reading (:data:`MIN_EXPOSURE_MS` + readout) for every entry
left, so a plan's auto estimate (moves + entries x ``budget_ms``) is a true
bound on its rig time besides homing, calibration and link retries.
Within the budget an entry's exposure is capped at the average allowance
plus a part of what earlier entries left unspent (bright cells need
little), so the dim stretches of the tour share what the bright ones saved.

Use::

    spec = ExposureSpec.auto(budget_ms=120.0, readout_ms=50.0)    # or ExposureSpec.fixed(10.0)
    policy = ExposurePolicy(spec, entries=len(plan))
    policy.begin_entry(pose_deg)
    exposure = policy.first()                  # the first exposure of the entry
    reading = device.measure(exposure)
    while (exposure := policy.next(reading)) is not None:   # a re-measure: longer, or shorter if saturated
        reading = device.measure(exposure)
    policy.keep(reading)                       # the entry's reading: the next entry's prediction

Every call is a few float operations (no numpy), so the run keeps its pace.
:func:`exposure_options` turns a run's options and its plan into an
:class:`ExposureSpec`; :func:`auto_budget_ms` is the per-entry budget a plan
is made with (:data:`BUDGET_RATIO` x the fixed-exposure plan's time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import GonioError

__all__ = ["AUTO", "BUDGET_RATIO", "DEFAULT_MAX_EXPOSURE_MS", "DEFAULT_TARGET", "JUMP_DEG", "MAX_AUTO_EXPOSURE_MS",
           "MIN_EXPOSURE_MS", "PRE_EXPOSURE_MS", "ExposureError", "ExposurePolicy", "ExposureSpec",
           "auto_budget_ms", "check_budget_ratio", "check_target", "expose_entry", "exposure_options",
           "parse_exposure"]

#: The word for the automatic policy (run option / plan field ``exposure``).
AUTO = "auto"
#: Share of full well the brightest channel of a reading is aimed at.
DEFAULT_TARGET = 0.5
#: Longest exposure the automatic policy chooses unless told otherwise, ms.
DEFAULT_MAX_EXPOSURE_MS = 1000.0
#: Most a ``max_exposure_ms`` may be: the rig protocol's longest exposure (``MEAS`` accepts (0, 10000] ms).
MAX_AUTO_EXPOSURE_MS = 10_000.0
#: Longest fixed exposure, ms (a plan file's limit, a minute).
MAX_FIXED_EXPOSURE_MS = 60_000.0
#: Shortest exposure the automatic policy takes, ms.
MIN_EXPOSURE_MS = 0.05
#: The exposure of a pre-exposure, ms (where no reading predicts the entry).
PRE_EXPOSURE_MS = 2.0
#: An arm moving more than this (degrees) on one axis since the last reading: the last reading predicts nothing.
JUMP_DEG = 20.0
#: An auto plan's time is at most this times the same plan's at the fixed default exposure.
BUDGET_RATIO = 1.15
#: Accepted budget ratios (an auto plan's time over the fixed default plan's), ends included.
BUDGET_RATIO_RANGE = (0.5, 100.0)
#: Bounds of ``target``.
TARGET_RANGE = (0.01, 0.95)
#: Entries over which unspent budget is shared out (the cap of one entry: allowance + bank / this).
_HORIZON = 20.0


def _ms(value):
    """``value`` ms rounded down to a microsecond (a rounded exposure never exceeds what the budget allows)."""
    return math.floor(value * 1000.0) / 1000.0


class ExposureError(GonioError, ValueError):
    """An exposure setting that is not usable; the message names it and what is accepted."""


def _shown(value):
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "..."


def _number(value, name, lowest, highest, accepted):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ExposureError(f"{name} {_shown(value)} is not a number; accepted: {accepted}")
    if isinstance(value, int) and abs(value) > 1e15:
        raise ExposureError(f"{name} is an integer of {len(str(abs(value)))} digits; accepted: {accepted}")
    value = float(value)
    if not (math.isfinite(value) and lowest < value <= highest):
        raise ExposureError(f"{name} {_shown(value)} is out of range; accepted: {accepted}")
    return value


def parse_exposure(value, name="exposure", maximum=MAX_FIXED_EXPOSURE_MS):
    """``"auto"`` or a number of ms in (0, ``maximum``], from a value or its text; :class:`ExposureError` else."""
    accepted = f"'auto' or a number of ms > 0 and at most {maximum:g}"
    if isinstance(value, str):
        text = value.strip()
        if text.lower() == AUTO:
            return AUTO
        try:
            value = float(text)
        except ValueError:
            raise ExposureError(f"{name} {_shown(text)} is neither 'auto' nor a number; accepted: {accepted}") from None
    return _number(value, name, 0.0, maximum, accepted)


def check_target(value, name="exposure_target"):
    """A target share of full well in :data:`TARGET_RANGE`; :class:`ExposureError` else."""
    low, high = TARGET_RANGE
    return _number(value, name, low - 1e-12, high, f"a share of full well from {low:g} to {high:g}")


def check_max_exposure(value, name="max_exposure_ms"):
    """A longest exposure in ms, > 0 and at most :data:`MAX_AUTO_EXPOSURE_MS`; :class:`ExposureError` else."""
    return _number(value, name, 0.0, MAX_AUTO_EXPOSURE_MS, f"a number of ms > 0 and at most {MAX_AUTO_EXPOSURE_MS:g}")


def check_budget_ratio(value, name="exposure_budget"):
    """A budget ratio in :data:`BUDGET_RATIO_RANGE`; :class:`ExposureError` else."""
    low, high = BUDGET_RATIO_RANGE
    return _number(value, name, low - 1e-12, high,
                   f"a ratio of the fixed {10:g} ms plan's time from {low:g} to {high:g} (default {BUDGET_RATIO:g})")


def auto_budget_ms(move_seconds, entries, base_exposure_ms, readout_ms, ratio=BUDGET_RATIO):
    """Exposure + readout ms per entry such that moves + entries x it = ``ratio`` x the fixed plan's time.

    The fixed plan: ``move_seconds`` plus ``entries`` x (``base_exposure_ms`` +
    ``readout_ms``).  Rounded down to a microsecond, and never below one
    shortest reading (:data:`MIN_EXPOSURE_MS` + readout).
    """
    n = max(int(entries), 1)
    fixed_ms = 1000.0 * float(move_seconds) + n * (float(base_exposure_ms) + float(readout_ms))
    per_entry = (ratio * fixed_ms - 1000.0 * float(move_seconds)) / n
    return max((math.floor(per_entry * 1000.0) - 1) / 1000.0, MIN_EXPOSURE_MS + float(readout_ms))


@dataclass(frozen=True)
class ExposureSpec:
    """How a run exposes its readings: ``mode`` ``"fixed"`` (at ``exposure_ms``) or ``"auto"``.

    For auto, ``exposure_ms`` is the exposure of the lamp reference (a fixed,
    unsaturated one), ``budget_ms`` the exposure + readout time allowed per
    entry on average and ``readout_ms`` what each exposure costs besides.
    """

    mode: str
    exposure_ms: float
    max_exposure_ms: float = DEFAULT_MAX_EXPOSURE_MS
    target: float = DEFAULT_TARGET
    budget_ms: float | None = None
    readout_ms: float = 50.0

    @classmethod
    def fixed(cls, exposure_ms, readout_ms=50.0):
        return cls("fixed", float(exposure_ms), readout_ms=float(readout_ms))

    @classmethod
    def auto(cls, budget_ms, readout_ms=50.0, *, exposure_ms=10.0, max_exposure_ms=DEFAULT_MAX_EXPOSURE_MS,
             target=DEFAULT_TARGET):
        return cls(AUTO, float(exposure_ms), float(max_exposure_ms), float(target), float(budget_ms),
                   float(readout_ms))

    @property
    def is_auto(self):
        return self.mode == AUTO

    def describe(self):
        """What the connected event and a report say about the policy."""
        if not self.is_auto:
            return {"exposure": self.exposure_ms}
        return {"exposure": AUTO, "target": self.target, "max_exposure_ms": self.max_exposure_ms,
                "budget_ms": self.budget_ms, "readout_ms": self.readout_ms, "reference_exposure_ms": self.exposure_ms}


def exposure_options(options, plan, default_ms):
    """The :class:`ExposureSpec` of a run from its ``options`` over its ``plan`` (a plan file's dict).

    A run option ``exposure`` (``"auto"`` or ms) wins, then ``exposure_ms``
    (fixed), then the plan's ``exposure`` (an older plan has none: fixed at
    its ``exposure_ms``).  ``max_exposure_ms`` and ``exposure_target`` come
    from the options, else the plan; an auto budget from the plan, else
    :data:`BUDGET_RATIO` x (``default_ms`` + readout) per entry.  Raises
    :class:`ExposureError` naming a setting it cannot use.
    """
    options, plan = options or {}, plan or {}
    readout = float(plan.get("readout_ms", 50.0))
    base = float(plan.get("exposure_ms") or default_ms)
    if options.get("exposure") is not None:
        mode = parse_exposure(options["exposure"], "run option exposure")
    elif options.get("exposure_ms") is not None:
        mode = float(options["exposure_ms"])
    elif plan.get("exposure") is not None:
        mode = parse_exposure(plan["exposure"], "plan field exposure")
    else:
        mode = base
    if mode != AUTO:
        return ExposureSpec.fixed(mode, readout)

    def pick(name):
        value = options.get(name)
        return plan.get(name) if value is None else value
    max_ms = pick("max_exposure_ms")
    target = pick("exposure_target")
    budget = plan.get("exposure_budget_ms")
    if budget is None:
        budget = BUDGET_RATIO * (base + readout)
    return ExposureSpec.auto(
        budget, readout, exposure_ms=base,
        max_exposure_ms=DEFAULT_MAX_EXPOSURE_MS if max_ms is None else check_max_exposure(max_ms),
        target=DEFAULT_TARGET if target is None else check_target(target))


class ExposurePolicy:
    """The exposures of one session of a run (see the module's docstring); counts what it did.

    ``entries`` is how many entries the session has left to measure (the
    budget is ``entries`` x ``spec.budget_ms``).  Counters: ``pre``,
    ``remeasured_dark``, ``remeasured_saturated``, ``exposures`` (every
    exposure taken) and ``spent_ms`` (exposure + readout of them all).
    """

    def __init__(self, spec, entries):
        self.spec = spec
        self.auto = spec.is_auto
        self.left = int(entries)
        self.total_ms = (spec.budget_ms or 0.0) * self.left
        self.readout = spec.readout_ms
        self.shortest = MIN_EXPOSURE_MS + self.readout
        self.spent_ms = 0.0
        self.started = 0
        self.pre = self.remeasured_dark = self.remeasured_saturated = self.exposures = 0
        self.rate = None  # counts per ms at gain 1 of the last kept reading's brightest channel, None: unknown
        self.well = None  # (full well - dark) of that reading
        self.pose = None
        self._stage = None  # "pre", "main" or "again" for the reading of the entry just taken
        self._cap = 0.0

    # -- bookkeeping ------------------------------------------------------

    def _spend(self, exposure):
        self.spent_ms += exposure + self.readout
        self.exposures += 1
        return exposure

    def _room(self):
        """The longest exposure the budget can pay now, keeping a shortest reading for every entry after this."""
        return self.total_ms - self.spent_ms - (self.left - 1) * self.shortest - self.readout

    def forget(self):
        """Nothing predicts the next entry any more (a lamp reference was taken)."""
        self.rate = None

    def counters(self):
        """``{"pre", "remeasured_dark", "remeasured_saturated", "exposures", "exposure_seconds"}``."""
        return {"pre": self.pre, "remeasured_dark": self.remeasured_dark,
                "remeasured_saturated": self.remeasured_saturated, "exposures": self.exposures,
                "exposure_seconds": self.spent_ms / 1000.0}

    # -- one entry --------------------------------------------------------

    def begin_entry(self, pose_deg):
        """The arms are at ``pose_deg`` (four angles) for the next entry: a jump forgets the prediction."""
        last, self.pose = self.pose, pose_deg
        if last is not None and self.rate is not None:
            if max(abs(a - b) for a, b in zip(pose_deg, last)) > JUMP_DEG:
                self.rate = None

    def _wanted(self, rate):
        """The exposure putting the brightest channel at ``target`` of full well, within the caps."""
        wanted = self.spec.target * self.well / rate if rate > 0 else self.spec.max_exposure_ms
        return max(MIN_EXPOSURE_MS, min(wanted, self.spec.max_exposure_ms, self._cap))

    def _predict(self, reading):
        """The peak rate (counts / ms at gain 1) of an unsaturated reading; sets the full well it is scaled to."""
        gain = reading.gain or 1
        self.well = (reading.full_well - reading.dark) / gain
        return max(max(reading.counts) - reading.dark, 0.0) / reading.exposure_ms / gain

    def first(self):
        """The first exposure of the entry (a pre-exposure when nothing predicts it)."""
        if not self.auto:
            return self._spend(self.spec.exposure_ms)
        allowance = self.spec.budget_ms - self.readout
        bank = self.started * self.spec.budget_ms - self.spent_ms
        self.started += 1
        self._cap = max(MIN_EXPOSURE_MS, allowance + bank / _HORIZON)
        room = self._room()
        if self.rate is None and room - PRE_EXPOSURE_MS >= self.shortest:  # pre-exposure + a reading
            self._stage = "pre"
            self.pre += 1
            return self._spend(PRE_EXPOSURE_MS)
        self._stage = "main"
        if self.rate is None:
            exposure = min(self.spec.exposure_ms, self._cap)
        else:
            exposure = self._wanted(self.rate)
        return self._spend(max(MIN_EXPOSURE_MS, _ms(min(exposure, room))))

    def next(self, reading, retries_left=True):
        """The exposure to take the entry again at after ``reading``, or None to keep ``reading``.

        Saturated: a quarter of its exposure (fixed: always; auto: when the
        budget pays it), while ``retries_left``.  Auto, too dark (brightest
        channel under ``target / 4`` of full well): once, longer.
        """
        if reading.saturated:
            if not retries_left:
                return None
            shorter = reading.exposure_ms / 4.0
            if not self.auto:
                return self._spend(shorter)
            if self._room() < shorter:
                return None
            self.remeasured_saturated += 1
            self._stage = "again"
            return self._spend(shorter)
        if not self.auto or self._stage == "again":
            return None
        well = reading.full_well - reading.dark
        peak = max(reading.counts) - reading.dark
        longer = self._wanted(self._predict(reading))
        if self._stage == "pre":
            if longer <= 2.0 * reading.exposure_ms:
                return None  # the pre-exposure is already a good reading
            room = self._room()
            if room < MIN_EXPOSURE_MS:
                return None  # the budget pays no second reading: keep the pre-exposure
            self._stage = "main"
            return self._spend(max(MIN_EXPOSURE_MS, _ms(min(longer, room))))
        if peak >= self.spec.target / 4.0 * well or longer < 2.0 * reading.exposure_ms:
            return None
        longer = min(longer, self._room())
        if longer < 2.0 * reading.exposure_ms:
            return None
        self.remeasured_dark += 1
        self._stage = "again"
        return self._spend(_ms(longer))

    def keep(self, reading):
        """``reading`` is the entry's: it predicts the next entry (a saturated one predicts nothing)."""
        self.left -= 1
        self._stage = None
        if not self.auto:
            return
        if reading.saturated:
            self.rate = None
            return
        self.rate = self._predict(reading)


def expose_entry(measure, policy: ExposurePolicy, retries: int, on_saturated_retry=None):
    """The entry's kept reading: ``measure(exposure_ms)`` at the exposures ``policy`` chooses.

    The one loop every synchronous run path shares (gonio's run loop, the
    Bluesky flyer): the policy's first exposure, then again while
    :meth:`ExposurePolicy.next` asks (a saturated reading at a quarter, at
    most ``retries`` times; auto: a longer one when dark), and the reading
    kept is told to the policy.  ``on_saturated_retry()`` is called before
    each retry of a saturated reading (a counter of the caller's).
    """
    reading = measure(policy.first())
    tries = 0
    while (exposure := policy.next(reading, tries < retries)) is not None:
        if reading.saturated:
            tries += 1
            if on_saturated_retry is not None:
                on_saturated_retry()
        reading = measure(exposure)
    policy.keep(reading)
    return reading
