"""Checkpoint storage: writing and reading model, sweep and EM-state checkpoints with orbax.

A checkpoint is a directory::

    path/
      cflow_jax.json   format name and version, what is stored (model / sweep / fit_state),
                       the config (class name + fields), leaf shapes and dtypes
      arrays/          the pytree's array leaves, written by orbax's PyTreeCheckpointer

Saving is atomic (``_utils.atomic_dir``): everything is written to a temporary directory beside
``path`` and renamed into place, so a crash during a save leaves the previous checkpoint
intact (a crash between the two renames of an overwrite leaves it as ``.NAME.old-*`` beside
``path``). A killed save leaves its temporary ``.NAME.tmp-PID-*`` directory behind; the next
save of ``path`` removes those whose process is gone.

A model's capacity-search fold models (``results.capacity_selection.FoldFits``) are not stored: they only spare
a cross-fitted monitor its refits, and a loaded model's monitor refits them. A checkpoint keeps
the float dtype it was saved in; loading a float64 checkpoint while
``jax_enable_x64`` is off warns that its arrays are rounded to float32.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax._utils.atomic_dir import atomic_directory
from cflow_jax._utils.host_arrays import to_device
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.results.capacity_selection import without_fold_fits
from cflow_jax.model.hmm import HMM
from cflow_jax.storage.codec import ARRAYS_DIR, FORMAT, META_FILE, VERSION, flatten
from cflow_jax.storage.templates import describe, template

__all__ = ["save_tree", "load_tree", "exists", "save_fit_state", "load_fit_state", "saved_fit_key"]


def _write_arrays(directory: Path, arrays: dict) -> None:
    """Writes a flat dict of numpy arrays with orbax (a synchronous PyTreeCheckpointer)."""
    import orbax.checkpoint as ocp

    ocp.PyTreeCheckpointer().save(os.fspath(directory), arrays)


def _read_arrays(directory: Path, names) -> dict:
    import orbax.checkpoint as ocp

    restore_args = {name: ocp.RestoreArgs(restore_type=np.ndarray) for name in names}
    with _reads_finish_before_their_loop_closes():
        return ocp.PyTreeCheckpointer().restore(os.fspath(directory), args=ocp.args.PyTreeRestore(restore_args=restore_args))


_RESTORE_LOCK = threading.Lock()


@contextlib.contextmanager
def _reads_finish_before_their_loop_closes():
    """Lets the reads of a failed restore finish before orbax closes their event loop.

    orbax runs a restore in a fresh asyncio loop (``asyncio_utils._run_sync_via_new_loop``)
    and closes it as soon as the first read fails (a truncated file), while tensorstore still
    completes the other reads and calls back into the closed loop from its own threads:
    "RuntimeError: Event loop is closed" tracebacks printed after our clear error. Here the
    loop first waits for its pending tasks (on success there are none)."""
    from orbax.checkpoint._src import asyncio_utils

    original = getattr(asyncio_utils, "_run_sync_via_new_loop", None)
    if original is None:  # another orbax layout: nothing to mend
        yield
        return

    def run_and_drain(coro):
        loop = asyncio.new_event_loop()
        try:
            asyncio.set_event_loop(loop)
            return loop.run_until_complete(coro)
        finally:
            pending = asyncio.all_tasks(loop)
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            asyncio.set_event_loop(None)
            loop.close()

    with _RESTORE_LOCK:
        asyncio_utils._run_sync_via_new_loop = run_and_drain
        try:
            yield
        finally:
            asyncio_utils._run_sync_via_new_loop = original


def _checkpoint_meta(path: Path) -> dict:
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if not path.is_dir():
        raise ValueError(f"{path} is a file, not a cflow_jax checkpoint directory")
    meta_file = path / META_FILE
    if not meta_file.exists():
        raise ValueError(f"{path} is not a cflow_jax checkpoint (no {META_FILE}); was it written by cj.save?")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"the checkpoint at {path} is corrupt: {META_FILE} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a cflow_jax checkpoint ({META_FILE} does not name the format {FORMAT!r})")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise ValueError(f"the checkpoint at {path} has format version {meta.get('version')}; this cflow_jax reads up to {VERSION}: upgrade cflow_jax")
    for field in ("kind", "config", "num_features", "dtype", "leaves"):
        if field not in meta:
            raise ValueError(f"the checkpoint at {path} is corrupt: {META_FILE} lacks {field!r}")
    return meta


def exists(path) -> bool:
    """Whether ``path`` holds a cflow_jax checkpoint (of any kind)."""
    path = Path(path)
    return path.is_dir() and (path / META_FILE).is_file()


def save_tree(obj, path, overwrite: bool = False, *, _extra: dict | None = None) -> Path:
    """Saves a model (any kind), a SweepResult or an EMState to the directory ``path``, atomically.

    An existing checkpoint at ``path`` is replaced only with ``overwrite=True`` (otherwise
    FileExistsError); a directory that is not a cflow_jax checkpoint is never replaced.
    Returns the path.
    """
    path = Path(os.path.abspath(os.fspath(path)))
    if isinstance(obj, HMM):
        obj = without_fold_fits(obj)
    meta = describe(obj)
    if _extra:
        meta.update(_extra)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} already exists: pass overwrite=True to replace it")
        if not path.is_dir() or (any(path.iterdir()) and not exists(path)):
            raise ValueError(f"{path} exists and is not a cflow_jax checkpoint: refusing to replace it; choose another path")
    arrays, leaves, treedef = flatten(obj)
    template_def = jax.tree_util.tree_structure(template(meta))
    if template_def != treedef:
        raise ValueError(
            f"this {type(obj).__name__} does not have the structure its config ({meta['config']['class']}) rebuilds, "
            "so it could not be loaded: was it assembled by hand?"
        )
    meta = {"format": FORMAT, "version": VERSION, **meta, "leaves": leaves}

    with atomic_directory(path) as tmp:
        if arrays:
            _write_arrays(tmp / ARRAYS_DIR, arrays)
        with open(tmp / META_FILE, "w") as f:  # written last: its presence marks a complete checkpoint
            json.dump(meta, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
    return path


def _warn_if_downcast(path: Path, meta: dict) -> None:
    stored = np.dtype(meta["dtype"])
    loaded = jax.dtypes.canonicalize_dtype(stored)
    if loaded != stored:
        warnings.warn(
            f"the checkpoint at {path} was saved in {stored} but jax_enable_x64 is off: its arrays are loaded as "
            f"{loaded} (rounded). Call jax.config.update('jax_enable_x64', True) before cj.load to keep {stored}.",
            UserWarning,
            stacklevel=5,
        )


def _load(path) -> tuple[object, dict]:
    path = Path(os.path.abspath(os.fspath(path)))
    meta = _checkpoint_meta(path)
    _warn_if_downcast(path, meta)
    abstract = template(meta)
    template_leaves, treedef = jax.tree_util.tree_flatten(abstract)
    leaves = meta["leaves"]
    if len(leaves) != len(template_leaves):
        raise ValueError(
            f"the checkpoint at {path} holds {len(leaves)} arrays but its {meta['config']['class']} needs {len(template_leaves)}: "
            "it is corrupt or from an incompatible version"
        )
    names = [f"leaf_{i:05d}" for i, e in enumerate(leaves) if int(np.prod(e["shape"]))]
    if names:
        if not (path / ARRAYS_DIR).is_dir():
            raise ValueError(f"the checkpoint at {path} is truncated: its {ARRAYS_DIR}/ directory is missing")
        try:
            stored = _read_arrays(path / ARRAYS_DIR, names)
        except Exception as e:  # orbax / tensorstore errors of many kinds
            raise ValueError(f"the checkpoint at {path} is truncated or corrupt: its arrays cannot be read ({type(e).__name__}: {e})") from None
    else:
        stored = {}
    out = []
    for i, (entry, want) in enumerate(zip(leaves, template_leaves)):
        name = f"leaf_{i:05d}"
        shape = tuple(entry["shape"])
        a = np.asarray(stored[name]) if name in stored else np.zeros(shape, entry["dtype"])
        if name in names and name not in stored:
            raise ValueError(f"the checkpoint at {path} is truncated: array {entry['path']} is missing")
        if a.shape != shape or str(a.dtype) != entry["dtype"]:
            raise ValueError(f"the checkpoint at {path} is corrupt: array {entry['path']} has shape {a.shape} {a.dtype}, expected {shape} {entry['dtype']}")
        want_shape = tuple(want.shape)
        # Sweep leaves carry two leading grid axes beyond the single-model template.
        if meta["kind"] == "sweep" and entry["path"].startswith(".models"):
            want_shape = (len(meta["num_states"]), len(meta["seeds"])) + want_shape
        if "prng_impl" not in entry and a.shape != want_shape:
            raise ValueError(f"the checkpoint at {path} is corrupt: array {entry['path']} has shape {a.shape}, its config needs {want_shape}")
        leaf = to_device(a)
        if "prng_impl" in entry:
            leaf = jax.random.wrap_key_data(leaf, impl=entry["prng_impl"])
        out.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, out), meta


def load_tree(path):
    """Loads what ``save_tree`` wrote: a model (HMM), a SweepResult or a fit's EMState."""
    return _load(path)[0]


def save_fit_state(state, path, fingerprint: str, fit_key=None) -> None:
    """Saves the EM carry of a fit in progress (replacing the previous one); fit_key: the
    PRNGKey data the fit started from, kept for the model's FitInfo when it is resumed."""
    extra = {"data_fingerprint": fingerprint}
    if fit_key is not None:
        extra["fit_key_data"] = np.asarray(fit_key).tolist()
    save_tree(state, path, overwrite=True, _extra=extra)


def saved_fit_key(path):
    """The fit_key a fit-state checkpoint was saved with ((k,) uint32), or None (saved without one)."""
    data = _checkpoint_meta(Path(os.path.abspath(os.fspath(path)))).get("fit_key_data")
    return None if data is None else jnp.asarray(np.asarray(data, np.uint32))


def load_fit_state(path, config: HMMConfig, fingerprint: str):
    """The EMState saved at path by a fit of ``config`` on the same data, or a clear ValueError."""
    state, meta = _load(path)
    if meta["kind"] != "fit_state":
        raise ValueError(f"{path} holds a {meta['kind']}, not the state of a fit in progress: choose another checkpoint_path")
    if state.model.config != config:
        raise ValueError(f"the fit saved at {path} used {state.model.config}, not {config}: resume with the same config")
    if meta.get("data_fingerprint") != fingerprint:
        raise ValueError(f"the fit saved at {path} was run on other data (or another freeze): resume with the same demos")
    return state
