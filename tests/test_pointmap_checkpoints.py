"""The pointmap families' released checkpoint formats through the one checked loader (``maskattn.models.releases``).

On the architecture made small for both loaders alike (the release format written by the test from a small build:
a training ``.pth`` ``{'args': Namespace(model="Cls(...)"), 'model': state}``, a ``save_pretrained`` folder, the
converted folder), each loads strictly and bit-identically to upstream's own ``load_model`` (which ``eval``s the
string: called here only, on files the test wrote) or ``from_pretrained``; each refusal has its twin. The args
string is parsed, never evaluated: a non-literal, another class, an unknown key or an out-of-range value is refused.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import warnings

import pytest
import torch

from maskattn.errors import MaskAttnError
from maskattn.models import releases
from maskattn.testing.families import availability

AVAILABLE = availability(("dust3r", "mast3r", "monst3r", "cut3r", "fast3r", "streamvggt", "spann3r"))

SMALL = ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(64, 64), "
         "head_type='linear', output_mode='pts3d', depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), "
         "enc_embed_dim=32, enc_depth=1, enc_num_heads=2, dec_embed_dim=32, dec_depth=2, dec_num_heads=2)")
SMALL_CUT3R = ("ARCroco3DStereo(ARCroco3DStereoConfig(state_size=16, local_mem_size=8, state_pe='2d', "
               "state_dec_num_heads=2, ray_enc_depth=1, pos_embed='RoPE100', rgb_head=True, pose_head=True, "
               "patch_embed_cls='ManyAR_PatchEmbed', img_size=(64, 64), head_type='linear', output_mode='pts3d+pose', "
               "depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), "
               "enc_embed_dim=64, enc_depth=1, enc_num_heads=2, dec_embed_dim=32, dec_depth=2, dec_num_heads=2))")


def needs(family):
    return pytest.mark.skipif(AVAILABLE[family] is not None, reason=str(AVAILABLE[family]))


@contextlib.contextmanager
def _quiet():
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        yield


# ------------------------------------------------------------------ the parser (no checkout needed)
def test_the_args_string_is_parsed_with_upstreams_rewrites():
    name, kw = releases.parse_model_string(SMALL, "dust3r")
    assert name == "AsymmetricCroCo3DStereo" and kw["depth_mode"] == ("exp", -float("inf"), float("inf"))
    releases.check_kwargs("dust3r", kw)
    kw = releases.load_model_rewrites(kw)
    assert kw["patch_embed_cls"] == "PatchEmbedDust3R" and kw["landscape_only"] is False
    name, kw = releases.parse_model_string(SMALL_CUT3R, "cut3r")  # the nested config call
    assert kw["state_size"] == 16
    releases.check_kwargs("cut3r", kw)


@pytest.mark.parametrize("text, fragment", [
    ("__import__('os').system('touch x')", "a call of __import__('os').system"),
    ("AsymmetricCroCo3DStereo(enc_depth=__import__('os').getpid())", "__import__('os').getpid()"),
    ("AsymmetricCroCo3DStereo(enc_depth=open('x'))", "open('x')"),
    ("AsymmetricMASt3R(enc_depth=1)", "a call of AsymmetricMASt3R"),
    ("AsymmetricCroCo3DStereo(**dict(enc_depth=1))", "**dict(enc_depth=1)"),
    ("AsymmetricCroCo3DStereo(1)", "positional"),
    ("AsymmetricCroCo3DStereo(enc_depth=1, enc_depth=2)", "given twice"),
    ("AsymmetricCroCo3DStereo(img_size=(64, os.sep))", "os.sep"),
])
def test_a_non_literal_or_another_call_is_refused(text, fragment):
    with pytest.raises(MaskAttnError) as err:
        releases.parse_model_string(text, "dust3r")
    assert fragment in str(err.value)
    releases.parse_model_string("AsymmetricCroCo3DStereo(enc_depth=1, img_size=(64, 64))", "dust3r")  # the twin


@pytest.mark.parametrize("key, value, fragment", [
    ("foo", 1, "key 'foo'"), ("enc_depth", 48, "enc_depth = 48"), ("enc_embed_dim", 4096, "enc_embed_dim = 4096"),
    ("img_size", (1024, 1024), "img_size"), ("head_type", "catmlp+dpt", "head_type"), ("enc_depth", True, "enc_depth"),
])
def test_a_key_or_value_outside_the_release_is_refused(key, value, fragment):
    kw = releases.parse_model_string(SMALL, "dust3r")[1]
    with pytest.raises(MaskAttnError) as err:
        releases.check_kwargs("dust3r", {**kw, key: value})
    assert fragment in str(err.value)
    releases.check_kwargs("dust3r", kw)  # the twin


def test_fast3r_config_refuses_dino_and_a_missing_local_head():
    enc = dict(encoder_type="croco", img_size=512, patch_size=16, patch_embed_cls="PatchEmbedDust3R", embed_dim=1024,
               num_heads=16, depth=24, mlp_ratio=4, pos_embed="RoPE100", attn_implementation="flash_attention")
    dec = dict(decoder_type="fast3r", random_image_idx_embedding=True, enc_embed_dim=1024, embed_dim=1024, num_heads=16,
               depth=24, mlp_ratio=4.0, qkv_bias=True, drop=0.0, attn_drop=0.0, attn_implementation="flash_attention")
    head = dict(head_type="dpt", output_mode="pts3d", landscape_only=False, depth_mode=["exp", -float("inf"), float("inf")],
                conf_mode=["exp", 1, float("inf")], patch_size=16, with_local_head=True)
    releases._fast3r_check(dict(encoder_args=enc, decoder_args=dec, head_args=head))  # the release's: accepted
    for bad, fragment in ((dict(encoder_args={**enc, "encoder_type": "dino_v2"}), "encoder_type"),
                          (dict(head_args={**head, "with_local_head": False}), "with_local_head"),
                          (dict(decoder_args={**dec, "depth": 64}), "depth = 64"), (dict(extra={}), "keys")):
        with pytest.raises(MaskAttnError) as err:
            releases._fast3r_check({**dict(encoder_args=enc, decoder_args=dec, head_args=head), **bad})
        assert fragment in str(err.value)


# ------------------------------------------------------------------ the pickle (no checkout needed)
class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_namespace_of_plain_values_reads_and_anything_else_is_refused(tmp_path):
    from maskattn.recon.weights import read_release

    state = {"w": torch.ones(2)}
    good = tmp_path / "good.pth"
    torch.save({"args": argparse.Namespace(model=SMALL, lr=1e-4, betas=(0.9, 0.95)), "model": state,
                "optimizer": {"state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.ones(2)}},
                              "param_groups": [{"lr": 1e-4, "params": [0]}]}, "scaler": {"scale": 65536.0}, "epoch": 3}, good)
    got, text = read_release(good, "dust3r")
    assert text == SMALL and torch.equal(got["w"], state["w"]) and set(got) == {"w"}
    marker = tmp_path / "ran"
    bad = tmp_path / "bad.pth"
    torch.save({"args": argparse.Namespace(model=SMALL, hook=_Payload(str(marker))), "model": state}, bad)
    with pytest.raises(MaskAttnError) as err:
        read_release(bad, "dust3r")
    assert "nothing in it ran" in str(err.value) or "not a torch state dict" in str(err.value)
    assert not marker.exists()
    with open(bad, "rb") as f:  # the twin: a plain unpickler runs it
        torch.load(f, weights_only=False)
    assert marker.exists()


def test_omegaconf_args_are_refused_with_the_conversion():
    omegaconf = pytest.importorskip("omegaconf")
    import tempfile
    from pathlib import Path

    from maskattn.recon.weights import read_release

    p = Path(tempfile.mkdtemp()) / "cut3r.pth"
    torch.save({"args": omegaconf.OmegaConf.create({"model": SMALL_CUT3R}), "model": {"w": torch.ones(1)}}, p)
    with pytest.raises(MaskAttnError) as err:
        read_release(p, "cut3r")
    assert "OmegaConf" in err.value.fix and "config.json" in err.value.fix


# ------------------------------------------------------------------ DUSt3R: the three forms vs upstream's loaders
def _small_dust3r(seed=3, text=SMALL):
    from maskattn.models.croco import _import_model_module, _own_modules, checkout

    path = checkout("dust3r")
    kw = releases.load_model_rewrites(releases.parse_model_string(text, "dust3r")[1])
    with _own_modules(path), _quiet():
        mod, _ = _import_model_module("dust3r", path)
        torch.manual_seed(seed)
        return mod.AsymmetricCroCo3DStereo(**kw).eval()


def _pth(tmp_path, text=SMALL, state=None, name="small.pth", seed=3):
    model = _small_dust3r(seed)
    p = tmp_path / name
    torch.save({"args": argparse.Namespace(model=text, epoch=1), "model": state or model.state_dict()}, p)
    return p, model


def _same(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _outputs(model):
    from maskattn.models.croco import _views

    x = torch.rand(1, 2, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad(), _quiet():
        return [v for r in model(*_views(x)) for v in r.values()]


@needs("dust3r")
def test_dust3r_pth_hub_folder_and_converted_folder_load_as_upstreams_loaders(tmp_path):
    from safetensors.torch import save_file

    from maskattn.models.croco import _import_model_module, _own_modules, checkout

    p, made = _pth(tmp_path)
    ours, how = releases._croco_model("dust3r", p)
    assert how == "pth" and _same(ours, made) and not ours.training
    path = checkout("dust3r")
    with _own_modules(path), _quiet():
        mod, _ = _import_model_module("dust3r", path)
        with torch.serialization.safe_globals([argparse.Namespace]):  # torch >= 2.6 loads weights_only by default
            ref = mod.load_model(str(p), "cpu").eval()  # upstream's (eval of the string): on the file this test wrote
        hub = tmp_path / "hub"
        made.save_pretrained(str(hub))
        ref_hub = mod.AsymmetricCroCo3DStereo.from_pretrained(str(hub)).eval()
    assert _same(ours, ref) and all(torch.equal(a, b) for a, b in zip(_outputs(ours), _outputs(ref)))
    assert type(ours.patch_embed).__name__ == type(ref.patch_embed).__name__ == "PatchEmbedDust3R"
    from_hub, how = releases._croco_model("dust3r", hub)
    assert how == "hub-folder" and _same(from_hub, ref_hub)
    assert all(torch.equal(a, b) for a, b in zip(_outputs(from_hub), _outputs(ref_hub)))
    conv = tmp_path / "converted"
    conv.mkdir()
    save_file(made.state_dict(), str(conv / "model.safetensors"))
    (conv / "config.json").write_text(json.dumps({"model": SMALL}))
    from_conv, how = releases._croco_model("dust3r", conv)
    assert how == "converted" and _same(from_conv, ref)
    # the twin: one tensor changed is seen to differ
    state = made.state_dict()
    k = sorted(n for n, v in state.items() if v.is_floating_point() and v.numel() > 1)[0]
    p2, _ = _pth(tmp_path, state={**state, k: state[k] + 1}, name="edited.pth")
    assert not _same(releases._croco_model("dust3r", p2)[0], ref)


@needs("dust3r")
@pytest.mark.parametrize("text, fragment", [
    (SMALL.replace("enc_depth=1", "enc_depth=1, foo=1"), "key 'foo'"),
    (SMALL.replace("enc_depth=1", "enc_depth=48"), "enc_depth = 48"),
    (SMALL.replace("enc_depth=1", "enc_depth=__import__('os').getpid()"), "__import__"),
    (SMALL.replace("AsymmetricCroCo3DStereo", "AsymmetricMASt3R"), "a call of AsymmetricMASt3R"),
    (SMALL.replace("enc_depth=1", "enc_depth=2"), "missing"),  # the kwargs are checked against the state, too
])
def test_dust3r_pth_refusals(tmp_path, text, fragment):
    p, _ = _pth(tmp_path, text=text)
    with pytest.raises(MaskAttnError) as err:
        releases._croco_model("dust3r", p)
    assert fragment in str(err.value)


@needs("dust3r")
def test_a_state_dict_without_args_is_refused_with_the_conversion(tmp_path):
    p = tmp_path / "plain.pth"
    torch.save(_small_dust3r().state_dict(), p)
    with pytest.raises(MaskAttnError) as err:
        releases._croco_model("dust3r", p)
    assert "no args.model" in str(err.value) and "config.json" in err.value.fix


# ------------------------------------------------------------------ CUT3R: the nested string
@needs("cut3r")
def test_cut3r_pth_loads_as_upstreams_load_model(tmp_path):
    import os

    from maskattn.models.croco import _own_modules
    from maskattn.models.cut3r import _import, checkout

    path = checkout()
    kw = releases.load_model_rewrites(releases.parse_model_string(SMALL_CUT3R, "cut3r")[1])
    with _own_modules(os.path.join(path, "src")), _quiet():
        M = _import(path)
        torch.manual_seed(2)
        made = M.ARCroco3DStereo(M.ARCroco3DStereoConfig(**kw))
        p = tmp_path / "cut3r.pth"
        torch.save({"args": argparse.Namespace(model=SMALL_CUT3R), "model": made.state_dict()}, p)
        with torch.serialization.safe_globals([argparse.Namespace]):
            ref = M.load_model(str(p), "cpu")
    ours, how = releases._cut3r_model(p)
    assert how == "pth" and _same(ours, ref)
    bad = tmp_path / "other.pth"
    torch.save({"args": argparse.Namespace(model=SMALL_CUT3R.replace("ARCroco3DStereoConfig(", "dict(")),
                "model": made.state_dict()}, bad)
    with pytest.raises(MaskAttnError) as err:
        releases._cut3r_model(bad)
    assert "a call of dict" in str(err.value)


# ------------------------------------------------------------------ the CLI
def _clip(tmp_path):
    from maskattn.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "10", "--size", "48", "64"]) == 0
    assert main(["prior", "--instances", str(tmp_path / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(tmp_path / "s" / "onsets.json"), "--out", str(tmp_path / "p")]) == 0


def _dust3r_argv(tmp_path, form, seed=3):
    made = _small_dust3r(seed)
    p = tmp_path / f"small-{seed}.pth"
    torch.save({"args": argparse.Namespace(model=SMALL, epoch=1), "model": made.state_dict()}, p)
    if form == "hub-folder":
        with _quiet():
            made.save_pretrained(str(tmp_path / f"hub-{seed}"))
        p = tmp_path / f"hub-{seed}"
    return ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--model", "dust3r", "--checkpoint", str(p),
            "--input-size", "64", "--align-iters", "10", "--variant", "none", "--chunk", "6", "--overlap", "3"]


@needs("dust3r")
@pytest.mark.parametrize("form", ["pth", "hub-folder"])
def test_reconstruct_with_a_dust3r_checkpoint_through_the_cli(tmp_path, capsys, form):
    """A released-format DUSt3R checkpoint (small random weights, written here) through ``reconstruct --checkpoint F
    --intrinsics nominal``: the aligner fits with that camera (``preset_focal``), exit 0, the rerun reuses every chunk,
    ``eval`` exits 0. Left to fit its own focal, the same weights make the alignment non-finite: refused loudly
    ("finite dust3r points"), after the file was read, checked and run."""
    from maskattn.cli.main import main

    _clip(tmp_path)
    run = tmp_path / "run"
    argv = _dust3r_argv(tmp_path, form) + ["--out", str(run)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(argv) == 2
        assert "finite dust3r points" in capsys.readouterr().err
        assert main(argv + ["--intrinsics", "nominal"]) == 0
        summary = json.loads((run / "summary.json").read_text())
        assert summary["reconstructor"] == "dust3r" and summary["intrinsics_source"] == "nominal"
        assert summary["num_chunks"] >= 2
        capsys.readouterr()
        assert main(argv + ["--intrinsics", "nominal"]) == 0
        assert "unchanged" in capsys.readouterr().out
        assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                     "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
    capsys.readouterr()
    argv[-1] = str(tmp_path / "other")
    assert main(argv + ["--random-init"]) == 2  # the twin of the dispatch: not both
    assert "either --random-init" in capsys.readouterr().err
    k = argv.index("--checkpoint")
    assert main(argv[:k] + argv[k + 2:]) == 2  # nor neither
    assert "got neither" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [
    (["--model", "simulated", "--intrinsics", "nominal"], "only with a network --model"),
    (["--model", "standin", "--intrinsics", "nominal"], "only with a network --model"),
    (["--model", "learned", "--intrinsics", "500", "500", "32"], "FX FY CX CY"),
    (["--model", "learned", "--intrinsics", "500", "500", "32", "x"], "four numbers"),
    (["--model", "learned", "--intrinsics", "-5", "500", "32", "24"], "positive focal"),
    (["--model", "learned", "--intrinsics", "500", "500", "70", "24"], "inside the frames"),
    (["--model", "learned", "--intrinsics", "nan", "500", "32", "24"], "finite values"),
])
def test_bad_intrinsics_are_refused_before_any_work(tmp_path, capsys, argv, says):
    from maskattn.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "6", "--size", "48", "64"]) == 0
    rc = main(["reconstruct", "--frames", str(tmp_path / "s" / "frames"), *argv, "--variant", "none",
               "--chunk", "6", "--overlap", "3", "--out", str(tmp_path / "run")])
    assert rc == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_given_intrinsics_reach_the_reconstructor_and_the_run_options():
    import numpy as np

    from maskattn.cli.main import build_parser
    from maskattn.cli.reconstruct import _camera, run_options

    args = build_parser().parse_args(["reconstruct", "--frames", "f", "--model", "learned", "--out", "o",
                                      "--intrinsics", "500", "510", "31.5", "23.5"])
    K = _camera(args, None)
    assert np.array_equal(K, [[500, 0, 31.5], [0, 510, 23.5], [0, 0, 1]])
    assert run_options(args)["intrinsics"] == "500 510 31.5 23.5"  # another camera is another run (no resume)
    none = build_parser().parse_args(["reconstruct", "--frames", "f", "--model", "learned", "--out", "o"])
    assert _camera(none, "nominal") == "nominal" and _camera(none, None) is None  # the twin: absent, the default
    assert "intrinsics" not in run_options(none)


@needs("cut3r")
def test_reconstruct_with_a_cut3r_checkpoint_resumes_and_evaluates(tmp_path, capsys):
    """A released-format CUT3R ``.pth`` (Namespace args string + state, written here from a small build) through
    ``maskattn reconstruct --checkpoint F --intrinsics nominal`` under gating: exit 0, the checkpoint recorded by
    content, the rerun reuses every chunk, ``eval`` exits 0. The twin: the same file with one tensor changed is
    another checkpoint, so its chunks are recomputed, not reused."""
    import os

    from maskattn.cli.main import main
    from maskattn.models.croco import _own_modules
    from maskattn.models.cut3r import _import, checkout
    from tests.conftest import synth_clip

    path = checkout()
    kw = releases.load_model_rewrites(releases.parse_model_string(SMALL_CUT3R, "cut3r")[1])
    with _own_modules(os.path.join(path, "src")), _quiet():
        M = _import(path)
        torch.manual_seed(2)
        state = M.ARCroco3DStereo(M.ARCroco3DStereoConfig(**kw)).state_dict()
    ckpt = tmp_path / "cut3r.pth"
    torch.save({"args": argparse.Namespace(model=SMALL_CUT3R), "model": state}, ckpt)
    clip = synth_clip(tmp_path / "clip")
    run = tmp_path / "run"
    argv = ["reconstruct", "--frames", str(clip / "s" / "frames"), "--masks", str(clip / "p" / "cumulative"),
            "--model", "cut3r", "--checkpoint", str(ckpt), "--intrinsics", "nominal", "--input-size", "64",
            "--variant", "cumulative", "--chunk", "6", "--overlap", "3", "--out", str(run)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CUT3R's torch.cuda.amp.autocast
        assert main(argv) == 0
        summary = json.loads((run / "summary.json").read_text())
        assert summary["reconstructor"] == "cut3r" and summary["checkpoint"] == str(ckpt.resolve())
        assert summary["num_chunks"] >= 2 and summary["intrinsics_source"] == "nominal"
        capsys.readouterr()
        assert main(argv) == 0
        assert "unchanged" in capsys.readouterr().out
        assert main(["eval", str(run), "--masks-instant", str(clip / "p" / "instantaneous"),
                     "--masks-footprint", str(clip / "p" / "footprint")]) == 0
        state["downstream_head.proj.weight" if "downstream_head.proj.weight" in state else next(iter(state))] += 1.0
        torch.save({"args": argparse.Namespace(model=SMALL_CUT3R), "model": state}, ckpt)
        capsys.readouterr()
        assert main(argv) == 0
    assert "recomputed" in capsys.readouterr().out  # twin: other weights under the same name are not reused


# ------------------------------------------------------------------ MASt3R, MonST3R: the .pth and hub forms vs upstream's
# its catmlp+dpt head asserts dec_depth > 9 (mast3r/catmlp_dpt_head.py:213)
SMALL_MAST3R = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(64, 64), "
                "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
                "conf_mode=('exp', 1, inf), enc_embed_dim=32, enc_depth=1, enc_num_heads=2, dec_embed_dim=32, "
                "dec_depth=10, dec_num_heads=2, two_confs=True, desc_conf_mode=('exp', 0, inf))")
TEXTS = {"mast3r": SMALL_MAST3R, "monst3r": SMALL}


def _small_croco(family, text, seed=3):
    from maskattn.models.croco import _import_model_module, _own_modules, checkout

    path = checkout(family)
    name, kw = releases.parse_model_string(text, family)
    with _own_modules(path), _quiet():
        mod, _ = _import_model_module(family, path)
        torch.manual_seed(seed)
        return getattr(mod, name)(**releases.load_model_rewrites(kw)).eval()


@pytest.mark.parametrize("family", [pytest.param(f, marks=needs(f)) for f in ("mast3r", "monst3r")])
def test_mast3r_and_monst3r_pth_hub_and_converted_folders_load_as_upstreams_loaders(tmp_path, family):
    """MASt3R's ``load_model`` reads with ``weights_only=False`` itself; MonST3R's (``dust3r/model.py:26``) reads with
    torch's default, which on torch >= 2.6 needs ``argparse.Namespace`` allowed. Both ``eval`` the string: run here
    only on the file this test wrote."""
    from maskattn.models.croco import _import_model_module, _own_modules, checkout

    text = TEXTS[family]
    made = _small_croco(family, text)
    p = tmp_path / f"{family}.pth"
    torch.save({"args": argparse.Namespace(model=text, epoch=1), "model": made.state_dict()}, p)
    hub = tmp_path / "hub"
    path = checkout(family)
    with _own_modules(path), _quiet():
        mod, _ = _import_model_module(family, path)
        with torch.serialization.safe_globals([argparse.Namespace]):
            ref = mod.load_model(str(p), "cpu").eval()
        made.save_pretrained(str(hub))
        ref_hub = getattr(mod, releases.CLASSES[family][0]).from_pretrained(str(hub)).eval()
    ours, how = releases._croco_model(family, p)
    assert how == "pth" and type(ours).__name__ == type(ref).__name__ and _same(ours, ref) and not ours.training
    assert type(ours.patch_embed).__name__ == type(ref.patch_embed).__name__ == "PatchEmbedDust3R"
    out, out_ref = _outputs(ours), _outputs(ref)
    assert len(out) == len(out_ref) and all(torch.equal(a, b) for a, b in zip(out, out_ref))
    from_hub, how = releases._croco_model(family, hub)
    assert how == "hub-folder" and _same(from_hub, ref_hub) and _same(from_hub, made)
    assert all(torch.equal(a, b) for a, b in zip(_outputs(from_hub), _outputs(ref_hub)))
    from safetensors.torch import save_file

    conv = tmp_path / "converted"  # the refusals' recipe: the .pth's args string beside its state as safetensors
    conv.mkdir()
    with torch.serialization.safe_globals([argparse.Namespace]):  # its DPT heads alias tensors: save_file needs clones
        ckpt = torch.load(p, weights_only=True)
    save_file({k: v.clone() for k, v in ckpt["model"].items()}, str(conv / "model.safetensors"))
    (conv / "config.json").write_text(json.dumps({"model": text}))
    from_conv, how = releases._croco_model(family, conv)
    assert how == "converted" and type(from_conv).__name__ == type(ref).__name__ and _same(from_conv, ref)
    assert all(torch.equal(a, b) for a, b in zip(_outputs(from_conv), out_ref))
    # the twin: one tensor changed is seen to differ, in the weights and in the outputs
    state = made.state_dict()
    k = sorted(n for n, v in state.items() if v.is_floating_point() and v.numel() > 1 and "head" in n)[0]
    p2 = tmp_path / "edited.pth"
    torch.save({"args": argparse.Namespace(model=text), "model": {**state, k: state[k] + 1}}, p2)
    edited = releases._croco_model(family, p2)[0]
    assert not _same(edited, ref)
    assert not all(torch.equal(a, b) for a, b in zip(_outputs(edited), out_ref))


def _end_to_end(tmp_path, capsys, family, ckpt, edit, size=64, extra=()):
    """``reconstruct --checkpoint ckpt --intrinsics nominal`` on a 10-frame clip: exit 0, the checkpoint recorded, the
    rerun reuses every chunk, ``eval`` exits 0; then ``edit()`` changes one tensor of the file under the same name
    and the rerun recomputes (the twin: other weights are not reused)."""
    from maskattn.cli.main import main

    _clip(tmp_path)
    run = tmp_path / "run"
    argv = ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--model", family, "--checkpoint", str(ckpt),
            "--intrinsics", "nominal", "--input-size", str(size), "--variant", "none", "--chunk", "6",
            "--overlap", "3", "--out", str(run), *extra]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(argv) == 0
        summary = json.loads((run / "summary.json").read_text())
        assert summary["reconstructor"] == family and summary["checkpoint"] == str(ckpt.resolve())
        assert summary["num_chunks"] >= 2 and summary["intrinsics_source"] == "nominal"
        capsys.readouterr()
        assert main(argv) == 0
        assert "unchanged" in capsys.readouterr().out
        assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                     "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
        edit()
        capsys.readouterr()
        assert main(argv) == 0
    assert "recomputed" in capsys.readouterr().out


def _head_tensor(state, part="head"):
    return sorted(n for n, v in state.items() if v.is_floating_point() and v.numel() > 1 and part in n)[0]


@pytest.mark.parametrize("family", [pytest.param(f, marks=needs(f)) for f in ("mast3r", "monst3r")])
def test_reconstruct_with_a_mast3r_or_monst3r_checkpoint_resumes_and_evaluates(tmp_path, capsys, family):
    """Their released ``.pth`` form (a small build written here) end to end (``_end_to_end``)."""
    text = TEXTS[family]
    state = _small_croco(family, text).state_dict()
    ckpt = tmp_path / f"{family}.pth"
    torch.save({"args": argparse.Namespace(model=text, epoch=1), "model": state}, ckpt)
    k = _head_tensor(state)
    _end_to_end(tmp_path, capsys, family, ckpt, extra=("--align-iters", "10"), edit=lambda: torch.save(
        {"args": argparse.Namespace(model=text), "model": {**state, k: state[k] + 1}}, ckpt))


# ------------------------------------------------------------------ Fast3R: the hub folder vs upstream's from_pretrained
def _fast3r_config(depth=10):
    """Small widths, the release's structure: its head's DPT widths (feature_dim 256) and hooks
    (``[0, l2*2//4, l2*3//4, l2]``) are fixed in ``Fast3R.head_factory``, so they stay upstream's defaults; the DPT
    asserts a decoder depth > 9."""
    inf = float("inf")
    return dict(
        encoder_args=dict(encoder_type="croco", img_size=64, patch_size=16, patch_embed_cls="PatchEmbedDust3R",
                          embed_dim=32, num_heads=2, depth=1, mlp_ratio=4, pos_embed="RoPE100",
                          attn_implementation="pytorch_naive"),
        decoder_args=dict(decoder_type="fast3r", random_image_idx_embedding=True, enc_embed_dim=32, embed_dim=32,
                          num_heads=2, depth=depth, mlp_ratio=4.0, qkv_bias=True, drop=0.0, attn_drop=0.0,
                          attn_implementation="pytorch_naive"),
        head_args=dict(head_type="dpt", output_mode="pts3d", landscape_only=False, depth_mode=("exp", -inf, inf),
                       conf_mode=("exp", 1, inf), patch_size=16, with_local_head=True))


def _fast3r_outputs(model):
    from maskattn.models.fast3r import _views

    x = torch.rand(1, 3, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad(), _quiet(), torch.random.fork_rng():
        torch.manual_seed(0)  # random_image_idx_embedding draws from torch's RNG (as the reconstructor, seeded)
        return [v for r in model(_views(x)) for v in r.values() if torch.is_tensor(v)]


@needs("fast3r")
def test_fast3r_hub_folder_loads_as_upstreams_from_pretrained(tmp_path):
    from safetensors.torch import load_file, save_file

    from maskattn.models.croco import _own_modules
    from maskattn.models.fast3r import _import, checkout
    from maskattn.recon.offline import offline

    path = checkout()
    hub = tmp_path / "hub"
    with _own_modules(path, extra=("fast3r",)), _quiet():
        F = _import(path)
        torch.manual_seed(4)
        made = F.Fast3R(**_fast3r_config()).eval()
        made.save_pretrained(str(hub))
        with offline("upstream's Fast3R.from_pretrained of a local folder"):
            ref = F.Fast3R.from_pretrained(str(hub)).eval()
    assert json.loads((hub / "config.json").read_text())["decoder_args"]["depth"] == 10
    ours, how = releases._fast3r_model(hub)
    assert how == "hub-folder" and _same(ours, ref) and _same(ours, made) and not ours.training
    out, out_ref = _fast3r_outputs(ours), _fast3r_outputs(ref)
    assert len(out) == len(out_ref) >= 4 and all(torch.equal(a, b) for a, b in zip(out, out_ref))
    # the twin: one tensor changed in the folder is seen to differ, in the weights and in the outputs
    state = load_file(str(hub / "model.safetensors"))
    k = sorted(n for n, v in state.items() if v.is_floating_point() and v.numel() > 1 and "head" in n)[0]
    state[k] = state[k] + 1
    save_file(state, str(hub / "model.safetensors"), metadata={"format": "pt"})
    edited = releases._fast3r_model(hub)[0]
    assert not _same(edited, ref) and not all(torch.equal(a, b) for a, b in zip(_fast3r_outputs(edited), out_ref))


@needs("fast3r")
def test_reconstruct_with_a_fast3r_hub_folder_resumes_and_evaluates(tmp_path, capsys):
    """Fast3R's hub folder (its release form; a small build written here) end to end (``_end_to_end``)."""
    from safetensors.torch import load_file, save_file

    from maskattn.models.croco import _own_modules
    from maskattn.models.fast3r import _import, checkout

    hub = tmp_path / "hub"
    with _own_modules(checkout(), extra=("fast3r",)), _quiet():
        torch.manual_seed(4)
        _import(checkout()).Fast3R(**_fast3r_config()).eval().save_pretrained(str(hub))

    def edit():
        state = load_file(str(hub / "model.safetensors"))
        k = _head_tensor(state)
        save_file({**state, k: state[k] + 1}, str(hub / "model.safetensors"), metadata={"format": "pt"})

    _end_to_end(tmp_path, capsys, "fast3r", hub, edit)


# ------------------------------------------------------------------ StreamVGGT: its state dict vs upstream's demo loading
def _small_streamvggt_import(monkeypatch, seed=5):
    """``maskattn.models.streamvggt._import`` made to return its model module with ``StreamVGGT`` a small build
    (``small_vggt``'s partials: the architecture made small for both loaders alike — ours, and upstream's demo lines
    run on the same import)."""
    import maskattn.models.streamvggt as sv
    from maskattn.models.family import _patched
    from maskattn.models.vggt import small_vggt

    real = sv._import

    def _import(root):
        vm, th = real(root)
        full = vm.StreamVGGT

        def small(*args, **kwargs):
            if args or kwargs:  # maskattn's own random build (upstream.build) passes its widths: the class as it is
                return full(*args, **kwargs)
            with _patched(vm, StreamVGGT=full):  # as both loaders call it: StreamVGGT()
                return small_vggt(vm, th, "StreamVGGT", seed)

        vm.StreamVGGT = small  # on this import only (_own_modules drops it after the block)
        return vm, th

    monkeypatch.setattr(sv, "_import", _import)
    return sv


@needs("streamvggt")
def test_streamvggt_state_dict_loads_as_upstreams_demo(tmp_path, monkeypatch):
    from maskattn.models.croco import _own_modules

    sv = _small_streamvggt_import(monkeypatch)
    root = sv.checkout()
    p = tmp_path / "checkpoints.pth"
    with _own_modules(root, extra=("streamvggt",)), _quiet():
        vm, _ = sv._import(root)
        made = vm.StreamVGGT()
        torch.save(made.state_dict(), p)
        ref = vm.StreamVGGT()  # upstream's demo_gradio.py:34-36, on the file this test wrote
        ref.load_state_dict(torch.load(p, map_location="cpu"), strict=True)
        ref.eval()
    ours, how = releases._streamvggt_model(p)
    assert how == "state-dict" and _same(ours, ref) and _same(ours, made) and not ours.training
    x = torch.rand(1, 2, 3, 28, 42, generator=torch.Generator().manual_seed(1))

    def outputs(model):
        with torch.no_grad(), _quiet():
            return [v for r in model.inference(sv._views(x)).ress for v in r.values() if torch.is_tensor(v)]

    out, out_ref = outputs(ours), outputs(ref)
    assert len(out) == len(out_ref) >= 2 and all(torch.equal(a, b) for a, b in zip(out, out_ref))
    # the twin: one tensor changed is seen to differ, in the weights and in the outputs
    state = made.state_dict()
    k = sorted(n for n, v in state.items() if v.is_floating_point() and v.numel() > 1 and "head" in n)[0]
    torch.save({**state, k: state[k] + 1}, p)
    edited = releases._streamvggt_model(p)[0]
    assert not _same(edited, ref) and not all(torch.equal(a, b) for a, b in zip(outputs(edited), out_ref))


@needs("streamvggt")
def test_reconstruct_with_a_streamvggt_state_dict_resumes_and_evaluates(tmp_path, capsys, monkeypatch):
    """StreamVGGT's state dict (its release form), the architecture made small for the loader
    (``_small_streamvggt_import``), end to end (``_end_to_end``)."""
    from maskattn.models.croco import _own_modules

    sv = _small_streamvggt_import(monkeypatch)
    p = tmp_path / "checkpoints.pth"
    with _own_modules(sv.checkout(), extra=("streamvggt",)), _quiet():
        state = sv._import(sv.checkout())[0].StreamVGGT().state_dict()
    torch.save(state, p)
    k = _head_tensor(state)
    _end_to_end(tmp_path, capsys, "streamvggt", p, size=56, edit=lambda: torch.save({**state, k: state[k] + 1}, p))


# ------------------------------------------------------------------ Spann3R: spann3r.pth vs upstream's demo loading
SMALL_SPANN3R_DUST3R = ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', "
                        "img_size=(64, 64), head_type='dpt', output_mode='pts3d', depth_mode=('exp', -inf, inf), "
                        "conf_mode=('exp', 1, inf), enc_embed_dim=32, enc_depth=1, enc_num_heads=2, dec_embed_dim=32, "
                        "dec_depth=10, dec_num_heads=2, landscape_only=True)")  # the dpt head asserts dec_depth > 9


def _small_spann3r_import(monkeypatch, dim=32):
    """``maskattn.models.spann3r._import`` made to return a Spann3R whose memory encoder and attention head are
    small (one block, width ``dim``; its norms ``LayerNorm(dim)``; DPT widths 32), as ``build_spann3r`` makes them: the
    architecture made small for both loaders alike (ours, and upstream's demo lines run on the same import)."""
    import maskattn.models.spann3r as s3

    real = s3._import

    def _import():
        mod, heads = real()
        cls = mod.Spann3R
        memory, attn_head = cls.set_memory_encoder, cls.set_attn_head

        def small_memory(self, **k):
            memory(self, **{**k, "enc_depth": 1, "enc_embed_dim": dim, "out_dim": dim, "enc_num_heads": 2})
            self.norm_q, self.norm_k, self.norm_v = (torch.nn.LayerNorm(dim) for _ in range(3))

        cls.set_memory_encoder = small_memory  # on this import only (_own_modules drops it after the block)
        cls.set_attn_head = lambda self, **k: attn_head(self, enc_embed_dim=2 * dim, out_dim=dim)
        dpt = heads.PixelwiseTaskWithDPT  # DPT widths 32 / 16, as build_spann3r (its class keeps its name)
        init = dpt.__init__
        dpt.__init__ = lambda self, *a, **k: init(self, *a, **{**k, "feature_dim": 32, "last_dim": 16})
        return mod, heads

    monkeypatch.setattr(s3, "_import", _import)
    return s3


@needs("spann3r")
def test_spann3r_pth_loads_as_upstreams_demo(tmp_path, monkeypatch):
    """Upstream's demo.py:81-84: ``Spann3R(dus3r_name=FILE, use_feat=False)`` (FILE a DUSt3R ``.pth`` this test
    wrote, small), then ``load_state_dict(torch.load(ckpt)['model'])``; ours builds that DUSt3R from the same kwargs
    (``landscape_only=True``, as upstream ends up: see ``releases.SPANN3R_DUST3R``) instead of loading FILE."""
    from maskattn.models.croco import _own_modules

    s3 = _small_spann3r_import(monkeypatch)
    path = s3.checkout()
    d3 = tmp_path / "dust3r_small_dpt.pth"
    ckpt = tmp_path / "spann3r.pth"
    with _own_modules(path, extra=("spann3r",)), _quiet(), torch.serialization.safe_globals([argparse.Namespace]):
        mod, _ = s3._import()
        torch.manual_seed(6)
        torch.save({"args": argparse.Namespace(model=SMALL_SPANN3R_DUST3R),
                    "model": mod.AsymmetricCroCo3DStereo(**releases.parse_model_string(SMALL_SPANN3R_DUST3R, "dust3r")[1]
                                                         ).state_dict()}, d3)
        made = mod.Spann3R(dus3r_name=str(d3), use_feat=False)
        for k, v in made.state_dict().items():  # the release file's DUSt3R tensors its own, not FILE's
            if k.startswith("dust3r.") and v.is_floating_point():
                v.add_(0.01 * torch.randn(v.shape))
        torch.save({"model": made.state_dict(), "optimizer": {}, "scaler": {}, "args": argparse.Namespace(lr=1e-4),
                    "epoch": 1}, ckpt)
        ref = mod.Spann3R(dus3r_name=str(d3), use_feat=False)
        ref.load_state_dict(torch.load(ckpt, map_location="cpu")["model"])
        ref.eval()
    kw = releases.parse_model_string(SMALL_SPANN3R_DUST3R, "dust3r")[1]
    ours, how = releases._spann3r_model(ckpt, dust3r_kwargs={**kw, "patch_embed_cls": "PatchEmbedDust3R"})
    assert how == "pth" and _same(ours, ref) and _same(ours, made) and not ours.training
    assert type(ours.dust3r.patch_embed).__name__ == type(ref.dust3r.patch_embed).__name__ == "PatchEmbedDust3R"

    def outputs(model, h=48, w=64):
        x = torch.rand(1, 2, 3, h, w, generator=torch.Generator().manual_seed(1))
        with torch.no_grad(), _quiet():
            preds, _ = model(s3._views(x))
            return [v for r in preds for v in r.values() if torch.is_tensor(v)]

    for h, w in ((48, 64), (64, 48)):  # a portrait clip too: the heads' landscape_only transposition agrees
        out, out_ref = outputs(ours, h, w), outputs(ref, h, w)
        assert len(out) == len(out_ref) >= 4 and all(torch.equal(a, b) for a, b in zip(out, out_ref))
    # the twin: one tensor changed is seen to differ, in the weights and in the outputs
    state = made.state_dict()
    k = sorted(n for n, v in state.items() if v.is_floating_point() and v.numel() > 1 and "downstream_head" in n)[0]
    torch.save({"model": {**state, k: state[k] + 1}}, ckpt)
    edited = releases._spann3r_model(ckpt, dust3r_kwargs={**kw, "patch_embed_cls": "PatchEmbedDust3R"})[0]
    assert not _same(edited, ref) and not all(torch.equal(a, b) for a, b in zip(outputs(edited, h, w), out_ref))


@needs("spann3r")
def test_reconstruct_with_a_spann3r_pth_resumes_and_evaluates(tmp_path, capsys, monkeypatch):
    """Spann3R's ``spann3r.pth`` (its release form), the architecture made small for the loader (``_small_spann3r_import``
    and a small DUSt3R for ``releases.SPANN3R_DUST3R``), end to end (``_end_to_end``)."""
    from maskattn.models.croco import _own_modules

    s3 = _small_spann3r_import(monkeypatch)
    kw = {**releases.parse_model_string(SMALL_SPANN3R_DUST3R, "dust3r")[1], "patch_embed_cls": "PatchEmbedDust3R"}
    monkeypatch.setattr(releases, "SPANN3R_DUST3R", kw)
    d3, ckpt = tmp_path / "dust3r_small_dpt.pth", tmp_path / "spann3r.pth"
    with _own_modules(s3.checkout(), extra=("spann3r",)), _quiet(), \
            torch.serialization.safe_globals([argparse.Namespace]):
        mod, _ = s3._import()
        torch.manual_seed(6)
        torch.save({"args": argparse.Namespace(model=SMALL_SPANN3R_DUST3R),
                    "model": mod.AsymmetricCroCo3DStereo(**releases.parse_model_string(SMALL_SPANN3R_DUST3R, "dust3r")[1]
                                                         ).state_dict()}, d3)
        state = mod.Spann3R(dus3r_name=str(d3), use_feat=False).state_dict()
    torch.save({"model": state}, ckpt)
    k = _head_tensor(state, "downstream_head")
    _end_to_end(tmp_path, capsys, "spann3r", ckpt, size=32, edit=lambda: torch.save({"model": {**state, k: state[k] + 1}}, ckpt))
