"""Where the sweep's compile goes: the two chunk programs of ``sweep.py``'s 256-learner spec (training with its
curve snapshots; evaluation: curve points, policies, predicates), each traced, lowered and compiled on its own
for one host-thread slice, wall and process CPU seconds per phase. In ``jaxdrive sweep`` only the training
program's phases are on the critical path: the evaluation traces and compiles on a worker thread while XLA
compiles the training program and the first chunk trains.

    python experiments/bench/sweep_compile.py [--quick] [--json]
"""

from __future__ import annotations

import importlib
import os
import sys
import time

from harness import emit, quick_json_args, result
from sweep import CHUNK, bench_spec

from jaxdrive.workflows import sweep

RUN = importlib.import_module("jaxdrive.workflows.sweep.run")  # the module (the package exports run())


def _phase(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, {"wall": round(time.perf_counter() - t0, 3), "cpu": round(time.process_time() - c0, 3)}


def main(argv=None):
    args = quick_json_args(__doc__, argv)
    say = sys.stderr if args.json else sys.stdout
    steps, envs = (300, 256) if args.quick else (1500, 1024)
    spec = sweep.load_spec(bench_spec(*((4, 4, 2) if args.quick else (8, 8, 4)), steps, envs, CHUNK[args.quick]))
    static, idx = sweep.groups(spec)[0]
    fn = RUN.chunk_program(spec, static)
    n = fn.train.plan(CHUNK[args.quick])[1]  # learners in one host-thread slice
    a = RUN.prepare_chunk(spec, static, sweep.learner_configs(spec, idx[:n]))
    phases, out = {}, []
    for name, jitted, call in (("train", fn.train.jitted, a[:2]),
                               ("evaluate", fn.evaluate.jitted, fn.placeholder_eval_args(a, len(spec.curve_steps)))):
        traced, p_trace = _phase(lambda j=jitted, c=call: j.trace(*c))
        lowered, p_lower = _phase(traced.lower)
        _, p_compile = _phase(lowered.compile)
        phases[name] = {"trace": p_trace, "lower": p_lower, "compile": p_compile,
                        "stablehlo_chars": len(lowered.as_text())}
        total = p_trace["wall"] + p_lower["wall"] + p_compile["wall"]
        out.append(result(name, n, 1.0 / total, compile_s=total, **{k: v for k, v in phases[name].items()}))
        print(f"{name}: " + ", ".join(f"{k} {v['wall']:.2f} s ({v['cpu']:.2f} CPU s)" for k, v in phases[name].items()
                                     if isinstance(v, dict)), file=say)
    return emit("programs", out, args.json, issue=28, bench="sweep_compile", phases=phases,
                critical_path_cpu_seconds=round(sum(v["cpu"] for k, v in phases["train"].items()
                                                    if isinstance(v, dict)), 3),
                load_average=os.getloadavg()[0])


if __name__ == "__main__":
    main()
