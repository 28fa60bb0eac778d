"""A trained agent: its network as a policy, and its parameters restored from a run directory.

Restoring reads ``RUN/config.yaml`` and the ``params`` item of the latest checkpoint; the parameters'
shapes come from ``jax.eval_shape`` of the network's ``init``, so neither the trainer nor an environment
batch is built.

Example:
    >>> from gsljax.evaluation import rollout                          # doctest: +SKIP
    >>> from gsljax.rl import agent                                   # doctest: +SKIP
    >>> config, params = agent.load("runs/default")                   # doctest: +SKIP
    >>> env = rollout.scoring_env(config.env)                        # doctest: +SKIP
    >>> roll = rollout.rollout(env, agent.policy(config), 100, policy_params=params)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from gsljax import config as config_lib
from gsljax.env import make
from gsljax.inverse import SBLConfig
from gsljax.rl import networks
from gsljax.rl.actor_critic import TrainConfig, apply_network, network
from gsljax.rl.checkpoints import Checkpoints
from gsljax.rl.moves import allowed_moves, mask_walls


def policy(config: TrainConfig, deterministic: bool = True):
    """``policy(key, obs, state, params) -> action`` of the trained network (for :mod:`gsljax.evaluation.evaluate`).

    ``deterministic`` (default, as A3C's usual test loop) takes the most probable action; ``False`` samples.
    With a ``prior`` (:mod:`gsljax.rl.prior`) the logits are the network's plus the planner's on ``state``.
    On a building's floor (the state's ``scenario.obstacles``) only among the moves that cross no wall, as
    :class:`gsljax.field.mission.Mission` moves it (a move off the grid stays the paper's, eq. 16).
    Measured on a PPO agent (1000 episodes): argmax 38.1 ± 0.6 ``E_source`` and 7 % of episodes leaving the
    grid, sampling 40.4 ± 0.8 and 25 %. One function object per ``(config, deterministic)``, so a jitted
    rollout of it compiles once; the parameters are its traced argument.
    """
    # The network depends on the observation, not on the reward or the training settings: runs that differ
    # only there share one policy function (and so one compiled rollout).
    env = dataclasses.replace(config.env, reward="model_free")
    algorithm = "mappo" if config.algorithm == "mappo" else "ppo"  # MAPPO's network holds a critic beside the actor
    prior = {k: getattr(config, k) for k in ("prior", "prior_horizon", "prior_criterion", "prior_weight")}
    return _policy(TrainConfig(env=env, network=config.network, algorithm=algorithm, **prior), bool(deterministic))


@functools.cache
def _policy(config: TrainConfig, deterministic: bool):
    net, obs_ndim = network(config)
    prior = config.prior_fn()  # a planner's prior logits on the state's own posterior (gsljax.rl.prior), or None

    def scores(key, obs, state, params):  # the logits: gsljax.field.mission masks them to the allowed moves
        del key
        logits = apply_network(net, params, obs, obs_ndim)[0]  # a team's (R, ...) observation: (R, 4)
        if prior is None:
            return logits
        if state is None:
            raise ValueError(f"the agent's prior ({config.prior!r}) plans on the state's posterior: give the state")
        return logits + prior(state)

    def act(key, obs, state, params):
        logits = scores(key, obs, state, params)
        # On a floor never through a wall, as it was trained and as a mission moves it (off the grid: eq. 16's rule).
        logits = mask_walls(logits, None if state is None else allowed_moves(state))
        if deterministic:
            return jnp.argmax(logits, -1).astype(jnp.int32)
        return jax.random.categorical(key, logits).astype(jnp.int32)

    act.scores = scores
    act.program_key = repr(("agent", config, deterministic))  # all it computes (gsljax.cache may store it)
    return act


def abstract_params(config: TrainConfig):
    """The parameter tree of ``config``'s network as ``ShapeDtypeStruct``s (stacked over seeds when
    ``config.seeds > 1``), from ``jax.eval_shape`` of its ``init``: nothing is computed or allocated."""
    net, obs_ndim = network(config)
    shape = make(config.env).observation_shape()
    shape = shape if config.algorithm == "mappo" else shape[len(shape) - obs_ndim :]  # one robot's (MAPPO: the team's)
    obs = jax.ShapeDtypeStruct((1,) + shape, jnp.float32)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    one = jax.eval_shape(lambda k, o: net.init(k, networks.add_channel(o, obs_ndim)), key, obs)
    if config.seeds == 1:
        return one
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((config.seeds,) + x.shape, x.dtype), one)


@dataclasses.dataclass(frozen=True)
class Seeds:
    """A run's seeds, built once from its config (:meth:`of`) and used by everything that walks them: the
    trainer's seeds in turn and its running evaluation, the evaluator, the robustness study and the mission.

    ``count`` seeds from ``first``: a run of ``seeds > 1`` keeps their parameters (and runner) stacked on a
    leading axis; :meth:`split` slices such a tree, :attr:`names` are their entries in ``eval.json``."""

    first: int = 0
    count: int = 1

    @classmethod
    def of(cls, config: TrainConfig) -> Seeds:
        return cls(config.seed, config.seeds)

    @property
    def names(self) -> list[str]:
        """``["agent"]`` for one seed, else ``["agent_seed<seed>", ...]`` (the names in ``eval.json``)."""
        if self.count == 1:
            return ["agent"]
        return [f"agent_seed{self.first + i}" for i in range(self.count)]

    def split(self, tree) -> list:
        """The per-seed trees of a tree stacked over the seeds (the tree itself for one seed)."""
        if self.count == 1:
            return [tree]
        return [jax.tree.map(lambda x, i=i: x[i], tree) for i in range(self.count)]

    def runs(self, config: TrainConfig, params, deterministic: bool = True) -> dict[str, tuple]:
        """``name -> (policy, params)`` of each seed: what the rollout engine scores."""
        act = policy(config, deterministic)
        return dict(zip(self.names, ((act, p) for p in self.split(params)), strict=True))


def host_params(params):
    """The parameters as NumPy arrays on this host (replicated over devices and processes when sharded), so
    evaluation runs locally, whatever devices or processes trained them."""
    return jax.device_get(params)


def same_network(a: TrainConfig, b: TrainConfig, what: str) -> None:
    """``ValueError`` (prefixed ``what``) unless ``a`` and ``b`` build the same network: the same parameter tree,
    leaf shapes and dtypes (one seed each), so weights trained under one run under the other."""

    def layout(cfg):
        tree = abstract_params(dataclasses.replace(cfg, seeds=1))
        return jax.tree.structure(tree), [(x.shape, x.dtype) for x in jax.tree.leaves(tree)]

    if layout(a) != layout(b):
        raise ValueError(
            f"{what}: the network differs (observation {a.env.observation!r}, network {a.network!r}, grid "
            f"{a.env.shape} against observation {b.env.observation!r}, network {b.network!r}, grid {b.env.shape})"
        )


def deployed_config(run_dir: str | Path, overrides=()) -> TrainConfig:
    """The run's :func:`load_config` with ``env.KEY=VALUE`` overrides: the same agent scored in another world, with
    another estimate or episode length (``--set env.inverse.noise_temper=4`` on a run saved untempered). Only
    ``env.`` keys (the training's own settings do not change a trained agent); one that changes the network's
    inputs (the observation, the grid) is a ``ValueError`` naming it."""
    saved = load_config(run_dir)
    if not overrides:
        return saved
    for item in overrides:
        if not str(item).startswith("env."):
            raise ValueError(f"--set {item}: a trained run takes env.* keys only (its world, its estimate)")
    cfg = saved_config(Path(run_dir) / "config.yaml", overrides)
    same_network(saved, cfg, f"--set {' '.join(map(str, overrides))} on {run_dir}")
    return cfg


def load_config(run_dir: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` saved in a run directory (``RUN/config.yaml``, :func:`saved_config`)."""
    path = Path(run_dir) / "config.yaml"
    if not path.exists():
        raise ValueError(f"checkpoint: {run_dir} has no config.yaml (expected a `python -m gsljax.train --out` dir)")
    return saved_config(path)


def saved_config(path: str | Path, overrides=()) -> TrainConfig:
    """A run's saved ``config.yaml`` (a full dump of its :class:`TrainConfig`) plus ``KEY=VALUE`` overrides.
    The inverse model's keys the run predates take the values they had before they existed
    (``SBLConfig.PREDATED``), not today's defaults: a run keeps the model it was trained with; one that predates
    ``train_noise_temper`` learnt on its ``env.inverse``'s estimate (``None``)."""
    data = config_lib.read(path, overrides)
    if isinstance(data, dict):
        data.setdefault("train_noise_temper", None)
    env = data.get("env")
    inv = env.get("inverse") if isinstance(env, dict) else None
    if isinstance(inv, dict):
        env["inverse"] = {**SBLConfig.PREDATED, **inv}
    return config_lib.from_dict(TrainConfig, data, where=str(path))


def load_params(run_dir: str | Path, config: TrainConfig):
    """The parameters of the latest checkpoint of the run in ``run_dir`` trained with ``config`` (its
    :func:`load_config`), seed-stacked when the run trained several seeds (see :class:`Seeds`)."""
    if not (Path(run_dir) / "checkpoints").is_dir():
        raise ValueError(f"checkpoint: no checkpoint in {Path(run_dir) / 'checkpoints'}")
    ckpt = Checkpoints(Path(run_dir) / "checkpoints")
    # The newest readable checkpoint (an unreadable newer one is skipped with a warning).
    last, params = ckpt.restore_intact(abstract_params(config), "params")
    if last is None:
        raise ValueError(f"checkpoint: no checkpoint in {Path(run_dir) / 'checkpoints'}")
    return params


def load(run_dir: str | Path) -> tuple[TrainConfig, object]:
    """``(config, params)`` of a training run directory: its ``config.yaml`` and :func:`load_params`."""
    cfg = load_config(run_dir)
    return cfg, load_params(run_dir, cfg)
