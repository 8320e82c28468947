"""Closed-loop flight: the safety pilot, emergency maneuvers, determinism, the experiment script.

Every flight here uses the smoke preset's loop (64x48 frames, a light renderer) so that the
jitted renderer, VO step and planner compile once for the whole module.
"""

import importlib.util
import json
import pathlib

import numpy as np
import pytest

from introspect_jax import sim
from introspect_jax.runs import fly as E
from introspect_jax.sim import intervals, records
from introspect_jax.world.forest import Forest

ROOT = pathlib.Path(__file__).resolve().parents[1]
CFG = E.preset("smoke").loop


def _forest(trees=(), radius=0.2) -> Forest:
    """A forest of vertical trunks at ``trees`` [(x, y)], crowns high above, no bushes."""
    n = len(trees)
    f32 = lambda a, shape: np.asarray(a, np.float32).reshape(shape)
    base = [(x, y, 0.0) for x, y in trees]
    return Forest(
        trunk_base=f32(base, (n, 3)),
        trunk_axis=f32([(0.0, 0.0, 1.0)] * n, (n, 3)),
        trunk_radius=f32([radius] * n, (n,)),
        trunk_height=f32([9.0] * n, (n,)),
        crown_center=f32([(x, y, 8.0) for x, y in trees], (n, 3)),
        crown_axes=f32([(2.0, 2.0, 2.0)] * n, (n, 3)),
        bush_center=np.zeros((0, 3), np.float32),
        bush_axes=np.zeros((0, 3), np.float32),
        tree_tint=np.ones((n, 3), np.float32),
        bush_tint=np.zeros((0, 3), np.float32),
        sun_dir=np.array([0.3, 0.2, 0.93], np.float32),
    )


def _world(trees=()) -> sim.World:
    from introspect_jax.world.forest import ForestConfig

    start = np.array([0.0, 0.0, CFG.altitude_m])
    return sim.World(_forest(trees), ForestConfig.preset("summer"), start, 0.0, 0.0, "test", 0)


class Blind:
    """A perception that sees nothing: the planner flies straight at whatever is ahead."""

    name = "blind"

    def start(self, frame, stereo_fn):
        return np.zeros_like(frame.depth), {"converged": True}

    update = start


# ----------------------------------------------------------------------------- the pilot


def test_clearance_and_time_to_contact_against_a_trunk():
    obs = sim.Obstacles(_forest([(3.0, 0.0)], radius=0.2))
    p = np.array([0.0, 0.0, 1.8])
    # Exact geometry on float32 scene values (0.2 is 3e-9 off): ~1e-8.
    np.testing.assert_allclose(obs.clearances(p[None])[0, [0, 3]], [2.8, 1.8], atol=1e-6)
    v = np.array([1.5, 0.0, 0.0])
    # Contact when the 0.35 m sphere meets the trunk surface: at x = 3 - 0.2 - 0.35 = 2.45.
    assert obs.time_to_contact(p, v, radius=0.35, horizon_s=0.5) is None
    t, kind = obs.time_to_contact(p, v, radius=0.35, horizon_s=2.0, step_m=0.01)
    # Discretisation, not rounding: contact is found to one step (0.01 m / 1.5 m/s = 6.7 ms).
    assert kind == "trunk" and abs(t - 2.45 / 1.5) < 0.01
    assert obs.time_to_contact(p, -v, radius=0.35, horizon_s=5.0) is None  # flying away
    assert obs.time_to_contact(p, np.zeros(3), radius=0.35, horizon_s=0.5) is None  # hovering
    t, kind = obs.time_to_contact(p, np.array([0, 0, -4.0]), radius=0.35, horizon_s=0.5)
    assert kind == "ground" and abs(t - (1.8 - 0.35) / 4.0) < 0.03
    # The crown (a sphere of radius 2 at 8 m): its clearance is exact.
    np.testing.assert_allclose(obs.clearances(np.array([[3.0, 0.0, 4.0]]))[0, 1], 2.0, atol=1e-6)


def test_safe_reset_flies_back_and_turns_to_free_space():
    # A trunk dead ahead and one ahead-left: free space lies to the right (negative yaw).
    obs = sim.Obstacles(_forest([(3.0, 0.0), (4.0, 1.2)], radius=0.25))
    path = np.stack([np.linspace(0.0, 2.3, 24), np.zeros(24), np.full(24, 1.8)], -1)
    pos, yaw = sim.safe_reset(
        obs, path, goal_yaw=0.0, back_m=1.0, clearance_m=1.0, radius=0.6,
        lookahead_m=5.0, max_turn_deg=90.0, step_deg=15.0,
    )  # fmt: skip
    assert pos[0] <= 2.3 - 1.0 + 1e-9 and obs.clearance(pos[None])[0] >= 1.0
    assert yaw < 0.0
    assert obs.free_distance(pos, yaw, radius=0.6, lookahead_m=5.0) == 5.0
    assert obs.free_distance(pos, 0.0, radius=0.6, lookahead_m=5.0) < 5.0


def test_intervention_is_counted_when_the_vehicle_is_driven_at_a_tree():
    n = 90
    rec = sim.fly_closed_loop(_world([(5.0, 0.0)]), CFG, "exact", perception=Blind(), num_frames=n)
    assert rec.frames == n  # the flight went on after the intervention
    assert len(rec.interventions) >= 1
    first = rec.interventions[0]
    assert first["kind"] == "trunk" and first["mode"] == "deliberative"
    assert 0.0 <= first["ttc_s"] <= CFG.ttc_s
    # Taken over before contact: the vehicle never came within its radius of the trunk.
    radius = CFG.planner.collision.vehicle_radius
    assert rec.clearance.min() >= radius
    # Put back behind, clear of the tree, hovering; it flies on from there.
    k = first["frame"] + 1
    np.testing.assert_allclose(rec.position[k], first["reset_to"], atol=1e-3)  # hovering there
    assert first["reset_to"][0] < first["position"][0] - CFG.reset_back_m + 1e-6
    assert rec.clearance[k] >= CFG.reset_clearance_m
    assert np.linalg.norm(rec.position[-1] - rec.position[k]) > 0.1
    s = rec.summary()
    assert s["interventions"] == len(rec.interventions) and s["distance_m"] > 2.0
    # Without the tree the same blind flight needs no pilot.
    free = sim.fly_closed_loop(_world(), CFG, "exact", perception=Blind(), num_frames=n)
    assert free.interventions == [] and free.distance_m > 4.0


def test_repeated_interventions_are_reset_further_back():
    # The reset keeps the goal heading, so the blind vehicle flies at the same trunk again.
    cfg = CFG.replace(reset_max_turn_deg=0.0)
    world, n = _world([(8.0, 0.0)]), 200
    rec = sim.fly_closed_loop(world, cfg, "exact", perception=Blind(), num_frames=n)
    ints = rec.interventions
    assert len(ints) >= 3 and [i["repeat"] for i in ints[:3]] == [0, 1, 2]
    for i in ints[:3]:  # flown back along the trail (straight here): (k + 1) * reset_back_m
        back = i["position"][0] - i["reset_to"][0]
        assert back >= cfg.reset_back_m * (i["repeat"] + 1) - 0.05
    assert ints[1]["reset_to"][0] < ints[0]["reset_to"][0] - 1.0
    # Without escalation the pilot hands back the same state, and the failure replays.
    flat = sim.fly_closed_loop(world, cfg.replace(reset_repeat_m=0.0), "exact",
                               perception=Blind(), num_frames=n)  # fmt: skip
    assert len(flat.interventions) > len(ints)
    assert all(i["repeat"] == 0 for i in flat.interventions)
    for i in flat.interventions[1:3]:  # (the trail's samples differ by centimetres)
        np.testing.assert_allclose(i["reset_to"], flat.interventions[0]["reset_to"], atol=0.2)


def test_maneuver_choice_is_the_planners_rule_and_keeps_to_the_allowed_ones():
    """The "map" choice without braking is the paper's plain rule on the current map."""
    import jax.numpy as jnp

    from introspect_jax import planning as P
    from introspect_jax.sim import step as S

    K = jnp.asarray(sim.FlightCamera(_forest(), _world().forest_cfg, (64, 48)).K, jnp.float32)
    depth = np.zeros((48, 64), np.float32)
    depth[:, :24] = 1.2  # obstacles on the left
    mav = P.initial_state([0.0, 0.0, 1.8], 0.0, 1.5)
    pts, valid = P.depth_to_obstacles(depth, K)
    ref = int(P.choose_emergency(pts, valid, 1.8))
    cfg = CFG.replace(maneuver_choice="map", brake=False)
    spec = sim.flight.step_spec(cfg, 0.0)
    state = S.initial_state(mav, spec)
    idx, path = S.start_maneuver(state, depth, K, spec)
    assert int(idx) == ref
    # float32 paths: the start within ~1 ulp of 1.8 m; the end after <= 60 float32 steps,
    # each rounding by <= ulp(3.3) / 2 = 1.2e-7: <= 7e-6.
    assert np.allclose(np.asarray(path)[0], [0.0, 0.0, 1.8], atol=1e-5)
    vertical = S.maneuver_mask(("up", "down"))
    idx, path = S.start_maneuver(state, depth, K, spec, jnp.asarray(vertical))
    assert P.EMERGENCY_NAMES[int(idx)] == "up"  # down would end below 0.8 m
    np.testing.assert_allclose(np.asarray(path)[-1], [0.0, 0.0, 3.3], atol=1e-5)
    with pytest.raises(ValueError, match="maneuvers"):
        sim.ClosedLoopConfig(maneuvers=("sideways",))
    with pytest.raises(ValueError, match="choose from"):
        S.maneuver_mask(("sideways",))
    with pytest.raises(ValueError, match="maneuver_choice"):
        sim.ClosedLoopConfig(maneuver_choice="random")
    with pytest.raises(ValueError, match='use maneuver_choice="map"'):
        sim.ClosedLoopConfig(memory=P.MemoryConfig(enabled=False))
    with pytest.raises(ValueError, match="MemoryConfig.unknown"):
        P.MemoryConfig(unknown="maybe")


# ----------------------------------------------------------------------------- emergency


def test_emergency_maneuver_starts_above_the_threshold_and_lasts_3_s():
    fps = CFG.fps
    em = int(round(CFG.planner.control.emergency_duration * fps))  # 60 frames
    assert em == 60
    scores = {5: 0.5, 10: 0.9}  # 0.5 is not above the threshold 0.5

    def score_fn(frame):
        return scores.get(frame.index, 0.1)

    cfg = CFG.replace(threshold=0.5, maneuvers=("up",))  # the choice: tests/test_flight_step.py
    n = 10 + em + 15
    rec = sim.fly_closed_loop(
        _world(), cfg, "vo+introspection", perception=sim.ExactDepth(), score_fn=score_fn,
        num_frames=n,
    )  # fmt: skip
    mode = rec.mode
    assert (mode[:10] == sim.DELIBERATIVE).all()
    assert (mode[10 : 10 + em] == sim.EMERGENCY).all()
    assert (mode[10 + em :] == sim.DELIBERATIVE).all()
    assert [(a["frame"], a["acted"]) for a in rec.alerts] == [(10, True)]
    assert rec.alerts[0]["maneuver"] == "up"
    # A pure translation: the yaw is held, the vehicle brakes and moves in the image plane.
    np.testing.assert_allclose(rec.yaw[10 : 10 + em + 1], rec.yaw[10], atol=1e-6)  # rounding
    v = np.diff(rec.position, axis=0) * fps
    # Braking first: the speed falls by max_accel / fps = 0.15 m/s a frame to rest (float32
    # positions of ~1-10 m differenced at 20 fps: ~1e-5 m/s of rounding).
    speed = np.linalg.norm(v[10:], axis=-1)
    a_dt = CFG.planner.control.max_accel / fps
    k = int(np.floor(speed[0] / a_dt)) + 1  # frames still moving after the first brake step
    assert 2 <= k <= 11  # from cruise (1.5 m/s): 10
    np.testing.assert_allclose(np.diff(speed[:k]), -a_dt, atol=1e-3)
    assert speed[k] < 1e-3
    late = v[10 + 2 * em // 3 : 10 + em - 1]  # after braking and the return to the line
    fwd = np.array([np.cos(rec.yaw[10]), np.sin(rec.yaw[10]), 0.0])
    assert np.abs(late @ fwd).max() < 0.1
    assert abs(np.median(np.linalg.norm(late, axis=-1)) - 0.5) < 0.1  # controller, not rounding
    assert late[:, 2].mean() > 0.4  # "up"
    assert rec.summary()["emergency_fraction"] == pytest.approx(em / n)
    # After a maneuver, alerts wait rearm_frames (the flow stack's length) before acting again.
    scores.update({72: 0.9, 75: 0.9})
    rearm = sim.fly_closed_loop(
        _world(), cfg.replace(rearm_frames=5), "vo+introspection", perception=sim.ExactDepth(),
        score_fn=score_fn, num_frames=n,
    )  # fmt: skip
    got = [(a["frame"], a["acted"], a["during"]) for a in rearm.alerts]
    assert got == [(10, True, "deliberative"), (72, False, "rearm"), (75, True, "deliberative")]
    assert (rearm.mode[70:75] == sim.DELIBERATIVE).all() and rearm.mode[75] == sim.EMERGENCY
    del scores[72], scores[75]
    # The same scores in the passive "vo" condition: alerts are logged, nothing acts on them.
    passive = sim.fly_closed_loop(
        _world(), cfg, "vo", perception=sim.ExactDepth(), score_fn=score_fn, num_frames=30
    )
    assert (passive.mode == sim.DELIBERATIVE).all()
    assert [(a["frame"], a["acted"]) for a in passive.alerts] == [(10, False)]


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="condition 'lidar'"):
        sim.fly_closed_loop(_world(), CFG, "lidar")
    with pytest.raises(ValueError, match="needs an introspector or score_fn"):
        sim.fly_closed_loop(_world(), CFG, "vo+introspection")
    with pytest.raises(ValueError, match="image_size"):
        sim.fly_closed_loop(_world(), CFG.replace(image_size=(16, 8)), "exact")
    with pytest.raises(ValueError, match="FlyConfig.densities"):
        E.FlyConfig(densities=("jungle",))
    with pytest.raises(FileNotFoundError, match="train_introspection.py"):
        E.introspector_id("/nonexistent/run")


def test_flight_camera_stereo_depth_has_no_blind_band():
    """The flight camera matches the widened pair as the dataset does (tests/test_stereo_band.py):
    at 160x120 the left D = 32 columns have stereo depth as often as the rest, over surface
    pixels whose disparity SGBM can find (0.5 px to D - 1 px)."""
    from introspect_jax.data.stereo import StereoConfig, num_disparities, sgbm_depth
    from introspect_jax.world.simulate import plan_sequence

    w, h = 160, 120
    d_px = num_disparities(StereoConfig(), w)
    assert d_px == 32
    plan = plan_sequence(seed=0, num_frames=40, image_size=(w, h), forest="summer")
    cam = sim.FlightCamera(
        plan.forest, plan.forest_cfg, (w, h), render=plan.render_cfg, effects=plan.effects
    )
    fl, fxb = plan.flight, cam.K[0, 0] * plan.render_cfg.baseline_m
    counts = np.zeros((2, 2))  # (band, rest) x (surface, valid)
    for i in (0, 13, 26, 39):
        frame = cam.capture(i, fl.T_w_c[i], fl.omega_c[i], fl.vel_c[i])
        sd, d = cam.stereo_depth(frame), frame.depth
        assert sd.shape == (h, w) and sd.dtype == np.float32
        surface = (d > 0) & (d * (d_px - 1) >= fxb) & (d * 0.5 <= fxb)
        for j, cols in enumerate((np.arange(w) < d_px, np.arange(w) >= d_px)):
            counts[j] += [(surface & cols).sum(), (surface & cols & (sd > 0)).sum()]
    band, rest = counts[:, 1] / counts[:, 0]
    assert band >= 0.8 * rest, (band, rest)
    # The unwidened pair is blind there.
    old = sgbm_depth(frame.rgb, cam.right_view(frame), float(cam.K[0, 0]), fxb / cam.K[0, 0])
    assert not np.any(old[:, :d_px] > 0)


# ----------------------------------------------------------------------------- statistics


def test_poisson_interval_matches_the_chi_square_form():
    from scipy.stats import chi2

    for k in (0, 1, 3, 10, 40):
        lo, hi = intervals.poisson_interval(k, 0.95)
        ref_lo = 0.0 if k == 0 else chi2.ppf(0.025, 2 * k) / 2
        # float64: 200 bisection steps on a float64 CDF (~1e-15 relative), against scipy.
        np.testing.assert_allclose([lo, hi], [ref_lo, chi2.ppf(0.975, 2 * k + 2) / 2], rtol=1e-6)
    d = intervals.distance_per_intervention(100.0, 4)
    assert d["estimate"] == 25.0 and d["lo"] < 25.0 < d["hi"]
    z = intervals.distance_per_intervention(100.0, 0)
    assert z["estimate"] is None and z["hi"] is None
    np.testing.assert_allclose(z["lo"], 100.0 / 3.6889, rtol=1e-4)  # 3.6889: -ln 0.025, rounded
    lo, hi = intervals.bootstrap_interval([10.0, 30.0, 20.0], [1, 1, 0], resamples=500)
    assert lo is not None and lo <= 30.0 and (hi is None or hi >= 20.0)


def test_failure_sites_are_single_linkage_clusters():
    from scipy.cluster.hierarchy import fcluster, linkage

    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 60, (5, 3)) * [1, 1, 0]
    sizes = (1, 4, 2, 6, 3)
    pts = np.concatenate(
        [c + rng.normal(0, 0.6, (k, 3)) for c, k in zip(centres, sizes, strict=True)]
    )
    for r in (0.5, 3.0, 10.0):
        ref = len(set(fcluster(linkage(pts, "single"), r, criterion="distance")))
        assert intervals.failure_sites(pts, r) == ref
    assert intervals.failure_sites(np.zeros((0, 3)), 3.0) == 0


def test_paired_ratio_keeps_the_pairs():
    # A flies twice B's distance per intervention on every seed: the ratio is 2 in every
    # resample (exact in float64: sums of integers and halves).
    db, nb = [40.0, 60.0, 50.0, 30.0], [2, 3, 1, 2]
    r = intervals.paired_ratio([2 * d for d in db], nb, db, nb, resamples=300)
    assert (r["estimate"], r["lo"], r["hi"], r["pairs"]) == (2.0, 2.0, 2.0, 4)
    assert r["interventions"] == [8, 8] and r["distance_m"] == [360.0, 180.0]
    # No intervention in A: infinite; neither failed: undefined (None), the resamples count 1.
    inf = intervals.paired_ratio([50.0, 50.0], [0, 0], [50.0, 50.0], [1, 0], resamples=300)
    assert inf["estimate"] is None and inf["hi"] is None and inf["lo"] >= 1.0
    with pytest.raises(ValueError, match="one entry per pair"):
        intervals.paired_ratio([1.0], [1], [1.0, 2.0], [1, 1])
    # The table: an undefined ratio (0 vs 0) prints no estimate and no interval.
    none = intervals.paired_ratio([50.0], [0], [40.0], [0], resamples=10)
    pairs = [{"density": "low_density", "a": "exact", "b": "vo", "ratio": none},
             {"density": "low_density", "a": "vo+introspection", "b": "vo", "ratio": inf}]  # fmt: skip
    rows = E.table({"conditions": [], "paired": pairs}).splitlines()[-2:]
    assert rows[0] == "| low_density | exact / vo | 1 | - | - | - |"
    assert rows[1].startswith("| low_density | vo+introspection / vo | 2 | inf | [")


def test_summaries_flown_a_density_at_a_time_merge_into_one_table_and_figure(tmp_path):
    spec = importlib.util.spec_from_file_location("fly", ROOT / "experiments" / "fly.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def cell(density, condition, n):
        dpi = {"estimate": 100.0 / n if n else None, "lo": 10.0, "hi": None if not n else 900.0}
        return {"density": density, "condition": condition, "flights": 2, "distance_m": 100.0,
                "interventions": n, "distance_per_intervention_m": dpi,
                "bootstrap_interval_m": [5.0, None], "failure_sites": n, "alerts_per_100m": None,
                "emergency_time_fraction": 0.0, "interventions_alerted_before": None,
                "score_auroc_before_intervention": None}  # fmt: skip

    def summary(density, threshold=0.66):
        pair = {"density": density, "a": "exact", "b": "vo", "ratio": {
            "estimate": None, "lo": 1.2, "hi": None, "pairs": 2, "interventions": [0, 3],
            "exact": [0.9, None]}}  # fmt: skip
        return {"interval": "95 %", "threshold": threshold, "introspection_run": "r",
                "conditions": [cell(density, "vo", 3), cell(density, "exact", 0)],
                "paired": [pair]}  # fmt: skip

    paths = []
    for name, s in (("dense", summary("high_density")), ("low", summary("low_density"))):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(s))
    out = tmp_path / "both"
    merged = mod.main(["--merge", *map(str, paths), "--workdir", str(out), "--no-progress"])
    assert [(r["density"], r["condition"]) for r in merged["conditions"]] == [
        ("high_density", "vo"), ("high_density", "exact"),
        ("low_density", "vo"), ("low_density", "exact")]  # fmt: skip
    assert [p["density"] for p in merged["paired"]] == ["high_density", "low_density"]
    assert json.loads((out / "flights.json").read_text()) == merged
    assert (out / "distance_per_intervention.png").stat().st_size > 1000
    table = E.table(merged)
    assert "| low_density | exact / vo | 2 | inf | [1.20, inf] | [0.90, inf] |" in table
    assert merged["introspection_run"] == "r" and merged["introspector"] is None
    # A moved run folder is kept as a list; another introspector identity is refused.
    moved = summary("low_density") | {"introspection_run": "record/r", "introspector": "ab"}
    m2 = E.merge_summaries([summary("high_density") | {"introspector": "ab"}, moved])
    assert m2["introspection_run"] == ["r", "record/r"] and m2["introspector"] == "ab"
    with pytest.raises(ValueError, match="introspector cd"):
        E.merge_summaries([moved, summary("high_density") | {"introspector": "cd"}])
    # The same cell twice, or two protocols, are refused with the file named.
    with pytest.raises(ValueError, match="repeats the cell .'high_density', 'vo'."):
        E.merge_run([paths[0], paths[0]], out)
    (tmp_path / "other.json").write_text(json.dumps(summary("low_density", threshold=0.5)))
    with pytest.raises(ValueError, match="threshold=0.5"):
        E.merge_run([paths[0], tmp_path / "other.json"], out)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        E.merge_run([paths[0], tmp_path / "bad.json"], out)
    (tmp_path / "run" / "flights").mkdir(parents=True)  # a run's own folder is not overwritten
    with pytest.raises(ValueError, match="run folder"):
        E.merge_run(paths, tmp_path / "run")
    with pytest.raises(SystemExit):  # --workdir is required: the default is a run's folder
        mod.main(["--merge", *map(str, paths)])
    with pytest.raises(SystemExit):  # the script: a clear parser error, not a traceback
        mod.main(["--merge", str(paths[0]), str(tmp_path / "missing.json"), "--workdir",
                  str(out)])  # fmt: skip


@pytest.mark.parametrize("na, nb", [(0, 10), (3, 7), (5, 5), (9, 1), (4, 0), (1, 1)])
def test_rate_ratio_interval_is_clopper_pearson_mapped_to_the_ratio(na, nb):
    from scipy.stats import binomtest

    da, db = 395.5, 1068.1
    lo, hi = intervals.rate_ratio_interval(da, na, db, nb, 0.95)
    ci = binomtest(na, na + nb).proportion_ci(0.95, method="exact")
    ratio = lambda p: (1 - p) * da / (p * db)  # noqa: E731  (A's m / intervention over B's)
    # Bisection to 2^-100 on p; scipy's roots to ~1e-12 relative: 1e-8 on the ratio.
    if ci.high < 1:
        assert lo == pytest.approx(ratio(ci.high), rel=1e-8)
    else:
        assert lo == 0.0
    if ci.low > 0:
        assert hi == pytest.approx(ratio(ci.low), rel=1e-8)
    else:
        assert hi is None
    assert intervals.rate_ratio_interval(da, 0, db, 0) == (None, None)
    r = intervals.paired_ratio([da], [na], [db], [nb], resamples=10)
    assert r["exact"] == [lo, hi]


# ----------------------------------------------------------------------------- the script


@pytest.mark.slow
def test_fly_script_runs_end_to_end_resumes_and_is_deterministic(tmp_path):
    spec = importlib.util.spec_from_file_location("fly", ROOT / "experiments" / "fly.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    args = ["--config", "smoke", "--workdir", str(tmp_path), "--no-progress"]
    summary = mod.main(args)
    rows = summary["conditions"]
    assert len(rows) == 3 and summary["flown_this_run"] == 3
    assert {r["condition"] for r in rows} == set(sim.CONDITIONS)
    for r in rows:
        # A maneuver brakes to rest and translates at 0.5 m/s: less distance in 1.5 s.
        least = 0.1 if r["condition"] == "vo+introspection" else 0.5
        assert r["frames"] == CFG.num_frames and r["distance_m"] > least
        assert r["distance_per_intervention_m"]["lo"] > 0
    intro = [r for r in rows if r["condition"] == "vo+introspection"]
    assert sum(r["emergency_maneuvers"] for r in intro) >= 1
    for name in ("flights.json", "config.json", "distance_per_intervention.png", "flight_map.png"):
        assert (tmp_path / name).is_file(), name
    assert (tmp_path / "alert_strips.png").is_file()
    flight = json.loads(
        (tmp_path / "flights" / "vo_introspection_high_density_s0.json").read_text()
    )
    assert len(flight["log"]["position"]) == CFG.num_frames
    assert records.load_strips(tmp_path / "flights" / "vo_introspection_high_density_s0.json",
                         "alert", 0)["frames"].dtype == np.uint8  # fmt: skip
    # Deterministic for a seed: the same flight flown again here (the same compiled programs)
    # gives the file's log and totals exactly (positions to the millimetre, as the file
    # keeps them); another seed is another forest and noise, another flight.
    intro = E._introspector(E.UNTRAINED, "vo")
    world = sim.make_world("high_density", 0, CFG)
    again = sim.fly_closed_loop(world, CFG, "vo+introspection", introspector=intro)
    assert again.log() == flight["log"]
    timing = ("wall_s", "ms_per_frame", "stage_ms_per_frame")
    untimed = lambda d: {k: v for k, v in d.items() if k not in timing}  # noqa: E731
    assert untimed(again.summary()) == untimed(flight["summary"])
    assert np.isfinite(again.score).all() and again.converged.any()
    other = sim.make_world("high_density", 1, CFG)
    c = sim.fly_closed_loop(other, CFG, "vo+introspection", introspector=intro, num_frames=4)
    assert not np.array_equal(again.score[:4], c.score)
    w2 = sim.make_world("high_density", 0, CFG)
    np.testing.assert_array_equal(w2.forest.trunk_base, world.forest.trunk_base)
    # Run again: every flight is found finished.
    again = mod.main(args)
    assert again["flown_this_run"] == 0 and again["conditions"] == rows
    assert any(p["a"] == "vo+introspection" and p["b"] == "vo" for p in summary["paired"])
    assert all("failure_sites" in r for r in rows)
    # A new arm against this run's flights: only it is flown; the baseline's VO and exact
    # flights are summarised and paired beside it; a baseline with another loop is refused.
    new = tmp_path / "new"
    arm = ["--config", "smoke", "--workdir", str(new), "--no-progress", "--set",
           'conditions=["vo+introspection"]', "--set", f"baseline_run={tmp_path}"]  # fmt: skip
    s2 = mod.main(arm + ["--set", "loop.threshold=0.4"])
    assert s2["flown_this_run"] == 1 and s2["threshold"] == 0.4
    base = {r["condition"]: r for r in rows}
    got = {r["condition"]: r for r in s2["conditions"]}
    assert got["vo"] == base["vo"] and got["exact"] == base["exact"]
    assert any(p["a"] == "vo+introspection" and p["b"] == "vo" for p in s2["paired"])
    with pytest.raises(ValueError, match="baseline_run.*ttc_s"):
        mod.main(arm + ["--set", "loop.ttc_s=0.4"])
    # Changing the loop re-flies what it changes (here after the baseline reads above: the
    # exact flight is then of another loop).
    stale = mod.main(
        args + ["--set", "loop.ttc_s=0.4", "--set", 'conditions=["exact"]']
    )  # fmt: skip
    assert stale["flown_this_run"] == 1


@pytest.mark.slow
def test_onpolicy_rounds_grow_the_training_set_by_the_flown_frames(tmp_path, monkeypatch):
    """The rounds' driver: round 0 flies the plain VO, round 1 flies round 0's model acting at
    its validation threshold; each round trains on the planned sequences and every flown
    segment so far. The training itself (the introspection run, tested on its own) is replaced
    by one that saves an untrained network."""
    import types

    from introspect_jax.introspection.online import save_introspector
    from introspect_jax.runs import onpolicy as O

    planned = [types.SimpleNamespace(name=f"planned_{k}") for k in range(3)]
    calls = []

    def train(cfg, workdir, *, train_sequences, val_sequences, test_sequences, **kw):
        calls.append([q.name for q in train_sequences])
        workdir.mkdir(parents=True, exist_ok=True)
        intro = E.untrained_introspector()
        save_introspector(workdir, intro.params["net"], intro.params["regressors"], intro.config)
        gain = {"value": 0.1, "low": 0.0, "high": 0.2}
        return {
            "systems": {"vo": {"task": {"scores": {"introspection": {"full": gain}}}}},
            "train_frames": len(train_sequences),
            "sequences": {"train": len(train_sequences)},
        }

    monkeypatch.setattr(O.introspection, "run", train)
    cfg = O.preset("smoke").replace(alert_rate=0.25)
    out = O.run(cfg, tmp_path, train_sequences=planned[:1], val_sequences=planned[1:2],
                test_sequences=planned[2:], progress=False)  # fmt: skip
    assert [r["round"] for r in out["rounds"]] == [0, 1]
    vf = tmp_path / "validation_frames"
    vinfo = json.loads((vf / "collect.json").read_text())
    assert (
        vinfo["config"]["base_seed"] == E.VALIDATION_SEED and vinfo["config"]["condition"] == "vo"
    )
    intro = E.untrained_introspector()
    scores = np.concatenate([intro.score_sequence(records_seq(vf / e["name"]))
                             for e in vinfo["sequences"]])  # fmt: skip
    threshold = np.quantile(scores, 0.75)
    flown = []
    for r, names in zip(out["rounds"], calls, strict=True):
        info = json.loads(
            (tmp_path / f"round_{r['round']}" / "flights" / "collect.json").read_text()
        )
        seqs = [e["name"] for e in info["sequences"]]
        flown += seqs
        # The training set: the planned sequences and every segment flown up to this round.
        assert names == ["planned_0", *flown] and seqs
        frames = sum(len(records_seq(tmp_path / f"round_{r['round']}" / "flights" / n))
                     for n in seqs)  # fmt: skip
        assert r["collection"]["frames_added"] == frames == CFG.num_frames
        # The threshold: the 1 - 0.25 quantile of the model's scores over the recorded
        # plain-VO validation flights' frames (the untrained network every round).
        assert r["threshold"] == pytest.approx(threshold, abs=1e-4)
        assert r["threshold_frames"] == scores.size
        val = json.loads(
            (tmp_path / f"round_{r['round']}" / "validation" / "flights.json").read_text()
        )
        assert val["threshold"] == pytest.approx(r["threshold"], abs=1e-4)
    assert out["rounds"][0]["collection"]["condition"] == "vo"
    assert out["rounds"][0]["collection"]["alert_rate_cruise"] is None  # nothing scored
    c1 = out["rounds"][1]["collection"]
    assert c1["condition"] == "vo+introspection" and c1["alert_rate_cruise"] is not None
    info1 = json.loads((tmp_path / "round_1" / "flights" / "collect.json").read_text())
    assert info1["settings"]["loop"]["threshold"] == pytest.approx(
        out["rounds"][0]["threshold"], abs=1e-4
    )
    assert out["validation_vo"]["flights"] == 1 and "| plain VO |" in O.table(out)
    # Run again: nothing is flown again (the collection flights are kept).
    from introspect_jax.sim import collect as C

    def flew(*a, **k):
        raise AssertionError("flew a collection flight again")

    monkeypatch.setattr(C, "fly_flights", flew)
    again = O.run(cfg, tmp_path, train_sequences=planned[:1], val_sequences=planned[1:2],
                  test_sequences=planned[2:], progress=False)  # fmt: skip
    assert again["rounds"] == out["rounds"]


def records_seq(path):
    from introspect_jax.data.formats import read_sequence

    return read_sequence(path)
