"""`airloc checkpoint ...`: import the authors' released weights, describe a checkpoint, play an
agent with the symmetric logits it was not trained with."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from model.paths import resolve_dataset, runs_dir


def cmd_import_original(a: argparse.Namespace) -> int:
    from model import original

    if a.stats_from and (a.norm_mean or a.norm_std):
        raise ValueError("give either --stats-from or --norm-mean/--norm-std, not both")
    mean, std, source = a.norm_mean, a.norm_std, None
    if (mean is None) != (std is None):
        raise ValueError("give both --norm-mean and --norm-std (three values each)")
    if a.stats_from:
        from model.data.dataset import PreparedDataset

        ds = PreparedDataset.open(resolve_dataset(a.stats_from))
        mean, std = original.dataset_stats(ds, a.stats_split)
        source = f"statistics of dataset {ds.name!r} ({ds.hash[:12]}), split {a.stats_split}"
    conv = original.convert(a.path, embedder=a.embedder, unet=a.unet, norm_mean=mean, norm_std=std,
                            norm_source=source, name=a.name)
    out = Path(a.out) if a.out else runs_dir() / "original" / f"{conv.name}.pt"
    conv.save(out, overwrite=a.overwrite)
    print(f"{conv.meta['source']['folder']}/{conv.meta['source']['file']} -> {out}")
    print(f"  {conv.kind} checkpoint {conv.name!r} (the authors' release, {original.REPOSITORY}); "
          f"sha256 of the source {conv.meta['source']['sha256'][:16]}")
    n = conv.meta["normalisation"]
    print(f"  normalisation mean {tuple(round(v, 5) for v in n['mean'])} std {tuple(round(v, 5) for v in n['std'])}"
          f" ({n['from']})")
    for k in ("embedder_file", "unet_file"):
        if k in conv.meta:
            f = conv.meta[k]
            note = "".join(f"; {x.replace('_', ' ')}: {f[x]}" for x in ("equals_agent_patch_emb", "equals_agent_seg_net",
                                                                          "used_for") if x in f)
            print(f"  {k.replace('_', ' ')}: {f['folder']}/{f['file']}{note}")
    print("  differences from the product's defaults:")
    for line in conv.meta.get("differences", []):
        print(f"    - {line}")
    if conv.kind == "agent":
        print(f"  use it as an agent: airloc:{out}")
    return 0


def cmd_info(a: argparse.Namespace) -> int:
    from model import checkpoint
    from model.checkpoint import config_to_dict

    ck = checkpoint.load(a.path)
    if a.json:
        print(json.dumps({"kind": ck["kind"], "config": config_to_dict(ck["config"]), "meta": ck["meta"]},
                         indent=1, default=str))
        return 0
    m = ck["meta"]
    n = sum(v.numel() for v in ck["state_dict"].values() if v.is_floating_point())
    print(f"{a.path}: {ck['kind']} checkpoint {m.get('name', '')!r}, {n:,} values")
    if m.get("dataset"):
        print(f"  trained on {m['dataset']} ({m.get('split', '?')} split, dataset hash {str(m.get('dataset_hash', ''))[:16]})")
    if m.get("command"):
        print(f"  made by: {m['command']}")
    if m.get("copied"):
        print(f"  copied from: {m['copied']}")
    if isinstance(m.get("preset"), dict):
        from model.train.presets import describe

        print(f"  preset: {describe(m['preset'])}")
    # the validation numbers of the step kept, without the per-difficulty ones (val_success_d1 ...)
    scores = {k: v for k, v in m.items()
              if k.startswith("val_") and isinstance(v, (int, float)) and not re.search(r"_d\d$", k)}
    if "iter" in m:
        shown = ", ".join(f"{k} {v:.3f}" for k, v in scores.items())
        print(f"  chosen at iteration {m['iter']}" + (f": {shown}" if shown else ""))
    if "repository" in m:
        print(f"  from {m['repository']} ({m['source']['folder']}/{m['source']['file']}, "
              f"sha256 {m['source']['sha256'][:16]})")
    for key in ("differences", "conventions"):
        if m.get(key):
            print(f"  {key}:")
            for line in m[key]:
                print(f"    - {line}")
    return 0


def cmd_symmetric(a: argparse.Namespace) -> int:
    """The same agent weights, played with the embedder's logits averaged over the pair's 8 views
    (AgentConfig.symmetric_logits) though trained without them: a play-time variant."""
    import dataclasses

    from model import checkpoint
    from model.agents.registry import NAME_RE, file_sha256

    ck = checkpoint.load(a.path)
    if ck["kind"] != "agent":
        raise ValueError(f"{a.path}: a checkpoint of kind {ck['kind']!r}, not an agent; only an agent's "
                         f"logits can be averaged this way")
    if ck["config"].symmetric_logits:
        raise ValueError(f"{a.path}: already plays with symmetric logits")
    name = a.name or f"{ck['meta'].get('name') or Path(a.path).stem}-symplay"
    if not NAME_RE.match(name):
        raise ValueError(f"--name {name!r}: letters, digits and . _ + - only")
    out = Path(a.out)
    if out.exists() and not a.overwrite:
        raise FileExistsError(f"{out} exists (--overwrite replaces it)")
    meta = {**ck["meta"], "name": name, "agent_name": name,
            "symmetric_play": {"from": str(a.path), "sha256": file_sha256(Path(a.path)),
                               "note": "trained without symmetric logits, played with them"}}
    checkpoint.save(out, "agent", dataclasses.replace(ck["config"], symmetric_logits=True), ck["state_dict"], meta)
    print(f"{a.path} -> {out}: agent {name!r}, played with symmetric logits (use it as airloc:{out})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("checkpoint", help="import the authors' released weights; describe checkpoints")
    csub = p.add_subparsers(dest="checkpoint_cmd", required=True)

    imp = csub.add_parser(
        "import-original",
        help="convert an original AiRLoc agent, embedder or U-Net file (aleksispi/airloc) into a checkpoint",
        description="Convert one file of the authors' release (final_model, doerch_embedder or final_unet, "
                    "or the log folder holding it) into the product's checkpoint format. The kind and the "
                    "variant (RGB or with the building-mask channel) are recognised from the keys and shapes.")
    imp.add_argument("path", help="the release file, or the folder holding it")
    imp.add_argument("--embedder", help="agents: the matching doerch_embedder; fills patch_emb.* if the agent "
                                        "file lacks it, else is compared with it (the agent's own weights win)")
    imp.add_argument("--unet", help="segmentation agent: the release's final_unet, which fills its seg_net")
    imp.add_argument("--out", help="output file (default: runs/original/NAME.pt)")
    imp.add_argument("--name", help="checkpoint name (default: airloc-original-rgb, airloc-original-semseg, "
                                    "airloc-original-embedder-rgb|semseg, airloc-original-unet)")
    imp.add_argument("--norm-mean", type=float, nargs=3, metavar=("R", "G", "B"),
                     help="normalisation mean (default: 0.456 0.462 0.475, what the reference rollouts used)")
    imp.add_argument("--norm-std", type=float, nargs=3, metavar=("R", "G", "B"),
                     help="normalisation std (default: 0.290 0.296 0.315)")
    imp.add_argument("--stats-from", metavar="DATASET",
                     help="take the normalisation from a prepared dataset's per-channel statistics instead")
    imp.add_argument("--stats-split", default="train", choices=["train", "val", "test"],
                     help="split whose areas --stats-from measures (default train)")
    imp.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    imp.set_defaults(func=cmd_import_original)

    info = csub.add_parser("info", help="kind, name, provenance and recorded settings of a checkpoint")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="the whole config and meta as JSON")
    info.set_defaults(func=cmd_info)

    sym = csub.add_parser("symmetric", help="an agent checkpoint played with the embedder's logits averaged "
                                            "over the pair's 8 symmetric views (its weights unchanged)")
    sym.add_argument("path", help="an agent checkpoint trained without --symmetric-logits")
    sym.add_argument("--out", required=True, help="the new checkpoint")
    sym.add_argument("--name", help="its agent name (default: the source's name + '-symplay')")
    sym.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    sym.set_defaults(func=cmd_symmetric)
