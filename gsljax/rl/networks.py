"""Flax actor-critic networks: a CNN for the paper's image observations, a small one for compact grids."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsljax.grid import centred_window


def _mlp_heads(x, hidden, num_actions):
    """Flattens ``(..., h, w, c)`` features, the MLP of ``hidden`` widths, then policy logits and a value."""
    x = x.reshape(x.shape[:-3] + (-1,))
    for width in hidden:
        x = nn.relu(nn.Dense(width)(x))
    logits = nn.Dense(num_actions, kernel_init=nn.initializers.orthogonal(0.01))(x)
    value = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(x)[..., 0]
    return logits, value


class GridActorCritic(nn.Module):
    """For compact ``(nx, ny, k)`` observations: an MLP on the flattened grid, then policy logits and a value.

    Measured on this CPU at 5120 samples: 2.9 µs forward and 7.2 µs gradient per sample, against 96 and
    558 µs for two 32-channel 3 × 3 convolutions (XLA's CPU convolutions, their gradients above all, are
    slow), so the environment, not the network, sets the pace.
    """

    num_actions: int = 4
    hidden: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        return _mlp_heads(obs, self.hidden, self.num_actions)


def _blocks(x: jax.Array, p: int) -> jax.Array:
    """``(..., h·p, w·p, c)`` -> ``(..., h, w, p·p·c)``: the non-overlapping ``p × p`` blocks, each flattened."""
    oh, ow, c = x.shape[-3] // p, x.shape[-2] // p, x.shape[-1]
    x = x.reshape(x.shape[:-3] + (oh, p, ow, p, c))
    return jnp.swapaxes(x, -4, -3).reshape(x.shape[:-5] + (oh, ow, p * p * c))


class PatchConv(nn.Module):
    """A convolution with kernel = stride = ``patch`` and ``"SAME"`` padding, as one matmul on patches.

    The same function and parameters (``kernel`` ``(p, p, c, features)``, ``bias``) as
    ``nn.Conv(features, (p, p), strides=(p, p))``, computed by cutting the padded image into its
    non-overlapping ``p × p`` patches: on this CPU XLA's convolution and above all its gradient are much
    slower than the equivalent matmul (gradient of the image network 107 -> 82 µs per sample).
    """

    features: int
    patch: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.patch
        h, w, c = x.shape[-3:]
        oh, ow = -(-h // p), -(-w // p)
        ph, pw = oh * p - h, ow * p - w  # "SAME": the smaller half of the padding before
        x = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [(ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)])
        x = _blocks(x, p)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (p, p, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return x @ kernel.reshape(p * p * c, self.features) + bias


class ImageActorCritic(nn.Module):
    """For ``(H, W, c)`` images in ``[0, 255]`` (the paper's ``I1`` and the Agent A/B/GT stacks).

    A patch convolution with kernel = stride = ``patch`` (the pixels per cell, so one patch is about
    one cell, agent line included), then an MLP; one cheap convolution keeps the image path within a
    few times the compact one on CPU.
    """

    num_actions: int = 4
    patch: int = 4
    channels: int = 16
    hidden: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = obs / 255.0
        x = nn.relu(PatchConv(self.channels, self.patch, name="Conv_0")(x))
        return _mlp_heads(x, self.hidden, self.num_actions)


def image_cells(obs: jax.Array, p: int) -> jax.Array:
    """``(..., nx·p + 2, ny·p + 2, c)`` images -> ``(..., nx, ny, p·p·c)``: each cell's pixels, frame dropped."""
    h, w = obs.shape[-3:-1]
    nx, ny = (h - 2) // p, (w - 2) // p
    if (nx * p + 2, ny * p + 2) != (h, w):
        raise ValueError(f"image of {h} x {w} pixels is not a grid of {p}-pixel cells inside a 1-pixel frame")
    return _blocks(obs[..., 1:-1, 1:-1, :], p)


def agent_cell(obs: jax.Array, p: int) -> jax.Array:
    """``(..., 2)`` int32: the agent's cell, read from an image: the only cell with pixels at 0 in channel 0
    (its line; unvisited cells are 16, visited ones 32 and up)."""
    zeros = jnp.sum(image_cells(obs[..., :1], p) == 0, axis=-1)  # (..., nx, ny)
    ny = zeros.shape[-1]
    flat = jnp.argmax(zeros.reshape(zeros.shape[:-2] + (-1,)), axis=-1).astype(jnp.int32)
    return jnp.stack([flat // ny, flat % ny], -1)


class CentredImageActorCritic(nn.Module):
    """For the paper's images: per-cell features, re-centred on the agent, then an MLP.

    Each cell's ``p × p`` pixels (all channels) go through one dense layer (``channels`` features, the
    patch convolution of :class:`ImageActorCritic` aligned with the cells); the agent's cell is read from
    the image itself (:func:`agent_cell`: its line of 0s) and the feature map is cut to the window centred on
    it (:func:`gsljax.grid.centred_window`). The MLP then sees the world relative to the agent, as a convolution's
    translation equivariance would let a CNN do, at the cost of the patch network: it need not learn every
    agent position separately. The input is still only the image.
    """

    num_actions: int = 4
    patch: int = 4
    channels: int = 16
    hidden: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        cell = agent_cell(obs, self.patch)
        x = nn.relu(nn.Dense(self.channels, name="cell")(image_cells(obs / 255.0, self.patch)))
        batch = x.shape[:-3]
        x = jax.vmap(centred_window)(x.reshape((-1,) + x.shape[-3:]), cell.reshape((-1, 2)))
        x = x.reshape(batch + x.shape[1:])
        return _mlp_heads(x, self.hidden, self.num_actions)


class CentralisedCritic(nn.Module):
    """MAPPO's actor-critic for a team: ``actor`` (one robot's network, shared by the robots) on each robot's
    observation, and a critic on the team's — every robot's observation stacked along the channels, the robot's own
    first, then the others' in robot order after it — an MLP of ``hidden`` widths. Input ``(..., R, h, w, c)``,
    output ``(..., R, 4)`` logits and ``(..., R)`` values (the actor's own value head unused). Deployed, only the
    actor acts (its parameters ``params["params"]["actor"]``)."""

    actor: nn.Module
    hidden: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        logits, _ = self.actor(obs)
        robots = obs.shape[-4]
        joint = jnp.concatenate([jnp.roll(obs, -k, axis=-4) for k in range(robots)], -1)
        _, value = GridActorCritic(hidden=self.hidden, name="critic")(joint)
        return logits, value


NETWORKS = {"grid": GridActorCritic, "image": ImageActorCritic, "image_centred": CentredImageActorCritic}


def for_observation(observation: str, name: str = "auto", pixels_per_cell: int = 4) -> nn.Module:
    """The network for an observation: ``"auto"`` picks ``image`` for image observations, else ``grid``.

    The measurements matrix ``O`` ``(nx, ny)`` is given a channel axis by the trainer.
    """
    name = resolve(observation, name)
    return GridActorCritic() if name == "grid" else NETWORKS[name](patch=pixels_per_cell)


def resolve(observation: str, name: str = "auto") -> str:
    """The network name for ``observation`` (``"auto"``: ``image`` for image observations, else ``grid``);
    raises ``ValueError`` for an unknown network or one that does not take the observation."""
    if name == "auto":
        return "image" if observation.startswith("image") else "grid"
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; choose 'auto' or one of {sorted(NETWORKS)}")
    if name.startswith("image") != observation.startswith("image"):
        raise ValueError(
            f"{name!r} does not take observation {observation!r} "
            "(image networks take the image observations, 'grid' the others)"
        )
    return name


def add_channel(obs: jax.Array, ndim: int) -> jax.Array:
    """``(..., nx, ny)`` -> ``(..., nx, ny, 1)`` when an observation has no channel axis (``ndim == 2``)."""
    return obs[..., None] if ndim == 2 else obs


__all__ = [
    "NETWORKS",
    "CentralisedCritic",
    "CentredImageActorCritic",
    "GridActorCritic",
    "ImageActorCritic",
    "PatchConv",
    "add_channel",
    "agent_cell",
    "for_observation",
    "resolve",
    "image_cells",
]
