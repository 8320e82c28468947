"""The introspection dataset, model inputs, composed steps and the online introspector."""

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax.data.sequence import InMemorySequence
from introspect_jax.flow import codec
from introspect_jax.introspection import dataset as D
from introspect_jax.introspection import model as IM
from introspect_jax.perception.interface import PerceptionOutput
from introspect_jax.planning.collision import CollisionConfig, label_depth
from introspect_jax.planning.library import trajectory_library


def test_stack_indices_are_the_flows_ending_at_the_frame():
    assert D.stack_indices(0, 4, 10) == [1, 1, 1, 1]
    assert D.stack_indices(2, 4, 10) == [1, 1, 1, 2]
    assert D.stack_indices(6, 4, 10) == [3, 4, 5, 6]
    assert D.stack_indices(9, 3, 10) == [7, 8, 9]


def test_failure_bins_match_numpy_digitize():
    f = np.array([0.0, 0.049, 0.05, 0.1, 0.15, 0.7, 1.0])
    edges = (0.05, 0.15)
    # Ties (x == edge) included: both compare the same values in one precision, so exact.
    np.testing.assert_array_equal(np.asarray(IM.failure_bins(f, edges)), np.digitize(f, edges))
    # Per-system edges: (N, S) failures with (S, K-1) edges.
    per = np.array([[0.05, 0.15], [0.3, 0.6]])
    ff = np.stack([f, f[::-1]], axis=-1)
    want = np.stack([np.digitize(ff[:, k], per[k]) for k in range(2)], axis=-1)
    np.testing.assert_array_equal(np.asarray(IM.failure_bins(ff, per)), want)


def test_quantile_edges_balance_the_classes():
    rng = np.random.default_rng(0)
    f = np.concatenate([np.zeros((300, 1)), rng.random((600, 1))])  # a third exactly 0
    f = np.concatenate([f, rng.random((900, 1)) * 0.1], axis=1)
    e = IM.quantile_edges(f, 3)
    assert e.shape == (2, 2) and np.all(np.diff(e, axis=1) > 0)
    counts = np.stack(
        [np.bincount(np.asarray(IM.failure_bins(f, e))[:, k], minlength=3) for k in range(2)]
    )
    assert np.all(np.abs(counts - 300) <= 2)


def test_prepare_inputs_against_numpy():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (2, 5, 5, 3), dtype=np.uint8)
    flow = rng.integers(0, 256, (2, 5, 5, 4), dtype=np.uint8)
    x, f = IM.prepare_inputs(frame, flow, (0.5, 2.0), "caffe", flow_mean="subtract")
    ref = frame[..., ::-1].astype(np.float32) - np.array([104.0, 117.0, 123.0])
    np.testing.assert_allclose(np.asarray(x), ref, atol=1e-4)  # integers: exact
    g = codec.dequantise(flow) * np.array([0.5, 2.0, 0.5, 2.0])
    # The default keeps the global motion (the rotation cue): dequantised and scaled only
    # (levels x 40 / 255 - 20, times a power of two: float32 rounding, <= 3e-6 of 40).
    _, kept = IM.prepare_inputs(frame, flow, (0.5, 2.0), "caffe")
    np.testing.assert_allclose(np.asarray(kept), g, atol=1e-4)
    with pytest.raises(ValueError, match="flow_mean"):
        IM.prepare_inputs(frame, flow, (0.5, 2.0), "caffe", flow_mean="median")
    g = g - g.mean(axis=(1, 2), keepdims=True)
    # float32 means of 25 values <= 40 (vs float64): <= 24 roundings of sums <= 1000, / 25:
    # <= 3e-5.
    np.testing.assert_allclose(np.asarray(f), g, atol=1e-4)
    x, _ = IM.prepare_inputs(frame, flow, (1.0, 1.0), "unit")
    np.testing.assert_allclose(np.asarray(x), frame / 255.0 - 0.5, atol=1e-6)  # ~1 ulp
    with pytest.raises(ValueError, match="normalisation"):
        IM.prepare_inputs(frame, flow, (1.0, 1.0), "bgr")


def _tiny_output(rng, n=3, h=48, w=64):
    idepth = rng.uniform(0.05, 1.0, (n, h, w)).astype(np.float32)
    idepth[:, :, : w // 3] = 0.0  # not estimated
    idepth[2] = 0.0  # a frame with no estimate at all
    var = np.where(idepth > 0, rng.uniform(1e-4, 1e-2, (n, h, w)), 0.0).astype(np.float32)
    stereo = rng.uniform(0.8, 12.0, (n, h, w)).astype(np.float32)
    stereo[:, :5] = 0.0  # invalid stereo
    return PerceptionOutput(idepth, var, 0.01), stereo


def test_unknown_ground_truth_is_free_space_for_the_labels():
    # A perception that sees a wall 1.5 m ahead; ground truth that has no depth there (stereo
    # unmatched): every path the wall blocks is a label disagreement (task error), and none is
    # a missed obstacle (the ground truth calls nothing colliding).
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    cfg = D.IntrospectionDataConfig(min_pixels=10)
    paths, _ = trajectory_library(cfg.library)
    idepth = np.full((1, 48, 64), 1 / 1.5, np.float32)
    out = PerceptionOutput(idepth, np.full_like(idepth, 1e-4), 0.0)
    t = D.sequence_targets(out, np.zeros((1, 48, 64), np.float32), K, paths, cfg)
    assert not t["labels_truth"].any() and t["labels"].mean() > 0.3
    np.testing.assert_allclose(t["failure"][0], t["labels"].mean(), atol=1e-6)
    assert t["safety"][0] == 0.0 and np.isnan(t["error"][0])  # no common pixel
    assert np.isnan(t["failure_exact"][0])  # no exact depth given
    # Against exact depth with the same wall: every label agrees.
    wall = np.full((1, 48, 64), 1.5, np.float32)
    t = D.sequence_targets(out, np.zeros((1, 48, 64), np.float32), K, paths, cfg, exact_depth=wall)
    assert t["failure_exact"][0] == 0.0 and t["failure"][0] > 0.3
    # The other way round: a blind perception and a wall in the ground truth: missed.
    blind = PerceptionOutput(np.zeros_like(idepth), np.zeros_like(idepth), 0.0)
    t = D.sequence_targets(blind, np.full((1, 48, 64), 1.5, np.float32), K, paths, cfg)
    assert not t["labels"].any()
    np.testing.assert_allclose(t["safety"][0], t["labels_truth"].mean(), atol=1e-6)


def test_ground_truth_is_stereo_or_exact_depth():
    from introspect_jax.data.sequence import InMemorySequence

    rng = np.random.default_rng(0)
    seq = InMemorySequence(
        name="s", K=np.eye(3), image_size=(4, 3), fps=20.0, timestamps=np.arange(2) / 20.0,
        poses=np.tile(np.eye(4), (2, 1, 1)), baseline=0.1,
        frames=rng.random((2, 3, 4, 3)).astype(np.float32),
        depths=np.full((2, 3, 4), 2.0, np.float32), stereo_depths=None,
    )  # fmt: skip
    np.testing.assert_array_equal(D.ground_truth_depth(seq, "exact"), seq.depths)
    with pytest.raises(ValueError, match="frame 0 has no stereo depth"):
        D.ground_truth_depth(seq, "stereo")
    with pytest.raises(ValueError, match="ground_truth"):
        D.IntrospectionDataConfig(ground_truth="lidar")


def test_sequence_targets_against_a_direct_computation():
    rng = np.random.default_rng(1)
    out, stereo = _tiny_output(rng)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    cfg = D.IntrospectionDataConfig(min_pixels=10)
    paths, _ = trajectory_library(cfg.library)
    t = D.sequence_targets(out, stereo, K, paths, cfg, chunk=2)
    for i in range(3):
        idep = out.idepth[i]
        depth = np.where(idep > 0, 1.0 / np.maximum(idep, 1e-12), 0.0)
        lp = np.asarray(label_depth(depth, K, paths, cfg=CollisionConfig()))
        ls = np.asarray(label_depth(stereo[i], K, paths, cfg=CollisionConfig()))
        np.testing.assert_array_equal(t["labels"][i], lp)
        # A fraction of 78 paths (float32 rounding of k / 78: ~3e-8).
        np.testing.assert_allclose(t["failure"][i], np.mean(lp != ls), atol=1e-6)
        np.testing.assert_array_equal(t["labels_truth"][i], ls)
        free = ~lp  # missed obstacles: called free, colliding by the ground truth
        want = (free & ls).sum() / max(free.sum(), 1)
        np.testing.assert_allclose(t["safety"][i], want, atol=1e-6)  # k / m in float32
        both = (idep > 0) & (stereo[i] > 0)
        if both.sum() >= 10:
            ref = np.abs(idep[both] - 1.0 / stereo[i][both]).mean()
            # float32 means of ~2000 positive terms in another order: a rounding walk of
            # ~eps sqrt(n) / 3 ~ 1e-6 relative (the same for the confidence).
            np.testing.assert_allclose(t["error"][i], ref, rtol=1e-5)
            np.testing.assert_allclose(
                t["confidence"][i], out.idepth_var[i][idep > 0].mean(), rtol=1e-5
            )
        else:
            assert np.isnan(t["error"][i])
        assert t["pixels"][i] == both.sum()


@pytest.fixture(scope="module")
def tiny_sequences(tmp_path_factory):
    rng = np.random.default_rng(2)
    seqs = []
    for k in range(2):
        n, h, w = 5, 36, 48
        frames = rng.random((n, h, w, 3)).astype(np.float32)
        seqs.append(
            InMemorySequence(
                name=f"s{k}",
                K=np.array([[40.0, 0, 24], [0, 40.0, 18], [0, 0, 1]]),
                image_size=(w, h),
                fps=20.0,
                timestamps=np.arange(n) / 20.0,
                poses=np.full((n, 4, 4), np.nan),
                frames=frames,
            )
        )
    store = tmp_path_factory.mktemp("flows")
    cfg = D.IntrospectionDataConfig(
        flow_size=(40, 30),
        flow_length=3,
        image_size=20,
        extract=D.ExtractConfig(method="dis", workers=0, fmt="png"),
    )
    D.extract_flows(seqs, store, cfg, progress=False)
    return seqs, store, cfg


def test_frame_reader_builds_the_documented_inputs(tiny_sequences):
    seqs, store, cfg = tiny_sequences
    refs = D.frame_refs(seqs)
    fail = np.arange(len(refs) * 2, dtype=np.float32).reshape(-1, 2)
    reader = D.FrameReader(seqs, store, refs, fail, cfg)
    item = reader(7)  # sequence 1, frame 2
    ref = refs[7]
    assert (ref.sequence, ref.frame) == (1, 2)
    rgb = cv2.resize(seqs[1].rgb(2), (20, 20), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(
        item["frame"], np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)
    )
    q = codec.read_quantised_stack(store / "s1", [1, 1, 2], fmt="png")
    ref_flow = np.stack(
        [cv2.resize(q[..., c], (20, 20), interpolation=cv2.INTER_AREA) for c in range(6)], -1
    )
    np.testing.assert_array_equal(item["flow"], ref_flow)
    np.testing.assert_array_equal(item["failure"], fail[7])
    assert D.stack_targets(
        {"vo": {"s0": {"failure": np.zeros(5)}, "s1": {"failure": np.ones(5)}}}, seqs, ["vo"]
    ).shape == (10, 1)


# ---------------------------------------------------------------------------------------------
# The whole run (smoke config), its online introspector and the composed eval step.


def _forest(root):
    """The smoke run's built-in forest (``--data-root root/forest``)."""
    from introspect_jax.runs import forest, introspection

    return forest.folder(introspection.preset("smoke").forest, root / "forest")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    from test_experiments import _load

    root = tmp_path_factory.mktemp("introspection")
    mod = _load("train_introspection")
    args = [
        "--config",
        "smoke",
        "--workdir",
        str(root / "run"),
        "--data-root",
        str(root / "forest"),
        "--no-progress",
        "--no-temporal-weights",
    ]
    return mod, root, args, mod.main(args)


def test_train_introspection_end_to_end(smoke_run):
    import json

    _, root, _, res = smoke_run
    run = root / "run"
    for name in (
        "metrics.json",
        "efr.png",
        "introspector.msgpack",
        "introspector.json",
        "config.json",
    ):
        assert (run / name).is_file(), name
    assert list((run / "tb").glob("events*")) and list((run / "ckpt").iterdir())
    m = json.loads((run / "metrics.json").read_text())
    assert set(m["systems"]) == {"vo", "depth_cnn", "patch_regression"}
    assert m["sequences"] == {"train": 1, "val": 2, "test": 1}
    data = json.loads((run / "data.json").read_text())
    assert [len(data[k]) for k in ("train", "val", "test")] == [1, 2, 1]
    preds = np.load(run / "predictions.npz")
    assert len(preds["sequences"]) == m["test_frames"] and len(set(preds["sequences"])) == 1
    scores = {"introspection", "confidence", "combination", "softmax"}
    for s, r in m["systems"].items():
        for e in ("task", "safety", "depth"):
            assert r[e]["frames"] <= m["test_frames"] and r[e]["sequences"] == 1
            if r[e]["scores"]:
                assert set(r[e]["scores"]) == scores
                g = r[e]["scores"]["introspection"]
                assert set(g) >= {"full", "r0.1", "r0.2", "r0.3", "auroc"}
                # One test sequence: every resample is the same sequence, a zero-width interval.
                v = g["full"]
                if v["value"] is not None and v["samples"]:
                    assert v["low"] == pytest.approx(v["value"]) == pytest.approx(v["high"])
        assert r["regressor"]["C_times_frames"] == 1.5  # the smoke preset's one candidate
        assert set(r["regressor"]["validation_gain_by_C"]) == {"1.5"}
        assert m["timing"]["perception_s"][s] > 0
        assert preds[s].shape == (m["test_frames"], 7)
        assert np.all((preds[s][:, 0] >= 0) & (preds[s][:, 0] <= 1))
        assert np.all((preds[s][:, 5] >= 0) & (preds[s][:, 5] <= 1))  # missed-obstacle share
        assert set(m["reliability"][s]) == {"validation", "test"}
    assert m["timing"]["introspection_total_s"] > 0
    png = cv2.imread(str(run / "efr.png"))
    assert png is not None and 0.8 < png.shape[1] / png.shape[0] < 1.6  # 3 rows x 3 panels
    assert cv2.imread(str(run / "reliability.png")) is not None


def test_train_introspection_resumes_from_its_checkpoint_and_cache(smoke_run):
    import json

    mod, root, args, _ = smoke_run
    mod.main([*args, "--set", "loop.total_steps=6"])
    steps = [
        json.loads(x)["step"] for x in (root / "run" / "metrics.jsonl").read_text().splitlines()
    ]
    assert max(steps) == 6 and steps.count(2) == 1  # steps 1-4 were not redone
    assert json.loads((root / "run" / "metrics.json").read_text())["steps"] == 6


def test_train_introspection_names_a_temporal_stack_that_does_not_fit(tmp_path, capsys):
    from test_experiments import _load

    from introspect_jax.models.weights import save_temporal_stack

    save_temporal_stack(tmp_path, {"conv1": {"kernel": np.zeros((3, 3, 2, 4))}}, {"flow_length": 9})
    with pytest.raises(SystemExit):
        _load("train_introspection").main(
            [
                "--config",
                "smoke",
                "--workdir",
                str(tmp_path / "run"),
                "--temporal-weights",
                str(tmp_path),
            ]
        )
    assert "flow_length: file 9 vs model 4" in capsys.readouterr().err


def test_introspector_is_one_jitted_call_and_stacks_as_training(smoke_run):
    from introspect_jax.data.formats import read_sequence
    from introspect_jax.flow.codec import to_levels
    from introspect_jax.flow.tv_l1 import tvl1
    from introspect_jax.image import resize_area, rgb_to_grey
    from introspect_jax.introspection.online import Introspector

    _, root, _, _ = smoke_run
    intro = Introspector.load(root / "run")
    seq = read_sequence(sorted(_forest(root).glob("seq_*"))[-1])
    scores = [intro.update(seq.rgb(i)) for i in range(4)]
    assert all(0.0 <= s <= 1.0 for s in scores)
    assert intro._step._cache_size() == 1  # one compiled function for every frame
    assert intro.alert == (scores[-1] > 0.5)
    # The flow buffer after frames 0..3 (L = 4) is [f1, f1, f2, f3], as the dataset stacks it,
    # on the flow store's levels; the reference resizes the grey frames with OpenCV, as the
    # flow store's extraction does.
    w, h = intro.config.data.flow_size
    grey = [jnp.asarray(resize_area(rgb_to_grey(seq.rgb(i)), (w, h))) for i in range(4)]
    f = [None] + [
        tvl1(grey[i - 1], grey[i], config=intro.config.data.extract.tvl1) for i in (1, 2, 3)
    ]
    q = [None] + [np.asarray(to_levels(x, intro.config.data.extract.bound)) for x in f[1:]]
    ref = np.stack([q[1], q[1], q[2], q[3]])
    # The grey frames differ by float32 rounding between OpenCV and the jitted resize; TV-L1
    # carries that into the flow continuously, so a level moves by one only where the flow
    # sits within that error of a level boundary.
    diff = np.abs(np.asarray(intro.state.flows) - ref)
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01
    with pytest.raises(ValueError, match="RGB frame"):
        intro.update(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="NaN"):
        intro.update(np.full(seq.rgb(0).shape, np.nan, np.float32))
    intro.reset()
    assert intro.state is None


def test_introspector_names_missing_files(tmp_path):
    from introspect_jax.introspection.online import Introspector

    with pytest.raises(FileNotFoundError, match="introspector"):
        Introspector.load(tmp_path)


def test_composed_eval_step_equals_its_parts(smoke_run):
    from flax import serialization

    from introspect_jax.data.formats import read_sequence
    from introspect_jax.introspection.metrics import confidence_baseline
    from introspect_jax.introspection.steps import make_eval_step, window_batch
    from introspect_jax.introspection.targets import idepth_error
    from introspect_jax.models import regressor as hinge
    from introspect_jax.models.alexnet import TwoStackAlexNet
    from introspect_jax.runs.introspection import IntrospectionConfig
    from introspect_jax.vo.mapping import DepthMap, project_map
    from introspect_jax.vo.tracking import align

    _, root, _, _ = smoke_run
    run = root / "run"
    cfg = IntrospectionConfig.from_json((run / "introspector.json").read_text())
    blob = serialization.msgpack_restore((run / "introspector.msgpack").read_bytes())
    params = {
        "net": blob["net"],
        "regressors": {s: hinge.from_state(v) for s, v in blob["regressors"].items()},
    }
    model = TwoStackAlexNet(cfg.model)
    forward = IM.make_forward(model, 3, cfg.num_bins, cfg.data.flow_scale, cfg.normalisation)
    seq = read_sequence(sorted(_forest(root).glob("seq_*"))[-1])
    paths, _ = trajectory_library(cfg.data.library)
    frames = [3, 6]
    idep_ref = np.stack([D.inverse_to_depth(seq.stereo_depth(i - 1)) for i in frames])
    var_ref = np.where(idep_ref > 0, 1e-3, 0.0).astype(np.float32)
    reader = D.FrameReader(
        [seq], run / "cache" / "flow_store", D.frame_refs([seq]), np.zeros((len(seq), 3)), cfg.data
    )
    batch = window_batch(seq, frames, 1, idep_ref, var_ref, [reader(i) for i in frames])
    step = make_eval_step(forward, seq.K, paths, collision=cfg.data.collision)
    out = jax.device_get(step(params, batch))
    _, fc8 = forward(params["net"], batch, None, False)
    want_score = np.asarray(hinge.predict(params["regressors"]["vo"], fc8))
    # The same network and score map in another program: features ~1e-6 apart, scores
    # within the map's slope times that (<= 5e-6, see test_regressor).
    np.testing.assert_allclose(out["score"], want_score, atol=1e-5)
    for k in range(len(frames)):
        res = align(
            batch["image_ref"][k],
            idep_ref[k],
            batch["image_cur"][k],
            seq.K,
            idepth_var_ref=var_ref[k],
        )
        # The composed jit and align alone end the float32 LM at its noise floor: poses
        # ~3e-6 apart at most (test_vo_tracking; 1.5e-8 here).
        np.testing.assert_allclose(out["T_cur_ref"][k], np.asarray(res.T_cur_ref), atol=1e-4)
        valid = idep_ref[k] > 0
        cur = project_map(
            DepthMap(
                batch["image_ref"][k], idep_ref[k], var_ref[k], valid, valid.astype(np.float32)
            ),
            res.T_cur_ref,
            seq.K,
            batch["image_cur"][k],
        )
        lp = np.asarray(
            label_depth(
                D.inverse_to_depth(np.asarray(cur.idepth)), seq.K, paths, cfg=cfg.data.collision
            )
        )
        ls = np.asarray(label_depth(batch["stereo_depth"][k], seq.K, paths, cfg=cfg.data.collision))
        # Poses that close move projected points by <~ 2e-4 px, so the same pixels are
        # filled: the same labels (a fraction of 78 paths, ~3e-8 rounding) and per-pixel
        # means of the same values (another reduction order: ~1e-6 relative).
        np.testing.assert_allclose(out["failure"][k], np.mean(lp != ls), atol=1e-6)
        err, _ = idepth_error(cur.idepth, batch["stereo_depth"][k])
        np.testing.assert_allclose(out["error"][k], np.asarray(err), rtol=1e-4)
        np.testing.assert_allclose(
            out["confidence"][k], np.asarray(confidence_baseline(cur.var, cur.valid)), rtol=1e-4
        )
    assert step._cache_size() == 1


def test_imagenet_and_temporal_weights_land_in_the_network(tmp_path):
    from test_weights import _write_caffe_npy

    from introspect_jax.models.alexnet import CONV_NAMES, AlexNetStack, TwoStackAlexNet
    from introspect_jax.runs.introspection import make_init_fn, preset

    cfg = preset("smoke")
    cfg = cfg.replace(model=cfg.model.replace(num_classes=9))
    s, L = cfg.model.image_size, cfg.model.flow_length
    rng = jax.random.PRNGKey(5)
    rgb = AlexNetStack(cfg.model.spatial).init(rng, jnp.zeros((1, s, s, 3)))["params"]
    rgb = jax.tree.map(np.asarray, rgb)
    _write_caffe_npy(tmp_path / "w.npy", rgb, CONV_NAMES)
    flow = jax.tree.map(
        np.asarray,
        AlexNetStack(cfg.model.temporal).init(rng, jnp.zeros((1, s, s, 2 * L)))["params"],
    )
    model = TwoStackAlexNet(cfg.model)
    init = make_init_fn(cfg, model, imagenet_weights=str(tmp_path / "w.npy"), temporal=flow)
    params = init(jax.random.PRNGKey(0))
    for name in CONV_NAMES:  # loaded weights are copied values: bit-identical
        np.testing.assert_array_equal(params["net"]["spatial"][name]["kernel"], rgb[name]["kernel"])
    np.testing.assert_array_equal(params["net"]["temporal"]["fc7"]["kernel"], flow["fc7"]["kernel"])


def test_online_example_script(smoke_run):
    import json

    from test_experiments import _load

    _, root, _, _ = smoke_run
    out = _load("introspect_online").main(
        ["--workdir", str(root / "run"), "--data-root", str(root / "forest"), "--no-progress"]
    )
    assert len(out["scores"]) == 10 and all(0 <= x <= 1 for x in out["scores"])
    assert out["alerts"] == [i for i, x in enumerate(out["scores"]) if x > 0.5]
    assert json.loads((root / "run" / "scores.json").read_text())["alerts"] == out["alerts"]
    assert (root / "run" / "scores.png").is_file()


def test_target_chain_on_a_sequence_reproduces_the_runs_own_targets(smoke_run):
    """The chain for a new recording (online example, ``targets=true``) on a validation
    sequence of the run: the run's estimators give exactly the targets the run cached."""
    import json

    from test_experiments import _load

    from introspect_jax.introspection import dataset as D

    _, root, _, _ = smoke_run
    run = root / "run"
    argv = ["--workdir", str(run), "--data-root", str(root / "forest"), "--no-progress"]
    out = _load("introspect_online").main([*argv, "--set", "targets=true"])
    name = Path(out["sequence"]).name
    got = json.loads((run / "targets.json").read_text())
    assert set(got) == {"vo", "depth_cnn", "patch_regression"}
    for system, t in got.items():
        cached, _ = D.load_targets(run / "cache" / "targets" / system / f"{name}.npz")
        # The same estimator on the same frames in the same code: exact.
        np.testing.assert_array_equal(np.asarray(t["failure"]), cached["failure"])
        np.testing.assert_array_equal(np.asarray(t["error"], float), cached["error"])
    assert (run / "chain.png").is_file()


EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v1_01_micro"


@pytest.mark.slow
@pytest.mark.skipif(not (EUROC / "mav0").is_dir(), reason="the shared EuRoC fragment is absent")
def test_target_chain_on_a_real_euroc_recording(smoke_run):
    """Real stereo pairs of EuRoC V1_01_easy (752x480; the first 5 of its 40, ``max_frames``,
    for the suite's time) through the whole chain, from the entry point: the VO tracks every
    frame and every target is finite."""
    import json
    import shutil

    from test_experiments import _load

    _, root, _, _ = smoke_run
    run = root / "run_euroc"
    shutil.copytree(root / "run", run)  # the run's estimators and introspector, a new folder
    argv = ["--workdir", str(run), "--sequence", str(EUROC), "--no-progress"]
    out = _load("introspect_online").main([*argv, "--set", "targets=true", "--set", "max_frames=5"])
    assert len(out["scores"]) == 5 and all(0 <= x <= 1 for x in out["scores"])
    got = json.loads((run / "targets.json").read_text())
    assert got["vo"]["converged"] == [True] * 5
    assert all(len(t["failure"]) == 5 for t in got.values())
    for system, t in got.items():
        for k in ("failure", "error", "confidence"):
            assert np.all(np.isfinite(t[k])), (system, k)
    assert (run / "chain.png").is_file()


def test_training_seeds_share_the_data_and_average_their_gains(smoke_run):
    """The eval protocol's seeds: one run per seed over the same data cache (copied from the
    smoke run's: nothing is recomputed), the figures the mean over the seeds."""
    import json
    import shutil

    from introspect_jax.runs import introspection as R

    mod, root, args, _ = smoke_run
    work = root / "seeds"
    work.mkdir()
    shutil.copytree(root / "run" / "cache", work / "cache")
    argv = [a if a != str(root / "run") else str(work) for a in args]
    res = mod.main([*argv, "--set", "seeds=[0,1]", "--set", "bootstrap=10"])
    assert res["seeds"] == [0, 1]
    per = [json.loads((work / f"seed_{k}" / "metrics.json").read_text()) for k in (0, 1)]
    assert json.loads((work / "metrics.json").read_text())["seeds"] == [0, 1]
    preds = [np.load(work / f"seed_{k}" / "predictions.npz") for k in (0, 1)]
    assert not np.array_equal(preds[0]["vo"][:, 0], preds[1]["vo"][:, 0])  # two networks
    for s, r in res["systems"].items():
        for e in R.ERRORS:
            got = r[e]["scores"]
            if not got:  # an error constant on the test frames: no gains
                continue
            one = [p["systems"][s][e]["scores"] for p in per]
            val = lambda d, n: d[n]["full"]["value"]
            for n in ("introspection", "combination"):
                # The mean of two float64 gains on the same frames: ~1 ulp apart.
                want = np.mean([val(d, n) for d in one])
                np.testing.assert_allclose(val(got, n), want, rtol=1e-12, atol=1e-12)
                assert r["per_seed"][e][n] == [val(d, n) for d in one]
            assert val(got, "confidence") == val(one[0], "confidence") == val(one[1], "confidence")
    assert "mean over training seeds 0, 1" in R.summary_table(res)
    with pytest.raises(ValueError, match="run_seeds"):
        R.run(R.preset("smoke").replace(seeds=(0, 1)), work / "x")


def test_eval_preset_is_the_protocol_of_the_docs():
    from introspect_jax.runs import forest as F
    from introspect_jax.runs import introspection as R
    from introspect_jax.world.dataset import sequence_entries

    cfg = R.preset("eval")
    assert len(cfg.seeds) >= 3 and cfg.model == R.preset("demo").model
    entries = sequence_entries(cfg.forest)
    for split, least in (("train", 40), ("val", 8), ("test", 20)):
        kinds = [e["preset"] for e in entries if e["split"] == split]
        assert len(kinds) >= least and len(set(kinds)) == 4
        assert all(kinds.count(k) == len(kinds) // 4 for k in set(kinds))  # balanced
    assert F.folder(cfg.forest).name == "eval"
    demo = F.preset("demo")  # the no-argument run: >= 4,000 training frames, >= 40 sequences
    kinds = [e["preset"] for e in sequence_entries(demo) if e["split"] == "train"]
    assert len(kinds) >= 40 and len(kinds) * demo.num_frames >= 4000
    assert all(kinds.count(k) == len(kinds) // 4 for k in set(kinds))
    paper = R.preset("paper").forest  # the paper's 50k training and 10k validation frames
    splits = [e["split"] for e in sequence_entries(paper)]
    frames = {k: splits.count(k) * paper.num_frames for k in ("train", "val", "test")}
    assert frames == {"train": 50_000, "val": 10_000, "test": 10_000}
    with pytest.raises(ValueError, match="seeds"):
        R.Config(seeds=(1, 1))


def test_one_network_per_system_reuses_the_runs_targets(smoke_run):
    # Last in this file: it rewrites the run's metrics.json (the other tests read the shared
    # network's run). The targets and flows are the run's cache; only the networks are new.
    import json

    from introspect_jax.introspection.online import Introspector

    mod, root, args, _ = smoke_run
    # Two of the run's systems (their cached targets), two networks: the suite's time.
    systems = '["vo","patch_regression"]'
    res = mod.main(
        [*args, "--set", "networks=per_system", "--set", "bootstrap=10"]
        + ["--set", f"data.systems={systems}"]
    )
    run = root / "run"
    assert res["networks"] == ["vo", "patch_regression"]
    for s in res["networks"]:
        intro = Introspector.load(run / "networks" / s)
        assert intro.systems == (s,) and intro.config.model.num_classes == 3
        assert list((run / "networks" / s / "ckpt").iterdir())
    m = json.loads((run / "metrics.json").read_text())
    assert set(m["systems"]) == set(res["networks"]) and m["test_frames"] == 10
