"""jaxdrive: vectorised highway traffic, planning and control (You, Lu, Filev, Tsiotras, T-ITS 2019)."""

import os as _os

__version__ = "0.1.0"


def _xla_cpu_defaults():
    """XLA:CPU's newer fusion emitters run jaxdrive's tyre/vehicle kernels 2-4x slower than the classic
    loop emitters (experiments/bench/dynamics.py); select the classic ones unless the user set the flag or
    JAXDRIVE_XLA_DEFAULTS=0. XLA_FLAGS is read when the first computation creates the backend, so this
    takes effect whenever jaxdrive is imported before any JAX computation runs. Applied only to jaxlib
    versions known to have the flag (unknown flags are fatal in XLA)."""
    if _os.environ.get("JAXDRIVE_XLA_DEFAULTS", "1") == "0":
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return
    try:
        from importlib.metadata import version

        major, minor = (int(p) for p in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave XLA alone
        return
    if (0, 10) <= (major, minor) < (0, 11):
        _os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()


_xla_cpu_defaults()
