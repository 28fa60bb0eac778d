"""World units: an area in metres on the model's grid, and the conversions between the two (docs/model.md §9).

The model lives in cells (unit spacing, unit diffusivity); a robot or a field log in metres and seconds.
:class:`Area` holds the one mapping between them: the area ``W × H`` metres with its origin at the lower-left
corner, ``x`` along the grid's first axis, cut into ``NX × NY`` square cells of side ``h = W/NX = H/NY``;
a point is measured in the cell that contains it. Dividing ``-K∇²f + w·∇f = s`` by ``K/h²`` gives the
model's equation in cells, so the model's wind is ``v = w·h/K`` and its source strength ``u = s·h²/K``; the
emission rate of a cell, ``q = s·h² = u·K``, is in the sensor's unit times m²/s.

Example:
    >>> from gsljax.physics.world import Area
    >>> area = Area(50.0, 50.0, (14, 14))
    >>> round(area.cell_size, 4)
    3.5714
    >>> area.cell_of([[0.0, 0.0], [49.9, 3.6], [50.0, 50.0]]).tolist()
    [[0, 0], [13, 1], [13, 13]]
    >>> area.model_wind([0.5, 0.0], diffusivity=2.0).tolist()
    [0.8928571428571429, 0.0]
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsljax.grid import MAX_WIND, check_positive, check_shape

# Cells must be square: the model's stencil weighs both axes alike (docs/model.md §9).
SQUARE_RTOL = 1e-9


@dataclasses.dataclass(frozen=True)
class Area:
    """A rectangular area of ``width × height`` metres cut into a ``grid = (NX, NY)`` of square cells.

    Attributes:
        width: ``W``, metres along ``x`` (the grid's first axis).
        height: ``H``, metres along ``y``.
        grid: ``(NX, NY)`` cells; ``W/NX`` must equal ``H/NY`` (square cells).
    """

    width: float
    height: float
    grid: tuple[int, int]

    def __post_init__(self):
        w = check_positive("area width (m)", self.width)
        h = check_positive("area height (m)", self.height)
        nx, ny = check_shape(self.grid)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        object.__setattr__(self, "grid", (nx, ny))
        hx, hy = w / nx, h / ny
        if not math.isclose(hx, hy, rel_tol=SQUARE_RTOL):
            ny_square = max(1, round(h / hx))
            raise ValueError(
                f"area: cells must be square (the model weighs both axes alike), but {w:g} m / {nx} = {hx:.6g} m "
                f"and {h:g} m / {ny} = {hy:.6g} m; e.g. grid ({nx}, {ny_square}) with height "
                f"{ny_square * hx:.6g} m"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """The grid ``(NX, NY)``."""
        return self.grid

    @property
    def cell_size(self) -> float:
        """``h``, the side of a cell in metres."""
        return self.width / self.grid[0]

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell centres in metres: ``x`` ``(NX,)`` and ``y`` ``(NY,)``; cell ``(i, j)`` is at ``(x[i], y[j])``."""
        h = self.cell_size
        return (np.arange(self.grid[0]) + 0.5) * h, (np.arange(self.grid[1]) + 0.5) * h

    def centre(self, cell) -> tuple[float, float]:
        """The centre of cell ``(i, j)`` in metres."""
        i, j = (int(c) for c in cell)
        nx, ny = self.grid
        if not (0 <= i < nx and 0 <= j < ny):
            raise ValueError(f"cell {(i, j)} lies outside the {nx} x {ny} grid")
        h = self.cell_size
        return ((i + 0.5) * h, (j + 0.5) * h)

    def check_points(self, points, name: str = "point") -> np.ndarray:
        """``points`` ``(..., 2)`` as float64 metres; a ``ValueError`` naming the first one that is not finite
        or lies outside ``[0, W] × [0, H]``."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 2:
            raise ValueError(f"{name}: expected (x, y) pairs, shape (..., 2), got {p.shape}")
        flat = p.reshape(-1, 2)
        bad = ~np.isfinite(flat).all(-1)
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"{name} {tuple(float(v) for v in flat[k])}: x and y must be finite (metres)")
        out = (flat[:, 0] < 0) | (flat[:, 0] > self.width) | (flat[:, 1] < 0) | (flat[:, 1] > self.height)
        if out.any():
            k = int(np.argmax(out))
            raise ValueError(
                f"{name} ({flat[k, 0]:g}, {flat[k, 1]:g}) m lies outside the area [0, {self.width:g}] x "
                f"[0, {self.height:g}] m"
            )
        return p

    def cell_of(self, points) -> np.ndarray:
        """The cells ``(..., 2)`` (int32) containing ``points`` ``(..., 2)`` in metres. Cell ``(i, j)`` covers
        ``[i·h, (i+1)·h) × [j·h, (j+1)·h)``; the far edges ``x = W`` and ``y = H`` belong to the last cells."""
        p = self.check_points(points)
        h = self.cell_size
        idx = np.floor(p / h).astype(np.int64)
        idx = np.minimum(idx, np.array(self.grid) - 1)  # x = W (or a float a hair below h·NX) -> last cell
        return idx.astype(np.int32)

    def model_wind(self, wind, diffusivity: float) -> np.ndarray:
        """The model's wind ``v = w·h/K`` (cells, docs/model.md §9) for a wind ``w`` ``(2,)`` in m/s and a
        diffusivity ``K`` in m²/s; a ``ValueError`` where ``|v|`` exceeds the scheme's limit of 2 (then the
        grid is too coarse for that wind: ``h`` must be at most ``2K/|w|``)."""
        k = check_positive("diffusivity (m^2/s)", diffusivity)
        w = np.asarray(wind, dtype=np.float64)
        if w.shape != (2,) or not np.isfinite(w).all():
            raise ValueError(f"wind: expected two finite numbers (wx, wy) in m/s, got {wind!r}")
        v = w * self.cell_size / k
        if np.abs(v).max() > MAX_WIND:
            raise ValueError(
                f"wind {tuple(float(a) for a in w)} m/s with diffusivity {k:g} m^2/s is {np.abs(v).max():.3g} cells "
                f"per unit time on {self.cell_size:.4g} m cells, above the model's limit {MAX_WIND:g}; use cells of "
                f"at most {MAX_WIND * k / np.abs(w).max():.4g} m (a finer grid) or check the units"
            )
        return v

    def rate(self, u, diffusivity: float):
        """The emission rate of each cell, ``q = u·K`` (sensor unit · m²/s), from the model's strength ``u``."""
        return np.asarray(u) * check_positive("diffusivity (m^2/s)", diffusivity)

    def model_strength(self, rate, diffusivity: float):
        """The model's strength ``u = q/K`` of a cell emitting ``q`` (sensor unit · m²/s)."""
        return np.asarray(rate) / check_positive("diffusivity (m^2/s)", diffusivity)

    def candidates(self, u_mean, u_var, min_relative: float = 0.1) -> list[dict]:
        """Candidate sources: cells whose mean emission rate is positive, at least ``min_relative`` of the
        largest and not below any of their 8 neighbours; strongest first. Each: ``x``, ``y`` (the cell's centre,
        m), ``cell``, ``rate`` and ``rate_sd`` (sensor unit · m²/s) and ``relative`` (to the largest)."""
        if not 0.0 <= min_relative <= 1.0:
            raise ValueError(f"min_relative: must be in [0, 1], got {min_relative!r}")
        u = np.asarray(u_mean, np.float64)
        top = u.max()
        if not top > 0:
            return []
        padded = np.pad(u, 1, constant_values=-np.inf)
        nx, ny = u.shape
        neigh = np.stack(
            [padded[1 + dx : 1 + dx + nx, 1 + dy : 1 + dy + ny] for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
        )
        peak = (u >= neigh.max(0)) & (u >= min_relative * top) & (u > 0)
        out = []
        for i, j in zip(*np.nonzero(peak), strict=True):
            cx, cy = self.centre((i, j))
            out.append(
                {
                    "x": cx,
                    "y": cy,
                    "cell": [int(i), int(j)],
                    "rate": float(u[i, j]),
                    "rate_sd": float(np.sqrt(max(float(u_var[i, j]), 0.0))),
                    "relative": float(u[i, j] / top),
                }
            )
        return sorted(out, key=lambda s: -s["rate"])


@dataclasses.dataclass(frozen=True)
class Estimate:
    """The model's maps in world units, each ``(NX, NY)`` indexed ``[x, y]``: ``f_mean``, ``f_var`` (sensor
    unit, its square), ``u_mean``, ``u_var`` (emission rate per cell, sensor unit · m²/s, its square);
    ``x``, ``y``: cell centres (m); ``sources``: candidate sources (:meth:`Area.candidates` of the source map);
    ``noise_sd``: the sensor's constant noise std the model assumes, ``1/√τm`` (sensor unit; learnt with
    ``SBLConfig.learn_additive_noise``, the default, or ``learn_tau_m``); ``source_map``: the rates the estimate
    reports, ``u_mean`` where it is
    ``SBLConfig.significance`` posterior sds above 0, else 0 (docs/model.md §5j; sensor unit · m²/s);
    ``relative_noise``: the share of a reading's concentration the model takes as its noise std (``σr``, told or
    learnt, docs/model.md §5k; unitless); ``shot_noise``: the noise variance per unit of concentration it takes
    beside them (``q``, a reading of ``c`` has variance ``noise_sd² + q c + (σr c)²``; sensor unit); ``wind``: the
    wind the model used, ``(wx, wy)`` m/s at the told diffusivity (told, or learnt with ``SBLConfig.learn_wind``:
    the model learns the wind over the diffusivity, ``v = w·h/K``, docs/model.md §5m), ``None`` if not known."""

    f_mean: np.ndarray
    f_var: np.ndarray
    u_mean: np.ndarray
    u_var: np.ndarray
    x: np.ndarray
    y: np.ndarray
    sources: list
    noise_sd: float = math.nan
    source_map: np.ndarray | None = None
    relative_noise: float = 0.0
    shot_noise: float = 0.0
    wind: tuple | None = None
