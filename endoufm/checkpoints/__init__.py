"""Checkpoints: the project's ``weights_N/`` folders (``folders``: atomic, strict) and the layouts of other
released checkpoints converted into them (``authors``: the EndoUFM authors' files; ``monodepth2``: the
monodepth2 / AF-SfMLearner / IID-SfMLearner layout; ``convert``: whole folders; ``compare``: a converted ViT
against the official Depth Anything file)."""

from .folders import (
    CONVERSION_RECORD,
    NETWORK_NAMES,
    PRETRAINED_OPTIONS,
    build_seeded,
    folder_networks,
    initial_networks,
    load_network_state,
    load_networks,
    load_torch_file,
    missing_pretrained,
    network_state,
    nonfinite_tensors,
    pretrained_base_keys,
    pretrained_option,
    rng_state,
    save_networks,
    set_rng_state,
    starting_networks,
)

__all__ = ["CONVERSION_RECORD", "folder_networks", "initial_networks", "missing_pretrained", "NETWORK_NAMES",
           "PRETRAINED_OPTIONS", "build_seeded", "load_network_state", "load_networks",
           "load_torch_file", "network_state", "nonfinite_tensors", "pretrained_base_keys", "pretrained_option",
           "rng_state", "save_networks", "set_rng_state", "starting_networks"]
