"""One reconstruction trial: sample a reference table, reconstruct it, score it.

This is what ``gonio trial`` and every benchmark run, and what the API can
call to answer "how well would gonio do on this material at this rate?":

1. the valid cells of the reference (:func:`geometry.valid_mask`) are
   sampled with :func:`sampling.sample_cells` (exact count
   ``round(rate * n_valid)``, drawn per block);
2. optionally, each sampled value is multiplied by ``1 + noise * N(0, 1)``
   (relative Gaussian noise, drawn by ``numpy.random.default_rng(seed)``)
   and the reconstructor is told the noise level; or, with a ``sensor``
   (:mod:`.sensor_noise`), each reading goes through the rig's sensor
   model at a fixed or its ``"ideal"`` exposure, or with ``readings`` (e.g.
   :class:`gonio.acquisition.offline_run.PlannedReadings`: a run's plan and
   exposure policy) as that says; the reconstructor gets the per-reading
   standard deviations (``weigh=True``) or treats the readings as exact
   (``weigh=False``);
   ``measurable`` restricts the sampled cells to those a rig can reach;
3. the table is reconstructed on the reference's valid cells and
   4. scored against the *clean* reference with the three metrics of
   ``EVALUATION.md`` (:func:`metrics.evaluate`).
"""

from __future__ import annotations

import time

import numpy as np

from .geometry import valid_mask
from .grid import TABLE_SHAPE
from .metrics import evaluate
from .paper import DEFAULT_PAPER_BLOCK
from .reconstruct import DEFAULT_METHOD, DEFAULT_NOISE, METHODS, reconstruct
from .sampling import DEFAULT_BLOCK, sample_cells
from .sensor_noise import DEFAULT_MAX_EXPOSURE_MS, check_exposure, sensor_readings

__all__ = ["run_trial", "check_rate", "sample_reference", "format_block"]


#: The largest relative noise of a reading a trial simulates.
MAX_NOISE = 1.0


def check_rate(rate) -> float:
    """``rate`` as a float in (0, 1]; a :class:`ValueError` naming the accepted range otherwise."""
    try:
        value = float(rate)
    except (TypeError, ValueError):
        raise ValueError(f"rate {rate!r} is not a number; give a fraction in (0, 1], e.g. 0.05") from None
    if not (np.isfinite(value) and 0 < value <= 1):
        raise ValueError(f"rate {rate!r} is outside (0, 1]; give a fraction, e.g. 0.05 for 5 %")
    return value


def format_block(block) -> str:
    """``(10, 10, 20)`` -> ``"10x10x20"`` (the spelling :func:`sampling.parse_block` reads)."""
    return "x".join(str(int(b)) for b in block)


def sample_reference(reference, rate, seed=0, block=DEFAULT_BLOCK, noise=DEFAULT_NOISE, cells=None):
    """The cells a trial measures and their (optionally noisy) readings.

    Parameters
    ----------
    reference : array ``(90, 90, 180, 3)``
    rate : float in (0, 1]
    seed : int
        Seeds the draw of the cells and, separately, of the noise.
    block : tuple of 3 ints
        Block shape of the per-block draw.
    noise : float
        Relative standard deviation of a reading; 0 reads the table exactly.
    cells : int array, optional
        The flat cells to measure (e.g. an optimal design), instead of a
        random draw at ``rate``; each must be a valid cell of the reference.

    Returns
    -------
    valid : bool array ``(90, 90, 180)``
    cells : int array ``(m,)``
    values : float array ``(m, 3)``
    """
    reference = np.asarray(reference)
    if reference.shape != TABLE_SHAPE:
        raise ValueError(f"reference has shape {reference.shape}, expected {TABLE_SHAPE}")
    if cells is None:
        rate = check_rate(rate)
    if not np.isfinite(noise) or noise < 0:
        raise ValueError(f"noise {noise} must be a finite relative standard deviation >= 0")
    if not np.isfinite(noise) or noise > MAX_NOISE:
        raise ValueError(f"noise {noise} is above {MAX_NOISE:g}: a relative standard deviation over 1 gives "
                         "mostly negative readings")
    valid = valid_mask(reference)
    if not valid.any():
        raise ValueError("the reference has no measured cell (every value is negative, MERL's mark of an "
                         "unmeasured cell): nothing to sample")
    if cells is not None:
        cells = np.unique(np.asarray(cells, dtype=np.int64).reshape(-1))
        if cells.size == 0 or cells.min() < 0 or cells.max() >= valid.size or not valid.ravel()[cells].all():
            raise ValueError("the cells to measure must be flat indices of valid cells of the reference")
    else:
        cells = sample_cells(valid, rate, seed=seed, block=block)
    if cells.size == 0:
        raise ValueError(f"rate {rate:g} samples no cell of the reference's {int(valid.sum()):,} valid cells; "
                         "give a higher rate")
    values = reference.reshape(-1, TABLE_SHAPE[-1])[cells].astype(np.float64)
    if noise > 0:
        rng = np.random.default_rng(seed)
        values *= 1.0 + noise * rng.standard_normal(values.shape)
    return valid, cells, values


#: Exposure of a sensor trial unless told otherwise, ms (a run's fixed exposure without exposure control).
DEFAULT_TRIAL_EXPOSURE_MS = 10.0


def _sensor_noise(cells, values, seed, sensor, exposure, max_exposure_ms):
    """``(values, sigma, exposure_ms)`` of the clean ``values`` read through ``sensor``."""
    # A generator of its own, so the cells drawn do not depend on the sensor.
    rng = np.random.default_rng([int(seed), 12])
    return sensor_readings(values, cells, sensor, exposure, rng, max_exposure_ms=max_exposure_ms)


def run_trial(reference, rate, seed=0, method=DEFAULT_METHOD, noise=DEFAULT_NOISE,
              block=None, progress=None, *, sensor=None, exposure=DEFAULT_TRIAL_EXPOSURE_MS,
              max_exposure_ms=DEFAULT_MAX_EXPOSURE_MS, weigh=True, measurable=None, cells=None, readings=None,
              **options):
    """Sample, reconstruct and score one table.

    Parameters
    ----------
    reference : array ``(90, 90, 180, 3)``
        The ground truth, e.g. :func:`merl.read_merl` of a file.
    rate : float in (0, 1]
        Fraction of the reference's valid cells that are measured (ignored
        with ``cells``: the record's rate is then their share).
    seed : int
        Seed of the cell draw and of the noise.
    method : {"fast", "paper"}
    noise : float
        Relative Gaussian noise of each reading (0.01 = 1 %); also declared
        to the reconstructor.
    block : tuple of 3 ints, optional
        Block shape of the per-block sampling (default
        :data:`sampling.DEFAULT_BLOCK`).  For ``method="paper"`` a block
        given here is also the reconstruction block, as the seed samples and
        solves per block; without one, ``paper`` solves on
        :data:`paper.DEFAULT_PAPER_BLOCK`.
    progress : callable, optional
        Called with the fraction of the reconstruction done.
    sensor : :class:`~.sensor_noise.SensorFigures`-like, optional
        Read the sampled cells through this sensor model (not with ``noise``).
    exposure : ``"ideal"`` or float ms
        The sensor trial's exposure policy (:mod:`.sensor_noise`).
    max_exposure_ms : float
        Cap of the ``ideal`` policy.
    weigh : bool
        Give the readings' standard deviations (of ``sensor`` or
        ``readings``) to the reconstructor (True) or treat the readings as
        exact (False).
    readings : callable, optional
        ``readings(cells) -> (cells, values, sigma, extra)``: how the sampled
        (and measurable) cells are read, instead of exactly or through
        ``sensor``: the cells it read (each once, a subset of those given),
        their values and standard deviations, and what the record should say
        about how (a dict).
    measurable : bool array ``(90, 90, 180)``, optional
        Only sampled cells inside it are measured (e.g. a rig's reach).
    cells : int array, optional
        Measure these flat cells instead of a random draw (an optimal
        design, :func:`~gonio.reconstruction.optimal.optimal_cells`).
    **options
        Passed on to :func:`reconstruct.reconstruct`.

    Returns
    -------
    record : dict
        ``render_psnr``, ``paper_psnr``, ``log_rmse`` (against the clean
        reference; ``inf`` for a perfect render), ``samples`` (cells
        measured), ``seconds`` (reconstruction wall time only), ``method``,
        ``rate``, ``seed``, ``noise``, ``block`` (the sampling block, as
        ``"10x10x10"``), for ``paper`` ``paper_block``, and for a sensor
        trial ``exposure`` (``"ideal"`` or ms), ``mean_exposure_ms``,
        ``weighted`` and ``median_sigma`` (median relative sd of a reading);
        with ``readings``, its ``extra`` and ``weighted``.
    table : array ``(90, 90, 180, 3)``
        The reconstruction.
    """
    if method not in METHODS:
        raise ValueError(f"method {method!r} is unknown; choose one of {', '.join(METHODS)}")
    if method == "paper":
        options.setdefault("block", DEFAULT_PAPER_BLOCK if block is None else block)
    if sum(x is not None for x in (sensor, readings)) + bool(noise) > 1:
        raise ValueError("give one of a relative noise, a sensor model and readings, not several")
    if sensor is not None:
        exposure = check_exposure(exposure, max_exposure_ms)
    block = DEFAULT_BLOCK if block is None else tuple(int(b) for b in block)
    explicit = cells is not None
    valid, cells, values = sample_reference(reference, rate, seed=seed, block=block, noise=noise, cells=cells)
    if explicit:
        rate = cells.size / int(valid.sum())
    if measurable is not None:
        measurable = np.asarray(measurable, dtype=bool)
        if measurable.shape != TABLE_SHAPE[:-1]:
            raise ValueError(f"measurable mask has shape {measurable.shape}, expected {TABLE_SHAPE[:-1]}")
        keep = measurable.ravel()[cells]
        if not keep.any():
            raise ValueError("none of the sampled cells is measurable")
        measured_share = float(keep.mean())
        cells, values = cells[keep], values[keep]
    sigma = extra = None
    if sensor is not None:
        values, sigma, exposure_ms = _sensor_noise(cells, values, seed, sensor, exposure,
                                                   max_exposure_ms)
        relative = sigma / np.maximum(np.abs(values), 1e-12)
        extra = dict(exposure=exposure, mean_exposure_ms=float(exposure_ms.mean()), weighted=bool(weigh),
                     median_sigma=float(np.median(relative)))
    elif readings is not None:
        cells, values, sigma, extra = readings(cells)
        extra = dict(extra, weighted=bool(weigh))
    start = time.perf_counter()
    table = reconstruct(cells, values, method=method, noise=float(noise), valid=valid,
                        progress=progress, sigma=sigma if weigh else None, reach=measurable, **options)
    seconds = time.perf_counter() - start
    record = dict(evaluate(reference, table))
    record.update(
        samples=int(cells.size),
        seconds=seconds,
        method=method,
        rate=float(rate),
        seed=int(seed),
        noise=float(noise),
        block=format_block(block),
    )
    if method == "paper":
        record["paper_block"] = format_block(options["block"])
    if measurable is not None:
        record["measured_share"] = measured_share
    if extra is not None:
        record.update(extra)
    return record, table
