"""Checkpoints: one safetensors file holding weights, optimizer state and JSON metadata.

    save_checkpoint("out/last.safetensors", net, net.config, optimizer, {"step": 10})
    net, config, extra = load_checkpoint("out/last.safetensors")     # eval mode
    load_weights(other_net, "out/last.safetensors")                  # shapes must match

File layout (safetensors: a JSON header, then raw little-endian tensors; nothing is
pickled, so loading a file cannot run code):

- tensors
    - `<state-dict key>`: the model's `state_dict()` (weights and buffers), unprefixed, so
      any safetensors reader gets a plain state dict;
    - `optim.<param index>.<name>`: the optimizer's per-parameter tensors (Adam: `step`,
      `exp_avg`, `exp_avg_sq`);
    - `extra.<name>`: other tensors the caller keeps with the run (the training loop's
      carried `ReconState`).
- metadata (str -> str)
    - `format`: "eprecon-checkpoint", `format_version`: "1" (this layout);
    - `eprecon_config`: `ModelConfig.to_json()`;
    - `eprecon_config_version`: the schema version that config follows
      (`eprecon.model.migrate.CONFIG_VERSION`; a file without it is version 1): an older
      file's config is migrated to the current schema when read (`migrate`);
    - `eprecon_extra`: JSON of the caller's `extra` (step, epoch, stage, RNG states as
      lists of ints, losses, ...);
    - `eprecon_optim` (with an optimizer): JSON {"type", "param_groups", "scalars"}:
      the optimizer's param groups and its non-tensor per-parameter state.

Writes are atomic (a temporary file in the same folder, fsync, `os.replace`): a run
killed while saving leaves the previous checkpoint intact.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from eprecon.model.migrate import CONFIG_VERSION, migrate
from eprecon.model.network import EPRecon, ModelConfig

log = logging.getLogger(__name__)

FORMAT = "eprecon-checkpoint"
FORMAT_VERSION = "1"
CONFIG_KEY = "eprecon_config"
CONFIG_VERSION_KEY = "eprecon_config_version"
EXTRA_KEY = "eprecon_extra"
OPTIM_KEY = "eprecon_optim"
OPTIM_PREFIX = "optim."
EXTRA_PREFIX = "extra."


class CheckpointError(ValueError):
    """A file that is not a usable eprecon checkpoint. `str(err)` is one line naming it."""

    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass
class Checkpoint:
    """Everything in a checkpoint file, tensors on the requested device.

    Attributes:
        path: the file read.
        config: the model's configuration.
        weights: the model's state dict.
        extra: the training metadata (JSON values).
        extra_tensors: tensors saved with `extra_tensors` (prefix removed).
        optim_tensors: per-parameter optimizer tensors, keyed "<param index>.<name>".
        optim_meta: {"type", "param_groups", "scalars"} or None without an optimizer.
    """

    path: Path
    config: ModelConfig
    weights: dict[str, Tensor]
    extra: dict[str, Any] = field(default_factory=dict)
    extra_tensors: dict[str, Tensor] = field(default_factory=dict)
    optim_tensors: dict[str, Tensor] = field(default_factory=dict)
    optim_meta: dict[str, Any] | None = None


# ------------------------------------------------------------------------------ saving


def _plain(t: Tensor, seen: set[int]) -> Tensor:
    """A detached, contiguous CPU tensor that shares storage with no other saved tensor
    (safetensors refuses aliased storage, e.g. tied weights)."""
    t = t.detach().to("cpu").contiguous()
    ptr = t.untyped_storage().data_ptr()
    if ptr in seen and t.numel() > 0:
        t = t.clone()
        ptr = t.untyped_storage().data_ptr()
    seen.add(ptr)
    return t


def _optimizer_parts(optimizer: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict]:
    sd = optimizer.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, entries in sd["state"].items():
        for name, value in entries.items():
            if "." in name:
                raise ValueError(f"optimizer state name {name!r} contains a '.'")
            if isinstance(value, Tensor):
                tensors[f"{int(pid)}.{name}"] = value
            else:
                scalars.setdefault(str(int(pid)), {})[name] = value
    groups = []
    for g in sd["param_groups"]:
        group = {}
        for k, v in g.items():
            if isinstance(v, Tensor):
                # e.g. a tensor learning rate (capturable optimizers): kept as a number.
                v = v.item()
            group[k] = list(v) if isinstance(v, tuple) else v
        groups.append(group)
    meta = {"type": type(optimizer).__name__, "param_groups": groups, "scalars": scalars}
    return tensors, meta


def save_checkpoint(path: str | Path, model: nn.Module, config: ModelConfig,
                    optimizer: torch.optim.Optimizer | None = None,
                    extra: dict[str, Any] | None = None,
                    extra_tensors: dict[str, Tensor] | None = None) -> Path:
    """Write `model` (its `state_dict`), `config`, optionally `optimizer`, and the JSON-able
    `extra` to one safetensors file at `path`, atomically.

    Args:
        model: the network (a DistributedDataParallel wrapper is unwrapped).
        config: its `ModelConfig` (stored as JSON in the metadata).
        optimizer: its state goes under the `optim.` prefix and `eprecon_optim`.
        extra: training metadata; must be JSON-serialisable (no NaN: use None).
        extra_tensors: more tensors to keep, under the `extra.` prefix.
    Returns:
        The path written.
    Raises:
        ValueError: `extra` is not JSON-serialisable, or a state-dict key collides with
            the reserved prefixes.
    """
    from safetensors.torch import save

    path = Path(path)
    module = model.module if hasattr(model, "module") else model
    seen: set[int] = set()
    tensors: dict[str, Tensor] = {}
    for k, v in module.state_dict().items():
        if k.startswith((OPTIM_PREFIX, EXTRA_PREFIX)):
            raise ValueError(f"state-dict key {k!r} uses a reserved checkpoint prefix")
        tensors[k] = _plain(v, seen)
    metadata = {"format": FORMAT, "format_version": FORMAT_VERSION,
                CONFIG_KEY: config.to_json(), CONFIG_VERSION_KEY: str(CONFIG_VERSION)}
    try:
        metadata[EXTRA_KEY] = json.dumps(extra or {}, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise ValueError(f"checkpoint extra is not JSON-serialisable: {err}") from None
    if optimizer is not None:
        opt_tensors, meta = _optimizer_parts(optimizer)
        for k, v in opt_tensors.items():
            tensors[OPTIM_PREFIX + k] = _plain(v, seen)
        metadata[OPTIM_KEY] = json.dumps(meta, allow_nan=False, sort_keys=True)
    for k, v in (extra_tensors or {}).items():
        tensors[EXTRA_PREFIX + k] = _plain(v, seen)
    data = save(tensors, metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


# ----------------------------------------------------------------------------- loading


def _json_meta(path: Path, metadata: dict[str, str], key: str) -> Any:
    try:
        return json.loads(metadata[key])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(path, f"bad {key} metadata: {err}") from None


def config_version(metadata: dict[str, str]) -> int:
    """The config schema version of a checkpoint's metadata (1 without the key).

    Raises:
        ValueError: a value that is not a positive integer.
    """
    raw = metadata.get(CONFIG_VERSION_KEY)
    if raw is None:
        return 1
    if not (isinstance(raw, str) and raw.isdigit() and int(raw) >= 1):
        raise ValueError(f"bad {CONFIG_VERSION_KEY} metadata {raw!r}: not an integer >= 1")
    return int(raw)


def config_of_metadata(path: object, metadata: dict[str, str]) -> ModelConfig:
    """The `ModelConfig` a checkpoint's metadata holds, migrated from its schema version
    to the current one; every field must then be named.

    Raises:
        CheckpointError: one line naming `path`: no config, bad JSON, an unknown
            version, a missing, unknown or bad field.
    """
    if CONFIG_KEY not in metadata:
        raise CheckpointError(path, f"not an eprecon checkpoint (no {CONFIG_KEY} metadata)")
    try:
        data = json.loads(metadata[CONFIG_KEY])
        return ModelConfig.from_dict(migrate(data, config_version(metadata)), complete=True)
    except (TypeError, ValueError) as err:
        raise CheckpointError(path, f"bad {CONFIG_KEY} metadata: {err}") from None


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Everything in a checkpoint file (see the module docstring).

    Its config is migrated from the file's schema version to the current one
    (`eprecon.model.migrate`); the weights are as stored.

    Raises:
        CheckpointError: missing or unreadable file, not safetensors, or not ours (no
            `eprecon_config` metadata, or one that is not a `ModelConfig` of a schema
            version this code reads).
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    device = str(map_location) if isinstance(map_location, torch.device) else map_location
    try:
        with safe_open(str(path), framework="pt", device=device) as f:
            metadata = f.metadata() or {}
            if CONFIG_KEY not in metadata:
                raise CheckpointError(path, f"not an eprecon checkpoint (safetensors without "
                                            f"{CONFIG_KEY} metadata)")
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except CheckpointError:
        raise
    except Exception as err:  # safetensors raises its own error types for bad headers
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise CheckpointError(path, f"not a safetensors file ({first})") from None
    config = config_of_metadata(path, metadata)
    extra = _json_meta(path, metadata, EXTRA_KEY) if EXTRA_KEY in metadata else {}
    optim_meta = _json_meta(path, metadata, OPTIM_KEY) if OPTIM_KEY in metadata else None
    ckpt = Checkpoint(path, config, {}, extra, optim_meta=optim_meta)
    for k, v in tensors.items():
        if k.startswith(OPTIM_PREFIX):
            ckpt.optim_tensors[k[len(OPTIM_PREFIX):]] = v
        elif k.startswith(EXTRA_PREFIX):
            ckpt.extra_tensors[k[len(EXTRA_PREFIX):]] = v
        else:
            ckpt.weights[k] = v
    return ckpt


def _load_state(model: nn.Module, weights: dict[str, Tensor], path: Path,
                allow_missing: bool = False) -> list[str]:
    module = model.module if hasattr(model, "module") else model
    own = module.state_dict()
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    if (missing and not allow_missing) or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        raise CheckpointError(path, f"weights do not fit this model: {', '.join(parts)}")
    for k, v in own.items():
        if k in weights and tuple(weights[k].shape) != tuple(v.shape):
            raise CheckpointError(path, f"shape mismatch for {k}: checkpoint "
                                        f"{tuple(weights[k].shape)}, model {tuple(v.shape)}")
    module.load_state_dict(weights, strict=not missing)
    return missing


def load_weights(model: nn.Module, path: str | Path, allow_missing: bool = False
                 ) -> ModelConfig:
    """Load a checkpoint's weights into `model` (in place).

    Args:
        allow_missing: parameters of `model` the file lacks keep their values (training
            that starts from a model without a newer part, e.g. a semantic head); they
            are logged. Weights of a model without the depth cue are widened for one
            (`EPRecon.widen_weights`). Unexpected keys and other shape mismatches are
            still errors.
    Returns:
        The `ModelConfig` stored in the file (may differ from the model's in settings that
        do not change shapes, e.g. thresholds).
    Raises:
        CheckpointError: not our file, or its weights do not fit `model` (missing or
            unexpected keys, a shape mismatch).
    """
    ckpt = read_checkpoint(path)
    weights = ckpt.weights
    module = model.module if hasattr(model, "module") else model
    if allow_missing and isinstance(module, EPRecon):
        weights = module.widen_weights(weights, ckpt.config)
    missing = _load_state(model, weights, ckpt.path, allow_missing)
    if missing:
        log.warning("%s has no values for %d parameters (e.g. %s): they keep their "
                    "initial values", ckpt.path, len(missing), missing[0])
    return ckpt.config


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"
                    ) -> tuple[EPRecon, ModelConfig, dict[str, Any]]:
    """A network built from a checkpoint's config with its weights, in eval mode.

    Returns:
        (model, its config, the training metadata `extra`).
    Raises:
        CheckpointError: see `read_checkpoint` and `load_weights`.
    """
    ckpt = read_checkpoint(path, map_location)
    model = EPRecon(ckpt.config).to(map_location)
    _load_state(model, ckpt.weights, ckpt.path)
    return model.eval(), ckpt.config, ckpt.extra


def load_optimizer_state(optimizer: torch.optim.Optimizer, ckpt: Checkpoint) -> None:
    """Restore `optimizer` (built over the same parameters, in the same order) from a
    checkpoint read with `read_checkpoint`.

    Raises:
        CheckpointError: the file has no optimizer state, or one of another type or
            parameter layout.
    """
    meta = ckpt.optim_meta
    if meta is None:
        raise CheckpointError(ckpt.path, "holds no optimizer state")
    if meta.get("type") != type(optimizer).__name__:
        raise CheckpointError(ckpt.path, f"optimizer state is {meta.get('type')}, not "
                                         f"{type(optimizer).__name__}")
    state: dict[int, dict[str, Any]] = {}
    for key, value in ckpt.optim_tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    for pid, entries in meta.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(entries)
    groups = []
    for g in meta["param_groups"]:
        group = dict(g)
        if isinstance(group.get("betas"), list):
            group["betas"] = tuple(group["betas"])
        groups.append(group)
    own = optimizer.state_dict()["param_groups"]
    if [len(g["params"]) for g in own] != [len(g["params"]) for g in groups]:
        raise CheckpointError(ckpt.path, "optimizer state is for another set of parameters")
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for pid, entries in state.items():
        for name, value in entries.items():
            if not isinstance(value, Tensor):
                continue
            if pid >= len(params):
                raise CheckpointError(ckpt.path, "optimizer state is for another set of "
                                                 "parameters")
            if value.dim() > 0 and tuple(value.shape) != tuple(params[pid].shape):
                raise CheckpointError(ckpt.path, f"optimizer state {pid}.{name} has shape "
                                                 f"{tuple(value.shape)}, parameter "
                                                 f"{tuple(params[pid].shape)}")
    optimizer.load_state_dict({"state": state, "param_groups": groups})
