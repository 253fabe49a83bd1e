"""Feature statistics of a dataset: per episode when it is written, aggregated over episodes for stats.json.

Follows LeRobot v3 (`lerobot/datasets/compute_stats.py`):
- Numeric features: per dimension over the episode's frames, `min max mean std count q01 q10 q50 q90 q99`,
  each an array of the feature's shape (`(1,)` for a scalar feature); `count` is `[T]`.
- Images: per channel over every pixel of every frame, values scaled to [0, 1], shape `(3, 1, 1)`; `count`
  is the number of frames. (LeRobot samples about 100 frames per episode and downsamples images over
  300 px; ours are small, so we use every frame and every pixel, and compute the quantiles exactly from
  the 256-bin histogram of the uint8 values.)
- Strings have no stats.
- Per-episode quantiles are exact (`numpy.quantile`, linear interpolation); LeRobot approximates them
  with 5000-bin histograms.
- `aggregate`: `count`, `min`, `max` and `mean` exactly, `std` by pooling the variances (the parallel
  algorithm: E[var] + Var[mean], weighted by counts), exact up to rounding. Quantiles are the
  count-weighted mean of the episodes' quantiles: LeRobot's approximation (a quantile of a mixture is not
  the mean of the quantiles), good enough for normalisation bounds.

Stats are float64 arrays in memory (count int64) and nested lists in JSON (`to_json`, `from_json`).
"""

import numpy as np

from onevla.sim.data.schema import STAT_NAMES

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's DEFAULT_QUANTILES
IMAGE_STATS_SHAPE = (3, 1, 1)  # LeRobot's per-channel image stats (C, 1, 1)
_NON_NUMERIC = ("string",)


def has_stats(feature: dict) -> bool:
    """Whether a feature of info.json carries statistics (numeric and image features do, strings not)."""
    return feature["dtype"] not in _NON_NUMERIC


def expected_shape(feature: dict) -> tuple[int, ...]:
    """Shape of each stat array of a feature (other than `count`, which is (1,))."""
    return IMAGE_STATS_SHAPE if feature["dtype"] in ("image", "video") else tuple(feature["shape"])


def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one numeric feature over an episode.  values: (T,) or (T, n)  ->  each stat (n,) or (1,)."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(len(x), -1)  # (T, n)
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)  # (5, n)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": _exact_zero(x.std(axis=0), x.min(axis=0), x.max(axis=0)),  # population std, as LeRobot
        "count": np.array([len(x)], dtype=np.int64),
    }
    stats.update({name: qs[i] for i, name in enumerate(QUANTILES)})
    return {k: stats[k] for k in STAT_NAMES}


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of an episode's images, values in [0, 1].  images: (T, H, W, 3) uint8 -> (3, 1, 1).

    Exact, from one 256-bin histogram per channel (a bincount per channel: about 10 ms for 120 frames of
    112 x 112)."""
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"image_stats needs (T, H, W, 3) uint8 images; got {images.dtype} {images.shape}")
    hist = np.stack([np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)])  # (C, 256) counts
    levels = np.arange(256) / 255.0
    n = hist[0].sum()
    mean = hist @ levels / n  # (C,)
    var = (hist * (levels[None, :] - mean[:, None]) ** 2).sum(axis=1) / n
    cum = np.cumsum(hist, axis=1)  # (C, 256)
    lo = np.array([levels[np.flatnonzero(h)[0]] for h in hist])
    hi = np.array([levels[np.flatnonzero(h)[-1]] for h in hist])
    stats = {
        "min": lo,
        "max": hi,
        "mean": mean,
        "std": _exact_zero(np.sqrt(var), lo, hi),
        "count": np.array([len(images)], dtype=np.int64),
    }
    for name, q in QUANTILES.items():
        stats[name] = np.array([_hist_quantile(c, levels, n, q) for c in cum])
    return {k: (v if k == "count" else v.reshape(IMAGE_STATS_SHAPE)) for k, v in stats.items()}


def _exact_zero(std: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """std of a constant dimension is 0 exactly (the mean's rounding would leave about 1e-17); the
    normaliser's epsilon guard then sees a clean zero."""
    return np.where(lo == hi, 0.0, std)


def _hist_quantile(cum: np.ndarray, levels: np.ndarray, n: int, q: float) -> float:
    """numpy.quantile's linear interpolation on sorted data given as a cumulative histogram."""
    pos = q * (n - 1)
    lo, frac = int(np.floor(pos)), pos - np.floor(pos)
    # The value at sorted rank k is the first level whose cumulative count exceeds k.
    v_lo = levels[np.searchsorted(cum, lo, side="right")]
    v_hi = levels[np.searchsorted(cum, min(lo + 1, n - 1), side="right")]
    return float(v_lo + frac * (v_hi - v_lo))


def aggregate(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats from episodes' stats (see the module docstring for what is exact)."""
    keys = sorted({key for stats in stats_list for key in stats})
    return {key: _aggregate_feature([s[key] for s in stats_list if key in s]) for key in keys}


def _aggregate_feature(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    counts = np.array([int(s["count"][0]) for s in stats], dtype=np.int64)  # (E,)
    total = int(counts.sum())
    means = np.stack([np.asarray(s["mean"], np.float64) for s in stats])  # (E, ...)
    w = (counts / total).reshape(-1, *([1] * (means.ndim - 1)))  # (E, 1, ...) count weights
    mean = (w * means).sum(axis=0)
    variances = np.stack([np.asarray(s["std"], np.float64) ** 2 for s in stats])
    var = (w * (variances + (means - mean) ** 2)).sum(axis=0)
    lo = np.min(np.stack([s["min"] for s in stats]), axis=0).astype(np.float64)
    hi = np.max(np.stack([s["max"] for s in stats]), axis=0).astype(np.float64)
    out = {
        "min": lo,
        "max": hi,
        "mean": mean,
        "std": _exact_zero(np.sqrt(var), lo, hi),
        "count": np.array([total], dtype=np.int64),
    }
    for name in QUANTILES:
        out[name] = (w * np.stack([np.asarray(s[name], np.float64) for s in stats])).sum(axis=0)
    return {k: out[k] for k in STAT_NAMES}


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    """Nested lists, as LeRobot writes stats.json."""
    return {key: {name: np.asarray(v).tolist() for name, v in s.items()} for key, s in stats.items()}


def from_json(stats: dict[str, dict[str, list]]) -> dict[str, dict[str, np.ndarray]]:
    """Numpy arrays again (float64; count int64)."""
    return {
        key: {name: np.asarray(v, dtype=np.int64 if name == "count" else np.float64) for name, v in s.items()}
        for key, s in stats.items()
    }
