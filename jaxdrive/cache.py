"""JAX's persistent compilation cache for jaxdrive's entry points (the CLI and the gymnasium constructors), so a
second process does not compile the same programs again.

Folder: $JAXDRIVE_COMPILATION_CACHE, default ~/.cache/jaxdrive/xla; "" / "off" / "0" disables it. A cache folder
the user configured for JAX already (JAX_COMPILATION_CACHE_DIR or jax.config) is left as it is.
"""

from __future__ import annotations

import os
import sys

# JAX option -> (type, value; None = the folder): cache every compile over 0.5 s, whatever its size
_SETTINGS = {"jax_compilation_cache_dir": (str, None), "jax_persistent_cache_min_compile_time_secs": (float, "0.5"),
             "jax_persistent_cache_min_entry_size_bytes": (int, "0")}


def enable_compilation_cache() -> str | None:
    """Turn the cache on (idempotent); returns its folder, or None when disabled or the folder is unwritable."""
    path = os.environ.get("JAXDRIVE_COMPILATION_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                                     "jaxdrive", "xla"))
    if path.strip() in ("", "off", "0"):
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
