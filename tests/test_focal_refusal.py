"""Issue 26 (item 6): every family refuses its own cameras' non-finite or non-positive focal lengths the same way
(one ``check_focal``: a ``MaskAttnError`` naming the frame and the ``intrinsics=`` way out), and ``"nominal"`` /
a given K is the way out for each. Stand-in networks of each family's output conventions: no checkouts needed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from maskattn.errors import MaskAttnError

BAD = [-0.0, 0.0, -3.0, float("nan"), float("inf")]


class _DA3Net(torch.nn.Module):
    def __init__(self, focal):
        super().__init__()
        self.focal = focal

    def forward(self, x):
        B, S, _, h, w = x.shape
        K = torch.eye(3).repeat(B, S, 1, 1) * 1.0
        K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = self.focal, 30.0, w / 2, h / 2
        return {"depth": torch.ones(B, S, h, w), "depth_conf": torch.ones(B, S, h, w), "intrinsics": K,
                "extrinsics": torch.eye(4)[:3].repeat(B, S, 1, 1)}


class _MapAnything(torch.nn.Module):  # a module, as the placement moves the model it is given
    def __init__(self, focal):
        super().__init__()
        self.focal = focal

    def infer(self, views, **kw):
        out = []
        for v in views:
            h, w = v["img"].shape[-2:]
            K = torch.tensor([[self.focal, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])[None]
            out.append({"depth_z": torch.ones(1, h, w, 1), "intrinsics": K, "camera_poses": torch.eye(4)[None],
                        "pts3d": torch.ones(1, h, w, 3), "conf": torch.ones(1, h, w)})
        return out


def _da3(focal, **kw):
    from maskattn.models.da3 import DA3Reconstructor

    return DA3Reconstructor(_DA3Net(focal), process_res=28, **kw)


def _mapanything(focal, **kw):
    from maskattn.models.mapanything import MapAnythingReconstructor

    return MapAnythingReconstructor(_MapAnything(focal), resolution_set=518, **kw)


FAMILIES = {"da3": _da3, "mapanything": _mapanything}
IMAGES = np.zeros((2, 24, 32, 3), np.uint8)


@pytest.mark.parametrize("family", sorted(FAMILIES))
@pytest.mark.parametrize("focal", BAD)
def test_a_family_refuses_a_bad_predicted_focal_length(family, focal):
    with pytest.raises(MaskAttnError, match=r"finite positive focal lengths; got fx=.* on frame 5\. Fix: pass intrinsics=K"):
        FAMILIES[family](focal)(np.array([5, 6]), IMAGES, None)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_a_good_focal_length_passes_and_nominal_or_given_replaces_a_bad_one(family):  # twin of the refusal
    from maskattn.models.inputs import nominal_intrinsics

    assert FAMILIES[family](25.0)(np.array([5, 6]), IMAGES, None).intrinsics[:, 0, 0].min() > 0
    recon = FAMILIES[family](-0.0, intrinsics="nominal")
    assert recon.intrinsics_source == "nominal"
    assert np.array_equal(recon(np.array([5, 6]), IMAGES, None).intrinsics, np.stack([nominal_intrinsics((24, 32))] * 2))
    K = np.array([[40.0, 0, 16], [0, 40, 12], [0, 0, 1]])
    recon = FAMILIES[family](float("nan"), intrinsics=K)
    assert recon.intrinsics_source == "given" and np.array_equal(recon(np.array([5, 6]), IMAGES, None).intrinsics[1], K)
    assert FAMILIES[family](25.0).intrinsics_source == "network"


@pytest.mark.parametrize("focal", BAD)
def test_pi3s_fit_is_refused_the_same_way(focal):
    from maskattn.models.inputs import check_focal

    K = np.array([[[focal, 0, 8], [0, 30.0, 6], [0, 0, 1]]] * 2)
    with pytest.raises(MaskAttnError, match=r"finite positive focal lengths.*; got fx=.* on frame 5\. Fix: pass intrinsics=K"):
        check_focal(K, [5, 6], "π³ … finite positive focal lengths (fit)", "pass intrinsics=K")


def test_pi3s_fit_to_mirrored_points_is_refused():  # the fit itself: points mirrored in x fit fx = −20
    from maskattn.geometry import backproject
    from maskattn.models.pi3 import Pi3Reconstructor
    from maskattn.models.pi3 import pi3_geometry

    geo = pi3_geometry((24, 32), pixel_limit=14 * 14 * 4)
    pts = backproject(np.full(geo.network, 2.0), np.array([[20.0, 0, 14], [0, 20, 14], [0, 0, 1]]))
    pts[..., 0] *= -1
    with pytest.raises(MaskAttnError, match=r"finite positive focal lengths explains \(fit\); got fx=-20, fy=20 on frame 5"):
        Pi3Reconstructor(None, pixel_limit=14 * 14 * 4)._intrinsics(geo, np.stack([pts, pts]), [5, 6])


def test_an_unknown_intrinsics_word_is_refused():
    with pytest.raises(MaskAttnError, match="'nominal'"):
        _da3(25.0, intrinsics="nomnal")
