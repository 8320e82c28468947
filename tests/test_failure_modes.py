"""The flights' failure modes (issue 17): declared shares, close passes, exposure steps, shake."""

import numpy as np
import pytest

from introspect_jax.world import EffectsConfig, simulate_sequence
from introspect_jax.world.flight import ALL_EVENTS, FlightConfig, generate_flight
from introspect_jax.world.forest import (
    ForestConfig,
    add_trees,
    clear_around_path,
    generate_forest,
    point_segment_distance,
)
from introspect_jax.world.simulate import per_frame_meta, plan_sequence

CFG = FlightConfig(events=ALL_EVENTS)


def _flight(n, seed, cfg=CFG):
    forest = generate_forest(
        ForestConfig.preset("summer"), np.random.default_rng(seed), half_size=0.075 * n + 45
    )
    return forest, generate_flight(forest, cfg, n, np.random.default_rng(100 + seed))


def test_declared_shares_are_met_on_a_long_flight_and_deterministic():
    shares = CFG.shares()
    assert sum(shares.values()) == pytest.approx(1.0)
    assert shares["cruise"] == pytest.approx(0.55) and shares["exposure"] == pytest.approx(0.075)
    n = 3000
    _, fl = _flight(n, 1)
    labels = np.array(fl.labels)
    assert len(labels) == n
    # One segment: the longest a mode draws (open ground: 4 s = 80 frames).
    seg = 80 + 1
    for mode in ALL_EVENTS:
        got = (labels == mode).sum()
        if mode == "close_pass":  # a pass whose trunk cannot be placed is relabelled cruise
            assert shares[mode] * n - 2 * seg <= got <= shares[mode] * n + seg, mode
        else:
            assert abs(got - shares[mode] * n) <= seg, mode
    _, again = _flight(n, 1)
    assert again.labels == fl.labels
    np.testing.assert_array_equal(again.T_w_c, fl.T_w_c)
    calm = generate_flight(
        generate_forest(ForestConfig(), np.random.default_rng(0), half_size=40.0),
        FlightConfig(events=()),
        200,
        np.random.default_rng(0),
    )
    assert set(calm.labels) == {"cruise"}


def test_close_pass_passes_a_trunk_close_and_stays_collision_free():
    cfg = FlightConfig(events=("close_pass",), event_share=0.4)
    forest, fl = _flight(400, 3, cfg)
    labels = np.array(fl.labels)
    assert len(fl.close_trunks) >= 2 and (labels == "close_pass").any()
    world = add_trees(forest, fl.close_trunks)
    p = fl.T_w_c[:, :3, 3]
    cleared, _, _ = clear_around_path(world, p, fl.clear_radius)
    # The clearing keeps every close-pass trunk.
    K = len(fl.close_trunks)
    np.testing.assert_allclose(cleared.trunk_base[-K:, :2], fl.close_trunks[:, :2], atol=1e-4)
    d = point_segment_distance(
        p,
        cleared.trunk_base.astype(float),
        cleared.trunk_axis.astype(float),
        cleared.trunk_height.astype(float),
    ) - cleared.trunk_radius[None].astype(float)
    assert d.min() >= cfg.clearance_m - 1e-6  # collision-free
    lo, hi = cfg.close_pass_m
    k = cleared.num_trees - K
    near = d[:, k:]  # the close-pass trunks are the last ones
    for j in range(near.shape[1]):
        i = int(np.argmin(near[:, j]))
        assert labels[i] == "close_pass"
        assert lo - 1e-3 <= near[i, j] <= hi + 1e-3


def test_shake_has_fast_rotation_and_blur():
    cfg = FlightConfig(events=("shake",), event_share=0.5, lead_in_s=1.0)
    plan = plan_sequence(seed=2, num_frames=120, image_size=(320, 240), flight=cfg, stereo=False)
    z = np.zeros(120)
    meta = per_frame_meta(plan, z + 1, z + 0.2, z, z)
    labels = np.array(meta["segments"])
    ang, blur = np.array(meta["angular_speed_dps"]), np.array(meta["blur_px"])
    shake, cruise = labels == "shake", labels == "cruise"
    assert shake.sum() >= 20
    assert np.median(ang[shake]) > 100 and np.median(ang[cruise]) < 30
    assert np.median(blur[shake]) > 4 * max(np.median(blur[cruise]), 0.5)
    assert np.median(blur[shake]) > 5.0  # pixels at 320 px over the 20 ms shutter


def test_exposure_step_overexposes_then_recovers():
    cfg = FlightConfig(events=("exposure",), event_share=0.5, lead_in_s=0.5, exposure_s=(2.0, 2.0))
    s = simulate_sequence(
        seed=4,
        num_frames=60,
        image_size=(64, 48),
        effects=EffectsConfig(),
        flight=cfg,
        stereo=False,
    )
    labels = np.array(s.meta["segments"])
    scale = np.array(s.meta["radiance_scale"])
    over = np.array(s.meta["overexposed_fraction"])
    ev = np.flatnonzero(labels == "exposure")
    assert len(ev) == 40
    i0 = ev[0]
    assert scale[i0] >= 4.0 and scale[: max(i0, 1)].max() == 1.0
    bright = np.flatnonzero(scale > 1.0)
    assert over[i0 : i0 + 2].mean() > 0.3  # over-exposed when the sun comes out
    assert over[bright[-3:]].mean() < 0.5 * over[i0 : i0 + 2].mean()  # the gain catches up
    assert over[:i0].max() < 0.1
