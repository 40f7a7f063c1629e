"""No code runs from a weights file or folder (issue 28, point 1).

Crafted payloads — a pickle whose ``__reduce__`` writes a marker file, a hub-style folder whose config names
such a pickle, a folder holding only pickled weights — go to every ``--checkpoint`` of ``reconstruct`` and
``segment``: each is refused with a MaskAttnError (exit 2, no traceback) and the marker is never written.
The twins show each payload does run through the plain loaders (``pickle.load``, ``torch.load(weights_only=False)``,
a hub mixin's ``from_pretrained``), so its absence proves the check. A static scan lists every unpickling or
hub-loading call in ``src/`` and fails on a new one.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import pickle
from pathlib import Path

import pytest
import torch

from maskattn.cli.main import main
from maskattn.errors import MaskAttnError
from maskattn.recon import weights

SRC = Path(__file__).resolve().parents[1] / "src"
HAVE_SAM2 = importlib.util.find_spec("sam2") is not None and importlib.util.find_spec("iopath") is not None


class _Payload:
    """Unpickling this runs ``os.system`` — the attack of the issue."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _pickle_payload(path: Path, marker: Path, how: str = "torch") -> Path:
    obj = {"model": {"w": torch.zeros(2), "x": _Payload(marker)}}
    if how == "torch":
        torch.save(obj, str(path))
    else:
        with open(path, "wb") as f:
            pickle.dump(obj, f)
    return path


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "6", "--size", "16", "24"]) == 0
    return d / "s" / "frames"


@pytest.mark.parametrize("how", ["torch", "pickle"])
def test_the_payload_runs_through_the_plain_loaders(tmp_path, how):
    """Twin: without the checked loader the same file runs its code."""
    marker = tmp_path / "ran"
    p = _pickle_payload(tmp_path / "p.pt", marker, how)
    if how == "torch":
        torch.load(str(p), weights_only=False)
    else:
        with open(p, "rb") as f:
            pickle.load(f)
    assert marker.exists()


@pytest.mark.parametrize("how", ["torch", "pickle"])
@pytest.mark.parametrize("suffix", [".pt", ".pth", ".bin", ".ckpt"])
def test_read_weights_refuses_the_payload_and_runs_nothing(tmp_path, how, suffix):
    marker = tmp_path / "ran"
    p = _pickle_payload(tmp_path / f"p{suffix}", marker, how)
    with pytest.raises(MaskAttnError) as err:
        weights.read_weights(p, "toy")
    assert not marker.exists()
    assert "nothing in it ran" in str(err.value) or "not a torch state dict" in str(err.value)
    assert "weights_only=False" not in str(err.value)  # never the advice to load it unsafely
    assert err.value.fix and "safetensors" in err.value.fix


def _cli(argv, capsys):
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err
    return code, err


@pytest.mark.parametrize("model", ["da3", "vggt", "pi3"])
@pytest.mark.parametrize("how", ["torch", "pickle"])
def test_reconstruct_checkpoint_payload_is_refused(tmp_path, frames, capsys, model, how):
    marker = tmp_path / "ran"
    p = _pickle_payload(tmp_path / "w.pt", marker, how)
    code, err = _cli(["reconstruct", "--frames", str(frames), "--model", model, "--checkpoint", str(p),
                      "--variant", "none", "--chunk", "4", "--overlap", "2", "--out", str(tmp_path / "run")], capsys)
    assert code == 2 and "Traceback" not in err, err
    assert "nothing in it ran" in err or "not a torch state dict" in err, err
    assert not marker.exists()
    assert not (tmp_path / "run").exists()


def _mapanything_folder(d: Path, marker: Path, *, config_names_pickle: bool, safetensors: bool) -> Path:
    d.mkdir()
    _pickle_payload(d / "pytorch_model.bin", marker)
    cfg = {"width": 2}
    if config_names_pickle:
        cfg["pretrained_checkpoint_path"] = str(d / "pytorch_model.bin")
    (d / "config.json").write_text(json.dumps(cfg))
    if safetensors:
        from safetensors.torch import save_file

        save_file(_Toy(2).state_dict(), str(d / "model.safetensors"))
    return d


class _Toy(torch.nn.Module):
    """Stands in for MapAnything: a hub-mixin model whose constructor loads ``pretrained_checkpoint_path`` as
    MapAnything's does (unpickled)."""

    def __init__(self, width=2, pretrained_checkpoint_path=None):
        super().__init__()
        self.lin = torch.nn.Linear(width, width)
        if pretrained_checkpoint_path:
            torch.load(pretrained_checkpoint_path, weights_only=False)


def test_the_folder_payload_runs_through_from_pretrained(tmp_path):
    """Twin: a hub mixin's ``from_pretrained`` on the crafted folder runs the payload (the issue's finding)."""
    from huggingface_hub import PyTorchModelHubMixin

    class Hub(_Toy, PyTorchModelHubMixin):
        pass

    marker = tmp_path / "ran"
    d = _mapanything_folder(tmp_path / "m", marker, config_names_pickle=True, safetensors=True)
    Hub.from_pretrained(str(d))
    assert marker.exists()


@pytest.mark.parametrize("names, safetensors, fragment", [
    (True, True, "pretrained_checkpoint_path"),
    (False, False, "only pickled weights"),
])
def test_model_from_folder_refuses_the_folder_payload(tmp_path, names, safetensors, fragment):
    marker = tmp_path / "ran"
    d = _mapanything_folder(tmp_path / "m", marker, config_names_pickle=names, safetensors=safetensors)
    with pytest.raises(MaskAttnError, match=fragment):
        weights.model_from_folder(d, "mapanything", lambda: _Toy)
    assert not marker.exists()


def test_model_from_folder_loads_a_clean_folder(tmp_path):
    """Twin of the refusals: the same folder without the config entry loads its safetensors weights."""
    d = _mapanything_folder(tmp_path / "m", tmp_path / "ran", config_names_pickle=False, safetensors=True)
    model = weights.model_from_folder(d, "mapanything", lambda: _Toy)
    from safetensors.torch import load_file

    assert torch.equal(model.lin.weight, load_file(str(d / "model.safetensors"))["lin.weight"])
    assert model.checkpoint_sha256 == weights.checkpoint_digest(d)
    assert not (tmp_path / "ran").exists()


@pytest.mark.parametrize("names, safetensors", [(True, True), (False, False)])
def test_reconstruct_mapanything_folder_payload_is_refused(tmp_path, frames, capsys, names, safetensors):
    marker = tmp_path / "ran"
    d = _mapanything_folder(tmp_path / "m", marker, config_names_pickle=names, safetensors=safetensors)
    code, err = _cli(["reconstruct", "--frames", str(frames), "--model", "mapanything", "--checkpoint", str(d),
                      "--variant", "none", "--chunk", "4", "--overlap", "2", "--out", str(tmp_path / "run")], capsys)
    assert code == 2 and "Traceback" not in err, err
    assert ("pretrained_checkpoint_path" if names else "only pickled weights") in err, err
    assert not marker.exists()


def test_a_local_path_is_never_sent_to_a_hub(tmp_path, monkeypatch, frames, capsys):
    """A local file, a missing ./ path, a missing relative path of the hub-id shape (``runs/ckpt``) or a weights-named
    path are refused locally; only hf:owner/name (or the known release id) reaches the hub (the twin: the download
    function is called then)."""
    import huggingface_hub

    calls = []

    def fake(repo_id, **kw):
        calls.append(repo_id)
        raise OSError("offline")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake)
    f = tmp_path / "model.safetensors"
    f.write_bytes(b"")
    for local in (str(f), "./no/such", str(tmp_path / "missing"), "a/b.safetensors", "runs/ckpt", "owner/name"):
        code, err = _cli(["reconstruct", "--frames", str(frames), "--model", "mapanything", "--checkpoint", local,
                          "--variant", "none", "--out", str(tmp_path / "run")], capsys)
        assert code == 2 and "Traceback" not in err and "a local folder" in err, (local, err)
    assert calls == []
    with pytest.raises(MaskAttnError, match="downloadable"):
        weights.model_from_folder("hf:owner/name", "mapanything", lambda: _Toy)
    assert calls == ["owner/name"]


@pytest.mark.skipif(not HAVE_SAM2, reason="needs sam2")
@pytest.mark.parametrize("how", ["torch", "pickle"])
def test_segment_checkpoint_payload_is_refused(tmp_path, frames, capsys, how):
    marker = tmp_path / "ran"
    p = _pickle_payload(tmp_path / "sam2.pt", marker, how)
    prompts = tmp_path / "prompts.json"
    prompts.write_text(json.dumps({"objects": [{"id": 1, "name": "hand", "prompts": [{"frame": 0, "points": [[4, 4]], "labels": [1]}]}]}))
    code, err = _cli(["segment", "--frames", str(frames), "--prompts", str(prompts), "--checkpoint", str(p),
                      "--device", "cpu", "--out", str(tmp_path / "seg")], capsys)
    assert code == 2 and "Traceback" not in err, err
    assert "nothing in it ran" in err or "not a torch state dict" in err, err
    assert not marker.exists()


# ------------------------------------------------------------------ the static list
# Every call in src/ that unpickles or loads from a hub, with where it may be. A new one fails the test: route it
# through maskattn.recon.weights instead, or add it here with the reason it cannot run code from data.
ALLOWED = {
    ("maskattn/recon/weights.py", "torch.load"),  # weights_only=True, asserted below
    ("maskattn/recon/weights.py", "snapshot_download"),  # only config.json and *.safetensors, read by read_hub_folder
}
_RISKY_ATTRS = {"from_pretrained", "snapshot_download", "hf_hub_download", "load_state_dict_from_url", "Unpickler",
                "load_model"}
_RISKY_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "joblib", "torch", "_pickle", "hub", "shelve", "marshal"}


def risky_calls(source: str):
    """``(dotted name, call node)`` of each call that may unpickle or load from a hub."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
        if name is None:
            continue
        base = f.value if isinstance(f, ast.Attribute) else None
        owner = base.attr if isinstance(base, ast.Attribute) else base.id if isinstance(base, ast.Name) else ""
        dotted = f"{owner}.{name}" if owner else name
        if name in _RISKY_ATTRS or (name in ("load", "loads") and owner in _RISKY_MODULES):
            yield dotted, node
        elif name == "load" and owner in ("np", "numpy") and any(
                k.arg == "allow_pickle" and not (isinstance(k.value, ast.Constant) and k.value.value is False)
                for k in node.keywords):
            yield dotted, node


def test_the_scanner_sees_each_kind_of_call():
    """Twin of the static list: each risky form is found in a sample."""
    sample = ("import pickle, torch, numpy as np\npickle.load(f)\npickle.loads(b)\ntorch.load(p)\n"
              "M.from_pretrained(d)\nnp.load(p, allow_pickle=True)\ntorch.hub.load('a', 'b')\nhf_hub_download(r, f)\n")
    assert [d for d, _ in risky_calls(sample)] == ["pickle.load", "pickle.loads", "torch.load", "M.from_pretrained",
                                                  "np.load", "hub.load", "hf_hub_download"]
    assert list(risky_calls("np.load(p, allow_pickle=False)\nsafe_open(p)\n")) == []


def test_every_unpickling_or_hub_call_in_src_is_listed():
    found = set()
    for path in sorted((SRC / "maskattn").rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        for dotted, node in risky_calls(path.read_text()):
            found.add((rel, dotted))
            if dotted == "torch.load":
                kw = {k.arg: k.value for k in node.keywords}
                assert isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True, \
                    f"{rel}:{node.lineno} torch.load without weights_only=True"
    assert found - ALLOWED == set(), f"new unpickling / hub-loading calls: {sorted(found - ALLOWED)}"
    assert ALLOWED - found == set(), f"listed but gone (drop them from ALLOWED): {sorted(ALLOWED - found)}"
