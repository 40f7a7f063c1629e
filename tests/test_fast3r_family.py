"""Fast3R (facebookresearch/fast3r) under the plain ``with mask_dynamic(model, masks):`` on its own code (a small
random build, CPU; ``maskattn.models.fast3r``), called as it is: ``model(views)`` with S view dicts.

All views in one pass: the encoder's view-major ``cat`` (B ≥ 2 included), the decoder's global attention over the
``cat`` of every view's tokens and the heads' view-major ``rearrange`` are followed by the keys' origins. Its heads
are DPT (convolutions across tokens), so its outputs are exact at static pixels with ``heads=True``; under the
plain block attention and tokens are exact and verify reports the outputs moved. Each with its twin. Skipped
unless ``MASKATTN_FAST3R_PATH`` names a checkout (docs/MODELS.md).
"""

from __future__ import annotations

import pytest
import torch

from maskattn import mask_dynamic, verify
from maskattn.models.upstream import availability, build

pytestmark = pytest.mark.exactness

AVAILABLE = availability(("fast3r",))["fast3r"]
H, W, P, S = 32, 48, 16, 3


@pytest.fixture(scope="module")
def fam():
    if AVAILABLE is not None:
        pytest.skip(AVAILABLE)
    return build("fast3r", seed=0)


def _masks(B):
    masks = torch.zeros(B, S, H, W, dtype=torch.bool)
    masks[:, 0, :P, :P] = True
    masks[:, S - 1, P:, 2 * P:] = True
    if B > 1:
        masks[1, 0] = False
        masks[1, 0, P:, P:2 * P] = True
    return masks


def _changed(images, masks, seed=7):
    other = images.clone()
    noise = torch.rand(images.shape, generator=torch.Generator().manual_seed(seed))
    m = masks[:, :, None].expand_as(images)
    other[m] = noise[m]
    return other


def _moved(a, b, masks):
    out = {}
    for s in range(len(a)):
        st = ~masks[:, s]
        for k in a[s]:
            sel = st[..., None].expand_as(a[s][k]) if a[s][k].ndim == 4 else st
            out[f"[{s}].{k}"] = not torch.equal(a[s][k][sel], b[s][k][sel])
    return out


@pytest.mark.parametrize("B, order", [(1, [0, 1, 2]), (2, [2, 0, 1])])
def test_heads_true_every_output_exact_at_static_pixels(fam, B, order):
    images = fam.example(frames=S, height=H, width=W, batch=B)[:, order]
    masks = _masks(B)[:, order]
    other = _changed(images, masks)
    with torch.no_grad():
        with mask_dynamic(fam.model, masks, heads=True) as session:
            a, b = fam.run(fam.model, images), fam.run(fam.model, other)
        c, d = fam.run(fam.model, images), fam.run(fam.model, other)
    moved = _moved(a, b, masks)
    assert len(moved) == 4 * S and not any(moved.values()), moved
    assert set(session.stats_heads) == {"downstream_head", "downstream_head_local"}
    assert all(_moved(c, d, masks).values())  # twin: without the block every output moves


def test_verify_certifies_heads_true_and_reports_the_plain_dpt_outputs_moved(fam):
    images = fam.example(frames=S, height=H, width=W)
    report = verify(fam.model, images, _masks(1), call=fam.run, seeds=1, heads=True)
    assert report.exact and report.max_masked_weight == 0.0 and report.tokens_exact, str(report)
    assert all(o.identical and o.moves_unmasked for o in report.outputs), str(report)
    plain = verify(fam.model, images, _masks(1), call=fam.run, seeds=1)
    assert plain.attention_exact and plain.tokens_exact and plain.max_masked_weight == 0.0, str(plain)
    assert not plain.exact  # twin: the DPT heads carry dynamic tokens into static pixels without heads=True
