"""`jaxdrive simulate`: run the continuous traffic simulator on a named scenario, batched over scenes."""

from __future__ import annotations

HELP = "continuous traffic simulation (policy -> cells -> maneuver -> path -> control -> dynamics), batched"


def add_arguments(p):
    p.add_argument("--scenario", default=None,
                   help="fig14-overtake | fig14-brake | dense | sparse | dense-curvy (paper traffic), or a scenario "
                        "distribution preset: highway-idm | cut-in | hard-brake | wet | jam | random-traffic "
                        "(default: dense)")
    p.add_argument("--scenario-dist", default=None,
                   help="scenario distribution file (.json / .toml, jaxdrive.scenarios.dist): per-scene parameters")
    p.add_argument("--policy", default=None,
                   help="train --out folder (or .npy/.npz file) with a Q table (3, 320, 5); default: exact overtaking "
                        "policy by value iteration")
    p.add_argument("--seconds", type=float, default=None, help="simulated time per scene [s] (scenario default)")
    p.add_argument("--seed", type=int, default=0, help="base seed; scene i uses seed + i")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes simulated in one batch")
    p.add_argument("--vehicles", type=int, default=None,
                   help="vehicle slots per scene (HV + TVs; default 16, or the distribution's n_vehicles)")
    p.add_argument("--fidelity", "--mode", dest="mode", default="rolling",
                   help="vehicle model: kinematic | rolling | full (--mode is an alias)")
    p.add_argument("--brakes", default=None,
                   help="rear (the paper's rear-wheel braking) | both (both axles, up to mu g); default: rear for "
                        "paper scenarios, both for scenario distributions")
    p.add_argument("--dt", type=float, default=None,
                   help="physics step [s] (default 0.01 rolling, 0.001 full: sim.default_dt)")
    p.add_argument("--gif", default=None, help="write an animated GIF of scene 0 to this file")
    p.add_argument("--png", default=None, help="write the last frame of scene 0 to this PNG")
    p.add_argument("--controller", default=None,
                   help="tuned controller file (.json from `jaxdrive tune`): its G(V) replaces the LQR gain tables "
                        "(H by eq. (33) per vehicle type; refused unless Hurwitz for every type and speed)")
    p.add_argument("--replay", default=None,
                   help="safety campaign folder (`jaxdrive safety --out`): re-run exactly the listed scene --scene")
    p.add_argument("--scene", type=int, default=None, help="scene seed of the campaign to replay (with --replay)")
    p.add_argument("--json", action="store_true", help="print metrics (per scene and aggregate) as JSON")


def load_q(path):
    """Validated Q table from a policy folder or file (jaxdrive.mdp.load_policy)."""
    from jaxdrive import mdp
    from jaxdrive.errors import ParameterError
    from jaxdrive.sim import check_q

    try:
        return check_q(mdp.load_policy(path))
    except ParameterError as e:  # name the flag and the file, not check_q's argument
        raise ParameterError("policy", f"a file holding a Q table {e.requirement} ({str(path)!r})", e.value) from None


SEED_MAX = 2**31 - 1  # seeds become int32 PRNG keys; seed + scenes - 1 must fit
SCENE_SEED_MAX = 2**63 - 1  # campaign scene seeds (scenario_dist.scene_seed) are 64-bit
# flags a replay takes from the campaign: giving one with --replay is an error, not silently ignored
REPLAY_MANIFEST_KEYS = ("dist", "runner", "seconds", "chunk")  # what safety.replay_scene reads from manifest.json
REPLAY_FIXED = ("scenario", "scenario_dist", "policy", "controller", "seconds", "vehicles", "brakes", "dt", "png")


def validate_replay(args):
    """--replay DIR --scene SEED [--gif F]: the folder, the seed and the gif path checked before work."""
    from pathlib import Path

    from jaxdrive import files
    from jaxdrive.errors import UsageError, check_int

    if args.scene is None:
        raise UsageError("--replay needs --scene SEED (a scene seed listed by the campaign)")
    for name in REPLAY_FIXED:
        if getattr(args, name) is not None:
            raise UsageError(f"--{name.replace('_', '-')} is not used with --replay (the campaign fixes it)")
    if args.seed != 0 or args.scenes != 1:
        raise UsageError("--seed/--scenes are not used with --replay (give the scene seed with --scene)")
    if not str(args.replay).strip():
        raise UsageError("--replay: an empty path is not a campaign folder")
    args.scene = check_int("scene", args.scene, 0, SCENE_SEED_MAX)
    if args.gif is not None:
        files.check_output_path("--gif", args.gif, "file", suffixes=(".gif",))
    out = Path(args.replay)
    if not out.is_dir():
        raise UsageError(f"--replay: {str(out)!r} is not a folder")
    man = out / "manifest.json"
    if not man.is_file():
        raise UsageError(f"--replay: {str(out)!r} holds no safety campaign (no manifest.json)")
    m = files.read_json_object(man, "--replay")
    if not all(k in m for k in REPLAY_MANIFEST_KEYS) or not isinstance(m.get("runner"), dict):
        raise UsageError(f"--replay: {str(man)!r} is damaged or not a safety campaign manifest (needs the keys "
                         f"{', '.join(REPLAY_MANIFEST_KEYS)})")


def validate(args):
    """Every flag and output path checked before any work starts (ParameterError / UsageError)."""
    from jaxdrive import files
    from jaxdrive.errors import ParameterError, UsageError, check_int, check_range
    from jaxdrive.kernels.vehicle import BRAKES, MODES
    from jaxdrive.scenarios import NAMES
    from jaxdrive.scenarios import dist as sd
    from jaxdrive.sim.config import check_dt

    args.dist = args.q = args.cf = None
    if args.replay is not None:
        return validate_replay(args)
    if args.scene is not None:
        raise UsageError("--scene is only used with --replay DIR")
    if args.scenario_dist is not None and args.scenario is not None:
        raise ParameterError("scenario", "left out with --scenario-dist (one source of scenes)", args.scenario)
    if args.scenario_dist is not None:
        args.dist = sd.load(args.scenario_dist)
    elif args.scenario is None:
        args.scenario = "dense"
    elif args.scenario not in NAMES:
        if args.scenario not in sd.preset_names():
            raise ParameterError("scenario", f"one of {', '.join(NAMES + tuple(sd.preset_names()))}", args.scenario)
        args.dist = sd.preset(args.scenario)
    if args.dist is not None:
        sd.check_supported(args.dist)
        args.scenario = args.dist.name
    if args.mode not in MODES:
        raise ParameterError("fidelity", f"one of {', '.join(MODES)}", args.mode)
    if args.brakes is None:
        args.brakes = "rear" if args.dist is None else "both"
    if args.brakes not in BRAKES:
        raise ParameterError("brakes", f"one of {', '.join(BRAKES)}", args.brakes)
    args.scenes = check_int("scenes", args.scenes, 1, 100000)
    if args.vehicles is None:
        args.vehicles = 16 if args.dist is None else args.dist.n_vehicles
    args.vehicles = check_int("vehicles", args.vehicles, 2, 64)
    args.seed = check_int("seed", args.seed, 0, SEED_MAX - args.scenes + 1)
    if args.seconds is not None:
        check_range("seconds", args.seconds, 1.0, 3600.0)
    if args.dt is not None:
        check_dt(args.dt, args.mode)
    if args.policy is not None and not str(args.policy).strip():
        raise ParameterError("policy", "a policy folder or .npy/.npz file", args.policy)
    if args.gif is not None:
        files.check_output_path("--gif", args.gif, "file", suffixes=(".gif",))
    if args.png is not None:
        files.check_output_path("--png", args.png, "file", suffixes=(".png",))
    if args.policy is not None:  # read and validated before any params or scenes are built
        args.q = load_q(args.policy)
    if args.controller is not None:
        from jaxdrive.controller import load_controller

        args.cf = load_controller(args.controller)


def replay(args) -> int:
    """Re-run campaign scene args.scene (safety.replay_gif / replay_scene) and print its parameters, outcomes
    and whether the re-run reproduced the stored outcomes bit for bit."""
    import json
    import math
    import sys

    import numpy as np

    from jaxdrive.workflows import safety

    print(f"replaying scene {args.scene} of {args.replay}...", file=sys.stderr)
    if args.gif is not None:
        res = safety.replay_gif(args.replay, args.scene, args.gif, check=True)
        print(f"wrote {args.gif} ({res.get('frames')} frames)", file=sys.stderr)
    else:
        _, params, _ = safety.replay_scene(args.replay, args.scene, record=False, check=True)
        stored, replayed = params.pop("stored_outcomes"), params.pop("replayed_outcomes")
        plain = lambda v: (lambda x: None if isinstance(x, float) and not math.isfinite(x) else x)(
            v.item() if hasattr(v, "item") else v)
        res = {"scene_seed": args.scene, "gif": None,
               "bit_identical": all(np.array_equal(stored[k], replayed[k]) for k in stored),
               "params": {k: plain(v) for k, v in params.items()},
               "outcomes": {k: plain(v) for k, v in stored.items()}}
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{'bit_identical':>22}: {res['bit_identical']}")
        for k, v in res["outcomes"].items():
            print(f"{k:>22}: {v}")
    return 0 if res["bit_identical"] is not False else 1


def _with_slots(dist, n_vehicles):
    from jaxdrive.scenarios import dist as sd

    return sd.ScenarioDist(dist.marginals, dist.name, dist.description, dist.road, n_vehicles)


def run(args) -> int:
    import json
    import sys

    validate(args)
    if args.replay is not None:
        return replay(args)
    import dataclasses

    from jaxdrive import scenarios

    dist = args.dist
    sc = scenarios.get(args.scenario if dist is None else dist.road, n_vehicles=args.vehicles)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdrive import sim

    if args.cf is not None:  # tuned gains (Hurwitz-checked per type, ParameterError otherwise) before any scene
        tuned = sim.make_params(float(sc.params.lane_width), controller=args.cf)
        sc = dataclasses.replace(sc, params=sc.params.replace(
            ctrl=args.cf.controller_params(sc.params.ctrl), gains_G=tuned.gains_G, gains_H=tuned.gains_H))
    q = args.q if args.q is not None else sim.overtaking_q(sc.road.n_lanes)
    dt = args.dt if args.dt is not None else sim.default_dt(args.mode)
    record = args.gif is not None or args.png is not None
    cfg = sim.SimConfig(n_vehicles=args.vehicles, dt=dt, mode=args.mode, record=record, brakes=args.brakes)
    secs = int(round(args.seconds or sc.seconds))
    seeds = np.arange(args.scenes) + args.seed
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    print(f"simulating {args.scenes} scene(s) x {secs} s of {args.scenario!r} ({args.mode}, dt={dt:g} s, "
          f"brakes={args.brakes})...", file=sys.stderr)
    if dist is None:
        scenes = jax.jit(jax.vmap(sc.make_scene))(keys)
        st, rec = sim.compiled(cfg, secs, True)(keys, scenes, sc.params, sc.road, q)
    else:
        from jaxdrive.sim import scenario as scen

        if dist.n_vehicles != args.vehicles:
            dist = _with_slots(dist, args.vehicles)
        scenes, values = scen.dist_batch(dist, keys, np.arange(args.scenes), args.seed, sc)
        st, rec = scen.compiled_scenarios(cfg, secs)(keys, scenes, values, sc.params, sc.road, q)
    summ = sim.summarize(st.metrics, seeds)
    if dist is not None:
        ev = scen.summarize_events(st.event)
        summ["per_scene"].update(ev)
        summ["per_scene"]["event"] = [scen.EVENTS[int(k)] for k in np.asarray(values.event)]
        summ["aggregate"]["events_fired"] = int(sum(ev["event_fired"]))
        summ["scenario_dist"] = dist.to_json()
    summ["scenario"] = args.scenario
    summ["seconds"] = secs
    summ["brakes"] = args.brakes
    summ["vehicle_model"] = f"{args.mode} single-track, {cfg.integrator.upper()}, dt={dt:g} s"
    summ["controller"] = None if args.cf is None else args.cf.path
    if record:
        from jaxdrive import render

        r0 = jax.tree.map(lambda a: np.asarray(a[0]), rec)
        if args.gif is not None:
            n = render.save_gif(args.gif, r0, sc.road, sc.params, every=5)
            print(f"wrote {args.gif} ({n} frames)", file=sys.stderr)
        if args.png is not None:
            render.save_png(args.png, r0, r0.t.shape[0] - 1, sc.road, sc.params)
            print(f"wrote {args.png}", file=sys.stderr)
    agg = summ["aggregate"]
    if args.json:
        print(json.dumps(summ))
    else:
        for k, v in agg.items():
            print(f"{k:>22}: {v}")
    return 0
