"""The rollout engine: policies played on many held-out episodes in one jitted, batched program.

:func:`rollout` runs the episodes batched (``vmap`` over episodes in cache-sized pieces of ~``PIECE_ROWS``
rows per device, ``lax.scan`` over time, a Python loop over chunks of steps for the progress bar) and
records ``e_source[t] = EMD(û[t], u)`` and ``e_con[t] = ‖f̂[t] - f‖₂`` for ``t = 0 … T_max`` (the last value
repeated after the episode ends); :func:`rollouts` does so for several policies on the same episodes in one
program. :func:`gsljax.evaluation.scores.summarise` turns them into the scores; the CLIs on top are
``python -m gsljax.evaluate`` (:mod:`gsljax.evaluation.evaluate`) and ``python -m gsljax.robustness``.

Evaluation episodes are drawn from ``fold_in(PRNGKey(seed), EVAL_STREAM)``; the trainer draws from other
streams, so evaluation scenarios are never trained on.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import cache, devices, inverse, metrics
from gsljax.batching import where_apply
from gsljax.env import EnvConfig, EnvParams, GasSourceEnv, make
from gsljax.evaluation.scores import summarise
from gsljax.policies import team

EVAL_STREAM = 0x0E7A1  # fold_in tag of the evaluation episodes
DEFAULT_SEED = 0
RUNNING_SEED = DEFAULT_SEED + 1  # the trainer's running evaluation: episodes disjoint from the final one's
PIECE_ROWS = 256  # rows per device a rollout's batch is cut to (rollouts: cache-sized pieces)


def episode_keys(seed: int) -> jax.Array:
    """The root key of the evaluation episodes for ``seed`` (disjoint from training's streams)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM)


def scoring_env(config: EnvConfig) -> GasSourceEnv:
    """The environment scores are computed in: ``config`` with the cheapest reward (scores do not use it); a
    :class:`gsljax.env.TeamEnv` for a team."""
    return make(dataclasses.replace(config, reward="model_free"))


def _errors(state, emd: metrics.EMDOptions, counted=None, held=None, significance: float = 0.0):
    """``(e_source, e_con)`` of one state: ``e_source`` the EMD of the reported source map (``significance``,
    :func:`gsljax.inverse.source_map`). With ``counted`` (a boolean scalar) and ``held`` (the episode's
    last ``e_source``), the EMD is computed only where the step counts (``held`` elsewhere): under ``vmap``
    :func:`gsljax.batching.where_apply` runs it on the counted rows only, so an ended episode's rows (a
    Random walk that left the grid, the rest of its ``T_max`` steps) pay no EMD."""
    post, scen = state.sbl.post, state.scenario
    support = scen.source_cells.shape[-2]

    def source(u_mean, u_var, u_true):
        return metrics.emd_unchecked(inverse.source_map(u_mean, u_var, significance), u_true, support, emd)

    args = (post.u_mean, post.u_var, scen.u)
    e_src = source(*args) if counted is None else where_apply(counted, source, args, held)
    return e_src, metrics.l2_error(post.f_mean, scen.f)


def _record(state, e_src, e_con):
    """What the rollout keeps per episode while it is alive (held after it ends)."""
    post = state.sbl.post
    return {"e_source": e_src, "e_con": e_con, "pos": state.pos, "u_mean": post.u_mean, "f_var": post.f_var}


def _broken(state):
    """``True`` where the model's posterior holds NaN or inf (counted by the scores, never averaged in)."""
    post = state.sbl.post
    fields = (post.f_mean, post.f_var, post.u_mean, post.u_var)
    return ~functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(a), axis=(-2, -1)) for a in fields])


def _frozen(alive, new, old):
    return jax.tree.map(lambda a, b: jnp.where(alive.reshape(alive.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _layout(groups: int, episodes: int, ndev: int):
    """Where each episode of each policy sits in a rollout's batch of ``groups`` policies on ``episodes``
    episodes over ``ndev`` devices: every device holds ``per = ceil(episodes / ndev)`` rows of every policy,
    policy after policy, so that a device's rows of one policy are one static slice (each policy runs on
    its own rows only). Returns ``episode`` ``(n,)`` (the episode of each row; rows past the last episode
    repeat it and are dropped) and ``rows`` ``(groups, episodes)`` (the row of each policy's episode)."""
    per = -(-episodes // ndev)
    dev, rem = np.divmod(np.arange(groups * per * ndev), groups * per)
    episode = np.minimum(dev * per + rem % per, episodes - 1).astype(np.int32)
    e = np.arange(episodes)
    rows = (e // per) * (groups * per) + np.arange(groups)[:, None] * per + e % per
    return episode, rows


def _rollout_steps(env: GasSourceEnv, policy: Callable, emd: metrics.EMDOptions, episodes: int):
    """``start(keys, episode, root, params) -> (carry, first)`` and ``one(carry, t, params, policy_params)``,
    untraced.

    ``policy`` acts on a device's whole rows (:func:`_stacked`); ``episode`` (a traced ``(n,)`` array) is
    each row's episode among ``episodes``: its rows draw that episode's per-step keys, so each policy's rows
    are the rollout it would have alone, in any batch."""
    sig = env.config.inverse.significance
    errors = devices.vmap(functools.partial(_errors, emd=emd, significance=sig))
    counted_errors = devices.vmap(lambda state, counted, held: _errors(state, emd, counted, held, sig))
    acts = devices.per_device(policy, in_axes=(0, 0, 0, None))

    def start(key, episode, root, params):
        obs, state = devices.vmap(env.reset, in_axes=(0, None))(key, params)
        e_src, e_con = errors(state)
        n = e_src.shape[0]
        carry = {
            "key": root,  # the steps' keys: fold_in(root, t), split per episode
            "episode": episode,
            "obs": obs,
            "state": state,
            "alive": jnp.ones(n, bool),
            "t_end": jnp.zeros(n, jnp.int32),
            "left": jnp.zeros(n, bool),
            "broken": _broken(state),
            "last": _record(state, e_src, e_con),
        }
        return carry, {"e_source": e_src, "e_con": e_con, "pos": state.pos}

    def one(carry, t, params, pp):
        def per_row(key):  # one key per episode, the same for every policy and batch
            return jax.random.split(key, episodes)[carry["episode"]]

        k_pol, k_env = jax.random.split(jax.random.fold_in(carry["key"], t))
        actions = acts(per_row(k_pol), carry["obs"], carry["state"], pp)
        obs, state, _, terminated, truncated, info = devices.vmap(env.step, in_axes=(0, 0, 0, None))(
            per_row(k_env), carry["state"], actions, params
        )
        # Scores follow the episode's own last state (info["final_state"]: the returned state is the next
        # episode's where one ended); a step that left the grid measured nothing and is not counted.
        final = info["final_state"]
        counted = carry["alive"] & ~info["left_grid"]
        e_src, e_con = counted_errors(final, counted, carry["last"]["e_source"])
        last = _frozen(counted, _record(final, e_src, e_con), carry["last"])
        carry = {
            "key": carry["key"],
            "episode": carry["episode"],
            "obs": obs,
            "state": state,
            "alive": carry["alive"] & ~(terminated | truncated),
            "t_end": jnp.where(counted, t, carry["t_end"]),
            "left": carry["left"] | (carry["alive"] & info["left_grid"]),
            "broken": carry["broken"] | (counted & _broken(final)),
            "last": last,
        }
        return carry, {k: last[k] for k in ("e_source", "e_con", "pos")}

    return start, one


_FIRST = ("e_source", "e_con", "pos")


def _outcome(carry, examples):  # what rollout() reads from the final carry (the examples: those rows)
    last = carry["last"]
    return carry["t_end"], carry["left"], carry["broken"], last["u_mean"][examples], last["f_var"][examples]


@functools.cache
def _stacked(policies: tuple[Callable, ...]) -> Callable:
    """``act(keys, obs, state, params)`` on a device's rows, which are ``len(policies)`` equal blocks
    (:func:`_layout`): block ``g`` acted in by ``policies[g]`` (``policy(key, obs, state, policy_params)``,
    vmapped) with ``params[g]``. Each policy runs on its own rows only. One function per tuple: one
    compiled rollout."""

    def act(keys, obs, state, params):
        m = keys.shape[0] // len(policies)
        out = []
        for g, (pol, pp) in enumerate(zip(policies, params, strict=True)):
            block = jax.tree.map(lambda x: x[g * m : (g + 1) * m], (keys, obs, state))  # noqa: B023
            out.append(jnp.asarray(jax.vmap(pol, in_axes=(0, 0, 0, None))(*block, pp), jnp.int32))
        return out[0] if len(out) == 1 else jnp.concatenate(out)

    keys = [getattr(p, "program_key", None) for p in policies]
    if all(k is not None for k in keys):
        act.program_key = repr(tuple(keys))
    return act


@functools.cache
def make_rollout(env: GasSourceEnv, policy: Callable, chunk: int, emd: metrics.EMDOptions, params_tree, layout):
    """``start(keys, episode, root, params_leaves) -> (carry_leaves, first, u_true0)`` and ``advance(carry_leaves,
    t0, params_leaves, policy_params) -> (carry_leaves, ys, outcome)``: ``chunk`` steps of every row of
    ``policy(keys, obs, state, policy_params)`` (:func:`_stacked`: ``groups`` policies, each on its own
    rows) per call, ``e_source`` by ``emd``; ``layout = (groups, piece, devices, episodes)``: a batch holds
    ``piece`` of the ``episodes`` for every policy (:func:`_layout`). Memoised: equal environments with
    the same policies share one compiled rollout; new weights never recompile. Flat lists of arrays in
    and out, so :func:`gsljax.cache.program` can store the programs when ``policy`` has a ``program_key``
    (all gsljax-built policies do): a later process runs them without tracing."""
    start, one = _rollout_steps(env, policy, emd, layout[3])
    examples = _layout(*layout[:3])[1][:, 0]  # the rows of each policy's first episode
    carry_tree = {}

    def start_flat(keys, episode, root, params_leaves):
        carry, first = start(keys, episode, root, params_tree.unflatten(params_leaves))
        leaves, carry_tree["tree"] = jax.tree.flatten(carry)
        return leaves, tuple(first[k] for k in _FIRST), carry["state"].scenario.u[0]

    def advance_flat(leaves, t0, params_leaves, pp_leaves, pp_tree):
        if "tree" not in carry_tree:  # the start program came from the store: trace it for the carry's tree
            n = leaves[0].shape[0] if leaves[0].ndim else leaves[1].shape[0]
            rows = jax.ShapeDtypeStruct((n,), jnp.int32)
            keys, root = jax.ShapeDtypeStruct((n, 2), jnp.uint32), jax.ShapeDtypeStruct((2,), jnp.uint32)
            jax.eval_shape(start_flat, keys, rows, root, params_leaves)
        carry = carry_tree["tree"].unflatten(leaves)
        params, pp = params_tree.unflatten(params_leaves), pp_tree.unflatten(pp_leaves)
        steps = t0 + jnp.arange(chunk, dtype=jnp.int32)
        carry, ys = jax.lax.scan(lambda c, t: one(c, t, params, pp), carry, steps)
        return jax.tree.leaves(carry), tuple(ys[k] for k in _FIRST), _outcome(carry, examples)

    key = getattr(policy, "program_key", None)
    static = None if key is None else (env.config, key, chunk, emd, str(params_tree), layout)
    start_p = cache.program("rollout_start", start_flat, static=static)
    advance_programs = {}

    def advance(leaves, t0, params_leaves, pp):
        pp_leaves, pp_tree = jax.tree.flatten(pp)
        prog = advance_programs.get(pp_tree)
        if prog is None:
            fn = functools.partial(advance_flat, pp_tree=pp_tree)
            st = None if static is None else (*static, str(pp_tree))
            prog = advance_programs[pp_tree] = cache.program("rollout_advance", fn, static=st)
        return prog(leaves, jnp.asarray(t0, jnp.int32), params_leaves, pp_leaves)

    return start_p, advance


def rollout(
    env: GasSourceEnv,
    policy: Callable,
    episodes: int,
    seed: int = DEFAULT_SEED,
    params: EnvParams | None = None,
    *,
    chunk: int = 20,
    progress: bool = True,
    policy_params=None,
    emd: metrics.EMDOptions = metrics.SCORES,
) -> dict:
    """Runs ``episodes`` evaluation episodes of ``policy`` to ``T_max`` and returns NumPy arrays.

    Args:
        env: the environment.
        policy: ``policy(key, obs, state) -> action`` (a baseline from :mod:`gsljax.policies`), or
            ``policy(key, obs, state, policy_params)`` when ``policy_params`` is given (a trained agent).
        episodes: number of episodes (batched, in pieces of ~``PIECE_ROWS`` rows per device).
        seed: evaluation seed; episodes come from :func:`episode_keys`.
        params: :class:`EnvParams`.
        chunk: steps per jitted call (the progress bar ticks once per call).
        progress: show a progress bar.
        policy_params: traced policy parameters (network weights).
        emd: the EMD of ``e_source`` (default: the scores' OTT Sinkhorn; ``EMDOptions("dual")`` the exact dual).

    Returns:
        dict with ``e_source``, ``e_con`` ``(episodes, T_max + 1)`` (held at the last value after the
        episode ends), ``t_end`` ``(episodes,)`` (``t'`` of eqs. 17-18), ``left_grid`` ``(episodes,)``,
        ``nonfinite`` ``(episodes,)`` (the model's posterior held NaN or inf at some step of the episode),
        ``pos`` ``(episodes, T_max + 1, 2)``, and ``example``: episode 0's true ``u``, final ``u_mean``,
        ``f_var``, ``t_end`` and path.
    """
    return rollouts(env, [(policy, policy_params)], episodes, seed, params, chunk=chunk, progress=progress, emd=emd)[0]


def rollouts(
    env: GasSourceEnv,
    runs,
    episodes: int,
    seed: int = DEFAULT_SEED,
    params: EnvParams | None = None,
    *,
    chunk: int = 20,
    progress: bool = True,
    emd: metrics.EMDOptions = metrics.SCORES,
) -> list[dict]:
    """:func:`rollout` of several policies on the same ``episodes`` in one batched program: one compile
    for all of them, and each policy's result the one it gets alone (the same episodes, the same per-step
    keys; tested to float32 round-off).

    Each policy acts on its own rows only (:func:`_layout`), so stacking costs nothing per step; the
    episodes run in pieces of about :data:`PIECE_ROWS` rows per device through the one program.

    Args:
        runs: ``(policy, policy_params)`` pairs, as :func:`rollout`'s ``policy`` and ``policy_params``
            (``None``: a baseline ``policy(key, obs, state)``).
        the rest: as :func:`rollout`.

    Returns:
        one :func:`rollout` dict per run, in order.
    """
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"episodes: must be an integer >= 1, got {episodes!r}")
    runs = list(runs)
    if not runs:
        raise ValueError("runs: give at least one (policy, policy_params) pair")
    groups = len(runs)
    ndev = len(jax.local_devices()) if jax.process_count() == 1 else 1  # as devices.batch_mesh splits them
    # Episodes go in pieces of ~PIECE_ROWS rows per device, piece after piece through one program (the
    # same shapes): a 1000-episode Greedy rollout ran 36.4 s in one batch of 500 rows per device, 32.4 s
    # in two of 250; three policies in one batch of 1500 rows per device 45 s per 1000 episodes.
    piece = -(-episodes // -(-episodes * groups // (PIECE_ROWS * ndev)))
    pieces = -(-episodes // piece)
    local, rows = _layout(groups, piece, ndev)
    n = local.size
    params = env.default_params if params is None else params
    t_max = env.config.t_max
    chunk = max(1, min(chunk, t_max))
    policy = _stacked(tuple(pol if pp is not None else _ignore_params(pol) for pol, pp in runs))
    params_leaves, params_tree = jax.tree.flatten(devices.replicate(params, n))
    layout = (groups, piece, ndev, episodes)
    start, advance = make_rollout(env, policy, chunk, emd, params_tree, layout)  # memoised per (env, policies)
    all_keys = jax.random.split(episode_keys(seed), episodes)
    root = jax.random.fold_in(all_keys[0], 1)  # the steps' keys, whatever the pieces
    pp = devices.replicate(tuple(pp for _, pp in runs), n)
    desc = f"{episodes} episodes" + (f" x {groups} policies" if groups > 1 else "")
    bar = _progress(t_max * pieces, progress, desc)
    parts = []
    for k in range(pieces):
        episode = np.minimum(k * piece + local, episodes - 1).astype(np.int32)  # past the last: repeated, dropped
        rows_in = devices.shard_batch((all_keys[episode], jnp.asarray(episode)))  # every core; same results
        carry, first, u0 = start(*rows_in, root, params_leaves)
        carry = devices.shard_batch(carry, n)  # placed as advance returns it: one program for every call
        out = [{key: np.asarray(v)[None] for key, v in zip(_FIRST, first, strict=True)}]
        t = 1
        while t <= t_max:
            carry, ys, outcome = advance(carry, t, params_leaves, pp)
            m = min(chunk, t_max - t + 1)
            out.append({key: np.asarray(v)[:m] for key, v in zip(_FIRST, ys, strict=True)})
            t += chunk
            bar.update(m)
        ys = {key: np.concatenate([o[key] for o in out], 0).swapaxes(0, 1) for key in out[0]}
        keep = rows[:, : min(piece, episodes - k * piece)]  # (groups, this piece's episodes)
        t_end, left, broken = (np.asarray(a) for a in outcome[:3])
        parts.append({"t_end": t_end[keep], "left_grid": left[keep], "nonfinite": broken[keep]})
        parts[-1].update({key: ys[key][keep] for key in _FIRST})
        if k == 0:
            u_mean0, f_var0 = (np.asarray(a) for a in outcome[3:])
            example0 = {"u_true": np.asarray(u0), "t_end": t_end[rows[:, 0]], "pos": ys["pos"][rows[:, 0]]}
    bar.close()
    joined = {key: np.concatenate([p[key] for p in parts], 1) for key in parts[0]}  # (groups, episodes, ...)
    results = []
    for g in range(groups):
        example = {
            "u_true": example0["u_true"],
            "u_mean": u_mean0[g],
            "f_var": f_var0[g],
            "t_end": int(example0["t_end"][g]),
            "pos": example0["pos"][g],
        }
        results.append({**{key: v[g] for key, v in joined.items()}, "example": example})
    return results


@functools.cache
def _ignore_params(policy):
    """``policy(key, obs, state)`` as ``policy(key, obs, state, params)`` (one wrapper per policy)."""

    def wrapped(k, o, s, pp):
        return policy(k, o, s)

    if getattr(policy, "program_key", None) is not None:
        wrapped.program_key = policy.program_key
    return wrapped


def release_programs() -> None:
    """Drops every memoised rollout program (they go with their last reference; no global JAX cache clear).

    For a process that scores many worlds in turn (``gsljax.evaluation.robustness``): XLA:CPU maps ~1 400 memory regions
    per rollout program here and Linux allows 65 530 per process, so a study holding every world's programs
    crashed in its 23rd world."""
    import gc

    make_rollout.cache_clear()
    _ignore_params.cache_clear()
    gc.collect()


def _progress(total, enabled, desc):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=not enabled, leave=False)


def greedy_config(env_config: EnvConfig) -> EnvConfig:
    """The config Greedy is scored in: the cheapest observation and reward. Greedy reads the model's state,
    never the observation, and the state depends on neither: runs that differ only in them share its scores
    and one program."""
    return dataclasses.replace(env_config, observation="compact", reward="model_free")


def running_greedy(env_config: EnvConfig, episodes: int) -> dict:
    """Greedy on the trainer's running-evaluation episodes (``episodes`` of :data:`RUNNING_SEED` in
    ``env_config``): ``{"E_source": {mean, se}, "E_con": {mean, se}}``, the level a run's running
    ``E_source`` (``metrics.csv``) compares with. Those few episodes are not the final evaluation's 1000,
    and their level differs by more than the agents do (64 of the 14 × 14 Table 1 episodes: Greedy 33.85 ±
    1.84 against 30.97 ± 0.40 on the 1000). Scored in :func:`greedy_config`."""
    env = scoring_env(greedy_config(env_config))
    roll = rollout(env, team.baseline("greedy", env.config), episodes, RUNNING_SEED, progress=False)
    res = summarise("greedy", roll, env.config.t_max, RUNNING_SEED, env.config)
    return {k: res[k] for k in ("E_source", "E_con")}
