"""The plan file: its format, its fields, and the checks of a plan file a user hands in.

A plan file is JSON, ``format`` ``"gonio-plan"``, ``version`` 1, written by
:meth:`gonio.acquisition.plan.Plan.save` and read by
:meth:`~gonio.acquisition.plan.Plan.load`, which checks it field by field
with :func:`plan_fields`::

    {
      "format": "gonio-plan",            # always this string
      "version": 1,                      # this gonio reads version 1 only
      "created": "2025-01-01T12:00:00+00:00",   # ISO 8601, informational
      "rate": 0.05, "seed": 0, "block": [10, 10, 10],   # how the cells were drawn
      "rig": {...},                      # RigModel.as_dict(): the rig the poses are for
      "exposure_ms": 10.0,               # exposure of every reading (> 0)
      "readout_ms": 50.0,                # overhead per reading besides the exposure (>= 0)
      "home_pose_deg": [0, 0, 0, 30],    # where the estimate starts
      "ordering": "nearest-neighbour",   # how the entries were ordered (informational)
      "counts": {"valid": ..., "sampled": ..., "planned": ..., "unreachable": ...},
      "estimated_seconds": ...,          # moves + readings of the plan as made
      "full_grid_seconds": ...,          # the same for every reachable valid cell, serpentine order
      "travel_saved": {"random_order_seconds": ..., "planned_seconds": ...,
                       "seconds": ..., "fraction": ...},   # moves only
      "note": "...",                     # optional, free text
      "exposure": "auto",                # optional: each exposure chosen by the run (gonio.acquisition.exposure);
                                         # without it every reading is at exposure_ms, and with it
                                         # exposure_ms is the lamp reference's exposure
      "exposure_budget_ms": 123.4,       # auto: exposure + readout ms per entry the run may spend
                                         # (readout_ms + 0.05 .. 70000; default 1.15 x (exposure_ms + readout_ms))
      "max_exposure_ms": 1000.0,         # auto, optional: longest exposure (> 0, at most 10000)
      "exposure_target": 0.5,            # auto, optional: share of full well aimed at (0.01 .. 0.95)
      "strategy": "optimal",             # optional: the cells are an optimal design for a learned prior
                                         # (gonio.reconstruction.optimal); without it a random draw per block
      "prior": {"name": "prior.npz", "trained_on": 94, "components": 20, "mapping": "log",
                "criterion": "iopt"},
                                         # with "strategy": the prior's file name, its number of training
                                         # materials, the design's components, the prior's mapping, and
                                         # the design criterion (optional, "iopt" if absent: older plans)
      "entries": [
        {"entry": 0, "cell": 123456, "pose_deg": [LA, LE, SA, SE]},
        ...
      ]
    }

Entries are measured in the order of the list.  ``cell`` is a flat index (C
order over ``(90, 90, 180)``); ``pose_deg`` the four arm angles in degrees
(light azimuth, light elevation, sensor azimuth, sensor elevation), which
must be a pose the plan's rig accepts (:meth:`RigModel.check_pose`) and
measure that cell (:meth:`RigModel.cell_of_pose`).  ``entry`` is the
entry's **identity**, not its position: the sample store keys readings by
``(run, entry)`` and a resumed run skips the entries already measured, so
entry numbers must be unique integers >= 0 but need not be contiguous or
ascending.  :func:`gonio.acquisition.planner.make_plan` numbers them
``0..n-1`` in measurement order.  A person may edit a plan -- delete
entries, reorder them, add entries with new numbers (a cell may appear
up to :data:`MAX_REPEATS` times, to re-measure it) -- and it still loads; never renumber the entries
of a plan a run has started, or the run's readings no longer match.
``counts``, ``estimated_seconds`` and ``travel_saved`` describe the plan as
``make_plan`` made it; :meth:`~gonio.acquisition.plan.Plan.estimate`
recomputes the duration of the entries as they are.

Errors in a plan file raise :class:`PlanError` naming the file, the field
(``entries[12].pose_deg``) and what is accepted.

Examples
--------
>>> try:
...     parse_json('{"format": "gonio-plan", "version": 2}', source="new.json")
... except PlanError as error:
...     print(error)
plan new.json: field 'version': version 2 (written by a newer gonio) is not supported; this gonio reads version 1
"""

from __future__ import annotations

import json
import math

import numpy as np

from ..devices.rig_file import RigConfigError
from ..devices.rig_model import RigModel
from ..errors import GonioError
from ..reconstruction.grid import GRID_SHAPE, N_CELLS
from .exposure import AUTO, BUDGET_RATIO, MAX_AUTO_EXPOSURE_MS, MIN_EXPOSURE_MS, TARGET_RANGE

__all__ = ["COUNT_KEYS", "FORMAT", "MAX_EXPOSURE_MS", "MAX_REPEATS", "PlanError", "TRAVEL_KEYS", "VERSION",
           "parse_json", "plan_fields"]

FORMAT = "gonio-plan"
VERSION = 1

_TOP_KEYS = ("format", "version", "created", "rate", "seed", "block", "rig", "exposure_ms", "readout_ms",
             "home_pose_deg", "ordering", "counts", "estimated_seconds", "full_grid_seconds",
             "travel_saved", "note", "exposure", "max_exposure_ms", "exposure_target", "exposure_budget_ms",
             "strategy", "prior", "entries")
_OPTIONAL_KEYS = ("note", "exposure", "max_exposure_ms", "exposure_target", "exposure_budget_ms", "strategy",
                  "prior")
#: The fields of a plan's ``prior`` (only with ``"strategy": "optimal"``).
PRIOR_KEYS = ("name", "trained_on", "components", "mapping", "criterion")
#: Fields of ``prior`` a plan may leave out, with the value they then take (plans made before the field).
PRIOR_DEFAULTS = {"criterion": "iopt"}
#: The fields of the automatic exposure policy (only with ``"exposure": "auto"``).
_AUTO_KEYS = ("max_exposure_ms", "exposure_target", "exposure_budget_ms")
COUNT_KEYS = ("valid", "sampled", "planned", "unreachable")
TRAVEL_KEYS = ("random_order_seconds", "planned_seconds", "seconds", "fraction")
_ENTRY_KEYS = ("entry", "cell", "pose_deg")
_MAX_ENTRY = 2 ** 63 - 1  # SQLite INTEGER
#: The longest exposure (and readout) of a reading, in ms: a minute.
MAX_EXPOSURE_MS = 60_000.0
#: How often one cell may appear in a plan: re-measuring a cell a few times is a choice, a
#: cell listed hundreds of times is an edit gone wrong (and hours of rig time on one value).
MAX_REPEATS = 16
#: The largest magnitude of a number in a plan (beyond it a float is not exact to the second).
_MAX_NUMBER = 1e15


class PlanError(GonioError, ValueError):
    """A plan file (or dict) that is not a valid plan.

    The message names the source (the file), the field (``entries[12].pose_deg``)
    and what is accepted; ``source`` and ``field`` hold the first two.
    """

    def __init__(self, source, field_name, message):
        self.source = str(source)
        self.field = field_name
        where = f"field '{field_name}'" if field_name else "file"
        super().__init__(f"plan {self.source}: {where}: {message}")


def parse_json(text, source="<plan>"):
    """The fields of a plan from the file's text (keyword arguments of :class:`~gonio.acquisition.plan.Plan`).

    :class:`PlanError` if the text is not JSON (``NaN`` and ``Infinity`` are
    not, nor an object with a field twice) or not a valid plan (:func:`plan_fields`).
    """
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")

    def unique(pairs):
        data = dict(pairs)
        if len(data) != len(pairs):
            seen = set()
            twice = next(k for k, _ in pairs if k in seen or seen.add(k))
            raise ValueError(f"field {twice!r} appears twice in one object")
        return data
    try:
        data = json.loads(text, parse_constant=refuse, object_pairs_hook=unique)
    except json.JSONDecodeError as error:
        raise PlanError(source, None, f"not valid JSON (line {error.lineno} column {error.colno}: "
                                      f"{error.msg}); a truncated or hand-broken file?") from None
    except RecursionError:
        raise PlanError(source, None, "nested too deeply to be a plan (a plan's fields are at most four "
                                      "levels deep)") from None
    except ValueError as error:
        raise PlanError(source, None, f"not valid JSON ({error})") from None
    return plan_fields(data, source=source)


def plan_fields(data, source="<dict>"):
    """The fields of a plan from the file's structure (keyword arguments of :class:`~gonio.acquisition.plan.Plan`).

    Every field is checked.  Raises :class:`PlanError` for: not an object;
    a missing or unknown field; ``format`` not ``"gonio-plan"``; a
    ``version`` other than 1; a field of the wrong type or out of range
    (``rate`` in (0, 1], ``seed`` an integer >= 0, ``block`` three integers
    >= 1, times and counts >= 0, ``exposure_ms`` > 0); a ``rig`` that is not
    a valid rig (:meth:`RigModel.from_dict`); counts that do not add up
    (``planned + unreachable == sampled <= valid``); an entry that is not
    ``{"entry", "cell", "pose_deg"}`` with an integer ``entry`` >= 0 unique
    in the plan, an integer ``cell`` in ``0..1457999`` and four
    angles in -360..360; a pose the rig refuses or that measures another
    cell; no entries at all, or a cell more than :data:`MAX_REPEATS` times.
    Every number is bounded before it is used (``exposure_ms`` and
    ``readout_ms`` at most :data:`MAX_EXPOSURE_MS`, ``block`` at most the
    grid's size, integers of hundreds of digits refused by their length),
    and a file nested deeper than JSON's parser goes is refused, not a crash.
    """
    v = _Validator(source)
    if not isinstance(data, dict):
        raise PlanError(source, None, f"expected a JSON object with fields {', '.join(_TOP_KEYS)}, "
                                      f"got {type(data).__name__}")
    # Format and version first: a newer plan's new fields are reported as a newer version.
    if "format" not in data or data["format"] != FORMAT:
        raise PlanError(source, "format", f"expected {FORMAT!r}, got {data.get('format', 'nothing')!r}; "
                                          "not a gonio plan")
    if "version" not in data:
        raise PlanError(source, "version", f"missing; expected the integer {VERSION}")
    version = v.integer(data["version"], "version", f"the integer {VERSION}", minimum=0, maximum=2 ** 31)
    if version != VERSION:
        newer = " (written by a newer gonio)" if version > VERSION else ""
        raise PlanError(source, "version", f"version {version}{newer} is not supported; this gonio reads "
                                           f"version {VERSION}")
    for key in data:
        if key not in _TOP_KEYS:
            raise PlanError(source, key, f"unknown field; accepted: {', '.join(_TOP_KEYS)}")
    for key in _TOP_KEYS:
        if key not in data and key not in _OPTIONAL_KEYS:
            raise PlanError(source, key, "missing")
    created = v.string(data["created"], "created", "an ISO 8601 date and time as text")
    rate = v.number(data["rate"], "rate", "a fraction in (0, 1]")
    if not 0 < rate <= 1:
        raise PlanError(source, "rate", f"expected a fraction in (0, 1], got {rate!r}")
    seed = v.integer(data["seed"], "seed", f"an integer in 0..{_MAX_ENTRY}", minimum=0, maximum=_MAX_ENTRY)
    block = data["block"]
    if not isinstance(block, list) or len(block) != 3:
        raise PlanError(source, "block", f"expected a list of three integers >= 1, got {block!r}")
    block = tuple(v.integer(b, f"block[{i}]", f"an integer in 1..{n} (the grid's size on that axis)",
                            minimum=1, maximum=n) for i, (b, n) in enumerate(zip(block, GRID_SHAPE)))
    if not isinstance(data["rig"], dict):
        raise PlanError(source, "rig", f"expected a rig table (RigModel.as_dict()), got "
                                       f"{type(data['rig']).__name__}")
    try:
        rig = RigModel.from_dict(data["rig"], source=f"{source} rig")
    except RigConfigError as error:
        key = f"rig.{error.key}" if error.key else "rig"
        where = f"key '{error.key}'" if error.key else "file"
        message = str(error).removeprefix(f"rig geometry {error.source}: {where}: ")
        raise PlanError(source, key, message) from None
    accepted = f"a number of milliseconds > 0 and at most {MAX_EXPOSURE_MS:g}"
    exposure = v.number(data["exposure_ms"], "exposure_ms", accepted, maximum=MAX_EXPOSURE_MS)
    if exposure <= 0:
        raise PlanError(source, "exposure_ms", f"expected {accepted}, got {exposure!r}")
    readout = v.number(data["readout_ms"], "readout_ms", f"a number of milliseconds in 0..{MAX_EXPOSURE_MS:g}",
                       minimum=0, maximum=MAX_EXPOSURE_MS)
    home = data["home_pose_deg"]
    if not isinstance(home, list) or len(home) != 4:
        raise PlanError(source, "home_pose_deg", f"expected four angles in degrees [LA, LE, SA, SE], got {home!r}")
    home = tuple(v.number(a, f"home_pose_deg[{i}]", "a number of degrees in -360..360", minimum=-360, maximum=360)
                 for i, a in enumerate(home))
    ordering = v.string(data["ordering"], "ordering", "text naming the ordering")
    note = data.get("note")
    if note is not None:
        note = v.string(note, "note", "text")
    auto = _auto_fields(v, data, exposure, readout)
    auto.update(_strategy_fields(v, data))
    counts = v.table(data["counts"], "counts", COUNT_KEYS)
    counts = {k: v.integer(counts[k], f"counts.{k}", f"an integer in 0..{N_CELLS}", minimum=0, maximum=N_CELLS)
              for k in COUNT_KEYS}
    if counts["planned"] + counts["unreachable"] != counts["sampled"] or counts["sampled"] > counts["valid"]:
        raise PlanError(source, "counts", f"expected planned + unreachable == sampled <= valid, got {counts}")
    estimated = v.number(data["estimated_seconds"], "estimated_seconds", "a number of seconds >= 0", minimum=0)
    full = v.number(data["full_grid_seconds"], "full_grid_seconds", "a number of seconds >= 0", minimum=0)
    travel = v.table(data["travel_saved"], "travel_saved", TRAVEL_KEYS)
    travel = {k: v.number(travel[k], f"travel_saved.{k}", "a number") for k in TRAVEL_KEYS}
    entry_ids, cells, poses = v.entries(data["entries"])
    problem = _pose_problems(rig, cells, poses)
    if problem is not None:
        i, message = problem
        raise PlanError(source, f"entries[{i}].pose_deg", f"{[float(a) for a in poses[i]]} {message}")
    return dict(rate=rate, seed=seed, block=block, rig=data["rig"], exposure_ms=exposure, readout_ms=readout,
                counts=counts, estimated_seconds=estimated, full_grid_seconds=full, travel_saved=travel,
                entry_ids=entry_ids, cells=cells, poses_deg=poses, created=created, ordering=ordering,
                home_pose_deg=home, note=note, source=str(source), **auto)


def _auto_fields(v, data, exposure_ms, readout_ms):
    """The exposure policy's fields of a plan (none for a fixed exposure), checked."""
    mode = data.get("exposure")
    if mode is None:
        for key in _AUTO_KEYS:
            if key in data:
                raise PlanError(v.source, key, "only with \"exposure\": \"auto\"; accepted: add that field, "
                                               "or remove this one for a fixed exposure at exposure_ms")
        return {}
    if mode != AUTO:
        raise PlanError(v.source, "exposure", f"expected \"auto\" (without the field every reading is at "
                                              f"exposure_ms), got {type(mode).__name__} {mode!r:.40}")
    lowest, highest = readout_ms + MIN_EXPOSURE_MS, MAX_AUTO_EXPOSURE_MS * 7
    budget = data.get("exposure_budget_ms")
    if budget is None:
        budget = BUDGET_RATIO * (exposure_ms + readout_ms)
    accepted = f"a number of ms of exposure + readout per entry from {lowest:g} to {highest:g}"
    budget = v.number(budget, "exposure_budget_ms", accepted, minimum=lowest, maximum=highest)
    fields = {"exposure": AUTO, "exposure_budget_ms": budget, "max_exposure_ms": None, "exposure_target": None}
    if data.get("max_exposure_ms") is not None:
        fields["max_exposure_ms"] = v.number(data["max_exposure_ms"], "max_exposure_ms",
                                             f"a number of ms > 0 and at most {MAX_AUTO_EXPOSURE_MS:g}",
                                             minimum=1e-9, maximum=MAX_AUTO_EXPOSURE_MS)
    if data.get("exposure_target") is not None:
        low, high = TARGET_RANGE
        fields["exposure_target"] = v.number(data["exposure_target"], "exposure_target",
                                             f"a share of full well from {low:g} to {high:g}",
                                             minimum=low, maximum=high)
    return fields


def _strategy_fields(v, data):
    """``strategy`` and ``prior`` of a plan (none for a random draw), checked."""
    strategy = data.get("strategy")
    if strategy is None:
        if "prior" in data:
            raise PlanError(v.source, "prior", "only with \"strategy\": \"optimal\"; accepted: add that field, "
                                               "or remove this one for a random draw")
        return {}
    if strategy != "optimal":
        raise PlanError(v.source, "strategy", f"expected \"optimal\" (without the field the cells are a random "
                                              f"draw), got {type(strategy).__name__} {strategy!r:.40}")
    if "prior" not in data:
        raise PlanError(v.source, "prior", "missing; an optimal plan names the prior it was made for")
    from ..reconstruction.optimal import CRITERIA

    prior = data["prior"]
    if isinstance(prior, dict):
        prior = {**PRIOR_DEFAULTS, **prior}
    prior = v.table(prior, "prior", PRIOR_KEYS)
    if prior["criterion"] not in CRITERIA:
        raise PlanError(v.source, "prior.criterion", f"expected one of {', '.join(CRITERIA)}, got "
                                                     f"{type(prior['criterion']).__name__} {prior['criterion']!r:.40}")
    return {"strategy": strategy, "prior": {
        "name": v.string(prior["name"], "prior.name", "the prior's file name as text"),
        "trained_on": v.integer(prior["trained_on"], "prior.trained_on", "an integer >= 0 (training materials)",
                                minimum=0, maximum=10 ** 9),
        "components": v.integer(prior["components"], "prior.components", "an integer >= 1 (the design's "
                                "components)", minimum=1, maximum=10 ** 9),
        "mapping": v.string(prior["mapping"], "prior.mapping", "the prior's mapping as text"),
        "criterion": prior["criterion"]}}


class _Validator:
    """Type checks of plan fields, each raising :class:`PlanError` naming the field."""

    def __init__(self, source):
        self.source = source

    def fail(self, name, accepted, value):
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10 ** 30:
            raise PlanError(self.source, name, f"expected {accepted}, got an integer of {len(str(abs(value)))} digits")
        shown = repr(value)
        if len(shown) > 60:
            shown = shown[:57] + "..."
        raise PlanError(self.source, name, f"expected {accepted}, got {type(value).__name__} {shown}")

    def integer(self, value, name, accepted, minimum=None, maximum=None):
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(name, accepted, value)
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            self.fail(name, accepted, value)
        return value

    def number(self, value, name, accepted, minimum=None, maximum=_MAX_NUMBER):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(name, accepted, value)
        if isinstance(value, int) and abs(value) > _MAX_NUMBER:  # 10**400 would not even be a float
            raise PlanError(self.source, name, f"expected {accepted}, got an integer of {len(str(abs(value)))} digits")
        value = float(value)
        if (not math.isfinite(value) or (minimum is not None and value < minimum)
                or (maximum is not None and value > maximum) or abs(value) > _MAX_NUMBER):
            self.fail(name, accepted, value)
        return value

    def string(self, value, name, accepted):
        if not isinstance(value, str):
            self.fail(name, accepted, value)
        return value

    def table(self, value, name, keys):
        if not isinstance(value, dict):
            self.fail(name, f"an object with fields {', '.join(keys)}", value)
        for key in keys:
            if key not in value:
                raise PlanError(self.source, f"{name}.{key}", "missing")
        for key in value:
            if key not in keys:
                raise PlanError(self.source, f"{name}.{key}", f"unknown field; accepted: {', '.join(keys)}")
        return value

    def entries(self, value):
        if not isinstance(value, list):
            self.fail("entries", "a list of {\"entry\", \"cell\", \"pose_deg\"} objects", value)
        n = len(value)
        if n == 0:
            raise PlanError(self.source, "entries", "the plan has no entries, so nothing to measure; accepted: "
                                                    "a list of at least one entry (make one with gonio plan)")
        entry_ids = np.empty(n, dtype=np.int64)
        cells = np.empty(n, dtype=np.int64)
        poses = np.empty((n, 4), dtype=float)
        seen, repeats = {}, {}
        for i, item in enumerate(value):
            where = f"entries[{i}]"
            if not isinstance(item, dict) or item.keys() != set(_ENTRY_KEYS):
                if isinstance(item, dict):
                    for key in _ENTRY_KEYS:
                        if key not in item:
                            raise PlanError(self.source, f"{where}.{key}", "missing")
                    extra = next(k for k in item if k not in _ENTRY_KEYS)
                    raise PlanError(self.source, f"{where}.{extra}",
                                    f"unknown field; accepted: {', '.join(_ENTRY_KEYS)}")
                self.fail(where, "an object {\"entry\": N, \"cell\": C, \"pose_deg\": [LA, LE, SA, SE]}", item)
            number = self.integer(item["entry"], f"{where}.entry", "an integer >= 0 (the entry's identity)",
                                  minimum=0, maximum=_MAX_ENTRY)
            if number in seen:
                raise PlanError(self.source, f"{where}.entry",
                                f"entry number {number} is also entries[{seen[number]}]; accepted: a number "
                                f"unique in the plan (not necessarily contiguous)")
            seen[number] = i
            entry_ids[i] = number
            cells[i] = self.integer(item["cell"], f"{where}.cell", f"an integer cell index in 0..{N_CELLS - 1}",
                                    minimum=0, maximum=N_CELLS - 1)
            repeats[cells[i]] = repeats.get(cells[i], 0) + 1
            if repeats[cells[i]] > MAX_REPEATS:
                raise PlanError(self.source, f"{where}.cell",
                                f"cell {cells[i]} appears more than {MAX_REPEATS} times in the plan; accepted: a "
                                f"cell at most {MAX_REPEATS} times (re-measuring it), not a run spent on one value")
            pose = item["pose_deg"]
            if not isinstance(pose, list) or len(pose) != 4:
                self.fail(f"{where}.pose_deg", "a list of four angles in degrees [LA, LE, SA, SE]", pose)
            for a, angle in enumerate(pose):
                poses[i, a] = self.number(angle, f"{where}.pose_deg[{a}]", "a number of degrees in -360..360",
                                          minimum=-360, maximum=360)
        return entry_ids, cells, poses


def _pose_problems(rig, cells, poses_deg):
    """Index and message of the first entry whose pose the rig refuses or that measures another cell."""
    if len(cells) == 0:
        return None
    rad = np.radians(poses_deg)
    reasons = rig.check_poses(rad)
    refused = np.flatnonzero(reasons != None)  # noqa: E711 - object array of None / reason codes
    if refused.size:
        i = int(refused[0])
        why = {"RANGE": "an axis outside its travel limits",
               "BLOCKED": "light and sensor closer than the rig's min_arm_angle"}.get(reasons[i], reasons[i])
        return i, f"the plan's rig refuses this pose ({reasons[i]}: {why}); accepted: a pose within the rig's limits"
    measured = rig.cells_of_poses(rad)
    wrong = np.flatnonzero(measured != cells)
    if wrong.size:
        i = int(wrong[0])
        return i, (f"measures cell {int(measured[i])}, not the entry's cell {int(cells[i])}; accepted: the "
                   f"arm angles of that cell (RigModel.pose_for_cell), or change the cell")
    return None
