"""The headline claims of docs/results/estimator.md, guarded near their values.

On the independent distributed-contact simulator (benchmarks/independent_contact.py,
no force model shared with the estimators; its sensor mounted off the nominal and its
axes coupled, as a real one), per case type: the improved estimator's mean error in the
rotation plane is at most half the paper chain's on the identical rotations and below
2.5 deg (the benchmark: 1.4-2.0 deg), and its "ok" verdict means an error below 1 deg,
one way and forth and back.
Improved costs at most 20 ms of CPU per rotation.
"""

from __future__ import annotations

import math
import statistics
import time

import pytest

from normal_align.estimate import (
    calibrate,
    estimate_normal,
    estimate_rotation,
    partial_normal_error,
)
from normal_align.threads import single_blas_thread
from tests.benchmark_modules import load as load_benchmark
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log

ic = load_benchmark("independent_contact")

DEG = math.pi / 180


@pytest.mark.slow
@pytest.mark.parametrize("case_type", ic.CASE_TYPES)
def test_improved_halves_the_paper_chains_error_on_independent_contact(case_type):
    errors: dict[str, list[float]] = {"paper": [], "improved": []}
    ok_errors = []
    for k in range(4):  # the benchmark's first four seeds of this case type
        log = ic.simulate_log(ic.random_case(case_type, 1000 * ic.CASE_TYPES.index(case_type) + k))
        for method in errors:
            est = estimate_normal(log, method)
            for rot in est.rotations:
                e = partial_normal_error(rot, log.true_normal_base) / DEG
                errors[method].append(e)
                if method == "improved" and rot.quality.verdict == "ok":
                    ok_errors.append(e)
    paper, improved = statistics.mean(errors["paper"]), statistics.mean(errors["improved"])
    assert improved <= 0.5 * paper, (case_type, improved, paper)
    assert improved < 2.5, (case_type, errors["improved"])
    assert all(e < 1.0 for e in ok_errors), (case_type, ok_errors)


@pytest.mark.slow
@pytest.mark.parametrize("case_type", ic.CASE_TYPES)
def test_with_a_calibrated_sensor_an_ok_last_pass_is_within_1_deg(case_type):
    """docs/results/estimator.md: replayed as the protocols' last pass (re-contact within
    1 deg, +-3 deg forth and back) with the sensor calibrated, every "ok" rotation of the
    48 cases is within 1 deg (34 called ok); here the benchmark's first three per type."""
    from dataclasses import replace

    import numpy as np

    called = 0
    for k in range(3):
        seed = 1000 * ic.CASE_TYPES.index(case_type) + k
        case = ic.random_case(case_type, seed)
        rng = np.random.default_rng([seed, 13])  # the benchmark's draw
        near = replace(
            case,
            tilt_in=float(rng.uniform(-1.0, 1.0)) * DEG,
            tilt_out=float(rng.uniform(-1.0, 1.0)) * DEG,
            residual_out=float(rng.uniform(-0.5, 0.5)) * DEG,
        )
        log = ic.simulate_log(
            near, out_range=(-3 * DEG, 3 * DEG), in_range=(-3 * DEG, 3 * DEG),
            back_and_forth=True, calibrated=True,
        )
        cal = calibrate(log, "improved")
        for kind in ("out_of_plane", "in_plane"):
            est = estimate_rotation(
                log.rotation(kind), cal, log.sensor2tcp, log.sensor_clock_offset, "improved",
                sensor_calibrated=True,
            )
            if est.quality.verdict == "ok":
                called += 1
                assert partial_normal_error(est, log.true_normal_base) < 1.0 * DEG
    assert called >= 1  # not vacuous: the claim is tested on some "ok"


def test_a_sensor_off_its_nominal_mounting_leaves_no_rotation_ok_forth_and_back():
    """The benchmark's one false "ok" before the verdict stopped relying on the merge's
    cancellation of the sensor error the force and the moment share (M6, M8): a flat face
    on a 48 mm limb swept forth and back, the sensor 0.8 deg off its nominal mounting;
    the out-of-plane rotation ends 2.5 deg off and was "ok" with 0.22-0.35 deg."""
    case = ic.random_case("limb x linear", 2010)
    log = ic.simulate_log(case, back_and_forth=True)
    cal = calibrate(log, "improved")
    rec = log.rotation("out_of_plane")
    est = estimate_rotation(rec, cal, log.sensor2tcp, log.sensor_clock_offset, "improved")
    assert partial_normal_error(est, log.true_normal_base) > 2.0 * DEG  # still off
    assert est.quality.verdict == "repeat"
    assert est.quality.zero_crossing_std > 1.0 * DEG
    assert "sensor's lateral error" in est.quality.reasons[0]


@single_blas_thread
def _cpu_ms(fn, n: int = 9) -> float:
    times = []
    for _ in range(n):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return 1e3 * statistics.median(times)


def test_improved_costs_at_most_20_ms_of_cpu_per_rotation():
    """CPU time, not wall time: the test machines are shared.  1469 force samples,
    moments included (the synthetic log has torques)."""
    log = synthesize_log(SyntheticLogConfig(latency=0.05), seed=0)
    rec = log.rotation("out_of_plane")
    cal = calibrate(log, "improved")
    assert cal.torque_load is not None

    def run() -> None:
        estimate_rotation(rec, cal, log.sensor2tcp, log.sensor_clock_offset, "improved")

    run()
    assert _cpu_ms(run) <= 20.0
