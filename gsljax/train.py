"""``python -m gsljax.train``: PureJaxRL-style actor-critic (A2C, the paper's A3C made synchronous; PPO option).

``make_train(config)`` returns ``train(key)``: the whole run as ``lax.scan``s under one ``jax.jit``
(collect ``num_steps`` steps of ``num_envs`` environments -> GAE -> update). The CLI runs the same update
as jitted chunks of ``updates_per_chunk`` updates with a Python outer loop for the progress bar, the CSV
log, an orbax checkpoint after every chunk and ``--resume``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import os
import time
from pathlib import Path
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import yaml
from flax.training.train_state import TrainState

from gsljax import config as config_lib
from gsljax import inverse, networks
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.grid import check_positive

TRAIN_STREAM = 0x7A1  # fold_in tag of training randomness (evaluation uses gsljax.evaluate.EVAL_STREAM)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training configuration (``configs/*.yaml``; unknown keys rejected).

    The defaults of the loss are the paper's A3C hyperparameters (Sec. V): lr 1e-4, discount 0.95,
    entropy 0.01, value 0.5, GAE τ = 1, 20 forward steps, max gradient norm 50.

    Attributes:
        env: the environment (:class:`gsljax.env.EnvConfig`).
        algorithm: ``"a2c"`` (one gradient step per rollout) or ``"ppo"`` (clipped, epochs × minibatches).
        num_envs: environments stepped in parallel.
        num_steps: steps per rollout (the paper's forward steps).
        total_env_steps: training budget; rounded up to whole chunks.
        updates_per_chunk: updates per jitted call of the CLI (one progress tick, one checkpoint).
        lr, gamma, gae_lambda, ent_coef, vf_coef, max_grad_norm: loss and optimiser (Adam).
        ppo_epochs, ppo_minibatches, ppo_clip: PPO only.
        normalize_advantages: standardise advantages per update.
        network: ``"auto"`` (``image`` for image observations, else ``grid``), ``"grid"``, ``"image"`` or
            ``"image_centred"`` (the image network re-centred on the agent; :mod:`gsljax.networks`).
        eval_episodes: episodes of the running ``E_source`` shown after every chunk (0 disables).
        seed: training seed; with ``seeds > 1`` the seeds ``seed, seed + 1, …`` train side by side (vmapped).
        seeds: independent runs in one program (``jax.vmap`` over the whole update; no device sharding).
    """

    env: EnvConfig = EnvConfig(observation="compact")
    algorithm: str = "a2c"
    num_envs: int = 256
    num_steps: int = 20
    total_env_steps: int = 2_000_000
    updates_per_chunk: int = 20
    lr: float = 1e-4
    gamma: float = 0.95
    gae_lambda: float = 1.0
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 50.0
    ppo_epochs: int = 4
    ppo_minibatches: int = 4
    ppo_clip: float = 0.2
    normalize_advantages: bool = False
    network: str = "auto"
    eval_episodes: int = 64
    seed: int = 0
    seeds: int = 1

    def __post_init__(self):
        if not isinstance(self.env, EnvConfig):
            raise ValueError(f"TrainConfig.env: expected an EnvConfig, got {type(self.env).__name__}")
        if self.algorithm not in ("a2c", "ppo"):
            raise ValueError(f"TrainConfig.algorithm: must be 'a2c' or 'ppo', got {self.algorithm!r}")
        for name in (
            "num_envs",
            "num_steps",
            "total_env_steps",
            "updates_per_chunk",
            "ppo_epochs",
            "seeds",
            "ppo_minibatches",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name}: must be an integer >= 1, got {v!r}")
        for name in ("eval_episodes", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"TrainConfig.{name}: must be an integer >= 0, got {v!r}")
        for name in ("lr", "max_grad_norm", "ppo_clip"):
            check_positive(f"TrainConfig.{name}", getattr(self, name))
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"TrainConfig.{name}: must be in [0, 1], got {v!r}")
        for name in ("ent_coef", "vf_coef"):
            if not float(getattr(self, name)) >= 0.0:
                raise ValueError(f"TrainConfig.{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.algorithm == "ppo" and (self.num_envs * self.num_steps) % self.ppo_minibatches:
            raise ValueError(
                f"TrainConfig.ppo_minibatches: must divide num_envs * num_steps = {self.num_envs * self.num_steps}"
            )
        try:
            networks.resolve(self.env.observation, self.network)
        except ValueError as err:
            raise ValueError(f"TrainConfig.network: {err}") from None

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_chunks(self) -> int:
        return max(1, math.ceil(self.total_env_steps / (self.steps_per_update * self.updates_per_chunk)))


# The README's main job (`python -m gsljax.train` with no --config; = configs/default.yaml): the best agent
# we have trained in about 15 minutes on the 2-core CPU. PPO on the egocentric window of the model's
# f_hat/u_hat/h channels beat Greedy within 0.1 M env steps; the agent-centred grid was the change that
# mattered (compact_model plateaued at ~38 vs Greedy's 31); see README "Training agents".
DEFAULT_RUN = {
    "env": {"reward": "concentration", "observation": "egocentric_model"},
    "algorithm": "ppo",
    "lr": 3e-4,
    "normalize_advantages": True,
    "num_envs": 256,
    "num_steps": 20,
    "total_env_steps": 5_120_000,
    "updates_per_chunk": 20,
}


class Transition(NamedTuple):
    """One collected step of every environment (leading axes ``(num_steps, num_envs)``)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    value: jax.Array
    log_prob: jax.Array
    ep_return: jax.Array  # return of the episode that ended at this step (where done)
    ep_length: jax.Array


@flax.struct.dataclass
class RunnerState:
    """Everything a run carries between updates; checkpointed whole, so a resumed run is bit-identical."""

    train_state: TrainState
    env_state: object
    obs: jax.Array
    key: jax.Array
    update: jax.Array


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over axis 0 (time).

    ``δ_t = r_t + γ V_{t+1} (1 - d_t) - V_t``, ``A_t = δ_t + γ λ (1 - d_t) A_{t+1}``; a ``done`` at ``t``
    means the next observation starts a new episode, so nothing is bootstrapped across it.

    Returns:
        ``(advantages, targets)`` with ``targets = advantages + values``.
    """

    def body(carry, xs):
        next_adv, next_value = carry
        r, v, d = xs
        keep = 1.0 - d.astype(v.dtype)
        delta = r + gamma * next_value * keep - v
        adv = delta + gamma * lam * keep * next_adv
        return (adv, v), adv

    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return adv, adv + values


def categorical(logits):
    """Log-probabilities and entropy of a categorical policy."""
    logp = jax.nn.log_softmax(logits)
    return logp, -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def actor_critic_loss(params, apply_fn, batch: Transition, adv, targets, config: TrainConfig):
    """Total loss and its parts: policy gradient (A2C) or clipped surrogate (PPO), value, entropy."""
    logits, value = apply_fn(params, batch.obs)
    logp_all, entropy = categorical(logits)
    logp = jnp.take_along_axis(logp_all, batch.action[..., None], -1)[..., 0]
    if config.normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    if config.algorithm == "ppo":
        ratio = jnp.exp(logp - batch.log_prob)
        clipped = jnp.clip(ratio, 1.0 - config.ppo_clip, 1.0 + config.ppo_clip)
        pg = -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))
    else:
        pg = -jnp.mean(logp * adv)
    value_loss = 0.5 * jnp.mean((value - targets) ** 2)
    ent = jnp.mean(entropy)
    total = pg + config.vf_coef * value_loss - config.ent_coef * ent
    return total, {"pg_loss": pg, "value_loss": value_loss, "entropy": ent}


def make_env(config: TrainConfig) -> GasSourceEnv:
    return GasSourceEnv(config.env)


def scoring_env(config: TrainConfig) -> GasSourceEnv:
    """The environment evaluations run: the training one with the cheapest reward (scores do not use it)."""
    return GasSourceEnv(dataclasses.replace(config.env, reward="model_free"))


def make_network(config: TrainConfig, env: GasSourceEnv):
    shape = env.observation_shape()
    net = networks.for_observation(config.env.observation, config.network, config.env.pixels_per_cell)
    return net, len(shape)


def make_train(config: TrainConfig):
    """Returns ``(train, init, update_chunk)`` pure functions for ``config``.

    ``train(key) -> (RunnerState, metrics)`` runs the whole budget in one compiled call (vmap it over
    keys for several seeds); the CLI instead calls ``init(key)`` once and ``update_chunk(runner)``
    (jitted) ``num_chunks`` times.
    """
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config: expected a TrainConfig, got {type(config).__name__}")
    env = make_env(config)
    env_params = env.default_params
    net, obs_ndim = make_network(config, env)
    n_env, n_steps = config.num_envs, config.num_steps

    def apply_fn(params, obs):
        return net.apply(params, networks.add_channel(obs, obs_ndim))

    def init(key):
        k_net, k_env, k_run = jax.random.split(jax.random.fold_in(key, TRAIN_STREAM), 3)
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, n_env), env_params)
        params = net.init(k_net, networks.add_channel(obs[:1], obs_ndim))
        tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))
        ts = TrainState.create(apply_fn=net.apply, params=params, tx=tx)
        return RunnerState(ts, env_state, obs, k_run, jnp.zeros((), jnp.int32))

    def update(runner: RunnerState, _):
        ts = runner.train_state

        # COLLECT TRAJECTORIES
        def env_step(carry, _):
            env_state, obs, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            logits, value = apply_fn(ts.params, obs)
            action = jax.random.categorical(k_act, logits).astype(jnp.int32)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
            obs2, env_state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, n_env), env_state, action, env_params
            )
            # The learner is float32 also where the model runs in float64 (grids above 15 cells a side).
            f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
            tr = Transition(
                obs, action, f32(reward), done, value, logp, f32(info["episode_return"]), info["episode_length"]
            )
            return (env_state, obs2, key), tr

        (env_state, obs, key), traj = jax.lax.scan(env_step, (runner.env_state, runner.obs, runner.key), None, n_steps)

        # ADVANTAGES
        _, last_value = apply_fn(ts.params, obs)
        adv, targets = gae(traj.reward, traj.value, traj.done, last_value, config.gamma, config.gae_lambda)

        # UPDATE NETWORK
        grad_fn = jax.value_and_grad(actor_critic_loss, has_aux=True)
        flat = jax.tree.map(lambda x: x.reshape((n_steps * n_env,) + x.shape[2:]), (traj, adv, targets))
        if config.algorithm == "a2c":
            (loss, parts), grads = grad_fn(ts.params, apply_fn, *flat, config)
            ts = ts.apply_gradients(grads=grads)
        else:

            def epoch(carry, k):
                ts = carry
                perm = jax.random.permutation(k, n_steps * n_env)
                mb = jax.tree.map(lambda x: x[perm].reshape((config.ppo_minibatches, -1) + x.shape[1:]), flat)

                def minibatch(ts, b):
                    (loss, parts), grads = grad_fn(ts.params, apply_fn, *b, config)
                    return ts.apply_gradients(grads=grads), (loss, parts)

                ts, out = jax.lax.scan(minibatch, ts, mb)
                return ts, out

            key, k_ep = jax.random.split(key)
            ts, (loss, parts) = jax.lax.scan(epoch, ts, jax.random.split(k_ep, config.ppo_epochs))
            loss, parts = jnp.mean(loss), jax.tree.map(jnp.mean, parts)

        done = traj.done.astype(jnp.float32)
        n_done = done.sum()
        metrics = {
            "loss": loss,
            **parts,
            "mean_reward": traj.reward.mean(),
            "episodes": n_done,
            "return_sum": (traj.ep_return * done).sum(),
            "length_sum": (traj.ep_length * done).sum(),
        }
        return RunnerState(ts, env_state, obs, key, runner.update + 1), metrics

    # init is jitted too: its outputs then carry exactly the types update_chunk returns (no recompile).
    init = jax.jit(init)

    @jax.jit
    def update_chunk(runner: RunnerState):
        runner, m = jax.lax.scan(update, runner, None, config.updates_per_chunk)
        return runner, _reduce(m)

    def train(key):
        runner = init(key)
        runner, m = jax.lax.scan(update, runner, None, config.updates_per_chunk * config.num_chunks)
        return runner, m

    return train, init, update_chunk


def _reduce(m):
    n = jnp.maximum(m["episodes"].sum(), 1.0)
    return {
        "loss": m["loss"].mean(),
        "pg_loss": m["pg_loss"].mean(),
        "value_loss": m["value_loss"].mean(),
        "entropy": m["entropy"].mean(),
        "mean_reward": m["mean_reward"].mean(),
        "episodes": m["episodes"].sum(),
        "mean_return": m["return_sum"].sum() / n,
        "mean_length": m["length_sum"].sum() / n,
    }


def host_params(params):
    """The parameters as NumPy arrays on this host (replicated over devices and processes when sharded), so
    evaluation runs locally, whatever devices or processes trained them."""
    return jax.device_get(params)


def seed_params(params, seeds: int) -> list:
    """The per-seed parameter trees of a (possibly seed-stacked) parameter tree."""
    if seeds == 1:
        return [params]
    return [jax.tree.map(lambda x, i=i: x[i], params) for i in range(seeds)]


def shard(runner: RunnerState, config: TrainConfig) -> RunnerState:
    """Places the environment batch over all devices (data parallel); parameters and keys replicated.

    Under ``jax.jit`` the update then runs sharded and the batch means in the loss (hence the gradients)
    become cross-device reductions. One device: returned unchanged.
    """
    devices = jax.devices()
    if len(devices) == 1:
        return runner
    if config.num_envs % len(devices):
        raise ValueError(f"TrainConfig.num_envs: {config.num_envs} does not split over {len(devices)} devices")
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("data",))
    batch, repl = NamedSharding(mesh, PartitionSpec("data")), NamedSharding(mesh, PartitionSpec())
    env_state, obs = jax.device_put((runner.env_state, runner.obs), batch)
    ts, key, update = jax.device_put((runner.train_state, runner.key, runner.update), repl)
    return RunnerState(ts, env_state, obs, key, update)


def agent_policy(config: TrainConfig, env: GasSourceEnv, deterministic: bool = True):
    """``policy(key, obs, state, params) -> action`` for a trained network (for :mod:`gsljax.evaluate`).

    ``deterministic`` (default, as A3C's usual test loop) takes the most probable action; ``False`` samples.
    Measured on a PPO agent (1000 episodes): argmax 38.1 ± 0.6 ``E_source`` and 7 % of episodes leaving the
    grid, sampling 40.4 ± 0.8 and 25 %.
    """
    net, obs_ndim = make_network(config, env)

    def policy(key, obs, state, params):
        del state
        logits, _ = net.apply(params, networks.add_channel(obs, obs_ndim))
        if deterministic:
            return jnp.argmax(logits).astype(jnp.int32)
        return jax.random.categorical(key, logits).astype(jnp.int32)

    return policy


# ---------------------------------------------------------------------------------------------------------
# Config files and the CLI


def parse_value(text: str):
    """A ``--set`` value as YAML (``1e-4`` -> float, ``[20, 20]`` -> list, ``ppo`` -> str)."""
    v = yaml.safe_load(text)
    if isinstance(v, str) and v.replace(".", "", 1).replace("e-", "", 1).replace("e", "", 1).isdigit():
        return float(v)
    return v


def load_config(path: str | None = None, overrides: list[str] = (), base: dict | None = None) -> TrainConfig:
    """A :class:`TrainConfig` from YAML (top-level keys are its fields) plus ``key=value`` overrides
    (dotted keys reach nested sections, e.g. ``env.reward=sources``). Unknown keys raise ``ValueError``.

    Without ``path`` the fields start from ``base`` (the CLI passes :data:`DEFAULT_RUN`) or the class defaults.
    """
    import copy

    data = copy.deepcopy(base) if base and not path else {}
    if path:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of TrainConfig fields")
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set: expected key=value, got {item!r}")
        key, text = item.split("=", 1)
        node = data
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {p} is not a section")
        node[parts[-1]] = parse_value(text)
    return config_lib.from_dict(TrainConfig, data, where=str(path) if path else "config")


class Checkpoints:
    """Orbax checkpoints of the :class:`RunnerState` after every chunk (atomic: written, then renamed)."""

    def __init__(self, directory: Path, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.manager = ocp.CheckpointManager(
            directory.resolve(), options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep)
        )

    def save(self, chunk: int, runner: RunnerState):
        self.manager.save(chunk, args=self.ocp.args.StandardSave(runner))
        self.manager.wait_until_finished()

    def latest(self):
        return self.manager.latest_step()

    def restore(self, chunk: int, like: RunnerState) -> RunnerState:
        """The checkpoint laid out as ``like``'s arrays are (its shardings: resuming on the devices it runs
        on), or on this host's first device for abstract leaves (scoring a run that trained on other devices
        or hosts, whose saved layout does not exist here)."""
        local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

        def abstract(x):
            if not hasattr(x, "shape"):
                return x
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding if isinstance(x, jax.Array) else local)

        return self.manager.restore(chunk, args=self.ocp.args.StandardRestore(jax.tree.map(abstract, like)))


CSV_FIELDS = [
    "chunk",
    "update",
    "env_steps",
    "episodes",
    "wall_s",
    "steps_per_s",
    "mean_return",
    "mean_length",
    "mean_reward",
    "loss",
    "pg_loss",
    "value_loss",
    "entropy",
    "eval_E_source",
]


def _tensorboard_writer(out: Path):
    """A ``tensorboardX.SummaryWriter`` on ``out / "tensorboard"`` (the optional ``tensorboard`` extra)."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError as err:
        raise ValueError("--tensorboard needs the tensorboardX package: pip install -e '.[tensorboard]'") from err
    return SummaryWriter(str(out / "tensorboard"))


def run(
    config: TrainConfig,
    out: Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    tensorboard: bool = False,
) -> RunnerState:
    """Trains with checkpoints and a CSV log in ``out``; ``resume`` continues from the latest checkpoint.

    ``stop_after`` ends after that many chunks of this call (to test resuming). ``tensorboard`` also writes
    every ``metrics.csv`` column as a scalar (step = env steps) under ``out / "tensorboard"``.
    """
    from tqdm.auto import tqdm

    from gsljax import evaluate

    # Several processes (--distributed): every one trains (the update is one SPMD program) and saves the
    # orbax checkpoint together (OUT must then be one shared directory); process 0 alone writes the config,
    # the CSV, TensorBoard and runs the evaluations, on a host copy of the (replicated) parameters.
    primary = jax.process_index() == 0
    writer = _tensorboard_writer(out) if tensorboard and primary else None

    if not resume and (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()):
        raise ValueError(f"--out: {out} already holds a run; continue it with --resume {out} or pick another --out")
    out.mkdir(parents=True, exist_ok=True)
    if primary:
        (out / "config.yaml").write_text(yaml.safe_dump(config_lib.to_dict(config), sort_keys=False))
    _, init, update_chunk = make_train(config)
    ckpt = Checkpoints(out / "checkpoints")
    keys = jnp.stack([jax.random.PRNGKey(config.seed + i) for i in range(config.seeds)])
    if config.seeds > 1:  # seeds side by side: the same update, vmapped
        init, update_chunk = jax.jit(jax.vmap(init)), jax.jit(jax.vmap(update_chunk))
        runner = init(keys)
    else:
        runner = shard(init(keys[0]), config)
    start = 0
    rows = []
    csv_path = out / "metrics.csv"
    if resume:
        last = ckpt.latest()
        if last is None:
            raise ValueError(f"--resume: no checkpoint in {out / 'checkpoints'}")
        runner = ckpt.restore(last, runner)
        runner = shard(runner, config) if config.seeds == 1 else runner
        start = last + 1
        if csv_path.exists():
            with open(csv_path) as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["chunk"]) <= last]

    env = scoring_env(config)
    eval_run = None
    if config.eval_episodes and primary:
        pol = agent_policy(config, env)
        eval_run = evaluate.make_rollout(env, pol, min(20, config.env.t_max))

    bar = tqdm(total=config.num_chunks, initial=start, desc="train", unit="chunk", disable=not (progress and primary))
    episodes = sum(int(r["episodes"]) for r in rows)
    done_chunks = 0
    for chunk in range(start, config.num_chunks):
        t0 = time.perf_counter()
        runner, m = update_chunk(runner)
        m = {k: np.mean(v) if k != "episodes" else np.sum(v) for k, v in jax.device_get(m).items()}
        wall = time.perf_counter() - t0
        steps = config.steps_per_update * config.updates_per_chunk
        e_src = float("nan")
        if eval_run is not None:
            scores = []
            for params in seed_params(host_params(runner.train_state.params), config.seeds):
                roll = evaluate.rollout(
                    env,
                    None,
                    config.eval_episodes,
                    seed=evaluate.DEFAULT_SEED + 1,
                    progress=False,
                    policy_params=params,
                    compiled=eval_run,
                )
                scores.append(evaluate.summarise("agent", roll, config.env.t_max, 0, config.env)["E_source"]["mean"])
            e_src = float(np.mean(scores))
        ckpt.save(chunk, runner)
        row = {
            "chunk": chunk,
            "update": int(np.max(runner.update)),
            "env_steps": int(np.max(runner.update)) * config.steps_per_update,
            "episodes": int(m["episodes"]),
            "wall_s": round(wall, 3),
            "steps_per_s": round(steps / wall, 1),
            **{
                k: float(m[k])
                for k in ("mean_return", "mean_length", "mean_reward", "loss", "pg_loss", "value_loss", "entropy")
            },
            "eval_E_source": e_src,
        }
        rows.append(row)
        if writer is not None:
            for k, v in row.items():
                if k not in ("chunk", "env_steps") and np.isfinite(v):
                    writer.add_scalar(f"train/{k}", v, row["env_steps"])
            writer.flush()
        if primary:
            with open(csv_path, "w", newline="") as fh:
                w = csv.DictWriter(fh, CSV_FIELDS)
                w.writeheader()
                w.writerows(rows)
        episodes += row["episodes"]
        bar.set_postfix(
            episodes=episodes,
            steps_s=f"{row['steps_per_s']:.0f}",
            ret=f"{row['mean_return']:.2f}",
            E_src=f"{e_src:.1f}",
        )
        bar.update(1)
        done_chunks += 1
        if stop_after is not None and done_chunks >= stop_after:
            break
    bar.close()
    if writer is not None:
        writer.close()
    return runner


def load_agent(run_dir: str | Path):
    """``(config, params)`` of a training run directory: its ``config.yaml`` and the latest checkpoint."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").exists():
        raise ValueError(f"checkpoint: {run_dir} has no config.yaml (expected a `python -m gsljax.train --out` dir)")
    cfg = load_config(str(run_dir / "config.yaml"))
    ckpt = Checkpoints(run_dir / "checkpoints")
    last = ckpt.latest()
    if last is None:
        raise ValueError(f"checkpoint: no checkpoint in {run_dir / 'checkpoints'}")
    _, init, _ = make_train(cfg)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(cfg.seeds)])
    like = jax.eval_shape(jax.vmap(init), keys) if cfg.seeds > 1 else jax.eval_shape(init, keys[0])
    return cfg, ckpt.restore(last, like).train_state.params


def final_evaluation(
    config: TrainConfig, params, out: Path, episodes: int, progress: bool = True, deterministic: bool = True
) -> dict:
    """The agent, Greedy and Random on the same held-out evaluation episodes -> ``eval.json`` and figures."""
    from gsljax import evaluate, plots, policies

    env = scoring_env(config)
    agent = agent_policy(config, env, deterministic)
    per_seed = seed_params(params, config.seeds)
    runs = {
        ("agent" if len(per_seed) == 1 else f"agent_seed{config.seed + i}"): (agent, p) for i, p in enumerate(per_seed)
    }
    runs["greedy"] = (policies.make("greedy", env.config), None)
    runs["random"] = (policies.make("random", env.config), None)
    results, summary = [], {}
    for name, (pol, pp) in runs.items():
        roll = evaluate.rollout(env, pol, episodes, evaluate.DEFAULT_SEED, progress=progress, policy_params=pp)
        res = evaluate.summarise(name, roll, config.env.t_max, evaluate.DEFAULT_SEED, config.env)
        results.append(res)
        summary[name] = {k: res[k] for k in ("E_source", "E_con", "mean_episode_length", "left_grid_fraction")}
        summary[name]["per_step"] = res["per_step"]
    if len(per_seed) > 1:  # across seeds: mean of the per-seed scores, standard error over seeds
        names = [n for n in summary if n.startswith("agent_seed")]
        summary["agent"] = {"seeds": names}
        for key in ("E_source", "E_con"):
            v = np.array([summary[n][key]["mean"] for n in names])
            summary["agent"][key] = {"mean": float(v.mean()), "se": float(v.std(ddof=1) / np.sqrt(v.size))}
    summary["episodes"] = episodes
    summary["seed"] = evaluate.DEFAULT_SEED
    summary["agent_actions"] = "argmax" if deterministic else "sampled"
    (out / "eval.json").write_text(json.dumps(summary, indent=1))
    plots.per_step_errors(results, out / "eval_per_step.png")
    plots.learning_curve(out / "metrics.csv", out / "learning_curve.png", reference=summary)
    return summary


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    try:
        return None if value in (None, "") else int(value)
    except ValueError:
        raise SystemExit(f"--distributed: ${name} must be an integer, got {value!r}") from None


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="YAML of TrainConfig fields (see configs/)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field, e.g. --set lr=3e-4 --set env.reward=sources",
    )
    ap.add_argument("--out", default="runs/default", help="run directory (config, metrics.csv, checkpoints)")
    ap.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its latest checkpoint")
    ap.add_argument(
        "--eval-episodes",
        type=int,
        default=1000,
        help="held-out episodes for the final agent/Greedy/Random evaluation (0 skips it)",
    )
    ap.add_argument("--seeds", type=int, help="train this many seeds side by side (vmapped); sets `seeds`")
    ap.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (one process per host; see README)",
    )
    ap.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="with --distributed: process 0's address (default $JAX_COORDINATOR_ADDRESS; none: auto-detect)",
    )
    ap.add_argument(
        "--num-processes",
        type=int,
        help="with --distributed: how many processes (default $JAX_NUM_PROCESSES; none: auto-detect)",
    )
    ap.add_argument(
        "--process-id",
        type=int,
        help="with --distributed: this process's index (default $JAX_PROCESS_ID; none: auto-detect)",
    )
    ap.add_argument(
        "--tensorboard",
        action="store_true",
        help="also log the metrics to OUT/tensorboard (needs the 'tensorboard' extra: tensorboardX)",
    )
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    multi = {"--coordinator": args.coordinator, "--num-processes": args.num_processes, "--process-id": args.process_id}
    if not args.distributed and any(v is not None for v in multi.values()):
        ap.error(f"{', '.join(k for k, v in multi.items() if v is not None)}: only with --distributed")
    if args.distributed:
        args.coordinator = args.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
        args.num_processes = args.num_processes if args.num_processes is not None else _env_int("JAX_NUM_PROCESSES")
        args.process_id = args.process_id if args.process_id is not None else _env_int("JAX_PROCESS_ID")
        if args.num_processes is not None and not 0 <= (args.process_id or 0) < args.num_processes:
            ap.error(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
        if "JAX_CPU_COLLECTIVES_IMPLEMENTATION" not in os.environ:  # CPU processes talk over gloo (GPUs: NCCL)
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    if args.eval_episodes < 0:
        ap.error("--eval-episodes must be >= 0")
    try:
        if args.resume:
            out = Path(args.resume)
            if not (out / "config.yaml").exists():
                raise ValueError(f"--resume: {out} has no config.yaml")
            cfg = load_config(str(out / "config.yaml"), args.set)
        else:
            out = Path(args.out)
            cfg = load_config(args.config, args.set + ([f"seeds={args.seeds}"] if args.seeds else []), base=DEFAULT_RUN)
    except ValueError as err:
        ap.error(str(err))
    if inverse.enable_float64_if_needed(cfg.env.shape):
        print(f"note: {cfg.env.shape[0]}x{cfg.env.shape[1]} needs the inverse model in float64; running in float64")
    print(
        f"training {cfg.algorithm} on {cfg.env.shape[0]}x{cfg.env.shape[1]}, reward {cfg.env.reward}, "
        f"observation {cfg.env.observation}: {cfg.num_chunks} chunks of "
        f"{cfg.updates_per_chunk * cfg.steps_per_update} env steps -> {out}"
    )
    if jax.process_count() > 1:
        print(
            f"process {jax.process_index()} of {jax.process_count()}: {len(jax.devices())} devices in all, "
            f"{len(jax.local_devices())} here; the environment batch is split over all of them"
        )
    t0 = time.perf_counter()
    try:
        runner = run(cfg, out, resume=bool(args.resume), progress=not args.quiet, tensorboard=args.tensorboard)
    except ValueError as err:
        ap.error(str(err))
    print(f"trained in {time.perf_counter() - t0:.0f} s")
    if args.eval_episodes and jax.process_index() == 0:
        summary = final_evaluation(cfg, host_params(runner.train_state.params), out, args.eval_episodes, not args.quiet)
        for name in ("agent", "greedy", "random"):
            e, c = summary[name]["E_source"], summary[name]["E_con"]
            print(f"{name:>7}: E_source {e['mean']:8.2f} ± {e['se']:.2f}   E_con {c['mean']:8.2f} ± {c['se']:.2f}")
        print(f"wrote {out / 'eval.json'}, {out / 'eval_per_step.png'}, {out / 'learning_curve.png'}")


if __name__ == "__main__":
    main()
