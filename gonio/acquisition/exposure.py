"""Exposure control: how long each reading of a run is exposed, fixed or chosen per entry within a time budget.

A run's exposure is either **fixed** (every reading at ``exposure_ms``, a
saturated one again at a quarter of it, as the plan says) or **auto**: the
exposure of each entry is chosen from the brightness of the reading taken
just before (the plan is tour-ordered, so the previous entry is a neighbour
of this one) so that the run spends its **time budget** where it buys the
most: ``budget_ms`` of exposure + readout per entry on average (each
exposure costs the plan's ``readout_ms`` too).  An entry whose brightest
channel reads ``rate`` counts per ms gets

    exposure = scale * rate ** -ALLOCATION_POWER,

kept within :data:`ALLOCATION_SPREAD` times the exposure the budget
affords an entry on average, either way, and capped where the brightest
channel would reach ``target`` of the sensor's full well and at
``max_exposure_ms``; ``scale`` is set, entry by entry, so that what the
entries left will take at it spends what remains of the budget, as
:class:`DemandForecast` predicts it from their cells and the readings so
far (a tour visits the table region by region: the entries seen so far
alone predict the rest badly).  Dim entries so get longer exposures than
bright ones, but not so long that all reach the same counts (power 1,
equal relative noise): on 7 tuning materials at the default budget
(the sensor model's readings, reachable cells, 5 %), power 0.75 gave the
best mean render PSNR, 0.4-1.7 dB above one exposure for every entry, and
lost less than power 1 where the material has bright peaks.  A cell that
reads nothing (a near-mirror's exact zeros) is weighed as the darkest and
gets the longest exposure: on chrome-steel 18 % of the cells take 78 % of
the exposure time.  Weighing each entry by its rate plus 1 % of the median
rate instead (the log mapping's ``eps``) gained 1.0 dB there but lost 0.07
dB mean on the 16 materials of the error estimate's calibration and 0.07
on black-obsidian (the only other MERL material with zeros), so it is not
done; giving the floor only to readings at noise level (under 20 counts
above dark) gained 0.3 dB on chrome-steel: its gain is from the dim cells
that do read something.  Besides:

- a short pre-exposure (:data:`PRE_EXPOSURE_MS`) where nothing is known yet:
  the first entry of a session, after a lamp reference, after a jump of the
  arms (more than :data:`JUMP_DEG` on an axis) or after a reading that stayed
  saturated;
- a re-measure at a longer exposure when a reading comes back so dark that
  the allocation wants at least :data:`REMEASURE_FACTOR` times the exposure
  taken (the neighbour predicted it badly);
- the run's re-measure at a quarter of the exposure while saturated.

The budget is enforced as a running total: an exposure is taken only if
what remains of the session's budget still pays a shortest reading
(:data:`MIN_EXPOSURE_MS` + readout) for every entry left, so a plan's auto
estimate (moves + entries x ``budget_ms``) is a true bound on its rig time
besides homing, calibration and link retries.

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
from .exposure_forecast import DemandForecast

__all__ = ["ALLOCATION_POWER", "ALLOCATION_SPREAD", "AUTO", "BUDGET_RATIO", "DEFAULT_MAX_EXPOSURE_MS",
           "DEFAULT_TARGET", "JUMP_DEG", "MAX_AUTO_EXPOSURE_MS", "MIN_EXPOSURE_MS", "PRE_EXPOSURE_MS",
           "REMEASURE_FACTOR", "DemandForecast", "ExposureError", "ExposurePolicy", "ExposureSpec", "auto_budget_ms",
           "check_budget_ratio", "check_target", "expose_entry", "exposure_options", "parse_exposure"]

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
#: An entry's exposure goes as its brightness to minus this power (see the module's docstring).
ALLOCATION_POWER = 0.75
#: ... within this factor of the exposure the budget affords an entry on average, either way.  Without it a
#: material of extreme range starves most of its cells for its darkest ones: black-obsidian (not scored by
#: any target) fell from 32.4 dB at one exposure for all to 7.7 dB; within 4x it keeps 32.4, and the
#: tuning materials keep their gain (brass and silver-metallic-paint lose 0.3-0.5 dB of it).
ALLOCATION_SPREAD = 4.0
#: A reading is taken again, longer, when the allocation wants at least this many times its exposure.
REMEASURE_FACTOR = 3.0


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

    def reference_target(self):
        """The keywords of :meth:`Calibration.take <gonio.devices.calibration.Calibration.take>` for this
        policy's lamp references: auto, whose readings are rescaled anyway, reads them to ``target`` of full
        well (at most ``max_exposure_ms``); fixed, at the readings' own exposure (``{}``)."""
        if not self.is_auto:
            return {}
        return {"target": self.target, "max_exposure_ms": self.max_exposure_ms}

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
    budget is ``entries`` x ``spec.budget_ms``); ``cells``, their flat grid
    cells, lets the allocation forecast what the entries left will take
    (:class:`DemandForecast`; without them, as much as those seen so far),
    and :meth:`begin_entry` is then told each entry's cell.  Counters: ``pre``,
    ``remeasured_dark``, ``remeasured_saturated``, ``exposures`` (every
    exposure taken) and ``spent_ms`` (exposure + readout of them all).
    """

    def __init__(self, spec, entries, cells=None):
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
        # The allocation: the kept entries' exposures over the scale they were chosen at, summed
        # (what they would take at scale 1, caps included), and how many.
        self._demand = 0.0
        self._demanded = 0
        self._entry_demand = None
        self.cell = None
        self.forecast = DemandForecast(cells, ALLOCATION_POWER) if cells is not None and self.auto else None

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

    # -- the allocation ---------------------------------------------------

    def _affordable(self):
        """Exposure ms per entry left that the rest of the budget pays (a readout each, pre-exposures as so far)."""
        left = max(self.left, 1)
        pre_share = self.pre / self.started if self.started else 0.0
        per_entry = (self.total_ms - self.spent_ms) / left - self.readout
        return max(per_entry - pre_share * (PRE_EXPOSURE_MS + self.readout), MIN_EXPOSURE_MS)

    def _ceiling(self, rate):
        """The longest useful exposure at ``rate``: the brightest channel at ``target`` of full well."""
        highest = self.spec.max_exposure_ms
        return min(self.spec.target * self.well / rate, highest) if rate > 0 else highest

    def _wanted(self, rate):
        """The allocation's exposure at ``rate`` counts/ms (see the module's docstring), within the caps."""
        ceiling = self._ceiling(rate)
        weight = rate ** -ALLOCATION_POWER if rate > 0 else math.inf
        affordable = self._affordable()
        demand_left = self.forecast.demand_left() if self.forecast is not None else None
        if demand_left is None and self._demanded:
            demand_left = max(self.left, 1) * self._demand / self._demanded
        if demand_left:
            scale = affordable * max(self.left, 1) / demand_left
        else:  # the first entry: its weight alone sets the scale
            scale = affordable / weight if weight < math.inf else 1.0
        wanted = min(max(affordable / ALLOCATION_SPREAD, min(scale * weight, affordable * ALLOCATION_SPREAD)), ceiling)
        self._entry_demand = wanted / scale
        return max(MIN_EXPOSURE_MS, wanted)

    def _predict(self, reading):
        """The peak rate (counts / ms at gain 1) of an unsaturated reading; sets the full well it is scaled to."""
        gain = reading.gain or 1
        self.well = (reading.full_well - reading.dark) / gain
        return max(max(reading.counts) - reading.dark, 0.0) / reading.exposure_ms / gain

    # -- one entry --------------------------------------------------------

    def begin_entry(self, pose_deg, cell=None):
        """The arms are at ``pose_deg`` (four angles) for the next entry, of ``cell``: a jump forgets the prediction."""
        self.cell = None if cell is None else int(cell)
        last, self.pose = self.pose, pose_deg
        if last is not None and self.rate is not None:
            if max(abs(a - b) for a, b in zip(pose_deg, last)) > JUMP_DEG:
                self.rate = None

    def first(self):
        """The first exposure of the entry (a pre-exposure when nothing predicts it)."""
        if not self.auto:
            return self._spend(self.spec.exposure_ms)
        self.started += 1
        self._entry_demand = None
        room = self._room()
        if self.rate is None and room - PRE_EXPOSURE_MS >= self.shortest:  # pre-exposure + a reading
            self._stage = "pre"
            self.pre += 1
            return self._spend(PRE_EXPOSURE_MS)
        self._stage = "main"
        if self.rate is None:
            exposure = min(self.spec.exposure_ms, self._affordable())
        else:
            exposure = self._wanted(self.rate)
        return self._spend(max(MIN_EXPOSURE_MS, _ms(min(exposure, room))))

    def next(self, reading, retries_left=True):
        """The exposure to take the entry again at after ``reading``, or None to keep ``reading``.

        Saturated: a quarter of its exposure (fixed: always; auto: when the
        budget pays it), while ``retries_left``.  Auto, too dark (the
        allocation wants :data:`REMEASURE_FACTOR` times its exposure or
        more): once, longer.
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
        longer = self._wanted(self._predict(reading))
        if self._stage == "pre":
            if longer <= 2.0 * reading.exposure_ms:
                return None  # the pre-exposure is already a good reading
            room = self._room()
            if room < MIN_EXPOSURE_MS:
                return None  # the budget pays no second reading: keep the pre-exposure
            self._stage = "main"
            return self._spend(max(MIN_EXPOSURE_MS, _ms(min(longer, room))))
        longer = min(longer, self._room())
        if longer < REMEASURE_FACTOR * reading.exposure_ms:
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
        if self._entry_demand is None:  # kept without an allocated exposure (a pre-exposure, a shortened one)
            self._wanted(self.rate)
        self._demand += self._entry_demand
        self._demanded += 1
        if self.forecast is not None and self.cell is not None:
            self.forecast.kept(self.cell, self._entry_demand)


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
