"""Continual-learning metrics on hand-made matrices; aggregation over seeds; bad inputs."""

import numpy as np
import pytest

from hnppo_jax.metrics import METRIC_NAMES, aggregate_metrics, cl_metrics


def test_two_task_example():
    m = cl_metrics([[1.0, 0.0], [0.5, 1.0]])
    assert m["accuracy"] == pytest.approx((1.0 + 0.5 + 1.0) / 3)
    assert m["forward_transfer"] == pytest.approx(0.0)
    assert m["backward_transfer"] == pytest.approx(-0.5)
    assert m["bwt_plus"] == 0.0
    assert m["remembering"] == pytest.approx(0.5)
    assert all(type(v) is float for v in m.values())
    assert tuple(m) == METRIC_NAMES


def test_three_task_example_positive_bwt():
    R = np.array([[0.2, 0.4, 0.1],
                  [0.6, 0.5, 0.3],
                  [0.5, 0.7, 0.9]])
    m = cl_metrics(R)
    assert m["accuracy"] == pytest.approx((0.2 + 0.6 + 0.5 + 0.5 + 0.7 + 0.9) / 6)
    assert m["forward_transfer"] == pytest.approx((0.4 + 0.1 + 0.3) / 3)
    bwt = ((0.6 - 0.2) + (0.5 - 0.2) + (0.7 - 0.5)) / 3
    assert m["backward_transfer"] == pytest.approx(bwt)
    assert m["bwt_plus"] == pytest.approx(bwt)
    assert m["remembering"] == pytest.approx(1.0)


def test_single_task():
    m = cl_metrics([[0.7]])
    assert m == {"accuracy": pytest.approx(0.7), "forward_transfer": 0.0, "backward_transfer": 0.0,
                 "bwt_plus": 0.0, "remembering": 1.0}


@pytest.mark.parametrize("bad,match", [
    ([[1.0, 0.0, 0.0], [0.5, 1.0, 0.0]], "square"),
    ([1.0, 0.5], "2-D"),
    (np.zeros((0, 0)), "empty"),
    ([[1.0, np.nan], [0.5, 1.0]], "non-finite"),
    ([[1.2, 0.0], [0.5, 1.0]], r"\[0, 1\]"),
    ([[1.0, -0.1], [0.5, 1.0]], r"\[0, 1\]"),
    ([["a", "b"], ["c", "d"]], "numeric"),
])
def test_bad_inputs(bad, match):
    with pytest.raises(ValueError, match=match):
        cl_metrics(bad)


def test_aggregate_mean_and_sem():
    per_seed = [cl_metrics([[1.0, 0.0], [0.5, 1.0]]), cl_metrics([[0.8, 0.2], [0.8, 0.6]]),
                cl_metrics([[0.4, 0.1], [0.4, 0.9]])]
    agg = aggregate_metrics(per_seed)
    for k in METRIC_NAMES:
        vals = np.array([d[k] for d in per_seed])
        assert agg["mean"][k] == pytest.approx(vals.mean())
        assert agg["sem"][k] == pytest.approx(np.std(vals, ddof=0) / np.sqrt(3))
    assert agg["sem"]["accuracy"] > 0
    assert agg["per_seed"] == per_seed
    with pytest.raises(ValueError, match="at least one"):
        aggregate_metrics([])
    with pytest.raises(ValueError, match="keys"):
        aggregate_metrics([{"accuracy": 1.0}, {"remembering": 1.0}])


def test_paired_difference_pairs_seeds_and_says_when_the_interval_excludes_zero():
    from hnppo_jax.metrics import interval_estimates, paired_difference

    left = {1300: 0.6, 1400: 0.7, 1500: 0.99}
    right = {1500: 0.98, 1300: 0.9, 1400: 0.8}  # another order: pairing is by seed, not by position
    d = paired_difference(left, right)
    assert d["seeds"] == [1300, 1400, 1500]
    assert d["differences"] == pytest.approx([-0.3, -0.1, 0.01])
    assert {k: d[k] for k in ("iqm", "low", "high", "mean", "sem", "n")} == interval_estimates(d["differences"])
    assert d["low"] < 0 < d["high"] and not d["separated"]  # one seed the other way: not separated
    ahead = paired_difference({1: 0.9, 2: 0.8, 3: 0.95}, {1: 0.5, 2: 0.6, 3: 0.7})
    assert ahead["separated"] and ahead["low"] > 0
    assert paired_difference({1: 0.5, 2: 0.6}, {1: 0.9, 2: 0.8})["separated"]  # behind counts too
    with pytest.raises(ValueError, match="only left \\[3\\], only right \\[4\\]"):
        paired_difference({1: 0.5, 2: 0.5, 3: 0.5}, {1: 0.5, 2: 0.5, 4: 0.5})
    with pytest.raises(ValueError, match="at least two shared seeds"):
        paired_difference({1: 0.5}, {1: 0.4})
    with pytest.raises(ValueError, match="finite"):
        paired_difference({1: 0.5, 2: float("nan")}, {1: 0.4, 2: 0.4})
