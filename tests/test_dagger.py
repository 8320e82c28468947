"""The reactive arm (Ross et al. 2013) in the loop: its policy files, DAgger's rounds, a policy
fitted on the expert's data alone flying a corridor, and the arm in fly.py.

Every flight uses the smoke loop (64x48 frames) and the smoke features (60x48, 2 x 3 windows),
so the renderer, the features and the flight step compile once for the module.
"""

import json
import pathlib

import numpy as np
import pytest
from test_experiments import _load
from test_flight import _forest

from introspect_jax import sim
from introspect_jax.artifacts import ArtifactError, MissingArtifactError
from introspect_jax.planning import reactive as R
from introspect_jax.runs import dagger as DG
from introspect_jax.sim.reactive import ReactivePolicy, load_policy, save_policy
from introspect_jax.world.forest import ForestConfig

CFG = DG.preset("smoke")


# ----------------------------------------------------------------------------- policy files


def test_policy_files_round_trip_and_bad_files_name_themselves(tmp_path):
    d = R.feature_dim(CFG.features)
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(50, d)), rng.normal(size=50)
    model = R.fit_ridge(X, y, 10.0)
    save_policy(tmp_path / "p", model, CFG.features, max_lateral=1.2, round=0)
    pol = load_policy(tmp_path / "p", beta=0.0)
    assert pol.max_lateral == 1.2 and pol.features == CFG.features
    for a, b in zip(pol.model, model, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(MissingArtifactError, match="nowhere"):
        load_policy(tmp_path / "nowhere")
    (tmp_path / "p" / "policy.msgpack").write_bytes(b"not msgpack")
    with pytest.raises(ArtifactError, match="policy.msgpack"):
        load_policy(tmp_path / "p")
    other = CFG.features.replace(grid=(1, 3))  # another feature length than the weights
    save_policy(tmp_path / "q", model, other, max_lateral=1.0)
    with pytest.raises(ArtifactError, match="weights of shape"):
        load_policy(tmp_path / "q")
    with pytest.raises(ValueError, match="beta"):
        ReactivePolicy(None, CFG.features, beta=0.5)


def test_dagger_config_names_a_bad_schedule():
    with pytest.raises(ValueError, match="betas"):
        DG.DaggerConfig(betas=(0.5, 0.0))
    with pytest.raises(ValueError, match="densities"):
        DG.DaggerConfig(densities=("jungle",))


# ----------------------------------------------------------------------------- DAgger


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    mod = _load("dagger")
    args = ["--config", "smoke", "--workdir", str(root), "--no-progress"]
    return mod, root, args, mod.main(args)


def _data(folder: pathlib.Path) -> list[dict]:
    out = []
    for f in sorted(folder.glob("*.npz")):
        with np.load(f) as z:
            out.append(
                {k: z[k] for k in z.files}
                | {"json": json.loads(f.with_suffix(".json").read_text())}
            )
    return out


def test_dagger_grows_the_dataset_by_the_visited_frames_with_the_experts_labels(dagger_run):
    mod, root, args, summary = dagger_run
    n = CFG.loop.num_frames
    rows = summary["rounds"]
    assert [r["round"] for r in rows] == [0, 1]
    # Round r's fit sees every frame flown in rounds 0..r: flights x frames each round.
    assert [r["training_frames"] for r in rows] == [CFG.flights * n, 2 * CFG.flights * n]
    r0, r1 = _data(root / "round_0" / "train"), _data(root / "round_1" / "train")
    assert len(r0) == len(r1) == CFG.flights
    d = R.feature_dim(CFG.features)
    for f in r0 + r1:
        assert f["features"].shape == (n, d) and f["label"].shape == (n,)
        assert np.isfinite(f["features"]).all() and np.isfinite(f["label"]).all()
    # Round 0: the expert flies every frame, so the command flown is its label.
    for f in r0:
        assert f["expert"].all()
        np.testing.assert_array_equal(f["command"], f["label"])
    # Round 1 (beta 0): round 0's policy flies every frame; its command is the policy's
    # output on the frame's features (the jitted flight vs the eager predict: float32
    # rounding of a 192-term dot product, ~1e-6 m/s), and the labels are still the expert's.
    pol = load_policy(root / "round_0" / "policy")
    for f in r1:
        assert not f["expert"].any()
        want = np.asarray(R.lateral_command(pol.model, f["features"], pol.max_lateral))
        np.testing.assert_allclose(f["command"], want, atol=1e-5)
    meta = json.loads((root / "round_1" / "policy" / "policy.json").read_text())
    assert meta["training_frames"] == 2 * CFG.flights * n and meta["lam"] in CFG.lambdas
    # Each round's policy flew the validation forests alone; the expert flew them first.
    assert summary["expert"]["flights"] == CFG.validation_seeds
    assert all(r["validation"]["flights"] == CFG.validation_seeds for r in rows)
    assert summary["final"]["round"] in (0, 1)
    # Run again: every flight is found, nothing is flown, the same table comes back.
    again = mod.main(args)
    assert again["rounds"] == rows


def test_the_reactive_arm_flies_in_fly_py_beside_the_others(dagger_run, tmp_path):
    _, root, _, summary = dagger_run
    fly = _load("fly")
    policy = summary["final"]["policy"]
    out = fly.main(["--config", "smoke", "--workdir", str(tmp_path), "--no-progress", "--set",
                    'conditions=["exact", "reactive"]', "--set", f"reactive_run={policy}"])  # fmt: skip
    conds = {r["condition"]: r for r in out["conditions"]}
    assert set(conds) == {"exact", "reactive"} and conds["reactive"]["distance_m"] > 0.5
    flight = json.loads((tmp_path / "flights" / "reactive_high_density_s0.json").read_text())
    assert flight["identity"]["policy"] is not None
    with pytest.raises(ValueError, match="reactive_run"):
        fly.main(["--config", "smoke", "--workdir", str(tmp_path), "--no-progress", "--set",
                  'conditions=["reactive"]'])  # fmt: skip


# ----------------------------------------------------------------------------- the corridor


def test_a_policy_fitted_on_expert_data_alone_flies_a_corridor_that_needs_steering():
    """A corridor of trunks whose right wall steps 1.3 m to the left after x = 8 m: flying
    straight from y = -0.3 meets it (the zero policy is stopped by the pilot), while the
    policy fitted on the expert's flights from four other starts (its penalty chosen on a
    fifth) flies it from the middle and from y = -0.3 without an intervention."""
    loop = CFG.loop.replace(duration_s=10.0)
    trees = [(x, y) for x in np.arange(3.0, 8.0, 1.2) for y in (-1.8, 1.8)]
    trees += [(x, y) for x in np.arange(8.0, 17.0, 1.2) for y in (-0.5, 3.1)]
    forest = _forest(trees)

    def fly(policy, y0):
        start = np.array([0.0, y0, loop.altitude_m])
        world = sim.World(forest, ForestConfig.preset("summer"), start, 0.0, 0.0, "corridor", 0)
        xs, ys = [], []

        def hook(i, t, frame, camera, log):
            xs.append(policy.last_features)
            ys.append(float(log["expert_command"]))

        (rec,) = sim.fly_flights([world], loop, "reactive", policies=[policy], on_frame=hook)
        return rec, np.stack(xs), np.asarray(ys)

    expert = [fly(ReactivePolicy(None, CFG.features, beta=1.0, labelled=True), y0)
              for y0 in (-0.4, 0.4, -0.2, 0.2, 0.0)]  # fmt: skip
    assert all(len(r.interventions) == 0 for r, _, _ in expert)  # the expert flies it
    X = np.concatenate([x for _, x, _ in expert[:4]])
    y = np.concatenate([y for _, _, y in expert[:4]])
    lam, errors = R.choose_lambda(X, y, expert[4][1], expert[4][2], CFG.lambdas)
    assert min(errors) < np.var(expert[4][2])  # better than the labels' mean on held-out data
    model = R.fit_ridge(np.concatenate([X, expert[4][1]]), np.concatenate([y, expert[4][2]]), lam)
    for y0 in (0.0, -0.3):
        rec, _, _ = fly(ReactivePolicy(model, CFG.features), y0)
        assert len(rec.interventions) == 0, y0
        assert rec.summary()["distance_m"] > 0.9 * loop.duration_s * loop.planner.control.speed
    zero = R.RidgeModel(model.mean, model.scale, 0.0 * model.w, 0.0 * model.b)
    rec, _, _ = fly(ReactivePolicy(zero, CFG.features), -0.3)
    assert len(rec.interventions) >= 1
