"""Periodic resets with shrink-and-perturb (SR-SPR, D'Oro et al. 2023; BBF, Schwarzer et al. 2023).

At each reset the dense layers (hidden and output) are re-initialised and the conv encoder is moved part of the way
to a fresh initialisation: w <- shrink * w + (1 - shrink) * w_fresh. The optimizer starts afresh (its counts at 0,
the dense layers' moments zero) but keeps the encoder's moments. This is BBF's `jit_reset` with its defaults: the
head and penultimate layer reset, the encoder shrunk and perturbed (0.5 and 0.5 in BBF.gin), the target network
treated as the online one with its own fresh draw, the optimizer state rebuilt but for the encoder's entries. A
reset lets a network that has stopped learning from its replay (plasticity loss) start again from the data it has.
"""

from __future__ import annotations

import chex
import jax
import optax

ENCODER_PREFIX = "conv_"  # networks.QNetwork names its conv layers (and their norms) conv_<i>[_norm]


def encoder_mask(params: chex.ArrayTree) -> chex.ArrayTree:
    """A tree of Python bools shaped as `params`: True for the conv encoder's leaves, False for the dense layers'."""
    return {
        "params": {name: _filled(layer, name.startswith(ENCODER_PREFIX)) for name, layer in params["params"].items()}
    }


def _filled(tree: chex.ArrayTree, value: bool) -> chex.ArrayTree:
    return jax.tree.map(lambda _: value, tree)


def shrink_and_perturb(params: chex.ArrayTree, fresh: chex.ArrayTree, keep: chex.ArrayTree, shrink: float):
    """Kept leaves: shrink * old + (1 - shrink) * fresh; every other leaf: fresh. `keep` is `encoder_mask`'s tree."""
    return jax.tree.map(
        lambda old, new, kept: shrink * old + (1.0 - shrink) * new if kept else new, params, fresh, keep
    )


def reset_optimizer_state(
    optimizer: optax.GradientTransformation, opt_state: optax.OptState, params: chex.ArrayTree, keep: chex.ArrayTree
) -> optax.OptState:
    """`optimizer.init(params)` (counts at 0, fresh moments), but the kept leaves' entries taken from `opt_state`."""
    kept = optax.tree_utils.tree_map_params(
        optimizer,
        lambda _, is_kept: is_kept,
        opt_state,
        keep,
        transform_non_params=lambda _: False,
        is_leaf=lambda x: isinstance(x, bool),
    )
    return jax.tree.map(lambda old, new, is_kept: old if is_kept else new, opt_state, optimizer.init(params), kept)
