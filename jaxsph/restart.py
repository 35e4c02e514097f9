"""Restart checkpoints: the exact ``State``, neighbour list and run progress of a run, so that continuing from
one gives the same result, bit for bit, as the uninterrupted run (same machine and versions).

A checkpoint is ``DIR/restart/checkpoint.hdf5``; writing one first writes ``checkpoint.hdf5.tmp`` (fsync'ed),
then moves the current checkpoint to ``checkpoint.prev.hdf5`` and renames the new one into place, so a crash
at any moment leaves at least one complete checkpoint.  Every checkpoint carries a SHA-256 digest of its
arrays; ``read`` verifies it and falls back to the previous checkpoint when the newest is truncated or
damaged.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tomllib
from pathlib import Path

import numpy as np

CHECKPOINT = "checkpoint.hdf5"
PREVIOUS = "checkpoint.prev.hdf5"
FORMAT = 1
#: sections whose values a restart must not change (the physics and the initial conditions of the run)
FIXED_SECTIONS = ("initial_conditions", "units", "hydro", "artificial_viscosity", "viscosity", "gravity")
FIXED_RUN_KEYS = ("dimension", "precision", "seed")


class CheckpointError(RuntimeError):
    """No usable checkpoint (missing, truncated, damaged or from another configuration)."""


def _digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write(folder, state, nbrs, progress: dict, config_toml: str) -> Path:
    """Write a checkpoint of (state, nbrs, progress) into ``folder`` atomically, keeping the previous one."""
    import h5py

    from .neighbours import to_arrays
    from .state import State

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for f in dataclasses.fields(State):
        v = getattr(state, f.name)
        if v is not None:
            arrays[f"state/{f.name}"] = np.asarray(v)
    leaves, meta = to_arrays(nbrs)
    for k, leaf in enumerate(leaves):
        arrays[f"neighbours/{k:03d}"] = leaf
    tmp = folder / (CHECKPOINT + ".tmp")
    with h5py.File(tmp, "w") as f:
        for name, a in arrays.items():
            f.create_dataset(name, data=a)
        f.attrs["format"] = FORMAT
        f.attrs["progress"] = json.dumps(progress)
        f.attrs["neighbours"] = json.dumps(meta)
        f.attrs["config"] = config_toml
        f.attrs["sha256"] = _digest(arrays)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    final = folder / CHECKPOINT
    if final.exists():
        os.replace(final, folder / PREVIOUS)
    os.replace(tmp, final)
    return final


@dataclasses.dataclass
class Checkpoint:
    path: Path
    state: dict          # State field -> numpy array (fields that were None are absent)
    neighbours: list     # the list's array leaves
    neighbour_meta: dict
    progress: dict
    config_toml: str
    skipped: list        # (path, reason) of newer checkpoints that could not be used


def _read_one(path: Path) -> Checkpoint:
    import h5py

    with h5py.File(path, "r") as f:
        if int(f.attrs.get("format", -1)) != FORMAT:
            raise CheckpointError(f"unknown checkpoint format {f.attrs.get('format')!r}")
        arrays = {}
        for group in ("state", "neighbours"):
            for name, ds in f[group].items():
                arrays[f"{group}/{name}"] = np.asarray(ds[()])
        if _digest(arrays) != f.attrs["sha256"]:
            raise CheckpointError("SHA-256 digest mismatch (damaged)")
        state = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("state/")}
        leaves = [arrays[k] for k in sorted(k for k in arrays if k.startswith("neighbours/"))]
        return Checkpoint(path, state, leaves, json.loads(f.attrs["neighbours"]), json.loads(f.attrs["progress"]),
                          str(f.attrs["config"]), [])


def read(folder) -> Checkpoint:
    """The newest usable checkpoint in ``folder`` (``checkpoint.hdf5``, else ``checkpoint.prev.hdf5``)."""
    folder = Path(folder)
    skipped = []
    for name in (CHECKPOINT, PREVIOUS):
        path = folder / name
        if not path.exists():
            continue
        try:
            ck = _read_one(path)
        except Exception as e:  # truncated HDF5 raises OSError/KeyError; digest mismatch CheckpointError
            skipped.append((path, f"{type(e).__name__}: {e}"))
            continue
        ck.skipped = skipped
        return ck
    why = "; ".join(f"{p.name}: {r}" for p, r in skipped) or "no checkpoint files"
    raise CheckpointError(f"no usable restart checkpoint in {folder} ({why})")


def config_differences(saved_toml: str, values: dict) -> list[str]:
    """Keys of the physics (``FIXED_SECTIONS``, ``FIXED_RUN_KEYS``) whose value differs between the
    checkpoint's configuration and ``values``; a restart may change only t_end, max_steps and [output]."""
    saved = tomllib.loads(saved_toml)
    out = []
    keys = [(s, k) for s in FIXED_SECTIONS for k in set(saved.get(s, {})) | set(values.get(s, {}))]
    keys += [("run", k) for k in FIXED_RUN_KEYS]
    for section, key in sorted(keys):
        a = saved.get(section, {}).get(key)
        b = values.get(section, {}).get(key)
        if a != b:
            out.append(f"{section}.{key} = {b!r} (checkpoint: {a!r})")
    return out


def restore(ck: Checkpoint, capacity_factor: float):
    """(State, Neighbours) as jax arrays from a checkpoint (call inside the config's precision scope)."""
    import jax.numpy as jnp

    from .neighbours import from_arrays
    from .state import State

    state = State(**{k: jnp.asarray(v) for k, v in ck.state.items()})
    nbrs = from_arrays(ck.neighbours, ck.neighbour_meta, capacity_factor)
    return state, nbrs
