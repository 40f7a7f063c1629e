"""``maskattn segment``: SAM 2 / SAM 3 on a video → the instance masks ``prior`` reads."""

from __future__ import annotations

from pathlib import Path


def cmd_segment(args) -> None:
    from maskattn.guards import check_apart
    from maskattn.segment import segment_video

    check_apart([("--out", args.out)], [("--frames", args.frames), ("--prompts", args.prompts),
                                        ("--checkpoint", args.checkpoint), ("--bpe", args.bpe)])
    info = segment_video(args.frames, args.prompts, args.out, model=args.model, checkpoint=args.checkpoint,
                         random_init=args.random_init, config=args.config, image_size=args.input_size, bpe=args.bpe,
                         device=args.device, precision=args.precision, seed=args.seed, overwrite=args.overwrite)
    out = Path(args.out)
    hands = ",".join(str(h) for h in info["hands"]) or "<hand ids>"
    print(f"segment ({args.model}{', random weights' if args.random_init else ''}): {info['frames']} frames of "
          f"{info['size'][0]}×{info['size'][1]}, tracks {info['tracks']}, hands {info['hands']}; wrote {out}")
    print(f"next: maskattn prior --instances {out / 'instances'} --hands {hands} --onsets {out / 'onsets.json'} "
          f"--frames {args.frames} --out <prior folder>")
