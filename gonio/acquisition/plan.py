"""The measurement plan: the entries a run measures (identity, cell, arm angles) in order, and its file.

A :class:`Plan` holds parallel arrays in measurement order -- ``entry_ids``
(each entry's identity, the key of its readings in the sample store),
``cells`` (flat indices over ``(90, 90, 180)``) and ``poses_deg`` (the four
arm angles in degrees) -- with how they were made (rate, seed, block, the
rig, the time per reading, counts and estimates).  Make one with
:func:`gonio.acquisition.planner.make_plan`.  :meth:`Plan.save` writes the
plan file and :meth:`Plan.load` reads one back, every field checked; the
format, the rules for editing a plan by hand and the checks are in
:mod:`gonio.acquisition.plan_file`, whose
:class:`~gonio.acquisition.plan_file.PlanError` names the field that is
wrong.  :meth:`Plan.estimate` is the duration of the entries as they are
now, e.g. after a person edited the file.

Examples
--------
>>> from gonio.acquisition.planner import make_plan
>>> plan = make_plan(0.01, seed=3)
>>> plan.save("plan.json")                                  # doctest: +SKIP
>>> again = Plan.from_json(plan.to_json())
>>> np.array_equal(again.cells, plan.cells), again.estimate()["entries"] == len(plan)
(True, True)
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..devices.rig_model import RigModel
from ..files import read_text, write_atomic
from .estimate import home_radians, move_seconds, seconds_per_reading
from .exposure import AUTO
from .plan_file import COUNT_KEYS, FORMAT, TRAVEL_KEYS, VERSION, PlanError, parse_json, plan_fields

__all__ = ["Plan"]


@dataclass(eq=False)
class Plan:
    """A measurement plan: entries (identity, cell, pose) in measurement order, with how they were made.

    ``entry_ids``, ``cells`` (int64 ``(n,)``) and ``poses_deg`` (float
    ``(n, 4)``, degrees) are parallel arrays in measurement order; the other
    fields are those of the plan file (:mod:`gonio.acquisition.plan_file`).
    Make one with :func:`gonio.acquisition.planner.make_plan`, read one with
    :meth:`load` or :meth:`from_dict`.
    """

    rate: float
    seed: int
    block: tuple
    rig: dict
    exposure_ms: float
    readout_ms: float
    counts: dict
    estimated_seconds: float
    full_grid_seconds: float
    travel_saved: dict
    entry_ids: np.ndarray
    cells: np.ndarray
    poses_deg: np.ndarray
    created: str = ""
    ordering: str = "nearest-neighbour"
    home_pose_deg: tuple = field(default_factory=lambda: RigModel.default().home_pose_deg)
    note: str | None = None
    source: str = field(default="<plan>", repr=False)
    #: ``"auto"`` for the automatic exposure policy (:mod:`gonio.acquisition.exposure`); None: fixed at
    #: ``exposure_ms``.  Auto: ``exposure_ms`` is the lamp reference's exposure, ``exposure_budget_ms`` the
    #: exposure + readout time per entry the run may spend, ``max_exposure_ms`` and ``exposure_target``
    #: (None: the policy's defaults) bound and aim the exposures.
    exposure: str | None = None
    max_exposure_ms: float | None = None
    exposure_target: float | None = None
    exposure_budget_ms: float | None = None
    #: ``"optimal"`` for an optimal design (:func:`gonio.reconstruction.optimal.optimal_cells`); None: the
    #: random draw per block.  ``prior`` then names the learned prior it was made for: ``{"name", "trained_on",
    #: "components", "mapping"}`` (its file name, its number of training materials, the components of the
    #: design, the prior's mapping).
    strategy: str | None = None
    prior: dict | None = None

    def __len__(self):
        return int(self.cells.size)

    # -- views --------------------------------------------------------------

    @property
    def entries(self):
        """The entries as the file lists them: ``[{"entry", "cell", "pose_deg"}, ...]``."""
        return [{"entry": int(e), "cell": int(c), "pose_deg": [float(a) for a in p]}
                for e, c, p in zip(self.entry_ids, self.cells, self.poses_deg)]

    def entry_cells(self):
        """``{entry number: cell}`` of every entry."""
        return dict(zip(self.entry_ids.tolist(), self.cells.tolist()))

    def poses(self):
        """Arm angles of the entries in radians, ``(n, 4)`` (what ``Pose(*row)`` takes)."""
        return np.radians(self.poses_deg)

    def rig_model(self) -> RigModel:
        """The plan's rig as a :class:`RigModel` (validated), its home pose the plan's ``home_pose_deg``.

        The plan's home pose is taken as the file gives it (not checked against the rig's limits, as it
        never was), so every plan that loads keeps its rig.
        """
        rig = RigModel.from_dict(self.rig, source=f"{self.source} rig")
        return replace(rig, home_pose_deg=tuple(float(a) for a in self.home_pose_deg))

    @property
    def auto_exposure(self):
        """True when the run chooses each exposure (``exposure`` ``"auto"``)."""
        return self.exposure == AUTO

    def reading_seconds(self):
        """Seconds per reading besides the move: ``(exposure_ms + readout_ms) / 1000``.

        With auto exposure: the budget per entry (``exposure_budget_ms / 1000``), the most the policy spends.
        """
        if self.auto_exposure:
            return self.exposure_budget_ms / 1000.0
        return seconds_per_reading(self.exposure_ms, self.readout_ms)

    def estimate(self, skip=()):
        """Duration of the entries as they are now (e.g. after an edit), skipping entry numbers ``skip``.

        Returns ``{"entries", "move_seconds", "reading_seconds", "total_seconds"}``:
        moves from the home pose through the remaining entries in order plus
        the overhead per reading (with auto exposure the budget per entry, a
        bound: the run never spends more).  A resumed run passes the entries already
        measured (its remaining time is then counted from the home pose).
        """
        keep = ~np.isin(self.entry_ids, np.fromiter(skip, dtype=np.int64)) if skip else slice(None)
        poses = self.poses()[keep]
        moves = move_seconds(self.rig_model(), poses, home_radians(self.home_pose_deg))
        readings = len(poses) * self.reading_seconds()
        return {"entries": len(poses), "move_seconds": moves, "reading_seconds": readings,
                "total_seconds": moves + readings}

    def summary(self):
        """Everything but the entries (what ``gonio plan --json`` prints)."""
        data = self.to_dict()
        data.pop("entries")
        data["entries"] = len(self)
        return data

    # -- serialisation ------------------------------------------------------

    def to_dict(self):
        """The plan file's structure (:mod:`gonio.acquisition.plan_file`), JSON-ready."""
        data = {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "rate": float(self.rate),
            "seed": int(self.seed),
            "block": [int(b) for b in self.block],
            "rig": self.rig,
            "exposure_ms": float(self.exposure_ms),
            "readout_ms": float(self.readout_ms),
            "home_pose_deg": [float(a) for a in self.home_pose_deg],
            "ordering": self.ordering,
            "counts": {k: int(self.counts[k]) for k in COUNT_KEYS},
            "estimated_seconds": float(self.estimated_seconds),
            "full_grid_seconds": float(self.full_grid_seconds),
            "travel_saved": {k: float(self.travel_saved[k]) for k in TRAVEL_KEYS},
        }
        if self.note is not None:
            data["note"] = self.note
        if self.auto_exposure:
            data["exposure"] = AUTO
            data["exposure_budget_ms"] = float(self.exposure_budget_ms)
            for key in ("max_exposure_ms", "exposure_target"):
                if getattr(self, key) is not None:
                    data[key] = float(getattr(self, key))
        if self.strategy is not None:
            data["strategy"] = self.strategy
            data["prior"] = dict(self.prior)
        data["entries"] = self.entries
        return data

    def to_json(self) -> str:
        """The plan file's text: the header indented, one entry per line (easy to read, diff and edit)."""
        head = self.to_dict()
        head["entries"] = "@ENTRIES@"
        text = json.dumps(head, indent=2, allow_nan=False)
        # Short lists of numbers ("block", "home_pose_deg") on one line.
        text = re.sub(r"\[\s+([-0-9.e+,\s]*?)\s+\]", lambda m: "[" + re.sub(r",\s+", ", ", m.group(1)) + "]", text)
        lines = [f'    {{"entry": {int(e)}, "cell": {int(c)}, "pose_deg": [{", ".join(repr(float(a)) for a in p)}]}}'
                 for e, c, p in zip(self.entry_ids, self.cells, self.poses_deg)]
        body = "[\n" + ",\n".join(lines) + "\n  ]" if lines else "[]"
        return text.replace('"@ENTRIES@"', body) + "\n"

    def save(self, path):
        """Write the plan file to ``path`` atomically (a reader never sees half a plan)."""
        write_atomic(path, self.to_json())
        self.source = str(path)

    @classmethod
    def load(cls, path):
        """Read and validate a plan file; :class:`PlanError` naming the file and the field if it is not one."""
        path = Path(path)
        text = read_text(path, lambda message: PlanError(path, None, message))
        return cls.from_json(text, source=str(path))

    @classmethod
    def from_json(cls, text, source="<plan>"):
        """A plan from the file's text (validated, see :func:`~gonio.acquisition.plan_file.plan_fields`)."""
        return cls(**parse_json(text, source=source))

    @classmethod
    def from_dict(cls, data, source="<dict>"):
        """A plan from the file's structure, every field checked.

        Raises :class:`~gonio.acquisition.plan_file.PlanError` naming the
        field and what is accepted (the checks:
        :func:`~gonio.acquisition.plan_file.plan_fields`).
        """
        return cls(**plan_fields(data, source=source))
