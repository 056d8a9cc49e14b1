"""`travmap bench traction`: the slip estimator's cost per odometry message, against its target.

Timed as this thread's CPU time (``--cpu-time``), so the other processes on a
shared machine do not count. Measured on the 2-core dev machine at load ~11:
35 us per message (target 100 us); the same path with scipy's log_ndtr
costs about the same.
"""

from __future__ import annotations

import argparse
import json

import pytest

from service.cli.bench import traction


# A ratio of two CPU timings, side by side: under the parallel tier's three workers on
# two cores the cache contention moved it to 1.52x against its 1.5x bound (CI at 32324e8).
@pytest.mark.serial
def test_the_estimator_costs_under_a_tenth_of_a_millisecond_per_message() -> None:
    parser = argparse.ArgumentParser()
    traction.add_arguments(parser)
    out = traction.run(parser.parse_args(["--repeat", "3", "--cpu-time"]))
    json.dumps(out)
    # Every regime the drives are for is in the timed path, and both likelihoods agree.
    assert out["kinds"]["partial"] >= 10
    assert out["kinds"]["saturated"] >= 5
    assert out["agree"] is True, (out["agree_max_abs_p"], out["agree_max_abs_used_mu"])
    # The target (0.1 ms), about 3x above what is measured.
    assert out["ours_ms_per_msg"] <= traction.TARGET_MS, out
    # Per message, ours costs what the same path with scipy's C log_ndtr costs (0.9-1.1x
    # measured: the window's fit dominates, one likelihood per ~57 messages) ...
    assert out["ours_ms_per_msg"] <= 1.5 * out["scipy_likelihood_ms_per_msg"], out
    # ... though ours alone, pure numpy, is slower than scipy's (2.4x measured; scipy is not
    # a dependency of workers/): a regression there would show here.
    assert out["loglik_us"] <= 5.0 * out["scipy_loglik_us"], out
    # A message that closes no window costs far less than the amortised whole.
    assert out["observe_us"] < 1e3 * out["ours_ms_per_msg"], out
