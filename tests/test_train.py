"""Training core: compile once, exact resume, NaN safety, checkpoint checks, optimisers, logs."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from introspect_jax.models.alexnet import StackConfig
from introspect_jax.runs import two_stack
from introspect_jax.train import (
    Checkpointer,
    CheckpointMismatchError,
    LoopConfig,
    NonFiniteLossError,
    OptimConfig,
    TrainState,
    make_eval_step,
    make_optimizer,
    make_schedule,
    make_train_step,
    train_loop,
)


def _linear_problem(nan_at=None):
    w_true = jnp.array([1.0, -2.0, 0.5])

    def init_fn(key):
        return {"w": jax.random.normal(key, (3,)) * 0.1, "b": jnp.zeros(())}

    def loss_fn(params, batch, key, *, train):
        noise = 0.01 * jax.random.normal(key, batch["y"].shape)  # uses the step key
        pred = batch["x"] @ params["w"] + params["b"] + noise
        return jnp.mean((pred - batch["y"]) ** 2), {}

    def batches(start):
        step = start
        while True:
            x = jax.random.normal(jax.random.PRNGKey(step), (8, 3))
            if nan_at is not None and step == nan_at:
                x = x.at[0, 0].set(jnp.nan)
            yield {"x": x, "y": x @ w_true}
            step += 1

    return init_fn, loss_fn, batches


def test_train_step_compiles_once_and_learns():
    init_fn, loss_fn, batches = _linear_problem()
    opt = make_optimizer(
        OptimConfig(
            name="sgd", learning_rate=0.1, momentum=0.0, weight_decay=0.0, schedule="constant"
        )
    )
    step = make_train_step(loss_fn, opt)
    state = TrainState.create(init_fn(jax.random.PRNGKey(0)), opt)
    data = batches(0)
    losses = []
    for _ in range(30):
        state, m = step(state, next(data), jax.random.PRNGKey(1))
        losses.append(float(m["loss"]))
    assert step._cache_size() == 1
    assert int(state.step) == 30
    assert losses[-1] < 0.01 * losses[0]
    # The pure function is reachable and gives the same update.
    assert callable(step.__wrapped__)
    ev = make_eval_step(lambda p, b: {"loss": loss_fn(p, b, jax.random.PRNGKey(0), train=False)[0]})
    assert float(ev(state, next(data))["loss"]) < 0.05


def test_state_is_donated():
    init_fn, loss_fn, batches = _linear_problem()
    opt = optax.sgd(0.1)
    step = make_train_step(loss_fn, opt)
    state = TrainState.create(init_fn(jax.random.PRNGKey(0)), opt)
    new, _ = step(state, next(batches(0)), jax.random.PRNGKey(1))
    assert state.params["w"].is_deleted()
    assert not new.params["w"].is_deleted()


def _run(tmp, total, nan_at=None, interrupt_at=None, ckpt_every=2):
    init_fn, loss_fn, batches = _linear_problem(nan_at)
    if interrupt_at is not None:
        inner = batches

        def batches(start):
            for i, b in enumerate(inner(start), start):
                if i == interrupt_at:
                    raise KeyboardInterrupt
                yield b

    loop = LoopConfig(
        total_steps=total,
        batch_size=8,
        log_every=1,
        eval_every=0,
        checkpoint_every=ckpt_every,
        keep_checkpoints=10,
    )
    opt = make_optimizer(
        OptimConfig(name="adam", learning_rate=0.05, weight_decay=0.0, schedule="constant")
    )
    return train_loop(
        workdir=tmp,
        loop=loop,
        init_fn=init_fn,
        loss_fn=loss_fn,
        optimizer=opt,
        batches=batches,
        progress=False,
    )


def test_resume_gives_same_parameters_as_uninterrupted(tmp_path):
    full = _run(tmp_path / "full", 7)
    _run(tmp_path / "part", 4)
    resumed = _run(tmp_path / "part", 7)
    assert int(resumed.step) == 7
    for a, b in zip(
        jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(resumed), strict=True
    ):
        # The same compiled step on the same batches, restored bit for bit: exact.
        np.testing.assert_array_equal(a, b)


def test_interrupt_saves_then_resumes_exactly(tmp_path):
    full = _run(tmp_path / "full", 6, ckpt_every=100)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "int", 6, interrupt_at=3, ckpt_every=100)
    assert Checkpointer(tmp_path / "int").latest_step() == 3  # work was saved
    resumed = _run(tmp_path / "int", 6, ckpt_every=100)
    for a, b in zip(
        jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(resumed), strict=True
    ):
        np.testing.assert_array_equal(a, b)  # same steps, same data, restored state: exact


def test_nan_loss_stops_with_last_good_checkpoint_intact(tmp_path):
    clean = _run(tmp_path / "clean", 4)
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss.*step 4.*ckpt"):
        _run(tmp_path / "bad", 10, nan_at=5)  # the 6th update sees a NaN batch
    ck = Checkpointer(tmp_path / "bad")
    assert ck.latest_step() == 4
    init_fn, _, _ = _linear_problem()
    opt = make_optimizer(
        OptimConfig(name="adam", learning_rate=0.05, weight_decay=0.0, schedule="constant")
    )
    abstract = jax.eval_shape(lambda: TrainState.create(init_fn(jax.random.PRNGKey(0)), opt))
    restored = ck.restore(abstract)
    ck.close()
    for a, b in zip(
        jax.tree_util.tree_leaves(clean), jax.tree_util.tree_leaves(restored), strict=True
    ):
        assert np.all(np.isfinite(b))
        np.testing.assert_array_equal(a, b)  # the same 4 steps, then saved and restored: exact


def test_checkpoint_rejects_other_model_and_shapes(tmp_path):
    cfg = two_stack.preset("smoke")
    two_stack.run(cfg.replace(loop=cfg.loop.replace(total_steps=3)), tmp_path, progress=False)
    wider = cfg.replace(model=cfg.model.replace(spatial=StackConfig(width=0.25, fc_dim=64)))
    with pytest.raises(CheckpointMismatchError, match=r"config 'model' differs"):
        two_stack.run(wider, tmp_path, progress=False)
    # Same config, but a state of other shapes (e.g. code changed): names the parameter.
    ck = Checkpointer(tmp_path, config=cfg.to_dict())
    model, init_fn = two_stack.make_init_fn(wider)
    opt = make_optimizer(cfg.optim)
    abstract = jax.eval_shape(lambda: TrainState.create(init_fn(jax.random.PRNGKey(0)), opt))
    with pytest.raises(CheckpointMismatchError, match=r"spatial.*conv1.*kernel"):
        ck.restore(abstract)
    ck.close()


def test_two_stack_smoke_run_logs_and_resumes(tmp_path):
    cfg = two_stack.preset("smoke")
    state, ev = two_stack.run(cfg, tmp_path, progress=False)
    assert int(state.step) == cfg.loop.total_steps
    assert set(ev) == {"loss", "accuracy"} and np.isfinite(ev["loss"])
    saved = json.loads((tmp_path / "config.json").read_text())
    assert two_stack.TwoStackTrainConfig.from_dict(saved) == cfg
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert {r["prefix"] for r in lines} == {"train", "eval"}
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "tb"))
    assert Checkpointer(tmp_path).all_steps() == [3, 6]
    longer = cfg.replace(loop=cfg.loop.replace(total_steps=8))
    state2, _ = two_stack.run(longer, tmp_path, progress=False)
    assert int(state2.step) == 8


@pytest.mark.parametrize(
    "cfg,checks",
    [
        (
            OptimConfig(schedule="step", learning_rate=1.0, decay_every=10, decay_factor=0.1),
            {0: 1.0, 9: 1.0, 10: 0.1, 25: 0.01},
        ),
        (
            OptimConfig(schedule="cosine", learning_rate=2.0, total_steps=100, warmup_steps=0),
            {0: 2.0, 50: 1.0, 100: 0.0},
        ),
        (
            OptimConfig(schedule="constant", learning_rate=0.5, warmup_steps=4),
            {0: 0.0, 2: 0.25, 4: 0.5, 100: 0.5},
        ),
    ],
)
def test_schedules(cfg, checks):
    sched = make_schedule(cfg)
    for step, want in checks.items():
        # float32 schedules of values <= 2 (cos, powers of 0.1): a few ulp, ~2e-7.
        assert float(sched(step)) == pytest.approx(want, abs=1e-6)


def test_sgd_weight_decay_on_kernels_only():
    opt = make_optimizer(
        OptimConfig(
            name="sgd", learning_rate=1.0, momentum=0.0, weight_decay=0.1, schedule="constant"
        )
    )
    params = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones((2,))}
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    upd, _ = opt.update(zeros, opt.init(params), params)
    # float32(0.1) * 1: 1.5e-8 relative from 0.1, inside the default rtol 1e-7; bias exact 0.
    np.testing.assert_allclose(upd["kernel"], -0.1 * np.ones((2, 2)))
    np.testing.assert_allclose(upd["bias"], np.zeros(2))
    for name in ("adam", "adamw"):
        make_optimizer(OptimConfig(name=name)).init(params)
    with pytest.raises(ValueError, match="unknown optimizer"):
        make_optimizer(OptimConfig(name="lion"))
