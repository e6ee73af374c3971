"""Host-side runs of the scenarios: ``jaxdrive simulate`` (a catalog scenario or a scenario distribution,
batched over scenes: ``run_spec`` checks every setting before anything is built, ``simulate`` runs it),
``preset_run`` (a distribution preset under the exact overtaking policy) and the demo's traffic step
(``demo_step``: one GIF per adversarial / traffic preset)."""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import files, render, sim
from jaxdrive.errors import ParameterError, check_int, check_range
from jaxdrive.kernels.vehicle import BRAKES, MODES
from jaxdrive.scenarios import catalog
from jaxdrive.scenarios import dist as sd
from jaxdrive.scenarios.batch import seed_batch
from jaxdrive.sim.events import EVENTS
from jaxdrive.sim.scenario import compiled_scenarios, summarize_events

SEED_MAX = 2**31 - 1  # seeds become int32 PRNG keys; seed + scenes - 1 must fit
DEMO_PRESETS = ("highway-idm", "cut-in", "hard-brake", "wet", "jam")


@dataclass(frozen=True)
class RunSpec:
    """A checked simulate run: a catalog scenario (``dist`` None) or a scenario distribution's scenes."""

    scenario: str  # catalog name, or the distribution's name
    dist: sd.ScenarioDist | None
    scenes: int
    seconds: float | None  # None: the scenario's default
    seed: int  # scene i uses seed + i
    n_vehicles: int
    mode: str
    brakes: str
    dt: float | None  # None: sim.default_dt(mode)


def run_spec(scenario: str | None = None, scenario_dist=None, scenes: int = 1, seconds: float | None = None,
             seed: int = 0, n_vehicles: int | None = None, mode: str = "rolling", brakes: str | None = None,
             dt: float | None = None) -> RunSpec:
    """Every setting of a simulate run checked (ParameterError / UsageError) before any params or scenes are
    built. ``scenario``: a catalog name or a distribution preset (default "dense"); ``scenario_dist``: a spec
    file instead. Brakes default to the paper's rear-wheel braking for catalog scenarios, both axles for
    distributions; vehicle slots to 16, or the distribution's n_vehicles."""
    dist = None
    if scenario_dist is not None and scenario is not None:
        raise ParameterError("scenario", "left out with --scenario-dist (one source of scenes)", scenario)
    if scenario_dist is not None:
        dist = sd.load_spec(scenario_dist)
    elif scenario is None:
        scenario = "dense"
    elif scenario not in catalog.NAMES:
        if scenario not in sd.preset_names():
            raise ParameterError("scenario", f"one of {', '.join(catalog.NAMES + tuple(sd.preset_names()))}",
                                 scenario)
        dist = sd.preset(scenario)
    if dist is not None:
        sd.check_supported(dist)
        scenario = dist.name
    if mode not in MODES:
        raise ParameterError("fidelity", f"one of {', '.join(MODES)}", mode)
    if brakes is None:
        brakes = "rear" if dist is None else "both"
    if brakes not in BRAKES:
        raise ParameterError("brakes", f"one of {', '.join(BRAKES)}", brakes)
    scenes = check_int("scenes", scenes, 1, 100000)
    if n_vehicles is None:
        n_vehicles = 16 if dist is None else dist.n_vehicles
    n_vehicles = check_int("vehicles", n_vehicles, 2, 64)
    seed = check_int("seed", seed, 0, SEED_MAX - scenes + 1)
    if seconds is not None:
        check_range("seconds", seconds, 1.0, 3600.0)
    if dt is not None:
        sim.check_dt(dt, mode)
    return RunSpec(scenario, dist, scenes, seconds, seed, n_vehicles, mode, brakes, dt)


@dataclass(frozen=True)
class Prepared:
    """A RunSpec built up to its compiled run (``prepare``): the program, its arguments and the set-up's cost."""

    sc: catalog.Scenario
    dist: sd.ScenarioDist | None
    cfg: sim.SimConfig
    secs: int
    seeds: np.ndarray
    scenes: sim.Scene
    values: object  # the distribution's ScenarioValues, or None
    fn: object  # the jitted run
    args: tuple
    wall_seconds: float  # set-up wall seconds (simulate's setup_seconds)
    cpu_seconds: float  # the same in CPU seconds of this process (all threads)
    split: dict  # wall seconds by stage: params (catalog, gain and path design), policy, keys, scenes


def prepare(spec: RunSpec, q=None, controller=None, record: bool = False, progress: bool = False) -> Prepared:
    """Everything of ``simulate`` before its compiled run (host set-up): params, policy, keys, scenes."""
    t_start, c_start = time.perf_counter(), time.process_time()
    split, lap = {}, [t_start]

    def stage(name):
        now = time.perf_counter()
        split[name] = now - lap[0]
        lap[0] = now

    dist = spec.dist
    sc = catalog.get(spec.scenario if dist is None else dist.road, n_vehicles=spec.n_vehicles)
    if controller is not None:  # tuned gains (ParameterError unless Hurwitz per type) before any scene
        tuned = sim.make_params(float(sc.params.lane_width), controller=controller)
        sc = dataclasses.replace(sc, params=sc.params.replace(
            ctrl=controller.controller_params(sc.params.ctrl), gains_G=tuned.gains_G, gains_H=tuned.gains_H))
    stage("params")
    q = q if q is not None else sim.overtaking_q(sc.road.n_lanes)
    stage("policy")
    dt = spec.dt if spec.dt is not None else sim.default_dt(spec.mode)
    cfg = sim.SimConfig(n_vehicles=spec.n_vehicles, dt=dt, mode=spec.mode, record=record, brakes=spec.brakes)
    secs = int(round(spec.seconds or sc.seconds))
    seeds = np.arange(spec.scenes) + spec.seed
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    stage("keys")
    if progress:
        print(f"simulating {spec.scenes} scene(s) x {secs} s of {spec.scenario!r} ({spec.mode}, dt={dt:g} s, "
              f"brakes={spec.brakes})...", file=sys.stderr)
    values = None
    if dist is None:
        make = sc.make_scenes or jax.jit(jax.vmap(sc.make_scene))
        scenes = jax.block_until_ready(make(keys))
        fn, args = sim.compiled(cfg, secs, True), (keys, scenes, sc.params, sc.road, q)
    else:
        if dist.n_vehicles != spec.n_vehicles:
            dist = dist.with_vehicles(spec.n_vehicles)
        scenes, values = jax.block_until_ready(seed_batch(dist, keys, seeds, sc))
        fn, args = compiled_scenarios(cfg, secs), (keys, scenes, values, sc.params, sc.road, q)
    stage("scenes")
    return Prepared(sc, dist, cfg, secs, seeds, scenes, values, fn, args, time.perf_counter() - t_start,
                    time.process_time() - c_start, split)


def simulate(spec: RunSpec, q=None, controller=None, record: bool = False, progress: bool = False):
    """Run a RunSpec's scenes in one batch: (summary, records | None, catalog scenario). ``q``: the HV's Q table
    (default: the exact overtaking policy); ``controller``: a jaxdrive.controller.ControllerFile whose G(V)
    replaces the LQR gain tables (Hurwitz-checked per vehicle type). The summary is sim.summarize's per-scene
    and aggregate metrics plus, for a distribution, the events (sim.scenario.summarize_events) and the spec."""
    p = prepare(spec, q, controller, record, progress)
    sc, dist, cfg, secs, seeds, scenes, values, fn, args = (p.sc, p.dist, p.cfg, p.secs, p.seeds, p.scenes,
                                                            p.values, p.fn, p.args)
    t_compile = time.perf_counter()
    fn.precompile(*args)  # timed on its own: compile time is the user's time too, but not the simulator's rate
    t_run = time.perf_counter()
    st, rec = jax.block_until_ready(fn(*args))
    t_end = time.perf_counter()
    summ = sim.summarize(st.metrics, seeds)
    if dist is not None:
        ev = summarize_events(st.event)
        summ["per_scene"].update(ev)
        summ["per_scene"]["event"] = [EVENTS[int(k)] for k in np.asarray(values.event)]
        summ["aggregate"]["events_fired"] = int(sum(ev["event_fired"]))
        summ["scenario_dist"] = dist.to_json()
    summ["scenario"] = spec.scenario
    summ["seconds"] = secs
    summ["brakes"] = spec.brakes
    summ["vehicle_model"] = f"{spec.mode} single-track, {cfg.integrator.upper()}, dt={cfg.dt:g} s"
    summ["controller"] = None if controller is None else controller.path
    vehicles = int(np.asarray(scenes.valid).sum())  # vehicles at the start (HV and TVs of every scene)
    summ["vehicles"] = vehicles
    summ["wall_seconds"] = t_end - t_compile + p.wall_seconds  # set-up, compile and run
    summ["compile_seconds"] = t_run - t_compile
    summ["vehicle_seconds_per_s"] = vehicles * secs / max(t_end - t_run, 1e-9)  # simulated / run time
    summ["vehicle_slots"] = spec.scenes * spec.n_vehicles  # simulated slots, empty ones included
    summ["setup_seconds"] = p.wall_seconds  # params, policy, scene sampling and placement (host)
    summ["setup_cpu_seconds"] = p.cpu_seconds  # the same in CPU seconds of this process (all threads)
    summ["setup_split"] = p.split  # the same by stage: params (catalog, gain and path design), policy, keys, scenes
    return summ, rec, sc


def first_scene(rec):
    """Records of scene 0 of a batched run, as numpy arrays (jaxdrive.render's input)."""
    return jax.tree.map(lambda a: np.asarray(a[0]), rec)


def preset_run(name, scenes: int, seconds: int, seed: int = 0, mode: str = "rolling", brakes: str = "both",
               q=None, record: bool = False, n_vehicles: int | None = None):
    """Host: run ``scenes`` scenes x ``seconds`` of a distribution preset (or a ScenarioDist) under the exact
    overtaking policy (or Q ``q``). Returns (final states, records | None, values, dist, catalog scenario)."""
    dist = sd.preset(name) if isinstance(name, str) else name
    sd.check_supported(dist)
    if n_vehicles is not None and n_vehicles != dist.n_vehicles:
        dist = dist.with_vehicles(n_vehicles)
    sc = catalog.get(dist.road, n_vehicles=dist.n_vehicles)
    cfg = sim.SimConfig(n_vehicles=dist.n_vehicles, mode=mode, brakes=brakes, record=record)
    seeds = np.arange(scenes) + seed
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    scenes_, values = seed_batch(dist, keys, seeds, sc)
    q = sim.overtaking_q(sc.road.n_lanes) if q is None else q
    st, rec = compiled_scenarios(cfg, int(seconds))(keys, scenes_, values, sc.params, sc.road, q)
    return jax.block_until_ready(st), rec, values, dist, sc


def early_event(name: str) -> sd.ScenarioDist:
    """Preset ``name`` with its event moved to t = 3 s (so a short GIF shows it)."""
    dist = sd.preset(name)
    if "event_time" in dist.marginals:
        dist = dist.replace(event_time=sd.parse_marginal("event_time", 3.0))
    return dist


def demo_step(out_dir: Path, quick: bool) -> dict:
    """Demo step: one GIF per adversarial / traffic preset (scene 0 of a short run) and the run's counts."""
    out = files.check_output_path("out", out_dir, kind="dir")
    out.mkdir(parents=True, exist_ok=True)
    res = {}
    for name in DEMO_PRESETS:
        secs = 15 if quick else 20
        st, rec, values, dist, sc = preset_run(early_event(name), 1, secs, seed=0, record=True)
        r0 = first_scene(rec)
        path = Path(out) / f"{name}.gif"
        frames = render.save_gif(path, r0, sc.road, sc.params, every=5)
        m = jax.tree.map(lambda a: np.asarray(a)[0], st.metrics)
        res[name] = {"gif": str(path), "frames": int(frames), "event": EVENTS[int(np.asarray(values.event)[0])],
                     "event_t": summarize_events(st.event)["event_t"][0], "hv_collisions": int(m.hv_collisions),
                     "collisions": int(m.collisions), "hard_brakes": int(m.hard_brakes)}
    return res
