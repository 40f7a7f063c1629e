"""The results table of benchmarks/README.md, from results.json (run_all and bench_fusion write it)."""

from __future__ import annotations

TABLE_START, TABLE_END = "<!-- results:start -->", "<!-- results:end -->"


def verdict(ok: bool, text: str) -> str:
    return ("met" if ok else "**missed**") + (f" ({text})" if text else "")


def table(att: dict, pipe: dict) -> str:
    m = att["machine"]
    lines = [f"Machine: {m['machine']}, {m['cpus']} CPU threads, Python {m['python']}, torch {m['torch']}, "
             f"numpy {m['numpy']}; run {m['date']}.", "",
             "### SDPA alone (per call; ratios are medians of per-round ratios to unmasked SDPA)", "",
             "| B | H | N | masked | unmasked ms | A/A control | raw masked SDPA | maskattn bias | maskattn compact | raw index_select | bias ÷ raw masked | compact ÷ index_select |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in att["sdpa"]:
        ix = f"{r['raw index_select']['ratio']:.3f}×" if "raw index_select" in r else "–"
        cx = f"{r['compact_vs_index_select']:.3f}×" if "compact_vs_index_select" in r else "–"
        lines.append(f"| {r['B']} | {r['H']} | {r['N']} | {r['masked']:.2f} | {1e3 * r['unmasked SDPA']['median_s']:.2f} | "
                     f"{r['unmasked SDPA again']['ratio']:.3f}× | {r['raw masked SDPA']['ratio']:.3f}× | "
                     f"{r['maskattn bias']['ratio']:.3f}× | {r['maskattn compact']['ratio']:.3f}× | {ix} | "
                     f"{r['bias_vs_raw']:.3f}× | {cx} |")
    st = att["standin"]
    lines += ["", f"### Stand-in end to end ({st['frames']} frames of {st['patches']} patches, dim {st['dim']}, "
              f"{st['heads']} heads, {st['masked']:.2f} of tokens masked)", "",
              "| unmasked s | bias | compact | auto |", "|---|---|---|---|",
              f"| {st['unmasked']['median_s']:.3f} | {st['bias']['ratio']:.3f}× | {st['compact']['ratio']:.3f}× | "
              f"{st['auto']['ratio']:.3f}× |"]
    hd = att["heads"]
    lines += ["", f"### heads=True on the stand-in (pooled pose head, convolutional dense head; {hd['frames']} frames, "
              f"{hd['masked']:.2f} of tokens masked)", "", "| heads=False s | heads=True ÷ heads=False |", "|---|---|",
              f"| {hd['heads=False']['median_s']:.3f} | {hd['heads=True']['ratio']:.3f}× |"]
    h, mem = att["hooks"], att["memory"]
    bias_vs_raw = max(r["bias_vs_raw"] for r in att["sdpa"])
    noise = max(abs(r["unmasked SDPA again"]["ratio"] - 1) for r in att["sdpa"])
    big = [r for r in att["sdpa"] if r["N"] >= 2048]
    compact_gap = max(r["maskattn compact"]["ratio"] - (1 - r["masked"]) for r in big)
    p = pipe
    auto, per_call, extra = st["auto"]["ratio"], h["per_call_us"], mem["extra_bytes"]
    fps, fps_nh = p["prior"]["frames_per_s"], p["prior"]["frames_per_s_near_hand"]
    centres, dense = p["stitch"]["centers_40_chunks_s"], p["stitch"]["dense_per_transition_s"]
    fusion, synth = p["fusion"]["points_per_s"], p["synthetic"]["seconds"]
    fusion_surface, fusion_depth = p["fusion"]["surface_points_per_s"], p["fusion"]["depth_map_points_per_s"]

    def o3d(name):  # Open3D's voxel down-sampling of the same points, where bench_fusion measured it
        r = p["fusion"].get("inputs", {}).get(name, {})
        return f"; Open3D {r['open3d_points_per_s'] / 1e6:.2f} M/s in the same run" if "open3d_points_per_s" in r else ""
    rows = [
        ("bias path ≤ 1.02× PyTorch's own masked SDPA", f"worst {bias_vs_raw:.3f}× (A/A control: ±{100 * noise:.1f}%)",
         verdict(bias_vs_raw <= 1.02, f"{100 * (bias_vs_raw - 1):+.1f}%")),
        ("compact ≤ (1 − f) + 0.05 of unmasked, N ≥ 2048", f"worst margin {compact_gap:+.3f} over (1 − f)",
         verdict(compact_gap <= 0.05, f"{compact_gap - 0.05:+.3f} vs the allowance")),
        ("stand-in masked forward with auto ≤ 1.00× unmasked at f≈0.17", f"{auto:.3f}×",
         verdict(auto <= 1.0, f"{100 * (auto - 1):+.1f}%")),
        ("hook cost ≤ 20 µs per attention call",
         f"{per_call:.1f} µs (+{h['masked_kernel_extra_us']:.1f} µs that PyTorch's masked kernel costs itself; "
         f"block set-up {h['block_setup_us']:.0f} µs, once)",
         verdict(per_call <= 20, f"{per_call - 20:+.1f} µs")),
        ("extra peak memory ≤ 1 MB at N = 16 k", f"{extra / 1e6:.3f} MB allocated by masking (torch profiler)",
         verdict(extra <= 1e6, f"{extra / 1e6:.3f} MB")),
        ("D_t ≥ 100 frames/s at 1408², 10 instances, one core", f"{fps:.0f} fps; {fps_nh:.0f} fps with the near-hand filter",
         verdict(fps >= 100, "filter off")),
        ("stitch 40 chunks by centres < 0.2 s", f"{centres:.3f} s", verdict(centres < 0.2, "")),
        ("dense Sim(3), 90 × 37×37 points, 5 IRLS < 0.3 s per transition", f"{dense:.3f} s", verdict(dense < 0.3, "")),
        ("fusion ≥ 10 M points/s (depth-map points in pixel order, as in the pipeline)",
         f"{fusion_depth / 1e6:.2f} M/s{o3d('depth_map')}", verdict(fusion_depth >= 1e7, f"{fusion_depth / 1e7:.2f}× of the target")),
        ("fusion ≥ 10 M points/s (surface-like map, random order)", f"{fusion_surface / 1e6:.2f} M/s{o3d('surface')}",
         verdict(fusion_surface >= 1e7, f"{fusion_surface / 1e7:.2f}× of the target")),
        ("fusion ≥ 10 M points/s (uniform points, nearly every voxel new)", f"{fusion / 1e6:.2f} M/s{o3d('uniform')}",
         verdict(fusion >= 1e7, f"{fusion / 1e7:.2f}× of the target")),
        ("synthetic: 120 frames at 128² in a few seconds", f"{synth:.2f} s", verdict(synth < 5, "")),
    ]
    lines += ["", "### Targets", "", "| target | measured | verdict |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines)
