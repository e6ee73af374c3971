"""Dynamic cells (Section II-D, docs/model.md §2): continuous vehicle states → the HV's 3×3 occupancy and MDP state.

Conventions (single scene; batch scenes with ``vmap``):

* ``s`` position along the road (m, forward positive), ``d`` lateral position (m, from the left road edge,
  positive to the right): lane i spans ``[i·W, (i+1)·W)`` with W the lane width; lanes 0..n-1 left to right.
* ``Vehicles`` holds arrays of shape (M,) (TVs, padded, with a validity ``mask``) or scalars (the HV):
  s, d, v (speed m/s), length ℓ, width, signal (-1 left, 0 none, +1 right; also set while executing a lane
  change), brake (1 when the brake light is lit).
* HV grid cell length eq. (3) ``L_HV = ΔT_HV·V_HV + ℓ_HV``; rows are [s_HV + L/2, s_HV + 3L/2) front,
  [s_HV − L/2, s_HV + L/2) beside, [s_HV − 3L/2, s_HV − L/2) back; columns HV lane −1, 0, +1.
* TV dynamic cell eq. (4) ``L_TV = ΔT_TV·V_TV + ℓ_TV + |ΔV|·Δt``, ΔV = V_TV − V_HV, centred at
  ``s_TV + ½·ΔV·Δt`` (a slower TV's cell moves backward) [code]. CellParams fields may be per-TV arrays
  (e.g. ΔT_TV per vehicle, a_brake = each TV's own deceleration). A lit brake light extends the cell backward
  by the braking closing distance ``½·a_brake·Δt²`` [choice: the extra gap a follower loses in one decision
  interval when the TV brakes at a_brake]. Laterally the cell covers every lane the body overlaps, plus the
  signalled lane [code].

Public signatures::

    occupancy(hv, tvs, mask, lane_width, n_lanes, params, lanes=None, fold_own_lane=False)
        -> (occ (3, 3) bool, state_index int32)
    tv_footprint(tvs, hv_v, lane_width, n_lanes, params, lanes=None) -> (s_lo, s_hi, lane_lo, lane_hi)  # per TV
    neighbour_bits(occ) -> int32 (FL..BR)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import traffic as T


class Vehicles(NamedTuple):
    s: jax.Array
    d: jax.Array
    v: jax.Array
    length: jax.Array
    width: jax.Array
    signal: jax.Array
    brake: jax.Array


class CellParams(NamedTuple):
    """Traced dynamic-cell parameters (defaults [code]: ΔT 1.2 s HV, 0.7 s TVs; Δt = 1 s decision interval)."""

    dT_hv: jax.Array = 1.2
    dT_tv: jax.Array = 0.7
    dt: jax.Array = 1.0
    a_brake: jax.Array = 4.0  # [choice] braking deceleration behind a lit brake light (m/s²)


def hv_cell_length(v_hv, length_hv, params):
    """Eq. (3): L_HV = ΔT·V_HV + ℓ_HV."""
    return params.dT_hv * v_hv + length_hv


def tv_cell_length(v_tv, v_hv, length_tv, params):
    """Eq. (4): L_TV = ΔT·V_TV + ℓ_TV + |ΔV|·Δt."""
    return params.dT_tv * v_tv + length_tv + jnp.abs(v_tv - v_hv) * params.dt


def lane_of(d, lane_width, n_lanes: int):
    """Lane index containing lateral position d (clipped to the road)."""
    return jnp.clip(jnp.floor(d / lane_width), 0, n_lanes - 1).astype(jnp.int32)


def tv_interval(tvs: Vehicles, hv_v, params):
    """Longitudinal extent (s_lo, s_hi) of a TV dynamic cell: eq. (4) centred at s + ½ΔVΔt, brake extension."""
    L = tv_cell_length(tvs.v, hv_v, tvs.length, params)
    centre = tvs.s + 0.5 * (tvs.v - hv_v) * params.dt
    s_lo = centre - 0.5 * L - jnp.where(tvs.brake > 0, 0.5 * params.a_brake * params.dt ** 2, 0.0)
    return s_lo, centre + 0.5 * L


def tv_footprint(tvs: Vehicles, hv_v, lane_width, n_lanes: int, params, lanes=None):
    """TV dynamic cell (docs/model.md §2) → (s_lo, s_hi, lane_lo, lane_hi) with lanes inclusive.

    ``lanes`` = (lane_lo, lane_hi) overrides the lateral extent (e.g. a simulator's origin / target / measured
    lanes of a lane-changing vehicle); otherwise it is derived from d, width and signal.
    """
    s_lo, s_hi = tv_interval(tvs, hv_v, params)
    if lanes is not None:
        return s_lo, s_hi, lanes[0], lanes[1]
    eps = 1e-6 * lane_width
    lo = lane_of(tvs.d - 0.5 * tvs.width + eps, lane_width, n_lanes)
    hi = lane_of(tvs.d + 0.5 * tvs.width - eps, lane_width, n_lanes)
    sig = jnp.sign(tvs.signal).astype(jnp.int32)
    lo = jnp.clip(jnp.minimum(lo, lo + sig), 0, n_lanes - 1)
    hi = jnp.clip(jnp.maximum(hi, hi + sig), 0, n_lanes - 1)
    return s_lo, s_hi, lo, hi


def hv_grid(hv: Vehicles, lane_width, n_lanes: int, params):
    """The HV's 3×3 grid → (row s_lo (3,), row s_hi (3,), column lanes (3,), column exists (3,))."""
    L = hv_cell_length(hv.v, hv.length, params)
    off = jnp.asarray([1.0, 0.0, -1.0])
    lane = lane_of(hv.d, lane_width, n_lanes)
    cols = lane + jnp.arange(-1, 2)
    return hv.s + (off - 0.5) * L, hv.s + (off + 0.5) * L, cols, (cols >= 0) & (cols < n_lanes)


def occupancy(hv: Vehicles, tvs: Vehicles, mask, lane_width, n_lanes: int, params, lanes=None,
              fold_own_lane=False):
    """Occupancy of the HV's 3×3 block by TV dynamic cells and the MDP state index (docs/model.md §1–§2).

    occ[r, c]: r = 0 front, 1 beside, 2 back; c = 0 left, 1 HV lane, 2 right; cells beyond the road are
    False; occ[1, 1] flags a TV cell overlapping the HV's own cell (the state index ignores it).
    ``lanes``: optional explicit TV lane bounds (see tv_footprint). ``fold_own_lane``: a TV cell in the HV's
    own cell also marks front (TV ahead of the HV) or back (TV behind) [simulator choice].
    """
    r_lo, r_hi, cols, exists = hv_grid(hv, lane_width, n_lanes, params)
    s_lo, s_hi, lo, hi = tv_footprint(tvs, hv.v, lane_width, n_lanes, params, lanes)
    over_s = (s_lo[:, None] < r_hi[None, :]) & (s_hi[:, None] > r_lo[None, :])  # (M, 3 rows)
    over_l = (lo[:, None] <= cols[None, :]) & (hi[:, None] >= cols[None, :])  # (M, 3 cols)
    # each TV's hits as the bits of one word (cell (r, c): bit 3r + c), OR-reduced over the TVs: the cell test runs
    # once per TV, not once per TV and grid cell. fold_own_lane ORs an own-cell hit into front (bit 1) or back
    # (bit 7); the HV's column always exists, so exists[1] masks nothing there
    on = mask > 0
    code = 0
    for r in range(3):
        for c in range(3):
            code = code | ((over_s[:, r] & over_l[:, c] & on).astype(jnp.int32) << (3 * r + c))
    if fold_own_lane:
        own = over_s[:, 1] & over_l[:, 1] & on
        code = code | ((own & (tvs.s > hv.s)).astype(jnp.int32) << 1) | ((own & (tvs.s < hv.s)).astype(jnp.int32) << 7)
    word = jnp.bitwise_or.reduce(code, axis=0)
    occ = ((word >> jnp.arange(9, dtype=jnp.int32)) & 1).reshape(3, 3).astype(bool) & exists[None, :]
    return occ, state_index_from_occupancy(occ, cols[1], n_lanes)


def neighbour_bits(occ):
    """3×3 occupancy (HV cell ignored) → 8 neighbour bits FL FC FR L R BL BC BR (FL = bit 7), int32."""
    o = occ.astype(jnp.int32).reshape(-1)
    order = [0, 1, 2, 3, 5, 6, 7, 8]  # FL FC FR L R BL BC BR
    return sum(o[k] << (7 - i) for i, k in enumerate(order))


def state_index_from_occupancy(occ, lane, n_lanes: int):
    """3×3 occupancy (HV cell ignored) + HV lane → state index 0..319."""
    return T.encode(neighbour_bits(occ), T.family(lane, n_lanes))
