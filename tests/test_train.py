import json

import pytest

from npsr.training.train import TrainConfig, train
from npsr.models.weights import load_model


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


def test_training_meshes_are_drawn_at_their_share(tmp_path, train_cache):
    """``meshes`` lists closed mesh files that batch items are drawn from at ``mesh_share``; the two
    come together, and a run trains on them."""
    import numpy as np
    import trimesh
    from npsr.training.data import load_records, prepare_meshes, read_mesh_list
    from npsr.errors import NpsrError
    from npsr.training.batches import make_batch
    trimesh.creation.box((1.0, 0.6, 0.4)).export(tmp_path / "slab.stl")
    (tmp_path / "list.txt").write_text("# a comment\nslab.stl MIT\n")
    assert read_mesh_list(tmp_path / "list.txt") == [("slab.stl", "MIT")]
    cfg = tiny_cfg(tmp_path, "meshes", train_cache).override(
        [f"meshes={tmp_path / 'list.txt'}", f"mesh_root={tmp_path}", "mesh_share=1.0", "steps=2", "val_every=100"])
    meshes = load_records(prepare_meshes(cfg.cache, cfg.mesh_root, ["slab.stl"], [32, 64], 1, cfg.surface_points))
    shapes = load_records([p for p in sorted(train_cache.glob("gen_32-64_p4000_*.npz"))[:3]])
    occ = make_batch(shapes, cfg, 0, mesh_records=meshes)[2]
    full = 0.8 * 0.48 * 0.32  # the slab's volume in the box frame
    assert np.allclose(occ.mean(dim=(1, 2, 3)).numpy(), full, rtol=0.05)
    none = make_batch(shapes, cfg.override(["meshes=", "mesh_share=0"]), 0, mesh_records=meshes)[2]
    assert not np.allclose(none.mean(dim=(1, 2, 3)).numpy(), full, rtol=0.05)
    train(cfg)
    assert len(losses(tmp_path / "meshes")) == 2
    with pytest.raises(NpsrError, match="go together"):
        cfg.override(["mesh_share=0"])
    for text, message in (("slab.stl\n", "expected 'path licence'"), ("# none\n", "names no mesh"),
                          ("gone.stl MIT\n", "gone.stl does not exist")):
        (tmp_path / "bad.txt").write_text(text)
        with pytest.raises(NpsrError, match=message):
            read_mesh_list(tmp_path / "bad.txt", tmp_path)
    with pytest.raises(NpsrError, match="cannot read the training mesh list"):
        read_mesh_list(tmp_path / "missing.txt")
    bad = cfg.override([f"meshes={tmp_path / 'bad.txt'}", "out=" + str(tmp_path / "never")])
    with pytest.raises(NpsrError, match="does not exist"):  # before any shape is prepared or folder made
        train(bad)
    assert not (tmp_path / "never").exists()


def test_gross_errors_add_outliers_and_a_flipped_patch(tmp_path, train_cache):
    """``outlier_max`` moves up to that share of a sample's points to random places inside the grid's
    box, on half the samples; ``flip_patch_prob`` flips the normals inside one ball. Both off, the
    batches are exactly those of the recipe without them."""
    import numpy as np
    import torch
    from npsr.training.data import load_records
    from npsr.errors import NpsrError
    from npsr.training.batches import FLIP_PATCH_RADIUS, OUTLIER_BOX, gross_errors, make_batch
    shapes = load_records([p for p in sorted(train_cache.glob("gen_32-64_p4000_*.npz"))[:3]])
    cfg = tiny_cfg(tmp_path, "gross", train_cache).override(["batch=4"])
    off = make_batch(shapes, cfg, 3)
    again = make_batch(shapes, cfg.override(["outlier_max=0", "flip_patch_prob=0"]), 3)
    same = lambda a, b: all(torch.equal(x, y) for x, y in zip(a, b)) and len(a) == len(b)
    assert all(same(a, b) for a, b in zip(off[:2], again[:2])) and torch.equal(off[2], again[2])
    on = make_batch(shapes, cfg.override(["outlier_max=0.05", "flip_patch_prob=1"]), 3)
    assert torch.equal(off[2], on[2])                        # the same shapes and targets
    assert not same(off[1], on[1])

    rec = shapes[0]
    p, n = rec["points"][:3000], rec["normals"][:3000]
    extent = cfg.model.extent
    moved, flips = [], []
    for seed in range(40):
        q, m = gross_errors(p, n, cfg.override(["outlier_max=0.05", "flip_patch_prob=1"]), np.random.default_rng(seed))
        out = np.abs(q - p).sum(axis=1) > 0
        assert np.abs(q).max() <= max(np.abs(p).max(), OUTLIER_BOX * extent) and np.allclose(np.linalg.norm(m, axis=1), 1)
        flip = ~out & (np.einsum("ni,ni->n", m, n) < 0)
        if flip.any():  # one ball: every flipped point within twice the largest radius of each other
            span = np.linalg.norm(p[flip][:, None] - p[flip][None], axis=-1).max()
            assert span <= 2 * FLIP_PATCH_RADIUS[1] * extent
        moved.append(out.mean()), flips.append(flip.mean())
    moved = np.array(moved)
    assert moved.max() <= 0.05 + 1e-9 and 10 <= (moved > 0).sum() <= 30   # about half the samples
    assert (np.array(flips) > 0).mean() > 0.9
    for bad in ("outlier_max=0.6", "flip_patch_prob=1.5", "outlier_max=-0.1"):
        with pytest.raises(NpsrError):
            cfg.override([bad])


def test_heavy_noise_draws_above_the_noise_range(tmp_path, train_cache, monkeypatch):
    """``heavy_noise_prob`` gives that share of the noisy samples a noise std drawn from
    (``noise_max``, ``heavy_noise_max``); at 0 the batches are exactly those of the recipe without it."""
    import torch
    import npsr.training.batches as T
    from npsr.training.data import load_records
    from npsr.errors import NpsrError
    shapes = load_records([p for p in sorted(train_cache.glob("gen_32-64_p4000_*.npz"))[:3]])
    cfg = tiny_cfg(tmp_path, "heavy", train_cache).override(["batch=4", "clean_prob=0"])
    same = lambda a, b: all(torch.equal(x, y) for x, y in zip(a, b)) and len(a) == len(b)
    off, again = T.make_batch(shapes, cfg, 3), T.make_batch(shapes, cfg.override(["heavy_noise_prob=0"]), 3)
    assert all(same(a, b) for a, b in zip(off[:2], again[:2]))
    seen = []
    real = T.corrupt
    monkeypatch.setattr(T, "corrupt", lambda p, n, rng, count, noise, nnoise: seen.append(noise) or real(p, n, rng, count, noise, nnoise))
    extent = cfg.model.extent
    for prob, lo, hi in ((0.0, 0.0, cfg.noise_max), (1.0, cfg.noise_max, 0.05)):
        seen.clear()
        for step in range(5):
            T.make_batch(shapes, cfg.override([f"heavy_noise_prob={prob}", "heavy_noise_max=0.05"]), step)
        assert len(seen) == 20 and all(lo * extent <= s <= hi * extent for s in seen)
    seen.clear()
    for step in range(10):
        T.make_batch(shapes, cfg.override(["heavy_noise_prob=0.5"]), step)
    heavy = sum(s > cfg.noise_max * extent for s in seen)
    assert 8 <= heavy <= 32                                   # about half of the 40
    with pytest.raises(NpsrError, match="heavy_noise_max"):
        cfg.override(["heavy_noise_prob=0.5", "heavy_noise_max=0.01"])


def test_holes_and_uneven_density_thin_each_cloud(tmp_path, train_cache):
    """``occlusion_prob`` keeps the points seen from 1-4 sensors and ``uneven_prob`` thins a cloud
    along a direction; each item keeps its own count, the targets stay the whole shapes, and with
    both off the batches are exactly as before."""
    import numpy as np
    import torch
    from npsr.training.data import load_records
    from npsr.training.batches import make_batch
    shapes = load_records([p for p in sorted(train_cache.glob("gen_32-64_p4000_*.npz"))[:3]])
    cfg = tiny_cfg(tmp_path, "cover", train_cache).override(["batch=4"])
    off = make_batch(shapes, cfg, 5)
    again = make_batch(shapes, cfg.override(["occlusion_prob=0", "uneven_prob=0"]), 5)
    assert all(torch.equal(x, y) for a, b in zip(off[:2], again[:2]) for x, y in zip(a, b)) and torch.equal(off[2], again[2])
    for fields in (["occlusion_prob=1"], ["uneven_prob=1"]):
        on = make_batch(shapes, cfg.override(fields), 5)
        assert torch.equal(off[2], on[2])
        kept = np.array([len(q) for q in on[0]]) / np.array([len(q) for q in off[0]])
        assert ((kept > 0.1) & (kept < 0.95)).all(), (fields, kept)
        for q, m in zip(on[0], on[1]):  # what is kept is a subset of the clean cloud's points, normals with them
            assert len(q) == len(m)
    cfg2 = cfg.override(["occlusion_prob=0.5", "uneven_prob=0.5", "steps=2", "val_every=100"])
    train(cfg2)  # clouds of different sizes in one batch train
    assert len(losses(tmp_path / "cover")) == 2


def test_real_mesh_validation_keeps_the_best_weights(tmp_path, train_cache):
    """``val_meshes`` names real meshes (a path a line) scored in each ``MESH_VAL`` condition at
    every validation, at the training grid or at ``val_resolution``; the weights of the best
    ``mesh_score`` so far are ``best.safetensors``, and a training mesh may not be a validation mesh."""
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
    (tmp_path / "train.txt").write_text("slab.stl MIT\n")
    both = cfg.override([f"meshes={tmp_path / 'train.txt'}", "mesh_share=0.5", "out=" + str(tmp_path / "never")])
    with pytest.raises(NpsrError, match="never validate on a training mesh"):
        train(both)
    assert not (tmp_path / "never").exists()
