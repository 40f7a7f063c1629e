"""The plain ``with mask_dynamic(model, masks):`` on the real upstream code of VGGT, π³, Depth Anything 3 and
MapAnything (random weights, CPU): no ``patch_size``, ``skip`` or ``layout``; ``verify`` certifies attention
and tokens exact on each, and the outputs whose heads read only special tokens are bit-identical.

DA3 is on PyPI and runs in CI; the others run where their checkouts are named by ``MASKATTN_VGGT_PATH``,
``MASKATTN_PI3_PATH``, ``MASKATTN_MAPANYTHING_PATH`` (+ ``MASKATTN_DINOV2_PATH``) and skip with that
reason elsewhere (see README, "Supported model families").
"""

from __future__ import annotations

import pytest
import torch

from maskattn import mask_dynamic, verify
from maskattn.errors import LayoutError
from maskattn.testing.families import FAMILIES, availability, build
from tests.conftest import as_test_layout  # noqa: E402

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

AVAILABLE = availability()
H, W = 56, 70

# Outputs that only special tokens feed (from reading each head): they must be bit-identical with heads=False.
SPECIAL_ONLY = {"vggt": ["pose_enc"], "da3": ["extrinsics", "intrinsics"], "pi3": ["local_points", "conf"],
                "mapanything": ["[1]."]}  # MapAnything: the view without dynamic pixels, every output


def _masks(S):
    masks = torch.zeros(1, S, H, W, dtype=torch.bool)
    masks[0, 0, :14, :28] = True
    masks[0, S - 1, 28:42, 42:56] = True
    return masks


@pytest.fixture(scope="module", params=FAMILIES)
def family(request):
    if AVAILABLE[request.param] is not None:
        pytest.skip(AVAILABLE[request.param])
    return build(request.param, seed=0)


def test_plain_block_is_exact_in_attention_and_tokens(family):
    S = 3  # three views: DA3 reorders its views from three on
    images = as_test_layout(family.example(frames=S, height=H, width=W))
    report = verify(family.model, images, _masks(S), call=family.run, seeds=1)
    assert report.attention_exact and report.max_masked_weight == 0.0, str(report)
    assert report.tokens_exact, str(report)
    for prefix in SPECIAL_ONLY[family.name]:
        checks = [o for o in report.outputs if o.name.startswith(prefix)]
        assert checks and all(o.identical for o in checks), str(report)
        assert any(o.moves_unmasked for o in checks)  # twin: unmasked, the same pixel change moves them


def test_plain_block_refuses_masks_at_another_resolution(family):
    images = as_test_layout(family.example(frames=2, height=H, width=W))
    with pytest.raises(LayoutError, match="resolution"):
        with torch.no_grad(), mask_dynamic(family.model, torch.zeros(1, 2, H - 14, W, dtype=torch.bool)):
            family.run(family.model, images)


def test_da3_reordering_is_followed_by_the_origins_even_without_its_adapters_wrapper():
    """DA3 moves a reference view to the front inside its forward. The keys' origins move with the tokens, so the
    masks follow the reordering with or without the adapter's wrapper (which now only reports it): the same
    outputs, exact in attention and tokens."""
    if AVAILABLE["da3"] is not None:
        pytest.skip(AVAILABLE["da3"])
    from maskattn.masking.adapters import da3

    fam = build("da3", seed=0)
    images = as_test_layout(fam.example(frames=3, height=H, width=W))
    original = da3.plan

    def without_scope(model):
        plan = original(model)
        plan.scopes = []
        return plan

    da3.plan = without_scope
    try:
        report = verify(fam.model, images, _masks(3), call=fam.run, seeds=1)
        with torch.no_grad(), mask_dynamic(fam.model, _masks(3)):
            bare = fam.run(fam.model, images)
    finally:
        da3.plan = original
    assert report.attention_exact and report.tokens_exact, str(report)
    with torch.no_grad(), mask_dynamic(fam.model, _masks(3)) as session:
        wrapped = fam.run(fam.model, images)
    assert session.view_order.startswith("followed")
    assert all(torch.equal(bare[k], wrapped[k]) for k in wrapped if isinstance(wrapped[k], torch.Tensor))


def test_cli_verify_certifies_the_stand_in_and_a_pypi_family(capsys):
    from maskattn.cli.main import main

    assert main(["verify", "--model", "standin", "--num-frames", "2", "--size", "28", "28", "--seeds", "1"]) == 0
    assert "exact: True" in capsys.readouterr().out
    if AVAILABLE["da3"] is None:
        assert main(["verify", "--model", "da3", "--seeds", "1"]) == 0
        out = capsys.readouterr().out
        assert "largest weight on a masked key 0.0" in out and "static / special tokens: bit-identical" in out
