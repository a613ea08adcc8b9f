"""PQN's LayerNorm in the Q-network (`layer_norm`): the forward pass against a numpy network written apart from
flax, the params it adds, the flag, and a tiny run that trains with it. Each docstring names the wrong versions
the test was run against and caught; the planted ones below show the reference check fails on them.

With layer_norm off the network, and so the update, is the recorded one bit for bit:
tests/test_update_reference.py's golden test, and the params check here.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

import train
from jax_ddqn import make_learner, preset
from jax_ddqn.config import PRESET_NAMES
from jax_ddqn.loop import train as train_run
from jax_ddqn.networks import ARCHITECTURE_LAYERS, QNetwork, make_network
from jax_ddqn.run_log import read_metrics

N_ACTIONS = 5
LN_EPS = 1e-6  # flax's LayerNorm default, as PQN uses it


# --- the numpy network -----------------------------------------------------------------------------------------------


def np_conv(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray, stride: int, padding: str) -> np.ndarray:
    """NHWC `x`, HWIO `kernel`; SAME pads as XLA does (the odd pixel after)."""
    k = kernel.shape[0]
    if padding == "SAME":
        pads = []
        for size in x.shape[1:3]:
            total = max((-(-size // stride) - 1) * stride + k - size, 0)
            pads.append((total // 2, total - total // 2))
        x = np.pad(x, ((0, 0), *pads, (0, 0)))
    windows = sliding_window_view(x, (k, k), axis=(1, 2))[:, ::stride, ::stride]  # [B, H', W', C, k, k]
    return np.tensordot(windows, kernel, axes=([3, 4, 5], [2, 0, 1])) + bias  # [B, H', W', F]


def np_layer_norm(x: np.ndarray, p: dict) -> np.ndarray:
    """Over the last axis alone: a conv map's channels at each position, a dense layer's units."""
    mean = x.mean(axis=-1, keepdims=True)
    var = ((x - mean) ** 2).mean(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + LN_EPS) * p["scale"] + p["bias"]


def np_q_network(params: dict, obs: np.ndarray, architecture: str, dueling: bool, noisy: bool) -> np.ndarray:
    """PQN's placement: conv/dense -> LayerNorm -> ReLU for every conv and hidden layer; output layers bare."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    convs, _, padding = ARCHITECTURE_LAYERS[architecture]
    relu = lambda v: np.maximum(v, 0.0)  # noqa: E731
    x = np.transpose(obs, (0, 2, 3, 1)).astype(np.float64) / 255.0
    for i, (_, _, stride) in enumerate(convs):
        x = relu(
            np_layer_norm(
                np_conv(x, p[f"conv_{i}"]["kernel"], p[f"conv_{i}"]["bias"], stride, padding), p[f"conv_{i}_norm"]
            )
        )
    x = x.reshape(x.shape[0], -1)

    def dense(v, name):  # a noisy layer without a key is its mean, mu
        w, b = ("mu_kernel", "mu_bias") if noisy else ("kernel", "bias")
        return v @ p[name][w] + p[name][b]

    def hidden(v, name):
        return relu(np_layer_norm(dense(v, name), p[f"{name}_norm"]))

    if not dueling:
        return dense(hidden(x, "hidden"), "q")
    value, advantage = dense(hidden(x, "value_hidden"), "value"), dense(hidden(x, "advantage_hidden"), "advantage")
    return value + advantage - advantage.mean(axis=1, keepdims=True)


def random_obs(side: int, batch: int = 4, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, 4, side, side), dtype=np.uint8)


def with_random_norms(params, seed: int = 1):
    """Every LayerNorm's scale and bias drawn away from 1 and 0, so a scale or bias misapplied shows."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        names = [getattr(k, "key", "") for k in path]
        if any(n.endswith("_norm") for n in names):
            centre = 1.0 if names[-1] == "scale" else 0.0
            return jnp.asarray(centre + rng.uniform(-0.5, 0.5, leaf.shape), leaf.dtype)
        return leaf

    return jax.tree_util.tree_map_with_path(draw, params)


def assert_matches_numpy(net: QNetwork, side: int) -> None:
    obs = random_obs(side)
    params = with_random_norms(jax.jit(net.init)(jax.random.PRNGKey(0), jnp.asarray(obs)))
    q = jax.jit(net.apply)(params, jnp.asarray(obs))
    expected = np_q_network(params, obs, net.architecture, net.dueling, net.noisy)
    np.testing.assert_allclose(np.asarray(q), expected, rtol=1e-4, atol=1e-4)


# --- planted wrong versions ------------------------------------------------------------------------------------------


class NormOverBatch(QNetwork):
    """Wrong: statistics over the batch axis (a batch norm without running averages), not over the features."""

    def _norm_relu(self, x, name):
        return nn.relu(nn.LayerNorm(reduction_axes=0, feature_axes=-1, name=f"{name}_norm")(x))


class NormOverWholeMap(QNetwork):
    """Wrong for PQN: a conv map normalised over H, W and C together, not over the channels at each position."""

    def _norm_relu(self, x, name):
        axes = tuple(range(1, x.ndim))
        return nn.relu(nn.LayerNorm(reduction_axes=axes, feature_axes=-1, name=f"{name}_norm")(x))


class NormAfterRelu(QNetwork):
    """Wrong: the norm after the ReLU instead of before it."""

    def _norm_relu(self, x, name):
        return nn.LayerNorm(name=f"{name}_norm")(nn.relu(x))


class NormedHead(QNetwork):
    """Wrong: the output layers normalised too (Q-values forced to mean 0 across actions)."""

    def _dense(self, x, features, name, key):
        out = super()._dense(x, features, name, key)
        return nn.LayerNorm(name=f"{name}_norm")(out) if name in ("q", "value", "advantage") else out


PLANTED = [NormOverBatch, NormOverWholeMap, NormAfterRelu, NormedHead]


# --- the forward pass ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "architecture,side,conv_impl,dueling,noisy",
    [
        ("tiny", 42, "im2col", False, False),
        ("tiny", 42, "xla", True, False),
        ("tiny", 42, "im2col", True, True),
        ("a3c42-slim", 42, "im2col", False, True),
        ("a3c42", 42, "xla", False, False),
        ("nature", 84, "im2col", False, False),
    ],
)
def test_forward_matches_numpy_with_the_norm_before_each_relu(architecture, side, conv_impl, dueling, noisy):
    """Catches (planted below): statistics over the batch axis; a conv map normalised over H, W, C together; the norm
    after the ReLU; the output head normalised. Also caught (planted in a scratch copy of networks.py): the hidden
    dense layers left unnormalised (convs only); the dueling advantage stream left unnormalised; `layer_norm` not
    passed on by make_network."""
    net = make_network(architecture, N_ACTIONS, conv_impl, dueling=dueling, noisy=noisy, layer_norm=True)
    assert_matches_numpy(net, side)


@pytest.mark.parametrize("planted", PLANTED, ids=lambda cls: cls.__name__)
def test_the_numpy_check_fails_on_each_planted_norm(planted):
    net = planted(n_actions=N_ACTIONS, architecture="tiny", layer_norm=True)
    with pytest.raises(AssertionError):
        assert_matches_numpy(net, 42)


# --- the params ------------------------------------------------------------------------------------------------------


def norm_names(params) -> set[str]:
    return {name for name in params["params"] if name.endswith("_norm")}


@pytest.mark.parametrize("dueling,noisy", [(False, False), (True, False), (False, True)])
def test_norm_adds_scale_and_bias_after_each_hidden_layer_and_nothing_else(dueling, noisy):
    """Catches: a norm on the output head (q / value / advantage); a dueling stream left without its norm; norms
    added with layer_norm off; the switch changing the other layers' init under the same key (checkpoints and the
    golden update rely on it)."""
    obs = jnp.asarray(random_obs(42, batch=2))
    key = jax.random.PRNGKey(3)
    on = jax.jit(make_network("a3c42", N_ACTIONS, dueling=dueling, noisy=noisy, layer_norm=True).init)(key, obs)
    off = jax.jit(make_network("a3c42", N_ACTIONS, dueling=dueling, noisy=noisy).init)(key, obs)
    hidden = ["value_hidden", "advantage_hidden"] if dueling else ["hidden"]
    expected = {f"conv_{i}_norm" for i in range(4)} | {f"{h}_norm" for h in hidden}
    assert norm_names(on) == expected and norm_names(off) == set()
    for name in expected:
        layer = on["params"][name]
        assert set(layer) == {"scale", "bias"} and layer["scale"].ndim == 1
        np.testing.assert_array_equal(layer["scale"], 1.0)
        np.testing.assert_array_equal(layer["bias"], 0.0)
    stripped = {k: v for k, v in on["params"].items() if k not in expected}
    jax.tree.map(np.testing.assert_array_equal, stripped, dict(off["params"]))


def test_learner_builds_the_network_the_config_asks_for():
    """Catches: `layer_norm` not passed from the config to make_network in learner.py."""
    c = preset("tiny", layer_norm=True)
    assert norm_names(jax.jit(make_learner(c, N_ACTIONS).init)(jax.random.PRNGKey(0)).params) == {
        "conv_0_norm",
        "conv_1_norm",
        "hidden_norm",
    }
    off = jax.jit(make_learner(preset("tiny"), N_ACTIONS).init)(jax.random.PRNGKey(0))
    assert norm_names(off.params) == set()


def test_layer_norm_is_off_in_every_preset_and_a_cli_flag():
    assert not any(preset(name).layer_norm for name in PRESET_NAMES)
    assert train.parse(["--layer-norm"])[0].layer_norm
    assert not train.parse(["--preset", "tiny", "--layer-norm", "--no-layer-norm"])[0].layer_norm


# --- the compiled loop -----------------------------------------------------------------------------------------------


def test_tiny_preset_trains_with_layer_norm_in_the_compiled_loop(tmp_path):
    """Smoke: a tiny real-Pong run with the norm learns with finite losses in the compiled loop."""
    c = preset(
        "tiny",
        layer_norm=True,
        loop="compiled",
        total_env_steps=512,
        checkpoint_every_env_steps=0,
        log_every_env_steps=128,
        checkpoint_buffer=False,
        progress=False,
        run_dir=str(tmp_path / "run"),
    )
    assert train_run(c)["env_steps"] == 512
    losses = [m["loss"] for m in read_metrics(c.run_dir) if m["kind"] == "train" and "loss" in m]
    assert losses and np.isfinite(losses).all()
