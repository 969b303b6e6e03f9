"""The window plan's counting helpers (npsr.scenes.windows) against slow references."""
import itertools

import numpy as np
import pytest

import npsr.scenes.windows as windows
from npsr.scenes.windows import densest_window, unique_cells


def _densest_reference(g, stride, half, window):
    """Count every window that each point lies in, one point at a time."""
    counts = {}
    for q in g:
        for b in itertools.product(*[range(int(np.floor((x - window + half) / stride)) - 1, int(np.floor((x + half) / stride)) + 2)
                                     for x in q]):
            lo = np.array(b) * stride - half
            if ((q >= lo) & (q < lo + window)).all():
                counts[b] = counts.get(b, 0) + 1
    return max(counts.values(), default=0)


@pytest.mark.parametrize("histogram", [True, False])
@pytest.mark.parametrize("window,overlap", [(16, 4), (24, 8), (96, 32), (32, 2)])
def test_densest_window_counts_as_the_reference(window, overlap, histogram, monkeypatch):
    if not histogram:
        monkeypatch.setattr(windows, "HISTOGRAM_CELLS", 0)   # the chunked way
        monkeypatch.setattr(windows, "DENSEST_CHUNK", 97)
    rng = np.random.default_rng(window + overlap)
    g = rng.uniform(0, 3 * window, (400, 3)) * [1, 0.5, 0.3] + 2
    g[:100] = np.floor(g[:100])                                  # points on window edges
    half, stride = overlap // 2, window - overlap
    assert densest_window(g, stride, half, window) == _densest_reference(g, stride, half, window) > 0
    assert densest_window(np.zeros((0, 3)), stride, half, window) == 0


@pytest.mark.parametrize("cells", [np.random.default_rng(0).integers(-50, 300, (5000, 3)),
                                   np.random.default_rng(1).integers(-3, 3, (5000, 3)),
                                   np.random.default_rng(2).integers(0, 2 ** 40, (100, 3)),
                                   np.zeros((0, 3), np.int64)])
def test_unique_cells_is_numpys_unique_of_rows(cells):
    rows, counts = unique_cells(cells, return_counts=True)
    want, want_counts = np.unique(cells, axis=0, return_counts=True)
    assert np.array_equal(rows, want) and np.array_equal(counts, want_counts)
    assert np.array_equal(unique_cells(cells), want)


def test_spacing_looks_past_repeated_points():
    """A scan that lists every point twice has the spacing of its distinct points, not 0."""
    from npsr.scenes.windows import spacing
    g = np.stack(np.meshgrid(*[np.arange(20.0)] * 2, [0.0], indexing="ij"), -1).reshape(-1, 3) * 0.5
    assert spacing(g) == pytest.approx(0.5)
    assert spacing(np.concatenate([g, g, g])) == pytest.approx(0.5)
    assert spacing(g[:1]) == 0.0 and spacing(np.zeros((4, 3))) == 0.0
