"""The examples run, and do what they say."""
import importlib.util
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fitting_through_the_differentiable_occupancy_approaches_the_target():
    _, p, n, losses, start, end = _load("fit_occupancy").fit(points=500, resolution=32, steps=15, lr=0.02)
    assert losses[-1] < 0.5 * losses[0]
    assert end > start + 0.15
