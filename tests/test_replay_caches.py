"""What a replay keeps between blocks, and that it serves only the input it was made from (issue 35, host cost).

A replayed block reads its key masks at the recorded ids; the int64 gather index of each recorded ids tensor is
kept on the recording (``_Recording.gathers``) so that later blocks do not rebuild it, and each block's
token masks, padded for that gather, once per block (``MaskSession._cache``). Each test has its twin:
what the kept state serves stays exact, what changed is read afresh (and, where it is wrong on purpose, caught).
"""

from __future__ import annotations

import torch

from maskattn import mask_dynamic
from maskattn.masking import session as sessions
from tests.conftest import perturb
from tests.test_attention_patterns import PATTERNS, P, Frames, _case, _run, _static


def test_a_kept_gather_index_serves_only_the_ids_it_was_made_from():
    """``_Recording.gathers`` keeps each recorded ids tensor's gather index for later blocks; ids swapped into the
    recording after replays that filled it (shifted by one token) are gathered afresh and move the static
    tokens — the twin: the unshifted ids, replayed by a second block from the kept index, stay exact."""
    images, masks = _case(B=1)
    model = Frames(PATTERNS["frames in chunks"]())
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    assert _run(model, images, masks)[1]
    recordings = list(sessions._RECORDINGS[model].values())
    assert any(r.gathers for r in recordings)  # the index is kept …
    assert _run(model, images, masks)[1]  # … and a later block replays exactly from it
    for recording in recordings:
        recording.calls[:] = [(n, r, k, None if ids is None else torch.where(ids >= 0, (ids + 1) % ids.max().clamp_min(1), ids))
                              for n, r, k, ids in recording.calls]
    assert not _run(model, images, masks)[1]


def test_each_block_reads_its_own_masks_at_the_kept_index():
    """A later block with other masks on the same recording (the kept gather index, a new block's padded masks)
    masks with its own: exact where its masks are dynamic; the twin — the narrower masks of the earlier block while
    pixels change where only the wider ones are dynamic — moves the static tokens."""
    images, masks = _case(B=1)
    model = Frames(PATTERNS["frames in chunks"]())
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    assert _run(model, images, masks)[1]  # fills the kept index
    wider = masks.clone()
    wider[:, :, -P:, :P] = True
    wider[:, :, P:2 * P, -P:] = True
    assert not torch.equal(wider, masks)
    assert _run(model, images, wider)[1]
    other = perturb(images, wider, 7)
    with torch.no_grad(), mask_dynamic(model, masks) as narrow:
        a, b = model(images), model(other)
    assert narrow.replayed == 2 and not torch.equal(a[_static(wider)], b[_static(wider)])
