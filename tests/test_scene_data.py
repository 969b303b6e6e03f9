"""Training windows of scanned streets, rooms and frames (npsr.training.scene_data) and training on them."""
import pytest
import json

import numpy as np
import torch

from npsr.models.features import smoothing
from npsr.field.rasterize import sample_grid
from npsr.synthetic.scans import FRAME_BEAMS, scan_frame, scan_room, scan_street_frame
from npsr.training.scene_data import scene_windows, window_centres
from npsr.synthetic.worlds import city_block


def test_a_cropped_world_has_the_same_inside_within_its_box():
    world = city_block(3, 40.0)
    lo, hi = np.array([-5.0, 2.0, -1.0]), np.array([4.6, 11.6, 8.6])
    q = np.random.default_rng(0).uniform(lo, hi, (50000, 3))
    part = world.crop(lo, hi)
    assert len(part.boxes) < len(world.boxes)
    assert (part.inside(q) == world.inside(q)).all()


def test_a_room_is_scanned_from_its_air_onto_its_solids():
    """Every sensor stands in the air inside the room; the points lie on the solids' surface (a
    step back along the ray is air, a step on is mostly solid), and the scan sees the room all
    round: floor, ceiling and the four walls."""
    world, points, sensors = scan_room(7)
    assert points.shape == sensors.shape and len(points) > 20000
    assert not world.inside(np.unique(sensors, axis=0)).any()
    lo, hi = world.bounds[0] + 1, world.bounds[1] - [1, 1, 0.5]            # the room's inner box
    assert ((sensors > lo) & (sensors < hi)).all()
    ray = (points - sensors) / np.linalg.norm(points - sensors, axis=1, keepdims=True)
    assert world.inside(points - 0.05 * ray).mean() < 0.02 and world.inside(points + 0.05 * ray).mean() > 0.9
    near = lambda axis, v: (np.abs(points[:, axis] - v) < 0.1).mean()
    assert min(near(2, 0.0), near(2, hi[2]), near(0, lo[0]), near(0, hi[0]), near(1, lo[1]), near(1, hi[1])) > 0.01


def test_a_training_frame_is_one_street_frame_of_a_beam_count_drawn_by_its_seed():
    beams = {FRAME_BEAMS[int(np.random.default_rng([s, 13]).integers(len(FRAME_BEAMS)))] for s in range(12)}
    assert beams == set(FRAME_BEAMS)
    _, p, s = scan_frame(4)                       # seed 4 draws 16 beams
    _, q, _ = scan_street_frame(4, 16)
    assert np.array_equal(p, q) and len(np.unique(s, axis=0)) == 1


def test_frame_windows_are_centred_evenly_over_the_area_not_the_points():
    """Most of a frame's points lie near its sensor; its windows' centres, one per occupied voxel,
    lie past 15 m much more often than the points do, while the other kinds centre on the points."""
    _, p, s = scan_frame(4)
    g = p / 0.2
    centres = window_centres(g, "frame")
    assert len(centres) == len(np.unique(np.floor(g), axis=0)) < len(g) / 2
    assert (np.abs(centres - np.floor(centres) - 0.5) < 1e-9).all()
    far = lambda q: (np.linalg.norm(q - s[0] / 0.2, axis=1) > 75).mean()      # beyond 15 m
    assert far(centres) > 1.5 * far(g) > 0.1
    assert window_centres(g, "street") is g


@pytest.mark.slow
def test_scene_windows_put_the_scan_on_the_boundary_of_their_occupancy():
    """The points and the target share one frame: the target read at the scan points is on its
    ramp, about half, while a window's voxels are mostly all in or all out (streets and rooms)."""
    recs = scene_windows(5, 0.3, 16, 2, lambda q: smoothing(q, 16, 0.0, 0.5))
    recs += scene_windows(5, 0.1, 16, 2, lambda q: smoothing(q, 16, 0.0, 0.5), "room")
    recs += scene_windows(4, 0.4, 16, 2, lambda q: smoothing(q, 16, 0.0, 0.5), "frame")
    assert len(recs) == 6
    for r in recs:
        assert r["occ"].shape == (16, 16, 16) and r["occ"].dtype == np.uint8
        assert r["points"].shape == r["normals"].shape and (np.abs(r["points"]) < 0.5).all()
        assert np.allclose(np.linalg.norm(r["normals"], axis=1), 1, atol=1e-4)
        assert float(r["sigma"]) == 0.5 / 16
        occ = torch.as_tensor(r["occ"], dtype=torch.float32)[None] / 255
        at = sample_grid(occ, torch.as_tensor(r["points"])[None])[0].numpy()
        assert 0.25 < np.median(at) < 0.75
        assert ((r["occ"] == 0) | (r["occ"] == 255)).mean() > 0.5


@pytest.mark.slow
def test_training_on_scene_windows_runs_and_validates(tmp_path):
    from npsr.training.train import TrainConfig, train
    cfg = TrainConfig.from_dict({"out": str(tmp_path / "run"), "cache": str(tmp_path / "cache"), "scenes": 1,
                                 "rooms": 1, "room_voxel_size": 0.2,
                                 "frames": 1, "frame_voxel_size": 0.8, "scene_windows": 2, "val_shapes": 1, "steps": 2, "batch": 2, "resolution": 16,
                                 "voxel_size": 0.6, "val_every": 2, "threads": 1, "workers": 1,
                                 "model": {"width": 4, "modes": 3, "proj_hidden": 4}})
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert 0.0 <= rows[-1]["val_iou"] <= 1.0 and rows[-1]["val_mse"] > 0
    assert {"val_iou_street", "val_iou_room", "val_iou_frame"} <= set(rows[-1])
    assert sorted(p.name[:5] for p in (tmp_path / "cache").glob("*.npz")) == ["frame", "frame", "room_", "room_", "scene", "scene"]
