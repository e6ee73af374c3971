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
    p.add_argument("--dt", type=float, default=None, help="physics step [s] (default 0.01 rolling, 0.001 full)")
    p.add_argument("--gif", default=None, help="write an animated GIF of scene 0 to this file")
    p.add_argument("--png", default=None, help="write the last frame of scene 0 to this PNG")
    p.add_argument("--json", action="store_true", help="print metrics (per scene and aggregate) as JSON")


def load_q(path):
    """Validated Q table from a policy folder or file (jaxdrive.mdp.load_policy)."""
    from jaxdrive import mdp
    from jaxdrive.sim import check_q

    return check_q(mdp.load_policy(path))


def run(args) -> int:
    import json
    import sys

    from jaxdrive.errors import ParameterError, check_range

    if args.scenes < 1 or args.scenes > 100000:
        raise ParameterError("scenes", "in [1, 100000]", args.scenes)
    if args.seconds is not None:
        check_range("seconds", args.seconds, 1.0, 3600.0)
    if args.vehicles < 2 or args.vehicles > 64:
        raise ParameterError("vehicles", "in [2, 64]", args.vehicles)
    from jaxdrive import scenarios

    sc = scenarios.get(args.scenario, n_vehicles=args.vehicles)  # validates the name first
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdrive import sim

    q = load_q(args.policy) if args.policy else sim.overtaking_q(sc.road.n_lanes)
    dt = args.dt if args.dt is not None else (0.01 if args.mode == "rolling" else 0.001)
    record = bool(args.gif or args.png)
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
    summ["vehicle_model"] = f"{args.mode} single-track, RK4, dt={dt:g} s"
    if record:
        from jaxdrive import render

        r0 = jax.tree.map(lambda a: np.asarray(a[0]), rec)
        if args.gif:
            n = render.save_gif(args.gif, r0, sc.road, sc.params, every=5)
            print(f"wrote {args.gif} ({n} frames)", file=sys.stderr)
        if args.png:
            render.save_png(args.png, r0, r0.t.shape[0] - 1, sc.road, sc.params)
            print(f"wrote {args.png}", file=sys.stderr)
    agg = summ["aggregate"]
    if args.json:
        print(json.dumps(summ))
    else:
        for k, v in agg.items():
            print(f"{k:>22}: {v}")
    return 0
