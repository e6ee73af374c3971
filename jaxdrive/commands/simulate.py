"""`jaxdrive simulate`: run the continuous traffic simulator on a named scenario, batched over scenes."""

from __future__ import annotations

HELP = "continuous traffic simulation (policy -> cells -> maneuver -> path -> control -> dynamics), batched"


def add_arguments(p):
    p.add_argument("--scenario", default="dense",
                   help="fig14-overtake | fig14-brake | dense | sparse | dense-curvy (default: dense)")
    p.add_argument("--policy", default=None,
                   help="train --out folder (or .npy/.npz file) with a Q table (3, 320, 5); default: exact overtaking "
                        "policy by value iteration")
    p.add_argument("--seconds", type=float, default=None, help="simulated time per scene [s] (scenario default)")
    p.add_argument("--seed", type=int, default=0, help="base seed; scene i uses seed + i")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes simulated in one batch")
    p.add_argument("--vehicles", type=int, default=16, help="vehicle slots per scene (HV + TVs)")
    p.add_argument("--mode", default="rolling", choices=["rolling", "full"], help="vehicle model mode")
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
    from jaxdrive.errors import ParameterError, check_int, check_range
    from jaxdrive.scenarios import NAMES
    from jaxdrive.sim.config import check_dt

    if args.scenario not in NAMES:
        raise ParameterError("scenario", f"one of {', '.join(NAMES)}", args.scenario)
    args.scenes = check_int("scenes", args.scenes, 1, 100000)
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


def run(args) -> int:
    import json
    import sys

    validate(args)
    from jaxdrive import scenarios

    sc = scenarios.get(args.scenario, n_vehicles=args.vehicles)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdrive import sim

    q = load_q(args.policy) if args.policy else sim.overtaking_q(sc.road.n_lanes)
    dt = args.dt if args.dt is not None else sim.default_dt(args.mode)
    record = args.gif is not None or args.png is not None
    cfg = sim.SimConfig(n_vehicles=args.vehicles, dt=dt, mode=args.mode, record=record)
    secs = int(round(args.seconds or sc.seconds))
    seeds = np.arange(args.scenes) + args.seed
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    scenes = jax.jit(jax.vmap(sc.make_scene))(keys)
    f = sim.compiled(cfg, secs, True)
    print(f"simulating {args.scenes} scene(s) x {secs} s of {args.scenario!r} ({args.mode}, dt={dt:g} s)...",
          file=sys.stderr)
    st, rec = f(keys, scenes, sc.params, sc.road, q)
    summ = sim.summarize(st.metrics, seeds)
    summ["scenario"] = args.scenario
    summ["seconds"] = secs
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
