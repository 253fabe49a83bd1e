"""Vision towers: what turns the processor's `pixel_values` into the visual tokens at the image-pad positions.

Both towers take the real `Qwen2_5_VLProcessor` output (`pixel_values` in Qwen's flattened patch layout and
`image_grid_thw`) and return one feature per merged 2x2 patch cell, in Qwen's token order (row-major over
the merged grid), so the language model's M-RoPE positions from `image_grid_thw` are right for either.

- `CNNTower` (presets trained from scratch): the processor runs with 8 px patches, so one
  merged cell is 16 px; the tower rebuilds each image from its patches and runs four stride-2 conv stages
  (16 px per output cell), so its grid is exactly the processor's merged grid. A ViT trained from random
  init on a few hundred demonstrations did not localise objects; this tower did.
- `QwenViTTower`: Qwen2.5-VL's own vision transformer and merger (pretrained for the paper preset).
"""

import torch
from torch import nn

from onevla.errors import ConfigError

MERGE = 2  # Qwen2.5-VL merges 2x2 patches into one visual token
POSITION_FREQUENCIES = 4  # octaves of the CNN position code: periods of 2 down to 0.25 on a side of (-1, 1)


def cell_centres(h: int, w: int) -> torch.Tensor:
    """(h * w, 2) centres (x, y) of an h x w grid of cells in normalised image coordinates (-1, 1), x
    rightward, y downward, row-major as the merged image tokens."""
    ys = (torch.arange(h, dtype=torch.float32) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=torch.float32) + 0.5) / w * 2 - 1
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)], dim=1)


def unpatchify(pixel_values: torch.Tensor, grid_thw: torch.Tensor, patch: int, channels: int = 3):
    """Qwen's flattened patches back to images: a list of (C, H, W), one per row of `grid_thw`.

    Layout (Qwen2VLImageProcessor.patchify): per image, rows ordered (h/2, w/2, 2, 2) and each row
    (C, temporal, patch, patch); an image is its patches repeated over `temporal`, so the first is taken.
    """
    images, start = [], 0
    for t, gh, gw in grid_thw.tolist():
        n = t * gh * gw
        if t != 1:
            raise ConfigError(f"the CNN tower takes still images (grid t = 1); got image_grid_thw t = {t}")
        rows = pixel_values[start : start + n]
        start += n
        temporal = rows.shape[1] // (channels * patch * patch)
        x = rows.view(gh // MERGE, gw // MERGE, MERGE, MERGE, channels, temporal, patch, patch)[..., 0, :, :]
        # (h/2, w/2, 2, 2, C, p, p) -> (C, h/2, 2, p, w/2, 2, p) -> (C, H, W)
        images.append(x.permute(4, 0, 2, 5, 1, 3, 6).reshape(channels, gh * patch, gw * patch))
    if start != pixel_values.shape[0]:
        raise ConfigError(
            f"image_grid_thw covers {start} patches but pixel_values has {pixel_values.shape[0]} rows"
        )
    return images


class CNNTower(nn.Module):
    """Four stride-2 conv stages (GroupNorm, GELU), then a linear map to the language model's width.

    With `position="fourier"` each token also gets a learned linear map of Fourier features of its cell's
    centre in normalised image coordinates. Without it the tokens say what is in a cell but not where the
    cell is: the head cross-attends to the language model's states as an unordered set, and M-RoPE only
    steers attention inside the language model. Normalised coordinates keep the code independent of the
    image size (a learned embedding per cell would tie the tower to one size).
    """

    def __init__(self, channels: tuple[int, ...], out_dim: int, patch: int, position: str = "fourier"):
        super().__init__()
        self.patch = patch
        layers, c_in = [], 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(8, c), nn.GELU()]
            layers += [nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(8, c), nn.GELU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, out_dim)
        self.position = nn.Linear(4 * POSITION_FREQUENCIES, out_dim) if position == "fourier" else None

    def position_code(self, h: int, w: int) -> torch.Tensor:
        """Fourier features (h * w, 4F) of the cell centres of an h x w grid, row-major: sin and cos of
        pi 2^k x and pi 2^k y, k < F, with x and y in (-1, 1)."""
        xy = cell_centres(h, w)
        freqs = torch.pi * 2.0 ** torch.arange(POSITION_FREQUENCIES, dtype=torch.float32)
        angles = torch.cat([xy[:, :1] * freqs, xy[:, 1:] * freqs], dim=1)  # (h*w, 2F)
        return torch.cat([angles.sin(), angles.cos()], dim=1)

    def forward(self, pixel_values: torch.Tensor, grid_thw: torch.Tensor) -> list[torch.Tensor]:
        """-> one (tokens_i, out_dim) tensor per image, tokens_i = h_i * w_i / 4."""
        images = unpatchify(pixel_values, grid_thw, self.patch)
        out: list[torch.Tensor | None] = [None] * len(images)
        # Same-size images go through the convs as one batch.
        by_size: dict[tuple[int, int], list[int]] = {}
        for i, img in enumerate(images):
            by_size.setdefault(tuple(img.shape[1:]), []).append(i)
        for indices in by_size.values():
            feats = self.convs(torch.stack([images[i] for i in indices]))  # (n, C, h/2, w/2)
            tokens = self.proj(feats.flatten(2).transpose(1, 2))  # (n, cells, out_dim), row-major cells
            if self.position is not None:
                code = self.position_code(*feats.shape[2:]).to(device=tokens.device, dtype=tokens.dtype)
                tokens = tokens + self.position(code)
            for j, i in enumerate(indices):
                out[i] = tokens[j]
        for i, (_, gh, gw) in enumerate(grid_thw.tolist()):
            if out[i].shape[0] != gh * gw // MERGE**2:
                raise ConfigError(
                    f"image {i}: the CNN gives {out[i].shape[0]} tokens but image_grid_thw ({gh}x{gw}) "
                    f"asks for {gh * gw // MERGE**2}; image sides must be multiples of "
                    f"{MERGE * self.patch} px"
                )
        return out


class QwenViTTower(nn.Module):
    """Qwen2.5-VL's vision transformer and patch merger, used as they are."""

    def __init__(self, visual: nn.Module):
        super().__init__()
        self.visual = visual

    def forward(self, pixel_values: torch.Tensor, grid_thw: torch.Tensor) -> list[torch.Tensor]:
        merged = self.visual(pixel_values.to(self.visual.dtype), grid_thw=grid_thw).pooler_output
        return list(torch.split(merged, (grid_thw.prod(-1) // MERGE**2).tolist()))
