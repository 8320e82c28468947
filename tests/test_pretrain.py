"""Flow pretraining: the clip pipeline, the multi-task loss, the test protocol, the script."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_experiments import _load

from introspect_jax.data import action_clips
from introspect_jax.flow import codec
from introspect_jax.models.alexnet import MultiHeadConfig, MultiHeadTemporal, tiny_stack
from introspect_jax.models.weights import WeightFileError, load_temporal_stack
from introspect_jax.runs import pretrain

L = 3


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Two videos of random stored flows (PNG: lossless, so references are exact)."""
    root = tmp_path_factory.mktemp("store")
    rng = np.random.default_rng(0)
    videos, flows = [], {}
    for k, (n, h, w) in enumerate([(7, 20, 24), (2, 20, 24)]):
        folder = root / f"v{k}"
        codec.begin_video(folder)
        f = rng.uniform(-19, 19, (n, h, w, 2)).astype(np.float32)
        for i in range(n):
            codec.write_flow_images(folder, i + 1, f[i], fmt="png")
        codec.mark_complete(folder, num_flows=n, height=h, width=w, bound=20.0, fmt="png")
        flows[k] = codec.read_video_flows(folder)
        videos.append(
            action_clips.ActionVideo("ucf101", 0, f"v{k}", str(folder), k, n, h, w, 20.0, "png")
        )
    return videos, flows


def _reference_example(videos, flows, sampler, index):
    """The example by the float path: stored flows -> stack -> crop -> flip, same draws."""
    head = int(sampler.slots[index % len(sampler.slots)])
    rng = np.random.default_rng((sampler.seed, index))
    v = sampler.videos[head][int(rng.integers(len(sampler.videos[head])))]
    start = int(rng.integers(1, max(1, v.num_flows - L + 1) + 1))
    idx = [min(start + t, v.num_flows) - 1 for t in range(L)]
    k = videos.index(v)
    stack = np.concatenate([flows[k][i] for i in idx], axis=-1)  # interleaved x1 y1 x2 y2 ...
    c = sampler.crop
    top, left = int(rng.integers(0, v.height - c + 1)), int(rng.integers(0, v.width - c + 1))
    stack = stack[top : top + c, left : left + c]
    flip = rng.random() < 0.5
    if flip:
        stack = stack[:, ::-1] * np.tile([-1.0, 1.0], L)
    return stack, v.label, flip


def test_sampler_matches_the_float_pipeline_and_is_deterministic(store):
    videos, flows = store
    sampler = action_clips.ClipSampler([videos], [0, 0, 0, 0], L, 16, seed=3)
    flips = set()
    for index in range(24):
        ex = sampler(index)
        assert ex["flow"].dtype == np.uint8 and ex["flow"].shape == (16, 16, 2 * L)
        ref, label, flip = _reference_example(videos, flows, sampler, index)
        flips.add(flip)
        got = codec.dequantise(ex["flow"])
        # A flip in levels is 255 - q; dequantised, (255 - q) s - 20 and -(q s - 20) each round
        # twice in float32 (<= ulp(40) / 2 + ulp(20) / 2 = 2.9e-6): <= 5.7e-6 apart.
        np.testing.assert_allclose(got, ref, atol=1e-5)
        assert int(ex["label"]) == label
        np.testing.assert_array_equal(sampler(index)["flow"], ex["flow"])
    assert flips == {True, False}
    assert not np.array_equal(sampler(0)["flow"], sampler(1)["flow"])


def test_flip_in_the_quantised_domain_is_exact():
    q = np.random.default_rng(1).integers(0, 256, (5, 6, 4), dtype=np.uint8)
    f = np.asarray(codec.dequantise(q))
    # As above: two float32 roundings of values <= 40 on each side, <= 5.7e-6.
    np.testing.assert_allclose(
        codec.dequantise(codec.flip_quantised(q)),
        f[:, ::-1] * np.array([-1.0, 1.0, -1.0, 1.0]),
        atol=1e-5,
    )


def test_short_video_repeats_its_last_flow():
    assert action_clips.flow_indices(1, 4, 2) == [1, 2, 2, 2]
    assert action_clips.flow_indices(3, 3, 9) == [3, 4, 5]


@pytest.mark.parametrize(
    "bs, mix, counts",
    [(8, (0.5, 0.5), (4, 4)), (10, (3, 1), (8, 2)), (5, (1, 0), (5, 0)), (3, (0.99, 0.01), (2, 1))],
)
def test_mix_slots_exact_per_batch(bs, mix, counts):
    slots = action_clips.mix_slots(bs, mix)
    assert len(slots) == bs
    assert tuple(slots.count(h) for h in range(len(mix))) == counts


def test_mix_slots_rejects_bad_weights():
    with pytest.raises(ValueError, match="mix"):
        action_clips.mix_slots(4, (0, 0))
    with pytest.raises(ValueError, match="batch_size"):
        action_clips.mix_slots(1, (1, 1))


def test_loader_resumes_at_a_step_and_workers_give_the_same_batches(store):
    videos, _ = store
    sampler = action_clips.ClipSampler([videos], [0, 0], L, 16, seed=0)
    full = list(action_clips.train_batches(sampler, start_step=0, total_steps=4, workers=0))
    assert len(full) == 4
    later = list(action_clips.train_batches(sampler, start_step=2, total_steps=4, workers=0))
    for a, b in zip(full[2:], later, strict=True):
        np.testing.assert_array_equal(a["flow"], b["flow"])  # uint8, the same draws: exact
    spawned = list(action_clips.train_batches(sampler, start_step=0, total_steps=4, workers=1))
    for a, b in zip(full, spawned, strict=True):
        np.testing.assert_array_equal(a["flow"], b["flow"])
        np.testing.assert_array_equal(a["label"], b["label"])


def test_eval_reader_25_evenly_spaced_stacks(store):
    videos, flows = store
    reader = action_clips.EvalReader(videos, L, 25)
    starts = reader.starts(videos[0])
    assert len(starts) == 25 and starts[0] == 1 and starts[-1] == videos[0].num_flows - L + 1
    assert np.all(np.diff(starts) >= 0)
    item = reader(0)
    assert item["flow"].shape == (25, 20, 24, 2 * L)
    s = int(starts[7])
    ref = np.concatenate([flows[0][s - 1 + t] for t in range(L)], axis=-1)
    # The same levels through the same dequantise: exact (atol as above).
    np.testing.assert_allclose(codec.dequantise(item["flow"][7]), ref, atol=1e-5)
    assert reader(1)["flow"].shape[0] == 25  # 2 flows < L: repeats, still 25 stacks


def test_multitask_loss_uses_each_examples_own_head():
    rng = np.random.default_rng(0)
    logits = {"a": rng.normal(size=(6, 5)), "b": rng.normal(size=(6, 3))}
    heads = np.array([0, 1, 0, 1, 1, 0])
    labels = np.array([4, 2, 0, 1, 0, 3])
    ce, correct = pretrain.multitask_loss(
        {k: jnp.asarray(v, jnp.float32) for k, v in logits.items()},
        jnp.asarray(labels),
        jnp.asarray(heads),
        ("a", "b"),
    )
    for i in range(6):
        z = logits["ab"[heads[i]]][i]
        ref = np.log(np.exp(z).sum()) - z[labels[i]]
        # float32 log-sum-exp of logits ~1 minus a logit: a few ulp of ~3 absolute, on
        # losses >= 0.65 here: <~ 1e-6 relative.
        np.testing.assert_allclose(float(ce[i]), ref, rtol=1e-5)
        assert float(correct[i]) == float(np.argmax(z) == labels[i])


def test_video_score_fn_is_the_ten_crop_average():
    cfg = MultiHeadConfig(
        stack=tiny_stack(), image_size=67, flow_length=2, heads=(("a", 4), ("b", 3))
    )
    model = MultiHeadTemporal(cfg)
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 67, 67, 4)))["params"]
    q = np.random.default_rng(0).integers(0, 256, (2, 70, 75, 4), dtype=np.uint8)
    got = pretrain.make_video_score_fn(model, 20.0)(params, q)
    for k in range(2):
        f = np.asarray(codec.dequantise(q[k]))
        crops = []
        for t, l in [(0, 0), (0, 8), (3, 0), (3, 8), (1, 4)]:
            crops.append(f[t : t + 67, l : l + 67])
        crops += [c[:, ::-1] * np.array([-1.0, 1.0, -1.0, 1.0]) for c in crops]
        x = np.stack(crops)
        x = x - x.mean(axis=(1, 2), keepdims=True)
        logits, _ = model.apply({"params": params}, jnp.asarray(x, jnp.float32))
        # The score fn's own program (other batch shapes, float32 crop means of 4489 values
        # <= 20 instead of float64): logits ~1e-5 apart, softmax sums of 10 up to 10.
        for name in ("a", "b"):
            ref = np.asarray(jax.nn.softmax(logits[name], -1)).sum(0)
            np.testing.assert_allclose(np.asarray(got[name][k]), ref, rtol=2e-4, atol=1e-5)


def test_topk_hits():
    s = np.array([0.1, 0.5, 0.2, 0.15, 0.05, 0.0])
    assert pretrain.topk_hits(s, 1) == {1: True, 5: True}
    assert pretrain.topk_hits(s, 2) == {1: False, 5: True}
    assert pretrain.topk_hits(s, 5) == {1: False, 5: False}


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    mod = _load("pretrain_flow")
    args = [
        "--config",
        "smoke",
        "--workdir",
        str(root / "run"),
        "--data-root",
        str(root / "data"),
        "--no-progress",
    ]
    result = mod.main(args)
    return mod, root, args, result


def test_pretrain_flow_script_end_to_end(smoke_run):
    _, root, _, result = smoke_run
    run = root / "run"
    for key in ("ucf101/top1", "ucf101/top5", "hmdb51/top1", "hmdb51/top5"):
        assert 0.0 <= result[key] <= 1.0
    assert result["ucf101/videos"] == 56 and result["hmdb51/videos"] == 6
    assert json.loads((run / "eval.json").read_text())["ucf101/top1"] == result["ucf101/top1"]
    assert list((run / "tb").glob("events*"))
    names = {
        k for line in (run / "metrics.jsonl").read_text().splitlines() for k in json.loads(line)
    }
    assert {"ucf101/loss", "hmdb51/accuracy", "ucf101/top1", "hmdb51/top5"} <= names
    params, meta = load_temporal_stack(run)
    assert meta["flow_length"] == 4 and meta["image_size"] == 67 and meta["mean_subtraction"]
    assert params["conv1"]["kernel"].shape[2] == 8
    # The flow store was made on first use, one folder per video with its marker.
    store = root / "data" / "builtin_flow_store"
    assert len([p for p in (store / "ucf101").rglob(codec.MARKER)]) == 72


def test_pretrain_flow_script_resumes(smoke_run):
    mod, root, args, _ = smoke_run
    result = mod.main([*args, "--set", "loop.total_steps=6"])
    steps = [
        json.loads(x)["step"] for x in (root / "run" / "metrics.jsonl").read_text().splitlines()
    ]
    assert max(steps) == 6 and 4 in steps and steps.count(2) == 1  # steps 1-4 not redone
    assert result["ucf101/videos"] == 56
    assert load_temporal_stack(root / "run")[1]["step"] == 6


def test_corrupt_video_is_named_and_left_out(tmp_path, capsys):
    from introspect_jax.data.builtin_actions import BuiltinActionsConfig

    cfg = pretrain.preset("smoke").replace(
        builtin=BuiltinActionsConfig(
            frames=6, width=72, height=72, ucf_groups=8, hmdb_clips_per_class=3
        )
    )
    paths = pretrain.builtin_paths(tmp_path / "data", cfg, progress=False)
    train, test, _ = pretrain.load_splits("hmdb51", paths["hmdb51"], 1)
    bad = pathlib.Path(paths["hmdb51"].videos) / train[0][0]
    bad.write_bytes(b"not a video at all")
    vids = action_clips.prepare_videos(
        "hmdb51", 1, paths["hmdb51"].videos, train, tmp_path / "store", cfg.extract, progress=False
    )
    err = capsys.readouterr().err
    assert len(vids) == len(train) - 1
    assert train[0][0].removesuffix(".avi") in err and "1 of" in err
    failures = json.loads((tmp_path / "store" / "failures.json").read_text())
    assert [f["video"] for f in failures] == [train[0][0].removesuffix(".avi")]


def test_missing_dataset_folder_and_temporal_stack_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="ucf101 videos folder"):
        pretrain.load_splits(
            "ucf101", pretrain.DatasetPaths(str(tmp_path / "nope"), str(tmp_path)), 1
        )
    with pytest.raises(WeightFileError, match="temporal_stack"):
        load_temporal_stack(tmp_path)


def test_crop_larger_than_the_video_is_refused(store):
    videos, _ = store
    with pytest.raises(ValueError, match="smaller than the 67x67 crop"):
        action_clips.check_videos(videos, 67, 20.0, "ucf101")
