"""Files a user can be handed never run code: every loader refuses a pickle payload, and it never ran."""

from __future__ import annotations

import ast
import os
import re
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parent.parent


class _Payload:
    """Pickles as a call to os.system that would create a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _hostile_pt(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "payload_ran"
    path = tmp_path / "hostile.pt"
    torch.save({"format": "multipathpp", "version": 2, "config": {}, "state_dict": _Payload(marker)}, path)
    return path, marker


def test_load_checkpoint_refuses_a_payload_and_names_the_file(tmp_path):
    from mpp_env.checkpoint_io import load_checkpoint

    path, marker = _hostile_pt(tmp_path)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        load_checkpoint(path, "predictor checkpoint")
    assert not marker.exists()


@pytest.mark.parametrize("loader", ["predictor", "kmeans", "policy"])
def test_every_checkpoint_loader_refuses_a_payload(tmp_path, loader):
    path, marker = _hostile_pt(tmp_path)
    if loader == "predictor":
        from mpp_env.predictor import MultiPathPP

        call = lambda: MultiPathPP.from_pretrained(path)  # noqa: E731
    elif loader == "kmeans":
        from mpp_env.predictor.baselines import KMeansAnchorModel

        call = lambda: KMeansAnchorModel.load(path)  # noqa: E731
    else:
        from policies.checkpoint import load_policy

        call = lambda: load_policy(path)  # noqa: E731
    with pytest.raises(ValueError, match=re.escape(str(path))):
        call()
    assert not marker.exists()


def test_a_bc_pair_cache_with_a_pickled_leaf_is_refused_and_never_runs(tmp_path):
    from tensordict import NonTensorData, TensorDict

    from train.bc import load_pair_cache

    marker = tmp_path / "payload_ran"
    cache = tmp_path / "pairs"
    td = TensorDict({"ego": torch.zeros(3, 10)}, [3])
    td["x"] = NonTensorData(_Payload(marker), batch_size=[3])
    td.memmap(cache)
    with pytest.raises(ValueError, match="pairs"):
        load_pair_cache(cache)
    assert not marker.exists()


def test_a_bc_pair_cache_of_tensors_loads(tmp_path):
    from tensordict import TensorDict

    from train.bc import load_pair_cache

    td = TensorDict({"ego": torch.arange(6.0).reshape(3, 2), "n": TensorDict({"a": torch.ones(3)}, [3])}, [3])
    td.memmap(tmp_path / "pairs")
    back = load_pair_cache(tmp_path / "pairs")
    assert torch.equal(back["ego"], td["ego"]) and torch.equal(back["n", "a"], td["n", "a"])


_ALLOWED = {  # the one safe wrapper of each kind, reviewed
    "mpp_env/checkpoint_io.py",  # torch.load(weights_only=True)
    "train/bc.py",  # load_memmap(allow_pickle=False) after a meta check
    "mpp_env/data/formats/scenarionet.py",  # RestrictedUnpickler: numpy arrays and plain containers only
}


def _file_loads(tree: ast.AST) -> list[int]:
    """Lines calling torch.load, pickle.load(s), np.load(allow_pickle=True), load_memmap or a raw Unpickler."""
    lines = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
        owner = getattr(getattr(node.func, "value", None), "id", "")
        pickles = any(k.arg == "allow_pickle" and not (isinstance(k.value, ast.Constant) and k.value.value is False)
                      for k in node.keywords)
        if (owner == "torch" and name == "load") or (owner == "pickle" and name in ("load", "loads", "Unpickler")) \
                or name == "load_memmap" or pickles:
            lines.append(node.lineno)
    return lines


def test_no_module_loads_files_outside_the_reviewed_loaders():
    found = []
    for sub in ("mpp_env", "policies", "train", "benchmarks", "examples"):
        for path in sorted((REPO / sub).rglob("*.py")):
            rel = str(path.relative_to(REPO))
            if rel not in _ALLOWED:
                found += [f"{rel}:{n}" for n in _file_loads(ast.parse(path.read_text()))]
    assert not found, "unreviewed file loads (use mpp_env.checkpoint_io.load_checkpoint): " + ", ".join(found)


def test_the_audit_sees_an_unsafe_load():
    src = "import torch, pickle, numpy as np\ntorch.load(p)\npickle.loads(b)\nnp.load(f, allow_pickle=True)\n"
    assert _file_loads(ast.parse(src)) == [2, 3, 4]


def test_a_predictor_checkpoint_with_a_broken_config_names_the_file(tmp_path):
    from mpp_env.predictor import MultiPathPP
    from mpp_env.predictor.model import CHECKPOINT_FORMAT

    path = tmp_path / "broken.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "config": {"width": "wide"}, "state_dict": {}}, path)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*do not build a model"):
        MultiPathPP.from_pretrained(path)
