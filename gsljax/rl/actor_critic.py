"""The actor-critic algorithm, PureJaxRL-style: A2C (the paper's A3C made synchronous) or PPO.

``make_train(config)`` returns ``train(key)``: the whole run as ``lax.scan``s under one ``jax.jit``
(collect ``num_steps`` steps of ``num_envs`` environments -> GAE -> update). ``jax.vmap(train)(keys)``
trains several seeds. The CLI (:mod:`gsljax.training.run`) runs the very same ``update`` in chunks
(:func:`make_chunks`) for progress, logs and checkpoints; the two paths are tested equal.

Example (``jax.eval_shape`` traces the whole run without computing it; ``jax.jit(train)(key)`` runs it):
    >>> import jax
    >>> from gsljax import config
    >>> from gsljax.rl import actor_critic
    >>> cfg = config.load(actor_critic.TrainConfig, overrides=["env.scenario.shape=[5, 5]",
    ...     "env.scenario.border=1", "env.scenario.max_sources=1", "env.t_max=4", "num_envs=4",
    ...     "num_steps=4", "ppo_minibatches=2", "updates_per_chunk=2", "total_env_steps=32"])
    >>> train = actor_critic.make_train(cfg)
    >>> runner, metrics = jax.eval_shape(train, jax.random.PRNGKey(0))
    >>> cfg.num_updates, metrics["loss"].shape, runner.obs.shape
    (2, (2,), (4, 5, 5, 6))
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState

from gsljax import devices
from gsljax.batching import where_apply
from gsljax.config import convert_fields
from gsljax.env import EnvConfig, make
from gsljax.rl import networks
from gsljax.rl import prior as prior_lib
from gsljax.rl.moves import allowed_moves, mask_walls

TRAIN_STREAM = 0x7A1  # fold_in tag of training randomness (evaluation uses gsljax.evaluation.rollout.EVAL_STREAM)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training configuration (``configs/*.yaml``; unknown keys rejected, values converted).

    ``TrainConfig()`` is the main job, what ``python -m gsljax.train`` runs (``configs/default.yaml``):
    PPO on the agent-centred window of the model's maps with the concentration reward, 5.12 M env steps,
    the learning rate 3e-4 annealed linearly to 0 (``lr_anneal``: over seeds 0-5 0.818 ± 0.004 x Greedy,
    against the constant rate's 0.833 ± 0.012 with three times the spread), 4 epochs x 4 minibatches (2 x 8,
    as many gradient steps with half the gradient flops, trained 10-40 % faster on the two CPUs of
    2026-12-19 and scored 0.864 ± 0.007 x Greedy over seeds 0-2 against 4 x 4's 0.836 ± 0.009;
    docs/training.md "What the default agent scores"). The other loss settings are the paper's A3C ones (Sec. V:
    discount 0.95, entropy 0.01, value 0.5, GAE τ = 1, 20 forward steps, max gradient norm 50); its lr 1e-4
    A2C recipe is in ``configs/agents/``.

    Attributes:
        env: the environment (:class:`gsljax.env.EnvConfig`).
        algorithm: ``"ppo"`` (clipped, epochs × minibatches) or ``"a2c"`` (one gradient step per rollout); for a team
            (``env.robots > 1``) both are independent learners sharing one network (IPPO, independent A2C), and
            ``"mappo"`` is PPO with a centralised critic on the team's observations
            (:class:`gsljax.rl.networks.CentralisedCritic`; docs/teams.md "Training a team").
        num_envs: environments stepped in parallel.
        num_steps: steps per rollout (the paper's forward steps).
        total_env_steps: training budget; rounded up to whole chunks.
        updates_per_chunk: updates per jitted call of the CLI (one progress tick, one checkpoint).
        lr, gamma, gae_lambda, ent_coef, vf_coef, max_grad_norm: loss and optimiser (Adam).
        lr_anneal: the learning rate falls linearly over the run, ``lr · (1 - u / num_updates)`` in update
            ``u`` (PureJaxRL's ``ANNEAL_LR``; the last update steps with ``lr / num_updates``). The
            run's length is an argument of the compiled chunk, not part of it, so one compile serves every
            budget; an annealed run continued to a larger total (``--resume --set total_env_steps=``) steps
            on the new schedule from where it is, which is not the run the larger total gives in one go.
        ppo_epochs, ppo_minibatches, ppo_clip: PPO only.
        normalize_advantages: standardise advantages per update.
        network: ``"auto"`` (``image`` for image observations, else ``grid``), ``"grid"``, ``"image"`` or
            ``"image_centred"`` (the image network re-centred on the agent; :mod:`gsljax.rl.networks`).
        eval_episodes: episodes of the running ``E_source`` (0 disables it).
        eval_every: chunks between running evaluations (the last chunk is always evaluated); 5 by
            default: one evaluation of 64 episodes costs about a quarter of a chunk's training here.
        seed: training seed; with ``seeds > 1`` the seeds ``seed, seed + 1, …`` train in one run.
        seeds: independent runs in one run directory (one checkpoint, one CSV of their means and spreads):
            on CPU one after another through the one-seed program, so seed ``seed + i`` is exactly the run
            of that seed alone; on an accelerator (or ``--vmap-seeds``) side by side in one program
            (``jax.vmap`` over the whole update). See :func:`gsljax.training.run.make_seed_chunks`.
        init_from: a finished one-seed run's directory, or ``None``: start from its agent's weights (its latest
            checkpoint) instead of a random initialisation — a fine-tune, e.g. of the main job in other worlds.
            The network must be the same (the same observation and ``network``); the optimiser starts afresh
            and every seed starts from those weights (:func:`gsljax.training.run.initial_weights`).
        train_noise_temper: the ``SBLConfig.noise_temper`` of the estimate the agent learns on (its observations
            and rewards in training; 1, default: untempered), or ``None``: ``env.inverse``'s. The run is scored
            (the running and final evaluations) and deployed (``gsljax.evaluate``, ``Mission``, the robot) on
            ``env.inverse``'s own estimate, tempered by default: trained tempered the main job's agent scored
            worse in the matched world (seed 1 +0.58 ± 0.21), trained untempered and deployed tempered level with
            untempered (+0.135 ± 0.030) and far better under sensor errors (docs/model.md §5k). :attr:`train_env`.
        prior: ``None`` (default) or a planner whose move scores, rescaled, are added to the policy's logits
            (``"greedy"``, ``"lookahead"``): the agent learns a residual on it (:mod:`gsljax.rl.prior`; one robot).
        prior_horizon, prior_criterion: the ``"lookahead"`` prior's horizon (1 … 4) and criterion
            (:data:`gsljax.policies.planners.CRITERIA`); ``"window"``, Greedy's, by default.
        prior_weight: the prior's logit for the best move over the worst (> 0).
    """

    env: EnvConfig = EnvConfig()
    algorithm: str = "ppo"
    num_envs: int = 256
    num_steps: int = 20
    total_env_steps: int = 5_120_000
    updates_per_chunk: int = 20
    lr: float = 3e-4
    lr_anneal: bool = True
    gamma: float = 0.95
    gae_lambda: float = 1.0
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 50.0
    ppo_epochs: int = 4
    ppo_minibatches: int = 4
    ppo_clip: float = 0.2
    normalize_advantages: bool = True
    network: str = "auto"
    eval_episodes: int = 64
    eval_every: int = 5
    seed: int = 0
    seeds: int = 1
    init_from: str | None = None
    train_noise_temper: float | None = 1.0
    prior: str | None = None
    prior_horizon: int = 2
    prior_criterion: str = "window"
    prior_weight: float = 3.0

    def __post_init__(self):
        ints = ("num_envs", "num_steps", "total_env_steps", "updates_per_chunk", "ppo_epochs", "ppo_minibatches")
        convert_fields(
            self,
            positive=("lr", "max_grad_norm", "ppo_clip", "prior_weight"),
            at_least={**dict.fromkeys((*ints, "seeds", "eval_every"), 1), "eval_episodes": 0, "seed": 0},
        )
        if not isinstance(self.env, EnvConfig):
            raise ValueError(f"TrainConfig.env: expected an EnvConfig, got {type(self.env).__name__}")
        if self.algorithm not in ("a2c", "ppo", "mappo"):
            raise ValueError(f"TrainConfig.algorithm: must be 'a2c', 'ppo' or 'mappo', got {self.algorithm!r}")
        if self.algorithm == "mappo" and self.env.robots == 1:
            raise ValueError("TrainConfig.algorithm: 'mappo' trains a team's centralised critic; set env.robots > 1")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"TrainConfig.{name}: must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("ent_coef", "vf_coef"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"TrainConfig.{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.algorithm != "a2c" and (self.num_envs * self.num_steps) % self.ppo_minibatches:
            raise ValueError(
                f"TrainConfig.ppo_minibatches: must divide num_envs * num_steps = {self.num_envs * self.num_steps}"
            )
        try:
            networks.resolve(self.env.observation, self.network)
        except ValueError as err:
            raise ValueError(f"TrainConfig.network: {err}") from None
        if self.train_noise_temper is not None:
            try:  # SBLConfig checks the temper's range
                dataclasses.replace(self.env.inverse, noise_temper=self.train_noise_temper)
            except ValueError as err:
                raise ValueError(f"TrainConfig.train_noise_temper: {err}") from None
        prior_lib.check(self.prior, self.prior_horizon, self.prior_criterion)
        if self.prior is not None and self.env.robots > 1:
            raise ValueError("TrainConfig.prior: a planner's prior is for one robot; set env.robots = 1 or prior: null")

    def prior_fn(self, env: EnvConfig | None = None):
        """The prior logits ``fn(state) -> (4,)`` of :attr:`prior` on ``env``'s grid (default :attr:`env`), or
        ``None`` without a prior (:func:`gsljax.rl.prior.make`)."""
        env = self.env if env is None else env
        return prior_lib.make(env, self.prior, self.prior_horizon, self.prior_criterion, self.prior_weight)

    @property
    def train_env(self) -> EnvConfig:
        """The environment the agent learns in: ``env`` with ``train_noise_temper``'s estimate (``env`` itself
        where no noise term is learnt: the temper weighs only the learnt ones, docs/model.md §5k)."""
        inv = self.env.inverse
        if self.train_noise_temper in (None, inv.noise_temper) or not any(inv.learnt_terms):
            return self.env
        return dataclasses.replace(self.env, inverse=dataclasses.replace(inv, noise_temper=self.train_noise_temper))

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_chunks(self) -> int:
        return max(1, math.ceil(self.total_env_steps / (self.steps_per_update * self.updates_per_chunk)))

    @property
    def num_updates(self) -> int:
        """Updates of the whole run: ``num_chunks × updates_per_chunk``."""
        return self.num_chunks * self.updates_per_chunk


class Transition(NamedTuple):
    """One collected step of every environment (leading axes ``(num_steps, num_envs)``)."""

    obs: jax.Array  # (T, N, *obs_shape) float32
    action: jax.Array  # (T, N) int32; a team's fields (T, N, R) (one sample per robot), ep_* (T, N)
    reward: jax.Array  # (T, N) float32
    terminated: jax.Array  # (T, N) bool: the episode ended in a terminal state (nothing follows it)
    truncated: jax.Array  # (T, N) bool: the episode was cut at T_max (its return would have gone on)
    final_value: jax.Array  # (T, N) float32: V(final observation) where truncated and not terminated, else 0
    value: jax.Array  # (T, N) float32
    log_prob: jax.Array  # (T, N) float32, of the action under the rollout's policy
    ep_return: jax.Array  # (T, N) return of the episode that ended at this step (where done)
    ep_length: jax.Array  # (T, N) int32
    allowed: jax.Array | None = None  # (T, N, 4) bool, the moves through no wall (on a floor; None in the open area)
    prior: jax.Array | None = None  # (T, N, 4) float32, the planner's prior logits (TrainConfig.prior; else None)


@flax.struct.dataclass
class RunnerState:
    """Everything a run carries between updates; checkpointed whole, so a resumed run is bit-identical."""

    train_state: TrainState
    env_state: object  # EnvState batched over (num_envs,)
    obs: jax.Array  # (num_envs, *obs_shape)
    key: jax.Array
    update: jax.Array  # () int32, updates done


def gae(rewards, values, ends, last_value, gamma: float, lam: float, final_values=None):
    """Generalised advantage estimation over axis 0 (time), time limits bootstrapped.

    ``δ_t = r_t + γ V'_t - V_t`` with ``V'_t = V_{t+1}`` inside an episode and ``V'_t = b_t`` where it
    ended at ``t`` (``ends``: terminated or truncated), ``A_t = δ_t + γ λ (1 - e_t) A_{t+1}``: nothing
    flows across an episode boundary. ``b_t`` (``final_values``) is ``V(final observation)`` for a
    truncation (the episode's return would have gone on; PureJaxRL's and CleanRL's fix of the time-limit
    bias) and 0 for a termination; ``None`` treats every end as terminal.

    Returns:
        ``(advantages, targets)`` with ``targets = advantages + values``.
    """
    if final_values is None:
        final_values = jnp.zeros_like(values)

    def body(carry, xs):
        next_adv, next_value = carry
        r, v, e, b = xs
        end = e.astype(v.dtype)
        delta = r + gamma * (next_value * (1.0 - end) + b * end) - v
        adv = delta + gamma * lam * (1.0 - end) * next_adv
        return (adv, v), adv

    xs = (rewards, values, ends, final_values)
    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), xs, reverse=True)
    return adv, adv + values


def categorical(logits):
    """Log-probabilities and entropy of a categorical policy."""
    logp = jax.nn.log_softmax(logits)
    return logp, -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def actor_critic_loss(params, apply_fn, batch: Transition, adv, targets, config: TrainConfig, axis_name=None):
    """Total loss and its parts: policy gradient (A2C) or clipped surrogate (PPO), value, entropy.

    ``axis_name``: the batch is one device's share of a minibatch split over that ``shard_map`` axis (equal
    shares); the advantages are then standardised with the whole minibatch's mean and spread, so the
    devices' mean gradient is the gradient of the whole minibatch's loss.
    """
    logits, value = apply_fn(params, batch.obs)
    if batch.prior is not None:  # the policy is the network's logits plus the planner's (gsljax.rl.prior)
        logits = logits + batch.prior
    logp_all, entropy = categorical(mask_walls(logits, batch.allowed))
    logp = jnp.take_along_axis(logp_all, batch.action[..., None], -1)[..., 0]
    if config.normalize_advantages:
        if axis_name is None:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        else:
            mean = jax.lax.pmean(adv.mean(), axis_name)
            var = jax.lax.pmean(jnp.mean((adv - mean) ** 2), axis_name)
            adv = (adv - mean) / (jnp.sqrt(var) + 1e-8)
    if config.algorithm != "a2c":  # PPO, MAPPO
        ratio = jnp.exp(logp - batch.log_prob)
        clipped = jnp.clip(ratio, 1.0 - config.ppo_clip, 1.0 + config.ppo_clip)
        pg = -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))
    else:
        pg = -jnp.mean(logp * adv)
    value_loss = 0.5 * jnp.mean((value - targets) ** 2)
    ent = jnp.mean(entropy)
    total = pg + config.vf_coef * value_loss - config.ent_coef * ent
    return total, {"pg_loss": pg, "value_loss": value_loss, "entropy": ent}


@functools.cache
def network(config: TrainConfig) -> tuple:
    """``(module, obs_ndim)``: the actor-critic of ``config`` and one robot's observation's rank (2: no channel
    axis; a team's observation has the robots' axis before it, docs/model.md §11). MAPPO's module takes the team's
    observations whole (:class:`gsljax.rl.networks.CentralisedCritic`)."""
    obs_ndim = len(make(config.env).observation_shape()) - (config.env.robots > 1)
    net = networks.for_observation(config.env.observation, config.network, config.env.pixels_per_cell)
    if config.algorithm == "mappo":
        net = networks.CentralisedCritic(actor=net)
    return net, obs_ndim


def apply_network(net, params, obs, obs_ndim: int):
    """``(logits, value)`` of ``obs`` with any leading axes (environments, a team's robots: each robot's
    observation is one sample of the one shared network, IPPO's parameter sharing): ``(..., 4)`` and ``(...)``.
    MAPPO's :class:`gsljax.rl.networks.CentralisedCritic` keeps the robots' axis, the last before the observation;
    given one robot's observation (deployed) its actor alone answers (the value is then 0)."""
    central = isinstance(net, networks.CentralisedCritic)
    if central and obs.ndim == obs_ndim:  # one robot's observation: the actor alone
        logits, _ = net.actor.apply({"params": params["params"]["actor"]}, networks.add_channel(obs, obs_ndim))
        return logits, jnp.zeros((), logits.dtype)
    keep = obs_ndim + central  # the axes a sample of the network has
    lead = obs.shape[: obs.ndim - keep]
    x = obs.reshape((-1,) + obs.shape[len(lead) :]) if len(lead) != 1 else obs
    logits, value = net.apply(params, networks.add_channel(x, obs_ndim))
    return logits.reshape(lead + logits.shape[-1 - central :]), value.reshape(
        lead + value.shape[value.ndim - central :]
    )


def make_update(config: TrainConfig):
    """``(init, update)``: ``init(key) -> RunnerState`` and one ``update(runner, _) -> (runner, metrics)``
    (collect, GAE, gradient steps), both pure and unjitted; :func:`make_train` and :func:`make_chunks`
    scan the same ``update``."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config: expected a TrainConfig, got {type(config).__name__}")
    env = make(config.train_env)  # a team (robots > 1): IPPO, one network shared by the robots (§11)
    env_params = env.default_params
    prior_fn = config.prior_fn(config.train_env)  # on the estimate the agent learns on
    net, obs_ndim = network(config)
    n_env, n_steps, team = config.num_envs, config.num_steps, config.env.robots > 1

    def apply_fn(params, obs):
        return apply_network(net, params, obs, obs_ndim)

    def critic(params, one_obs):  # V of one environment's observation (a team's: one per robot)
        return apply_fn(params, one_obs[None])[1][0].astype(jnp.float32)

    # Several devices: the gradient steps run per device under shard_map (XLA's automatic partitioning
    # gathered every shuffled minibatch onto each device: PPO trained 7 330 env-steps/s on two devices
    # against 10 550 on one; per device 13 750, benchmarks/history/2026-12-22-results-log.md "Devices").
    mesh = devices.batch_mesh(n_env)
    grad_fn = jax.value_and_grad(actor_critic_loss, has_aux=True)

    def apply(ts, grads, lr_scale):
        if not config.lr_anneal:
            return ts.apply_gradients(grads=grads)
        # Adam's step is linear in its learning rate, so scaling the update is stepping with lr · lr_scale.
        updates, opt_state = ts.tx.update(grads, ts.opt_state, ts.params)
        updates = jax.tree.map(lambda u: u * lr_scale.astype(u.dtype), updates)
        return ts.replace(step=ts.step + 1, params=optax.apply_updates(ts.params, updates), opt_state=opt_state)

    def gradient_steps(ts, data, key, lr_scale, axis_name=None):
        """A2C's one step or PPO's epochs × minibatches on ``data = (traj, adv, targets)`` ``(T, N, ...)``
        with the learning rate ``lr · lr_scale`` (with ``axis_name``: this device's ``N``; minibatches drawn
        per device, gradients averaged)."""
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), data)
        size = flat[1].shape[0]
        if axis_name is not None:  # each device its own shuffle
            key = jax.random.fold_in(key, jax.lax.axis_index(axis_name))

        def step(ts, b):
            (loss, parts), grads = grad_fn(ts.params, apply_fn, *b, config, axis_name)
            if axis_name is not None:
                grads, loss, parts = jax.lax.pmean((grads, loss, parts), axis_name)
            return apply(ts, grads, lr_scale), (loss, parts)

        if config.algorithm == "a2c":
            ts, (loss, parts) = step(ts, flat)
            return ts, loss, parts

        def epoch(ts, k):
            perm = jax.random.permutation(k, size)
            mb = jax.tree.map(lambda x: x[perm].reshape((config.ppo_minibatches, -1) + x.shape[1:]), flat)
            return jax.lax.scan(step, ts, mb)

        ts, (loss, parts) = jax.lax.scan(epoch, ts, jax.random.split(key, config.ppo_epochs))
        return ts, jnp.mean(loss), jax.tree.map(jnp.mean, parts)

    def env_step_one(key, state, action, params, net_params):
        # One environment's step; each device runs its own rows (devices.vmap). Truncated episodes
        # bootstrap from V(final observation); only those rows run the critic.
        obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)
        boot = truncated & ~terminated
        zero = jnp.zeros(action.shape, jnp.float32)
        final_value = where_apply(boot, lambda o: critic(net_params, o), (info["final_observation"],), zero)
        return obs, state, reward, terminated, truncated, info, final_value

    def init(key):
        k_net, k_env, k_run = jax.random.split(jax.random.fold_in(key, TRAIN_STREAM), 3)
        obs, env_state = devices.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, n_env), env_params)
        params = net.init(k_net, networks.add_channel(obs[:1], obs_ndim))
        tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))
        ts = TrainState.create(apply_fn=net.apply, params=params, tx=tx)
        return RunnerState(ts, env_state, obs, k_run, jnp.zeros((), jnp.int32))

    def collect(params, env_state, obs, key):
        """``num_steps`` steps of every environment under the policy ``params``: ``(env_state, obs, key, traj)``
        (``traj`` a :class:`Transition`); on a floor the policy samples among the moves through no wall."""

        def env_step(carry, _):
            env_state, obs, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            logits, value = apply_fn(params, obs)
            prior = None if prior_fn is None else devices.vmap(prior_fn)(env_state)
            logits = logits if prior is None else logits + prior
            allowed = None if env_state.scenario.obstacles is None else jax.vmap(allowed_moves)(env_state)
            logits = mask_walls(logits, allowed)
            action = jax.random.categorical(k_act, logits).astype(jnp.int32)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], -1)[..., 0]
            obs2, env_state, reward, terminated, truncated, info, final_value = devices.vmap(
                env_step_one, in_axes=(0, 0, 0, None, None)
            )(jax.random.split(k_env, n_env), env_state, action, env_params, params)
            if team:  # the team's reward and ends are every robot's (IPPO: one sample per robot)
                each = functools.partial(jnp.broadcast_to, shape=action.shape)
                reward, terminated, truncated = (
                    each(reward[:, None]),
                    each(terminated[:, None]),
                    each(truncated[:, None]),
                )
            # The learner is float32 also where the model runs in float64 (grids above 15 cells a side).
            f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
            tr = Transition(
                obs,
                action,
                f32(reward),
                terminated,
                truncated,
                f32(final_value),
                value,
                logp,
                f32(info["episode_return"]),
                info["episode_length"],
                allowed,
                prior,
            )
            return (env_state, obs2, key), tr

        (env_state, obs, key), traj = jax.lax.scan(env_step, (env_state, obs, key), None, n_steps)
        return env_state, obs, key, traj

    def update(runner: RunnerState, _, total_updates=None):
        """One update; ``total_updates`` (the run's length, may be traced) sets ``lr_anneal``'s schedule."""
        if config.lr_anneal and total_updates is None:
            raise ValueError("TrainConfig.lr_anneal: the update needs the run's total_updates")
        ts = runner.train_state
        if config.lr_anneal:
            done = runner.update.astype(jnp.float32)
            lr_scale = jnp.clip(1.0 - done / jnp.asarray(total_updates, jnp.float32), 0.0, 1.0)
        else:
            lr_scale = jnp.ones((), jnp.float32)

        # COLLECT TRAJECTORIES
        env_state, obs, key, traj = collect(ts.params, runner.env_state, runner.obs, runner.key)

        # ADVANTAGES
        _, last_value = apply_fn(ts.params, obs)
        ends = traj.terminated | traj.truncated
        adv, targets = gae(traj.reward, traj.value, ends, last_value, config.gamma, config.gae_lambda, traj.final_value)

        # UPDATE NETWORK
        key, k_ep = jax.random.split(key)
        if mesh is None:
            ts, loss, parts = gradient_steps(ts, (traj, adv, targets), k_ep, lr_scale)
        else:  # each device steps on its own rows; gradients averaged over devices (data parallel)
            from jax.sharding import PartitionSpec as P

            local = functools.partial(gradient_steps, axis_name="batch")
            ts, loss, parts = jax.shard_map(
                local, mesh=mesh, in_specs=(P(), P(None, "batch"), P(), P()), out_specs=P(), check_vma=False
            )(ts, (traj, adv, targets), k_ep, lr_scale)

        done = (ends[..., 0] if team else ends).astype(jnp.float32)  # episodes, not robots
        metrics = {
            "loss": loss,
            **parts,
            "mean_reward": traj.reward.mean(),
            "episodes": done.sum(),
            "return_sum": (traj.ep_return * done).sum(),
            "length_sum": (traj.ep_length * done).sum(),
            "lr": config.lr * lr_scale,
        }
        return RunnerState(ts, env_state, obs, key, runner.update + 1), metrics

    update.collect = collect  # for the tests: what one update collects
    return init, update


def make_train(config: TrainConfig):
    """``train(key) -> (RunnerState, metrics)``: the whole budget, ``config.num_updates`` updates, as one
    pure function (``jax.jit`` it; ``jax.vmap`` it over keys for several seeds). ``metrics`` holds one
    entry per update (see :func:`reduce_metrics` for the chunk summaries the CLI logs)."""
    init, update = make_update(config)

    def train(key):
        runner = init(key)
        return jax.lax.scan(
            functools.partial(update, total_updates=config.num_updates), runner, None, config.num_updates
        )

    return train


def make_chunks(config: TrainConfig):
    """Jitted ``(init, update_chunk)`` for the CLI: ``update_chunk(runner, total_updates) -> (runner, summary)``
    runs ``updates_per_chunk`` updates of :func:`make_train`'s scan; ``num_chunks`` calls are the whole run.
    ``total_updates`` (``config.num_updates``) is traced: only ``lr_anneal`` reads it.
    Memoised: runs in one process whose configs differ only in the budget, the seeds, the running
    evaluation or ``init_from`` (which the update does not read; the key is ``init``'s argument, the weights
    :func:`gsljax.training.run.initial_weights`'s) share the compiled chunk."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config: expected a TrainConfig, got {type(config).__name__}")
    return _make_chunks(
        dataclasses.replace(config, total_env_steps=1, eval_episodes=0, eval_every=1, seed=0, seeds=1, init_from=None)
    )


@functools.cache
def _make_chunks(config: TrainConfig):
    init, update = make_update(config)

    @jax.jit
    def update_chunk(runner: RunnerState, total_updates):
        step = functools.partial(update, total_updates=total_updates)
        runner, m = jax.lax.scan(step, runner, None, config.updates_per_chunk)
        return runner, reduce_metrics(m)

    # init is jitted too: its outputs then carry exactly the types update_chunk returns (no recompile).
    return jax.jit(init), update_chunk


def reduce_metrics(m: dict) -> dict:
    """Per-update metrics (leading axis: updates) -> one summary: means, episodes summed, mean episode
    return and length over the episodes that ended."""
    n = jnp.maximum(m["episodes"].sum(), 1.0)
    out = {k: m[k].mean() for k in ("loss", "pg_loss", "value_loss", "entropy", "mean_reward", "lr")}
    out["episodes"] = m["episodes"].sum()
    out["mean_return"] = m["return_sum"].sum() / n
    out["mean_length"] = m["length_sum"].sum() / n
    return out
