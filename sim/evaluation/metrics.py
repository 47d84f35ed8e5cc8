"""Pure numpy metrics of the paper's Results section (Noh et al., Sec. "Results").

Every function takes plain arrays (time ``t`` in seconds, estimates and truth as
``(N, 2)`` east/north metres, error norms ``(N,)``, singularity scores ``(N,)``,
covariances ``(N, 2, 2)``) and returns numbers; no I/O, no randomness.

* Table I: :func:`error_stats` (RMSE, standard deviation and max of the error norm).
* Table II: :func:`spearman` (error vs singularity score) and :func:`split_rmse`
  (nominal vs singular RMSE, singular meaning ``s < 0.33``).
* Figs. 6-7: :func:`dropout_event` -- baseline = mean error over the 5 s before the
  dropout, peak error over the dropout and the second after it (the error can jump
  when consensus resumes), recovery time = time from the end of the dropout (when
  consensus resumes) until the error is back within 1.1x the baseline *and stays there
  for 1 s* (a single sample below the line is noise, not a recovery).
* Not in the paper: :func:`pcrlb_ratio` (RMSE / sqrt(trace(PCRLB))) and :func:`nees`
  with :func:`chi2_bounds` (is a filter overconfident during and after a dropout?).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

#: Table II's threshold: samples with a singularity score below it are "singular".
SINGULAR_THRESHOLD = 0.33
#: Dropout baseline window (s before the dropout starts), per the paper.
BASELINE_WINDOW_S = 5.0
#: Recovered = error back within this factor of the baseline, per the paper.
RECOVERY_FACTOR = 1.1
#: ... and staying there this long (s): the first sample below the line is not enough.
RECOVERY_HOLD_S = 1.0
#: The peak is taken over the dropout and this long after it (s).
PEAK_AFTER_S = 1.0


def position_errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean error norms ``|est - truth|`` per sample, ``(N, 2) -> (N,)``."""
    d = np.asarray(est, dtype=float) - np.asarray(truth, dtype=float)
    if d.ndim != 2 or d.shape[1] != 2:
        raise ValueError(f"expected (N, 2) arrays, got {d.shape}")
    return np.hypot(d[:, 0], d[:, 1])


def rmse(err: np.ndarray) -> float:
    """Root mean squared error of error norms (NaN when empty)."""
    e = np.asarray(err, dtype=float)
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


@dataclass(frozen=True)
class ErrorStats:
    """One row of the paper's Table I."""

    rmse: float
    std: float
    max: float
    n: int

    def as_dict(self) -> dict:
        return asdict(self)


def error_stats(err: np.ndarray) -> ErrorStats:
    """Table I: RMSE, standard deviation (population) and maximum of the error norms.

    The paper's numbers satisfy ``RMSE^2 ~= mean^2 + std^2`` (e.g. Bayes: 1.590,
    1.135 -> mean 1.11), i.e. the std is that of the error norm, which is what is
    computed here.
    """
    e = np.asarray(err, dtype=float)
    if e.size == 0:
        return ErrorStats(float("nan"), float("nan"), float("nan"), 0)
    return ErrorStats(rmse(e), float(np.std(e)), float(np.max(e)), int(e.size))


def spearman(err: np.ndarray, score: np.ndarray) -> float:
    """Table II: Spearman rank correlation of error vs singularity score.

    -1 means a lower score (closer to the singularity) always gives a larger error.
    NaN when fewer than 3 finite pairs or either series is constant.
    """
    e, s = np.asarray(err, dtype=float), np.asarray(score, dtype=float)
    ok = np.isfinite(e) & np.isfinite(s)
    e, s = e[ok], s[ok]
    if e.size < 3 or np.ptp(e) == 0 or np.ptp(s) == 0:
        return float("nan")
    return float(stats.spearmanr(e, s).statistic)


@dataclass(frozen=True)
class SplitRmse:
    """Table II's nominal / singular RMSE and how many samples each holds."""

    nominal: float
    singular: float
    n_nominal: int
    n_singular: int


def split_rmse(
    err: np.ndarray, score: np.ndarray, threshold: float = SINGULAR_THRESHOLD
) -> SplitRmse:
    """Table II: RMSE where ``score >= threshold`` (nominal) and ``< threshold`` (singular)."""
    e, s = np.asarray(err, dtype=float), np.asarray(score, dtype=float)
    sing = s < threshold
    nom = ~sing & np.isfinite(s)
    return SplitRmse(rmse(e[nom]), rmse(e[sing]), int(nom.sum()), int(sing.sum()))


@dataclass(frozen=True)
class DropoutEvent:
    """One injected dropout: consensus ignored over ``[start, start + duration)``."""

    start: float
    duration: float

    @property
    def end(self) -> float:
        return self.start + self.duration


@dataclass(frozen=True)
class DropoutMetrics:
    """The paper's per-event dropout statistics (Figs. 6-7).

    ``recovery_time`` is NaN (and ``recovered`` False) when the error does not come
    back within ``RECOVERY_FACTOR x baseline`` before ``horizon`` (the next dropout or
    the end of the data): a censored event.
    """

    start: float
    duration: float
    baseline: float
    peak: float
    ratio: float
    recovery_time: float
    recovered: bool
    #: the old reading: time to the first single sample within ``factor x baseline``
    first_below: float = float("nan")

    def as_dict(self) -> dict:
        return asdict(self)


def dropout_event(
    t: np.ndarray,
    err: np.ndarray,
    event: DropoutEvent,
    horizon: float | None = None,
    baseline_window: float = BASELINE_WINDOW_S,
    factor: float = RECOVERY_FACTOR,
    hold: float = RECOVERY_HOLD_S,
    peak_after: float = PEAK_AFTER_S,
) -> DropoutMetrics:
    """Baseline, peak, peak-to-base ratio and recovery time of one dropout.

    * baseline: mean error over ``[start - baseline_window, start)``;
    * peak: max error over ``[start, end + peak_after]`` (the dropout and the second
      after it: the first fused messages can move the estimate further away);
    * recovery time: ``t_r - end`` for the first sample ``t_r >= end`` from which the
      error stays ``<= factor * baseline`` for ``hold`` s (every sample in
      ``[t_r, t_r + hold]``, which must lie before ``horizon`` and within the data);
      0 if that is so from the moment consensus resumes. The paper does not say where
      the clock starts; the end of the dropout is used because that is when recovery
      can begin.
    """
    t, e = np.asarray(t, dtype=float), np.asarray(err, dtype=float)
    base_sel = (t >= event.start - baseline_window) & (t < event.start)
    hz = np.inf if horizon is None else horizon
    during = (t >= event.start) & (t <= event.end + peak_after + 1e-9) & (t < hz)
    nan = float("nan")
    baseline = float(np.mean(e[base_sel])) if base_sel.any() else nan
    peak = float(np.max(e[during])) if during.any() else nan
    ratio = peak / baseline if baseline > 0 else nan
    after = np.flatnonzero((t >= event.end) & (t < hz))
    recovery, recovered = nan, False
    if np.isfinite(baseline) and after.size:
        ta = t[after]
        bad = np.flatnonzero(~(e[after] <= factor * baseline))  # NaN counts as bad
        t_bad_at = np.append(ta[bad], np.inf)  # time of each bad sample, then "never"
        t_bad = t_bad_at[np.searchsorted(bad, np.arange(ta.size))]  # next bad at or after i
        eps = 1e-9
        ok = (t_bad > ta + hold + eps) & (ta + hold <= ta[-1] + eps)
        hit = np.flatnonzero(ok)
        if hit.size:
            recovery, recovered = float(ta[hit[0]] - event.end), True
        below = np.flatnonzero(e[after] <= factor * baseline)
        first = float(ta[below[0]] - event.end) if below.size else nan
    else:
        first = nan
    return DropoutMetrics(event.start, event.duration, baseline, peak, ratio, recovery,
                          recovered, first)


def dropout_events(
    t: np.ndarray, err: np.ndarray, events: Sequence[DropoutEvent]
) -> list[DropoutMetrics]:
    """:func:`dropout_event` for each event; each one's horizon is the next one's start."""
    evs = sorted(events, key=lambda ev: ev.start)
    out = []
    for i, ev in enumerate(evs):
        hz = evs[i + 1].start if i + 1 < len(evs) else None
        out.append(dropout_event(t, err, ev, horizon=hz))
    return out


def dropout_mask(t: np.ndarray, events: Sequence[DropoutEvent], after: float = 0.0) -> np.ndarray:
    """Samples inside a dropout (``after == 0``), or in the ``after`` s following one."""
    t = np.asarray(t, dtype=float)
    m = np.zeros(t.shape, dtype=bool)
    for ev in events:
        if after > 0:
            m |= (t >= ev.end) & (t < ev.end + after)
        else:
            m |= (t >= ev.start) & (t < ev.end)
    return m


def sqrt_trace(cov: np.ndarray) -> np.ndarray:
    """``sqrt(trace(P))`` per sample of ``(N, 2, 2)`` matrices: an RMSE-like bound."""
    c = np.asarray(cov, dtype=float)
    return np.sqrt(np.maximum(c[:, 0, 0] + c[:, 1, 1], 0.0))


def pcrlb_ratio(err: np.ndarray, pcrlb: np.ndarray) -> float:
    """RMSE / sqrt(mean trace(PCRLB)): 1 = efficient; values below 1 mean the bound's
    model (the filter's random-walk prior) is pessimistic for this target.

    ``pcrlb`` is the ``(N, 2, 2)`` posterior Cramer-Rao lower bound on the position
    error covariance at each sample (Tichavsky et al. recursion), so the ratio compares
    the achieved MSE with the mean bound over the same samples.
    """
    e = np.asarray(err, dtype=float)
    tr = sqrt_trace(pcrlb) ** 2
    ok = np.isfinite(e) & np.isfinite(tr)
    if not ok.any():
        return float("nan")
    bound = float(np.mean(tr[ok]))
    return rmse(e[ok]) / np.sqrt(bound) if bound > 0 else float("nan")


def nees(est: np.ndarray, truth: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e^T P^-1 e`` per sample (2 dof).

    Closed-form 2x2 inverse, vectorised; a non-positive-definite ``P`` (a collapsed
    particle cloud) gives ``inf`` -- infinitely overconfident, which is the truth.
    """
    d = np.asarray(est, dtype=float) - np.asarray(truth, dtype=float)
    c = np.asarray(cov, dtype=float)
    a, b, cc, dd = c[:, 0, 0], c[:, 0, 1], c[:, 1, 0], c[:, 1, 1]
    det = a * dd - b * cc
    x, y = d[:, 0], d[:, 1]
    q = dd * x * x - (b + cc) * x * y + a * y * y
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(det > 0, q / det, np.inf)
    return out


def chi2_bounds(n: int = 1, dof: int = 2, alpha: float = 0.05) -> tuple[float, float]:
    """Two-sided ``1 - alpha`` interval of the mean of ``n`` independent NEES samples.

    ``n * mean ~ chi2(n * dof)`` for a consistent filter. With ``n = 1``: (0.051, 7.38)
    for 2 dof at 95 %.
    """
    k = n * dof
    return float(stats.chi2.ppf(alpha / 2, k) / n), float(stats.chi2.ppf(1 - alpha / 2, k) / n)


@dataclass(frozen=True)
class NeesSummary:
    """NEES over a set of samples: its mean, and the share of samples outside the
    single-sample 95 % chi-square(2) interval (5 % for a consistent filter; far above
    the upper bound = overconfident)."""

    mean: float
    median: float
    frac_above: float
    frac_below: float
    lower: float
    upper: float
    n: int

    def as_dict(self) -> dict:
        return asdict(self)


def nees_summary(values: np.ndarray, alpha: float = 0.05) -> NeesSummary:
    """Summarise NEES samples against the chi-square(2) bounds of :func:`chi2_bounds`.

    The mean is taken over finite samples (infinite ones count as above the bound);
    samples of one run are time-correlated, so the per-sample share is the robust
    reading, the mean an indication.
    """
    v = np.asarray(values, dtype=float)
    lo, hi = chi2_bounds(1, 2, alpha)
    if v.size == 0:
        nan = float("nan")
        return NeesSummary(nan, nan, nan, nan, lo, hi, 0)
    fin = v[np.isfinite(v)]
    mean = float(np.mean(fin)) if fin.size else float("inf")
    return NeesSummary(
        mean,
        float(np.median(v)),
        float(np.mean(v > hi)),
        float(np.mean(v < lo)),
        lo,
        hi,
        int(v.size),
    )
