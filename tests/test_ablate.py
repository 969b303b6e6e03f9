"""npsr ablate at toy scale: every variant trains, is scored, and lands in the table (on the 3 shapes
of the shared training cache: no thin-walled parts, which would be made afresh)."""
from npsr.training.ablate import matched_conv, run_ablations
from npsr.models.fno import FNO3d, FNOConfig
import pytest

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)


def test_conv3d_variant_matches_the_parameter_count():
    cfg = FNOConfig(width=8, modes=4, proj_hidden=16)
    n = sum(p.numel() for p in FNO3d(cfg).parameters())
    conv = matched_conv(cfg)
    k = sum(p.numel() for p in FNO3d(conv).parameters())
    assert conv.block == "conv3d" and abs(k - n) / n < 0.1


def test_ablations_train_score_and_tabulate(tmp_path, train_cache):
    md = run_ablations(tmp_path / "abl", steps=2, cache=str(train_cache),
                       overrides=["shapes=3", "walled=0", "val_shapes=1", "surface_points=4000", "max_points=3000", "threads=1",
                                  "workers=1", "model.width=4"])
    text = md.read_text()
    for name in ("base", "normals_input", "sigma_1_64", "sigma_4_64", "conv3d"):
        assert f"| {name} |" in text
    assert "| otsu |" in text and "| iso |" in text and "| mean |" in text
    assert (tmp_path / "abl" / "conv3d" / "model.safetensors").exists()
