"""Making a plan: which cells a run measures, in which order, at which arm angles, and how long it takes.

:func:`make_plan` turns a sampling rate into a :class:`~gonio.acquisition.plan.Plan`:

1. **cells** -- :func:`gonio.reconstruction.sampling.sample_cells` on the
   valid mask (:func:`gonio.reconstruction.geometry.geometric_valid_mask`):
   ``round(rate * valid)`` cells, drawn at random per block.  The ones the
   rig cannot reach at any half-vector azimuth
   (:meth:`gonio.devices.rig_model.RigModel.poses_for_cells`) are dropped and
   counted (``counts.unreachable``); the reconstruction fills them in with
   the cells nobody sampled.
2. **order** -- a greedy nearest-neighbour tour
   (:func:`gonio.acquisition.tour.order_cells`) in a space where distance
   follows the rig's move time, starting next to the home pose, then
3. **poses** -- :meth:`RigModel.poses_for_cells` with ``chain=True`` in that
   order: each cell's free half-vector azimuth is the one of the quickest
   move from the pose before it, written as degrees the rig accepts
   (:func:`_checked_degrees`; a cell whose pose no rounding keeps inside
   the rig's limits is dropped and counted unreachable).
4. **time** -- the moves from the home pose through every entry plus a
   fixed overhead per reading (:mod:`gonio.acquisition.estimate`), and the
   same for every reachable valid cell in serpentine order
   (``full_grid_seconds``) for comparison.  With the automatic exposure
   (``exposure="auto"``, the default unless ``exposure_ms`` is given) the
   overhead per reading is the policy's budget
   (:func:`gonio.acquisition.exposure.auto_budget_ms`: the plan's time is
   at most 1.15x the same plan's at a fixed 10 ms), which the run enforces.
5. **saving** -- ``travel_saved`` compares the plan's move seconds with
   those of the same cells in a random order (drawn from the plan's seed),
   poses re-chosen along it by the same chained rule -- what the ordering
   alone saves (:func:`gonio.acquisition.tour.random_order_seconds`; from a
   random stretch of 8,192 entries for a longer plan, within 1-2 %).

Examples
--------
>>> plan = make_plan(0.01, seed=3)                  # 1 % of the valid cells, reference rig
>>> plan.counts["planned"] + plan.counts["unreachable"] == plan.counts["sampled"]
True
>>> plan.save("plan.json")                          # doctest: +SKIP
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

import numpy as np

from ..devices.rig_file import RigConfigError
from ..devices.rig_model import RigModel
from ..errors import GonioError
from ..reconstruction.geometry import geometric_valid_mask
from ..reconstruction.sampling import DEFAULT_BLOCK, check_block, sample_cells
from .estimate import (
    DEFAULT_EXPOSURE_MS,
    READOUT_MS,
    full_grid_seconds,
    home_radians,
    move_seconds,
    seconds_per_reading,
)
from .exposure import (
    AUTO,
    BUDGET_RATIO,
    ExposureError,
    auto_budget_ms,
    check_budget_ratio,
    check_max_exposure,
    check_target,
    parse_exposure,
)
from .plan import Plan
from .plan_file import MAX_EXPOSURE_MS
from .tour import order_cells, random_order_seconds

__all__ = ["MAX_OPTIMAL_COUNT", "MAX_SEED", "PlanningError", "STRATEGIES", "make_plan"]

#: The largest seed a plan takes (it is stored as an SQLite integer).
MAX_SEED = 2 ** 63 - 1
#: How the cells are chosen: a random draw per block, or an optimal design for a learned prior.
STRATEGIES = ("random", "optimal")
#: The most cells an optimal design chooses (a greedy design for a tiny budget; beyond the prior's
#: components more cells add little, and each costs a pass over the candidates).
MAX_OPTIMAL_COUNT = 2000


class PlanningError(GonioError, ValueError):
    """A plan cannot be made as asked (a bad rate, seed, block or exposure, or no reachable cell)."""

#: Decimals of the angles written to a plan file: 1e-9 degrees, as many as
#: the wire protocol's 12 significant digits carry for angles of 100 degrees
#: and more (``gonio.devices.protocol.format_number``).
POSE_DECIMALS = 9


def _rig_dict(rig):
    """``rig.as_dict()`` with the degrees' float noise (59.99999999999999) rounded off where that gives the same rig.

    Without ``home``: a plan keeps the home pose in ``home_pose_deg`` (:meth:`Plan.rig_model` puts it back).
    """
    data = rig.as_dict()
    data.pop("home")

    def rounded(value):
        if isinstance(value, dict):
            return {k: rounded(v) for k, v in value.items()}
        if isinstance(value, float):
            return float(f"{value:.12g}")
        return value

    tidy = rounded(data)
    try:
        return tidy if RigModel.from_dict({**tidy, "home": list(rig.home_pose_deg)}) == rig else data
    except RigConfigError:  # pragma: no cover - rounding a valid rig keeps it valid
        return data


def _pose_degrees(poses, rig):
    """Poses (radians) as the degrees written to a plan, each still a pose ``rig`` accepts.

    Rounded to :data:`POSE_DECIMALS`; an angle that the rounding (or the
    trip through degrees) moved past an axis limit is stepped back inside.
    """
    deg = np.round(np.degrees(poses), POSE_DECIMALS)
    for _ in range(64):
        rad = np.radians(deg)
        low = rad < rig.lower
        high = rad > rig.upper
        if not (low.any() or high.any()):
            break
        deg = np.where(low, np.nextafter(deg, np.inf), deg)
        deg = np.where(high, np.nextafter(deg, -np.inf), deg)
    return deg


def _bad_poses(rig, cells, poses_deg):
    """Bool mask of the entries whose pose (degrees) the rig refuses or that measure another cell."""
    if len(cells) == 0:
        return np.zeros(0, dtype=bool)
    rad = np.radians(poses_deg)
    bad = rig.check_poses(rad) != None  # noqa: E711 - object array of None / reason codes
    ok = ~bad
    bad[ok] = rig.cells_of_poses(rad[ok]) != np.asarray(cells)[ok]
    return bad


def _checked_degrees(rig, cells, poses):
    """The poses (radians) of ``cells`` as plan degrees the rig accepts; ``(degrees, kept)``.

    Rounded degrees first (:func:`_pose_degrees`); an entry the rounding
    spoilt keeps full precision; one whose chained pose the rig still refuses
    (an angle exactly on a limit, e.g. theta_d on ``min_arm_angle / 2``,
    that the phi_h rotation moved across it by a rounding error) takes the
    cell's first reachable phi_h instead, and if even that fails it is
    dropped (``kept`` False) and counted unreachable.
    """
    deg = _pose_degrees(poses, rig)
    bad = _bad_poses(rig, cells, deg)
    if bad.any():
        deg[bad] = np.degrees(poses[bad])
        bad[bad] = _bad_poses(rig, cells[bad], deg[bad])
    if bad.any():
        rows = np.flatnonzero(bad)
        alternative, reachable = rig.poses_for_cells(cells[rows])
        for row, pose, ok in zip(rows, alternative, reachable):
            if not ok:
                continue
            for candidate in (_pose_degrees(pose[None, :], rig)[0], np.degrees(pose)):
                if not _bad_poses(rig, cells[row:row + 1], candidate[None, :])[0]:
                    deg[row] = candidate
                    bad[row] = False
                    break
    return deg, ~bad


def _strategy_cells(strategy, rate, count, prior, prior_name, seed, block, rig, valid, criterion):
    """``(rate, sampled cells, plan fields)`` of the draw (random) or the design (optimal)."""
    from ..reconstruction.optimal import optimal_cells

    if strategy not in STRATEGIES:
        raise PlanningError(f"strategy {strategy!r} is unknown; choose one of {', '.join(STRATEGIES)}")
    n_valid = int(valid.sum())
    if (rate is None) == (count is None):
        raise PlanningError("give either a rate or a count of cells, not both and not neither")
    if count is not None:
        top = MAX_OPTIMAL_COUNT if strategy == "optimal" else n_valid
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or not 1 <= count <= top:
            what = "for an optimal design" if strategy == "optimal" else "(the valid cells)"
            raise PlanningError(f"count {count!r} is not a number of cells in 1..{top:,} {what}")
        count = int(count)
    else:
        rate = float(rate)
        if not (math.isfinite(rate) and 0 < rate <= 1):
            raise PlanningError(f"rate {rate!r} is outside (0, 1]; give a fraction, e.g. 0.05 for 5 %")
    if strategy == "random":
        if prior is not None:
            raise PlanningError("a prior is for strategy 'optimal'; a random draw does not use one")
        rate = count / n_valid if count is not None else rate
        return rate, sample_cells(valid, rate, seed=int(seed), block=block), {}
    if count is None:
        raise PlanningError("strategy 'optimal' takes a count of cells (e.g. 20), not a rate: it is for tiny budgets")
    if prior is None:
        raise PlanningError("strategy 'optimal' needs a learned prior (--prior PRIOR.npz) to choose the cells from")
    sampled = np.sort(optimal_cells(prior, count, rig.reachable_mask(), seed=int(seed), criterion=criterion))
    fields = {"strategy": "optimal",
              "prior": {"name": str(prior_name or "<prior>"), "trained_on": len(prior.trained_on),
                        "components": min(count, prior.n_components), "mapping": prior.mapping,
                        "criterion": criterion}}
    return count / n_valid, sampled, fields


def make_plan(rate, seed=0, block=DEFAULT_BLOCK, rig=None, exposure_ms=None,
              readout_ms=READOUT_MS, note=None, *, exposure=None, max_exposure_ms=None,
              exposure_target=None, exposure_budget=None, count=None, strategy="random", prior=None,
              prior_name=None, criterion="iopt") -> Plan:
    """Plan a run measuring ``round(rate * valid cells)`` cells, or ``count`` (module docstring for the steps).

    Parameters
    ----------
    rate : float in (0, 1], or None with ``count``
    seed : int >= 0
        Seed of the draw of the cells (and of the random order the saving
        is measured against); for an optimal design, of its draw of candidates.
    block : three ints
        Block shape of the per-block draw.
    rig : RigModel, optional
        Default: the reference rig (:meth:`RigModel.default`).
    exposure_ms, readout_ms : float
        Time per reading for the estimate (exposure > 0, readout >= 0);
        ``exposure_ms`` alone makes a fixed-exposure plan, with
        ``exposure="auto"`` it is the lamp reference's exposure and the base
        of the budget (default :data:`DEFAULT_EXPOSURE_MS`).
    exposure : "auto" or float, optional
        ``"auto"`` (the default without ``exposure_ms``): each reading's
        exposure chosen by the run within a time budget; a number: fixed.
    max_exposure_ms, exposure_target : float, optional
        The automatic policy's longest exposure and target share of full well.
    exposure_budget : float, optional
        The automatic policy's time budget: the plan's time at most this
        times the same plan's at the fixed ``exposure_ms`` (default
        :data:`~gonio.acquisition.exposure.BUDGET_RATIO`).
    count : int, optional
        Instead of ``rate``: the number of cells (random: a draw of exactly
        that many; optimal: at most :data:`MAX_OPTIMAL_COUNT`).
    strategy : {"random", "optimal"}
        ``"optimal"``: the cells are :func:`gonio.reconstruction.optimal.optimal_cells`
        of ``prior`` among the cells the rig reaches, then ordered and posed
        like any plan; the plan records the strategy and the prior
        (``prior_name``, e.g. its file name, its training materials' number).
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        The learned prior of an optimal design.
    criterion : {"iopt", "condition", "dopt"}
        The optimal design's criterion (:data:`gonio.reconstruction.optimal.CRITERIA`), recorded in
        the plan's ``prior``.

    Raises PlanningError (a ValueError) for a bad rate, seed, block or exposure, or when no
    sampled cell is reachable.  About 2.5 s for the ~55,000 cells of a 5 %
    plan on an idle 2-core machine, plus about 2 s once per process (the
    valid mask, and the full-grid estimate per rig, are cached).
    """
    rig = RigModel.default() if rig is None else rig
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise PlanningError(f"seed {seed!r} is not an integer in 0..{MAX_SEED}")
    try:
        block = check_block(block)
    except ValueError as error:
        raise PlanningError(str(error)) from None
    try:
        mode = parse_exposure(exposure if exposure is not None else (AUTO if exposure_ms is None else exposure_ms))
        if mode != AUTO:
            exposure_ms = mode
        else:
            max_exposure_ms = None if max_exposure_ms is None else check_max_exposure(max_exposure_ms)
            exposure_target = None if exposure_target is None else check_target(exposure_target)
            exposure_budget = BUDGET_RATIO if exposure_budget is None else check_budget_ratio(exposure_budget)
    except ExposureError as error:
        raise PlanningError(str(error)) from None
    if mode != AUTO and (max_exposure_ms is not None or exposure_target is not None or exposure_budget is not None):
        raise PlanningError("max_exposure_ms, exposure_target and exposure_budget are for exposure 'auto', not a "
                            "fixed exposure")
    exposure_ms = DEFAULT_EXPOSURE_MS if exposure_ms is None else exposure_ms
    exposure_ms, readout_ms = float(exposure_ms), float(readout_ms)
    if not (math.isfinite(exposure_ms) and 0 < exposure_ms <= MAX_EXPOSURE_MS):
        raise PlanningError(f"exposure {exposure_ms!r} ms is not a number > 0 and at most {MAX_EXPOSURE_MS:g}")
    if not (math.isfinite(readout_ms) and 0 <= readout_ms <= MAX_EXPOSURE_MS):
        raise PlanningError(f"readout {readout_ms!r} ms is not a number in 0..{MAX_EXPOSURE_MS:g}")
    home = home_radians(rig.home_pose_deg)
    valid = geometric_valid_mask()
    rate, sampled, strategy_fields = _strategy_cells(strategy, rate, count, prior, prior_name, seed, block, rig, valid,
                                                     criterion)
    first, reachable = rig.poses_for_cells(sampled)
    cells = sampled[reachable]
    if cells.size == 0:
        raise PlanningError(f"rate {rate:g} samples {sampled.size} cells and the rig {rig.name!r} reaches none of "
                         "them; give a higher rate")
    order, poses = order_cells(cells, rig, first_poses=first[reachable])
    cells = cells[order]
    poses_deg, kept = _checked_degrees(rig, cells, poses)
    cells, poses_deg = cells[kept], poses_deg[kept]
    planned_moves = move_seconds(rig, np.radians(poses_deg), home)
    random_moves = random_order_seconds(rig, cells, home, seed)
    per_reading = seconds_per_reading(exposure_ms, readout_ms)
    auto = {}
    if mode == AUTO:
        budget = auto_budget_ms(planned_moves, cells.size, exposure_ms, readout_ms, ratio=exposure_budget)
        per_reading = budget / 1000.0
        auto = {"exposure": AUTO, "exposure_budget_ms": budget, "max_exposure_ms": max_exposure_ms,
                "exposure_target": exposure_target}
    saved = random_moves - planned_moves
    return Plan(
        rate=rate, seed=int(seed), block=block, rig=_rig_dict(rig), exposure_ms=exposure_ms, readout_ms=readout_ms,
        counts={"valid": int(valid.sum()), "sampled": int(sampled.size), "planned": int(cells.size),
                "unreachable": int(sampled.size - cells.size)},
        estimated_seconds=planned_moves + cells.size * per_reading,
        full_grid_seconds=full_grid_seconds(rig, exposure_ms, readout_ms),
        travel_saved={"random_order_seconds": random_moves, "planned_seconds": planned_moves,
                      "seconds": saved, "fraction": saved / random_moves if random_moves > 0 else 0.0},
        entry_ids=np.arange(cells.size, dtype=np.int64), cells=cells.astype(np.int64), poses_deg=poses_deg,
        created=datetime.now(UTC).isoformat(timespec="seconds"), ordering="nearest-neighbour",
        home_pose_deg=rig.home_pose_deg, note=note, source="<new plan>", **auto, **strategy_fields)
