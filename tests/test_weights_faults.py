"""Every unreadable or wrong weights file is a MaskAttnError with expected / got / fix (issue 28, point 2), and a
checkpoint is identified by the digest of its contents (point 3).

The fault table goes through ``read_weights`` / ``load_weights`` directly and, for DA3 (on PyPI, built small
here), through ``maskattn reconstruct --checkpoint``: never a traceback. Each refusal has its twin: the same
model with the right weights loads.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from maskattn.cli.main import main
from maskattn.errors import MaskAttnError
from maskattn.recon import weights
from maskattn.recon.provenance import reconstructor_identity


class Net(torch.nn.Module):
    def __init__(self, width=3):
        super().__init__()
        self.a = torch.nn.Linear(2, width)
        self.b = torch.nn.Linear(width, 1)
        self.register_buffer("count", torch.zeros((), dtype=torch.int64))


def _good(width=3, seed=0):
    torch.manual_seed(seed)
    return Net(width).state_dict()


def _write(path: Path, content) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif path.suffix == ".safetensors":
        save_file(content, str(path))
    else:
        torch.save(content, str(path))
    return path


def _header_only(n: int) -> bytes:
    return n.to_bytes(8, "little") + b"{"


FILES = {  # name: (file name, content, fragment of the error)
    "empty safetensors": ("w.safetensors", b"", "safetensors reads"),
    "truncated safetensors": ("w.safetensors", None, "safetensors reads"),
    "garbage safetensors": ("w.safetensors", b"\x00" * 64, "safetensors reads"),
    "huge header": ("w.safetensors", _header_only(1 << 40), "safetensors reads"),
    "empty pt": ("w.pt", b"", "readable with torch.load"),
    "text pt": ("w.pt", b"hello, not weights", "not a torch state dict"),
    "a tensor": ("w.pt", torch.zeros(3), "holding a state dict"),
    "a list": ("w.pt", [torch.zeros(3)], "holding a state dict"),
    "empty dict": ("w.pt", {}, "(empty)"),
    "nested optimiser state": ("w.pt", {"a.weight": torch.zeros(3, 2), "opt": {"lr": 1.0}}, "named tensors"),
    "other suffix": ("w.onnx", b"x", "suffix '.onnx'"),
    "a folder": ("dir", "folder", "(a folder)"),
    "missing": ("nothing.pt", "missing", "a local weights file"),
}


@pytest.mark.parametrize("name", sorted(FILES))
def test_unreadable_weights_are_a_maskattn_error(tmp_path, name):
    fname, content, fragment = FILES[name]
    p = tmp_path / fname
    if content == "folder":
        p.mkdir()
    elif content == "missing":
        pass
    elif content is None:  # the first half of a good file
        _write(tmp_path / "full.safetensors", _good())
        p.write_bytes((tmp_path / "full.safetensors").read_bytes()[:100])
    else:
        _write(p, content)
    with pytest.raises(MaskAttnError) as err:
        weights.read_weights(p, "toy")
    assert fragment in str(err.value), str(err.value)
    assert err.value.got and err.value.fix, str(err.value)
    assert "weights_only=False" not in str(err.value)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_good_weights_load_in_both_formats(tmp_path, suffix):
    """Twin of the table: the same reader takes a good file of either format, and the SAM2 {"model": …} layout."""
    state = _good()
    for content in (state, {"model": state}) if suffix == ".pt" else (state,):
        p = _write(tmp_path / f"w{suffix}", content)
        model = weights.load_weights(Net(), weights.read_weights(p, "toy"), family="toy", path=p)
        assert all(torch.equal(model.state_dict()[k], state[k]) for k in state)


def _mismatch(state):
    bad = dict(state)
    bad.pop("a.bias")
    bad["extra.weight"] = torch.zeros(1)
    bad["b.weight"] = torch.zeros(1, 7)
    return bad


def test_wrong_keys_and_shapes_are_listed():
    with pytest.raises(MaskAttnError) as err:
        weights.load_weights(Net(), _mismatch(_good()), family="toy", configuration="small")
    got = err.value.got
    assert "1 missing (first: a.bias)" in got and "1 unexpected (first: extra.weight)" in got, got
    assert "b.weight (1, 7) in the file, (1, 3) in the model" in got, got
    assert "toy small architecture" in err.value.expected and err.value.fix


def test_many_missing_keys_list_the_first_few():
    state = {k: v for k, v in _good().items() if k == "count"}
    with pytest.raises(MaskAttnError, match=r"4 missing \(first: a.bias, a.weight, b.bias, b.weight\)"):
        weights.load_weights(Net(), state, family="toy")


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64, torch.uint8, torch.bool])
def test_non_float_weights_are_refused(dtype):
    state = _good()
    state["a.weight"] = state["a.weight"].to(dtype)
    with pytest.raises(MaskAttnError, match=f"float weights only.*a.weight {str(dtype).removeprefix('torch.')}"):
        weights.load_weights(Net(), state, family="toy")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_float_weights_of_another_precision_load(dtype):
    """Twin of the int refusal: other float dtypes are weights (cast by load_state_dict)."""
    state = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in _good().items()}
    model = weights.load_weights(Net(), state, family="toy")
    assert torch.allclose(model.a.weight, state["a.weight"].float())


def test_an_integer_buffer_must_keep_its_dtype():
    state = _good()
    state["count"] = torch.zeros((), dtype=torch.float32)
    with pytest.raises(MaskAttnError, match="count float32 \\(model int64\\)"):
        weights.load_weights(Net(), state, family="toy")


# ------------------------------------------------------------------ DA3 through the CLI
@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "6", "--size", "16", "24"]) == 0
    return d / "s" / "frames"


@pytest.mark.parametrize("name", ["empty safetensors", "huge header", "text pt", "a tensor", "a list"])
def test_reconstruct_da3_with_a_broken_checkpoint_exits_2(tmp_path, frames, capsys, name):
    fname, content, fragment = FILES[name]
    p = _write(tmp_path / fname, content)
    capsys.readouterr()
    code = main(["reconstruct", "--frames", str(frames), "--model", "da3", "--checkpoint", str(p), "--variant", "none",
                 "--chunk", "4", "--overlap", "2", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and "Traceback" not in err, err


def _da3_state(seed):
    from maskattn.models.upstream import build

    return build("da3", seed=seed).model.state_dict()


def test_reconstruct_da3_int32_and_foreign_keys_are_refused(tmp_path, frames, capsys):
    state = _da3_state(0)
    key = next(k for k, v in state.items() if v.is_floating_point())
    ints = dict(state)
    ints[key] = ints[key].to(torch.int32)
    for content, fragment in ((ints, f"float weights only; first: {key} int32"), (_mismatch(_good()), "missing (first:")):
        p = _write(tmp_path / "w.safetensors", {k: v.clone().contiguous() for k, v in content.items()})
        capsys.readouterr()
        code = main(["reconstruct", "--frames", str(frames), "--model", "da3", "--checkpoint", str(p),
                     "--variant", "none", "--chunk", "4", "--overlap", "2", "--out", str(tmp_path / "run")])
        err = capsys.readouterr().err
        assert code == 2 and fragment in err and "da3 da3-small" in err and "Traceback" not in err, err


# ------------------------------------------------------------------ identified by content
def test_digest_follows_the_contents_not_the_path_or_size(tmp_path):
    p = _write(tmp_path / "w.safetensors", _good(seed=0))
    first = weights.checkpoint_digest(p)
    _write(p, _good(seed=1))  # replaced in place: same path, same size
    assert p.stat().st_size == (tmp_path / "w.safetensors").stat().st_size
    assert weights.checkpoint_digest(p) != first
    q = _write(tmp_path / "copy.safetensors", _good(seed=1))
    assert weights.checkpoint_digest(q) == weights.checkpoint_digest(p)  # the same bytes elsewhere: the same digest


def test_digest_is_cached_by_path_size_and_mtime(tmp_path, monkeypatch):
    p = _write(tmp_path / "w.safetensors", _good())
    weights.checkpoint_digest(p)
    reads = []
    real_open = open

    def counting_open(f, *a, **k):
        reads.append(str(f))
        return real_open(f, *a, **k)

    monkeypatch.setattr("builtins.open", counting_open)
    weights.checkpoint_digest(p)
    assert reads == []  # cached
    os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**9))
    weights.checkpoint_digest(p)
    assert reads == [str(p)]  # the twin: a new mtime is read again


def test_identity_of_a_large_model_follows_its_checkpoint(tmp_path, monkeypatch):
    """Above the in-memory digest limit a model was identified by path, class and size only: weights replaced in
    place under the same path gave the same identity. Now the checkpoint's digest is in it."""
    from maskattn.recon import provenance

    monkeypatch.setattr(provenance, "WEIGHTS_DIGEST_LIMIT", 0)  # every model counts as large

    class Recon:
        name, is_network = "toy", True

        def __init__(self, model, checkpoint):
            self.model, self.checkpoint = model, checkpoint

    p = tmp_path / "w.safetensors"
    ids = []
    for seed in (0, 1):
        _write(p, _good(seed=seed))
        model = weights.load_weights(Net(), weights.read_weights(p, "toy"), family="toy", path=p)
        ids.append(reconstructor_identity(Recon(model, str(p))))
    assert ids[0] != ids[1]
    assert ids[0]["params"]["model"]["checkpoint_sha256"] != ids[1]["params"]["model"]["checkpoint_sha256"]
    untagged = [reconstructor_identity(Recon(Net(), str(p))) for _ in range(2)]
    assert untagged[0] == untagged[1] and "checkpoint_sha256" not in untagged[0]["params"]["model"]  # the twin


def test_resume_recomputes_chunks_of_da3_weights_replaced_in_place(tmp_path, frames, capsys):
    """End to end: overwrite the checkpoint at the same path and rerun — no chunk of the old weights is reused."""
    p = tmp_path / "da3.safetensors"
    argv = ["reconstruct", "--frames", str(frames), "--model", "da3", "--checkpoint", str(p), "--variant", "none",
            "--chunk", "6", "--overlap", "3", "--out", str(tmp_path / "run")]  # one chunk: three DA3 forwards in all
    _write(p, {k: v.clone().contiguous() for k, v in _da3_state(0).items()})
    assert main(argv) in (None, 0)
    capsys.readouterr()
    assert main(argv) in (None, 0)
    same = re.search(r"reused (\d+) of (\d+) saved chunks", capsys.readouterr().out)
    assert same and same[1] == same[2]  # the twin: same weights, every chunk reused
    _write(p, {k: v.clone().contiguous() for k, v in _da3_state(1).items()})
    capsys.readouterr()
    assert main(argv) in (None, 0)
    out = capsys.readouterr().out
    assert f"reused 0 of {same[2]} saved chunks, recomputed {same[2]} that differ" in out, out


# ------------------------------------------------------------------ tied tensors, as save_pretrained stores them
class _Tied(torch.nn.Module):
    """One convolution reachable under two names (as MapAnything's dense_head.0 is its dpt_feature_head)."""

    def __init__(self):
        super().__init__()
        self.head = torch.nn.Linear(3, 3)
        self.alias = torch.nn.ModuleList([self.head])


def test_tied_tensors_stored_once_load(tmp_path):
    from safetensors.torch import load_file, save_model

    src = _Tied()
    p = tmp_path / "tied.safetensors"
    save_model(src, str(p))  # what the hub mixin's save_pretrained calls: one name per tied tensor
    stored = load_file(str(p))
    assert len(stored) == 2 and len(src.state_dict()) == 4  # the twin: two names are not in the file
    model = weights.load_weights(_Tied(), weights.read_weights(p, "toy"), family="toy", path=p)
    assert torch.equal(model.head.weight, src.head.weight) and model.alias[0] is model.head
    assert sorted(weights.tied_names(model)) == [["alias.0.bias", "head.bias"], ["alias.0.weight", "head.weight"]]


def test_tied_tensors_stored_twice_with_different_values_are_refused():
    state = {k: v.clone() for k, v in _Tied().state_dict().items()}
    weights.load_weights(_Tied(), state, family="toy")  # twin: equal copies load
    state["alias.0.weight"] += 1
    with pytest.raises(MaskAttnError, match="head.weight are one tensor of the model but differ|alias.0.weight and "
                                            "head.weight"):
        weights.load_weights(_Tied(), state, family="toy")


def test_bf16_weights_are_widened_exactly_into_the_float32_model():
    """What the README says: bf16 / fp16 weights load into the float32 model exactly (then run in any precision)."""
    state = {k: (v.to(torch.bfloat16) if v.is_floating_point() else v) for k, v in _good().items()}
    model = weights.load_weights(Net(), state, family="toy")
    assert model.a.weight.dtype == torch.float32 and torch.equal(model.a.weight.to(torch.bfloat16), state["a.weight"])
    assert torch.equal(model.a.weight, state["a.weight"].float())
