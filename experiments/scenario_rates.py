"""HV collision rates of the adversarial presets (cut-in, hard-brake, jam) under the exact overtaking policy,
with Clopper-Pearson 95% intervals (jaxdrive.workflows.safety.preset_rates). One JSON line per preset."""

import argparse
import json

from jaxdrive.workflows.safety import preset_rates

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenes", type=int, default=1024)
    ap.add_argument("--seconds", type=int, default=45)
    ap.add_argument("--fidelity", default="rolling")
    ap.add_argument("--presets", default="cut-in,hard-brake,jam")
    a = ap.parse_args()
    for name in a.presets.split(","):
        print(json.dumps(preset_rates(name, a.scenes, a.seconds, mode=a.fidelity)), flush=True)
