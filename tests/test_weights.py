"""Weights files (npsr.models.weights): round trips, metadata, and refusals before any tensor is read."""
import json

import pytest
import torch
from safetensors.torch import save_file

from npsr.errors import NpsrError
from npsr.models.fno import FNO3d, FNOConfig
from npsr.common.tensorfile import read_metadata
from npsr.models.weights import load_model, read_config, save_model


def _tiny():
    torch.manual_seed(0)
    return FNO3d(FNOConfig(width=4, modes=2, proj_hidden=4))


def test_round_trip_in_float32_and_float16(tmp_path):
    model = _tiny()
    for half in (False, True):
        path = tmp_path / f"m{half}.safetensors"
        save_model(model, path, half=half, extra={"npsr_card": json.dumps({"name": "t"})})
        back = load_model(path)
        assert back.cfg == model.cfg and not back.training
        for (k, a), (_, b) in zip(model.state_dict().items(), back.state_dict().items()):
            assert b.dtype == torch.float32
            assert torch.equal(a, b) if not half else torch.allclose(a, b, rtol=1e-3, atol=1e-4), k
        assert json.loads(read_metadata(path)["npsr_card"])["name"] == "t"


def test_files_that_are_not_npsr_weights_are_refused(tmp_path):
    plain = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(2)}, str(plain))
    with pytest.raises(NpsrError, match="no npsr config"):
        load_model(plain)
    with pytest.raises(NpsrError, match="not found"):
        load_model(tmp_path / "missing.safetensors")
    path = tmp_path / "m.safetensors"
    save_model(_tiny(), path)
    meta = read_metadata(path)
    from safetensors.torch import load_file
    tensors = load_file(str(path))
    k = next(iter(tensors))
    tensors[k] = torch.full_like(tensors[k], float("nan"))
    save_file(tensors, str(tmp_path / "nan.safetensors"), metadata=meta)
    with pytest.raises(NpsrError, match="non-finite"):
        load_model(tmp_path / "nan.safetensors")


def test_read_config_checks_the_header_without_the_tensors(tmp_path):
    """The config of a good file; a shape that does not match its config is refused from the header."""
    model = _tiny()
    path = tmp_path / "m.safetensors"
    save_model(model, path)
    assert read_config(path) == model.cfg
    from safetensors.torch import load_file
    tensors = load_file(str(path))
    k = next(iter(tensors))
    tensors[k] = torch.zeros(tensors[k].numel() + 1)
    save_file(tensors, str(tmp_path / "bad.safetensors"), metadata=read_metadata(path))
    for read in (read_config, load_model):
        with pytest.raises(NpsrError, match="has shape"):
            read(tmp_path / "bad.safetensors")


def test_checking_a_config_loads_no_compiler():
    """Checking a weights file's config builds its model on the meta device. A tensor-and-scalar
    product there runs PyTorch's Python meta kernels, which import torch._dynamo (over a second, on
    every load): the layers' initialisations stay in place so that the check costs milliseconds."""
    import subprocess
    import sys
    code = (
        "import sys, torch\n"
        "from npsr.models.fno import FNOConfig\n"
        "from npsr.models.weights import read_config\n"
        "before = set(sys.modules)\n"
        "read_config()\n"
        "for cfg in (FNOConfig(local=True, local_blur=2), FNOConfig(block='conv3d'), FNOConfig(input_kind='normals')):\n"
        "    cfg.parameter_count()\n"
        "print(sorted(m for m in set(sys.modules) - before if m.startswith('torch._dynamo')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
