"""Scenario export of one recorded scene (sim.Record, single scene) for other tools: OpenSCENARIO 1.x (.xosc with
the road as OpenDRIVE .xodr, written with ``scenariogeneration``) and CommonRoad XML (``commonroad-io``). Every
vehicle's recorded trajectory (global X, Y, heading, speed at each 0.1 s block) is carried over; a wreck ends at
its contact pose. OpenSCENARIO: the road's centreline as the reference line with all lanes on its right (lane
offset + half the road width), each vehicle a polyline FollowTrajectoryAction from its first recorded block, the
scene's event vehicle's action started by a SimulationTime trigger at the event's time. Both libraries are in
the optional extra ``export``: commonroad-io 2022.1, its last release without the protobuf 3.20 pin that the
JAX stack's orbax-checkpoint (protobuf >= 6) refuses; the writer also runs on commonroad-io >= 2022.2 installed
by hand (COMMONROAD_HINT)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxdrive import files
from jaxdrive import road as rd
from jaxdrive.errors import UsageError

FORMATS = ("openscenario", "commonroad")
SUFFIXES = {"openscenario": (".xosc",), "commonroad": (".xml",)}


def tracks(rec, params) -> list[dict]:
    """Per vehicle slot ever present: {"slot", "t" (n,), "x", "y", "h", "v", "length", "width", "type"} over the
    blocks it is present (valid or a stopped wreck); a slot reused by a new vehicle starts a new track."""
    rec_w = rec.wreck if getattr(rec, "wreck", None) is not None else np.zeros_like(rec.valid)
    here = np.asarray(rec.valid, bool) | np.asarray(rec_w, bool)
    length, width = np.asarray(params.types.length), np.asarray(params.types.width)
    out = []
    for j in range(here.shape[1]):
        k = np.flatnonzero(here[:, j])
        if not len(k):
            continue
        for run in np.split(k, np.flatnonzero(np.diff(k) > 1) + 1):  # contiguous presence = one vehicle
            ty = int(rec.vtype[run[0], j])
            out.append({"slot": j, "t": np.asarray(rec.t, float)[run], "x": np.asarray(rec.pose[run, j, 0], float),
                        "y": np.asarray(rec.pose[run, j, 1], float), "h": np.asarray(rec.pose[run, j, 2], float),
                        "v": np.asarray(rec.v[run, j], float), "length": float(length[ty]), "width": float(width[ty]),
                        "type": ty})
    return out


def _name(tr, i):
    return "hv" if tr["slot"] == 0 and i == 0 else f"tv{tr['slot']}_{i}"


def _need(module: str, extra: str = "export"):
    try:
        return __import__(module, fromlist=["_"])
    except (ImportError, TypeError) as e:  # TypeError: protobuf modules generated for another protobuf runtime
        hint = "pip install 'jaxdrive[export]'" if extra == "export" else extra
        raise UsageError(f"--format: needs the optional package {module.split('.')[0]!r} ({hint}): {e}") from None


def opendrive(road, name: str = "jaxdrive"):
    """scenariogeneration OpenDRIVE of the road: its (length, curvature) segments as lines and arcs along the
    centreline, all lanes to the right of it (lane 0 = OpenDRIVE lane -1), shifted left by half the road width."""
    xodr = _need("scenariogeneration.xodr")
    seg_len, seg_k = np.asarray(road.seg_len, float), np.asarray(road.seg_kappa, float)
    geoms = [xodr.Line(float(L)) if abs(k) < 1e-12 else xodr.Arc(float(k), length=float(L))
             for L, k in zip(seg_len, seg_k)]
    pv = xodr.PlanView(float(road.seg_x0[0]), float(road.seg_y0[0]), float(road.seg_th0[0]))
    for g in geoms:
        pv.add_geometry(g)
    centre = xodr.Lane()
    centre.add_roadmark(xodr.RoadMark(xodr.RoadMarkType.solid))
    ls = xodr.LaneSection(0, centre)
    for i in range(road.n_lanes):
        ln = xodr.Lane(a=float(road.lane_width))
        ln.add_roadmark(xodr.RoadMark(xodr.RoadMarkType.solid if i == road.n_lanes - 1 else xodr.RoadMarkType.broken))
        ls.add_right_lane(ln)
    lanes = xodr.Lanes()
    lanes.add_lanesection(ls)
    lanes.add_laneoffset(xodr.LaneOffset(0, 0.5 * road.n_lanes * float(road.lane_width)))
    r = xodr.Road(0, pv, lanes)
    odr = xodr.OpenDrive(name)
    odr.add_road(r)
    odr.adjust_roads_and_lanes()
    return odr


def write_openscenario(path, rec, road, params, event=None) -> dict:
    """Write ``path`` (.xosc) and the road beside it (same stem, .xodr); ``event`` = {"name", "t", "slot"} of the
    scene's event (its vehicle's trajectory is the triggering storyboard action). Returns {"xosc", "xodr",
    "vehicles"}."""
    xosc = _need("scenariogeneration.xosc")
    path = Path(path)
    xodr_path = path.with_suffix(".xodr")
    odr = opendrive(road)
    tr = tracks(rec, params)
    ents = xosc.Entities()
    init = xosc.Init()
    sb_story = xosc.Story("recorded")
    act = xosc.Act("trajectories", xosc.ValueTrigger("start", 0, xosc.ConditionEdge.none,
                                                      xosc.SimulationTimeCondition(0, xosc.Rule.greaterThan)))
    seen = {}
    for tk in tr:
        i = seen.get(tk["slot"], 0)
        seen[tk["slot"]] = i + 1
        name = _name(tk, i)
        bb = xosc.BoundingBox(tk["width"], tk["length"], 1.5, 0.0, 0.0, 0.75)
        axle = xosc.Axle(0.5, 0.7, tk["width"], 0.35 * tk["length"], 0.35)
        veh = xosc.Vehicle(name, xosc.VehicleCategory.car, bb, axle, xosc.Axle(0.0, 0.7, tk["width"], 0.0, 0.35),
                           70.0, 5.0, 12.0)
        ents.add_scenario_object(name, veh)
        t0 = float(tk["t"][0])
        init.add_init_action(name, xosc.TeleportAction(xosc.WorldPosition(float(tk["x"][0]), float(tk["y"][0]), 0.0,
                                                                          float(tk["h"][0]))))
        traj = xosc.Trajectory(f"{name}_trajectory", False)
        traj.add_shape(xosc.Polyline([float(t - t0) for t in tk["t"]],
                                     [xosc.WorldPosition(float(x), float(y), 0.0, float(h))
                                      for x, y, h in zip(tk["x"], tk["y"], tk["h"])]))
        fta = xosc.FollowTrajectoryAction(traj, xosc.FollowingMode.position, xosc.ReferenceContext.relative, 1, 0)
        is_ev = event is not None and event.get("slot") == tk["slot"] and abs(t0 - float(event["t"])) < 0.25
        ev = xosc.Event(str(event["name"]) if is_ev else f"{name}_drive", xosc.Priority.overwrite)
        ev.add_action(f"{name}_follow", fta)
        ev.add_trigger(xosc.ValueTrigger(f"{name}_start", 0, xosc.ConditionEdge.none,
                                         xosc.SimulationTimeCondition(max(t0 - float(rec.t[0]), 0.0),
                                                                      xosc.Rule.greaterThan)))
        man = xosc.Maneuver(f"{name}_maneuver")
        man.add_event(ev)
        mg = xosc.ManeuverGroup(f"{name}_group")
        mg.add_actor(name)
        mg.add_maneuver(man)
        act.add_maneuver_group(mg)
    sb_story.add_act(act)
    sb = xosc.StoryBoard(init, xosc.ValueTrigger("stop", 0, xosc.ConditionEdge.none,
                                                 xosc.SimulationTimeCondition(float(rec.t[-1]) + 0.5,
                                                                              xosc.Rule.greaterThan), "stop"))
    sb.add_story(sb_story)
    scn = xosc.Scenario("jaxdrive scene", "jaxdrive", xosc.ParameterDeclarations(), ents, sb,
                        xosc.RoadNetwork(roadfile=os.path.basename(xodr_path)), xosc.Catalog(), osc_minor_version=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_odr, tmp_sc = xodr_path.with_name(xodr_path.name + ".tmp"), path.with_name(path.name + ".tmp")
    odr.write_xml(str(tmp_odr))
    scn.write_xml(str(tmp_sc))
    files.write_bytes(xodr_path, tmp_odr.read_bytes())
    files.write_bytes(path, tmp_sc.read_bytes())
    tmp_odr.unlink()
    tmp_sc.unlink()
    return {"xosc": str(path), "xodr": str(xodr_path), "vehicles": len(tr)}


def read_openscenario(path) -> dict:
    """{entity name: (t (n,), x, y, h)} of the polyline trajectories of an .xosc (scenariogeneration's parser;
    times absolute: the start trigger's time added)."""
    xosc = _need("scenariogeneration.xosc")
    sc = xosc.ParseOpenScenario(str(path))
    out = {}
    for story in sc.storyboard.stories:
        for act in story.acts:
            for mg in act.maneuvergroup:
                name = mg.actors.actors[0].entity
                for man in mg.maneuvers:
                    for ev in man.events:
                        t0 = float(ev.trigger.conditiongroups[0].conditions[0].valuecondition.value)
                        for a in ev.action:
                            traj = a.action.trajectory
                            pl = traj.shapes
                            pos = pl.positions
                            out[name] = (np.asarray(pl.time, float) + t0, np.asarray([p.x for p in pos], float),
                                         np.asarray([p.y for p in pos], float), np.asarray([p.h for p in pos], float))
    return out


COMMONROAD_HINT = ("pip install 'jaxdrive[export]' (commonroad-io 2022.1); a later commonroad-io pins protobuf 3.20, "
                   "which the JAX stack's orbax-checkpoint refuses: pip install --no-deps commonroad-io")


def _commonroad():
    # commonroad-io's generated protobuf modules load on the pure-Python protobuf runtime beside protobuf >= 4
    # (only when protobuf is not imported yet in this process)
    os.environ.setdefault("PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION", "python")
    return _need("commonroad.scenario.scenario", COMMONROAD_HINT)


def commonroad_available() -> bool:
    """True when commonroad-io is installed and its modules load in this process."""
    try:
        _commonroad()
    except UsageError:
        return False
    return True


def write_commonroad(path, rec, road, params, dt: float = 0.1) -> dict:
    """Write a CommonRoad XML scenario (``commonroad-io``): one lanelet per lane (sampled every 2 m along the
    road), every vehicle a dynamic obstacle with its recorded trajectory (time step = one block, ``dt``);
    the HV is obstacle 1, TVs 2...; a track that starts after the scene's start begins at its own time step."""
    cs = _commonroad()
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile  # optional extra
    try:  # commonroad-io >= 2022.2 (XML or protobuf)
        from commonroad.common.util import FileFormat
        fmt = {"file_format": FileFormat.XML}
    except ImportError:  # 2022.1: XML only
        fmt = {}
    try:  # commonroad-io >= 2025
        from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    except ImportError:  # 2022.1 - 2024.x
        from commonroad.geometry.shape import Rectangle as RectObstacleShape
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet, LaneletNetwork, LaneletType
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.trajectory import Trajectory
    try:  # commonroad-io >= 2022.2: typed states
        from commonroad.scenario.state import InitialState, KSState
    except ImportError:  # 2022.1: one State class with any attributes
        from commonroad.scenario.trajectory import State as KSState
        InitialState = KSState

    scn = cs.Scenario(dt=float(dt))
    net = LaneletNetwork()
    s = np.arange(0.0, float(road.length), 2.0)
    W = float(road.lane_width)
    for ln in range(road.n_lanes):
        c = float(np.asarray(rd.lane_center(road, ln)))
        pts = lambda d: np.stack([np.asarray(a, float) for a in rd.frenet_to_global(road, s, np.full_like(s, d))[:2]],
                                 -1)
        net.add_lanelet(Lanelet(pts(c + 0.5 * W), pts(c), pts(c - 0.5 * W), 100 + ln,
                                lanelet_type={LaneletType.HIGHWAY},
                                adjacent_left=100 + ln - 1 if ln > 0 else None, adjacent_left_same_direction=ln > 0,
                                adjacent_right=100 + ln + 1 if ln < road.n_lanes - 1 else None,
                                adjacent_right_same_direction=ln < road.n_lanes - 1))
    scn.add_objects(net)
    t_start = float(rec.t[0])
    for i, tk in enumerate(tracks(rec, params)):
        steps = np.rint((tk["t"] - t_start) / dt).astype(int)
        states = [KSState(time_step=int(k), position=np.array([x, y]), orientation=float(h), velocity=float(v),
                          steering_angle=0.0) for k, x, y, h, v in zip(steps, tk["x"], tk["y"], tk["h"], tk["v"])]
        shape = RectObstacleShape(length=tk["length"], width=tk["width"])
        ini = InitialState(time_step=int(steps[0]), position=states[0].position, orientation=states[0].orientation,
                           velocity=states[0].velocity, acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)
        pred = TrajectoryPrediction(Trajectory(int(steps[1]), states[1:]), shape) if len(states) > 1 else None
        typ = (ObstacleType.CAR, ObstacleType.TRUCK, ObstacleType.MOTORCYCLE)[tk["type"]]
        scn.add_objects(DynamicObstacle(i + 1, typ, shape, ini, pred))
    tmp = Path(str(path) + ".tmp")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    CommonRoadFileWriter(scn, PlanningProblemSet(), "jaxdrive", "jaxdrive", "jaxdrive simulator", set(),
                         **fmt).write_to_file(str(tmp), OverwriteExistingFile.ALWAYS)
    files.write_bytes(path, tmp.read_bytes())
    tmp.unlink()
    return {"xml": str(path), "vehicles": len(scn.dynamic_obstacles)}


def read_commonroad(path) -> dict:
    """{obstacle id: (time steps (n,), x, y, orientation, velocity)} of a CommonRoad XML file (commonroad-io)."""
    _commonroad()
    from commonroad.common.file_reader import CommonRoadFileReader  # optional extra

    scn, _ = CommonRoadFileReader(str(path)).open()
    out = {}
    for ob in scn.dynamic_obstacles:
        st = [ob.initial_state] + (list(ob.prediction.trajectory.state_list) if ob.prediction is not None else [])
        out[ob.obstacle_id] = tuple(np.asarray(a, float) for a in (
            [x.time_step for x in st], [x.position[0] for x in st], [x.position[1] for x in st],
            [x.orientation for x in st], [x.velocity for x in st]))
    return out
