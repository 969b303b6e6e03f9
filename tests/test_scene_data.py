"""Training windows of scanned streets and rooms (npsr.training.scene_data) and training on them."""
import pytest
import json

import numpy as np
import torch

from npsr.models.features import smoothing
from npsr.field.rasterize import sample_grid
from npsr.synthetic.scans import scan_room
from npsr.training.scene_data import scene_windows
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


@pytest.mark.slow
def test_scene_windows_put_the_scan_on_the_boundary_of_their_occupancy():
    """The points and the target share one frame: the target read at the scan points is on its
    ramp, about half, while a window's voxels are mostly all in or all out (streets and rooms)."""
    recs = scene_windows(5, 0.3, 16, 2, lambda q: smoothing(q, 16, 0.0, 0.5))
    recs += scene_windows(5, 0.1, 16, 2, lambda q: smoothing(q, 16, 0.0, 0.5), "room")
    assert len(recs) == 4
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
                                 "rooms": 1, "room_voxel_size": 0.2, "scene_windows": 2, "val_shapes": 1, "steps": 2, "batch": 2, "resolution": 16,
                                 "voxel_size": 0.6, "val_every": 2, "threads": 1, "workers": 1,
                                 "model": {"width": 4, "modes": 3, "proj_hidden": 4}})
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert 0.0 <= rows[-1]["val_iou"] <= 1.0 and rows[-1]["val_mse"] > 0
    assert {"val_iou_street", "val_iou_room"} <= set(rows[-1])
    assert sorted(p.name[:5] for p in (tmp_path / "cache").glob("*.npz")) == ["room_", "room_", "scene", "scene"]
