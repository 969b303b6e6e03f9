"""Readers on arbitrary bytes: either arrays or a clean NpsrError, never another exception."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from npsr import NpsrError
from npsr.io import read_cloud

HEADERS = [b"", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n",
           b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nend_header\n",
           b"\x93NUMPY\x01\x00", b"PK\x03\x04", b"OFF\n3 1 0\n", b"solid x\nfacet normal 0 0 1\n", b"v 0 0 0\nf 1 2 3\n"]


@pytest.mark.parametrize("ext", [".ply", ".xyz", ".npy", ".npz", ".off", ".stl", ".obj"])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(head=st.sampled_from(HEADERS), body=st.binary(max_size=300), crlf=st.booleans())
def test_reader_never_crashes(tmp_path, ext, head, body, crlf):
    data = head + body
    if crlf:
        data = data.replace(b"\n", b"\r\n")
    path = tmp_path / f"f{ext}"
    path.write_bytes(data)
    try:
        p, n = read_cloud(path)
    except NpsrError:
        return
    assert p.ndim == 2 and p.shape[1] == 3
    assert n is None or n.shape == p.shape
