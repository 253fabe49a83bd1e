"""The action (and state) normaliser, built from datasets' `meta/stats.json` and saved with the model.

Actions: the manipulation deltas are mapped affinely from [q01, q99] to [-1, 1] *without
clipping*, so normalise then unnormalise is the identity on every value; the policy clips unnormalised
actions to the action bounds. The navigation one-hot and the gripper command are left as they are (they are
already in [0, 1] and [-1, 1]). A dimension whose q01 and q99 coincide (no spread in the data) gets a half
range of `EPS_RANGE` instead of a division by zero: values equal to the data's one value map to 0.

State: z-scored with each dimension's mean and std (std floored at `EPS_STD`), so a dimension that is
constant in the data (navigation's zeros, say) maps to 0 rather than blowing up.

Several datasets (manipulation and navigation) merge per dimension: each action dim takes its stats from
the datasets of the task that owns the dim (q01 the smallest, q99 the largest of theirs); the state from all
datasets, frame-weighted.
"""

import hashlib
import json
from pathlib import Path

import numpy as np

from onevla.errors import CheckpointError, DataError
from onevla.model.config import TASK_MANI, TASK_NAVI, TASKS, read_checkpoint_json

STATS_FILE = "normalizer.json"  # in a checkpoint directory
EPS_RANGE = 1e-4  # half range floor of a normalised action dim  [action units]
EPS_STD = 1e-3  # std floor of a state dim  [state units]


class Normalizer:
    """Affine maps for actions and states: `normalize_action(unnormalize_action(x)) == x`."""

    def __init__(self, action_low, action_high, delta_dims, state_mean, state_std):
        self.action_low = np.asarray(action_low, np.float64)  # (A,) q01 of the delta dims (others unused)
        self.action_high = np.asarray(action_high, np.float64)  # (A,) q99
        self.delta_dims = tuple(int(d) for d in delta_dims)
        self.state_mean = np.asarray(state_mean, np.float64)  # (S,)
        self.state_std = np.asarray(state_std, np.float64)  # (S,)
        for name in ("action_low", "action_high", "state_mean", "state_std"):
            if getattr(self, name).ndim != 1:
                raise DataError(
                    f"normaliser {name} must be one value per dim; got shape {getattr(self, name).shape}"
                )
            if not np.all(np.isfinite(getattr(self, name))):
                raise DataError(f"normaliser {name} has non-finite values: {getattr(self, name)}")
        if self.action_low.shape != self.action_high.shape or self.state_mean.shape != self.state_std.shape:
            raise DataError(
                "normaliser action_low and action_high must have one value per action dim each, state_mean "
                f"and state_std one per state dim; got {len(self.action_low)}, {len(self.action_high)}, "
                f"{len(self.state_mean)} and {len(self.state_std)} values"
            )
        if any(not 0 <= d < len(self.action_low) for d in self.delta_dims):
            raise DataError(
                f"normaliser delta_dims {self.delta_dims} must index the {len(self.action_low)} action dims"
            )
        if np.any(self.action_high[list(self.delta_dims)] < self.action_low[list(self.delta_dims)]):
            raise DataError("normaliser q99 is below q01 on some delta dim; the stats are corrupt")
        centre = (self.action_high + self.action_low) / 2
        half = np.maximum((self.action_high - self.action_low) / 2, EPS_RANGE)
        self._scale = np.ones_like(centre)
        self._offset = np.zeros_like(centre)
        idx = list(self.delta_dims)
        self._scale[idx], self._offset[idx] = half[idx], centre[idx]
        self._state_std = np.maximum(self.state_std, EPS_STD)

    # --- actions (..., A) ---------------------------------------------------------------------------------
    def normalize_action(self, action: np.ndarray) -> np.ndarray:
        return ((np.asarray(action, np.float64) - self._offset) / self._scale).astype(np.float32)

    def unnormalize_action(self, action: np.ndarray) -> np.ndarray:
        return (np.asarray(action, np.float64) * self._scale + self._offset).astype(np.float32)

    # --- state (..., S) -----------------------------------------------------------------------------------
    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        return ((np.asarray(state, np.float64) - self.state_mean) / self._state_std).astype(np.float32)

    # --- construction and files ---------------------------------------------------------------------------
    @classmethod
    def from_stats(
        cls,
        stats: list[tuple[str, dict, dict]],
        delta_dims,
        nav_dims,
        mani_dims,
        labels: list[str] | None = None,
    ) -> "Normalizer":
        """From `(task_type, action stats, state stats)`, one per dataset: task_type "navi" or "mani", the
        stats as `meta/stats.json` holds them for the action and state features (q01, q99, mean, std,
        count per dim). The caller (train/) reads them through the datasets' reader; `labels` name the
        datasets in errors (their stats files; default "dataset 0", "dataset 1", ...)."""
        if not stats:
            raise DataError("the normaliser needs the stats of at least one dataset")
        labels = list(labels) if labels is not None else [f"dataset {i}" for i in range(len(stats))]
        if len(labels) != len(stats):
            raise DataError(f"from_stats got {len(labels)} labels for the stats of {len(stats)} datasets")
        for label, (task, *pair) in zip(labels, stats, strict=True):
            if task not in TASKS:
                raise DataError(f"{label}: the task type must be 'navi' or 'mani'; got {task!r}")
            for what, s in zip(("action", "state"), pair, strict=True):
                for stat in ("q01", "q99", "mean", "std", "count"):
                    if stat not in s:
                        raise DataError(
                            f"{label}: the {what} stats lack {stat!r} (q01, q99, mean, std, count)"
                        )
                    try:
                        finite = np.all(np.isfinite(np.asarray(s[stat], float)))
                    except (TypeError, ValueError):
                        finite = False
                    if not finite:
                        raise DataError(f"{label}: the {what} stats {stat} are not finite numbers: {s[stat]}")
        # Every dataset must describe the same action and state vectors.
        for what, index, stat in (("action", 1, "q01"), ("action", 1, "q99"), ("state", 2, "mean"),
                                  ("state", 2, "std")):  # fmt: skip
            dims = [np.asarray(entry[index][stat]).shape for entry in stats]
            if any(d != dims[0] or len(d) != 1 for d in dims):
                given = ", ".join(f"{label} {d}" for label, d in zip(labels, dims, strict=True))
                raise DataError(
                    f"the {what} stats {stat} must be one value per dim, alike in every dataset: {given}"
                )
        if max(delta_dims) >= len(stats[0][1]["q01"]):
            raise DataError(
                f"{labels[0]}: the action stats have {len(stats[0][1]['q01'])} dims; the model's delta dims "
                f"{tuple(delta_dims)} need at least {max(delta_dims) + 1}"
            )
        action_dim = len(stats[0][1]["q01"])
        low, high = np.zeros(action_dim), np.zeros(action_dim)
        owners = {d: TASK_NAVI for d in nav_dims} | {d: TASK_MANI for d in mani_dims}
        for d in delta_dims:
            own = [a for task, a, _ in stats if task == owners.get(d)]
            if not own:  # no dataset of that task: the dim is never supervised, any finite map will do
                low[d], high[d] = -1.0, 1.0
                continue
            low[d] = min(float(np.asarray(a["q01"])[d]) for a in own)
            high[d] = max(float(np.asarray(a["q99"])[d]) for a in own)
        # State: frame-weighted mean and pooled variance across datasets.
        counts = np.array([float(np.asarray(s["count"]).ravel()[0]) for _, _, s in stats])
        means = np.stack([np.asarray(s["mean"], float) for _, _, s in stats])
        stds = np.stack([np.asarray(s["std"], float) for _, _, s in stats])
        w = counts[:, None] / counts.sum()
        mean = (w * means).sum(0)
        var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
        return cls(low, high, delta_dims, mean, np.sqrt(var))

    def to_dict(self) -> dict:
        return {
            "action_low": self.action_low.tolist(),
            "action_high": self.action_high.tolist(),
            "delta_dims": list(self.delta_dims),
            "state_mean": self.state_mean.tolist(),
            "state_std": self.state_std.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        missing = {"action_low", "action_high", "delta_dims", "state_mean", "state_std"} - set(d)
        if missing:
            raise DataError(f"normaliser stats lack {sorted(missing)}")
        for name in ("action_low", "action_high", "state_mean", "state_std", "delta_dims"):
            kind = int if name == "delta_dims" else int | float
            value = d[name]
            if not isinstance(value, list) or any(
                isinstance(v, bool) or not isinstance(v, kind) for v in value
            ):
                expected = "a list of ints" if name == "delta_dims" else "a list of numbers, one per dim"
                raise DataError(f"normaliser {name} must be {expected}; got {value!r}")
        return cls(d["action_low"], d["action_high"], d["delta_dims"], d["state_mean"], d["state_std"])

    def save(self, directory: Path) -> None:
        (Path(directory) / STATS_FILE).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, directory: Path) -> "Normalizer":
        """The normaliser a checkpoint saved: a DataError when `normalizer.json` is missing, a CheckpointError
        naming it when it is not valid JSON or its stats are mistyped or not finite."""
        path = Path(directory) / STATS_FILE
        if not path.is_file():
            raise DataError(f"{path} is missing: a checkpoint carries its normalisation stats")
        values = read_checkpoint_json(path)
        try:
            return cls.from_dict(values)
        except DataError as e:
            raise CheckpointError(f"{path}: {e}") from e

    def fingerprint(self) -> str:
        """A short hash of the stats, for eval summaries."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]
