"""A planner as the agent's prior (gsljax.rl.prior): the rescaling by its definition, the agent with a silent
network is the planner, the trainer's stored log-probabilities are the prior-guided policy's, the refusals."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from gsljax import config as config_lib
from gsljax import policies
from gsljax.env import make
from gsljax.rl import actor_critic, agent, prior
from gsljax.training import run as train
from tests.conftest import TINY


def _rescale_by_hand(s, inside):
    ok = inside & np.isfinite(s)
    hi, lo = s[ok].max(), s[ok].min()
    z = (s - hi) / (hi - lo) if hi > lo else np.zeros_like(s)
    return np.where(ok, z, prior.OUTSIDE)


def test_rescale_is_linear_onto_the_unit_range():
    rng = np.random.default_rng(0)
    fn = jax.jit(prior.rescale)
    for _ in range(20):
        s = rng.lognormal(size=4) * 10.0 ** rng.integers(-8, 3)
        inside = rng.uniform(size=4) < 0.8
        inside[rng.integers(4)] = True
        if rng.uniform() < 0.3:
            s[rng.integers(4)] = -np.inf  # a planner's move with no plan
            inside[np.isfinite(s).argmax()] = True
        want = _rescale_by_hand(s, inside)
        got = np.asarray(fn(jnp.asarray(s, jnp.float32), jnp.asarray(inside)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        # A planner's scale and offset (its units) do not change the prior.
        offset = 0.5 * np.max(s[np.isfinite(s)])  # on the scores' own scale (float32 keeps their differences)
        moved = np.asarray(fn(jnp.asarray(3.7 * s + offset, jnp.float32), jnp.asarray(inside)))
        np.testing.assert_allclose(moved, want, rtol=1e-4, atol=1e-5)
    same = prior.rescale(jnp.full(4, 2.5), jnp.array([True, True, False, True]))
    np.testing.assert_array_equal(np.asarray(same), [0.0, 0.0, prior.OUTSIDE, 0.0])
    with jax.disable_jit():
        s = jnp.array([1.0, 3.0, 2.0, 0.5])
        np.testing.assert_allclose(np.asarray(prior.rescale(s, jnp.ones(4, bool))), [-0.8, 0.0, -0.4, -1.0])


def _walk_states(env, steps: int, key):
    """States along a random walk kept on the grid (the planners' interesting states: an evolving posterior)."""
    obs, state = env.reset(key)
    out = []
    for t in range(steps):
        _, inside = policies.neighbours(state.pos, env.config.shape)
        k = jax.random.fold_in(key, t)
        action = policies.pick(k, inside)
        obs, state, *_ = env.step(k, state, action)
        out.append((obs, state))
    return out


def test_agent_with_a_silent_network_is_the_planner():
    """The policy head zeroed, the agent's deterministic move is the planner's wherever the planner's best move is
    unique; its logits are the prior's, ``weight · z`` of the planner's own scores (vmap equals the loop)."""
    setting = ["prior=lookahead", "prior_horizon=2", "prior_criterion=window"]  # Greedy's prior: the trainer test
    cfg = train.load_config(None, TINY + ["env.t_max=30", "prior_weight=2.5", *setting])
    env = make(cfg.env)
    key = jax.random.PRNGKey(3)
    net_params = actor_critic.network(cfg)[0].init(key, env.reset(key)[0][None])
    head = [k for k in net_params["params"] if k.startswith("Dense")][-2]  # the logits (the last is the value)
    net_params["params"][head] = jax.tree.map(jnp.zeros_like, net_params["params"][head])
    act = agent.policy(cfg)
    options = {"horizon": 2, "criterion": "window"} if cfg.prior == "lookahead" else {}
    planner = policies.make(cfg.prior, cfg.env, **options)
    decide = jax.jit(lambda o, s: (act(None, o, s, net_params), act.scores(None, o, s, net_params)))
    states = _walk_states(env, 12, jax.random.PRNGKey(7))
    checked = 0
    for obs, state in states:
        a, logits = decide(obs, state)
        s = np.asarray(planner.scores(None, obs, state))
        _, inside = policies.neighbours(state.pos, cfg.env.shape)
        want = 2.5 * _rescale_by_hand(s, np.asarray(inside))
        np.testing.assert_allclose(np.asarray(logits), want, rtol=1e-4, atol=1e-5)
        top = np.sort(s[np.asarray(inside)])[::-1]
        if len(top) > 1 and top[0] - top[1] > 1e-4 * abs(top[0]):
            assert int(a) == int(planner(jax.random.PRNGKey(0), obs, state))
            checked += 1
    assert checked >= 6
    # vmap over the states equals the loop.
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[s for _, s in states])
    fn = cfg.prior_fn()
    np.testing.assert_allclose(
        np.asarray(jax.vmap(fn)(batch)), np.stack([np.asarray(fn(s)) for _, s in states]), rtol=1e-5, atol=1e-6
    )


def test_trainer_stores_the_prior_guided_policys_log_probabilities():
    """Collection samples from the network's logits plus the prior and stores both; the loss's log-probability of
    the stored action at the collecting parameters is the stored one (PPO's first ratio is exactly 1)."""
    cfg = train.load_config(None, TINY + ["prior=greedy", "prior_weight=4", "normalize_advantages=false"])
    init, update = actor_critic.make_update(cfg)
    runner = jax.jit(init)(jax.random.PRNGKey(0))
    params = runner.train_state.params
    _, _, _, traj = jax.jit(update.collect)(params, runner.env_state, runner.obs, runner.key)
    assert traj.prior.shape == traj.action.shape + (4,)
    p = np.asarray(traj.prior) / 4.0
    assert np.all(np.isclose(p.max(-1), 0.0))  # the planner's best move in every row
    assert np.all((p >= -1.0 - 1e-6) | np.isclose(p, prior.OUTSIDE))
    net, ndim = actor_critic.network(cfg)
    logits, _ = actor_critic.apply_network(net, params, traj.obs, ndim)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits + traj.prior), traj.action[..., None], -1)[..., 0]
    np.testing.assert_allclose(np.asarray(logp), np.asarray(traj.log_prob), rtol=1e-5, atol=1e-5)
    without = jnp.take_along_axis(jax.nn.log_softmax(logits), traj.action[..., None], -1)[..., 0]
    assert float(jnp.max(jnp.abs(without - traj.log_prob))) > 0.1  # the prior is in the policy
    # The loss sees the same policy: at the collecting parameters every ratio is 1, so PPO's surrogate is -mean(A).
    adv = jnp.asarray(np.random.default_rng(0).normal(size=traj.reward.shape), jnp.float32)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), (traj, adv, traj.value))
    _, parts = actor_critic.actor_critic_loss(
        params, lambda p, o: actor_critic.apply_network(net, p, o, ndim), *flat, cfg
    )
    np.testing.assert_allclose(float(parts["pg_loss"]), -float(adv.mean()), rtol=1e-4, atol=1e-6)
    _, ent = actor_critic.categorical(logits + traj.prior)
    np.testing.assert_allclose(float(parts["entropy"]), float(ent.mean()), rtol=1e-5)
    # The planner's best move is taken far more often than a uniform policy would (1/4).
    assert float(np.mean(np.take_along_axis(p, np.asarray(traj.action)[..., None], -1) == 0.0)) > 0.6


def test_prior_settings_refused_and_saved():
    for bad, field in [("prior=infotaxis", "prior"), ("prior_horizon=9", "prior_horizon"),
                       ("prior_criterion=entropy", "prior_criterion"), ("prior_weight=0", "prior_weight"),
                       ("prior_weight=nan", "prior_weight")]:  # fmt: skip
        with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
            train.load_config(None, TINY + ["prior=lookahead", bad])
    with pytest.raises(ValueError, match="TrainConfig.prior: a planner's prior is for one robot"):
        train.load_config(None, TINY + ["prior=greedy", "env.robots=2"])
    cfg = train.load_config(None, TINY + ["prior=lookahead", "prior_horizon=3", "prior_weight=1.5"])
    back = config_lib.from_dict(actor_critic.TrainConfig, yaml.safe_load(yaml.safe_dump(config_lib.to_dict(cfg))))
    assert back == cfg and back.prior_fn() is cfg.prior_fn()
    assert dataclasses.replace(cfg, prior=None).prior_fn() is None
    with pytest.raises(ValueError, match="give the state"):
        env = make(cfg.env)
        obs, _ = env.reset(jax.random.PRNGKey(0))
        agent.policy(cfg).scores(None, obs, None, jax.tree.map(jnp.zeros_like, agent.abstract_params(cfg)))


@pytest.mark.slow  # an integration check (a prior-guided run trained, scored and deployed): the slow tier
def test_a_prior_guided_run_is_scored_and_deployed_with_its_prior(tmp_path):
    """A run trained with Greedy as its prior keeps it wherever it acts: a ``Mission`` driven by it moves by the
    network's logits plus ``prior_weight`` times Greedy's rescaled scores (here from the network and the planner
    by hand), and ``evaluate --checkpoint`` scores that policy (the same run saved without its prior scores
    otherwise)."""
    import shutil

    from gsljax.env import GasSourceEnv
    from gsljax.evaluation import evaluate
    from gsljax.field.mission import Mission

    out = tmp_path / "run"
    sets = TINY + ["prior=greedy", "prior_weight=3", "total_env_steps=1024"]
    train.main(sum((["--set", s] for s in sets), []) + ["--out", str(out), "--quiet", "--eval-episodes", "0"])
    cfg, params = agent.load(out)
    assert (cfg.prior, cfg.prior_weight) == ("greedy", 3.0)
    net, ndim = actor_critic.network(cfg)
    greedy = policies.make("greedy", cfg.env)
    field = np.add.outer(np.linspace(0.0, 0.3, 5), np.linspace(0.1, 0.0, 5))  # readings rising towards +x
    m = Mission(area=(5, 5), grid=(5, 5), wind=(0.0, 0.0), diffusivity=1.0, policy=str(out), max_rate=1.0,
                start=(2.5, 2.5))  # fmt: skip
    moved_by_prior = 0
    for _ in range(6):
        cell = np.asarray(m.state.pos)
        m.observe(*(cell + 0.5), float(field[cell[0], cell[1]]))
        obs = GasSourceEnv(m._core.env_config).get_obs(m.state)
        logits = np.asarray(actor_critic.apply_network(net, params, obs, ndim)[0])
        _, inside = policies.neighbours(m.state.pos, (5, 5))
        inside = np.asarray(inside)
        z = _rescale_by_hand(np.asarray(greedy.scores(None, obs, m.state)), inside)
        best = int(np.argmax(np.where(inside, logits + 3.0 * z, -np.inf)))
        moved_by_prior += best != int(np.argmax(np.where(inside, logits, -np.inf)))
        assert m.next_waypoint() == m.area.centre(np.asarray(m.state.pos) + policies.MOVES[best])
    assert moved_by_prior >= 1  # the prior decided a move the network alone would not have made
    # The evaluator scores the prior-guided policy: the same weights saved without the prior score otherwise.
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    text = (bare / "config.yaml").read_text()
    assert "prior: greedy" in text
    (bare / "config.yaml").write_text(text.replace("prior: greedy", "prior: null"))
    scores = []
    for run in (out, bare):
        argv = ["--checkpoint", str(run), "--episodes", "8", "--out", str(tmp_path / f"{run.name}.json")]
        res = evaluate.main(argv + ["--no-figures", "--quiet"])
        scores.append(np.asarray(res["scores"]["E_source"]))  # per episode, the agent alone
    assert np.all(np.isfinite(scores[0])) and not np.allclose(scores[0], scores[1])
