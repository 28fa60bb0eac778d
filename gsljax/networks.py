"""Flax actor-critic networks: a CNN for the paper's image observations, a small one for compact grids."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def _heads(x, num_actions):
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
        x = obs.reshape(obs.shape[:-3] + (-1,))
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return _heads(x, self.num_actions)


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
        x = x.reshape(x.shape[:-3] + (oh, p, ow, p, c))
        x = jnp.swapaxes(x, -4, -3).reshape(x.shape[:-5] + (oh, ow, p * p * c))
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
        x = x.reshape(x.shape[:-3] + (-1,))
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return _heads(x, self.num_actions)


NETWORKS = {"grid": GridActorCritic, "image": ImageActorCritic}


def for_observation(observation: str, name: str = "auto", pixels_per_cell: int = 4) -> nn.Module:
    """The network for an observation: ``"auto"`` picks ``image`` for image observations, else ``grid``.

    The measurements matrix ``O`` ``(nx, ny)`` is given a channel axis by the trainer.
    """
    if name == "auto":
        name = "image" if observation.startswith("image") else "grid"
    if name not in NETWORKS:
        raise ValueError(f"network: unknown network {name!r}; choose 'auto' or one of {sorted(NETWORKS)}")
    return ImageActorCritic(patch=pixels_per_cell) if name == "image" else GridActorCritic()


def add_channel(obs: jax.Array, ndim: int) -> jax.Array:
    """``(..., nx, ny)`` -> ``(..., nx, ny, 1)`` when an observation has no channel axis (``ndim == 2``)."""
    return obs[..., None] if ndim == 2 else obs


__all__ = ["NETWORKS", "GridActorCritic", "ImageActorCritic", "PatchConv", "add_channel", "for_observation"]
