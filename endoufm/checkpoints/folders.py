"""Run checkpoints: ``weights_N/`` folders, written atomically, loaded strictly.

A ``weights_N`` folder holds

- ``opts.json``: the resolved options, enough to rebuild every network (``options.load_options``);
- ``<name>.pth`` for each network (``depth``, ``decomposition``, ``pose``, ``adjust``): either the full state
  dict or, with ``trainable_only``, ``{"own": {...}, "base_weights": [names], "base_source": file}``: every
  tensor that is not in the pretrained file (trained tensors, frozen random ones such as RVLoRA's u, v and
  VeRA's shared A, B, the randomly initialised frozen decomposition decoder, BatchNorm statistics) is saved;
  only the frozen tensors the pretrained file named in the options provides (``pretrained_base_keys``) are
  left out and rebuilt from it (an adapter checkpoint of a few MB). Without a pretrained file nothing is
  left out, so a network loads alone, under any ``--seed``, with the same tensors;
- ``training_state.pth`` (training checkpoints only): optimiser, scheduler, epoch, step, RNG states.

Folders are written to a temporary sibling and renamed into place, so a killed process never leaves a
half-written ``weights_N``.
"""

from __future__ import annotations

import argparse
import copy
import os
import random
from typing import Any, Dict, Iterable, Optional, Set, Tuple

import numpy as np
import torch
from torch import nn

from ..errors import CheckpointError, CheckpointNotFoundError, EndoUFMError, NonFiniteError, disk_error
from ..io.atomic import atomic_folder, write_json
from ..networks.build import build_networks
from ..networks.pretrained.common import CheckpointKeyError, load_strict
from ..options import OptionsError, load_options, save_options

PRETRAINED_OPTIONS = {"depth": "depth_anything_ckpt", "decomposition": "medsam_ckpt", "pose": "pose_ckpt"}
NETWORK_NAMES = ("depth", "decomposition", "pose", "adjust")


def pretrained_option(name: str, opts: argparse.Namespace) -> Optional[str]:
    """The option naming network ``name``'s pretrained file (``--depth_resnet_ckpt`` for ``--depth_net
    resnet18``), or None for a network without one (Φ_L)."""
    if name == "depth" and getattr(opts, "depth_net", "depth_anything") == "resnet18":
        return "depth_resnet_ckpt"
    return PRETRAINED_OPTIONS.get(name)


CONVERSION_RECORD = "conversion.json"  # written by checkpoints.convert: where a converted folder came from


def missing_pretrained(opts: argparse.Namespace, skip: Iterable[str] = ()) -> list:
    """The pretrained-checkpoint options (``--depth_anything_ckpt`` …) that ``--require_pretrained`` needs and
    ``opts`` leaves unset, for the networks not in ``skip`` (loaded from elsewhere) nor in ``--random_init`` (nor
    the decomposition net under ``--loss_variant monodepth2``, which does not run it)."""
    if not getattr(opts, "require_pretrained", False):
        return []
    random = set(getattr(opts, "random_init", None) or [])
    if "all" in random:
        return []
    if getattr(opts, "loss_variant", "endoufm") == "monodepth2":  # the control never runs the decomposition net
        random.add("decomposition")
    return [f"--{option}" for name in NETWORK_NAMES if name not in set(skip) and name not in random
            for option in [pretrained_option(name, opts)] if option and not getattr(opts, option, None)]


def folder_networks(folder: str) -> Tuple[list, bool]:
    """``(networks with a <name>.pth in folder, whether the folder is a converted one)``; a training
    ``--load_weights_folder`` that is not converted must hold all four (CheckpointNotFoundError otherwise)."""
    if not os.path.isdir(folder):
        raise CheckpointNotFoundError(f"weights folder not found: {folder}")
    present = [n for n in NETWORK_NAMES if os.path.isfile(os.path.join(folder, f"{n}.pth"))]
    converted = os.path.isfile(os.path.join(folder, CONVERSION_RECORD))
    if not converted and len(present) != len(NETWORK_NAMES):
        absent = [n for n in NETWORK_NAMES if n not in present]
        raise CheckpointNotFoundError(f"{folder} has no {', '.join(f'{n}.pth' for n in absent)} (a training "
                                      "weights folder holds every network; a folder written by "
                                      "scripts/convert_checkpoint.py may hold fewer)")
    if not present:
        raise CheckpointNotFoundError(f"{folder} holds no network file ({', '.join(NETWORK_NAMES)}.pth)")
    return present, converted


def initial_networks(opts: argparse.Namespace, report: bool = True) -> list:
    """Before any training work: the networks ``--load_weights_folder`` provides (a converted folder may hold
    only some; ``report`` prints which), and ``--require_pretrained``'s refusal (``OptionsError`` naming the
    missing options) when another network would start from random weights without ``--random_init``."""
    loaded: list = []
    if opts.load_weights_folder:
        loaded, converted = folder_networks(opts.load_weights_folder)
        if converted and len(loaded) < len(NETWORK_NAMES) and report:
            others = [n for n in NETWORK_NAMES if n not in loaded]
            print(f"{opts.load_weights_folder} (converted) holds {', '.join(loaded)}; "
                  f"{', '.join(others)} built from the options")
    missing = missing_pretrained(opts, skip=loaded)
    if missing:
        raise OptionsError(f"--require_pretrained (the paper configs): {', '.join(missing)} not given; the "
                           "authors' code always loads them. Pass the files, or --random_init NET ... (or "
                           "all) to train those networks from random weights on purpose")
    return loaded


def _unwrap(net: nn.Module) -> nn.Module:
    return net.module if hasattr(net, "module") and isinstance(net, nn.parallel.DistributedDataParallel) else net


def pretrained_base_keys(net: nn.Module, base_source: Optional[str]) -> Set[str]:
    """State-dict keys of ``net`` whose values the pretrained file ``base_source`` gives and that never train
    (the network's ``pretrained_tensors()`` less its ``trainable_parameters()``): what a trainable-only
    checkpoint leaves out. Empty without a pretrained file (random weights are saved, never re-drawn)."""
    if not base_source or not hasattr(net, "pretrained_tensors"):
        return set()
    frozen = {id(t) for t in net.pretrained_tensors()} - {id(p) for p in net.trainable_parameters()}
    return {k for k, v in net.state_dict(keep_vars=True).items() if id(v) in frozen}


def network_state(net: nn.Module, trainable_only: bool, base_source: Optional[str]) -> Dict[str, Any]:
    """What ``<name>.pth`` holds for one network: the full state dict, or with ``trainable_only``
    ``{"own": every tensor not in the pretrained file (trained, frozen random such as RVLoRA's u, v or VeRA's
    A, B, randomly initialised frozen layers, BatchNorm statistics), "base_weights": [names rebuilt from the
    file], "base_source": the file}``."""
    net = _unwrap(net)
    state = net.state_dict()
    if not trainable_only:
        return state
    base = pretrained_base_keys(net, base_source)
    return {
        "own": {k: v for k, v in state.items() if k not in base},
        "base_weights": sorted(base),
        "base_source": base_source,
    }


def _own_tensors(obj: Any) -> Optional[Dict[str, Any]]:
    """The saved tensors of a trainable-only file (``"own"``; ``"trainable"`` in files of older versions),
    or None for a full state dict."""
    if isinstance(obj, dict) and "base_weights" in obj:
        return obj.get("own", obj.get("trainable"))
    return None
def nonfinite_tensors(obj: Any, prefix: str = "") -> list:
    """Names (dotted paths) of the floating-point tensors in ``obj`` (nested dicts / lists / tensors) that hold
    a NaN or an infinity."""
    bad = []
    if torch.is_tensor(obj):
        if obj.is_floating_point() or obj.is_complex():
            if not bool(torch.isfinite(obj).all()):
                bad.append(prefix or "<tensor>")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            bad += nonfinite_tensors(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            bad += nonfinite_tensors(v, f"{prefix}[{i}]")
    return bad


def save_networks(folder: str, nets: Dict[str, nn.Module], opts: argparse.Namespace,
                  trainable_only: bool = False, training_state: Optional[Dict[str, Any]] = None,
                  extra_json: Optional[Dict[str, Any]] = None) -> str:
    """Write ``folder`` (a ``weights_N``) atomically: options, one file per network, optional training state.

    ``extra_json``: further JSON files written inside the same atomic replacement (``{file name: data}``, e.g.
    the converter's ``conversion.json``). Refuses (``NonFiniteError``, nothing written) when a tensor to be saved holds NaN or inf; a failed write
    (full disk) raises ``DiskFullError`` naming the file, and the previous ``folder`` stays as it was.
    """
    states = {}
    for name, net in nets.items():
        option = pretrained_option(name, opts)
        source = getattr(opts, option, None) if option else None
        states[name] = network_state(net, trainable_only, source)
    bad = [f"{name}.{k}" for name, state in states.items() for k in nonfinite_tensors(state)]
    if training_state is not None:
        bad += [f"training_state.{k}" for k in nonfinite_tensors(training_state.get("optimizer", {}))]
    if bad:
        raise NonFiniteError(f"refusing to write {folder}: {len(bad)} tensor(s) hold NaN or inf, e.g. "
                             f"{', '.join(bad[:5])} (the previous checkpoint there is left as it was)")
    with atomic_folder(folder) as tmp:
        path = os.path.join(tmp, "opts.json")
        try:
            save_options(opts, tmp)
            for name, state in states.items():
                path = os.path.join(tmp, f"{name}.pth")
                torch.save(state, path)
            if training_state is not None:
                path = os.path.join(tmp, "training_state.pth")
                torch.save(training_state, path)
            for file_name, data in (extra_json or {}).items():
                path = os.path.join(tmp, file_name)
                write_json(path, data, indent=2)
        except EndoUFMError:
            raise
        except (OSError, RuntimeError) as exc:
            raise disk_error(os.path.join(folder, os.path.basename(path)), exc) from exc
    return folder


def load_torch_file(path: str, weights_only: bool = True) -> Any:
    """``torch.load`` on the CPU; a missing, empty, truncated or foreign file is a ``CheckpointError`` naming it."""
    if not os.path.isfile(path):
        raise CheckpointNotFoundError(f"checkpoint file not found: {path}")
    if os.path.getsize(path) == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): a truncated checkpoint (a killed or failed save?)")
    try:
        return torch.load(path, map_location="cpu", weights_only=weights_only)
    except Exception as exc:  # noqa: BLE001 - every failure to read is reported with the file's name
        text = str(exc)
        if isinstance(exc, EOFError) or "central directory" in text or "PytorchStreamReader" in text \
                or "unexpected EOF" in text:
            raise CheckpointError(f"{path} is truncated or damaged: it cannot be read as a PyTorch checkpoint "
                                  "(a killed or failed save, or an incomplete copy?)") from None
        raise CheckpointError(f"{path} is not a checkpoint written by EndoUFM (it cannot be read as a PyTorch "
                              f"state file: {type(exc).__name__})") from None


def build_seeded(opts: argparse.Namespace, names: Iterable[str]) -> Dict[str, nn.Module]:
    """Build networks under ``torch.manual_seed(opts.seed)``: random weights are reproducible."""
    state = torch.random.get_rng_state()
    torch.manual_seed(opts.seed)
    try:
        return build_networks(opts, tuple(names))
    finally:
        torch.random.set_rng_state(state)


def starting_networks(opts: argparse.Namespace, names: Iterable[str], loaded: Iterable[str]) -> Dict[str, nn.Module]:
    """The networks ``names`` a run starts from: ``build_seeded`` (so a prefix of ``NETWORK_NAMES`` draws what
    the whole set draws for it), then ``--load_weights_folder``'s file for each of ``loaded``
    (``initial_networks``) that is among them."""
    nets = build_seeded(opts, names)
    for name in loaded:
        if name in nets:
            load_network_state(nets[name], os.path.join(opts.load_weights_folder, f"{name}.pth"))
    return nets


def load_network_state(net: nn.Module, path: str) -> None:
    """Load ``<name>.pth`` (full or trainable-only) into ``net``; every key mismatch is an error."""
    if not os.path.isfile(path):
        raise CheckpointNotFoundError(f"network weights not found: {path}")
    obj = load_torch_file(path)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} is not a checkpoint written by EndoUFM (expected a state dict, got "
                              f"{type(obj).__name__})")
    net = _unwrap(net)
    saved = _own_tensors(obj)
    if saved is not None:
        own = net.state_dict()
        base = set(obj["base_weights"])
        expected_base = set(own) - set(saved)
        if base != expected_base:
            diff = sorted(base ^ expected_base)[:10]
            raise CheckpointKeyError(f"{path}: its base-weight names do not match the rebuilt network "
                                     f"(architecture differs), e.g. {diff}")
        load_strict(net, saved, path, ignore_missing=base)
    else:
        load_strict(net, obj, path)


def load_networks(folder: str, names: Iterable[str] = ("depth",), device: Any = "cpu"
                  ) -> Tuple[argparse.Namespace, Dict[str, nn.Module]]:
    """Rebuild the named networks from ``folder/opts.json`` and load ``folder/<name>.pth`` strictly.

    Full checkpoints do not need the pretrained files named in the options; trainable-only ones rebuild the
    frozen base from them (an error names the missing file).
    """
    if not os.path.isdir(folder):
        raise CheckpointNotFoundError(f"weights folder not found: {folder}")
    opts = load_options(folder)
    names = tuple(names)
    build_opts = copy.copy(opts)
    for name in names:
        path = os.path.join(folder, f"{name}.pth")
        if not os.path.isfile(path):
            raise CheckpointNotFoundError(f"{folder} has no {name}.pth (networks present: "
                                    f"{sorted(f[:-4] for f in os.listdir(folder) if f.endswith('.pth'))})")
        obj = load_torch_file(path)
        needs_base = _own_tensors(obj) is not None and bool(obj["base_weights"])
        opt = pretrained_option(name, opts)
        if opt is not None and not needs_base:
            setattr(build_opts, opt, None)  # the file holds every tensor: the pretrained weights are overwritten
            if opt == "depth_anything_ckpt":
                build_opts.disp_heads_init = "random"  # the heads too: nothing to copy them from
        elif opt is not None and getattr(opts, opt):
            if not os.path.isfile(getattr(opts, opt)):
                raise CheckpointNotFoundError(f"{path} leaves out the frozen pretrained tensors; they come from "
                                        f"--{opt} {getattr(opts, opt)}, which does not exist here")
    nets = build_seeded(build_opts, names)
    for name, net in nets.items():
        load_network_state(net, os.path.join(folder, f"{name}.pth"))
        net.to(device).eval()
    return opts, nets


# --------------------------------------------------------------------------------------------------
# RNG state (exact resume)
# --------------------------------------------------------------------------------------------------


def rng_state() -> Dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.random.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.random.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
