"""Atomic, pickle-free checkpoints: flax msgpack for the learner, npz for replay, JSON metadata.

Layout: RUN_DIR/checkpoints/step_<env_steps>/{learner.msgpack, meta.json[, replay.npz]}, and
RUN_DIR/best/ (same files, no replay) for the best evaluation so far. A run of several processes writes one such
checkpoint per process, each in its own directory (`multihost.process_dir`) with the replay shards of its devices.
Each is written into a temporary sibling directory, fsynced, then renamed into place,
so a kill at any moment leaves every earlier checkpoint whole. `latest` is found by
listing complete directories, never by a pointer file that could lag behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from jax_ddqn import parallel
from jax_ddqn.learner import LearnerState
from jax_ddqn.prioritized import SumTree
from jax_ddqn.replay import ReplayState

FORMAT_VERSION = 1
KEEP = 2  # complete checkpoints kept; older ones are removed after a newer one lands
BEST = "best"  # RUN_DIR/best: the learner at the best evaluation mean so far


class CheckpointError(RuntimeError):
    """A missing, truncated, corrupt or mismatched checkpoint."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _shapes(tree) -> dict:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(k): list(np.shape(v)) for k, v in flat}


# The fields every buffer has; a prioritized one adds its sum tree's nodes and running max (_PRIORITY_FIELDS).
_BASE_FIELDS = tuple(f for f in ReplayState._fields if f not in ("priority", "max_priority"))
_PRIORITY_FIELDS = ("priority_nodes", "max_priority")


def _replay_arrays(buffer: ReplayState, as_array: Callable = np.asarray) -> dict[str, np.ndarray]:
    """Plain arrays for np.savez: a uniform buffer's None fields are left out (savez would pickle them)."""
    arrays = {name: as_array(getattr(buffer, name)) for name in _BASE_FIELDS}
    if buffer.priority is not None:
        arrays.update(priority_nodes=as_array(buffer.priority.nodes), max_priority=as_array(buffer.max_priority))
    return arrays


def _write_checkpoint(
    tmp: Path, env_steps: int, learner_state: LearnerState, meta: dict, buffer: ReplayState | None
) -> None:
    host_state = jax.device_get(learner_state)
    _write(tmp / "learner.msgpack", serialization.msgpack_serialize(serialization.to_state_dict(host_state)))
    if buffer is not None:
        with open(tmp / "replay.npz", "wb") as f:
            np.savez(f, **_replay_arrays(buffer, as_array=parallel.local_part))  # this process's shards
            f.flush()
            os.fsync(f.fileno())
    full_meta = dict(
        meta,
        format_version=FORMAT_VERSION,
        env_steps=env_steps,
        param_shapes=_shapes(host_state.params),
        has_replay=buffer is not None,
    )
    _write(tmp / "meta.json", json.dumps(full_meta, indent=1).encode())


def _publish(final: Path, fill: Callable[[Path], None]) -> Path:
    """Fill a temporary sibling of `final`, fsync it and rename it into place (replacing an older `final`)."""
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}-", dir=final.parent))
    try:
        fill(tmp)
        _fsync_dir(tmp)
        if final.exists():  # same step saved twice (e.g. final save right after a periodic one)
            shutil.rmtree(final)
        os.rename(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def save(
    run_dir: str | Path, env_steps: int, learner_state: LearnerState, meta: dict, buffer: ReplayState | None = None
) -> Path:
    """Write checkpoint `step_<env_steps>` atomically and prune old ones; returns its path."""
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = _publish(
        root / f"step_{env_steps:012d}", lambda tmp: _write_checkpoint(tmp, env_steps, learner_state, meta, buffer)
    )
    for old in list_checkpoints(run_dir)[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def save_best(run_dir: str | Path, env_steps: int, learner_state: LearnerState, meta: dict) -> Path:
    """Replace RUN_DIR/best (the learner of the best evaluation so far), never leaving a half-written one.

    The new one is complete before the old one is moved aside, so a kill leaves either the
    old or the new `best` (or, in a moment between two renames, the old one as `.old-best-*`).
    """
    run_dir = Path(run_dir)
    final = run_dir / BEST
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-best-", dir=run_dir))
    old = None
    try:
        _write_checkpoint(tmp, env_steps, learner_state, meta, None)
        _fsync_dir(tmp)
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=".old-best-", dir=run_dir))
            os.rename(final, old / BEST)
        os.rename(tmp, final)
        _fsync_dir(run_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def save_learner_copy(ckpt: str | Path, dest_root: str | Path) -> Path:
    """Checkpoint `ckpt` without its replay buffer, as dest_root/<its name> (atomically, like `save`).

    A few MB instead of the buffer's hundreds: small enough to commit, so a run can go on from it on another
    machine, where `train.py --resume` finds no replay in it and refills the buffer from empty."""
    ckpt = resolve(ckpt)
    meta = dict(read_meta(ckpt), has_replay=False)
    learner_bytes = (ckpt / "learner.msgpack").read_bytes()
    Path(dest_root).mkdir(parents=True, exist_ok=True)

    def fill(tmp: Path) -> None:
        _write(tmp / "learner.msgpack", learner_bytes)
        _write(tmp / "meta.json", json.dumps(meta, indent=1).encode())

    return _publish(Path(dest_root) / ckpt.name, fill)


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_"))


def resolve(path: str | Path) -> Path:
    """A checkpoint directory, given it or a run directory (then its latest checkpoint)."""
    path = Path(path)
    if (path / "meta.json").is_file():
        return path
    found = list_checkpoints(path)
    if not found:
        raise CheckpointError(
            f"no checkpoint at {path}: expected a run directory with checkpoints/step_*/ "
            f"or a checkpoint directory holding meta.json"
        )
    return found[-1]


def read_meta(ckpt: str | Path) -> dict:
    ckpt = resolve(ckpt)
    try:
        meta = json.loads((ckpt / "meta.json").read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {ckpt} has an unreadable meta.json ({e})") from e
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {ckpt} has format_version {meta.get('format_version')!r}, this jax-ddqn reads {FORMAT_VERSION}"
        )
    return meta


def _with_average_field(raw, template: LearnerState, ckpt: Path):
    """`raw` (a learner state dict) with its averaged_params, refused unless it keeps one where `template` does."""
    if not isinstance(raw, dict):  # corrupt: from_state_dict names it
        return raw
    raw.setdefault("averaged_params", None)  # written before the learner could keep an average: it kept none
    kept, wanted = raw["averaged_params"] is not None, template.averaged_params is not None
    if kept != wanted:
        raise CheckpointError(
            f"checkpoint {ckpt} was trained with policy_average_tau {'> 0' if kept else '0'} (an averaged "
            f"policy {'kept' if kept else 'not kept'}), this config has it {'0' if kept else '> 0'}: resume "
            f"or evaluate it with the policy_average_tau it was trained with"
        )
    return raw


def restore_learner(ckpt: str | Path, template: LearnerState) -> LearnerState:
    """Load into the structure of `template`; refuses a different network, input size or action count."""
    ckpt = resolve(ckpt)
    meta = read_meta(ckpt)
    expected = _shapes(jax.device_get(template.params))
    if meta["param_shapes"] != expected:
        diff = [
            k
            for k in sorted(set(expected) | set(meta["param_shapes"]))
            if expected.get(k) != meta["param_shapes"].get(k)
        ]
        k = diff[0]
        raise CheckpointError(
            f"checkpoint {ckpt} holds a different network: parameter {k} has shape "
            f"{meta['param_shapes'].get(k)} there but {expected.get(k)} for this config "
            f"(check architecture, screen_size, frame_stack and the game's action count)"
        )
    try:
        raw = serialization.msgpack_restore((ckpt / "learner.msgpack").read_bytes())
        restored = serialization.from_state_dict(jax.device_get(template), _with_average_field(raw, template, ckpt))
    except CheckpointError:
        raise
    except Exception as e:  # msgpack raises several types on truncated or corrupt bytes
        raise CheckpointError(f"checkpoint {ckpt} has a corrupt learner.msgpack ({type(e).__name__}: {e})") from e
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(template)):
        if np.shape(got) != np.shape(want):
            raise CheckpointError(f"checkpoint {ckpt} learner state does not match this config's shapes")
    return jax.tree.map(jax.numpy.asarray, restored)


def restore_replay(ckpt: str | Path, template: ReplayState, put: Callable = jax.numpy.asarray) -> ReplayState:
    """Load into the structure of `template`; a prioritized template needs the tree in the file.

    A prioritized checkpoint restored into a uniform template drops its tree: uniform replay needs none.
    Only the template's shapes and dtypes are read, so D stacked replay shards (`parallel.init_replay`) serve
    as one, and `put` places each array (there: straight onto its devices, so none ever holds all D). Of shards
    spread over several processes the file holds this process's (`parallel.local_part`), and is checked so.
    """
    ckpt = resolve(ckpt)
    want = _replay_arrays(template, as_array=lambda x: jax.ShapeDtypeStruct(parallel.local_shape(x), x.dtype))
    try:
        with np.load(ckpt / "replay.npz", allow_pickle=False) as data:
            missing = [name for name in _PRIORITY_FIELDS if name in want and name not in data.files]
            if missing:
                raise CheckpointError(
                    f"checkpoint {ckpt} replay.npz has no {missing[0]}: it was saved without "
                    f"prioritized replay, and this config (per_alpha > 0) needs its priorities"
                )
            arrays = {name: data[name] for name in want}
    except CheckpointError:
        raise
    except Exception as e:
        raise CheckpointError(f"checkpoint {ckpt} has a missing or corrupt replay.npz ({e})") from e
    for name, template_array in want.items():
        if arrays[name].shape != template_array.shape or arrays[name].dtype != template_array.dtype:
            raise CheckpointError(
                f"checkpoint {ckpt} replay field {name} is {arrays[name].dtype}{list(arrays[name].shape)}, "
                f"this config needs {template_array.dtype}{list(template_array.shape)}"
            )
    arrays = {k: put(v) for k, v in arrays.items()}
    if "priority_nodes" in arrays:
        arrays["priority"] = SumTree(arrays.pop("priority_nodes"))
    return ReplayState(**arrays)
