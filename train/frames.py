"""Decoded camera frames in training: the per-process cache of decoded images and the augmentations that
shift them and jitter their colours (numpy only; the run's config imports the cache's default size).
"""

from collections.abc import Callable

import numpy as np

from onevla.errors import ConfigError

# Decoded images kept in memory per process (`FrameCache`; TrainConfig.frame_cache_mb sets it for a run):
# a decoded camera frame is H * W * 3 bytes (37,632 at 112 px), so the demo's bridge dataset (two 112 px
# cameras, 13,106 frames of 398 episodes: 986 MB = 940 MiB) fits whole. A larger dataset trains the same,
# only decoding more often.
FRAME_CACHE_MB = 1024  # [MiB]
FRAME_CACHE_BYTES = FRAME_CACHE_MB << 20  # [bytes]


FrameKey = tuple[int, int, str]  # (dataset index in TrainData.roots, global frame index, camera)


class FrameCache:
    """Decoded camera images kept in memory up to a byte budget: without it training decodes every PNG
    again each epoch, and a navigation sample decodes up to 1 + max_history_frames (9) of them.

    Images are stored as they are first decoded until the budget is full, and kept: items come in a new
    random order each epoch, so an image is next needed about an epoch later, and evicting (least recently
    used, say) would only swap the images held at a cost; holding a share of the data, fill-and-keep hits on
    about that share of lookups. A dataset larger than the budget trains exactly as without the cache (the
    budget decides how often an image is decoded, never what a sample holds). Values are read-only
    (`flags.writeable` False), so a consumer that wrote into a cached image would fail loudly: the
    augmentation's `random_shift` returns new arrays and the processor's resize copies. One process draws its
    samples on one thread, so there is no locking; each DDP rank has its own cache, the budget is per process.

    Measured on a busy 2-core machine (indicative): drawing a demo-data manipulation sample (two 112 px
    cameras) 2.4 ms decoding against 1.2 ms cached; a 28 px navigation sample with 8 history frames 6.4 ms
    against 1.9 ms. Batches are still prepared before each step rather than beside it: with the cache a batch
    of 32 costs about 40 ms of a step of seconds, and a thread preparing the next batch earlier saved nothing
    with torch keeping both cores busy.
    """

    def __init__(self, budget_bytes: int):
        if budget_bytes < 0:
            raise ConfigError(
                f"frame_cache_bytes is the decoded-frame cache's budget in bytes, >= 0 (0: no cache); "
                f"got {budget_bytes}"
            )
        self.budget_bytes = int(budget_bytes)
        self.nbytes = 0  # [bytes] of the images held
        self.hits = self.misses = 0
        self._images: dict[FrameKey, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._images)

    def __contains__(self, key: FrameKey) -> bool:
        return key in self._images

    def get(self, key: FrameKey, decode: Callable[[], np.ndarray]) -> np.ndarray:
        """The image of `key`: the cached one, or `decode()`'s, made read-only and stored if it fits."""
        image = self._images.get(key)
        if image is not None:
            self.hits += 1
            return image
        self.misses += 1
        image = decode()
        image.flags.writeable = False
        if self.nbytes + image.nbytes <= self.budget_bytes:
            self._images[key] = image
            self.nbytes += image.nbytes
        return image

    def stats(self) -> dict[str, int | float]:
        """hits, misses (images decoded) since construction; entries and bytes held, budget_bytes, and
        hit_rate = hits / (hits + misses) (0.0 before any lookup)."""
        lookups = self.hits + self.misses
        rate = self.hits / lookups if lookups else 0.0
        return {"hits": self.hits, "misses": self.misses, "entries": len(self._images), "bytes": self.nbytes,
                "budget_bytes": self.budget_bytes, "hit_rate": rate}  # fmt: skip


def random_shift(
    image: np.ndarray, pad_px: int, rng: np.random.Generator
) -> tuple[np.ndarray, tuple[int, int]]:
    """(H, W, 3) -> ((H, W, 3), (dy, dx)): the image moved by a random integer offset (dy, dx) in
    [-pad_px, pad_px] [px] (out[y, x] = image[y - dy, x - dx], edge pixels replicated where that falls
    outside), and that offset: DrQ's random shift (Kostrikov et al. 2020), +-4 px by default
    (`augment_px`). The result is always a new, writeable array: `image` (a cached, read-only one) is only
    read."""
    dy, dx = (int(v) for v in rng.integers(-pad_px, pad_px + 1, size=2))
    h, w = image.shape[:2]
    padded = np.pad(image, ((pad_px, pad_px), (pad_px, pad_px), (0, 0)), mode="edge")
    return padded[pad_px - dy : pad_px - dy + h, pad_px - dx : pad_px - dx + w].copy(), (dy, dx)


# ITU-R BT.601 luma weights of (R, G, B): the grey an image is blended with to scale its saturation
LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def check_colour_strength(strength: float) -> None:
    """`augment_colour` must leave every factor positive: in [0, 1), 0 meaning off."""
    if not 0.0 <= strength < 1.0:
        raise ConfigError(f"augment_colour must be in [0, 1) (0: off); got {strength}")


def colour_factors(strength: float, rng: np.random.Generator) -> np.ndarray:
    """(brightness, contrast, saturation) factors, each uniform in [1 - strength, 1 + strength], drawn from
    `rng`: one draw per training sample, so every image of a sample (its cameras and history frames) gets
    the same look, as one scene under other light and paint would (`augment_colour`)."""
    check_colour_strength(strength)
    return rng.uniform(1.0 - strength, 1.0 + strength, size=3).astype(np.float32)


def colour_jitter(image: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> a new (H, W, 3) uint8: brightness scales every pixel, contrast scales the pixels'
    distance from the image's mean grey, saturation each pixel's distance from its own grey (`LUMA`), in that
    order with `factors` (`colour_factors`), rounded and clipped to [0, 255]. Factors (1, 1, 1) give the
    image back; `image` (a cached, read-only one) is only read."""
    brightness, contrast, saturation = (float(f) for f in factors)
    out = image.astype(np.float32) * brightness
    mean = float((out @ LUMA).mean())
    out = mean + contrast * (out - mean)
    grey = (out @ LUMA)[..., None]
    out = grey + saturation * (out - grey)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
