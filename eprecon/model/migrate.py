"""A checkpoint's config brought to the current schema, one schema version at a time.

A checkpoint stores its `ModelConfig` as JSON (metadata `eprecon_config`) and the schema
version that JSON follows (metadata `eprecon_config_version`, `CONFIG_VERSION` when
written now); a file without that key is version 1. Reading one, `migrate(config,
version)` runs the steps from its version up to `CONFIG_VERSION`, and the result must
then name every field (`ModelConfig.from_dict(..., complete=True)`), so that what an
old file means never depends on today's defaults.

The versions:

1. Every file written before the version was recorded. Its config lacks the fields
   added while it was current (`_V1_ADDED`: each was added with the value that keeps
   the networks without it computing what they did, and that value is what its
   absence means) and may hold fields removed since (`_V1_REMOVED`: they load only
   with the value the code now always computes with; another value describes a
   network this code cannot run).
2. Every field of every part present, as `ModelConfig.to_json` writes it, before the
   cue network could take another encoder (`MonoConfig.encoder`: MnasNet then).
3. As 2, with `MonoConfig.encoder`.
4. As 3, with `PanopticConfig.run_queries` (a head could skip its queries; every
   earlier one ran them).

The weights' keys have not changed between versions, so no step touches them.
Fitting the weights of one configuration to another (a model without the depth cue
starting one with it, `EPRecon.widen_weights`) is not a migration: it applies to files
of any version, when training starts from them (`load_weights(allow_missing=True)`).

Changing the schema (a field added, removed or renamed in any config that
`ModelConfig` holds): raise `CONFIG_VERSION` by one and add the step from the previous
version to `_STEPS`, saying what the old files lack or hold; never change a step
once released.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

__all__ = ["CONFIG_VERSION", "migrate"]

CONFIG_VERSION = 4

# Fields added while version 1 was current, with the value their absence means.
# Nested parts: ("mono", "depth") applies only where the file has a mono part.
_V1_ADDED: dict[tuple[str, ...], Any] = {
    ("backbone", "encoder"): "mnasnet",
    ("depth_prior", "inputs"): "var",
    ("depth_prior", "loss"): "log_l1",
    ("recon", "occupancy_band"): None,
    ("recon", "train_max_voxels"): None,
    ("recon", "unobserved_as_empty"): False,
    ("recon", "child_thresholds"): None,
    ("recon", "fine_occ_threshold"): 0.0,
    ("recon", "depth_cue"): False,
    ("recon", "depth_cue_trunc_voxels"): 3.0,
    ("recon", "child_max_abs_tsdf"): None,
    ("recon", "sensor_cue_gain"): None,
    ("recon", "sensor_tsdf_weight"): None,
    ("panoptic", "semantic_weight"): 0.0,
    ("panoptic", "semantic_from"): "queries",
    ("panoptic", "semantic_cue"): False,
    ("panoptic", "component_min_voxels"): 0,
    ("panoptic", "semantic_balance"): 0.0,
    ("panoptic", "semantic_cue_context"): False,
    ("panoptic", "component_by_class"): True,
    ("loss", "depth_cue"): 1.0,
    ("loss", "semantic_cue"): 0.5,
    ("mono",): None,
    ("mono", "depth"): True,
    ("mono", "test_scales"): [1.0],
    ("mono", "test_flip"): False,
    ("refiner",): None,
    ("refiner", "members"): 1,
}


def _zero_or_none(value: Any) -> bool:
    return value is None or (isinstance(value, list) and all(v == 0 for v in value))


def _is(expected: Any) -> Callable[[Any], bool]:
    return lambda value: type(value) is type(expected) and value == expected


# Fields removed while version 1 was current: whether a value loads (it is what the
# code now always computes with), and what the field was.
_V1_REMOVED: dict[tuple[str, str], tuple[Callable[[Any], bool], str]] = {
    ("recon", "cue_prior_gain"): (_zero_or_none, "the predicted depth's occupancy vote "
                                                 "(only None or zeros load)"),
    ("panoptic", "query_instances"): (_is(True), "instances from the queries switched off "
                                                 "(only true loads)"),
    ("panoptic", "refine_hidden"): (_is(0), "the per-fragment class refiner "
                                            "(only 0 loads)"),
}


def _v1_to_v2(config: dict[str, Any]) -> dict[str, Any]:
    for (part, name), (loads, what) in _V1_REMOVED.items():
        section = config.get(part)
        if isinstance(section, dict) and name in section:
            value = section.pop(name)
            if not loads(value):
                raise ValueError(f"{part}.{name} = {value!r}: a config of schema version 1 "
                                 f"with {what}, which this version cannot compute")
    for path, value in _V1_ADDED.items():
        if len(path) == 1:
            config.setdefault(path[0], copy.deepcopy(value))
            continue
        section = config.get(path[0])
        if isinstance(section, dict):
            section.setdefault(path[1], copy.deepcopy(value))
    return config


def _v2_to_v3(config: dict[str, Any]) -> dict[str, Any]:
    # The cue network's encoder became a choice; every earlier one was MnasNet.
    mono = config.get("mono")
    if isinstance(mono, dict):
        mono.setdefault("encoder", "mnasnet")
    return config


def _v3_to_v4(config: dict[str, Any]) -> dict[str, Any]:
    # The head's queries became optional at inference; every earlier head ran them.
    panoptic = config.get("panoptic")
    if isinstance(panoptic, dict):
        panoptic.setdefault("run_queries", True)
    return config


# Step from version v to v + 1, by v.
_STEPS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {
    1: _v1_to_v2, 2: _v2_to_v3, 3: _v3_to_v4}


def migrate(config: dict[str, Any], version: int) -> dict[str, Any]:
    """A `ModelConfig.to_dict`-shaped dict of schema `version` as `CONFIG_VERSION`
    writes it (a new dict; `config` is not changed).

    Raises:
        ValueError: one line: an unknown version (below 1, or newer than this code's),
            a config that is not an object, or a field whose value the current code
            cannot compute with (see `_V1_REMOVED`).
    """
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"config schema version must be an integer >= 1, got {version!r}")
    if version > CONFIG_VERSION:
        raise ValueError(f"config schema version {version} is newer than this eprecon "
                         f"reads ({CONFIG_VERSION}); update eprecon")
    if not isinstance(config, dict):
        raise ValueError(f"a config must be a JSON object, got {type(config).__name__}")
    out = copy.deepcopy(config)
    for v in range(version, CONFIG_VERSION):
        out = _STEPS[v](out)
    return out
