"""Compiled flex stays compiled or is refused (issue 35, defect 2): never dynamo's silent unfused fallback.

Dynamo keeps ``recompile_limit`` (8) graphs of flex_attention; past that it runs the call eagerly, materialising
every score. The policy (static shapes, one graph per call signature) is tested here without compiling — torch.compile
is replaced by a recorder around the eager kernel and the CPU is treated as a compiled device — because compiling
flex on the CPU costs tens of seconds per shape.
"""

from __future__ import annotations

import pytest
import torch

from maskattn.errors import MaskAttnError
from maskattn.masking import backends


@pytest.fixture
def fake_compile(monkeypatch):
    """torch.compile recorded, not run: the eager flex_attention under the options and config it was given."""
    from torch.nn.attention import flex_attention as fa

    made, calls = [], []

    def compile_(fn, **kw):
        made.append(kw)

        def run(*a, **k):
            calls.append(torch._dynamo.config.fail_on_recompile_limit_hit)
            return fa.flex_attention(*a, **k)
        return run

    monkeypatch.setattr(backends, "_compiler", compile_)
    monkeypatch.setattr(backends, "COMPILED_ON", ("cpu",))
    monkeypatch.setattr(backends, "_COMPILED", {})
    monkeypatch.setattr(backends, "_SIGNATURES", {})
    return made, calls


def _call(n_keys, dtype=torch.float32):
    q = torch.randn(1, 2, 4, 8, dtype=dtype)
    k = torch.randn(1, 2, n_keys, 8, dtype=dtype)
    keep = torch.ones(1, n_keys, dtype=torch.bool)
    keep[0, 0] = False
    with torch.no_grad():
        return backends.flex_sdpa(q, k, k, backends.flex_block_mask(keep, 4))


def test_one_signature_compiles_once_static_and_fails_loudly_on_a_hidden_recompile(fake_compile):
    made, calls = fake_compile
    for _ in range(12):
        _call(16)
    assert made == [{"dynamic": False}]  # the explicit policy: static shapes
    assert backends.flex_compiles("cpu") == 1
    assert calls == [True] * 12  # dynamo would raise, not fall back, on a recompile the count did not foresee


def test_the_signature_past_the_recompile_limit_is_refused(fake_compile, monkeypatch):
    with torch._dynamo.config.patch(recompile_limit=8):
        for n in range(8):
            _call(16 + n)  # eight signatures: each its own graph
        with pytest.raises(MaskAttnError, match="recompile_limit = 8.*signature #9.*unfused"):
            _call(99)
        assert backends.flex_compiles("cpu") == 8
        _call(16)  # twin: a signature already compiled still runs


def test_twin_a_new_dtype_is_a_new_signature(fake_compile, monkeypatch):
    with torch._dynamo.config.patch(recompile_limit=1):
        _call(16)
        with pytest.raises(MaskAttnError, match="signature #2"):
            _call(16, torch.bfloat16)


def test_dynamos_own_limit_hit_becomes_a_refusal(fake_compile, monkeypatch):
    def hit(*a, **k):
        raise torch._dynamo.exc.FailOnRecompileLimitHit("recompile_limit reached")

    monkeypatch.setattr(backends, "_COMPILED", {"cpu": hit})
    with pytest.raises(MaskAttnError, match="dynamo hit its recompile limit"):
        _call(16)


def test_on_the_cpu_flex_is_never_compiled(monkeypatch):
    monkeypatch.setattr(backends, "_compiler", lambda *a, **k: pytest.fail("compiled on the CPU"))
    _call(16)
