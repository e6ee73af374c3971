"""The tuned-controller file of ``jaxdrive tune`` (format ``jaxdrive-controller`` version 1): the ORT feedback G(V)
of eq. (32) on a speed grid, the feedforward H(V) of eq. (33) for the nominal vehicle and the speed gain k2
(docs/model.md §6). Written by ``write_controller``; read by ``load_controller`` for ``jaxdrive track
--controller`` and ``jaxdrive simulate --controller``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxdrive import files, tracking
from jaxdrive.errors import ParameterError, UsageError
from jaxdrive.kernels import control
from jaxdrive.params import ControllerParams

CONTROLLER_FORMAT = "jaxdrive-controller"
CONTROLLER_NOTE = ("ORT feedback G(V) of eq. (32) on a speed grid (linear interpolation, clamped); H(V) of eq. (33) "
                   "for the nominal vehicle (users recompute H for their vehicle)")


class ControllerFile(NamedTuple):
    """A tuned controller read by ``load_controller``: G(V) on a speed grid and the speed gain k2 (or None)."""

    speeds: np.ndarray  # [K] increasing speeds [m/s]
    G: np.ndarray  # [K, 4] ORT feedback (32)
    H: np.ndarray  # [K] feedforward (33) for the nominal vehicle
    speed_gain: float | None
    path: str

    def schedule(self, speeds, vehicle=None, tyre=None):
        """(G [n, 4], H [n]) on another speed grid (e.g. the simulator's GAIN_SPEEDS): G interpolated linearly
        and clamped like kernels.control.gains_at; H recomputed from G by eq. (33) for ``vehicle``/``tyre``."""
        sp = np.asarray(speeds, float)
        G = np.stack([np.interp(sp, self.speeds, self.G[:, i]) for i in range(4)], -1)
        H = np.array([tracking.feedforward(g, v, vehicle, tyre)[0] for g, v in zip(G, sp)])
        return G, H

    def stable_schedule(self, speeds, vehicle=None, tyre=None, who="the vehicle"):
        """``schedule`` with every G(V) checked: A + B G of eq. (32) Hurwitz at each speed for ``vehicle``/``tyre``
        (tracking.check_gain); otherwise ParameterError('controller', ...) naming ``who``, the speed and the file."""
        G, H = self.schedule(speeds, vehicle, tyre)
        for g, v in zip(G, np.asarray(speeds, float)):
            try:
                tracking.check_gain(g, float(v), vehicle, tyre)
            except ParameterError as e:
                raise ParameterError("controller", f"a G(V) that stabilises every vehicle type ({who} at V = "
                                     f"{v:g} m/s: {e.requirement})", self.path) from None
        return G, H

    def gains(self, vehicle=None, tyre=None):
        """kernels.control.Gains on the file's grid with H recomputed for ``vehicle``/``tyre``."""
        G, H = self.schedule(self.speeds, vehicle, tyre)
        return control.Gains(jnp.asarray(self.speeds, jnp.float32), jnp.asarray(G, jnp.float32),
                             jnp.asarray(H, jnp.float32))

    def controller_params(self, ctrl=None):
        ctrl = ctrl or ControllerParams()
        return ctrl if self.speed_gain is None else ctrl.replace(speed_gain=self.speed_gain)


def load_controller(path) -> ControllerFile:
    """Read a tuned-controller params file (written by ``jaxdrive tune``); UsageError naming the file if bad."""
    if path is None or str(path).strip() == "":
        raise UsageError("--controller: an empty path is not a controller file")
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--controller: {str(p)!r} is not a file")
    try:
        d = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise UsageError(f"--controller: {str(p)!r} is not valid JSON: {e}") from None
    if not isinstance(d, dict) or d.get("format") != CONTROLLER_FORMAT or d.get("version") != 1:
        raise UsageError(f"--controller: {str(p)!r} is not a {CONTROLLER_FORMAT} version 1 file")
    try:
        sp = np.asarray(d["speeds"], float)
        G = np.asarray(d["G"], float)
        H = np.asarray(d["H"], float)
        k2 = d.get("speed_gain")
        k2 = None if k2 is None else float(k2)
    except (KeyError, TypeError, ValueError) as e:
        raise UsageError(f"--controller: {str(p)!r}: missing or non-numeric field ({e})") from None
    K = sp.shape[0] if sp.ndim == 1 else -1
    if K < 1 or G.shape != (K, 4) or H.shape != (K,):
        raise UsageError(f"--controller: {str(p)!r}: need speeds [K], G [K, 4], H [K] (got {sp.shape}, {G.shape}, "
                         f"{H.shape})")
    if not (np.all(np.isfinite(sp)) and np.all(np.isfinite(G)) and np.all(np.isfinite(H))):
        raise UsageError(f"--controller: {str(p)!r}: non-finite numbers")
    lo, hi = tracking.SPEED_RANGE
    if np.any(np.diff(sp) <= 0) or sp[0] < lo or sp[-1] > hi:
        raise UsageError(f"--controller: {str(p)!r}: speeds must increase within [{lo:g}, {hi:g}] m/s")
    if k2 is not None:
        ControllerParams(speed_gain=k2)  # validated (> 0, finite)
    return ControllerFile(sp, G, H, k2, str(p))


def controller_document(speeds, G, H, speed_gain, *, parametrisation, lqr_q=None, lqr_r=None,
                        stability_margin=None) -> dict:
    """The file's JSON object: format, version, provenance (parametrisation, LQR weights for "lqr"), speeds [K],
    G [K, 4], H [K], speed_gain and, if given, stability_margin {"speeds", "margin"} of the nominal vehicle."""
    out = {"format": CONTROLLER_FORMAT, "version": 1, "parametrisation": parametrisation,
           "speeds": [float(v) for v in np.asarray(speeds)], "G": np.asarray(G, float).tolist(),
           "H": np.asarray(H, float).tolist(), "speed_gain": float(np.asarray(speed_gain)), "note": CONTROLLER_NOTE}
    if lqr_q is not None:
        out["lqr_q"] = np.asarray(lqr_q, float).tolist()
        out["lqr_r"] = float(lqr_r)
    if stability_margin is not None:
        sp, margin = stability_margin
        out["stability_margin"] = {"speeds": np.asarray(sp, float).tolist(),
                                   "margin": np.asarray(margin, float).tolist()}
    return out


def write_controller(path, speeds, G, H, speed_gain, **provenance) -> Path:
    """Write a controller file (``controller_document``'s object as indented JSON, atomically); returns the path."""
    return files.write_json(path, controller_document(speeds, G, H, speed_gain, **provenance))
