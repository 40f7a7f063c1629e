"""``network_reconstructor``: VGGT or π³ from their GitHub checkouts (weights, or random ones small)."""

from __future__ import annotations

import torch

from maskattn.errors import MaskAttnError
from maskattn.models.pi3 import Pi3Reconstructor
from maskattn.models.vggt import VGGTReconstructor

__all__ = ["network_reconstructor"]


def network_reconstructor(family: str, *, checkpoint: str | None = None, seed: int = 0, heads: bool = False,
                          input_size: int | None = None, intrinsics=None, placement=None):
    """A ``VGGTReconstructor`` or ``Pi3Reconstructor`` built from upstream's code.

    ``checkpoint=None``: the small random-weight build of ``maskattn.models.upstream.build`` (for trials
    and tests; its geometry is meaningless), recorded as ``checkpoint="random-init"``. Otherwise the
    full-size upstream architecture (``VGGT()``, ``Pi3()``) with that local state dict.
    ``input_size``: VGGT's ``target_size`` (518) or π³'s ``pixel_limit`` (255000). ``intrinsics``: a K
    of the frames used instead of the network's (random weights predict no usable camera: pass
    ``"nominal"`` for trials, ``nominal_intrinsics`` of each chunk's frames). ``placement``: device and precision
    (``maskattn.recon.device.resolve``; default the CPU in float32). Raises ``MaskAttnError`` naming the environment
    variable to set when the upstream code is not importable.
    """
    from maskattn.models.family import _import
    from maskattn.models.upstream import build

    if family not in ("vggt", "pi3"):
        raise MaskAttnError("family 'vggt' or 'pi3'", got=repr(family))
    if checkpoint is None:
        model = build(family, seed=seed).model
    else:
        from maskattn.recon.weights import load_weights, read_weights

        state = read_weights(checkpoint, family)  # checked, before the full-size build, which takes a while
        _, (mod,) = _import(family, "vggt.models.vggt" if family == "vggt" else "pi3.models.pi3")
        from maskattn.recon.offline import offline

        with torch.random.fork_rng(), offline(f"{family} (full-size)"):  # pretrained=False: nothing to fetch
            torch.manual_seed(seed)
            model = mod.VGGT() if family == "vggt" else mod.Pi3()
        load_weights(model, state, family=family, configuration="full-size", path=checkpoint)
    model.eval()
    ckpt = checkpoint or "random-init"
    if family == "vggt":
        return VGGTReconstructor(model, target_size=input_size or 518, intrinsics=intrinsics, checkpoint=ckpt,
                                 heads=heads, placement=placement)
    return Pi3Reconstructor(model, pixel_limit=input_size or 255000, intrinsics=intrinsics, checkpoint=ckpt, heads=heads,
                            placement=placement)
