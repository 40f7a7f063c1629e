"""Mode-free replay (``maskattn.masking.sdpa_door``): a replayed attention module whose recorded calls all came
through ``F.scaled_dot_product_attention`` runs without the watcher's mode, and stays exact or is refused.

Each check has its twin: the same comparison on a run that must differ (no block, an ineligible model, a call
made where the door does route it), so that none passes for want of being able to fail.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn
from torch.nn.functional import scaled_dot_product_attention as sdpa_bound  # bound at import: not the door

from benchmarks.bench_replay import Research, _research_case
from maskattn import mask_dynamic
from maskattn.errors import LayoutError
from maskattn.masking import sdpa_door, watch
from tests.conftest import perturb, token_grid
from tests.test_attention_patterns import PATTERNS, Frames, _case

pytestmark = pytest.mark.exactness

BUILTIN = torch._C._nn.scaled_dot_product_attention
STYLES = ("door", "bound", "c", "softmax")  # how a block calls its attention


class StyleBlock(nn.Module):
    """bench_replay's research Block (pre-norm attention, heads folded into the batch, an MLP inside), its
    attention written in ``style``: ``door`` F.scaled_dot_product_attention, ``bound`` a name imported from
    torch.nn.functional, ``c`` torch._C._nn.scaled_dot_product_attention, ``softmax`` by hand."""

    def __init__(self, C: int, heads: int, style: str = "door"):
        super().__init__()
        self.heads, self.style, self.n1, self.n2 = heads, style, nn.LayerNorm(C), nn.LayerNorm(C)
        self.qkv, self.proj = nn.Linear(C, 3 * C), nn.Linear(C, C)
        self.mlp = nn.Sequential(nn.Linear(C, 4 * C), nn.GELU(), nn.Linear(4 * C, C))
        self.side = None  # a callable run inside the forward (the thread tests)

    def forward(self, x):
        R, N, C = x.shape
        q, k, v = self.qkv(self.n1(x)).reshape(R, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = (t.reshape(R * self.heads, N, C // self.heads) for t in (q, k, v))
        if self.side is not None:
            self.side()
        if self.style == "door":
            o = F.scaled_dot_product_attention(q, k, v)
        elif self.style == "bound":
            o = sdpa_bound(q, k, v)
        elif self.style == "c":
            o = torch._C._nn.scaled_dot_product_attention(q, k, v)
        else:
            o = torch.softmax(q @ k.transpose(-2, -1) * (C // self.heads) ** -0.5, -1) @ v
        o = o.reshape(R, self.heads, N, C // self.heads)
        x = x + self.proj(o.transpose(1, 2).reshape(R, N, C))
        return x + self.mlp(self.n2(x))


def _research(styles=("door",) * 4, C=32, heads=2, patch=16):
    model = Research(C=C, heads=heads, patch=patch)
    torch.manual_seed(1)
    model.blocks = nn.ModuleList(StyleBlock(C, heads, s) for s in styles)
    return model.eval()


def _small_case(S=2, size=64):
    return _research_case(S=S, size=size)


class Probe:
    """Counts the torch ops the watcher's mode sees."""

    def __init__(self, monkeypatch):
        self.n, original = 0, watch.Watcher.__torch_function__

        def counting(mode, func, types, args=(), kwargs=None):
            self.n += 1
            return original(mode, func, types, args, kwargs)

        monkeypatch.setattr(watch.Watcher, "__torch_function__", counting)


def _replayed(model, images, masks, probe=None):
    """(followed output, replayed output, replayed output on perturbed dynamic pixels, mode ops on replay, session)."""
    other = perturb(images, masks, 7)
    with torch.no_grad():
        with mask_dynamic(model, masks, replay=False):
            followed = model(images)
        with mask_dynamic(model, masks) as session:
            model(images)  # records this geometry
            if probe is not None:
                probe.n = 0
            a = model(images)
            ops = probe.n if probe is not None else None
            b = model(other)
    return followed, a, b, ops, session


def _static(masks, P=16):
    return ~token_grid(masks, P).flatten(2)  # (B, S, N)


# ---------------------------------------------------------------- (a) exact: replayed == followed, static unmoved
def test_research_block_replayed_mode_free_is_the_followed_forward_to_the_bit(monkeypatch):
    images, masks = _small_case()
    model = _research()
    probe = Probe(monkeypatch)
    followed, a, b, ops, session = _replayed(model, images, masks, probe)
    assert session.replayed == 2 and ops == 0
    assert torch.equal(followed, a)
    static = _static(masks)
    assert torch.equal(a[static], b[static])
    with torch.no_grad():  # twin: without the block the static tokens move
        assert not torch.equal(model(images)[static], model(perturb(images, masks, 7))[static])


@pytest.mark.parametrize("name", list(PATTERNS))
def test_every_pattern_replayed_is_its_followed_forward_to_the_bit(name):
    images, masks = _case(B=1, S=4)
    model = Frames(PATTERNS[name]()).eval()
    followed, a, b, _, session = _replayed(model, images, masks)
    assert session.replayed == 2 and torch.equal(followed, a)
    static = ~token_grid(masks, 4).flatten(2)
    assert torch.equal(a[static], b[static])
    with torch.no_grad():  # twin
        assert not torch.equal(model(images)[static], model(perturb(images, masks, 7))[static])


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(styles=st.lists(st.sampled_from(STYLES), min_size=4, max_size=4), seed=st.integers(0, 2 ** 16))
def test_any_mix_of_call_styles_replays_exactly_and_mode_free_only_where_all_come_through_the_door(
        monkeypatch, styles, seed):
    images, masks = _small_case()
    masks = masks.roll(int(np.random.default_rng(seed).integers(0, 32)), dims=-1)
    model = _research(tuple(styles))
    probe = Probe(monkeypatch)
    followed, a, b, ops, session = _replayed(model, images, masks, probe)
    static = _static(masks)
    assert session.replayed == 2 and torch.equal(followed, a) and torch.equal(a[static], b[static])
    # every op of a watched block passes the mode; none of a door block's does
    assert (ops == 0) == all(s == "door" for s in styles), (styles, ops)


# ---------------------------------------------------------------- (b) the mode sees nothing of an eligible replay
def test_a_replayed_forward_of_an_eligible_model_passes_no_op_through_the_mode(monkeypatch):
    images, masks = _case(B=1, S=4)
    model = Frames(PATTERNS["heads folded, SDPA"]()).eval()
    probe = Probe(monkeypatch)
    *_, ops, session = _replayed(model, images, masks, probe)
    assert session.replayed == 2 and ops == 0


def test_twin_sdpa_bound_at_import_is_still_watched_and_exact(monkeypatch):
    images, masks = _small_case()
    model = _research(("door", "bound", "door", "door"))
    probe = Probe(monkeypatch)
    followed, a, b, ops, session = _replayed(model, images, masks, probe)
    assert ops > 0 and session.replayed == 2
    assert torch.equal(followed, a) and torch.equal(a[_static(masks)], b[_static(masks)])


# ---------------------------------------------------------------- (c) a path changed after recording is refused
@pytest.mark.parametrize("later", ["bound", "c", "softmax"])
def test_a_module_that_leaves_the_door_after_recording_is_refused_not_unmasked(later):
    images, masks = _small_case()
    model = _research()
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)  # recorded: every call through the door
    model.blocks[1].style = later
    with pytest.raises(LayoutError, match=r"blocks\.1: 1 attention call.*replay=False"), torch.no_grad(), \
            mask_dynamic(model, masks):
        model(images)
    assert F.scaled_dot_product_attention is BUILTIN and not getattr(watch.DOOR_TLS, "stack", None)
    with torch.no_grad(), mask_dynamic(model, masks, replay=False) as session:  # the fix the error names
        a, b = model(images), model(perturb(images, masks, 7))
    assert session.replayed == 0 and torch.equal(a[_static(masks)], b[_static(masks)])


def test_twin_the_same_module_kept_on_the_door_replays():
    images, masks = _small_case()
    model = _research()
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    model.blocks[1].style = "door"
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        model(images)
    assert session.replayed == 1


# ---------------------------------------------------------------- (d) a user's own replacement
def test_a_users_replacement_runs_inside_the_block_and_is_installed_after_it(monkeypatch):
    images, masks = _small_case()
    model = _research()
    seen, inside = [], []

    def mine(*args, **kwargs):
        seen.append(1)
        return BUILTIN(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", mine)
    model.blocks[0].side = lambda: inside.append(F.scaled_dot_product_attention)
    followed, a, b, _, session = _replayed(model, images, masks)
    assert F.scaled_dot_product_attention is mine
    assert len(seen) == 4 * 4 and session.replayed == 2  # 4 calls a forward: followed, recorded, 2 replayed
    assert torch.equal(followed, a) and torch.equal(a[_static(masks)], b[_static(masks)])
    # inside a replay=False block the attribute is left alone; where the forward may be replayed it holds the door
    assert inside[0] is mine and len(inside) == 4 and all(f is sdpa_door.door for f in inside[1:])
    seen.clear()
    bound = _research(("bound",) * 4)
    _replayed(bound, images, masks)
    assert not seen  # twin: a model that never looks the attribute up never runs it


def test_without_a_replacement_the_builtin_is_back_after_the_block():
    images, masks = _small_case()
    model = _research()
    _replayed(model, images, masks)
    assert F.scaled_dot_product_attention is BUILTIN


# ---------------------------------------------------------------- (e) other threads pass straight through
def _threaded_call(q, k, v, out: list):
    out.append(F.scaled_dot_product_attention(q, k, v))


def test_another_thread_calling_sdpa_during_a_replayed_block_is_untouched():
    images, masks = _small_case()
    model = _research()
    g = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(2, 5, 8, generator=g) for _ in range(3))
    expected, got, holders = BUILTIN(q, k, v), [], []

    def side():
        holders.append(F.scaled_dot_product_attention)
        t = threading.Thread(target=_threaded_call, args=(q, k, v, got))
        t.start()
        t.join()

    followed, *_ = _replayed(model, images, masks)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        model.blocks[0].side = side
        a = model(images)
    model.blocks[0].side = None
    assert session.replayed == 1 and holders[-1] is sdpa_door.door  # the other thread met the door …
    assert len(got) == 1 and torch.equal(got[0], expected)  # … and went straight through it
    assert torch.equal(a, followed)


def test_twin_the_same_call_in_the_blocks_own_thread_is_routed_to_the_session():
    images, masks = _small_case()
    model = _research()
    g = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(2, 5, 8, generator=g) for _ in range(3))
    _replayed(model, images, masks)
    got = []
    with pytest.raises(LayoutError, match="replay=False"), torch.no_grad(), mask_dynamic(model, masks):
        model.blocks[0].side = lambda: _threaded_call(q, k, v, got)  # this thread: the door masks it as a call
        try:
            model(images)
        finally:
            model.blocks[0].side = None
    assert not got  # refused: a call the recording did not make (rows × keys differ)


# ---------------------------------------------------------------- an exception inside a mode-free module
def test_an_exception_inside_a_mode_free_module_leaves_the_attribute_and_the_mode_as_they_were():
    images, masks = _small_case()
    model = _research()
    followed, *_ = _replayed(model, images, masks)
    held = []

    def boom():
        held.append(F.scaled_dot_product_attention)
        raise RuntimeError("user code")

    model.blocks[2].side = boom
    with pytest.raises(RuntimeError, match="user code"), torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    model.blocks[2].side = None
    assert held == [sdpa_door.door]  # twin: while the module ran, the attribute was the door
    assert F.scaled_dot_product_attention is BUILTIN and not getattr(watch.DOOR_TLS, "stack", None)
    assert sdpa_door._INSTALLED["users"] == 0 and torch.overrides._get_current_function_mode() is None
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        assert torch.equal(model(images), followed)
    assert session.replayed == 1


class Outer(StyleBlock):
    """An attention module holding another one inside its forward (both call F.scaled_dot_product_attention)."""

    def __init__(self, C: int, heads: int):
        super().__init__(C, heads)
        self.inner = StyleBlock(C, heads)

    def forward(self, x):
        return super().forward(self.inner(x))


def test_nested_attention_modules_are_watched_and_exact(monkeypatch):
    images, masks = _small_case()
    model = _research()
    model.blocks[1] = Outer(32, 2)
    probe = Probe(monkeypatch)
    followed, a, b, ops, session = _replayed(model, images, masks, probe)
    names = {row["name"] for row in session.report()}
    assert {"blocks.1", "blocks.1.inner"} <= names  # both are attention modules of the block
    assert ops > 0 and session.replayed == 2  # the outer one (and the inner inside it) is watched …
    assert torch.equal(followed, a) and torch.equal(a[_static(masks)], b[_static(masks)])  # … and exact
    model.blocks[1] = StyleBlock(32, 2)  # twin: without the nesting no op passes the mode
    *_, ops, _ = _replayed(model, images, masks, probe)
    assert ops == 0


def test_a_replacement_that_wrapped_the_door_itself_does_not_recurse(monkeypatch):
    """A user who wraps the attribute while a masked module runs in another thread captures the door; the next
    block puts the door over that wrapper: the door met again from inside it runs the builtin (no recursion)."""
    images, masks = _small_case()
    model = _research()
    followed, *_ = _replayed(model, images, masks)
    captured, ran = [], []

    def capture():
        captured.append(F.scaled_dot_product_attention)

    model.blocks[0].side = capture
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    model.blocks[0].side = None
    original = captured[0]
    assert original is sdpa_door.door  # twin: what was captured is the door, so a naive door would recurse

    def mine(*args, **kwargs):
        ran.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", mine)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        a = model(images)
    assert session.replayed == 1 and len(ran) == 4 and torch.equal(a, followed)
    assert F.scaled_dot_product_attention is mine


def test_a_refused_forward_leaves_the_block_usable():
    from maskattn.masking import state
    images, masks = _small_case()
    model = _research()
    followed, *_ = _replayed(model, images, masks)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        model.blocks[3].style = "bound"
        with pytest.raises(LayoutError, match=r"blocks\.3: 1 attention call"):
            model(images)
        assert not state.running() and not getattr(watch.DOOR_TLS, "stack", None)
        model.blocks[3].style = "door"
        a = model(images)  # twin: the same block, the recorded path again, replays exactly
    assert session.replayed == 1 and torch.equal(a, followed)


def test_threads_replaying_mode_free_on_one_model_each_get_their_own_masks():
    """Two threads, each its own blocks on one shared model, replay concurrently: the door is installed once for
    both (a count) and routes each thread's calls to its own block."""
    images, masks = _small_case()
    model = _research()
    other = masks.clone()
    other[:, :, :, 32:] = ~other[:, :, :, 32:]  # another mask: the two threads' outputs differ
    expected = {}
    for key, m in (("a", masks), ("b", other)):
        expected[key], *_ = _replayed(model, images, m)
    assert not torch.equal(expected["a"], expected["b"])  # twin: a thread given the other's masks would be seen
    got, errors = {"a": [], "b": []}, []

    def run(key, m):
        try:
            for _ in range(10):
                with torch.no_grad(), mask_dynamic(model, m) as session:
                    got[key].append((model(images), session.replayed))
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k, m)) for k, m in (("a", masks), ("b", other))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for key in ("a", "b"):
        assert len(got[key]) == 10 and all(r == 1 and torch.equal(out, expected[key]) for out, r in got[key])
    assert F.scaled_dot_product_attention is BUILTIN and sdpa_door._INSTALLED["users"] == 0
