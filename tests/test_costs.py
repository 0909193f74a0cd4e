"""The cost transform: clipping, round trip, rejection, and that only one module owns it."""

from __future__ import annotations

import math
import pathlib
import re

import numpy as np
import pytest

import mollsvc
from mollsvc.costs import (
    COST_MAX,
    COST_MIN,
    COST_REJECT_ABOVE,
    from_log_cost,
    to_log_cost,
    valid_cost_mask,
)


def test_log_cost_clips_to_the_cost_range():
    y = to_log_cost([0.5, 16, 48, 65535, 1e5])
    np.testing.assert_allclose(
        y, [math.log(16), math.log(16), math.log(48), math.log(65535), math.log(65535)]
    )


def test_from_log_cost_inverts_to_log_cost_inside_the_range():
    cost = np.geomspace(COST_MIN, COST_MAX, 1001)
    np.testing.assert_allclose(from_log_cost(to_log_cost(cost)), cost, rtol=1e-14)


def test_from_log_cost_stays_inside_the_range_without_overflow():
    with np.errstate(all="raise"):
        out = from_log_cost(np.array([-1e6, 0.0, math.log(65535) + 1e-12, 1e6], np.float32))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, np.array([16, 16, 65535, 65535], np.float32))
    assert from_log_cost(math.log(65535)) <= COST_MAX


def test_float_dtypes_are_kept_and_integers_become_float64():
    assert to_log_cost(np.array([20, 30], np.float32)).dtype == np.float32
    assert to_log_cost(np.array([20, 30], np.uint16)).dtype == np.float64


def test_valid_cost_mask_rejects_non_positive_non_finite_and_absurd_costs():
    cost = [np.nan, np.inf, -np.inf, -3.0, 0.0, 1e-3, 16, 70000, COST_REJECT_ABOVE, 1.1e6]
    np.testing.assert_array_equal(
        valid_cost_mask(cost), [False, False, False, False, False, True, True, True, True, False]
    )


@pytest.mark.parametrize("pattern", [r"\b65535\b", r"\bCOST_(MIN|MAX)\s*="])
def test_no_other_module_restates_the_cost_range(pattern):
    """One cost transform: everything else imports the range from mollsvc.costs."""
    root = pathlib.Path(mollsvc.__file__).parent
    offenders = [
        str(path.relative_to(root))
        for path in root.rglob("*.py")
        if path.name != "costs.py" and re.search(pattern, path.read_text(encoding="utf-8"))
    ]
    assert offenders == [], f"import the cost range from mollsvc.costs instead: {offenders}"
