"""The one image resize of the project, without torch: the model's processor and a remote policy's client
use it, so an image resized before it is sent is the image the model would have made of it."""

import numpy as np
from PIL import Image

from onevla.errors import ConfigError


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """`image` (uint8 (H, W, 3)) as a (size, size, 3) uint8 array, by PIL's bilinear filter; an image of
    that size already is returned as it is (copied when read-only: torch warns on read-only arrays)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ConfigError(f"images must be uint8 (H, W, 3); got {image.dtype} {image.shape}")
    if image.shape[:2] == (size, size):
        return image if image.flags.writeable else image.copy()
    return np.array(Image.fromarray(image).resize((size, size), Image.BILINEAR))
