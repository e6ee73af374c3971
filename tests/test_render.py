"""Rendering writes non-blank images of the expected size and GIFs with the expected frame count."""

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from jaxdrive import render, sim
from jaxdrive import road as rd


def _record(T=6, N=3):
    road = rd.make_road(((400.0, 0.0),), n_lanes=3, lane_width=4.0)
    params = sim.make_params(4.0)
    s = np.array([[50.0 + 2 * t, 70.0 + t, 30.0 + 2.5 * t] for t in range(T)])
    d = np.tile([0.0, 4.0, -4.0], (T, 1))
    X, Y, th = (np.asarray(a) for a in rd.frenet_to_global(road, jnp.asarray(s), jnp.asarray(d)))
    rec = sim.Record(pose=np.stack([X, Y, th], -1), s=s, d=d, v=np.full((T, N), 20.0), valid=np.ones((T, N), bool),
                     vtype=np.tile([0, 1, 2], (T, 1)), signal=np.tile([1, 0, 0], (T, 1)),
                     brake=np.tile([False, True, False], (T, 1)), hv_bits=np.full(T, 0b01001000),
                     hv_action=np.zeros(T, int), t=np.arange(T) * 0.1)
    return rec, road, params


def test_png_size_and_content(tmp_path):
    rec, road, params = _record()
    path = tmp_path / "f.png"
    shape = render.save_png(path, rec, 2, road, params, size=(8.0, 2.0), dpi=100)
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (200, 800, 3) == tuple(shape)
    assert img.std() > 5.0  # not blank
    green = np.all(np.abs(img.astype(int) - [0x22, 0xA8, 0x45]) < 30, axis=-1)
    assert green.sum() > 20  # the HV is drawn
    amber = np.all(np.abs(img.astype(int) - [0xFF, 0xB0, 0x00]) < 40, axis=-1)
    assert amber.sum() > 3  # its turn signal


def test_gif_frames(tmp_path):
    rec, road, params = _record()
    path = tmp_path / "a.gif"
    n = render.save_gif(path, jax.tree.map(np.asarray, rec), road, params, every=2, dpi=50)
    im = Image.open(path)
    assert n == 3 and im.n_frames == 3
