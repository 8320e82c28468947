"""Data collection by flying the closed loop: segments cut at the pilot's resets, written as
sequences with their ground truth, resumable."""

import numpy as np
import pytest
import test_flight  # noqa: I001 (the tests folder: its worlds and the blind perception)

from introspect_jax.data.formats import read_sequence
from introspect_jax.sim import collect as C

CFG = test_flight.CFG


def test_segments_are_cut_after_each_intervention():
    assert C.segments(10, []) == [range(0, 10)]
    assert C.segments(10, [3, 7]) == [range(0, 4), range(4, 8), range(8, 10)]
    assert C.segments(10, [9]) == [range(0, 10)]


def test_a_flight_into_a_trunk_is_written_as_segments_with_ground_truth(tmp_path, monkeypatch):
    import json

    world = test_flight._world([(5.0, 0.0)])
    n = 75
    loop = CFG.replace(duration_s=n / CFG.fps)
    entries = C.collect_flights(
        tmp_path, [world], loop, "exact", perception=test_flight.Blind(), min_frames=5,
        settings={"test": 1},
    )  # fmt: skip
    flight = json.loads((tmp_path / "fly_000_test_s0.flight.json").read_text())
    cuts = [i["frame"] for i in flight["interventions"]]
    # The blind vehicle flies into the trunk: the pilot's first reset ends the first segment.
    assert flight["frames"] == n and cuts and len(entries) == len(C.segments(n, cuts))
    assert entries[0]["ends_in_intervention"] and entries[0]["frames"] == cuts[0] + 1
    assert entries[1]["first_frame"] == cuts[0] + 1
    max_step = CFG.planner.control.max_speed / CFG.fps
    for j, e in enumerate(entries):
        seq = read_sequence(tmp_path / e["name"])
        assert len(seq) == e["frames"] and seq.meta["source"] == "closed_loop"
        p = seq.poses[:, :3, 3]
        # Within a segment the vehicle moves as it can fly (<= max_speed / fps a frame, float32
        # states written as TUM text: ~1e-6 m); across a cut the pilot put it back behind.
        assert np.linalg.norm(np.diff(p, axis=0), axis=-1).max() <= max_step + 1e-4
        if j:  # where the pilot handed back (the record keeps millimetres)
            np.testing.assert_allclose(p[0], flight["interventions"][j - 1]["reset_to"], atol=1e-3)
        # Ground truth beside the frames: exact depth and the frame's own SGBM stereo depth.
        rgb, d, sd = seq.rgb(0), seq.depth(0), seq.stereo_depth(0)
        assert rgb.shape == (CFG.image_size[1], CFG.image_size[0], 3)
        assert d is not None and sd is not None and (d > 0).any()
        assert len(seq.meta["flight_mode"]) == e["frames"]
    first = read_sequence(tmp_path / entries[0]["name"])
    assert min(first.meta["close_obstacle_m"]) < 1.5  # the approach to the trunk is in it

    # A second call keeps the flight (nothing is flown again); other settings fly it again.
    def flew(*a, **k):
        raise RuntimeError("flew again")

    monkeypatch.setattr(C, "fly_flights", flew)
    again = C.collect_flights(tmp_path, [world], loop, "exact", perception=test_flight.Blind(),
                              min_frames=5, settings={"test": 1})  # fmt: skip
    assert again == entries
    with pytest.raises(RuntimeError, match="flew again"):
        C.collect_flights(tmp_path, [world], loop, "exact", perception=test_flight.Blind(),
                          min_frames=5, settings={"test": 2})  # fmt: skip


def test_collect_config_names_bad_values():
    with pytest.raises(ValueError, match="condition"):
        C.CollectConfig(condition="lidar")
    with pytest.raises(ValueError, match="presets"):
        C.CollectConfig(presets=("jungle",))
