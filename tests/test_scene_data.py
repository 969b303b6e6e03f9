"""Training windows of scanned streets (npsr.scene_data) and training on them."""
import json

import numpy as np
import torch

from npsr.features import smoothing
from npsr.rasterize import sample_grid
from npsr.scene_data import scene_windows
from npsr.worlds import city_block


def test_a_cropped_world_has_the_same_inside_within_its_box():
    world = city_block(3, 40.0)
    lo, hi = np.array([-5.0, 2.0, -1.0]), np.array([4.6, 11.6, 8.6])
    q = np.random.default_rng(0).uniform(lo, hi, (50000, 3))
    part = world.crop(lo, hi)
    assert len(part.boxes) < len(world.boxes)
    assert (part.inside(q) == world.inside(q)).all()


def test_scene_windows_put_the_scan_on_the_boundary_of_their_occupancy():
    """The points and the target share one frame: the target read at the scan points is on its
    ramp, about half, while a window's voxels are mostly all in or all out."""
    recs = scene_windows(5, 0.3, 16, 2, lambda q: smoothing(q, 16, 0.0, 0.5))
    assert len(recs) == 2
    for r in recs:
        assert r["occ"].shape == (16, 16, 16) and r["occ"].dtype == np.uint8
        assert r["points"].shape == r["normals"].shape and (np.abs(r["points"]) < 0.5).all()
        assert np.allclose(np.linalg.norm(r["normals"], axis=1), 1, atol=1e-4)
        assert float(r["sigma"]) == 0.5 / 16
        occ = torch.as_tensor(r["occ"], dtype=torch.float32)[None] / 255
        at = sample_grid(occ, torch.as_tensor(r["points"])[None])[0].numpy()
        assert 0.25 < np.median(at) < 0.75
        assert ((r["occ"] == 0) | (r["occ"] == 255)).mean() > 0.5


def test_training_on_scene_windows_runs_and_validates(tmp_path):
    from npsr.train import TrainConfig, train
    cfg = TrainConfig.from_dict({"out": str(tmp_path / "run"), "cache": str(tmp_path / "cache"), "scenes": 1,
                                 "scene_windows": 2, "val_shapes": 1, "steps": 2, "batch": 2, "resolution": 16,
                                 "voxel_size": 0.6, "val_every": 2, "threads": 1, "workers": 1,
                                 "model": {"width": 4, "modes": 3, "proj_hidden": 4}})
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert 0.0 <= rows[-1]["val_iou"] <= 1.0 and rows[-1]["val_mse"] > 0
