"""Released checkpoint folders → project ``weights_N``-style folders (``scripts/convert_checkpoint.py``).

``--from endoufm_authors``: the EndoUFM authors' weights folder: ``depth_model.pth`` (required; their released
file) and any of ``decompose_encoder.pth``, ``decompose_decoder.pth``, ``adjust_net.pth``, ``pose_encoder.pth`` +
``pose.pth``. ``--from monodepth2``: ``encoder.pth`` + ``depth.pth`` (the ResNet-18 depth net, ``--depth_net
resnet18``; ``encoder.pth``'s ``height``, ``width``, ``use_stereo`` are read) and optionally ``pose_encoder.pth`` +
``pose.pth`` (AF-SfMLearner / IID-SfMLearner / monodepth2). The architecture is read from the keys (adapter
type and rank, adapted layers, Res-DSC blocks, adapted SAM blocks), never guessed; the layouts and their strict
loading are ``checkpoints.layouts``. The folder gets ``opts.json``, one ``<network>.pth`` per network present and
``conversion.json`` (what was converted, dropped keys, what the folder can and cannot be used for).
"""

from __future__ import annotations

import os
import re
from typing import Any, Dict, List, Mapping, Optional, Tuple

import torch

from ..errors import CheckpointError, CheckpointNotFoundError
from ..networks.pose import POSE_PRESETS
from ..networks.pretrained.common import CheckpointKeyError
from ..networks.sam_encoder import SAM_PRESETS
from ..networks.vit import VIT_PRESETS
from ..options import OptionsError, check_values, options_from_dict
from . import layouts
from .folders import CONVERSION_RECORD, NETWORK_NAMES, build_seeded, load_torch_file, save_networks

__all__ = ["SOURCES", "AUTHORS_FILES", "MONODEPTH2_FILES", "read_state", "authors_depth_options",
           "authors_decomposition_options", "convert_folder"]

SOURCES = ("endoufm_authors", "monodepth2")
AUTHORS_FILES = ("depth_model.pth", "decompose_encoder.pth", "decompose_decoder.pth", "adjust_net.pth",
                 "pose_encoder.pth", "pose.pth")
MONODEPTH2_FILES = ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth")
MONODEPTH2_META = ("height", "width", "use_stereo")
TARGET_SETS = {frozenset({"mlp.fc1", "mlp.fc2"}): "mlp", frozenset({"attn.qkv"}): "attn",
               frozenset({"attn.qkv", "mlp.fc1", "mlp.fc2"}): "attn_mlp"}


def read_state(path: str) -> Dict[str, Any]:
    """A state dict file (tensors, and a few ints / bools as monodepth2's ``encoder.pth``), read on the CPU."""
    obj = load_torch_file(path)
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{path}: expected a state dict (key -> tensor), got {type(obj).__name__}")
    return dict(obj)


def _adapters(state: Mapping[str, Any], prefix: str) -> Tuple[Dict[int, set], Optional[int], bool]:
    """``({block: adapted linear names}, rank, whether the adapters carry vectors)`` of the ``lora_*`` keys
    under ``prefix`` (``<prefix>blocks.<b>.<linear>.lora_A``)."""
    pattern = re.compile(re.escape(prefix) + r"blocks\.(\d+)\.(.+)\.lora_A\Z")
    blocks: Dict[int, set] = {}
    ranks = set()
    for key, value in state.items():
        m = pattern.match(key)
        if m:
            blocks.setdefault(int(m.group(1)), set()).add(m.group(2))
            ranks.add(int(value.shape[0]))
    if len(ranks) > 1:
        raise CheckpointKeyError(f"adapters of different ranks {sorted(ranks)} under {prefix or 'the root'}: not "
                                 "one adapter configuration")
    vectors = any(k.startswith(prefix) and k.endswith(".lora_U") for k in state)
    return blocks, (ranks.pop() if ranks else None), vectors


def _adapter_kind(rank: Optional[int], vectors: bool, vector_kind: str) -> Tuple[str, float]:
    """(kind, alpha) as the authors build them: RVLoRA / DV-LoRA with alpha = r (s = 1), LoRA with alpha 1."""
    if rank is None:
        return "none", 4.0
    if vectors:
        return vector_kind, float(rank)
    return "lora", 1.0


def _num_blocks(state: Mapping[str, Any], prefix: str) -> int:
    idx = [int(m.group(1)) for k in state for m in [re.match(re.escape(prefix) + r"blocks\.(\d+)\.", k)] if m]
    return max(idx) + 1 if idx else 0


def authors_depth_options(state: Mapping[str, Any], source: str, vector_kind: str = "rvlora") -> Dict[str, Any]:
    """The depth options of the authors' ``depth_model.pth`` read from its keys: ViT size, adapter type, rank and
    targets, Res-DSC blocks (their forward: last-4-block taps, zero-padded heads, [0, 1] input)."""
    if "encoder.cls_token" not in state or "encoder.pos_embed" not in state:
        raise CheckpointKeyError(f"{source}: missing keys encoder.cls_token / encoder.pos_embed: not the authors' "
                                 "depth_model.pth layout")
    dim, depth = int(state["encoder.cls_token"].shape[-1]), _num_blocks(state, "encoder.")
    presets = [n for n, c in VIT_PRESETS.items() if (c.dim, c.depth) == (dim, depth)]
    if not presets:
        raise CheckpointKeyError(f"{source}: a ViT of width {dim} and {depth} blocks is none of {sorted(VIT_PRESETS)}")
    blocks, rank, vectors = _adapters(state, "encoder.")
    kind, alpha = _adapter_kind(rank, vectors, vector_kind)
    targets = "mlp"
    if blocks:
        sets = {frozenset(v) for v in blocks.values()}
        if len(sets) != 1 or len(blocks) != depth or next(iter(sets)) not in TARGET_SETS:
            raise CheckpointKeyError(f"{source}: adapters on blocks {sorted(blocks)} ({sorted(set().union(*sets))}): "
                                     "not the same linears of every block, which this model cannot express")
        targets = TARGET_SETS[next(iter(sets))]
    res_dsc = sorted({int(m.group(1)) for k in state for m in [re.match(r"encoder\.blocks\.(\d+)\.residual_\.", k)] if m})
    return {"depth_net": "depth_anything", "depth_encoder": presets[0], "depth_anything_version": "v1",
            "depth_adapter": kind, "adapter_rank": rank or 4, "adapter_alpha": alpha, "adapter_targets": targets,
            "res_dsc_blocks": res_dsc, "disp_head_padding": "zeros", "depth_imagenet_normalize": False}


def authors_decomposition_options(state: Mapping[str, Any], source: str, vector_kind: str = "rvlora"
                                  ) -> Dict[str, Any]:
    """The decomposition options of the authors' ``decompose_encoder.pth``: SAM size, adapter type and rank, the
    number of adapted last blocks (``mlp.lin1`` / ``mlp.lin2``)."""
    prefix = "medsam.image_encoder."
    if prefix + "pos_embed" not in state:
        raise CheckpointKeyError(f"{source}: missing key {prefix}pos_embed: not the authors' decompose_encoder.pth")
    dim, depth = int(state[prefix + "pos_embed"].shape[-1]), _num_blocks(state, prefix)
    presets = [n for n, c in SAM_PRESETS.items() if (c.embed_dim, c.depth) == (dim, depth)]
    if not presets:
        raise CheckpointKeyError(f"{source}: a SAM encoder of width {dim} and {depth} blocks is none of "
                                 f"{sorted(SAM_PRESETS)}")
    blocks, rank, vectors = _adapters(state, prefix)
    kind, alpha = _adapter_kind(rank, vectors, vector_kind)
    if blocks and (sorted(blocks) != list(range(depth - len(blocks), depth))
                   or any(v != {"mlp.lin1", "mlp.lin2"} for v in blocks.values())):
        raise CheckpointKeyError(f"{source}: SAM adapters on blocks {sorted(blocks)}: this model adapts mlp.lin1/"
                                 "lin2 of the last blocks only")
    return {"decomp_encoder": presets[0], "decomp_adapter": kind, "decomp_adapter_rank": rank or 4,
            "decomp_adapter_alpha": alpha, "decomp_adapter_blocks": len(blocks), "decomp_res_dsc_blocks": [],
            "decomp_decoder_train": "heads"}


def _present(folder: str, names) -> List[str]:
    return [n for n in names if os.path.isfile(os.path.join(folder, n))]


def _pair(folder: str, a: str, b: str, found: List[str]) -> bool:
    if (a in found) != (b in found):
        have, lack = (a, b) if a in found else (b, a)
        raise CheckpointNotFoundError(f"{folder} has {have} but no {lack}: the two files are one network")
    return a in found


def _authors_plan(folder: str, vector_kind: str) -> Tuple[Dict[str, Any], Dict[str, Tuple[layouts.Layout, Dict]]]:
    found = _present(folder, AUTHORS_FILES)
    if "depth_model.pth" not in found:
        raise CheckpointNotFoundError(f"{folder} has no depth_model.pth (the authors' depth network; files found: "
                                      f"{found or 'none'})")
    depth_path = os.path.join(folder, "depth_model.pth")
    depth = read_state(depth_path)
    values = authors_depth_options(depth, depth_path, vector_kind)
    plan = {"depth": (layouts.AUTHORS_DEPTH, depth, [depth_path])}
    if _pair(folder, "decompose_encoder.pth", "decompose_decoder.pth", found):
        enc_path, dec_path = (os.path.join(folder, f) for f in ("decompose_encoder.pth", "decompose_decoder.pth"))
        enc = read_state(enc_path)
        values.update(authors_decomposition_options(enc, enc_path, vector_kind))
        merged = {**enc, **read_state(dec_path)}
        plan["decomposition"] = (layouts.AUTHORS_DECOMPOSITION, merged, [enc_path, dec_path])
    if "adjust_net.pth" in found:
        path = os.path.join(folder, "adjust_net.pth")
        plan["adjust"] = (layouts.AUTHORS_ADJUST, read_state(path), [path])
    if _pair(folder, "pose_encoder.pth", "pose.pth", found):
        plan["pose"] = _pose_plan(folder, values)
    return values, plan


def pose_encoder_preset(state: Mapping[str, Any], source: str) -> str:
    """The ``--pose_encoder`` preset of a monodepth2-layout ``pose_encoder.pth`` (its conv1 width)."""
    conv1 = state.get("encoder.conv1.weight")
    presets = [n for n, c in POSE_PRESETS.items() if conv1 is not None and c.base_width == conv1.shape[0]]
    if not presets:
        raise CheckpointKeyError(f"{source}: encoder.conv1.weight {None if conv1 is None else tuple(conv1.shape)} "
                                 f"fits none of the pose encoders {sorted(POSE_PRESETS)}")
    return presets[0]


def _pose_plan(folder: str, values: Dict[str, Any]):
    paths = [os.path.join(folder, f) for f in ("pose_encoder.pth", "pose.pth")]
    encoder = read_state(paths[0])
    values["pose_encoder"] = pose_encoder_preset(encoder, paths[0])
    merged = {f"pose_encoder.{k}": v for k, v in encoder.items()}
    merged.update({f"pose.{k}": v for k, v in read_state(paths[1]).items()})
    return layouts.MONODEPTH2_POSE, merged, paths


def _monodepth2_plan(folder: str) -> Tuple[Dict[str, Any], Dict[str, Tuple[layouts.Layout, Dict]], Dict[str, Any]]:
    found = _present(folder, MONODEPTH2_FILES)
    if not _pair(folder, "encoder.pth", "depth.pth", found):
        raise CheckpointNotFoundError(f"{folder} has no encoder.pth / depth.pth (a monodepth2-layout depth net; "
                                      f"files found: {found or 'none'})")
    paths = [os.path.join(folder, f) for f in ("encoder.pth", "depth.pth")]
    encoder = read_state(paths[0])
    meta = {k: encoder.pop(k) for k in MONODEPTH2_META if k in encoder}
    merged = {**encoder, **read_state(paths[1])}
    plan = {"depth": (layouts.MONODEPTH2_DEPTH, merged, paths)}
    values: Dict[str, Any] = {"depth_net": "resnet18"}
    if _pair(folder, "pose_encoder.pth", "pose.pth", found):
        plan["pose"] = _pose_plan(folder, values)
    return values, plan, meta


def _usage(names: List[str]) -> Dict[str, List[str]]:
    can, cannot = [], []
    if "depth" in names:
        can += ["evaluate_depth.py --load_weights_folder", "scripts/predict.py --load_weights_folder"]
    if "pose" in names:
        can.append("evaluate_pose.py --load_weights_folder")
    else:
        cannot.append("evaluate_pose.py (no pose files were converted)")
    absent = [n for n in NETWORK_NAMES if n not in names]
    if absent:
        can.append(f"train.py --load_weights_folder (fine-tuning): loads {', '.join(names)}; "
                   f"{', '.join(absent)} start from the options (their *_ckpt files or --random_init)")
    else:
        can.append("train.py --load_weights_folder (fine-tuning every network)")
    return {"usable_for": can, "not_usable_for": cannot}


def convert_folder(source: str, folder: str, out: str, height: Optional[int] = None, width: Optional[int] = None,
                   vector_adapter: str = "rvlora", input_norm: Optional[str] = None,
                   pose_output_scale: float = 0.001) -> Dict[str, Any]:
    """Convert ``folder`` (``source`` ∈ SOURCES) into the project folder ``out`` (written atomically); returns
    the ``conversion.json`` record. ``pose_output_scale``: the pose decoder's factor the files were trained with
    (0.001 IID-/AF-SfMLearner and the authors; 0.01 monodepth2's own). Every failure is one-line
    ``CheckpointError`` / ``OptionsError``."""
    if source not in SOURCES:
        raise OptionsError(f"--from: expected one of {list(SOURCES)}, got {source!r}")
    if not os.path.isdir(folder):
        raise CheckpointNotFoundError(f"--input {folder} is not a folder")
    meta: Dict[str, Any] = {}
    notes: List[str] = []
    if source == "endoufm_authors":
        values, plan = _authors_plan(folder, vector_adapter)
        values["pose_input_norm"] = input_norm or "none"
        height, width = height or 256, width or 320
        if vector_adapter == "dvlora":
            values["dvlora_train_vectors"] = False  # the authors' trainer never trains u, v
    else:
        values, plan, meta = _monodepth2_plan(folder)
        height = height or int(meta.get("height", 256))
        width = width or int(meta.get("width", 320))
        values["resnet_input_norm"] = values["pose_input_norm"] = input_norm or "monodepth2"
        if meta.get("use_stereo"):
            notes.append("encoder.pth says use_stereo: trained with a stereo pair (metric scale); evaluation "
                         "median-scales all the same")
    values["pose_output_scale"] = pose_output_scale
    multiple = 32 if source == "monodepth2" else 16  # ResNet-18 depth net: 5 stride-2 stages; ViT: 16-px tokens
    if height % multiple or width % multiple:
        raise OptionsError(f"--height/--width {height}x{width}: the converted networks need multiples of {multiple}")
    opts = options_from_dict({**values, "height": height, "width": width})
    check_values(opts, ("pose_output_scale",))  # before anything is built or written
    names = [n for n in NETWORK_NAMES if n in plan]
    nets = build_seeded(opts, names)
    dropped: Dict[str, Dict[str, int]] = {}
    for name in names:
        layout, state, paths = plan[name]
        lost = layouts.load_layout(nets[name], state, layout, " + ".join(paths))
        if lost:
            dropped[" + ".join(os.path.basename(p) for p in paths)] = {
                prefix: sum(k.startswith(prefix) for k in lost) for prefix in layout.dropped}
        nets[name].eval()
    record = {"from": source, "input": os.path.abspath(folder), "networks": names,
              "architecture": {k: values[k] for k in sorted(values)}, "height": height, "width": width,
              "monodepth2_meta": {k: (v.item() if torch.is_tensor(v) else v) for k, v in meta.items()},
              "dropped_keys (unused by the forward: key prefix -> count)": dropped, "notes": notes, **_usage(names)}
    save_networks(out, nets, opts, extra_json={CONVERSION_RECORD: record})
    return record
