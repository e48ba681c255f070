"""The exposure policy's decisions on made-up sequences of readings (pure logic, no device)."""

from __future__ import annotations

import math

import pytest

from gonio.acquisition.exposure import (
    ALLOCATION_POWER,
    AUTO,
    PRE_EXPOSURE_MS,
    ExposureError,
    ExposurePolicy,
    ExposureSpec,
    auto_budget_ms,
    exposure_options,
    parse_exposure,
)
from gonio.devices.base import Flag, Reading

DARK, WELL = 100.0, 1_000_000.0
POSE = [0.0, 10.0, 180.0, 20.0]


def sensor(rate, exposure_ms):
    """The reading a sensor gives for a peak signal ``rate`` counts/ms (other channels a tenth of it)."""
    peak = rate * exposure_ms
    flags = Flag(0)
    if DARK + peak >= WELL:
        flags, peak = Flag.SATURATED, WELL - DARK
    return Reading((DARK + peak, DARK + peak / 10, DARK + peak / 10), DARK, WELL, exposure_ms, 1, flags)


def take(policy, rate, pose=POSE, retries=8, cell=None):
    """One entry through the policy as the run loop drives it: the exposures taken, the reading kept."""
    policy.begin_entry(pose, cell)
    exposures = [policy.first()]
    reading = sensor(rate, exposures[-1])
    tries = 0
    while (exposure := policy.next(reading, tries < retries)) is not None:
        if reading.saturated:
            tries += 1
        exposures.append(exposure)
        reading = sensor(rate, exposure)
    policy.keep(reading)
    return exposures, reading


def test_fixed_policy_is_todays_loop():
    policy = ExposurePolicy(ExposureSpec.fixed(10.0), entries=3)
    assert take(policy, 100.0)[0] == [10.0]
    exposures, reading = take(policy, 200_000.0)  # saturated at 10 ms: again at a quarter while saturated
    assert exposures == [10.0, 2.5] and not reading.saturated
    assert take(policy, 10_000_000.0, retries=2)[0] == [10.0, 2.5, 0.625]
    assert policy.pre == policy.remeasured_dark == policy.remeasured_saturated == 0


def test_auto_pre_exposes_first_then_predicts_from_the_previous_reading():
    policy = ExposurePolicy(ExposureSpec.auto(budget_ms=10_000.0), entries=10)
    exposures, reading = take(policy, 1_000.0)
    assert exposures[0] == PRE_EXPOSURE_MS and policy.pre == 1
    # 1000 counts/ms: target 0.5 of full well is about 500 ms, the second exposure
    assert exposures[1] == pytest.approx(0.5 * (WELL - DARK) / 1_000.0, rel=0.01)
    assert reading.counts[0] - DARK == pytest.approx(0.5 * WELL, rel=0.01)
    # the next entry, a neighbour as bright: one exposure, predicted
    exposures, _ = take(policy, 1_000.0, pose=[1.0, 10.0, 180.0, 20.0])
    assert len(exposures) == 1 and exposures[0] == pytest.approx(500.0, rel=0.01)
    # a jump of the arms forgets the prediction: a pre-exposure again
    take(policy, 1_000.0, pose=[90.0, 10.0, 180.0, 60.0])
    assert policy.pre == 2
    policy.forget()  # a lamp reference
    take(policy, 1_000.0, pose=[90.0, 10.0, 180.0, 60.0])
    assert policy.pre == 3


def test_auto_keeps_a_pre_exposure_that_is_already_bright():
    policy = ExposurePolicy(ExposureSpec.auto(budget_ms=10_000.0), entries=2)
    exposures, reading = take(policy, 300_000.0)  # 2 ms give 600,000 counts
    assert exposures == [PRE_EXPOSURE_MS] and not reading.saturated


def test_auto_remeasures_a_dark_reading_longer_and_a_saturated_one_shorter():
    policy = ExposurePolicy(ExposureSpec.auto(budget_ms=10_000.0), entries=4)
    take(policy, 100_000.0)                           # bright: about 5 ms predicted for the next entry
    exposures, reading = take(policy, 500.0, pose=[2.0, 10.0, 180.0, 20.0])   # came back dark
    assert policy.remeasured_dark == 1 and exposures[1] > 2 * exposures[0]
    assert reading.counts[0] - DARK > 0.25 * WELL
    exposures, reading = take(policy, 2_000_000.0, pose=[3.0, 10.0, 180.0, 20.0])  # came back saturated
    assert policy.remeasured_saturated >= 1 and not reading.saturated
    assert exposures[1] == exposures[0] / 4


def test_auto_respects_max_exposure():
    policy = ExposurePolicy(ExposureSpec.auto(budget_ms=100_000.0, max_exposure_ms=40.0), entries=5)
    for i in range(5):
        exposures, _ = take(policy, 5.0, pose=[float(i), 10.0, 180.0, 20.0])
        assert max(exposures) <= 40.0


@pytest.mark.parametrize("budget", [60.0, 69.0, 120.0, 300.0])
def test_auto_never_spends_more_than_its_budget(budget):
    """A tour of dim, bright, saturating and jumping entries: exposure + readout of them all within budget."""
    n = 400
    spec = ExposureSpec.auto(budget_ms=budget, readout_ms=50.0)
    policy = ExposurePolicy(spec, entries=n)
    rates = [5.0, 50.0, 5_000.0, 3_000_000.0, 800.0]
    spent = 0.0
    for i in range(n):
        pose = [float(i % 7) * (30.0 if i % 11 == 0 else 1.0), 10.0, 180.0, 20.0]
        exposures, _ = take(policy, rates[i % len(rates)] * (1 + i % 3), pose=pose)
        assert min(exposures) > 0
        spent += sum(e + 50.0 for e in exposures)
    assert spent <= n * budget + 1e-6
    assert policy.spent_ms == pytest.approx(spent)


def test_auto_gives_dim_entries_more_of_the_budget():
    """Stretches of dim and of bright neighbours (a tour): the dim ones get longer exposures, within budget."""
    n = 400
    policy = ExposurePolicy(ExposureSpec.auto(budget_ms=150.0), entries=n)
    dim, bright = [], []
    for i in range(n):
        is_dim = (i // 20) % 2 == 1
        exposures, _ = take(policy, 20.0 if is_dim else 20_000.0, pose=[i * 0.1, 10.0, 180.0, 20.0])
        (dim if is_dim else bright).append(exposures[-1])
    assert sum(dim) / len(dim) > 3 * sum(bright) / len(bright)
    assert sum(dim) / len(dim) > 100.0  # more than the average allowance: the bright ones left it
    assert policy.spent_ms <= n * 150.0


def _cell(theta_d_index):
    """A cell at theta_h 0, phi_d 0: its incoming angle is theta_d (index x 1 degree)."""
    return theta_d_index * 180


def test_auto_shares_the_budget_by_brightness_to_the_power():
    """Neighbours of one brightness: exposures go as brightness ** -ALLOCATION_POWER, the budget spent."""
    n = 300
    policy = ExposurePolicy(ExposureSpec.auto(budget_ms=150.0), entries=n)
    kept = {}
    for i in range(n):
        rate = 5_000.0 if (i // 30) % 2 else 500.0
        exposures, _ = take(policy, rate, pose=[i * 0.1, 10.0, 180.0, 20.0])
        kept.setdefault(rate, []).append(exposures[-1])
    dim = sorted(kept[500.0])[len(kept[500.0]) // 2]
    bright = sorted(kept[5_000.0])[len(kept[5_000.0]) // 2]
    assert dim / bright == pytest.approx(10.0 ** ALLOCATION_POWER, rel=0.15)
    assert 0.9 * n * 150.0 <= policy.spent_ms <= n * 150.0


def test_auto_forecasts_the_entries_left_from_their_cells():
    """A tour of bright cells first, then grazing dim ones: with the cells, the first half does not
    spend what the second needs (exposures as if the whole run were known); without them it does."""
    n, lamp_rho = 400, 2_000.0
    near, grazing = _cell(10), _cell(80)
    cos = {near: math.cos(math.radians(10.0)), grazing: math.cos(math.radians(80.0))}
    tour = [near] * (n // 2) + [grazing] * (n // 2)

    def run(cells):
        policy = ExposurePolicy(ExposureSpec.auto(budget_ms=150.0), entries=n, cells=cells)
        kept = {near: [], grazing: []}
        for i, cell in enumerate(tour):
            exposures, _ = take(policy, lamp_rho * cos[cell], pose=[i * 0.1, 10.0, 180.0, 20.0], cell=cell)
            kept[cell].append(exposures[-1])
        assert policy.spent_ms <= n * 150.0
        return [sorted(v)[len(v) // 2] for v in (kept[near], kept[grazing])]

    # the whole run known: 100 ms of exposure per entry on average, shared as cos ** -0.75
    ratio = (cos[near] / cos[grazing]) ** ALLOCATION_POWER
    ideal_near = 200.0 / (1.0 + ratio)
    near_ms, grazing_ms = run(tour)
    assert near_ms == pytest.approx(ideal_near, rel=0.15)
    assert grazing_ms == pytest.approx(ideal_near * ratio, rel=0.15)
    blind_near, blind_grazing = run(None)
    assert blind_near > 1.15 * near_ms and blind_grazing < 0.85 * grazing_ms


def test_budget_of_a_plan_is_the_ratio_of_the_fixed_plan():
    budget = auto_budget_ms(move_seconds=1000.0, entries=5000, base_exposure_ms=10.0, readout_ms=50.0)
    fixed = 1000.0 + 5000 * 0.060
    assert 1000.0 + 5000 * budget / 1000.0 <= 1.15 * fixed
    assert 1000.0 + 5000 * budget / 1000.0 == pytest.approx(1.15 * fixed, rel=1e-5)


def test_options_and_plan_give_the_spec():
    assert exposure_options({}, {"exposure_ms": 20.0}, 10.0) == ExposureSpec.fixed(20.0)  # an older plan
    plan = {"exposure_ms": 10.0, "readout_ms": 50.0, "exposure": AUTO, "exposure_budget_ms": 120.0}
    spec = exposure_options({}, plan, 10.0)
    assert spec.is_auto and spec.budget_ms == 120.0 and spec.exposure_ms == 10.0
    assert not exposure_options({"exposure_ms": 30.0}, plan, 10.0).is_auto
    assert exposure_options({"exposure": 30}, plan, 10.0) == ExposureSpec.fixed(30.0)
    spec = exposure_options({"exposure_target": 0.3, "max_exposure_ms": 200}, plan, 10.0)
    assert (spec.target, spec.max_exposure_ms) == (0.3, 200.0)
    assert exposure_options({"exposure": "auto"}, {"exposure_ms": 10.0}, 10.0).budget_ms == pytest.approx(69.0)


@pytest.mark.parametrize("value", ["often", -1, 0, float("nan"), 1e9, True, [10], 10 ** 400])
def test_bad_exposures_are_refused_naming_what_is_accepted(value):
    with pytest.raises(ExposureError, match="accepted: 'auto' or a number of ms"):
        parse_exposure(value)


@pytest.mark.parametrize("options", [{"exposure_target": 2.0}, {"exposure_target": "half"},
                                     {"max_exposure_ms": 0}, {"max_exposure_ms": 1e6}])
def test_bad_auto_options_are_refused(options):
    with pytest.raises(ExposureError, match="accepted"):
        exposure_options(dict(options, exposure="auto"), {"exposure_ms": 10.0}, 10.0)
