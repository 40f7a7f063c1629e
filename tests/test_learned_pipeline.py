"""Issue 22 item 4: the learned model in the pipeline — ``maskattn reconstruct --model learned`` runs its shipped
weights by default, ``--checkpoint FILE`` a retrained file through the checked loader, ``--random-init`` untrained
ones; the weights' content digest decides resume; a bad file is a MaskAttnError (exit 2) and nothing in it runs.

The wrapper (``maskattn.models.learned_reconstructor.LearnedChunkReconstructor``) is checked against the network itself: at the
training size the network gets the frames' very pixels and its outputs come back unchanged; gating keeps every
static output bit-identical when the masked pixels change, at the training size and through a resize.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.numpy import load_file as load_numpy
from safetensors.torch import load_file, save_file

from maskattn.cli.main import main
from maskattn.models.checkpoint import SHIPPED, load_learned
from maskattn.models.learned_reconstructor import SHIPPED_CHECKPOINT, learned_geometry, learned_reconstructor
from maskattn.testing import synthetic_sequence

CHUNKS = ["--chunk", "8", "--overlap", "4"]


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A 24-frame `maskattn synth` folder at the model's training size, and its prior."""
    _, record = load_learned()
    d = tmp_path_factory.mktemp("learned")
    H, W = record["size"]
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "24", "--size", str(H), str(W)]) == 0
    assert main(["prior", "--instances", str(d / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(d / "s" / "onsets.json"), "--out", str(d / "p")]) == 0
    return d


def _reconstruct(clip, out, *extra, variant="none"):
    masks = [] if variant == "none" else ["--masks", str(clip / "p" / variant)]
    return main(["reconstruct", "--frames", str(clip / "s" / "frames"), *masks, "--model", "learned", "--variant",
                 variant, *CHUNKS, "--out", str(out), *extra])


def _summary(run):
    return json.loads((run / "summary.json").read_text())


def _with_one_tensor_changed(path, name="depth_head.out.bias", by=0.05):
    """A copy of the shipped weights, its metadata kept, with one tensor changed."""
    with safe_open(str(SHIPPED), framework="pt") as f:
        meta = f.metadata()
    state = load_file(str(SHIPPED))
    state[name] = state[name] + by
    save_file(state, str(path), metadata=meta)
    return path


@pytest.fixture(scope="module")
def baseline(clip):
    run = clip / "none"
    assert _reconstruct(clip, run) == 0
    return run


def test_reconstruct_runs_the_shipped_weights_by_default(baseline):
    s = _summary(baseline)
    assert s["reconstructor"] == "learned" and s["checkpoint"] == SHIPPED_CHECKPOINT and s["variant"] == "none"
    assert s["intrinsics_source"] == "network" and s["is_network"] and s["num_chunks"] == 5
    with safe_open(str(baseline / "chunks" / "chunk_000.safetensors"), "np") as f:
        ident = json.loads(f.metadata()["maskattn.provenance"])["reconstructor"]
    from maskattn.recon.weights import checkpoint_digest

    assert ident["params"]["model"]["checkpoint_sha256"] == checkpoint_digest(SHIPPED)  # the weights by content
    assert ident["extra"]["model"] == "maskattn.models.learned.LearnedReconstructor"


def test_reconstruct_gating_with_heads(clip, capsys):
    run = clip / "cumulative"
    assert _reconstruct(clip, run, "--heads", variant="cumulative") == 0
    s = _summary(run)
    assert s["reconstructor"] == "learned" and s["checkpoint"] == SHIPPED_CHECKPOINT
    assert s["variant"] == "cumulative" and s["suppression"] == "gating" and s["heads"] is True
    # the masks reached the network: the gated chunks are not the baseline's
    a = load_numpy(str(clip / "none" / "chunks" / "chunk_000.safetensors"))
    b = load_numpy(str(run / "chunks" / "chunk_000.safetensors"))
    assert not np.array_equal(a["depth"], b["depth"])


def test_resume_reuses_chunks_and_a_changed_checkpoint_recomputes_them(baseline, clip, tmp_path, capsys):
    capsys.readouterr()
    assert _reconstruct(clip, baseline) == 0  # identical: every chunk reused, the run kept as it was
    assert "reused 5 of 5 saved chunks" in capsys.readouterr().out
    before = load_numpy(str(baseline / "chunks" / "chunk_000.safetensors"))["depth"]
    changed = _with_one_tensor_changed(tmp_path / "retrained.safetensors")
    assert _reconstruct(clip, baseline, "--checkpoint", str(changed)) == 2  # another option: refused by name
    assert "--checkpoint" in capsys.readouterr().err
    assert _reconstruct(clip, baseline, "--checkpoint", str(changed), "--overwrite") == 0
    s = _summary(baseline)
    assert s["checkpoint"] == str(changed) and s["resume"]["reused"] == 0
    assert not np.array_equal(before, load_numpy(str(baseline / "chunks" / "chunk_000.safetensors"))["depth"])
    # twin: the same file again reuses every chunk
    capsys.readouterr()
    assert _reconstruct(clip, baseline, "--checkpoint", str(changed)) == 0
    assert "reused 5 of 5 saved chunks" in capsys.readouterr().out
    # the same path rewritten in place with other contents: its digest differs, every chunk is recomputed
    _with_one_tensor_changed(changed, name="camera_head.mlp.4.bias", by=0.01)
    assert _reconstruct(clip, baseline, "--checkpoint", str(changed)) == 0
    s = _summary(baseline)
    assert s["resume"]["reused"] == 0
    assert all("checkpoint_sha256" in r["reason"] for r in s["resume"]["recomputed"]), s["resume"]


def _wrong_shapes(path):
    with safe_open(str(SHIPPED), framework="pt") as f:
        meta = f.metadata()
    state = load_file(str(SHIPPED))
    state["depth_head.out.bias"] = torch.zeros(3)
    save_file(state, str(path), metadata=meta)


def _plain_pickle(path):
    torch.save(load_file(str(SHIPPED)), str(path))


class _Runs:
    def __reduce__(self):
        return (open, (str(_Runs.marker), "w"))


def _code_pickle(path):
    import pickle

    path.write_bytes(pickle.dumps({"weights": _Runs()}))


@pytest.mark.parametrize("make,name,says", [(_wrong_shapes, "w.safetensors", "mismatched shapes"),
                                            (_plain_pickle, "w.pt", "python -m maskattn.models.train"),
                                            (_code_pickle, "w.safetensors", "python -m maskattn.models.train")])
def test_a_bad_checkpoint_is_refused(clip, tmp_path, capsys, make, name, says):
    _Runs.marker = tmp_path / "ran"
    bad = tmp_path / name
    make(bad)
    assert not _Runs.marker.exists()
    assert _reconstruct(clip, tmp_path / "r", "--checkpoint", str(bad)) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err, err
    assert not _Runs.marker.exists() and not (tmp_path / "r").exists()


def test_twin_the_code_pickle_would_run_if_unpickled(tmp_path):
    import pickle

    _Runs.marker = tmp_path / "ran"
    _code_pickle(tmp_path / "w.safetensors")
    pickle.loads((tmp_path / "w.safetensors").read_bytes()).get("weights").close()
    assert _Runs.marker.exists()


def test_random_init_and_checkpoint_together_is_refused(clip, tmp_path, capsys):
    assert _reconstruct(clip, tmp_path / "r", "--random-init", "--checkpoint", str(SHIPPED)) == 2
    assert "--random-init or --checkpoint" in capsys.readouterr().err


def test_random_init_is_untrained_and_recorded():
    seq = synthetic_sequence(num_frames=4, size=(48, 64), seed=0)
    idx = np.arange(4)
    untrained = learned_reconstructor(random_init=True, seed=0)
    assert untrained.checkpoint == "random-init" and untrained.intrinsics_source == "nominal"
    shipped = learned_reconstructor()
    a, b = untrained(idx, seq.rgb, None), shipped(idx, seq.rgb, None)
    assert not np.array_equal(a.depth, b.depth) and shipped.intrinsics_source == "network"


# --- the wrapper against the network itself -------------------------------------------------------------------

def _clip(size, n=4):
    seq = synthetic_sequence(num_frames=40, size=size, seed=0, motion="walk")
    idx = np.arange(10, 10 + 2 * n, 2)  # a hand and a carried object in view
    return idx, seq.rgb[idx], seq.dynamic()[idx]


def test_at_the_training_size_the_network_gets_the_frames_and_its_outputs_come_back_unchanged():
    recon = learned_reconstructor()
    idx, rgb, masks = _clip(recon.size)
    geo = recon.geometry(rgb.shape[1:3])
    x = geo.images(rgb)
    assert torch.equal(x, torch.from_numpy(rgb).permute(0, 3, 1, 2).float().div(255))
    assert np.array_equal(geo.masks(masks), masks)
    out = recon(idx, rgb, None)
    with torch.no_grad():
        net = recon.model(x[None])
    assert np.array_equal(out.depth, net["depth"][0].numpy()) and np.array_equal(out.conf, net["depth_conf"][0].numpy())
    assert np.array_equal(out.cam2world, net["cam2world"][0].double().numpy())
    H, W = recon.size
    assert np.allclose(out.intrinsics[:, 0, 0], net["focal"][0].double().numpy())
    assert np.allclose(out.intrinsics[:, :2, 2], [W / 2, H / 2]) and np.allclose(out.intrinsics[:, 0, 0], out.intrinsics[:, 1, 1])


def test_twin_a_resize_to_the_same_size_would_widen_the_masks():
    from maskattn.tokens import Resize

    _, rgb, masks = _clip((48, 64))
    assert not np.array_equal(Resize((48, 64), "bicubic")(masks), masks)


def test_portrait_frames_are_centre_cropped_and_the_cut_rows_come_back_invalid():
    recon = learned_reconstructor()
    H, W = recon.size
    idx, rgb, _ = _clip((2 * H + 32, W))  # resized size = the frames' (width already W): a crop only
    geo = recon.geometry(rgb.shape[1:3])
    top = geo.crop_top
    assert geo.network == (H, W) and top == (2 * H + 32 - H) // 2
    cut = torch.from_numpy(rgb[:, top:top + H]).permute(0, 3, 1, 2).contiguous().float().div(255)
    assert torch.equal(geo.images(rgb), cut)  # the very rows, in the same (contiguous) layout
    out = recon(idx, rgb, None)
    with torch.no_grad():
        net = recon.model(cut[None])
    assert np.array_equal(out.depth[:, top:top + H], net["depth"][0].numpy())
    assert (out.depth[:, :top] == 0).all() and (out.depth[:, top + H:] == 0).all()
    assert np.allclose(out.intrinsics[:, 1, 2], top + H / 2) and np.allclose(out.intrinsics[:, 0, 2], W / 2)


@pytest.mark.parametrize("scale", [1, 2])
def test_gating_keeps_static_outputs_when_the_masked_pixels_change(scale):
    recon = learned_reconstructor(heads=True)
    H, W = recon.size
    idx, rgb, masks = _clip((scale * H, scale * W))
    other = rgb.copy()
    other[masks] = np.random.default_rng(0).integers(0, 256, (int(masks.sum()), 3), dtype=np.uint8)
    a, b = recon(idx, rgb, masks, "gating"), recon(idx, other, masks, "gating")
    geo = recon.geometry(rgb.shape[1:3])
    static = geo.to_frames(~geo.masks(masks), False)  # frame pixels whose network pixel is static
    assert static.any() and np.array_equal(a.cam2world, b.cam2world) and np.array_equal(a.intrinsics, b.intrinsics)
    assert np.array_equal(a.depth[static], b.depth[static])
    # twin: without gating the same change moves the poses and the static depth
    c, d = recon(idx, rgb, masks, "none"), recon(idx, other, masks, "none")
    assert not np.array_equal(c.cam2world, d.cam2world) and not np.array_equal(c.depth[static], d.depth[static])


def test_geometry_refuses_what_the_network_cannot_take():
    from maskattn.errors import MaskAttnError

    with pytest.raises(MaskAttnError):
        learned_geometry((4, 640), (48, 64))  # height rounds to no patch
    with pytest.raises(MaskAttnError):
        learned_geometry((48, 64), (50, 64))  # not a multiple of the patch


def test_the_forward_keeps_every_tensor_on_the_inputs_device():
    # the meta device stands in for CUDA here: a tensor the forward made on the CPU would not mix with it
    from maskattn.models import LearnedReconstructor

    model = LearnedReconstructor().to("meta")
    out = model(torch.rand(1, 3, 3, 48, 64, device="meta"))
    assert {v.device.type for v in out.values()} == {"meta"}

    class MakesACpuTensor(torch.nn.Module):  # twin: the probe catches what the forward did before
        def forward(self, x):
            return x + torch.tensor([1.0, 0.0, 0.0])

    with pytest.raises(RuntimeError):
        MakesACpuTensor()(torch.rand(2, 3, device="meta"))


def test_bf16_on_the_cpu_gives_finite_outputs_close_to_fp32():
    from maskattn.recon.device import resolve

    idx, rgb, _ = _clip((48, 64))
    a = learned_reconstructor()(idx, rgb, None)
    b = learned_reconstructor(placement=resolve("cpu", "bf16"))(idx, rgb, None)
    assert b.depth.dtype == np.float32 and np.isfinite(b.depth).all() and np.isfinite(b.intrinsics).all()
    assert not np.array_equal(a.depth, b.depth)  # the precision did change the forward
    assert np.median(np.abs(b.depth / a.depth - 1)) < 0.05


def test_a_non_finite_focal_is_refused_and_given_intrinsics_replace_it():
    from maskattn.errors import MaskAttnError
    from maskattn.models import LearnedReconstructor
    from maskattn.models.learned_reconstructor import LearnedChunkReconstructor

    model = LearnedReconstructor()
    with torch.no_grad():
        model.camera_head.mlp[4].bias[9] = float("inf")  # log focal → focal = inf
    idx, rgb, _ = _clip((48, 64))
    with pytest.raises(MaskAttnError, match="focal"):
        LearnedChunkReconstructor(model, (48, 64))(idx, rgb, None)
    # twin: the same network with the frames' K given runs, and records that K
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    out = LearnedChunkReconstructor(model, (48, 64), intrinsics=K)(idx, rgb, None)
    assert np.array_equal(out.intrinsics, np.broadcast_to(K, (4, 3, 3)))
