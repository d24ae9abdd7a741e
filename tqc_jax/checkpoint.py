"""Orbax checkpoints of a WHOLE training state (any pytree: agent, critics, targets, α, optimisers,
normaliser, buffer, env state, counters, keys) and their exact restore.

Leaves are saved flat (typed PRNG keys as their raw key data) and restored into the structure of a
template state, e.g. a fresh `trainer.init(key)`: so custom pytree nodes need no orbax support.
Orbax writes to a temporary folder and renames it when complete, so a crash never leaves a
half-written checkpoint in place of a good one.
"""

from __future__ import annotations

import re
import shutil
import warnings
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

_STEP_DIR = re.compile(r"^step_(\d+)$")


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def save(directory: str | Path, step: int, state: Any) -> Path:
    """Write `state` to DIRECTORY/step_STEP and return that path."""
    path = Path(directory).resolve() / f"step_{int(step)}"
    leaves = jax.tree.leaves(state)
    flat = {f"{i:05d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x) for i, x in enumerate(leaves)}
    # orbax refuses zero-size arrays (MJX physics states hold some); their shape alone is their value,
    # so they are left out and rebuilt from the template on restore
    flat = {k: v for k, v in flat.items() if v.size > 0}
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(path, flat, force=True)
    checkpointer.wait_until_finished()
    remove_partial_saves(path.parent)
    return path


def remove_partial_saves(directory: str | Path) -> None:
    """Remove the temporary folders (`step_N.orbax-checkpoint-tmp...`) of saves killed hard: orbax writes there
    and renames when done, and removes one only where the same step is saved again, so each kill mid-save
    left its (up to buffer-sized) folder behind. Called once a save here is complete; one writer a run."""
    directory = Path(directory)
    if directory.is_dir():
        for p in directory.iterdir():
            if _STEP_DIR.match(p.name.split(".orbax-checkpoint-tmp")[0]) and ".orbax-checkpoint-tmp" in p.name:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def restore(path: str | Path, template: Any) -> Any:
    """Read a checkpoint written by `save` into the structure (and key types) of `template`, concrete or abstract
    (`jax.eval_shape(init, key)`). An array whose template leaf is sharded over several devices comes back with
    that sharding (read straight into its shards where it is a NamedSharding, so no device holds the whole array);
    the others are placed as before, on the default device and not committed to it."""
    leaves, treedef = jax.tree.flatten(template)
    leaves = [x if isinstance(x, (jax.Array, jax.ShapeDtypeStruct)) else jnp.asarray(x) for x in leaves]  # NumPy, numbers
    shardings = [_spread(x) for x in leaves]
    raw = _raw_specs(leaves)
    abstract = {f"{i:05d}": spec if not isinstance(shardings[i], jax.sharding.NamedSharding) else  # a key's raw data:
                jax.ShapeDtypeStruct(spec.shape, spec.dtype, sharding=shardings[i])  # its last axis unsharded
                for i, spec in raw.items() if np.prod(spec.shape) > 0}
    try:
        flat = ocp.StandardCheckpointer().restore(Path(path).resolve(), abstract)
    except ValueError as err:  # another structure: a state of another config, env or algorithm
        raise ValueError(f"checkpoint {path} does not match the template state ({err})") from err
    if len(flat) != len(abstract):
        raise ValueError(f"checkpoint {path} holds {len(flat)} arrays; the template state has {len(abstract)}")
    for name, spec in abstract.items():  # orbax hands back the saved shapes, whatever was asked for
        if np.shape(flat[name]) != spec.shape:
            raise ValueError(f"checkpoint {path}: array {int(name)} has shape {np.shape(flat[name])}, this configuration's "
                             f"state has {spec.shape}: it was saved with other settings (network sizes or algo.d2rl, "
                             "buffer_capacity, num_envs or num_seeds)")
    restored = []
    for i, x in enumerate(leaves):
        value = jnp.asarray(flat[f"{i:05d}"]) if f"{i:05d}" in abstract else jnp.zeros(raw[i].shape, raw[i].dtype)
        value = jax.random.wrap_key_data(value, impl=_key_impl(x)) if _is_key(x) else value
        restored.append(value if shardings[i] is None else jax.device_put(value, shardings[i]))  # in place: a no-op
    return jax.tree.unflatten(treedef, restored)


def _spread(leaf: Any) -> Any:
    """A template leaf's sharding where it spans several devices, else None (one device: the array is left
    uncommitted on the default one, as `jnp.asarray` places it)."""
    sharding = getattr(leaf, "sharding", None)
    return sharding if sharding is not None and len(sharding.device_set) > 1 else None


def _key_impl(leaf: Any) -> Any:
    """The PRNG implementation of a key leaf, concrete or abstract (a ShapeDtypeStruct of a key dtype)."""
    return jax.random.key_impl(leaf) if isinstance(leaf, jax.Array) else leaf.dtype._impl


def restore_part(path: str | Path, template: Any, part: Callable[[Any], Any]) -> Any:
    """Only `part(template)` of a checkpoint written by `save` from a state shaped as `template`, e.g.
    `part=lambda s: (s.agent.actor_params, s.obs_stats)` for a policy: the rest (the replay buffer, critics,
    optimiser states) is never read. `template` may be abstract (`jax.eval_shape(trainer.init, key)`), so
    nothing of the full state is allocated either. `part` must only pick subtrees (attribute access,
    indexing, tuples): it is applied to the template's tree of leaf markers to find which leaves to read."""
    leaves, treedef = jax.tree.flatten(template)
    message = "restore_part: `part` must select subtrees of the state, not compute on its leaves"
    try:
        selected = part(jax.tree.unflatten(treedef, [_Leaf(i) for i in range(len(leaves))]))
    except TypeError as err:
        raise ValueError(message) from err
    picked = jax.tree.leaves(selected)
    if not all(isinstance(x, _Leaf) for x in picked):
        raise ValueError(message)
    numbers = [x.number for x in picked]
    raw = _raw_specs(leaves)
    # the checkpoint must hold the template's whole state (reading by leaf number would otherwise hand back
    # another array's values where the layouts differ): the same arrays, with the same shapes, as `restore` checks
    saved, expected = stored_shapes(path), saved_shapes(template)
    if saved != expected:
        differ = sorted(k for k in set(saved) | set(expected) if saved.get(k) != expected.get(k))
        raise ValueError(f"checkpoint {path} does not match the template state: it holds {len(saved)} arrays, the "
                         f"template {len(expected)}; first difference at array {int(differ[0])} (saved "
                         f"{saved.get(differ[0])}, template {expected.get(differ[0])}): it was saved with other "
                         "settings (network sizes or algo.d2rl, buffer_capacity, checkpoint_buffer, num_envs or num_seeds)")
    wanted = {f"{i:05d}": raw[i] for i in numbers if np.prod(raw[i].shape) > 0}
    restore_args = {k: ocp.RestoreArgs(restore_type=np.ndarray, dtype=spec.dtype) for k, spec in wanted.items()}
    flat = ocp.PyTreeCheckpointer().restore(Path(path).resolve(), args=ocp.args.PyTreeRestore(
        item=wanted, restore_args=restore_args, partial_restore=True))
    values = []
    for i in numbers:
        value = jnp.asarray(flat[f"{i:05d}"]) if f"{i:05d}" in wanted else jnp.zeros(raw[i].shape, raw[i].dtype)
        values.append(jax.random.wrap_key_data(value, impl=_key_impl(leaves[i])) if _is_key(leaves[i]) else value)
    return jax.tree.unflatten(jax.tree.structure(selected), values)


def _raw_specs(leaves: list) -> dict[int, jax.ShapeDtypeStruct]:
    """Leaf number -> the array `save` writes for it (a key leaf's raw key data), as a shape and dtype."""
    return {i: jax.eval_shape(jax.random.key_data, leaf) if _is_key(leaf)
            else jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype) for i, leaf in enumerate(leaves)}


def saved_shapes(template: Any) -> dict[str, tuple]:
    """The arrays (name -> shape) that `save` writes for a state shaped as `template`, concrete or abstract."""
    return {f"{i:05d}": tuple(spec.shape) for i, spec in _raw_specs(jax.tree.leaves(template)).items()
            if np.prod(spec.shape) > 0}


def stored_shapes(path: str | Path) -> dict[str, tuple]:
    """The arrays (name -> shape) a checkpoint written by `save` holds, read from its metadata alone."""
    if not is_complete(path):
        raise ValueError(f"checkpoint {path} is incomplete (no {' or '.join(_COMPLETE)}: a partial copy?) or not "
                         "a checkpoint")
    meta = ocp.PyTreeCheckpointer().metadata(Path(path).resolve()).item_metadata
    if meta is None:
        raise ValueError(f"checkpoint {path} holds no array metadata: it is incomplete or not written by tqc_jax")
    return {k: tuple(v.shape) for k, v in (meta.tree if hasattr(meta, "tree") else meta).items()}


class _Leaf:
    """A leaf's number in the flattened template; no arithmetic, so a `part` that computes fails."""

    __slots__ = ("number",)

    def __init__(self, number: int):
        self.number = number


_COMPLETE = ("_CHECKPOINT_METADATA", "_METADATA")  # orbax writes them last; a partial copy (rsync, scp) may lack them


def is_complete(path: str | Path) -> bool:
    """Whether a `step_N` directory holds a whole checkpoint as orbax finishes one (orbax renames its temporary
    folder when done, so only a copy or a filesystem without atomic renames leaves one without them)."""
    return all((Path(path) / name).is_file() for name in _COMPLETE)


def steps(directory: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of every complete checkpoint in `directory`, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted((int(m.group(1)), p) for p in directory.iterdir()
                  if (m := _STEP_DIR.match(p.name)) and p.is_dir() and is_complete(p))


def prune(directory: str | Path, keep: int) -> None:
    """Remove all but the newest `keep` complete checkpoints in `directory`."""
    for _, old in steps(directory)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def latest(directory: str | Path) -> tuple[int, Path] | None:
    """(step, path) of the newest complete checkpoint in `directory`, or None; newer incomplete ones (a partial
    copy) are skipped, with a warning naming them."""
    directory = Path(directory)
    found = steps(directory)
    newest = found[-1][0] if found else -1
    skipped = [] if not directory.is_dir() else sorted(
        p.name for p in directory.iterdir()
        if (m := _STEP_DIR.match(p.name)) and p.is_dir() and int(m.group(1)) > newest and not is_complete(p))
    if skipped:
        warnings.warn(f"{directory}: {', '.join(skipped)} incomplete (no {' or '.join(_COMPLETE)}), skipped; "
                      f"the newest complete checkpoint is {found[-1][1].name if found else 'none'}", stacklevel=2)
    return found[-1] if found else None
