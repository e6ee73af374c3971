#!/usr/bin/env bash
# Headline benchmarks on a GPU host, one JSON line each, into ${OUT:-runs/gpu}/<bench>.json (+ .err logs).
# Needs a Python environment with jaxdrive and a CUDA build of jax (pip install -e . "jax[cuda12]"); it refuses
# to run on a CPU backend, so a CPU number is never filed as a GPU one. Absolute GPU figures go in the README
# only from a run of this script (docs/scaling.md).
#
#   bash experiments/bench/gpu.sh            # all, ~10 min on one H100
#   QUICK=1 bash experiments/bench/gpu.sh    # --quick sizes, ~3 min
set -u
PY=${PY:-python}
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
backend=$($PY -c "import jax; print(jax.default_backend())") || exit 1
if [ "$backend" != "gpu" ]; then
    echo "gpu.sh: jax backend is '$backend', not gpu: nothing recorded" >&2
    exit 2
fi
$PY -c "import jax, json; print(json.dumps({'devices': [str(d) for d in jax.devices()], 'jax': jax.__version__}))" \
    > "$OUT/device.json"
flag=${QUICK:+--quick}
status=0
for b in qlearning dynamics simulator tracking safety sweep; do
    echo "== $b" >&2
    if ! timeout "${BENCH_TIMEOUT:-900}" $PY "experiments/bench/$b.py" --json $flag > "$OUT/$b.json" 2> "$OUT/$b.err"; then
        echo "   $b failed or timed out (see $OUT/$b.err)" >&2
        status=1
    fi
    tail -n 1 "$OUT/$b.json" | cut -c1-300 >&2
done
exit $status
