"""The shipped weights change only on purpose: every weights file in the repository is one of the three shipped
models, and each matches the checksum in npsr/weights/SHA256SUMS, which a change of model updates beside its card
(docs/design.md, "Shipped weights"). Candidate weights live in runs/, which git ignores."""
import hashlib
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
WEIGHTS = ROOT / "npsr" / "weights"
SUFFIXES = (".safetensors", ".pt", ".pth", ".ckpt", ".bin")


def _sums() -> dict[str, str]:
    rows = [line.split() for line in (WEIGHTS / "SHA256SUMS").read_text().splitlines() if line.strip()]
    return {name: digest for digest, name in rows}


def test_the_checksums_name_the_three_shipped_models():
    assert sorted(_sums()) == ["default.safetensors", "normals.safetensors", "scene.safetensors"]


@pytest.mark.parametrize("name", ["default.safetensors", "normals.safetensors", "scene.safetensors"])
def test_each_shipped_file_matches_its_checksum(name):
    digest = hashlib.sha256((WEIGHTS / name).read_bytes()).hexdigest()
    assert digest == _sums()[name], f"{name} changed: a new shipped model updates SHA256SUMS and its card together"


def test_no_other_weights_are_tracked():
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    tracked = [f for f in files if f.endswith(SUFFIXES) and not f.startswith("tests/data/")]
    assert sorted(tracked) == sorted(f"npsr/weights/{n}" for n in _sums())
