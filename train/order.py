"""The order of training samples: which kind each sample of a global batch is, which item, and which rank
builds it. Pure functions of (seed, step, data-order state), numpy only (the run's config imports `Mix`).

How the order is deterministic. A global batch is a pure function of (seed, step, data-order state): the
kinds of its samples are drawn i.i.d. from the mix by a generator seeded by (seed, step); the n-th item of a
kind is `perm_epoch[n % size]` with `perm_epoch` a permutation seeded by (seed, kind, epoch = n // size)
(`OrderState`, saved in checkpoints); each sample's own randomness (the chain-of-thought coin, augmentation
offsets) comes from a generator seeded by (seed, step, position in the global batch). Nothing depends on the
rank or the world size: every rank builds the same global batch and keeps its contiguous slice (`shard`),
so a 2-process run sees exactly the samples of a 1-process run with the same global batch.

Why batches mix tasks. The paper samples tasks 6:4 navigation:manipulation; we draw each sample's kind
independently, so one batch holds navigation, manipulation and VQA samples together, and the model masks
its losses per sample (`task_is_nav`, `is_vqa`, `has_action` and the per-task action-dim weights). Mixed
batches keep every optimiser step's gradient an unbiased estimate of the whole mix (task-homogeneous batches
make the update alternate between tasks, which the per-module learning rates and AdamW's moments then
chase), and keep the batch size per task free of the world size.
"""

from dataclasses import dataclass, fields

import numpy as np

from onevla.errors import ConfigError
from onevla.sim import contracts as C

# What one training sample is: a manipulation frame, a navigation frame, a VQA row (train/data.py).
VQA = "vqa"
KINDS = (C.TASK_MANI, C.TASK_NAVI, VQA)
SPLITS = ("train", "val")
# Fixed small ints that stand for names in seeds (SeedSequence takes tuples of non-negative ints).
KIND_IDS = {C.TASK_MANI: 0, C.TASK_NAVI: 1, VQA: 2}
# One stream tag per use, so that no two generators share a seed by accident.
STREAM_VAL, STREAM_KINDS, STREAM_ORDER, STREAM_SAMPLE = 1, 2, 3, 4


def seeded_rng(*ints: int) -> np.random.Generator:
    """A generator seeded by a tuple of non-negative ints (seed, stream tag, step, ...)."""
    if any(int(i) < 0 for i in ints):
        raise ConfigError(f"seeds must be non-negative integers; got {ints}")
    return np.random.default_rng([int(i) for i in ints])


def check_choice(name: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ConfigError(f"{name} must be one of {', '.join(valid)}; got {value!r}")


# --- the mix of kinds ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Mix:
    """Sampling weights per kind (relative; renormalised over the kinds with a positive weight)."""

    mani: float = 0.0  # manipulation frames
    navi: float = 0.0  # navigation frames
    vqa: float = 0.0  # VQA rows

    def __post_init__(self):
        weights = self.weights()
        if any(not np.isfinite(w) or w < 0 for w in weights.values()) or not any(weights.values()):
            raise ConfigError(f"mix weights must be finite, >= 0 and at least one > 0; got {weights}")

    def weights(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


def draw_kinds(seed: int, step: int, batch_size: int, mix: Mix, available: dict[str, int]) -> list[str]:
    """The kinds of the `batch_size` samples of global batch `step`: i.i.d. by the mix's weights, from a
    generator seeded by (seed, step) only (not by rank or world size). A kind with a positive weight but
    no items (`available` counts items per kind) is a ConfigError."""
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1; got {batch_size}")
    weights = mix.weights()
    absent = [k for k, w in weights.items() if w > 0 and available.get(k, 0) <= 0]
    if absent:
        raise ConfigError(
            f"the mix gives weight to kind(s) {absent} but the data has no such items (items per kind: "
            f"{ {k: available.get(k, 0) for k in KINDS} }); set their weight to 0 or add datasets"
        )
    kinds = [k for k in KINDS if weights[k] > 0]
    p = np.array([weights[k] for k in kinds])
    drawn = seeded_rng(seed, STREAM_KINDS, step).choice(len(kinds), size=batch_size, p=p / p.sum())
    return [kinds[i] for i in drawn]


# --- the data order -----------------------------------------------------------------------------------------
class OrderState:
    """The data-order state of one split (the trainer keeps one for "train"), saved in checkpoints for an
    exact resume: per kind, how many items have been drawn so far.

    The n-th drawn item of a kind is perm(epoch = n // size)[n % size], perm a permutation of range(size)
    seeded by (seed, kind, epoch): without replacement within an epoch, deterministic in (seed, epoch)."""

    def __init__(self, seed: int, sizes: dict[str, int]):
        unknown = set(sizes) - set(KINDS)
        if unknown:
            raise ConfigError(f"OrderState kinds must be among {', '.join(KINDS)}; got {sorted(unknown)}")
        self.seed = int(seed)
        self.sizes = {k: int(v) for k, v in sizes.items()}
        self.taken = dict.fromkeys(self.sizes, 0)
        self._perm: dict[str, tuple[int, np.ndarray]] = {}  # kind -> (epoch, (size,) permutation)

    def take(self, kind: str) -> int:
        """The next item index of `kind`; advances its counter."""
        check_choice("kind", kind, tuple(self.sizes))
        size = self.sizes[kind]
        if size <= 0:
            raise ConfigError(f"kind {kind!r} has no items to draw")
        n = self.taken[kind]
        epoch = n // size
        if kind not in self._perm or self._perm[kind][0] != epoch:
            perm = seeded_rng(self.seed, STREAM_ORDER, KIND_IDS[kind], epoch).permutation(size)  # (size,)
            self._perm[kind] = (epoch, perm)
        self.taken[kind] = n + 1
        return int(self._perm[kind][1][n % size])

    def state_dict(self) -> dict:
        return {"seed": self.seed, "sizes": dict(self.sizes), "taken": dict(self.taken)}

    def load_state_dict(self, d: dict) -> None:
        seed, sizes, taken = d.get("seed"), d.get("sizes"), d.get("taken", {})
        if seed != self.seed or sizes != self.sizes or set(taken) != set(self.sizes):
            raise ConfigError(
                f"data-order state does not match this data: saved seed {seed} sizes {sizes} (kinds "
                f"{sorted(taken)}), now seed {self.seed} sizes {self.sizes}; resume with the same data, seed"
            )
        self.taken = {k: int(v) for k, v in d["taken"].items()}


# --- global batches -----------------------------------------------------------------------------------------
def global_batch(
    data,
    order: OrderState,
    seed: int,
    step: int,
    batch_size: int,
    mix: Mix,
    cot_prob: float = 0.0,
    augment_px: int = 0,
    augment_colour: float = 0.0,
    positions: range | None = None,
) -> list:
    """The training batch of global step `step` from `data` (a `TrainData`; advances `order` by the whole
    batch), or only the samples
    at `positions` of it: every rank draws the same kinds and items and builds just its own contiguous
    share (`shard_range`), so no rank decodes another's images.

    Kinds from `draw_kinds(seed, step)`, items from `order.take` in batch order; sample i's randomness (a
    coin with probability `cot_prob` for carrying the chain of thought, for "mani"/"navi", then the
    augmentation offsets and colour factors) from a generator seeded by (seed, step, i)."""
    if not 0.0 <= cot_prob <= 1.0:
        raise ConfigError(f"cot_prob must be in [0, 1]; got {cot_prob}")
    sizes = data.sizes("train")
    if {k: order.sizes.get(k, 0) for k in KINDS} != sizes:
        raise ConfigError(f"the order state's sizes {order.sizes} are not the data's train sizes {sizes}")
    kinds = draw_kinds(seed, step, batch_size, mix, sizes)
    wanted = range(batch_size) if positions is None else positions
    samples = []
    for i, kind in enumerate(kinds):
        item = order.take(kind)
        if i not in wanted:
            continue
        rng = seeded_rng(seed, STREAM_SAMPLE, step, i)
        with_text = kind != VQA and bool(rng.random() < cot_prob)
        samples.append(data.sample("train", kind, item, rng, with_text=with_text, augment_px=augment_px,
                                   augment_colour=augment_colour))  # fmt: skip
    return samples


def shard_range(batch_size: int, rank: int, world: int) -> range:
    """Positions of rank `rank`'s contiguous equal share of a global batch of `world` ranks."""
    if world < 1 or not 0 <= rank < world:
        raise ConfigError(f"need world >= 1 and 0 <= rank < world; got rank {rank}, world {world}")
    if batch_size % world:
        raise ConfigError(f"batch size {batch_size} is not divisible by world size {world}")
    per = batch_size // world
    return range(rank * per, (rank + 1) * per)


def shard(samples: list, rank: int, world: int) -> list:
    """Rank `rank`'s contiguous equal slice of a list (a global batch, or a rank's share of it)."""
    part = shard_range(len(samples), rank, world)
    return samples[part.start : part.stop]
