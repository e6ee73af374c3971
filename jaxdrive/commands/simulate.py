"""`jaxdrive simulate`: run the continuous traffic simulator on a named scenario, batched over scenes."""

from __future__ import annotations

HELP = "continuous traffic simulation (policy -> cells -> maneuver -> path -> control -> dynamics), batched"


def add_arguments(p):
    p.add_argument("--scenario", default=None,
                   help="fig14-overtake | fig14-brake | dense | sparse | dense-curvy (paper traffic), or a scenario "
                        "distribution preset: highway-idm | cut-in | hard-brake | wet | jam | random-traffic "
                        "(default: dense)")
    p.add_argument("--scenario-dist", default=None,
                   help="scenario distribution file (.json / .toml, jaxdrive.scenario_dist): per-scene parameters")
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
    p.add_argument("--json", action="store_true", help="print metrics (per scene and aggregate) as JSON")


def load_q(path):
    """Validated Q table from a policy folder or file (jaxdrive.mdp.load_policy)."""
    from jaxdrive import mdp
    from jaxdrive.sim import check_q

    return check_q(mdp.load_policy(path))


SEED_MAX = 2**31 - 1  # seeds become int32 PRNG keys; seed + scenes - 1 must fit


def validate(args):
    """Every flag and output path checked before any work starts (ParameterError / UsageError)."""
    from jaxdrive import io
    from jaxdrive import scenario_dist as sd
    from jaxdrive.errors import ParameterError, check_int, check_range
    from jaxdrive.kernels.vehicle import BRAKES, MODES
    from jaxdrive.scenarios import NAMES
    from jaxdrive.sim.config import check_dt

    args.dist = None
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
        io.check_output_path("--gif", args.gif, "file", suffixes=(".gif",))
    if args.png is not None:
        io.check_output_path("--png", args.png, "file", suffixes=(".png",))


def _with_slots(dist, n_vehicles):
    from jaxdrive import scenario_dist as sd

    return sd.ScenarioDist(dist.marginals, dist.name, dist.description, dist.road, n_vehicles)


def run(args) -> int:
    import json
    import sys

    validate(args)
    from jaxdrive import scenarios

    dist = args.dist
    sc = scenarios.get(args.scenario if dist is None else dist.road, n_vehicles=args.vehicles)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdrive import sim

    q = load_q(args.policy) if args.policy else sim.overtaking_q(sc.road.n_lanes)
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
