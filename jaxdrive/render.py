"""Top-down rendering of simulator records (sim.Record of one scene): PNG frames and animated GIFs.

Road (edges solid, lane lines dashed), vehicles as oriented boxes coloured by type (HV green), turn
signals (amber dot on the front corner of the signalled side), brake lights (red bar at the rear), and
optionally the HV's 3x3 dynamic cells (eq. 3; red = occupied), slot labels, and the marks of a crash replay
(``marks``: the contact outlined in red with its time and delta-v, stopped wrecks, the event vehicle outlined in
orange from the event's start). matplotlib (Agg) + Pillow.
"""

from __future__ import annotations

import io as _io

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import files, xla_options
from jaxdrive import road as rd

TYPE_COLOURS = ("#3b6fd6", "#8c6d46", "#9b4fc2")  # sedan, truck, motorcycle
HV_COLOUR = "#22a845"
TYPE_LABELS = ("sedan", "truck", "motorcycle")
CELL_ORDER = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))  # FL FC FR L R BL BC BR
VIEW = (-45.0, 75.0)  # default window along the road around the HV [m]: 120 m, vehicles clearly visible
MARGIN = 1.5  # [m] shown beyond each road edge
WIDTH_IN = 10.0  # figure width [in]
TITLE_IN, LEGEND_IN, SUPTITLE_IN = 0.24, 0.32, 0.34  # layout bands [in]
CONTACT_COLOUR, EVENT_COLOUR = "#e0001b", "#ff7f0e"


def _band(road, view):
    """(length, height) in metres of the cropped view: the road plus MARGIN on each side."""
    return float(view[1] - view[0]), float(road.n_lanes * road.lane_width + 2.0 * MARGIN)


def _row_height(road, view, width_in=WIDTH_IN):
    """Axes height [in] that shows the view at equal aspect over the full figure width."""
    span, band = _band(road, view)
    return width_in * band / span


def _to_global(road, s, d):
    """rd.frenet_to_global as one compiled call per argument shape (not one dispatch per operation)."""
    return xla_options.host_jit(rd.frenet_to_global)(road, s, d)


def _np(rec):
    return jax.tree.map(np.asarray, rec)


def _road_lines(road, s0, s1, n=120):
    """[(X, Y, is edge)] of the road edges and lane lines over [s0, s1]; s0, s1 may be arrays (one view each:
    X, Y then (..., n))."""
    s = np.asarray(s0, float)[..., None] + np.linspace(0.0, 1.0, n) * (np.asarray(s1, float) - np.asarray(s0, float))[
        ..., None]
    half = 0.5 * road.n_lanes * road.lane_width
    d = half - np.arange(road.n_lanes + 1) * road.lane_width  # one batched projection for every line
    X, Y, _ = _to_global(road, jnp.asarray(s)[None], jnp.asarray(d).reshape((-1,) + (1,) * s.ndim))
    return [(np.asarray(X[k]), np.asarray(Y[k]), k in (0, road.n_lanes)) for k in range(road.n_lanes + 1)]


def view_geometry(road, rec, blocks, view=VIEW):
    """{block: (road lines, view centre (X0, Y0))} of HV-centred views, projected in one batched call (draw_frame's
    ``geometry``: a GIF's frames then need no projection each)."""
    ks = list(blocks)
    s_hv = np.asarray(rec.s, float)[ks, 0]
    lines = _road_lines(road, s_hv + view[0] - 20, s_hv + view[1] + 20)
    X0, Y0, _ = _to_global(road, jnp.asarray(s_hv + 0.5 * (view[0] + view[1])), jnp.zeros(len(ks)))
    X0, Y0 = np.asarray(X0), np.asarray(Y0)
    return {k: ([(X[i], Y[i], e) for X, Y, e in lines], (float(X0[i]), float(Y0[i]))) for i, k in enumerate(ks)}


def _box(x, y, psi, length, width):
    c, s = np.cos(psi), np.sin(psi)
    pts = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * [length, width]
    return np.stack([x + pts[:, 0] * c - pts[:, 1] * s, y + pts[:, 0] * s + pts[:, 1] * c], -1)


def draw_frame(ax, rec, k, road, params, view=VIEW, cells=True, cell_dt_headway=None, title=None, labels=False,
               marks=None, geometry=None):
    """Draw block k of a single-scene record on a matplotlib axis (HV-centred window view). ``labels``: slot
    numbers (HV for slot 0); ``marks``: {"contact_t", "slots", "delta_v", "event_t", "event_slot", "event"} of a
    crash replay (None values: not shown); ``geometry``: view_geometry's entry of block k."""
    from matplotlib.patches import Polygon  # matplotlib: slow to import, only when drawing

    length = np.asarray(params.types.length)
    width = np.asarray(params.types.width)
    s_hv = float(rec.s[k, 0])
    lines, centre = geometry if geometry is not None else view_geometry(road, rec, [k], view)[k]
    for X, Y, edge in lines:
        ax.plot(X, Y, color="k" if edge else "0.6", lw=1.6 if edge else 0.8, ls="-" if edge else (0, (6, 6)),
                zorder=1)
    if cells:
        headway = float(params.hv_headway) if cell_dt_headway is None else cell_dt_headway
        L = headway * float(rec.v[k, 0]) + float(length[int(rec.vtype[k, 0])])
        lane = int(rd.lane_of(road, jnp.asarray(rec.d[k, 0])))
        bits = int(rec.hv_bits[k])
        for n, (dr, dl) in enumerate(CELL_ORDER):
            ln = lane + dl
            if not 0 <= ln < road.n_lanes:
                continue
            sc = s_hv - dr * L
            dc = float(rd.lane_center(road, ln))
            ss = np.array([sc - L / 2, sc + L / 2, sc + L / 2, sc - L / 2])
            dd = np.array([dc - road.lane_width / 2, dc - road.lane_width / 2, dc + road.lane_width / 2,
                           dc + road.lane_width / 2])
            X, Y, _ = _to_global(road, jnp.asarray(ss), jnp.asarray(dd))
            occ = (bits >> (7 - n)) & 1
            ax.add_patch(Polygon(np.stack([np.asarray(X), np.asarray(Y)], -1), closed=True,
                                 facecolor="#e23b3b" if occ else "#6fcf97", alpha=0.18, edgecolor="none", zorder=2))
    mk = marks or {}
    t_now = float(rec.t[k])
    hit = mk.get("contact_t") is not None and t_now >= float(mk["contact_t"]) - 1e-4
    ev_on = mk.get("event_t") is not None and t_now >= float(mk["event_t"]) - 1e-4 and not hit
    wreck = rec.wreck if getattr(rec, "wreck", None) is not None else np.zeros_like(rec.valid)
    for j in range(rec.valid.shape[1]):
        if not (rec.valid[k, j] or wreck[k, j]):
            continue
        ds = float(rec.s[k, j]) - s_hv
        if not view[0] - 15 < ds < view[1] + 15:
            continue
        t = int(rec.vtype[k, j])
        x, y, psi = (float(a) for a in rec.pose[k, j])
        Lj, Wj = float(length[t]), float(width[t])
        colour = HV_COLOUR if j == 0 else TYPE_COLOURS[t]
        edge, lw = "k", 0.6
        if hit and j in tuple(mk.get("slots") or ()):
            edge, lw = CONTACT_COLOUR, 2.4
        elif ev_on and j == mk.get("event_slot"):
            edge, lw = EVENT_COLOUR, 2.0
        ax.add_patch(Polygon(_box(x, y, psi, Lj, Wj), closed=True, facecolor=colour, edgecolor=edge, lw=lw,
                             zorder=4))
        if labels:
            ax.text(x, y + 0.5 * Wj + 0.4, "HV" if j == 0 else str(j), fontsize=6, ha="center", va="bottom",
                    zorder=7)
        c, s = np.cos(psi), np.sin(psi)
        if rec.brake[k, j]:
            bx, by = x - 0.5 * Lj * c, y - 0.5 * Lj * s
            ax.plot([bx + 0.4 * Wj * s, bx - 0.4 * Wj * s], [by - 0.4 * Wj * c, by + 0.4 * Wj * c], color="red",
                    lw=2.5, zorder=5, solid_capstyle="butt")
        sig = int(rec.signal[k, j])
        if sig != 0:
            fx = x + 0.45 * Lj * c - sig * 0.5 * Wj * s
            fy = y + 0.45 * Lj * s + sig * 0.5 * Wj * c
            ax.plot([fx], [fy], "o", color="#ffb000", ms=4.5, mec="k", mew=0.4, zorder=6)
    X0, Y0 = centre
    span, band = _band(road, view)
    ax.set_xlim(float(X0) - span / 2, float(X0) + span / 2)
    ax.set_ylim(float(Y0) - band / 2, float(Y0) + band / 2)
    ax.set_aspect("equal", adjustable="box")
    ax.set_facecolor("#f4f4f4")
    ax.set_xticks([])
    ax.set_yticks([])
    for sp in ax.spines.values():
        sp.set_visible(False)
    if title is None:
        title = f"t = {t_now:.1f} s   HV {float(rec.v[k, 0]):.1f} m/s"
        if ev_on:
            title += f"   {mk.get('event') or 'event'} started at {float(mk['event_t']):.1f} s"
        if hit:
            dv = mk.get("delta_v")
            title += f"   CONTACT at {float(mk['contact_t']):.1f} s" + (f", dv {float(dv):.1f} m/s" if dv is not None
                                                                        else "")
    ax.set_title(title, fontsize=9, pad=3, color=CONTACT_COLOUR if hit else "k")


def _legend(fig, bottom_in):
    from matplotlib.lines import Line2D  # matplotlib: slow to import, only when drawing
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=HV_COLOUR, edgecolor="k", label="HV")]
    handles += [Patch(facecolor=c, edgecolor="k", label=lab) for c, lab in zip(TYPE_COLOURS, TYPE_LABELS)]
    handles += [Line2D([], [], marker="o", ls="", color="#ffb000", mec="k", label="turn signal"),
                Line2D([], [], color="red", lw=2.5, label="brake light"),
                Patch(facecolor="#e23b3b", alpha=0.3, label="occupied cell"),
                Patch(facecolor="#6fcf97", alpha=0.3, label="free cell")]
    h = fig.get_size_inches()[1]
    fig.legend(handles=handles, loc="center", bbox_to_anchor=(0.5, bottom_in / h), ncol=8, fontsize=7,
               frameon=False)


def _layout(road, view, n_rows, suptitle=False, width_in=WIDTH_IN):
    """Figure size and axes rectangles (figure fractions, top row first) for n_rows cropped road views."""
    row = _row_height(road, view, width_in)
    h = n_rows * (row + TITLE_IN) + LEGEND_IN + (SUPTITLE_IN if suptitle else 0.0)
    rects = []
    for i in range(n_rows):
        bottom = LEGEND_IN + (n_rows - 1 - i) * (row + TITLE_IN)
        rects.append((0.0, bottom / h, 1.0, row / h))
    return (width_in, h), rects


def _sized_view(road, view, size):
    """(figure size, axes rectangle, view) of one frame: default size fits ``view``; an exact ``size`` fills the
    axes height with the road band and adapts the view length (same centre)."""
    if size is None:
        figsize, rects = _layout(road, view, 1)
        return figsize, rects[0], view
    figsize = (float(size[0]), float(size[1]))
    ax_h = max(figsize[1] - TITLE_IN - LEGEND_IN, 0.2)
    span = figsize[0] * _band(road, view)[1] / ax_h
    c = 0.5 * (view[0] + view[1])
    return figsize, (0.0, LEGEND_IN / figsize[1], 1.0, ax_h / figsize[1]), (c - 0.5 * span, c + 0.5 * span)


def frame_figure(rec, k, road, params, cells=True, size=None, dpi=100, title=None, view=VIEW, labels=False,
                 marks=None, geometry=None):
    """A matplotlib Figure of block k with a legend, cropped to the road (default size fits ``view``;
    ``geometry``: view_geometry's entry of block k for the sized view)."""
    import matplotlib  # slow to import, only when drawing

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # slow to import, only when drawing

    rec = _np(rec)
    figsize, rect, view = _sized_view(road, view, size)
    fig = plt.figure(figsize=figsize, dpi=dpi)
    ax = fig.add_axes(rect)
    draw_frame(ax, rec, k, road, params, view=view, cells=cells, title=title, labels=labels, marks=marks,
               geometry=geometry)
    _legend(fig, 0.5 * LEGEND_IN)
    return fig


def frame_rgb(rec, k, road, params, cells=True, size=None, dpi=100, labels=False, marks=None, geometry=None):
    """RGB uint8 array (H, W, 3) of block k."""
    import matplotlib.pyplot as plt  # slow to import, only when drawing

    fig = frame_figure(rec, k, road, params, cells=cells, size=size, dpi=dpi, labels=labels, marks=marks,
                       geometry=geometry)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def save_png(path, rec, k, road, params, cells=True, size=None, dpi=100):
    """Write block k as a PNG (atomic); returns the image shape."""
    from PIL import Image  # Pillow (matplotlib's image library): only when writing images

    img = frame_rgb(rec, k, road, params, cells=cells, size=size, dpi=dpi)
    buf = _io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    files.write_bytes(path, buf.getvalue())
    return img.shape


def save_gif(path, rec, road, params, every=5, cells=True, size=None, dpi=80, fps=10, blocks=None, labels=False,
             marks=None):
    """Animated GIF of every ``every``-th block (or of the listed ``blocks``); returns the number of frames."""
    import matplotlib.pyplot as plt  # slow to import, only when drawing
    from PIL import Image  # Pillow (matplotlib's image library): only when writing images

    rec = _np(rec)
    ks = list(range(0, rec.t.shape[0], every) if blocks is None else blocks)
    view = _sized_view(road, VIEW, size)[2]
    geo = view_geometry(road, rec, ks, view)
    fig = frame_figure(rec, ks[0], road, params, cells=cells, size=size, dpi=dpi, labels=labels, marks=marks,
                       geometry=geo[ks[0]])
    ax, frames = fig.axes[0], []
    for i, k in enumerate(ks):  # one figure and legend; each frame redraws the axes only
        if i:
            ax.clear()
            draw_frame(ax, rec, k, road, params, view=view, cells=cells, labels=labels, marks=marks, geometry=geo[k])
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    plt.close(fig)
    buf = _io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    files.write_bytes(path, buf.getvalue())
    return len(frames)


def strip_png(path, rec, road, params, blocks, cells=True, dpi=110, title=None, view=VIEW):
    """Several blocks stacked vertically in one PNG (a Fig. 14 row), each cropped to the road."""
    import matplotlib.pyplot as plt  # slow to import, only when drawing

    rec = _np(rec)
    figsize, rects = _layout(road, view, len(blocks), suptitle=bool(title))
    fig = plt.figure(figsize=figsize, dpi=dpi)
    for rect, k in zip(rects, blocks):
        draw_frame(fig.add_axes(rect), rec, k, road, params, view=view, cells=cells)
    _legend(fig, 0.5 * LEGEND_IN)
    if title:
        fig.suptitle(title, fontsize=10, y=1.0 - 0.5 * SUPTITLE_IN / figsize[1], va="center")
    files.save_figure(fig, path, dpi=dpi)
    plt.close(fig)
