import json

import pytest

from npsr.training.train import TrainConfig, train
from npsr.models.weights import load_model

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)


def tiny_cfg(tmp_path, out, cache):
    return TrainConfig(out=str(tmp_path / out), cache=str(cache), shapes=3, walled=0, val_shapes=1, steps=4, batch=2, resolution=32,
                       val_every=2, ckpt_every=1, max_points=3000, workers=1, threads=1, surface_points=4000).override(
        ["model.width=4", "model.modes=3", "model.proj_hidden=4"])


def losses(path):
    return [json.loads(l)["loss"] for l in (path / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, train_cache):
    tmp = tmp_path_factory.mktemp("train")
    whole = tiny_cfg(tmp, "whole", train_cache)
    train(whole)
    split = tiny_cfg(tmp, "split", train_cache)
    train(split, stop_at=2)       # interrupted after step 2
    train(split)                  # resumed
    return tmp


def test_resume_continues_the_same_run(runs):
    a, b = losses(runs / "whole"), losses(runs / "split")
    assert len(a) == len(b) == 4
    assert a == pytest.approx(b, rel=1e-5, abs=1e-7)


def test_training_writes_weights_config_and_validation(runs):
    model = load_model(runs / "whole" / "model.safetensors")
    assert model.cfg.width == 4
    rows = [json.loads(l) for l in (runs / "whole" / "log.jsonl").read_text().splitlines()]
    assert "val_cd_32" in rows[1] and "val_f_32" in rows[1] and rows[-1]["samples_per_s"] > 0
    assert json.loads((runs / "whole" / "ckpt.json").read_text())["step"] == 4


def test_config_overrides_are_checked():
    with pytest.raises(ValueError, match="unknown"):
        TrainConfig().override(["nope=1"])
    assert TrainConfig().override(["model.width=24", "steps=7"]).model.width == 24


def test_fine_tuning_starts_from_the_init_weights(runs, train_cache):
    import torch
    from npsr.errors import NpsrError
    src = runs / "whole" / "model.safetensors"
    # a learning rate of 1e-30 (it must be positive) moves no float32 weight: the run's weights are the init
    # weights, with the new smoothing rule in its config
    cfg = tiny_cfg(runs, "tuned", train_cache).override(
        [f"init={src}", "lr=1e-30", "steps=1", "val_every=1000", "model.sigma=0", "model.sigma_voxels=0.5", "model.sigma_noise=0.75"])
    train(cfg)
    a, b = load_model(src), load_model(runs / "tuned" / "model.safetensors")
    assert b.cfg.sigma_voxels == 0.5 and b.cfg.sigma_noise == 0.75
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(NpsrError, match="width"):
        train(tiny_cfg(runs, "bad", train_cache).override([f"init={src}", "model.width=6"]))


def test_surface_terms_read_the_level_and_the_gradient_at_true_samples():
    """On the ramp of a sphere (0.5 at radius 0.3) read at points of that sphere, the level term is
    near 0 and the normal term near 0 with outward normals and near 2 with inward ones; a field
    shifted by 0.1 reads level 0.01. Gradients reach the prediction."""
    import numpy as np
    import torch
    from npsr.field.grid import grid_centers
    from npsr.training.train import surface_terms
    n = 32
    r = grid_centers(n).norm(dim=-1)
    occ = (0.5 - (r - 0.3) * n / 2).clamp(0, 1)[None].requires_grad_(True)  # a ramp 2 voxels wide
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts, nrm = torch.as_tensor(0.3 * d, dtype=torch.float32)[None], torch.as_tensor(d, dtype=torch.float32)[None]
    level, normal = surface_terms(occ, pts, nrm)
    assert level.item() < 1e-4 and normal.item() < 0.01
    assert surface_terms(occ.detach(), pts, -nrm)[1].item() > 1.98
    # the level term against a plain trilinear read at each point (voxel i's centre at (i + 0.5) / n - 0.5)
    f = (occ.detach() + 0.1)[0].numpy()
    def read(p):
        u = (p + 0.5) * n - 0.5
        i = np.floor(u).astype(int)
        t = u - i
        return sum(f[i[0] + a, i[1] + b, i[2] + c] * (t[0] if a else 1 - t[0]) * (t[1] if b else 1 - t[1])
                   * (t[2] if c else 1 - t[2]) for a in (0, 1) for b in (0, 1) for c in (0, 1))
    slow = np.mean([(read(p) - 0.5) ** 2 for p in pts[0].numpy().astype(np.float64)])
    assert surface_terms(occ.detach() + 0.1, pts, nrm)[0].item() == pytest.approx(slow, rel=1e-4)
    (level + normal).backward()
    assert occ.grad is not None and occ.grad.abs().sum() > 0


def test_surface_loss_trains(tmp_path, train_cache):
    """A run with the two surface terms trains and logs a finite loss that includes them."""
    cfg = tiny_cfg(tmp_path, "surf", train_cache).override(["level_weight=0.1", "normal_weight=0.1", "steps=2",
                                                            "val_every=1000", "surface_samples=256"])
    train(cfg)
    assert len(losses(tmp_path / "surf")) == 2 and all(v > 0 for v in losses(tmp_path / "surf"))


def test_every_shipped_config_is_a_valid_recipe():
    """Each file in configs/ parses into a TrainConfig (unknown keys and out-of-range values are refused)."""
    from pathlib import Path
    files = sorted((Path(__file__).resolve().parent.parent / "configs").glob("*.json"))
    assert files
    for f in files:
        TrainConfig.from_dict(json.loads(f.read_text()))


def test_fine_grid_steps_train_at_the_inference_grid(tmp_path, train_cache):
    """With ``fine_resolution``, every ``fine_every``-th step is a batch of ``fine_batch`` at that grid, drawn
    from the ``fine_shapes`` shapes that have a target there; validation reports both grids."""
    from npsr.training.batches import make_batch
    from npsr.training.config import fine_seeds
    from npsr.training.data import load_records, prepare_generated
    from npsr.synthetic.shapes import WALLED_SEED0
    cfg = tiny_cfg(tmp_path, "fine", train_cache).override(
        ["fine_resolution=40", "fine_every=2", "fine_batch=1", "fine_shapes=2", "steps=4", "val_every=4"])
    assert [cfg.grid(s) for s in range(4)] == [(32, 2), (40, 1), (32, 2), (40, 1)]
    assert fine_seeds(cfg) == [0, 1]
    assert fine_seeds(cfg.override(["walled=3", "fine_shapes=4"])) == [0, 1, WALLED_SEED0, WALLED_SEED0 + 1]
    recs = load_records(prepare_generated(cfg.cache, fine_seeds(cfg), [32, 40, 64], 1, cfg.surface_points))
    _, _, occ, _, _ = make_batch(recs, cfg, 1)
    assert occ.shape == (1, 40, 40, 40)
    train(cfg)
    rows = [json.loads(l) for l in (tmp_path / "fine" / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and "val_cd_32" in rows[-1] and "val_cd_40" in rows[-1]
    with pytest.raises(ValueError, match="fine_resolution"):
        TrainConfig(fine_resolution=44)


def test_the_fine_grid_has_its_own_ramp_width(tmp_path, train_cache):
    """``fine_target_width`` sets the ramp of the fine grid's targets only: its shapes are cached with
    that width, and a fine batch's ramp is wider than the one-voxel ramp of the same shape."""
    from npsr.training.data import load_records, prepare_generated
    from npsr.training.batches import make_batch
    from npsr.training.config import fine_seeds
    cfg = tiny_cfg(tmp_path, "wide", train_cache).override(
        ["fine_resolution=40", "fine_shapes=1", "steps=2", "val_every=100", "fine_target_width=0.1"])
    train(cfg)
    assert list(train_cache.glob("gen_32-40-64*_w0.1_*.npz"))
    wide = load_records(prepare_generated(cfg.cache, fine_seeds(cfg), [32, 40, 64], 1, cfg.surface_points, 0.1))
    sharp = load_records(prepare_generated(cfg.cache, fine_seeds(cfg), [32, 40, 64], 1, cfg.surface_points))
    ramp = lambda occ: int(((occ > 0.05) & (occ < 0.95)).sum())
    assert ramp(make_batch(wide, cfg, 1)[2]) > 2 * ramp(make_batch(sharp, cfg, 1)[2])


def test_real_mesh_validation_keeps_the_best_weights(tmp_path, train_cache):
    """``val_meshes`` names real meshes (a path a line) scored in each ``MESH_VAL`` condition at
    every validation, at the training grid or at ``val_resolution``; the weights of the best
    ``mesh_score`` so far are ``best.safetensors``; a list that names a missing mesh is refused before
    any work."""
    import trimesh
    from npsr.errors import NpsrError
    from npsr.training.validation import MESH_VAL, mesh_score
    trimesh.creation.box((1.0, 0.6, 0.4)).export(tmp_path / "slab.stl")
    trimesh.creation.icosphere(2).export(tmp_path / "ball.stl")
    (tmp_path / "val.txt").write_text("slab.stl\nball.stl\n")
    cfg = tiny_cfg(tmp_path, "meshval", train_cache).override(
        [f"val_meshes={tmp_path / 'val.txt'}", f"mesh_root={tmp_path}", "steps=4", "val_every=2"])
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "meshval" / "log.jsonl").read_text().splitlines()]
    keys = [f"mesh{c}n{nz:g}_cd_32" for c, nz in MESH_VAL]
    assert all(k in rows[1] and 0 < rows[1][k] < 1 for k in keys) and "mesh3000n0.005_cd_32" not in rows[0]
    scores = [mesh_score(r) for r in rows]
    best = [r["step"] for r in rows if r.get("best")]
    assert best and best[0] == 2 and scores[best[-1] - 1] == min(scores)
    assert load_model(tmp_path / "meshval" / "best.safetensors").cfg.width == 4
    at40 = cfg.override(["val_resolution=40", "steps=2", "out=" + str(tmp_path / "meshval40")])
    train(at40)
    row = [json.loads(line) for line in (tmp_path / "meshval40" / "log.jsonl").read_text().splitlines()][-1]
    assert all(0 < row[f"mesh{c}n{nz:g}_cd_40"] < 1 for c, nz in MESH_VAL) and "mesh3000n0.005_cd_32" not in row
    with pytest.raises(ValueError, match="val_resolution"):
        TrainConfig(val_resolution=44)
    from npsr.training.data import read_mesh_list
    assert read_mesh_list(tmp_path / "val.txt", tmp_path) == ["slab.stl", "ball.stl"]
    for text, message in (("# none\n", "names no mesh"), ("gone.stl\n", "gone.stl does not exist")):
        (tmp_path / "bad.txt").write_text(text)
        with pytest.raises(NpsrError, match=message):
            read_mesh_list(tmp_path / "bad.txt", tmp_path)
    with pytest.raises(NpsrError, match="cannot read the validation mesh list"):
        read_mesh_list(tmp_path / "missing.txt")
    bad = cfg.override([f"val_meshes={tmp_path / 'bad.txt'}", "out=" + str(tmp_path / "never")])
    with pytest.raises(NpsrError, match="does not exist"):  # before any shape is prepared or folder made
        train(bad)
    assert not (tmp_path / "never").exists()
