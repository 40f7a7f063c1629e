"""``maskattn verify``: the masking proof (masked vs noise-in-the-masked-pixels runs) on one model."""

from __future__ import annotations

from maskattn.errors import MaskAttnError


def cmd_verify(args) -> int:
    import torch

    from maskattn import verify
    from maskattn.models.upstream import STREAMING, build

    pairwise = args.model in ("dust3r", "mast3r", "monst3r")  # model(view1, view2): one pair per forward
    streaming = args.model in STREAMING  # their own loop over the frames, one block over it (images= the frames)
    if args.num_frames is None:
        args.num_frames = 2 if pairwise else 4 if streaming or args.model in ("spann3r", "cut3r") else 3
    if pairwise and args.num_frames != 2:
        raise MaskAttnError(f"--num-frames 2 for {args.model} (a pair of views per forward)", got=str(args.num_frames),
                            fix="--num-frames 2")
    if args.model == "spann3r" and args.num_frames < 2:
        raise MaskAttnError("--num-frames >= 2 for spann3r (its forward runs pairs of consecutive frames)",
                            got=str(args.num_frames), fix="--num-frames 4")
    if args.size is None:
        patch16 = ("dust3r", "mast3r", "monst3r", "fast3r", "spann3r", "cut3r")
        args.size = [32, 48] if args.model in patch16 else [28, 42] if streaming else [56, 70]
    for flag, value, least in (("--num-frames", args.num_frames, 1), ("--seeds", args.seeds, 1)):
        if value < least:
            raise MaskAttnError(f"{flag} >= {least}", got=str(value), fix=f"e.g. {flag} 2")
    if min(args.size) < 1:
        raise MaskAttnError("--size H W, both positive", got=" ".join(map(str, args.size)), fix="e.g. --size 56 70")
    if args.model == "standin":
        from maskattn.testing import TinyReconstructor

        model, run, P = TinyReconstructor(seed=args.seed), (lambda m, x: m(x)), 14
    else:
        fam = build(args.model, seed=args.seed)  # MaskAttnError saying how to make the code importable
        model, run, P = fam.model, fam.run, fam.patch_size
    H, W = args.size
    if H % P or W % P:
        raise MaskAttnError(f"--size multiples of the patch size {P}", got=f"{H} {W}")
    g = torch.Generator().manual_seed(args.seed)
    images = torch.rand(1, args.num_frames, 3, H, W, generator=g)
    masks = torch.zeros(1, args.num_frames, H, W, dtype=torch.bool)
    for s in range(0, args.num_frames, 2):  # a dynamic patch block in every other frame; the odd frames stay static
        y, x = int(torch.randint(0, H // P, (1,), generator=g)), int(torch.randint(0, W // P, (1,), generator=g))
        masks[0, s, y * P:(y + 1) * P, x * P:min(W, (x + 2) * P)] = True
    report = verify(model, images, masks, call=run, seeds=args.seeds, heads=args.heads,
                    **({"images": images} if streaming else {}))
    print(report.summary)
    print()
    print(report)
    if args.heads:  # with the heads kept clean, every output at static pixels must hold too
        return 0 if report.exact else 1
    return 0 if report.attention_exact and report.tokens_exact else 1
