"""A progress line on stderr for long single-grid runs: one tick per named stage (tqdm).

``Stages`` is called with a stage name as each stage starts; names not in its list are shown
without a tick. ``expected_seconds`` is the rough cost model that decides, in ``auto`` mode,
whether a run is long enough to show the line (docs/design.md, "Progress").
"""
from __future__ import annotations

import sys

STAGES = ("read", "normals", "denoise", "field", "network", "mesh", "write")
SHOW_AFTER_S = 2.0  # auto mode shows the line for runs expected to take longer
# the cost model: a constant, a term in the grid's voxel count and terms in the point count
# (fitted to bench/speed.py on the 2-core development machine; see experiments/2026-12-17.md)
_BASE_S, _VOXEL_S, _POINT_S, _ESTIMATE_POINT_S = 0.2, 3.6e-7, 6e-6, 3.6e-5


def expected_seconds(points: int, resolution: int, estimate_normals: bool = False) -> float:
    """Rough seconds for one reconstruct of ``points`` points at ``resolution``^3 on a laptop CPU."""
    per_point = _POINT_S + (_ESTIMATE_POINT_S if estimate_normals else 0.0)
    return _BASE_S + _VOXEL_S * resolution ** 3 + per_point * points


def show_progress(mode: str, seconds: float, stream=None) -> bool:
    """Whether to show the line: ``mode`` "always", "never", or "auto" (stderr is a terminal and the
    run is expected to take more than ``SHOW_AFTER_S``)."""
    if mode not in ("auto", "always", "never"):
        raise ValueError(f"progress must be auto, always or never, got {mode!r}")
    stream = sys.stderr if stream is None else stream
    if mode != "auto":
        return mode == "always"
    return bool(getattr(stream, "isatty", lambda: False)()) and seconds > SHOW_AFTER_S


class Stages:
    """Callable progress over ``stages``: ``stages("mesh")`` marks the start of that stage."""

    def __init__(self, enabled: bool, stages: tuple[str, ...] = STAGES, stream=None):
        self.stages = stages
        self._bar = None
        if enabled:
            from tqdm import tqdm
            self._bar = tqdm(total=len(stages), file=sys.stderr if stream is None else stream, unit="stage",
                             bar_format="npsr {desc:<8} {bar:20} {n}/{total} stages [{elapsed}]")

    def __call__(self, name: str) -> None:
        if self._bar is None:
            return
        if name in self.stages:
            self._bar.n = self.stages.index(name)
        self._bar.set_description_str(name)  # refreshes the line

    def close(self) -> None:
        if self._bar is not None:
            self._bar.n = self._bar.total
            self._bar.set_description_str("done")
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "Stages":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def quiet(name: str) -> None:
    """The callback of a run without a progress line."""
