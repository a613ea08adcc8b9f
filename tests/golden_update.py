"""A fixed learning scenario whose final learner state was recorded before the extensions landed.

`tests/data/update-golden.npz` holds the state this scenario produced at commit b817bf8 (plain Double DQN, before
the target rule, n-step, dueling, noisy and PER switches existed), with jaxlib 0.10.2 on the CPU named in the file.
With every switch off, the update must still produce it: bit for bit on that jaxlib and CPU, and within about one
Adam step (lr) elsewhere (another XLA build may fuse or order the same arithmetic differently).

    python -m tests.golden_update --write   # only at a commit whose update is the reference one
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_ddqn import make_learner, preset, replay
from jax_ddqn.machine import machine_info

GOLDEN = Path(__file__).parent / "data" / "update-golden.npz"


def scenario_config():
    # K = 4 updates per learn call, a hard target copy every 3 updates, a clip that binds, Huber's linear part hit.
    return preset(
        "tiny",
        env_steps_per_update=1,
        replay_capacity=256,
        warmup_env_steps=64,
        batch_size=16,
        learning_rate=1e-3,
        target_update_every_updates=3,
        max_grad_norm=0.5,
        gamma=0.9,
    )


def run_scenario() -> dict[str, np.ndarray]:
    c = scenario_config()
    learner = make_learner(c, 4)
    state = learner.init(jax.random.PRNGKey(0))
    buffer = replay.init(c.replay_capacity, c.num_envs, (c.screen_size, c.screen_size), c.frame_stack)
    rng = np.random.default_rng(0)
    learn = jax.jit(learner.learn)
    for i in range(20):
        row = replay.StepRow(
            frame=jnp.asarray(rng.integers(0, 256, (4, 42, 42), dtype=np.uint8)),
            action=jnp.asarray(rng.integers(0, 4, 4), jnp.int32),
            reward=jnp.asarray(rng.choice([-1.0, 0.0, 1.0], 4), jnp.float32),
            done=jnp.asarray(rng.random(4) < 0.1),
            valid=jnp.asarray(rng.random(4) < 0.95),
            first=jnp.asarray(rng.random(4) < 0.1) | (i == 0),
        )
        buffer = replay.add(buffer, row)
        if i >= 8:
            state, _, metrics = learn(state, buffer)
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(state))[0]
    out = {jax.tree_util.keystr(path): np.asarray(x) for path, x in leaves}
    out.update({f"metric {k}": np.asarray(v) for k, v in jax.device_get(metrics).items()})
    return out


def recorded_on() -> str:
    import jaxlib

    m = machine_info()
    flags = " ".join(m["cpu_flags"])
    return f"jaxlib {jaxlib.__version__} on {m['cpu_model']} (family/model {m['cpu_family_model']}; {flags})"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--write", action="store_true")
    if parser.parse_args().write:
        GOLDEN.parent.mkdir(exist_ok=True)
        np.savez(GOLDEN, __recorded_on__=np.array(recorded_on()), **run_scenario())
        print(f"wrote {GOLDEN} ({recorded_on()})")
