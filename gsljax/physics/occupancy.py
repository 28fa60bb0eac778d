"""Occupancy maps as ROS users have them, resampled to the model's grid as walls and blocked cells (docs/model.md §2).

A ROS map (``map_server`` / Nav2's ``nav2_map_server``) is a YAML file naming an image (PGM, PNG, BMP) and
``resolution`` (m per pixel), ``origin`` ``[x, y, yaw]`` (the pose of the image's lower-left pixel in the map
frame), ``occupied_thresh``, ``free_thresh``, ``negate`` and ``mode`` (``trinary``, the default, or
``scale``). A pixel's occupancy is ``1 − shade`` (``shade``, its brightness in ``[0, 1]``, the channels' mean;
``negate``: ``shade`` itself): above ``occupied_thresh`` it is occupied, below ``free_thresh`` free, between
them unknown — Nav2's rule. :func:`load_map` reads one into an :class:`OccupancyMap`.

:meth:`OccupancyMap.obstacles` resamples it to an :class:`gsljax.physics.world.Area`'s cells (each pixel to
the cell holding its centre): a cell more than ``blocked_share`` occupied is blocked (no gas, no robot); the
face between two open cells is a wall unless a straight passage free of occupied pixels joins the two cells'
centres over at least ``min(min_gap, h/2)`` of the face (a door). Unknown pixels count as free space for the
gas (the outside of a building is usually unknown). Open regions the walls seal off from every side of the
area where gas leaves are blocked, with a warning (a source there would have no steady state, and no robot
reaches them).

Example:
    >>> import numpy as np
    >>> from gsljax.physics.occupancy import OccupancyMap
    >>> from gsljax.physics.world import Area
    >>> occupied = np.zeros((80, 40), bool); occupied[39:41, :] = True; occupied[39:41, 16:24] = False
    >>> obs = OccupancyMap.from_array(occupied, resolution=0.1).obstacles(Area(8.0, 4.0, (8, 4)))
    >>> obs.wall_x[3].tolist()  # a wall between x = 3 and x = 4, its door at y = 1.6-2.4 m
    [True, False, False, True]
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import yaml

from gsljax.grid import Boundary, check_positive
from gsljax.physics.obstacles import Obstacles, check_obstacles, outlet_regions
from gsljax.physics.world import Area

OCCUPIED, FREE, UNKNOWN = 1, 0, -1
# The keys a ROS map YAML may hold (nav2_map_server's; others are refused as likely typos).
_KEYS = {"image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate", "mode"}
_REQUIRED = ("image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate")


@dataclasses.dataclass(frozen=True)
class OccupancyMap:
    """An occupancy grid in the map frame.

    Attributes:
        cells: ``(width, height)`` int8, ``[i, j]`` the pixel ``i`` to the right and ``j`` up from the lower-left
            one: ``OCCUPIED`` (1), ``FREE`` (0) or ``UNKNOWN`` (−1).
        resolution: metres per pixel.
        origin: ``(x, y)`` of the lower-left pixel's lower-left corner in the map frame, metres.
    """

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        c = np.asarray(self.cells)
        if c.ndim != 2 or 0 in c.shape:
            raise ValueError(f"occupancy map: expected a non-empty (width, height) grid, got shape {c.shape}")
        if not np.isin(c, (OCCUPIED, FREE, UNKNOWN)).all():
            raise ValueError("occupancy map: cells must be 1 (occupied), 0 (free) or -1 (unknown)")
        object.__setattr__(self, "cells", c.astype(np.int8))
        object.__setattr__(self, "resolution", check_positive("occupancy map resolution (m/pixel)", self.resolution))
        o = tuple(float(v) for v in self.origin)
        if len(o) != 2 or not all(map(math.isfinite, o)):
            raise ValueError(f"occupancy map origin: expected finite (x, y) metres, got {self.origin!r}")
        object.__setattr__(self, "origin", o)

    @classmethod
    def from_array(cls, occupied, resolution: float, origin=(0.0, 0.0)) -> OccupancyMap:
        """A map from a boolean ``(width, height)`` array indexed ``[x, y]`` (True: occupied; the rest free)."""
        a = np.asarray(occupied)
        if a.dtype != bool:
            raise ValueError(f"occupied: expected a boolean array, got dtype {a.dtype}")
        return cls(np.where(a, OCCUPIED, FREE), resolution, origin)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` in metres, map frame."""
        w, h = self.cells.shape
        x0, y0 = self.origin
        return x0, x0 + w * self.resolution, y0, y0 + h * self.resolution

    def obstacles(
        self, area: Area, offset=None, *, blocked_share: float = 0.5, min_gap: float = 0.25, boundary=None
    ) -> Obstacles:
        """The map resampled to ``area``'s cells as :class:`Obstacles` (the module's rule).

        Args:
            area: the model's area; its corner ``(0, 0)`` lies at ``offset`` in the map frame.
            offset: ``(x, y)`` metres, the area's lower-left corner in the map frame (default: the map's origin).
            blocked_share: a cell whose pixels are more than this share occupied is blocked.
            min_gap: the narrowest free passage (m) that leaves a face open (capped at half a cell).
            boundary: the area's sides (:class:`gsljax.grid.Boundary` or its spec) for the sealed-region check.

        Raises:
            ValueError: the area reaches beyond the map, or bad arguments.
        """
        if not 0.0 <= blocked_share < 1.0:
            raise ValueError(f"blocked_share: must be in [0, 1), got {blocked_share!r}")
        check_positive("min_gap (m)", min_gap)
        b = Boundary.parse(boundary or "dirichlet")
        ax, ay = self.origin if offset is None else (float(offset[0]), float(offset[1]))
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError(f"offset: expected finite (x, y) metres, got {offset!r}")
        x_min, x_max, y_min, y_max = self.extent
        tol = 0.5 * self.resolution
        if ax < x_min - tol or ay < y_min - tol or ax + area.width > x_max + tol or ay + area.height > y_max + tol:
            raise ValueError(
                f"the area [{ax:g}, {ax + area.width:g}] x [{ay:g}, {ay + area.height:g}] m (map frame) reaches beyond "
                f"the map [{x_min:g}, {x_max:g}] x [{y_min:g}, {y_max:g}] m; move it (offset) or make it smaller"
            )
        h, (nx, ny) = area.cell_size, area.shape
        r = self.resolution
        # Each pixel's centre in the area's metres; those outside the area are dropped.
        px = self.origin[0] + (np.arange(self.cells.shape[0]) + 0.5) * r - ax
        py = self.origin[1] + (np.arange(self.cells.shape[1]) + 0.5) * r - ay
        occ = self.cells == OCCUPIED
        cx, cy = np.floor(px / h).astype(int), np.floor(py / h).astype(int)
        inx, iny = (cx >= 0) & (cx < nx), (cy >= 0) & (cy < ny)
        counts = np.zeros((nx, ny))
        occupied = np.zeros((nx, ny))
        sub = occ[np.ix_(inx, iny)]
        np.add.at(counts, (cx[inx][:, None], cy[iny][None, :]), 1.0)
        np.add.at(occupied, (cx[inx][:, None], cy[iny][None, :]), sub)
        if (counts == 0).any():
            c = tuple(np.argwhere(counts == 0)[0].tolist())
            raise ValueError(
                f"the map's pixels ({r:g} m) hold no centre in cell {c} of the area's {h:g} m cells: the map is "
                "coarser than the model's grid; use fewer cells"
            )
        blocked = occupied > blocked_share * counts
        gap = min(min_gap, h / 2)

        def passage(lo_x, hi_x, lo_y, hi_y, along_x: bool) -> float:
            """The free width (m) of straight passages over the pixels with centres in the box (area metres),
            the passages along x (``along_x``) or y."""
            ix = (px >= lo_x) & (px < hi_x)
            iy = (py >= lo_y) & (py < hi_y)
            box = occ[np.ix_(ix, iy)]
            free = ~box.any(0) if along_x else ~box.any(1)
            return float(free.sum()) * r

        wall_x = np.zeros((nx - 1, ny), bool)
        wall_y = np.zeros((nx, ny - 1), bool)
        for x in range(nx - 1):
            for y in range(ny):
                wall_x[x, y] = passage((x + 0.5) * h, (x + 1.5) * h, y * h, (y + 1) * h, True) < gap
        for x in range(nx):
            for y in range(ny - 1):
                wall_y[x, y] = passage(x * h, (x + 1) * h, (y + 0.5) * h, (y + 1.5) * h, False) < gap
        obs = Obstacles(blocked=jnp.asarray(blocked), wall_x=jnp.asarray(wall_x), wall_y=jnp.asarray(wall_y))
        if blocked.all():
            raise ValueError("the map blocks every cell of the area (occupied); check negate and the thresholds")
        labels, drained = outlet_regions(obs, b)
        sealed = np.isin(labels, np.flatnonzero(~drained)) & ~blocked
        if sealed.any():
            warnings.warn(
                f"occupancy map: {int(sealed.sum())} open cell(s) (e.g. {tuple(np.argwhere(sealed)[0].tolist())}) are "
                "sealed off by walls from every side where gas leaves; they are blocked (no gas, no robot)",
                stacklevel=2,
            )
            obs = obs.replace(blocked=jnp.asarray(blocked | sealed))
        return check_obstacles(obs, area.shape, b)


def occupancy_of_image(path, *, occupied_thresh: float = 0.65, free_thresh: float = 0.25, negate=False, mode="trinary"):
    """``(width, height)`` int8 occupancy of an image file by Nav2's rule (the module's), ``[x, y]`` from the
    lower-left pixel (the image's first row is its top)."""
    from PIL import Image, UnidentifiedImageError

    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise ValueError(
            f"thresholds: need 0 <= free_thresh < occupied_thresh <= 1, got free_thresh={free_thresh!r}, "
            f"occupied_thresh={occupied_thresh!r}"
        )
    if mode not in ("trinary", "scale"):
        raise ValueError(f"mode: 'trinary' or 'scale' (the raw mode holds no thresholds), got {mode!r}")
    try:
        img = Image.open(path)
        img.load()
    except FileNotFoundError:
        raise FileNotFoundError(f"occupancy map image {path}: no such file") from None
    except (UnidentifiedImageError, OSError) as e:
        raise ValueError(f"occupancy map image {path}: not an image Pillow can read ({e})") from None
    alpha = img.mode in ("LA", "RGBA", "PA") or "transparency" in img.info
    rgba = np.asarray(img.convert("RGBA"), np.float64) / 255.0  # (rows from the top, columns, 4)
    channels = [rgba[..., 0], rgba[..., 1], rgba[..., 2]]
    if alpha and mode == "trinary":  # Nav2 averages the alpha (as opacity) in, in trinary mode
        channels.append(rgba[..., 3])
    shade = sum(channels) / len(channels)
    occ = shade if negate else 1.0 - shade
    cells = np.where(occ > occupied_thresh, OCCUPIED, np.where(occ < free_thresh, FREE, UNKNOWN))
    if mode == "scale" and alpha:
        cells = np.where(rgba[..., 3] < 1.0, UNKNOWN, cells)
    return cells[::-1].T.astype(np.int8)  # [row from top, col] -> [x, y from the bottom]


def load_map(path) -> OccupancyMap:
    """A ROS ``map_server`` map: the YAML file at ``path`` and the image it names (relative to the YAML's folder).

    Raises:
        FileNotFoundError: the YAML or the image is missing.
        ValueError: a malformed YAML (a missing or unknown key, a bad value, a rotated origin), with the file named.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"occupancy map {p}: no such file")
    try:
        doc = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"occupancy map {p}: not valid YAML ({e})") from None
    if not isinstance(doc, dict):
        keys = ", ".join(_REQUIRED)
        raise ValueError(f"occupancy map {p}: expected a mapping of keys ({keys}), got {type(doc).__name__}")
    missing = [k for k in _REQUIRED if k not in doc]
    unknown = sorted(set(doc) - _KEYS)
    if missing or unknown:
        raise ValueError(
            f"occupancy map {p}: missing key(s) {missing}, unknown key(s) {unknown} (a ROS map_server YAML)"
        )
    try:
        origin = [float(v) for v in doc["origin"]]
        resolution = float(doc["resolution"])
        occupied_thresh, free_thresh = float(doc["occupied_thresh"]), float(doc["free_thresh"])
    except (TypeError, ValueError):
        raise ValueError(
            f"occupancy map {p}: origin must be [x, y, yaw] and resolution, occupied_thresh, free_thresh numbers"
        ) from None
    if not (math.isfinite(resolution) and resolution > 0):
        got = doc["resolution"]
        raise ValueError(f"occupancy map {p}: resolution must be a positive number of m per pixel, got {got!r}")
    if len(origin) != 3:
        raise ValueError(f"occupancy map {p}: origin must be [x, y, yaw], got {doc['origin']!r}")
    if origin[2] != 0.0:
        raise ValueError(f"occupancy map {p}: a rotated map (origin yaw {origin[2]:g}) is not supported; yaw must be 0")
    negate = doc["negate"]
    if negate not in (0, 1, True, False):
        raise ValueError(f"occupancy map {p}: negate must be 0 or 1, got {negate!r}")
    image = Path(str(doc["image"]))
    image = image if image.is_absolute() else p.parent / image
    try:
        cells = occupancy_of_image(
            image, occupied_thresh=occupied_thresh, free_thresh=free_thresh, negate=bool(negate),
            mode=str(doc.get("mode", "trinary")),
        )  # fmt: skip
    except ValueError as e:
        raise ValueError(f"occupancy map {p}: {e}") from None
    return OccupancyMap(cells, resolution, (origin[0], origin[1]))


def obstacles_for(spec, area: Area, **kwargs) -> Obstacles:
    """Obstacles on ``area``'s grid from what a user has: :class:`Obstacles`; a boolean ``(NX, NY)`` array of
    blocked cells; an :class:`OccupancyMap`; the path of a ROS map YAML (``.yaml``/``.yml``); or an image path
    (covering the area exactly, Nav2's default thresholds). ``kwargs`` go to :meth:`OccupancyMap.obstacles`."""
    b = kwargs.get("boundary")
    if isinstance(spec, Obstacles):
        return check_obstacles(spec, area.shape, Boundary.parse(b or "dirichlet"))
    if isinstance(spec, OccupancyMap):
        return spec.obstacles(area, **kwargs)
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if path.suffix.lower() in (".yaml", ".yml"):
            return load_map(path).obstacles(area, **kwargs)
        cells = occupancy_of_image(path)
        return OccupancyMap(cells, area.width / cells.shape[0]).obstacles(area, **kwargs)
    a = np.asarray(spec)
    if a.shape != area.shape or a.dtype != bool:
        raise ValueError(
            f"obstacles: expected Obstacles, a map path or a boolean {area.shape} array of blocked cells, got "
            f"{type(spec).__name__} of shape {a.shape} and dtype {a.dtype}"
        )
    return check_obstacles(Obstacles.from_blocked(a), area.shape, Boundary.parse(b or "dirichlet"))
