"""A given camera (``intrinsics=K``, ``"nominal"``: every ``--random-init`` run) explains every output of a pointmap
family's chunk: depth, K, poses and points agree (``points == backproject(depth, K, cam2world)`` at valid pixels),
because the families that fit a camera fit with it (the CroCo line's global aligner: ``preset_focal`` /
``preset_principal_point``; Fast3R's and Spann3R's PnP) and the chunk's points are its depth back-projected with it.

Twins: the network's own points (CUT3R's ``geotrf``, StreamVGGT's point head — what a chunk held before) do not
satisfy the identity with a given K, and the aligner left to itself fits another focal. Each family is skipped
unless its ``MASKATTN_<FAMILY>_PATH`` names a checkout."""

from __future__ import annotations

import numpy as np
import pytest

from maskattn.errors import MaskAttnError
from maskattn.geometry import backproject
from maskattn.models.upstream import POINTMAP_FAMILIES, availability

AVAILABLE = availability(POINTMAP_FAMILIES)
SIZE = {"streamvggt": 56, "spann3r": 32}  # 48×64 frames: 42×56 (patches of 14), 32×32 (Spann3R's square crop)
CROCO = ("dust3r", "mast3r", "monst3r")
# a camera of the 48×64 frames that is not the nominal one (another focal, the principal point off the centre)
GIVEN = np.array([[70.0, 0.0, 30.5], [0.0, 70.0, 25.0], [0.0, 0.0, 1.0]])


def _families(*names):
    return [pytest.param(f, marks=pytest.mark.skipif(AVAILABLE[f] is not None, reason=str(AVAILABLE[f])))
            for f in names]


def _recon(family, **kw):
    from maskattn.models.pointmaps import reconstructor

    extra = {"niter": 10} if family in CROCO else {}
    return reconstructor(family, input_size=SIZE.get(family, 64), **extra, **kw)


def _clip(S=3):
    from maskattn.testing import synthetic_sequence

    seq = synthetic_sequence(6, (48, 64), seed=2)
    return seq.rgb[:S], seq.dynamic()[:S]


def _unexplained(points, depth, K, cam2world) -> float:
    """max |points − backproject(depth, K, pose)| over valid pixels (depth > 0), relative to the points' scale."""
    valid = depth > 0
    assert valid.any()
    expected = np.stack([backproject(d.astype(np.float64), k, c) for d, k, c in zip(depth, K, cam2world)])
    scale = float(np.abs(expected[valid]).max())
    return float(np.abs(points[valid] - expected[valid]).max()) / scale


@pytest.mark.parametrize("family", _families(*POINTMAP_FAMILIES))
@pytest.mark.parametrize("given", ["nominal", GIVEN], ids=["nominal", "K"])
def test_a_given_camera_explains_every_output_of_the_chunk(family, given):
    from maskattn.models.inputs import frames_intrinsics

    rgb, masks = _clip()
    recon = _recon(family, intrinsics=given, heads=family == "spann3r")
    out = recon(np.arange(len(rgb)), rgb, masks, "gating" if family == "spann3r" else "none")
    assert np.array_equal(out.intrinsics, frames_intrinsics(recon.intrinsics, len(rgb), rgb.shape[1:3]))
    assert _unexplained(out.points, out.depth, out.intrinsics, out.cam2world) < 1e-5
    assert np.all(out.points[out.depth <= 0] == 0)


@pytest.mark.parametrize("family", _families("cut3r", "streamvggt"))
def test_twin_the_networks_own_points_are_not_explained_by_a_given_camera(family):
    """What a chunk held before: the network's points beside the given K and the pose head's cameras."""
    rgb, _ = _clip()
    recon = _recon(family, intrinsics=GIVEN)
    geo = recon.geometry(rgb.shape[1:3])
    known = geo.intrinsics_to_network(np.broadcast_to(GIVEN, (len(rgb), 3, 3)))
    p = recon.predict(geo.images(rgb), None, known)
    assert _unexplained(p.points, p.depth, known, p.cam2world) > 1e-2


@pytest.mark.parametrize("family", _families(*CROCO))
@pytest.mark.parametrize("S", [3, 2, 1])
def test_the_aligner_fits_with_the_given_camera_and_its_twin_does_not(family, S):
    """The CroCo line's global aligner (a pair, or one frame with its copy, too: the optimizer, not ``PairViewer``)
    returns the given K and points that are its depth back-projected with it; left to itself (``known=None``) it fits
    another focal. (Fast3R's and Spann3R's PnP with a given K: tests/test_fast3r_streamvggt_recon.py,
    tests/test_spann3r_recon.py.)"""
    rgb, _ = _clip(S)
    recon = _recon(family, intrinsics=GIVEN)
    geo = recon.geometry(rgb.shape[1:3])
    x = geo.images(rgb)
    known = geo.intrinsics_to_network(np.broadcast_to(GIVEN, (S, 3, 3)))
    p = recon.predict(x, None, known)
    assert np.allclose(p.intrinsics, known, rtol=1e-5, atol=1e-4), (p.intrinsics[0], known[0])
    assert _unexplained(p.points, p.depth, p.intrinsics, p.cam2world) < 1e-4  # depth_to_pts3d with the preset camera
    own = recon.predict(x, None, None)
    assert not np.allclose(own.intrinsics[:, 0, 0], known[:, 0, 0], rtol=1e-3)


@pytest.mark.parametrize("family", _families("dust3r"))
def test_a_camera_the_aligner_cannot_hold_is_refused_and_a_square_one_is_not(family):
    from maskattn.models.croco_recon import _known_camera

    K = np.broadcast_to(GIVEN, (3, 3, 3)).copy()
    assert _known_camera(K, 3)[0] == [70.0] * 3  # twin: square pixels are taken
    K[:, 1, 1] = 80.0
    with pytest.raises(MaskAttnError, match="one focal per image"):
        _known_camera(K, 3)
