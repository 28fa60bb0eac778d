"""Replay of a measurement log: source and concentration maps, with uncertainty, in metres.

``python -m gsljax.replay LOG.csv --area W H --grid NX NY --wind WX WY --diffusivity K --out DIR`` reads a
log with the header ``t,x,y,value`` (seconds, metres, metres, the sensor's unit; other columns are
ignored), puts every reading in the cell that contains its point (docs/model.md §9), runs the one-shot SBL
inverse model of :func:`gsljax.inverse.estimate` on all of them (revisits add up; the model runs in the data's
own unit, §5f) and writes

- ``DIR/estimate.npz``: ``f_mean``, ``f_var`` (sensor unit, its square), ``u_mean``, ``u_var`` (the emission
  rate of each cell, ``q = u·K`` in sensor unit · m²/s, and its variance), all ``(NX, NY)`` indexed
  ``[x, y]``, with the cell centres ``x`` ``(NX,)``, ``y`` ``(NY,)`` in metres;
- ``DIR/sources.json``: the candidate sources (local maxima of ``E[q]`` of at least ``--min-relative`` of the
  largest) with position, cell, rate and its standard deviation, what was read and skipped, and
  ``noise_sd``, the sensor's constant noise std the model took (at least ``inverse.tau_m``'s, learnt from the
  log's innovations by default, §5k; by EM from its residuals with ``learn_tau_m``, §5h), ``relative_noise``, the
  share of the concentration it took as noise besides and ``shot_noise``, its noise variance per unit of
  concentration (both learnt too by default, §5k),
  and ``sensor_lag_s``, the sensor time constant undone (``--sensor-lag``, §5i);
- ``DIR/map.png``: the concentration estimate with the measured points, its standard deviation, and the
  source map with the candidates.

A row outside the area, a malformed row or a non-finite number is refused with its line number; with
``--skip-bad`` it is skipped and counted instead.

``LOG`` may be a recorded ROS 2 bag instead (a rosbag2 directory, sqlite3 or MCAP, or its ``.mcap`` / ``.db3``
file; the ``[ros]`` extra): ``--gas-topic`` (``olfaction_msgs/msg/GasSensor`` or ``std_msgs/msg/Float64``) and
``--pose-topic`` (AMCL's pose, odometry or a ``PoseStamped``) are read with :mod:`gsljax.field.bag`, each reading
at the pose interpolated at its stamp, moved into the area by ``--origin`` (the area's lower-left corner in the
pose frame); ``--to-csv FILE`` writes that log in this format. A reading with no pose around it, or outside the
area, is refused naming its message number (``--skip-bad`` skips it).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from gsljax import figures
from gsljax.field import bag
from gsljax.physics.world import Area, Estimate

COLUMNS = ("t", "x", "y", "value")


@dataclasses.dataclass(frozen=True)
class Log:
    """Measurements read from a log: ``t``, ``x``, ``y``, ``value`` ``(T,)`` (float64; s, m, m, sensor unit),
    ``lines`` ``(T,)`` their line numbers in the file, and ``skipped``: ``(line, reason)`` of every row left
    out by ``skip_bad``."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    value: np.ndarray
    lines: np.ndarray
    skipped: tuple[tuple[int, str], ...] = ()

    @property
    def points(self) -> np.ndarray:
        """``(T, 2)`` points in metres."""
        return np.stack([self.x, self.y], -1)


def read_log(path, area: Area, skip_bad: bool = False) -> Log:
    """Reads a ``t,x,y,value`` CSV log (a header line, then one reading per row; blank lines ignored).

    Raises:
        ValueError: no such file, a missing column, a row with too few fields, a field that is not a
            number, a non-finite number, a point outside ``area`` (each naming the file and line; with
            ``skip_bad`` such rows are skipped and listed in :attr:`Log.skipped` instead), or no reading.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            text = fh.read()
    except OSError as err:
        raise ValueError(f"{path}: cannot read the log ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})") from None
    reader = csv.reader(text.splitlines())
    header, header_line = None, 0
    for n, row in enumerate(reader, 1):
        if any(c.strip() for c in row):
            header, header_line = [c.strip().lower() for c in row], n
            break
    if header is None:
        raise ValueError(f"{path}: empty log; expected a header line {','.join(COLUMNS)}")
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ValueError(
            f"{path} line {header_line}: the header {','.join(header)} lacks {missing}; expected {','.join(COLUMNS)}"
        )
    index = [header.index(c) for c in COLUMNS]
    rows, lines, skipped = [], [], []
    for line, row in enumerate(reader, header_line + 1):
        if not any(c.strip() for c in row):
            continue
        try:
            if len(row) < len(header):
                raise ValueError(f"{len(row)} fields where the header has {len(header)}")
            vals = []
            for name, k in zip(COLUMNS, index, strict=True):
                try:
                    v = float(row[k])
                except ValueError:
                    raise ValueError(f"{name} = {row[k].strip()!r} is not a number") from None
                if not math.isfinite(v):
                    raise ValueError(f"{name} = {row[k].strip()} is not finite")
                vals.append(v)
            area.check_points([vals[1], vals[2]])
        except ValueError as err:
            if not skip_bad:
                raise ValueError(f"{path} line {line}: {err} (--skip-bad skips such rows)") from None
            skipped.append((line, str(err)))
            continue
        rows.append(vals)
        lines.append(line)
    if not rows:
        raise ValueError(f"{path}: no valid reading" + (f" ({len(skipped)} rows skipped)" if skipped else ""))
    a = np.asarray(rows, np.float64)
    return Log(a[:, 0], a[:, 1], a[:, 2], a[:, 3], np.asarray(lines), tuple(skipped))


def from_bag(readings: bag.Readings, area: Area, origin=(0.0, 0.0), skip_bad: bool = False, path="bag") -> Log:
    """The :class:`Log` of a bag's readings (:func:`gsljax.field.bag.read`): each position less ``origin`` (the
    area's lower-left corner in the pose frame, m); ``lines`` the readings' message numbers on the gas topic.

    Raises:
        ValueError: a reading outside the area, naming its message number and point (with ``skip_bad``
            skipped and listed with the bag's own skipped readings instead), or none left.
    """
    x, y = readings.x - origin[0], readings.y - origin[1]
    inside = (x >= 0) & (x <= area.width) & (y >= 0) & (y <= area.height)
    skipped = list(readings.skipped)
    for k in np.flatnonzero(~inside):
        why = (
            f"the reading at ({readings.x[k]:g}, {readings.y[k]:g}) m in the pose frame is ({x[k]:g}, {y[k]:g}) m "
            f"from the origin ({origin[0]:g}, {origin[1]:g}), outside the {area.width:g} x {area.height:g} m area"
        )
        if not skip_bad:
            raise ValueError(f"{path} message {readings.index[k]}: {why} (--origin places the area; --skip-bad)")
        skipped.append((int(readings.index[k]), why))
    if not inside.any():
        raise ValueError(f"{path}: no reading inside the area ({len(skipped)} skipped)")
    return Log(readings.t[inside], x[inside], y[inside], readings.value[inside], readings.index[inside],
               tuple(sorted(skipped)))  # fmt: skip


def write_log(log: Log, path) -> None:
    """Writes ``log`` as a ``t,x,y,value`` CSV (:func:`read_log` reads it back; full float64 precision)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for row in zip(log.t, log.x, log.y, log.value, strict=True):
            w.writerow([repr(float(v)) for v in row])


def undo_lag(log: Log, sensor_lag: float, path="log") -> np.ndarray:
    """The concentrations behind ``log``'s readings for a sensor of known first-order time constant
    ``sensor_lag`` (s; docs/model.md §5i): the first reading is taken as settled, each later one's lag is undone
    over the time since the one before. ``ValueError`` (naming the line) where ``t`` does not increase."""
    from gsljax.inverse import sensor

    lag = sensor.check_lag("sensor_lag", sensor_lag)
    if not lag:
        return log.value
    bad = np.flatnonzero(np.diff(log.t) <= 0)
    if bad.size:
        i = bad[0] + 1
        raise ValueError(
            f"{path} line {log.lines[i]}: t = {log.t[i]:g} s is not after the previous reading's "
            f"{log.t[i - 1]:g} s (a known sensor lag needs the readings in time order)"
        )
    out = log.value.copy()
    keep = sensor.lag_keep(np.diff(log.t), lag)
    out[1:] = sensor.undo_lag(log.value[1:], log.value[:-1], keep)
    return out


def estimate(
    log: Log,
    area: Area,
    wind,
    diffusivity: float,
    config=None,
    min_relative: float = 0.1,
    sensor_lag: float = 0.0,
    obstacles=None,
) -> Estimate:
    """The one-shot SBL estimate of ``log``'s readings (:func:`gsljax.inverse.estimate`) in world units, with a
    known sensor lag (s) undone first (:func:`undo_lag`), in the area's walls and blocked cells ``obstacles``
    (:class:`gsljax.physics.obstacles.Obstacles` on ``area``'s grid, or ``None``; docs/model.md §2).

    Raises:
        ValueError: a reading lies in a blocked cell (named with its point).
    """
    import jax.numpy as jnp

    from gsljax import inverse
    from gsljax.field.estimate import in_world

    config = inverse.SBLConfig() if config is None else config
    v = area.model_wind(wind, diffusivity)
    values = undo_lag(log, sensor_lag)
    inverse.enable_float64_if_needed(area.shape)
    cells = area.cell_of(log.points)
    if obstacles is not None:
        bad = np.asarray(obstacles.blocked)[cells[:, 0], cells[:, 1]]
        if bad.any():
            k = int(np.argmax(bad))
            x, y = log.points[k]
            raise ValueError(
                f"reading {k} at ({x:g}, {y:g}) m lies in blocked cell {tuple(cells[k].tolist())} of the map "
                "(no sensor inside an obstacle): check the map's offset, or the log"
            )
    post = inverse.estimate(
        jnp.asarray(cells), jnp.asarray(values), jnp.asarray(v), area.shape, config=config, obstacles=obstacles
    )
    return in_world(post, area, diffusivity, config.significance, min_relative)


def report(est: Estimate, area: Area, points, wind, diffusivity: float, config, min_relative: float,
           auto: bool = False) -> dict:  # fmt: skip
    """What ``sources.json`` says of an estimate (the replay's, and the live mission's, :mod:`gsljax.field.live`):
    the readings and cells, the area, the wind told (m/s; ``"auto"`` where none was) and used, the model's
    settings, the sensor noise it took and the candidate sources, in world units."""
    cells = area.cell_of(np.asarray(points, np.float64).reshape(-1, 2))
    return {
        "readings": int(len(cells)),
        "cells_visited": int(len({tuple(c) for c in cells.tolist()})),
        "area_m": [area.width, area.height],
        "grid": list(area.shape),
        "cell_size_m": area.cell_size,
        "wind_mps": "auto" if auto else [float(w) for w in wind],
        "diffusivity_m2ps": diffusivity,
        "model_wind_cells": area.model_wind(wind, diffusivity).tolist(),
        # The wind the estimate used: told, or learnt (the wind over the diffusivity, in m/s at the told one).
        "estimate_wind_mps": None if est.wind is None else list(est.wind),
        "wind_learnt": config.learn_wind,
        "units": {"f": "sensor unit", "rate": "sensor unit * m^2/s (emission rate of a cell, u*K)", "x, y": "m"},
        "inverse": dataclasses.asdict(config),
        "min_relative": min_relative,
        "noise_sd": est.noise_sd,
        "relative_noise": est.relative_noise,
        "shot_noise": est.shot_noise,
        "sources": est.sources,
    }


def map_report(obstacles, path, offset=None) -> dict | None:
    """What ``sources.json`` says of the map the model was told (``None`` without one): its ``path``, the
    area's corner in it (``offset_m``), the number of blocked cells and of closed faces (``walls``), and the
    blocked cells themselves (``blocked``, ``[i, j]`` each)."""
    if obstacles is None:
        return None
    blocked = np.asarray(obstacles.blocked)
    return {
        "path": str(path),
        "offset_m": None if offset is None else [float(v) for v in offset],
        "blocked_cells": int(blocked.sum()),
        "walls": int(np.asarray(obstacles.wall_x).sum() + np.asarray(obstacles.wall_y).sum()),
        "blocked": np.argwhere(blocked).tolist(),
    }


def _two_numbers(value, where: str):
    try:
        out = tuple(float(a) for a in value)
    except (TypeError, ValueError):
        out = ()
    if len(out) != 2:
        raise ValueError(f"{where}: (wx, wy) in m/s, or 'auto'; got {' '.join(map(str, value))!r}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("log", help="CSV with the header t,x,y,value (s, m, m, sensor unit), or a ROS 2 bag")
    ap.add_argument("--area", nargs=2, type=float, required=True, metavar=("W", "H"), help="area in metres")
    ap.add_argument("--grid", nargs=2, type=int, required=True, metavar=("NX", "NY"), help="cells (square)")
    ap.add_argument(
        "--wind",
        nargs="+",
        required=True,
        metavar="WX WY | auto",
        help="wind in m/s, or 'auto': learnt from the readings (no anemometer; docs/model.md §5m)",
    )
    ap.add_argument(
        "--learn-wind",
        action="store_true",
        help="the told wind a prior (inverse.wind_direction_sd, wind_speed_sd, wind_sd), the wind over the "
        "diffusivity learnt by the evidence (docs/model.md §5m)",
    )
    ap.add_argument("--diffusivity", type=float, required=True, metavar="K", help="diffusivity in m^2/s")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--skip-bad", action="store_true", help="skip (and count) bad rows instead of stopping")
    ap.add_argument("--min-relative", type=float, default=0.1, help="candidate sources: fraction of the largest")
    ap.add_argument(
        "--sensor-lag", type=float, default=0.0, metavar="SECONDS", help="the sensor's known time constant (s)"
    )
    ap.add_argument(
        "--map",
        metavar="PATH",
        help="walls and obstacles: a ROS map_server YAML (map.yaml + its image) or an image covering the area",
    )
    ap.add_argument(
        "--map-offset", nargs=2, type=float, metavar=("X", "Y"), help="the area's lower-left corner in the map (m)"
    )
    ap.add_argument("--gas-topic", default="/PID/Sensor_reading", help="a bag's gas readings (GasSensor or Float64)")
    ap.add_argument(
        "--pose-topic", default="/amcl_pose", help="a bag's poses (PoseWithCovarianceStamped, Odometry, PoseStamped)"
    )
    ap.add_argument(
        "--origin", nargs=2, type=float, default=(0.0, 0.0), metavar=("X0", "Y0"),
        help="a bag's area: its lower-left corner in the pose frame (m; default 0 0)",
    )  # fmt: skip
    ap.add_argument(
        "--max-pose-gap", type=float, default=1.0, metavar="SECONDS", help="a bag's reading needs poses this close"
    )
    ap.add_argument("--to-csv", metavar="FILE", help="write a bag's paired readings as a t,x,y,value log")
    ap.add_argument("--config", help="YAML with an optional 'inverse:' section (configs/core.yaml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="e.g. inverse.tau_s=100")
    ap.add_argument("--no-figure", action="store_true")
    args = ap.parse_args(argv)
    from gsljax import cache, inverse
    from gsljax import config as config_lib
    from gsljax.field.estimate import told_wind
    from gsljax.physics import occupancy

    try:
        cache.enable()
        sbl_cfg = config_lib.load_sections({"inverse": inverse.SBLConfig}, args.config, args.set)["inverse"]
        if args.learn_wind:
            sbl_cfg = dataclasses.replace(sbl_cfg, learn_wind=True)
        wind, sbl_cfg = told_wind(args.wind[0] if len(args.wind) == 1 else args.wind, sbl_cfg, "--wind")
        wind = _two_numbers(wind, "--wind")
        area = Area(args.area[0], args.area[1], tuple(args.grid))
        area.model_wind(wind, args.diffusivity)  # refuse a wind the grid cannot carry first
        if not 0.0 <= args.min_relative <= 1.0:
            raise ValueError(f"--min-relative: must be in [0, 1], got {args.min_relative}")
        out = config_lib.check_output_dir(args.out, "--out")
        from_a_bag = bag.is_bag(args.log)
        if from_a_bag:
            readings = bag.read(args.log, args.pose_topic, args.gas_topic, max_pose_gap=args.max_pose_gap,
                                skip_bad=args.skip_bad)  # fmt: skip
            log = from_bag(readings, area, args.origin, args.skip_bad, args.log)
        elif args.to_csv:
            raise ValueError("--to-csv: writes a bag's readings; the log is a CSV already")
        else:
            log = read_log(args.log, area, skip_bad=args.skip_bad)
        undo_lag(log, args.sensor_lag, args.log)  # refuse a log out of time order before the model runs
        if args.map_offset and not args.map:
            raise ValueError("--map-offset: places a --map; give the map too")
        obstacles = None
        if args.map:
            kw = {"offset": tuple(args.map_offset)} if args.map_offset else {}
            obstacles = occupancy.obstacles_for(args.map, area, **kw)
        est = estimate(log, area, wind, args.diffusivity, sbl_cfg, args.min_relative, args.sensor_lag, obstacles)
    except (ValueError, FileNotFoundError) as err:
        ap.error(str(err))
    out.mkdir(parents=True, exist_ok=True)
    if args.to_csv:
        write_log(log, args.to_csv)
    np.savez(
        out / "estimate.npz",
        f_mean=est.f_mean,
        f_var=est.f_var,
        u_mean=est.u_mean,
        u_var=est.u_var,
        source_map=est.source_map,
        x=est.x,
        y=est.y,
    )
    summary = {
        "log": str(args.log),
        **report(est, area, log.points, wind, args.diffusivity, sbl_cfg, args.min_relative, args.wind == ["auto"]),
        "skipped": [{"message" if from_a_bag else "line": n, "reason": why} for n, why in log.skipped],
        "bag": None
        if not from_a_bag
        else {
            "gas_topic": args.gas_topic,
            "gas_type": readings.gas_type,
            "units": list(readings.units),
            "pose_topic": args.pose_topic,
            "pose_type": readings.pose_type,
            "origin_m": list(args.origin),
            "start_s": readings.start_s,
            "max_pose_gap_s": args.max_pose_gap,
        },
        "sensor_lag_s": args.sensor_lag,
        "map": map_report(obstacles, args.map, args.map_offset),
    }
    (out / "sources.json").write_text(json.dumps(summary, indent=1))
    learnt_sd = sbl_cfg.learn_tau_m or sbl_cfg.learn_additive_noise
    print(
        f"{log.value.size} readings in {summary['cells_visited']} of {area.shape[0] * area.shape[1]} cells"
        + (f" ({len(log.skipped)} bad rows skipped)" if log.skipped else "")
        + f"; sensor noise sd {'learnt' if learnt_sd else 'assumed'} {est.noise_sd:.3g}"
        + f" plus {est.relative_noise:.0%} of the concentration"
        + (" (learnt)" if sbl_cfg.learn_relative_noise else "")
        + f", shot noise {est.shot_noise:.3g} per unit"
        + (" (learnt)" if sbl_cfg.learn_shot_noise else "")
    )
    if sbl_cfg.learn_wind:
        told = "none told" if args.wind == ["auto"] else f"told ({wind[0]:.3g}, {wind[1]:.3g})"
        print(f"wind learnt ({est.wind[0]:.3g}, {est.wind[1]:.3g}) m/s at K = {args.diffusivity:g} m^2/s ({told})")
    for s in est.sources[:5]:
        print(f"  source at ({s['x']:.2f}, {s['y']:.2f}) m: rate {s['rate']:.4g} ± {s['rate_sd']:.2g}")
    if not args.no_figure:
        figures.replay_map(est, log, area, out / "map.png", obstacles)
    print(f"wrote {out / 'estimate.npz'}, {out / 'sources.json'}" + ("" if args.no_figure else " and map.png"))
    return summary


if __name__ == "__main__":
    sys.exit(main() and 0)
