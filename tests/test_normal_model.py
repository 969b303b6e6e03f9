"""The learned normal estimator: its patches, the shipped weights, loading and a tiny training run."""
import json

import numpy as np
import pytest
import torch
import trimesh

from npsr.errors import NpsrError
from npsr.normals.learned import PatchNet, PatchNetConfig, learned_normals, load_normal_model, make_patches
from npsr.normals.estimate import estimate_normals
from npsr.synthetic.sampling import poisson_disk_sample


def _angles(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.einsum("ni,ni->n", a, b)), 0, 1)))


def _noisy_box(noise=0.01, n=3000, seed=0):
    box = trimesh.creation.box((1.0, 0.7, 0.5))
    rng = np.random.default_rng(seed)
    p, truth = poisson_disk_sample(box, n, rng, smooth_normals=False)
    return p + noise * rng.standard_normal(p.shape), truth


def test_patches_are_scaled_and_in_the_pca_frame():
    p, _ = _noisy_box()
    patch, frame = make_patches(p * 7.0 + 3.0, 32, rows=np.arange(50))   # any units, anywhere
    same, _ = make_patches(p, 32, rows=np.arange(50))
    assert patch.shape == (50, 32, 3) and frame.shape == (50, 3, 3)
    np.testing.assert_allclose(np.einsum("mij,mik->mjk", frame, frame), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-9)
    np.testing.assert_allclose(np.sqrt((patch ** 2).sum(axis=2).mean(axis=1)), 1.0, rtol=1e-5)
    assert np.allclose(np.abs(patch), np.abs(same), atol=1e-4)            # axes' signs are arbitrary
    assert (patch[:, 0] == 0).all()                                        # centred on the point itself
    spread = patch.var(axis=1)
    assert (spread[:, 2] <= spread[:, 0] + 1e-6).all()                     # the normal axis is the thinnest


def test_an_untrained_net_returns_the_pca_normal():
    p, _ = _noisy_box()
    torch.manual_seed(0)
    got = learned_normals(PatchNet(PatchNetConfig()).eval(), p)
    assert _angles(got, estimate_normals(p, 32)).max() < 1e-3


def test_the_shipped_estimator_beats_pca_on_a_noisy_box():
    """Edges and noise are where PCA errs; the shipped weights must do better on a shape they never saw."""
    p, truth = _noisy_box(noise=0.01)
    model = load_normal_model()
    mine, pca = _angles(learned_normals(model, p), truth), _angles(estimate_normals(p, 16), truth)
    assert np.median(mine) < 0.8 * np.median(pca)
    assert (mine > 30).mean() < 0.8 * (pca > 30).mean()


def test_turning_the_cloud_turns_the_normals():
    p, _ = _noisy_box()
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(3).random(3))[:3, :3]
    model = load_normal_model()
    a, b = learned_normals(model, p) @ rot.T, learned_normals(model, p @ rot.T)
    assert np.median(_angles(a, b)) < 2.0


def test_oriented_normals_take_the_learned_directions_with_their_signs():
    from npsr.normals.orientation import oriented_normals
    p, truth = _noisy_box()
    learned = oriented_normals(p, 16)
    pca = oriented_normals(p, 16, estimator="pca")
    assert np.median(_angles(learned, truth)) < np.median(_angles(pca, truth))
    assert (np.einsum("ni,ni->n", learned, truth) > 0).mean() > 0.98
    with pytest.raises(NpsrError, match="estimator"):
        oriented_normals(p, 16, estimator="magic")
    small = p[:20]   # fewer points than a patch: the oriented PCA normals are kept
    assert np.allclose(oriented_normals(small, 8), oriented_normals(small, 8, estimator="pca"))


def test_bad_weights_files_are_refused(tmp_path):
    from safetensors.torch import save_file
    with pytest.raises(NpsrError, match="not found"):
        load_normal_model(tmp_path / "none.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(NpsrError, match="not a valid safetensors"):
        load_normal_model(junk)
    model = PatchNet(PatchNetConfig(width=8, head=16))
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    plain = tmp_path / "plain.safetensors"
    save_file(sd, str(plain))
    with pytest.raises(NpsrError, match="npsr_normals"):
        load_normal_model(plain)
    wrong = tmp_path / "wrong.safetensors"
    save_file(sd, str(wrong), {"npsr_normals": json.dumps({"model": {"k": 32, "width": 16, "head": 16}})})
    with pytest.raises(NpsrError, match="do not match"):
        load_normal_model(wrong)
    bad = tmp_path / "bad.safetensors"
    save_file(sd, str(bad), {"npsr_normals": json.dumps({"model": {"k": 3, "width": 8, "head": 16}})})
    with pytest.raises(NpsrError, match="k must be"):
        load_normal_model(bad)


@pytest.mark.slow
def test_a_tiny_training_run_writes_a_loadable_model(tmp_path):
    from npsr.training.normals import NormalTrainConfig, train
    cfg = NormalTrainConfig(out=str(tmp_path / "run"), cache=str(tmp_path / "cache"), shapes=2, walled=1, val_shapes=2,
                            clouds=1, patches=200, points_min=600, points_max=800, steps=40, batch=64, workers=1,
                            threads=1, model=PatchNetConfig(width=8, head=16))
    path = train(cfg)
    model = load_normal_model(path)
    assert model.cfg == cfg.model
    meta = json.loads(__import__("npsr.common.tensorfile", fromlist=["read_metadata"]).read_metadata(path)["npsr_normals"])
    assert meta["recipe"]["shapes"] == 2 and meta["val"]["loss"] <= 1
    assert len(list((tmp_path / "cache").glob("normals_*.safetensors"))) == 2    # the patches are kept ...
    assert train(cfg) == path                                                      # ... and read back


@pytest.mark.parametrize("args, message", [
    (["--set", "noise_min=0.2", "--set", "noise_max=0.1"], "noise_min"),
    (["--set", "steps=0"], "steps must be"),
    (["--set", "steps=x"], "steps must be"),
    (["--set", "shapes=20000"], "shapes must be"),
    (["--set", "model=3"], "unknown key"),
    (["--width", "3"], "width must be"),
    (["--head", "33"], "head must be even"),
])
def test_bad_training_options_exit_2_before_any_work(tmp_path, capsys, args, message):
    from npsr.training.normals import main
    with pytest.raises(SystemExit) as e:
        main(["--out", str(tmp_path / "run"), *args])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_cli_takes_the_estimator(tmp_path, capsys):
    """`--estimator learned` (the default) and `pca` reconstruct x y z through the CLI; a bad name exits 2."""
    from npsr.cli import main
    p, _ = _noisy_box(noise=0.005, n=2000)
    src = tmp_path / "box.xyz"
    np.savetxt(src, p)
    scores = {}
    for est in ("learned", "pca"):
        out = tmp_path / f"{est}.ply"
        assert main(["reconstruct", str(src), "-o", str(out), "--estimate-normals", "--estimator", est,
                     "--resolution", "64", "--method", "dpsr"]) == 0
        mesh = trimesh.load(out)
        assert mesh.is_watertight
        scores[est] = abs(mesh.volume - 0.35) / 0.35       # the box is 1 x 0.7 x 0.5
    assert max(scores.values()) < 0.15
    capsys.readouterr()
    assert main(["reconstruct", str(src), "-o", str(tmp_path / "x.ply"), "--estimate-normals", "--estimator", "magic"]) == 2
    err = capsys.readouterr().err
    assert "--estimator" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.ply").exists()


def test_the_training_defaults_are_the_shipped_recipe():
    """`python -m npsr.training.normals` with no --set retrains the shipped weights' recipe."""
    from dataclasses import asdict
    from npsr.training.normals import NormalTrainConfig
    from npsr.normals.learned import SHIPPED
    from npsr.common.tensorfile import read_metadata
    from importlib import resources
    meta = json.loads(read_metadata(resources.files("npsr") / "weights" / SHIPPED)["npsr_normals"])
    run = ("workers", "threads")
    recipe = {k: v for k, v in meta["recipe"].items() if k not in run}
    defaults = {k: v for k, v in asdict(NormalTrainConfig()).items() if k not in run + ("out", "cache")}
    assert recipe == defaults
