"""JAX's persistent compilation cache for jaxdrive's entry points (the CLI and the gymnasium constructors), so a
second process does not compile the same programs again, and a small on-disk cache of host-side design results
(``cached_arrays``: gain tables, lane-change path tables, the HV policy's Q), so it does not redesign them either.

Folder: $JAXDRIVE_COMPILATION_CACHE, default ~/.cache/jaxdrive/xla; "" / "off" / "0" disables both. A cache folder
the user configured for JAX already (JAX_COMPILATION_CACHE_DIR or jax.config) is left as it is. Design results
live in its ``design`` subfolder, one .npz per result, keyed by a hash of the inputs, the package version and the
source of the modules the design reaches (an edit to any of them redesigns).
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import types
from pathlib import Path

import numpy as np

from jaxdrive import files

# JAX option -> (type, value; None = the folder): cache every compile, however short or small (a fresh process's
# host set-up loads its small jits: warm simulate set-up 1.04 -> 0.41 s at 64 scenes, 1.20 -> 0.88 s at 4096)
_SETTINGS = {"jax_compilation_cache_dir": (str, None), "jax_persistent_cache_min_compile_time_secs": (float, "0"),
             "jax_persistent_cache_min_entry_size_bytes": (int, "0")}
_KEY = "__key__"  # the entry's full key, stored beside its arrays and compared on load


def cache_folder() -> str | None:
    """$JAXDRIVE_COMPILATION_CACHE (default ~/.cache/jaxdrive/xla), or None when it is set to "" / "off" / "0"."""
    path = os.environ.get("JAXDRIVE_COMPILATION_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                                     "jaxdrive", "xla"))
    return None if path.strip() in ("", "off", "0") else path


def enable_compilation_cache() -> str | None:
    """Turn the cache on (idempotent); returns its folder, or None when disabled or the folder is unwritable."""
    path = cache_folder()
    if path is None:
        return None
    live = sys.modules.get("jax")
    current = os.environ.get("JAX_COMPILATION_CACHE_DIR") or (live.config.jax_compilation_cache_dir if live else None)
    if current:  # the user's own cache (or ours, already on)
        return current
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # an unwritable home: run without the cache rather than fail
        return None
    # through the environment, so jax need not be imported here (commands set XLA_FLAGS before their import)
    for k, (_, v) in _SETTINGS.items():
        os.environ.setdefault(k.upper(), path if v is None else v)
    if live is not None:  # already imported: set the live config, and let the cache re-read it
        from jax.experimental.compilation_cache import compilation_cache

        for k, (conv, _) in _SETTINGS.items():
            live.config.update(k, conv(os.environ[k.upper()]))
        compilation_cache.reset_cache()
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


def _project_modules(root: str) -> list:
    """Module ``root`` and every jaxdrive module it reaches through its globals (modules, and the modules that
    define the functions and classes it imported), transitively."""
    seen, stack = {}, [root]
    while stack:
        name = stack.pop()
        mod = sys.modules.get(name)
        if name in seen or mod is None or not getattr(mod, "__file__", None):
            continue
        seen[name] = mod
        for v in vars(mod).values():
            dep = v.__name__ if isinstance(v, types.ModuleType) else getattr(v, "__module__", None)
            if isinstance(dep, str) and dep.split(".")[0] == "jaxdrive" and dep not in seen:
                stack.append(dep)
    return [seen[k] for k in sorted(seen)]


@functools.cache
def _source_digest(root: str) -> str:
    """sha256 of the source of _project_modules(root), read once per process."""
    h = hashlib.sha256()
    for mod in _project_modules(root):
        h.update(mod.__name__.encode())
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


def _load(path: Path, key: str):
    try:
        with np.load(path, allow_pickle=False) as z:
            if _KEY not in z.files or str(z[_KEY]) != key:
                return None
            return {k: np.array(z[k]) for k in z.files if k != _KEY}
    except Exception:  # a damaged entry (truncated zip, bad CRC, not an npz): redesigned and rewritten
        return None


def cached_arrays(name: str, inputs, compute):
    """``compute()`` (a dict of NumPy arrays) memoised on disk: the design folder's ``{name}-{hash}.npz``, hash of
    ``repr(inputs)``, the package version, NumPy's and JAX's versions, JAX's backend and the source of the module
    defining ``compute`` with every jaxdrive module it reaches (_project_modules).
    Disabled (cache_folder() None): ``compute()``. A missing, damaged or mismatched entry is recomputed and
    rewritten atomically; an unwritable folder is skipped. Loaded arrays equal the computed ones bit for bit."""
    folder = cache_folder()
    if folder is None:
        return compute()
    jax = sys.modules.get("jax")  # every caller has imported it: its version and backend join the key
    platform = (jax.__version__, jax.default_backend()) if jax is not None else None
    version = sys.modules["jaxdrive"].__version__  # the package (imported before any of its modules)
    key = repr((name, inputs, version, np.__version__, platform, _source_digest(compute.__module__)))
    path = Path(folder) / "design" / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:32]}.npz"
    out = _load(path, key)
    if out is not None:
        return out
    out = {k: np.asarray(v) for k, v in compute().items()}
    try:
        files.write_npz(path, **out, **{_KEY: np.asarray(key)})
    except OSError:
        pass
    return out
