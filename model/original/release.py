"""Import the authors' released AiRLoc weights (aleksispi/airloc) as the product's own checkpoints.

The release holds plain state dicts: an agent (`final_model`, RGB or with a building-mask
channel), a pair embedder (`doerch_embedder`, 3 or 4 input channels) and a U-Net (`final_unet`).
Their key names are the product's own (model/nets follows the release), so conversion is:
recognise the file by its keys, read its widths off the shapes, check every key and shape
against the product's network, and write an ordinary checkpoint whose config carries the
settings the original was run with. Nothing outside this module and that config knows the
weights came from elsewhere: the result loads with `AirLocAgent.from_checkpoint` (agents),
`LocalAgent.from_checkpoint` (embedders) or `checkpoint.load` (U-Nets).

How the original differs from the product's defaults (all recorded in the config and, as
readable lines, in the checkpoint's meta "differences"):
- off-area patches are exactly 0 after normalisation (its crop pads the normalised area with
  zeros): off_area_fill = the normalisation mean;
- position codes come from a 29-row table indexed by trunc(52 * cell / 48), negatives wrapping
  to the table's end;
- normalisation constants (WEIGHTS.md section 4: what the reference rollouts used).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from model import checkpoint
from model.nets.embedder import EmbedderConfig, EmbedderModelConfig, PairEmbedder
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.position import PositionConfig
from model.nets.unet import SegModelConfig, UNet, UNetConfig

REPOSITORY = "aleksispi/airloc"
REPOSITORY_URL = "https://github.com/aleksispi/airloc"
# The constants the reference rollouts were made with (WEIGHTS.md section 4): rounded Dubai statistics.
REFERENCE_NORM_MEAN = (0.456, 0.462, 0.475)
REFERENCE_NORM_STD = (0.290, 0.296, 0.315)
# File names inside the authors' log folders, by kind; a folder may be given instead of the file.
RELEASE_FILES = {"agent": "final_model", "embedder": "doerch_embedder", "unet": "final_unet"}
# The original's position encoding: a 29-row table, index = trunc(pixel offset / patch size).
ORIGINAL_POSITION = PositionConfig(dim=256, rate=0.01, index="pixel_over_patch", table_rows=29, stride=52, patch=48)
PREPROCESSING = ("decode to 8-bit RGB, take the 500x500 source box, convert to float in [0, 1], resize to "
                 "260x260 (bilinear, antialiased, on the float tensor), centre-crop 256x256, normalise per "
                 "channel: what `airloc data import` does (model/data/areas.py), bit for bit")
LICENCE_NOTE = ("The authors' weights, published with their research code at "
                f"{REPOSITORY_URL}; the repository carries no licence file. Do not redistribute them "
                "or files converted from them.")


class OriginalFormatError(ValueError):
    """A file that is not one of the authors' release files, or one whose shapes do not fit."""


# -- reading and recognising a release file ---------------------------------------------------
def resolve(path, kind: str | None = None) -> Path:
    """The release file at `path`; a log folder holding exactly one known release file also works."""
    p = Path(path)
    if p.is_dir():
        names = [RELEASE_FILES[kind]] if kind else list(RELEASE_FILES.values())
        found = [p / n for n in names if (p / n).is_file()]
        if len(found) != 1:
            want = " or ".join(names)
            raise OriginalFormatError(f"{p}: a folder; expected it to hold one file named {want}"
                                      + (f", found {', '.join(f.name for f in found)}" if found else ""))
        return found[0]
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    return p


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_state_dict(path) -> dict[str, torch.Tensor]:
    """A release file's tensors, on the CPU (three of the five were saved on cuda:0)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(2)
    if not (zipfile.is_zipfile(path) or head[:1] == b"\x80"):
        raise OriginalFormatError(f"{path}: not a PyTorch file (neither torch's zip format nor a pickle)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means "not a release file"
        raise OriginalFormatError(f"{path}: a PyTorch file that is not a plain state dict of tensors "
                                  f"(torch.load with weights_only=True refuses it: "
                                  f"{str(e).splitlines()[0][:160]})") from None
    if isinstance(obj, dict) and obj.get("format") == checkpoint.FORMAT:
        raise OriginalFormatError(f"{path}: already an AiRLoc checkpoint (kind {obj.get('kind')!r}); "
                                  f"nothing to import")
    if not isinstance(obj, dict):
        raise OriginalFormatError(f"{path}: holds a {type(obj).__name__}, not a state dict "
                                  f"(a mapping of parameter names to tensors)")
    if not obj:
        raise OriginalFormatError(f"{path}: an empty state dict")
    for k, v in obj.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise OriginalFormatError(f"{path}: entry {k!r} is a {type(v).__name__}, not a tensor; "
                                      f"the release files are plain state dicts")
    return dict(obj)


def identify(sd: dict[str, torch.Tensor]) -> str:
    """'agent', 'embedder' or 'unet', from the key names (shapes are checked later)."""
    keys = set(sd)
    if any(k.startswith(("patch_emb.", "rnn.")) for k in keys):
        return "agent"
    if any(k.startswith(("inc.", "down1.", "outc.")) for k in keys):
        return "unet"
    if any(k.startswith(("start_double_conv1.", "goal_double_conv1.", "fc_int.")) for k in keys):
        return "embedder"
    raise OriginalFormatError("its keys match none of the original AiRLoc agent, embedder or U-Net "
                              f"(first keys: {', '.join(sorted(keys)[:4])})")


def _shape(t) -> str:
    return "[" + ",".join(str(s) for s in t.shape) + "]"


def check_against(sd: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], what: str, path) -> None:
    """Every key present, none extra, every shape equal; the error names the key and both shapes."""
    missing = [k for k in expected if k not in sd]
    extra = [k for k in sd if k not in expected]
    if extra:
        raise OriginalFormatError(f"{path}: keys that the {what} does not have: {', '.join(extra[:6])}"
                                  + (f" (and {len(extra) - 6} more)" if len(extra) > 6 else ""))
    if missing:
        raise OriginalFormatError(f"{path}: the {what} needs keys the file lacks: {', '.join(missing[:6])}"
                                  + (f" (and {len(missing) - 6} more)" if len(missing) > 6 else ""))
    for k, want in expected.items():
        got = sd[k]
        if got.shape != want.shape:
            raise OriginalFormatError(f"{path}: {k} has shape {_shape(got)} in the file, but the {what} "
                                      f"expects {_shape(want)}")
        if want.is_floating_point() != got.is_floating_point():
            raise OriginalFormatError(f"{path}: {k} is {got.dtype}, the {what} expects {want.dtype}")


def _need(sd, key: str, path, what: str) -> torch.Tensor:
    if key not in sd:
        raise OriginalFormatError(f"{path}: looks like an original {what} but has no {key}")
    t = sd[key]
    if t.dim() < 2:
        raise OriginalFormatError(f"{path}: {key} has shape {_shape(t)}; a weight matrix is expected")
    return t


def embedder_config_of(sd: dict, path, prefix: str = "") -> EmbedderConfig:
    c = int(_need(sd, f"{prefix}start_double_conv1.block1.conv.weight", path, "embedder").shape[1])
    if c not in (3, 4):
        raise OriginalFormatError(f"{path}: {prefix}start_double_conv1.block1.conv.weight takes {c} input "
                                  f"channels; the original embedders take 3 (RGB) or 4 (RGB + building mask)")
    latent = int(_need(sd, f"{prefix}fc_int.weight", path, "embedder").shape[0])
    n_out = int(_need(sd, f"{prefix}fc_out.weight", path, "embedder").shape[0])
    return EmbedderConfig(in_channels=c, patch=48, latent=latent, n_out=n_out)


def unet_config_of(sd: dict, path) -> UNetConfig:
    w = _need(sd, "inc.double_conv.0.weight", path, "U-Net")
    n_classes = int(_need(sd, "outc.conv.weight", path, "U-Net").shape[0])
    return UNetConfig(in_channels=int(w.shape[1]), base=int(w.shape[0]), n_classes=n_classes)


def checked_unet(path) -> tuple[UNetConfig, dict[str, torch.Tensor], Path]:
    path = resolve(path, "unet")
    sd = read_state_dict(path)
    kind = _identify(sd, path)
    if kind != "unet":
        raise OriginalFormatError(f"{path}: an original {kind} file, not a U-Net")
    cfg = unet_config_of(sd, path)
    check_against(sd, UNet(cfg).state_dict(), f"product's U-Net ({cfg.in_channels} in, base {cfg.base}, "
                  f"{cfg.n_classes} classes)", path)
    return cfg, sd, path


def _identify(sd, path) -> str:
    try:
        return identify(sd)
    except OriginalFormatError as e:
        raise OriginalFormatError(f"{path}: {e}") from None


# -- configs and the readable list of differences ---------------------------------------------
def agent_config(emb: EmbedderConfig, hidden: int, logits_in_input: bool, norm_mean, norm_std,
                 unet: UNetConfig | None) -> AgentConfig:
    return AgentConfig(embedder=emb, position=ORIGINAL_POSITION, hidden=hidden, use_lstm=True,
                       use_position=True, use_rgb=True, residual=True, logits_in_input=logits_in_input,
                       seg="unet" if unet is not None else "none", unet=unet,
                       norm_mean=tuple(norm_mean), norm_std=tuple(norm_std),
                       off_area_fill=tuple(norm_mean), grid_rows=5, grid_cols=5, grid_gap=4)


_WHY = {
    "position.index": "the row/column index is trunc(52 * cell / 48), the patch's top/left pixel over the "
                      "patch size, not the cell itself (equal for cells -4..11; 12 -> 13)",
    "position.table_rows": "codes are looked up in a 29-row table; a negative index counts from its end "
                           "(row -1 uses table row 28), as Python indexing does in the original",
    "norm_mean": "per-channel normalisation mean of the RGB input",
    "norm_std": "per-channel normalisation std of the RGB input",
    "off_area_fill": "an off-area patch shows the normalisation mean colour, so it is exactly 0.0 after "
                     "normalisation (the original crops the normalised area with zero padding), not black",
    "seg": "a 4th input channel, the building mask: for the agent the U-Net's prediction (argmax of its "
           "2 classes) from the normalised RGB patch; for the embedder the dataset's mask ('gt')",
    "embedder.in_channels": "4 input channels: normalised RGB and the building mask",
    "net.in_channels": "4 input channels: normalised RGB and a 0/1 building mask",
    "unet": "the U-Net that predicts the building mask (seg_net.* weights, from final_unet)",
}


def _diff(cfg, default, prefix: str = "") -> list[tuple[str, object, object]]:
    out = []
    for f in dataclasses.fields(cfg):
        v, d = getattr(cfg, f.name), getattr(default, f.name)
        if dataclasses.is_dataclass(v) and dataclasses.is_dataclass(d) and type(v) is type(d):
            out += _diff(v, d, f"{prefix}{f.name}.")
        elif v != d:
            out.append((f"{prefix}{f.name}", v, d))
    return out


def _fmt(v) -> str:
    if dataclasses.is_dataclass(v):
        return f"{type(v).__name__}({', '.join(f'{k}={x!r}' for k, x in dataclasses.asdict(v).items())})"
    return repr(v)


def differences(cfg, default=None) -> list[str]:
    """One readable line per config field that differs from the product's default."""
    default = default if default is not None else type(cfg)()
    return [f"{name} = {_fmt(v)} (product default {_fmt(d)}): {_WHY.get(name, 'as the original release')}"
            for name, v, d in _diff(cfg, default)]


def agent_conventions(cfg: AgentConfig) -> list[str]:
    """The original's settings that the product shares by default; listed so that nobody has to look."""
    e = cfg.embedder
    n_in = e.latent + (e.n_out if cfg.logits_in_input else 0)
    return [
        f"policy input [x ; l] = [embedding + position code ; embedder logits] ({n_in} values; "
        f"logits_in_input={cfg.logits_in_input}) into a {cfg.hidden}-unit LSTM whose state starts at zero "
        f"each game",
        f"move probabilities softmax(fc(h) + l): the embedder's logits are added to the head (residual={cfg.residual})",
        f"position code: sin/cos, {cfg.position.dim // 2} values for the row then {cfg.position.dim // 2} for the "
        f"column, frequency exp(-{cfg.position.rate} j) for even column j",
        "actions 0 = up, then clockwise (up-right, right, down-right, down, down-left, left, up-left)",
        f"{cfg.grid_rows}x{cfg.grid_cols} grid of {e.patch} px patches {cfg.grid_gap} px apart in a 256 px area; "
        f"T = 10 moves; success on the goal cell",
        f"preprocessing: {PREPROCESSING}",
    ]


# -- conversion -------------------------------------------------------------------------------
@dataclass
class Converted:
    kind: str                 # "agent" | "embedder" | "unet" (the product's checkpoint kinds)
    name: str
    config: object
    state_dict: dict
    meta: dict = field(default_factory=dict)

    def save(self, path, overwrite: bool = False) -> Path:
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} already exists (pass --overwrite to replace it)")
        return checkpoint.save(path, self.kind, self.config, self.state_dict, self.meta)


def _file_meta(path: Path) -> dict:
    info = path.parent / "info.json"
    out = {"file": path.name, "folder": path.parent.name, "sha256": file_sha256(path)}
    if info.is_file():
        try:
            out["authors_info"] = json.loads(info.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass   # the run metadata is a courtesy; the weights do not depend on it
    return out


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)


def _norm(norm_mean, norm_std, norm_source):
    mean = tuple(float(v) for v in (norm_mean if norm_mean is not None else REFERENCE_NORM_MEAN))
    std = tuple(float(v) for v in (norm_std if norm_std is not None else REFERENCE_NORM_STD))
    if len(mean) != 3 or len(std) != 3:
        raise ValueError(f"normalisation needs 3 values each (R, G, B); got mean {mean}, std {std}")
    if any(s <= 0 for s in std):
        raise ValueError(f"normalisation std must be positive, got {std}")
    if norm_source is None:
        norm_source = ("WEIGHTS.md section 4: the constants the reference rollouts used (rounded Dubai statistics)"
                       if norm_mean is None and norm_std is None else "given on the command line")
    return mean, std, norm_source


def convert(path, embedder=None, unet=None, norm_mean=None, norm_std=None, norm_source: str | None = None,
            name: str | None = None) -> Converted:
    """Turn one release file (agent, embedder or U-Net) into a product checkpoint, checked key by key."""
    path = resolve(path)
    sd = read_state_dict(path)
    kind = _identify(sd, path)
    mean, std, norm_source = _norm(norm_mean, norm_std, norm_source)
    base_meta = {"origin": "the authors' release of AiRLoc (trained by them on Massachusetts Buildings, "
                           "500x500 crops)",
                 "repository": REPOSITORY, "repository_url": REPOSITORY_URL, "licence_note": LICENCE_NOTE,
                 "source": _file_meta(path), "converted_by": "airloc checkpoint import-original",
                 "normalisation": {"mean": list(mean), "std": list(std), "from": norm_source}}
    if kind == "agent":
        return _convert_agent(path, sd, embedder, unet, mean, std, name, base_meta)
    if embedder is not None or unet is not None:
        raise ValueError(f"{path}: an original {kind} file; --embedder and --unet only apply to agents")
    if kind == "embedder":
        return _convert_embedder(path, sd, mean, std, name, base_meta)
    net, sd, path = checked_unet(path)
    cfg = SegModelConfig(net=net, norm_mean=mean, norm_std=std, building_class="building")
    name = name or "airloc-original-unet"
    return Converted("unet", name, cfg, sd,
                     {**base_meta, "name": name, "differences": differences(cfg),
                      "conventions": ["input: normalised RGB patches; output: 2 class scores per pixel, "
                                      "argmax 1 = building", f"preprocessing: {PREPROCESSING}"]})


def _convert_embedder(path, sd, mean, std, name, base_meta) -> Converted:
    net = embedder_config_of(sd, path)
    variant = "rgb" if net.in_channels == 3 else "semseg"
    check_against(sd, PairEmbedder(net).state_dict(), f"product's {net.in_channels}-channel pair embedder", path)
    cfg = EmbedderModelConfig(net=net, norm_mean=mean, norm_std=std, seg="gt" if variant == "semseg" else "none",
                              off_area_fill=mean, grid_rows=5, grid_cols=5, grid_gap=4)
    name = name or f"airloc-original-embedder-{variant}"
    meta = {**base_meta, "name": name, "agent_name": f"local-{name}", "variant": variant,
            "differences": differences(cfg),
            "conventions": ["outputs 8 logits over the directions from the first patch to the second, "
                            "in the action order (0 = up, then clockwise)", f"preprocessing: {PREPROCESSING}"]
            + (["4th channel: a 0/1 building mask of the patch (the Local baseline shows it the dataset's "
                "ground-truth mask)"] if variant == "semseg" else [])}
    return Converted("embedder", name, cfg, sd, meta)


def _convert_agent(path, sd, embedder, unet, mean, std, name, base_meta) -> Converted:
    meta = dict(base_meta)
    own_emb = {k.removeprefix("patch_emb."): v for k, v in sd.items() if k.startswith("patch_emb.")}
    if embedder is not None:
        epath = resolve(embedder, "embedder")
        esd = read_state_dict(epath)
        if _identify(esd, epath) != "embedder":
            raise OriginalFormatError(f"{epath}: an original {identify(esd)} file, not an embedder (--embedder)")
        check_against(esd, PairEmbedder(embedder_config_of(esd, epath)).state_dict(), "product's pair embedder", epath)
        meta["embedder_file"] = _file_meta(epath)
        if own_emb:
            # The original loads the embedder first, then the agent file over it: the agent's own weights win.
            meta["embedder_file"]["equals_agent_patch_emb"] = _equal(own_emb, esd)
        else:
            sd = {**sd, **{f"patch_emb.{k}": v for k, v in esd.items()}}
            meta["embedder_file"]["used_for"] = "patch_emb.* (the agent file has none)"
    emb_cfg = embedder_config_of(sd, path, "patch_emb.")
    hh = _need(sd, "rnn.weight_hh_l0", path, "agent")
    ih = _need(sd, "rnn.weight_ih_l0", path, "agent")
    hidden = int(hh.shape[1])
    if int(ih.shape[1]) not in (emb_cfg.latent, emb_cfg.latent + emb_cfg.n_out):
        raise OriginalFormatError(f"{path}: rnn.weight_ih_l0 has shape {_shape(ih)}; its input width should be "
                                  f"{emb_cfg.latent + emb_cfg.n_out} (embedding + logits) or {emb_cfg.latent}")
    logits_in_input = int(ih.shape[1]) == emb_cfg.latent + emb_cfg.n_out
    variant = "rgb" if emb_cfg.in_channels == 3 else "semseg"

    unet_cfg = None
    if variant == "semseg":
        own_unet = {k.removeprefix("seg_net."): v for k, v in sd.items() if k.startswith("seg_net.")}
        if unet is not None:
            unet_cfg, usd, upath = checked_unet(unet)
            meta["unet_file"] = _file_meta(upath)
            if own_unet:
                meta["unet_file"]["equals_agent_seg_net"] = _equal(own_unet, usd)
            else:
                sd = {**sd, **{f"seg_net.{k}": v for k, v in usd.items()}}
        elif own_unet:
            unet_cfg = unet_config_of(own_unet, path)
        else:
            raise OriginalFormatError(
                f"{path}: the segmentation agent (4-channel patch_emb) holds no U-Net weights; the original "
                f"builds its seg_net from the release's U-Net: pass --unet PATH (unet/final_unet)")
        if unet_cfg.in_channels != 3 or unet_cfg.n_classes != 2:
            raise OriginalFormatError(f"the agent's U-Net must map 3 channels (RGB) to 2 classes, this one maps "
                                      f"{unet_cfg.in_channels} to {unet_cfg.n_classes}")
    elif unet is not None:
        raise ValueError(f"{path}: an RGB agent (3-channel patch_emb); --unet is for the segmentation agent")

    cfg = agent_config(emb_cfg, hidden, logits_in_input, mean, std, unet_cfg)
    variant_name = "rgb" if variant == "rgb" else "semseg"
    check_against(sd, AirLocPolicy(cfg).state_dict(),
                  f"product's AiRLoc policy ({emb_cfg.in_channels}-channel embedder, {hidden}-unit LSTM"
                  + (", U-Net" if unet_cfg else "") + ")", path)
    name = name or f"airloc-original-{variant_name}"
    meta.update({"name": name, "variant": variant, "differences": differences(cfg),
                 "conventions": agent_conventions(cfg)})
    return Converted("agent", name, cfg, sd, meta)


# -- normalisation statistics of a prepared dataset --------------------------------------------
def dataset_stats(dataset, split: str = "train") -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and population std of a split's areas, computed as training does."""
    from model.train.data import channel_stats, load_split

    return channel_stats(load_split(dataset, split).areas)
