"""Ground: a plane, or one shared heightfield made of tiles (rows = difficulty levels, columns = variants).

The heightfield lives in the global world -1, so every world collides with and renders the same ground; envs
get different ground by spawning on different tiles (worlds never interact, so any number of envs may share a
tile). SolverMuJoCo collides heightfields natively with MuJoCo contacts (meshes would collide as their convex
hulls). Cost at 4096 envs is independent of the env count: one heightfield of
``(rows * width / cell) x (cols * length / cell)`` samples (600 x 1360 = 0.8 M floats for the defaults).
"""

from __future__ import annotations

import math

import newton
import numpy as np
import torch
import warp as wp

from .config import EnvCfg, TerrainCfg


def rugged_blocks(cfg: TerrainCfg, rng: np.random.Generator, *, shape, difficulty: float,
                  block_size: tuple[float, float] = (0.15, 0.4), noise: float = 0.005) -> np.ndarray:
    """Uneven, discontinuous ground: square blocks of random height in [0, difficulty * max_height] plus fine
    noise; the highest point of the roughest tile is ``max_height`` (5 cm for the paper's rugged terrain)."""
    ny, nx = shape
    h = np.zeros(shape, dtype=np.float32)
    top = max(difficulty, 0.1) * cfg.max_height
    y = 0
    while y < ny:
        by = max(1, int(round(rng.uniform(*block_size) / cfg.cell_size)))
        x = 0
        while x < nx:
            bx = max(1, int(round(rng.uniform(*block_size) / cfg.cell_size)))
            h[y : y + by, x : x + bx] = rng.uniform(0.0, top)
            x += bx
        y += by
    h += rng.uniform(-noise, noise, size=shape).astype(np.float32) * difficulty
    return np.clip(h, 0.0, cfg.max_height)


class Terrain:
    """Built from :class:`TerrainCfg`. ``heights [ny, nx]`` (torch, on the env device) holds the ground height [m]
    at ``x = x0 + ix * cell``, ``y = y0 + iy * cell``; tile (row r, col c) spans
    ``x in [x0 + c * length, x0 + (c + 1) * length]``, ``y in [y0 + r * width, y0 + (r + 1) * width]``."""

    def __init__(self, cfg: EnvCfg, device: str):
        tc = cfg.terrain
        self.cfg = tc
        self.flat = tc.generator is None
        self.num_rows, self.num_cols = (1, 1) if self.flat else (tc.num_rows, tc.num_cols)
        self.length, self.width = tc.tile_length, tc.tile_width
        self.cell = tc.cell_size
        self.x0 = -1.0  # spawn 1 m after the tile's -x edge
        self.y0 = -0.5 * self.width * self.num_rows
        if self.flat:
            self.heights_np = np.zeros((2, 2), dtype=np.float32)
        else:
            self.heights_np = self.generate(tc)
        self.heights = torch.as_tensor(self.heights_np, device=device)

    @staticmethod
    def generate(tc: TerrainCfg) -> np.ndarray:
        """All tiles as one ``[rows * ny + 1, cols * nx + 1]`` array; deterministic for ``tc.seed``."""
        rng = np.random.default_rng(tc.seed)
        ny, nx = int(round(tc.tile_width / tc.cell_size)), int(round(tc.tile_length / tc.cell_size))
        full = np.zeros((ny * tc.num_rows + 1, nx * tc.num_cols + 1), dtype=np.float32)
        for r in range(tc.num_rows):
            difficulty = r / max(1, tc.num_rows - 1)
            for c in range(tc.num_cols):
                tile = np.asarray(tc.generator(tc, rng, shape=(ny, nx), difficulty=difficulty, **tc.params),
                                  dtype=np.float32)
                if tile.shape != (ny, nx):
                    raise ValueError(f"terrain generator returned shape {tile.shape}, expected {(ny, nx)}")
                full[r * ny : (r + 1) * ny, c * nx : (c + 1) * nx] = tile
        return full

    def add_to(self, builder: newton.ModelBuilder, shape_cfg) -> int:
        """Add the ground to the global world; returns its shape index."""
        if self.flat:
            return builder.add_ground_plane(cfg=shape_cfg, label="ground")
        rows, cols = self.heights_np.shape
        hx, hy = 0.5 * (cols - 1) * self.cell, 0.5 * (rows - 1) * self.cell
        lo = float(self.heights_np.min())
        hi = max(float(self.heights_np.max()), lo + 1e-3)
        hf = newton.Heightfield(
            data=(self.heights_np - lo) / (hi - lo), nrow=rows, ncol=cols, hx=hx, hy=hy, min_z=lo, max_z=hi
        )
        center = wp.vec3(self.x0 + hx, self.y0 + hy, 0.0)
        # A plane below the heightfield catches robots that walk off the tiles.
        builder.add_ground_plane(height=lo - 0.5, cfg=shape_cfg, label="ground_below")
        return builder.add_shape_heightfield(
            xform=wp.transform(center, wp.quat_identity()), heightfield=hf, cfg=shape_cfg, label="ground"
        )

    def tile_origin(self, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        """Spawn points ``[N, 2]`` (x, y) [m]: 1 m into tile (row, col), centered across it."""
        x = self.x0 + col.float() * self.length + 1.0
        y = self.y0 + (row.float() + 0.5) * self.width
        return torch.stack([x, y], dim=-1)

    def max_height_near(self, xy: torch.Tensor, half_extent: float) -> torch.Tensor:
        """Highest ground [m] under the squares ``xy +- half_extent`` [m] around points ``[M, 2]``: the heightfield
        samples nearest to the square's points (as :meth:`height_at`; 0 off the heightfield), which it visits at most
        one cell apart. ``half_extent`` 0: :meth:`height_at`."""
        if self.flat or half_extent <= 0.0:
            return self.height_at(xy)
        k = 2 * math.ceil(half_extent / self.cell) + 1  # samples per side
        side = torch.linspace(-half_extent, half_extent, k, device=xy.device)
        offsets = torch.stack(torch.meshgrid(side, side, indexing="ij"), dim=-1).view(1, -1, 2)  # [1, k * k, 2]
        return self.height_at((xy[:, None, :] + offsets).view(-1, 2)).view(xy.shape[0], -1).amax(dim=1)

    def height_at(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground height [m] under points ``[M, 2]`` (nearest sample; 0 off the heightfield)."""
        if self.flat:
            return torch.zeros(xy.shape[0], device=xy.device)
        ix = torch.round((xy[:, 0] - self.x0) / self.cell).long()
        iy = torch.round((xy[:, 1] - self.y0) / self.cell).long()
        rows, cols = self.heights.shape
        inside = (ix >= 0) & (ix < cols) & (iy >= 0) & (iy < rows)
        h = self.heights[iy.clamp(0, rows - 1), ix.clamp(0, cols - 1)]
        return torch.where(inside, h, torch.zeros_like(h))
