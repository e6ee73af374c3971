"""Traffic scenarios of the continuous simulator: the named catalog (Figure 14 rows, random dense / sparse
traffic), scenario distributions (per-scene parameters from a JSON / TOML spec, presets), their batches as
scenes and sim.events.ScenarioValues, and host-side runs (``jaxdrive simulate``, presets, the traffic demo)."""

from jaxdrive.scenarios import batch, catalog, dist, runs  # noqa: F401
from jaxdrive.scenarios.batch import dist_batch, scenario_values, scene_tvs, seed_batch  # noqa: F401
from jaxdrive.scenarios.catalog import NAMES, Scenario, get  # noqa: F401
from jaxdrive.scenarios.dist import ScenarioDist, load_spec, preset, preset_names  # noqa: F401
from jaxdrive.scenarios.runs import RunSpec, first_scene, preset_run, run_spec, simulate  # noqa: F401
