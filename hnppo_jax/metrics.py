"""Continual-learning metrics (paper section 4.2), plain NumPy on a success matrix.

``R[i, j]`` = success rate on task j after training task i (i, j in 0..N-1):

- accuracy A: mean of the lower triangle including the diagonal (i >= j);
- forward transfer FT: mean of the strict upper triangle (i < j); defined as 0.0 for N = 1 (no such entry);
- backward transfer BWT: mean over i > j of R[i, j] - R[j, j]; 0.0 for N = 1;
- BWT+ = max(0, BWT); remembering REM = 1 - |min(BWT, 0)|.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

METRIC_NAMES = ("accuracy", "forward_transfer", "backward_transfer", "bwt_plus", "remembering")


def _validate(R) -> np.ndarray:
    try:
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cl_metrics: success matrix is not numeric: {exc}") from None
    if R.ndim != 2:
        raise ValueError(f"cl_metrics: success matrix must be 2-D, got shape {R.shape}")
    if R.size == 0:
        raise ValueError("cl_metrics: success matrix is empty")
    if R.shape[0] != R.shape[1]:
        raise ValueError(f"cl_metrics: success matrix must be square (N x N), got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("cl_metrics: success matrix has non-finite entries")
    if np.any(R < 0.0) or np.any(R > 1.0):
        raise ValueError(f"cl_metrics: success rates must lie in [0, 1], got min {R.min()} max {R.max()}")
    return R


def cl_metrics(R) -> dict[str, float]:
    """A, FT, BWT, BWT+, REM of one N x N success matrix, as plain Python floats."""
    R = _validate(R)
    n = R.shape[0]
    lower = R[np.tril_indices(n)]
    accuracy = float(np.mean(lower))
    if n == 1:
        forward, backward = 0.0, 0.0
    else:
        forward = float(np.mean(R[np.triu_indices(n, k=1)]))
        rows, cols = np.tril_indices(n, k=-1)
        backward = float(np.mean(R[rows, cols] - R[cols, cols]))
    return {
        "accuracy": accuracy,
        "forward_transfer": forward,
        "backward_transfer": backward,
        "bwt_plus": float(max(0.0, backward)),
        "remembering": float(1.0 - abs(min(backward, 0.0))),
    }


def aggregate_metrics(per_seed: Sequence[dict[str, float]]) -> dict:
    """Mean and SEM (np.std with ddof 0, over sqrt(n)) of each metric over seeds.

    Returns ``{"mean": {name: float}, "sem": {name: float}, "per_seed": [dict, ...]}``. Every dict must
    have the same keys.
    """
    per_seed = list(per_seed)
    if not per_seed:
        raise ValueError("aggregate_metrics: need at least one per-seed metrics dict")
    keys = list(per_seed[0])
    for i, d in enumerate(per_seed):
        if list(d) != keys and set(d) != set(keys):
            raise ValueError(f"aggregate_metrics: seed {i} has keys {sorted(d)}, expected {sorted(keys)}")
    n = len(per_seed)
    mean, sem = {}, {}
    for k in keys:
        values = np.asarray([float(d[k]) for d in per_seed], dtype=np.float64)
        mean[k] = float(np.mean(values))
        sem[k] = float(np.std(values, ddof=0) / np.sqrt(n))
    return {"mean": mean, "sem": sem, "per_seed": [dict(d) for d in per_seed]}


def own_agent_matrix(R) -> np.ndarray:
    """The success matrix of a new-agent-per-task method (``ppo``, ``hnppo-fresh``) read as "each earlier
    task scored with the agent trained on it", from the matrix read as "every task scored with the current
    agent" (the paper's reading): ``R_own[i, j] = R[j, j]`` for j < i, ``R[i, j]`` otherwise.

    Why it is derivable: evaluation is deterministic (fixed held-out worlds, the mean action), so the agent
    trained on task j scores on task j later exactly what it scored when task j ended, its diagonal entry.
    Under this reading such a method cannot forget (BWT 0, REM 1) by construction."""
    R = _validate(R)
    own = R.copy()
    rows, cols = np.tril_indices(R.shape[0], k=-1)
    own[rows, cols] = R[cols, cols]
    return own


def interval_estimates(values: Sequence[float], reps: int = 2000, seed: int = 0) -> dict:
    """The interquartile mean of per-seed ``values`` with its 95% stratified-bootstrap interval (rliable,
    Agarwal et al., NeurIPS 2021, "Deep RL at the Edge of the Statistical Precipice": with few seeds a
    mean +- SEM hides how wide the uncertainty is), and the mean +- SEM beside them. Deterministic: the
    bootstrap draws from ``seed``, whatever numpy's global generator holds, and leaves that generator as it
    was. Returns ``{"iqm", "low", "high", "mean", "sem", "n"}``.

    Why the global generator is seeded here: rliable 1.2's ``StratifiedBootstrap.update_indices`` draws its
    resamples with ``np.random.choice`` and ignores the ``random_state`` it is given, so the interval
    otherwise depends on whatever ran before in the process (a CI run's report test read 0.981 where an
    isolated run read 0.978)."""
    import warnings

    from rliable import library as rly
    from rliable import metrics as rly_metrics

    scores = np.asarray([float(v) for v in values], np.float64).reshape(-1, 1)  # [runs, one task]
    if scores.size == 0 or not np.all(np.isfinite(scores)):
        raise ValueError(f"interval_estimates needs finite per-seed values, got {list(values)!r}")
    outside = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch warns that RandomState will be replaced; it is what rliable takes
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = rly.get_interval_estimates(
                {"x": scores}, lambda x: np.array([rly_metrics.aggregate_iqm(x)]), reps=reps,
                random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(outside)
    return {"iqm": float(point["x"][0]), "low": float(ci["x"][0][0]), "high": float(ci["x"][1][0]),
            "mean": float(scores.mean()), "sem": float(scores.std(ddof=0) / np.sqrt(scores.shape[0])),
            "n": int(scores.shape[0])}


def paired_difference(left: dict, right: dict, reps: int = 2000, seed: int = 0) -> dict:
    """Two configurations compared seed by seed: ``left`` and ``right`` map each seed to a per-seed value
    (A, say) on the same seeds, and the differences ``left[s] - right[s]`` get :func:`interval_estimates`.
    A seed's worlds and draws are shared by both runs, so pairing removes the seed-to-seed spread that
    separate rows carry (most of it, on the door benchmark, which lever-pull doors a seed opens at all).
    Returns the estimates plus ``"seeds"`` (sorted), ``"differences"`` and ``"separated"`` (the interval
    excludes 0)."""
    if set(left) != set(right):
        raise ValueError(f"paired_difference needs the same seeds on both sides: only left {sorted(set(left) - set(right))},"
                         f" only right {sorted(set(right) - set(left))}")
    if len(left) < 2:
        raise ValueError(f"paired_difference needs at least two shared seeds, got {sorted(left)}")
    seeds = sorted(left)
    diffs = [float(left[s]) - float(right[s]) for s in seeds]
    est = interval_estimates(diffs, reps=reps, seed=seed)
    return {**est, "seeds": seeds, "differences": diffs, "separated": bool(est["low"] > 0 or est["high"] < 0)}
