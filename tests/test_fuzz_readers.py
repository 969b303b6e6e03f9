"""Readers on arbitrary bytes: either arrays or a clean NpsrError, never another exception."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from npsr import NpsrError
from npsr.io import read_cloud

HEADERS = [b"", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n",
           b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nend_header\n",
           b"\x93NUMPY\x01\x00", b"PK\x03\x04",
           b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 999999999\nDATA binary_compressed\n",
           b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 3\nDATA ascii\n", b"OFF\n3 1 0\n", b"solid x\nfacet normal 0 0 1\n", b"v 0 0 0\nf 1 2 3\n"]


def _arrays_or_clean_error(path):
    """A reader either returns well-shaped arrays or raises NpsrError (never anything else)."""
    try:
        p, n = read_cloud(path)
    except NpsrError:
        return
    assert p.ndim == 2 and p.shape[1] == 3
    assert n is None or n.shape == p.shape


@pytest.mark.parametrize("ext", [".ply", ".xyz", ".npy", ".npz", ".off", ".stl", ".obj", ".pcd", ".bin", ".las"])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(head=st.sampled_from(HEADERS), body=st.binary(max_size=300), crlf=st.booleans())
def test_reader_never_crashes(tmp_path, ext, head, body, crlf):
    data = head + body
    if crlf:
        data = data.replace(b"\n", b"\r\n")
    path = tmp_path / f"f{ext}"
    path.write_bytes(data)
    _arrays_or_clean_error(path)


def _valid_files(d):
    """One small valid file per reader."""
    import trimesh
    from npsr.io import write_cloud_ply
    rng = np.random.default_rng(0)
    p = rng.standard_normal((40, 3))
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    write_cloud_ply(p, n, d / "b.ply")
    np.savetxt(d / "a.xyz", np.hstack([p, n]))
    np.save(d / "a.npy", np.hstack([p, n]))
    np.savez(d / "a.npz", points=p, normals=n)
    mesh = trimesh.creation.icosphere(subdivisions=1)
    for ext in ("off", "stl", "obj"):
        mesh.export(d / f"m.{ext}")
    return sorted(d.iterdir())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 6), cut=st.floats(0.0, 1.0), crlf=st.booleans())
def test_truncated_valid_files_fail_cleanly(tmp_path_factory, which, cut, crlf):
    d = tmp_path_factory.mktemp("valid")
    src = _valid_files(d)[which]
    data = src.read_bytes()
    data = data[: int(len(data) * cut)]
    if crlf and src.suffix in (".xyz", ".off", ".obj"):
        data = data.replace(b"\n", b"\r\n")
    bad = d / f"cut{src.suffix}"
    bad.write_bytes(data)
    _arrays_or_clean_error(bad)
